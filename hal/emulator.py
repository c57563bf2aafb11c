"""Rig firmware emulator: the simulated rig behind the serial protocol or CAN frames.

A separate process (``python -m hal.emulator``, to be wired as ``maglev-rt emulate``) or
a thread (:func:`run_emulator`, :class:`EmulatorThread`) that plays the rig's
microcontroller: every ``period_s`` it samples :class:`hal.sim.SimRig` (the nonlinear
plant in real time, ``time.monotonic_ns``) and sends a SAMPLE; every
``status_period_s`` a STATUS; it applies every valid COMMAND on receipt and enforces
the rig-side watchdog.

Transports
----------
* serial (default): it creates a pty pair, puts it in raw mode, and prints the slave
  path as its first line of stdout, flushed: ``PTY /dev/pts/5`` (``--print url``
  prints ``serial:///dev/pts/5`` instead). Connect with
  ``SerialRig("/dev/pts/5")``.
* CAN: ``--can-interface socketcan --can-channel vcan0`` (any python-can interface);
  prints ``CAN socketcan/vcan0 node 1``. python-can's ``virtual`` bus joins threads of
  one process only, so for it run the emulator in a thread of the host process
  (:class:`EmulatorThread` with ``transport="can"``).

Firmware rules (``docs/serial-protocol.md``, "Watchdog")
--------------------------------------------------------
* Until the first valid COMMAND the coil holds its initial input (``initial_u_v``,
  default the equilibrium input at ``initial_y_v``) and, by default
  (``hold_until_command``), the sphere is held at ``initial_y_v``: the physics starts
  with the first command, as an operator holds the sphere until the controller runs
  (the paper's runs start at rest at y = 0 with u = u_bar).
* COMMAND with ``FLAG_CMD_ARM``: apply ``u`` (the simulated driver saturates it to
  [-3, 5] V and slews it at 50 V/s); without it: drive the safe value -3 V (disarmed).
* Watchdog: once a first valid COMMAND arrived, if none arrives for ``watchdog_s``
  (checked every sample period, so it trips within ``watchdog_s + period_s``) the rig
  drives the coil to the safe value by itself, latches ``FLAG_WATCHDOG`` (in every
  SAMPLE and STATUS, and sends a STATUS at once) and ignores commands until one carries
  ``FLAG_CMD_CLEAR_WATCHDOG``.

Fault knobs (outgoing frames; deterministic with ``seed``)
---------------------------------------------------------
``corrupt_rate`` (fraction of frames with one byte XOR-ed with a random non-zero
mask), ``drop_rate`` (fraction of frames not sent), ``delay_s`` (every frame sent that
much later), ``stall_after_s`` (after that time it neither sends nor reads commands; the
physics and the watchdog keep running, so the coil goes safe), ``die_after_s`` (the
process exits at once with :data:`EXIT_DIED`, no cleanup; in a thread the link is
closed and :func:`run_emulator` returns :data:`EXIT_DIED`). SIGTERM/SIGINT: clean exit 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import random
import select
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from hal.base import Sample
from hal.protocol import (
    FLAG_ARMED,
    FLAG_CMD_ARM,
    FLAG_CMD_CLEAR_WATCHDOG,
    FLAG_WATCHDOG,
    SAFE_U_V,
    CommandMsg,
    SampleMsg,
    StatusMsg,
    StreamDecoder,
    clip_volts,
    encode_sample,
    encode_status,
)
from hal.sim import SimRig
from maglev_rt.plant import PlantParams

#: Firmware version the emulator reports in STATUS.
FW_VERSION = (1, 0)
#: Exit status of ``--die-after-s``.
EXIT_DIED = 3


@dataclasses.dataclass
class EmulatorOptions:
    """Everything the emulated rig is configured with (the CLI flags, same names).

    Attributes
    ----------
    period_s : sample period (s).
    watchdog_s : rig-side watchdog time (s).
    status_period_s : STATUS period (s).
    noise_std_v, k_scale, seed : sensor noise (V), plant K multiplier, seed (noise and
        fault knobs).
    corrupt_rate, drop_rate : fractions of outgoing frames corrupted / dropped, in [0, 1].
    delay_s : extra latency of every outgoing frame (s).
    stall_after_s, die_after_s, duration_s : fault times and run length (s; None: never).
    initial_y_v, initial_u_v : initial sensor voltage and coil input (None: u_bar).
    hold_until_command : start the physics at the first valid command.
    """

    period_s: float = 0.005
    watchdog_s: float = 0.1
    status_period_s: float = 0.1
    noise_std_v: float = 0.0
    k_scale: float = 1.0
    seed: int = 0
    corrupt_rate: float = 0.0
    drop_rate: float = 0.0
    delay_s: float = 0.0
    stall_after_s: float | None = None
    die_after_s: float | None = None
    duration_s: float | None = None
    initial_y_v: float = 0.0
    initial_u_v: float | None = None
    hold_until_command: bool = True

    def problems(self) -> list[str]:
        """Every invalid option, as a message naming it (empty when all are valid)."""
        out = []
        for name in ("period_s", "watchdog_s", "status_period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                out.append(f"{name}={v} must be > 0")
        for name in ("corrupt_rate", "drop_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                out.append(f"{name}={v} must be within [0, 1]")
        for name in ("noise_std_v", "delay_s"):
            v = getattr(self, name)
            if not v >= 0.0:
                out.append(f"{name}={v} must be >= 0")
        for name in ("stall_after_s", "die_after_s", "duration_s"):
            v = getattr(self, name)
            if v is not None and not v >= 0.0:
                out.append(f"{name}={v} must be >= 0")
        if not self.k_scale > 0:
            out.append(f"k_scale={self.k_scale} must be > 0")
        return out


class RigFirmware:
    """The rig's firmware logic, transport-free: commands in, samples and status out.

    Parameters
    ----------
    opts : emulator options.
    now_ns : clock (monotonic ns); the simulated rig integrates on it.
    params : plant parameters (default :class:`maglev_rt.plant.PlantParams`).
    """

    def __init__(
        self, opts: EmulatorOptions, now_ns: Callable[[], int] = time.monotonic_ns,
        params: PlantParams | None = None,
    ) -> None:
        self.opts = opts
        self._now_ns = now_ns
        self.sim = SimRig(
            params=params or PlantParams(), now_ns=now_ns, period_s=opts.period_s,
            noise_std_v=opts.noise_std_v, seed=opts.seed, k_scale=opts.k_scale,
            initial_y_v=opts.initial_y_v, initial_u_v=opts.initial_u_v,
        )
        self.initial_u_v = self.sim.u_applied_v
        self._sample = Sample()
        self.boot_ns = now_ns()
        self._watchdog_ns = round(opts.watchdog_s * 1e9)
        self.started = False
        if not opts.hold_until_command:
            self._start()
        self.armed = False
        self.tripped = False
        self.watchdog_trips = 0
        self.commands_ok = 0
        self.last_cmd_ns: int | None = None
        self.last_cmd_seq = 0
        self.seq = 0
        self.status_seq = 0

    def _start(self) -> None:
        self.sim.open()
        self.started = True

    @property
    def flags(self) -> int:
        """Current rig state flags."""
        return (FLAG_ARMED if self.armed else 0) | (FLAG_WATCHDOG if self.tripped else 0)

    @property
    def u_applied_v(self) -> float:
        """The coil driver's output now (V)."""
        if not self.started:
            return self.initial_u_v
        self.sim.advance_to_now()
        return self.sim.u_applied_v

    def on_command(self, cmd: CommandMsg, t_ns: int) -> None:
        """Apply one valid COMMAND received at ``t_ns``."""
        self.commands_ok += 1
        self.last_cmd_ns = t_ns
        self.last_cmd_seq = cmd.seq
        if not self.started:
            self._start()
        if self.tripped:
            if not cmd.flags & FLAG_CMD_CLEAR_WATCHDOG:
                return
            self.tripped = False
        if cmd.flags & FLAG_CMD_ARM:
            self.armed = True
            self.sim.write(cmd.u_v)
        else:
            self.armed = False
            self.sim.write(SAFE_U_V)

    def check_watchdog(self, t_ns: int) -> bool:
        """Trip the watchdog if it is due; True if it tripped now."""
        if (
            self.tripped
            or self.last_cmd_ns is None
            or t_ns - self.last_cmd_ns <= self._watchdog_ns
        ):
            return False
        self.tripped = True
        self.armed = False
        self.watchdog_trips += 1
        self.sim.write(SAFE_U_V)
        return True

    def tick(self, t_ns: int) -> SampleMsg:
        """Take one sample at ``t_ns`` (the simulated rig reads its own clock)."""
        self.check_watchdog(t_ns)
        if self.started:
            self.sim.read(self._sample)
            y_v = self._sample.y_v
            u_v = self.sim.u_applied_v
        else:
            y_v = self.opts.initial_y_v
            u_v = self.initial_u_v
        self.seq += 1
        t_us = (t_ns - self.boot_ns) // 1000
        return SampleMsg(self.seq, t_us, clip_volts(y_v), clip_volts(u_v), self.flags)

    def status(self, t_ns: int, frames_bad: int) -> StatusMsg:
        """A STATUS message for ``t_ns``."""
        self.status_seq += 1
        return StatusMsg(
            self.status_seq, (t_ns - self.boot_ns) // 1_000_000, FW_VERSION[0], FW_VERSION[1],
            self.flags, min(round(self.opts.watchdog_s * 1000), 0xFFFF), self.watchdog_trips,
            self.commands_ok, frames_bad, self.last_cmd_seq,
        )


class Link(Protocol):
    """A transport of the emulator: encodes, corrupts, sends frames, receives commands."""

    description: str

    def encode_sample(self, m: SampleMsg) -> Any: ...
    def encode_status(self, m: StatusMsg) -> Any: ...
    def corrupt(self, frame: Any, rng: random.Random) -> Any: ...
    def transmit(self, frame: Any) -> None: ...
    def receive(self, timeout_s: float) -> list[CommandMsg]: ...
    @property
    def frames_bad(self) -> int: ...
    def close(self) -> None: ...


class SerialPtyLink:
    """The serial protocol on a new pty pair; the host opens :attr:`path`."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        # Raw mode before anyone writes: otherwise the line discipline echoes bytes back
        # and maps CR/LF. The emulator keeps the slave open so the master never reads EIO
        # while no host is connected.
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.description = f"PTY {self.path}"
        self.decoder = StreamDecoder()
        self.tx_overflow = 0
        self.tx_partial = 0
        self._closed = False

    def encode_sample(self, m: SampleMsg) -> bytes:
        return encode_sample(m.seq, m.t_us, m.y_v, m.u_applied_v, m.flags)

    def encode_status(self, m: StatusMsg) -> bytes:
        return encode_status(m)

    def corrupt(self, frame: bytes, rng: random.Random) -> bytes:
        buf = bytearray(frame)
        buf[rng.randrange(len(buf) - 1)] ^= rng.randrange(1, 256)  # never the delimiter
        return bytes(buf)

    def transmit(self, frame: bytes) -> None:
        try:
            n = os.write(self.master, frame)
        except BlockingIOError:
            self.tx_overflow += 1  # nobody reads the other side: the pty buffer is full
            return
        if n < len(frame):
            self.tx_partial += 1

    def receive(self, timeout_s: float) -> list[CommandMsg]:
        ready, _, _ = select.select([self.master], [], [], max(0.0, timeout_s))
        if not ready:
            return []
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            time.sleep(min(timeout_s, 0.001))
            return []
        return [m for m in self.decoder.feed(data) if type(m) is CommandMsg]

    @property
    def frames_bad(self) -> int:
        return self.decoder.frames_bad

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class CanBusLink:
    """The CAN frames of :mod:`hal.can` on a python-can bus, as the rig node."""

    def __init__(
        self, interface: str, channel: str, bitrate: int | None = None, node_id: int = 1,
        **bus_kwargs: Any,
    ) -> None:
        import can

        from hal.can import CanCodec

        self._can = can
        self.codec = CanCodec(node_id)
        kwargs = dict(bus_kwargs)
        if bitrate is not None:
            kwargs["bitrate"] = bitrate
        self.bus = can.Bus(channel=channel, interface=interface, ignore_config=True, **kwargs)
        self.bus.set_filters(
            [{"can_id": self.codec.command_id, "can_mask": 0x7FF, "extended": False}]
        )
        self.description = f"CAN {interface}/{channel} node {node_id}"
        self.tx_errors = 0
        self._closed = False

    def encode_sample(self, m: SampleMsg) -> tuple[int, bytes]:
        return self.codec.sample_id, self.codec.encode_sample(m.seq, m.y_v, m.u_applied_v, m.flags)

    def encode_status(self, m: StatusMsg) -> tuple[int, bytes]:
        return self.codec.status_id, self.codec.encode_status(m)

    def corrupt(self, frame: tuple[int, bytes], rng: random.Random) -> tuple[int, bytes]:
        buf = bytearray(frame[1])
        buf[rng.randrange(len(buf))] ^= rng.randrange(1, 256)
        return frame[0], bytes(buf)

    def transmit(self, frame: tuple[int, bytes]) -> None:
        msg = self._can.Message(arbitration_id=frame[0], is_extended_id=False, data=frame[1])
        try:
            self.bus.send(msg)
        except self._can.CanError:
            self.tx_errors += 1

    def receive(self, timeout_s: float) -> list[CommandMsg]:
        out: list[CommandMsg] = []
        msg = self.bus.recv(max(0.0, timeout_s))
        while msg is not None:
            m = self.codec.decode_message(msg)
            if type(m) is CommandMsg:
                out.append(m)
            msg = self.bus.recv(0.0)
        return out

    @property
    def frames_bad(self) -> int:
        return self.codec.frames_bad

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.bus.shutdown()


class FaultyTx:
    """Outgoing frames through the fault knobs: drop, corrupt, delay."""

    def __init__(self, link: Link, opts: EmulatorOptions, rng: random.Random) -> None:
        self.link = link
        self.rng = rng
        self.drop_rate = opts.drop_rate
        self.corrupt_rate = opts.corrupt_rate
        self.delay_ns = round(opts.delay_s * 1e9)
        self.queue: deque[tuple[int, Any]] = deque()
        self.submitted = 0
        self.dropped = 0
        self.corrupted = 0
        self.sent = 0

    def submit(self, frame: Any, now_ns: int) -> None:
        self.submitted += 1
        if self.drop_rate and self.rng.random() < self.drop_rate:
            self.dropped += 1
            return
        if self.corrupt_rate and self.rng.random() < self.corrupt_rate:
            frame = self.link.corrupt(frame, self.rng)
            self.corrupted += 1
        if self.delay_ns:
            self.queue.append((now_ns + self.delay_ns, frame))
        else:
            self.link.transmit(frame)
            self.sent += 1

    def flush(self, now_ns: int) -> int | None:
        """Send the delayed frames that are due; return when the next one is (or None)."""
        q = self.queue
        while q and q[0][0] <= now_ns:
            self.link.transmit(q.popleft()[1])
            self.sent += 1
        return q[0][0] if q else None


@dataclasses.dataclass
class EmulatorStats:
    """What an emulator run did (filled while it runs)."""

    samples: int = 0
    statuses: int = 0
    commands: int = 0
    overruns: int = 0
    exit_code: int | None = None
    tx: FaultyTx | None = None


def run_emulator(
    link: Link,
    opts: EmulatorOptions,
    *,
    stop: threading.Event | None = None,
    now_ns: Callable[[], int] = time.monotonic_ns,
    on_die: Callable[[], None] | None = None,
    firmware: RigFirmware | None = None,
    stats: EmulatorStats | None = None,
    log: Callable[[str], None] | None = None,
) -> int:
    """Run the rig on ``link`` until ``stop`` is set, ``duration_s`` passes or it dies.

    Usable in a thread (python-can's virtual bus) or as the body of the process.
    Closes ``link`` on return. Returns 0, or :data:`EXIT_DIED` after ``die_after_s``
    (``on_die`` is called first: the CLI passes ``os._exit``). ``log`` receives one line per
    rig event (a watchdog trip, with how long after the last valid command it came).
    """
    problems = opts.problems()
    if problems:
        raise ValueError("emulator options: " + "; ".join(problems))
    stop = stop or threading.Event()
    fw = firmware or RigFirmware(opts, now_ns)
    st = stats if stats is not None else EmulatorStats()
    tx = FaultyTx(link, opts, random.Random(opts.seed * 7919 + 1))
    st.tx = tx
    period_ns = round(opts.period_s * 1e9)
    status_ns = round(opts.status_period_s * 1e9)

    def after(s: float | None) -> int | None:
        return None if s is None else round(s * 1e9)

    stall_ns, die_ns, end_ns = after(opts.stall_after_s), after(opts.die_after_s), after(
        opts.duration_s
    )
    t0 = now_ns()
    next_tick = t0
    next_status = t0
    code = 0
    try:
        while not stop.is_set():
            now = now_ns()
            elapsed = now - t0
            if die_ns is not None and elapsed >= die_ns:
                if on_die is not None:
                    on_die()
                code = EXIT_DIED
                break
            if end_ns is not None and elapsed >= end_ns:
                break
            stalled = stall_ns is not None and elapsed >= stall_ns
            if now >= next_tick:
                tripped = fw.check_watchdog(now)
                if tripped and log is not None and fw.last_cmd_ns is not None:
                    log(f"watchdog tripped {(now - fw.last_cmd_ns) * 1e-6:.1f} ms after the "
                        f"last valid command; coil driven to {SAFE_U_V} V")
                sample = fw.tick(now)
                st.samples += 1
                if not stalled:
                    tx.submit(link.encode_sample(sample), now)
                if tripped or now >= next_status:
                    if not stalled:
                        tx.submit(link.encode_status(fw.status(now, link.frames_bad)), now)
                        st.statuses += 1
                    next_status = now + status_ns
                next_tick += period_ns
                if next_tick <= now:  # late: skip the missed ticks, stay on the grid
                    missed = (now - next_tick) // period_ns + 1
                    st.overruns += missed
                    next_tick += missed * period_ns
            due = None if stalled else tx.flush(now)
            wake = next_tick if due is None else min(next_tick, due)
            timeout_s = max(0.0, (wake - now_ns()) / 1e9)
            if stalled:
                stop.wait(timeout_s)
                continue
            for cmd in link.receive(timeout_s):
                fw.on_command(cmd, now_ns())
                st.commands += 1
    finally:
        link.close()
        st.exit_code = code
    return code


class EmulatorThread:
    """The emulator in a daemon thread of this process (tests, python-can virtual bus).

    Parameters
    ----------
    opts : emulator options (default :class:`EmulatorOptions`).
    transport : ``"serial"`` (a pty; connect to :attr:`path`) or ``"can"``.
    can_interface, can_channel, can_bitrate, node_id, **can_kwargs : the CAN bus.
    """

    def __init__(
        self,
        opts: EmulatorOptions | None = None,
        *,
        transport: str = "serial",
        can_interface: str = "virtual",
        can_channel: str = "maglev",
        can_bitrate: int | None = None,
        node_id: int = 1,
        **can_kwargs: Any,
    ) -> None:
        if transport not in ("serial", "can"):
            raise ValueError(f"transport={transport!r}: expected 'serial' or 'can'")
        self.opts = opts or EmulatorOptions()
        self.transport = transport
        self._can_args = (can_interface, can_channel, can_bitrate, node_id, can_kwargs)
        self.stop_event = threading.Event()
        self.stats = EmulatorStats()
        self.link: SerialPtyLink | CanBusLink | None = None
        self.firmware: RigFirmware | None = None
        self._thread: threading.Thread | None = None

    @property
    def path(self) -> str:
        """The pty slave to open (serial transport)."""
        if not isinstance(self.link, SerialPtyLink):
            raise AttributeError("path exists for the serial transport once started")
        return self.link.path

    def start(self) -> EmulatorThread:
        """Create the link and the firmware, start the thread; returns self."""
        if self.transport == "serial":
            self.link = SerialPtyLink()
        else:
            interface, channel, bitrate, node_id, kw = self._can_args
            self.link = CanBusLink(interface, channel, bitrate, node_id, **kw)
        self.firmware = RigFirmware(self.opts)
        link, fw = self.link, self.firmware
        self._thread = threading.Thread(
            target=run_emulator, args=(link, self.opts),
            kwargs={"stop": self.stop_event, "firmware": fw, "stats": self.stats},
            name="rig-emulator", daemon=True,
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the link."""
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the emulator thread still runs."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> EmulatorThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def build_parser() -> argparse.ArgumentParser:
    """The CLI of ``python -m hal.emulator`` / ``maglev-rt emulate``."""
    d = EmulatorOptions()
    p = argparse.ArgumentParser(
        prog="maglev-rt emulate",
        description="Emulate the rig's firmware (simulated plant) on a pty or a CAN bus.",
    )
    g = p.add_argument_group("rig")
    g.add_argument("--period-s", type=float, default=d.period_s, help="sample period (s)")
    g.add_argument("--watchdog-s", type=float, default=d.watchdog_s,
                   help="no valid command for this long -> coil to -3 V, latched (s)")
    g.add_argument("--status-period-s", type=float, default=d.status_period_s,
                   help="STATUS period (s)")
    g.add_argument("--noise-std-v", type=float, default=d.noise_std_v, help="sensor noise (V)")
    g.add_argument("--k-scale", type=float, default=d.k_scale, help="plant K multiplier")
    g.add_argument("--seed", type=int, default=d.seed, help="seed of noise and fault knobs")
    g.add_argument("--initial-y-v", type=float, default=d.initial_y_v, help="initial y (V)")
    g.add_argument("--initial-u-v", type=float, default=None,
                   help="coil input before the first command (V; default u_bar)")
    g.add_argument("--no-hold", action="store_true",
                   help="start the physics at boot instead of at the first command")
    g.add_argument("--duration-s", type=float, default=None, help="exit 0 after this long")
    f = p.add_argument_group("faults")
    f.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="fraction of outgoing frames with one corrupted byte")
    f.add_argument("--drop-rate", type=float, default=0.0,
                   help="fraction of outgoing frames dropped")
    f.add_argument("--delay-s", type=float, default=0.0, help="latency added to every frame")
    f.add_argument("--stall-after-s", type=float, default=None,
                   help="stop sending and answering after this long")
    f.add_argument("--die-after-s", type=float, default=None,
                   help=f"exit abruptly (status {EXIT_DIED}) after this long")
    c = p.add_argument_group("transport (default: serial protocol on a new pty)")
    c.add_argument("--can-interface", default=None,
                   help="serve CAN frames on this python-can interface (e.g. socketcan)")
    c.add_argument("--can-channel", default=None, help="python-can channel (e.g. vcan0)")
    c.add_argument("--can-bitrate", type=int, default=None, help="CAN bit rate (bit/s)")
    c.add_argument("--node-id", type=int, default=1, help="CAN node ID (1..127)")
    c.add_argument("--print", dest="print_format", choices=("pty", "url"), default="pty",
                   help="first stdout line: 'PTY /dev/pts/N' or 'serial:///dev/pts/N'")
    return p


def options_from_args(args: argparse.Namespace) -> EmulatorOptions:
    """The :class:`EmulatorOptions` of parsed CLI arguments."""
    return EmulatorOptions(
        period_s=args.period_s, watchdog_s=args.watchdog_s,
        status_period_s=args.status_period_s, noise_std_v=args.noise_std_v,
        k_scale=args.k_scale, seed=args.seed, corrupt_rate=args.corrupt_rate,
        drop_rate=args.drop_rate, delay_s=args.delay_s, stall_after_s=args.stall_after_s,
        die_after_s=args.die_after_s, duration_s=args.duration_s,
        initial_y_v=args.initial_y_v, initial_u_v=args.initial_u_v,
        hold_until_command=not args.no_hold,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the emulator process; returns the exit status (0, 1 on open errors, 2 usage)."""
    parser = build_parser()
    args = parser.parse_args(None if argv is None else list(argv))
    opts = options_from_args(args)
    problems = opts.problems()
    if (args.can_interface is None) != (args.can_channel is None):
        problems.append("--can-interface and --can-channel go together")
    if problems:
        parser.error("; ".join(problems))
    try:
        firmware = RigFirmware(opts)
    except ValueError as e:
        parser.error(str(e))
    link: SerialPtyLink | CanBusLink
    try:
        if args.can_interface is not None:
            link = CanBusLink(
                args.can_interface, args.can_channel, args.can_bitrate, args.node_id
            )
        else:
            link = SerialPtyLink()
    except Exception as e:
        print(f"emulate: cannot open the transport: {e}", file=sys.stderr)
        return 1
    if args.can_interface == "virtual":
        print("emulate: warning: python-can's virtual bus joins threads of this process only;"
              " no other process can reach this rig", file=sys.stderr)
    if isinstance(link, SerialPtyLink) and args.print_format == "url":
        print(f"serial://{link.path}", flush=True)
    else:
        print(link.description, flush=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stats = EmulatorStats()
    code = run_emulator(
        link, opts, stop=stop, firmware=firmware, stats=stats,
        on_die=lambda: os._exit(EXIT_DIED),
        log=lambda line: print(f"emulate: {line}", file=sys.stderr, flush=True),
    )
    tx = stats.tx
    print(
        f"emulate: exit {code}: {stats.samples} samples, {stats.commands} commands, "
        f"{firmware.watchdog_trips} watchdog trips, {stats.overruns} overruns"
        + (f", tx dropped {tx.dropped} corrupted {tx.corrupted}" if tx else ""),
        file=sys.stderr,
    )
    return code


if __name__ == "__main__":
    sys.exit(main())
