"""The emulator's loop (sample, send, receive, watchdog), in a thread or its own process."""

from __future__ import annotations

import dataclasses
import math
import random
import threading
import time
from collections.abc import Callable

from hal.emulator.firmware import EXIT_DIED, REBOOT_S, EmulatorOptions, RigFirmware
from hal.emulator.links import CanBusLink, FaultyTx, Link, SerialPtyLink
from hal.protocol import SAFE_U_V, CommandMsg

#: Sample-to-command latencies kept (a ring; ~14 min at 200 Hz).
LATENCY_RING = 1 << 17


@dataclasses.dataclass
class EmulatorStats:
    """What an emulator run did (filled while it runs).

    The rig-side sample-to-command latency and sample age of every paired command
    (:class:`~hal.emulator.firmware.AnswerPairing`: the COMMAND names the SAMPLE it was
    computed from; latency from that SAMPLE sent, age from its sampling instant, to the
    COMMAND received), in preallocated rings of :data:`LATENCY_RING`.
    """

    samples: int = 0
    commands: int = 0
    #: runs of consecutive command sequence numbers (one per host session; two hosts
    #: commanding at once make many)
    command_streams: int = 0
    overruns: int = 0
    exit_code: int | None = None
    tx: FaultyTx | None = None
    latency_ns: list[int] = dataclasses.field(default_factory=lambda: [0] * LATENCY_RING)
    age_ns: list[int] = dataclasses.field(default_factory=lambda: [0] * LATENCY_RING)
    latency_count: int = 0

    def quantiles_us(self, ring: list[int]) -> dict[str, float]:
        """p50/p99/max and count of ``ring`` (:attr:`latency_ns` or :attr:`age_ns`), us
        (NaN before any pair)."""
        n = min(self.latency_count, LATENCY_RING)
        if not n:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "count": 0}
        xs = sorted(ring[:n])
        def q(p: float) -> float:
            return xs[min(n - 1, int(p * (n - 1) + 0.5))] / 1e3
        return {"p50": q(0.5), "p99": q(0.99), "max": xs[-1] / 1e3, "count": n}


def run_emulator(link: Link, opts: EmulatorOptions, *, stop: threading.Event | None = None,
                 now_ns: Callable[[], int] = time.monotonic_ns,
                 on_die: Callable[[], None] | None = None, firmware: RigFirmware | None = None,
                 stats: EmulatorStats | None = None,
                 log: Callable[[str], None] | None = None) -> int:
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
    tx = FaultyTx(link, opts, random.Random(opts.seed * 7919 + 1), now_ns())
    st.tx = tx
    period_ns = round(opts.period_s * 1e9)
    status_ns = round(opts.status_period_s * 1e9)

    def after(s: float | None) -> int | None:
        return None if s is None else round(s * 1e9)

    stall_ns, die_ns, end_ns = (after(opts.stall_after_s), after(opts.die_after_s),
                                after(opts.duration_s))
    reboot_ns, step_ns = after(opts.reboot_at_s), after(opts.clock_step_at_s)
    t0 = now_ns()
    next_tick = t0
    next_status = t0
    last_k = -1
    code = 0
    pairing = fw.pairing
    mask = link.seq_mask
    last_cmd_seq = -2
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
            run_ns = now - fw.started_ns if fw.started else -1  # since the first command
            if reboot_ns is not None and run_ns >= reboot_ns:  # silent, then boot
                stalled = stalled or run_ns < reboot_ns + REBOOT_S * 1e9
                if run_ns >= reboot_ns + REBOOT_S * 1e9:
                    fw.reboot(now)
                    reboot_ns = None
            if step_ns is not None and run_ns >= step_ns:
                fw.boot_ns -= round(opts.clock_step_s * 1e9)
                step_ns = None
            if now >= next_tick:
                # the rig's timer: tick k is due at t0 + k * period whatever the lateness
                # (a late wake takes the newest due tick; the ones it passed are overruns)
                k = (now - t0) // period_ns
                periods = k - last_k
                st.overruns += periods - 1
                last_k = k
                due_ns = t0 + k * period_ns
                was_armed = fw.armed
                tripped = fw.check_watchdog(now)
                if tripped and log is not None and fw.last_cmd_ns is not None:
                    log(f"watchdog tripped {(now - fw.last_cmd_ns) * 1e-6:.1f} ms after the "
                        f"last valid command ({'while armed' if was_armed else 'disarmed'});"
                        f" coil driven to {SAFE_U_V} V")
                sample = fw.tick(now, due_ns, periods)
                if sample is not None:
                    st.samples += 1
                    if not stalled:
                        tx.submit(link.encode_sample(sample), now)
                        pairing.sent(sample.seq, fw.t_sample_ns, now_ns())
                if tripped or due_ns >= next_status:
                    if not stalled:
                        status = fw.status(now, link.frames_bad)
                        tx.submit(link.encode_status(status), now)
                        timing = link.encode_timing(status)
                        if timing is not None:
                            tx.submit(timing, now)
                    if due_ns >= next_status:  # every status_period_s of the rig's time
                        next_status += ((due_ns - next_status) // status_ns + 1) * status_ns
                next_tick = t0 + (k + 1) * period_ns
            due = None if stalled else tx.flush(now)
            wake = next_tick if due is None else min(next_tick, due)
            timeout_s = max(0.0, (wake - now_ns()) / 1e9)
            if stalled:
                stop.wait(timeout_s)
                continue
            for msg in link.receive(timeout_s):
                t_rx = now_ns()
                if isinstance(msg, CommandMsg):
                    fw.on_command(msg, t_rx)
                    st.commands += 1
                    if msg.seq != last_cmd_seq + 1:
                        st.command_streams += 1
                    last_cmd_seq = msg.seq
                    if pairing.answer(msg.sample_seq, t_rx, mask):
                        j = st.latency_count % LATENCY_RING
                        st.latency_ns[j] = pairing.s2c_ns
                        st.age_ns[j] = pairing.age_ns
                        st.latency_count += 1
                else:
                    fw.on_config(msg)
                    ack = link.config_ack(msg.seq, fw.watchdog_ms)
                    if ack is not None:
                        tx.submit(ack, t_rx)
                    if log is not None:
                        log(f"config: watchdog {msg.watchdog_ms} ms")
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
    can_interface, can_channel : the CAN bus (node 1).
    """

    def __init__(self, opts: EmulatorOptions | None = None, *, transport: str = "serial",
                 can_interface: str = "virtual", can_channel: str = "maglev") -> None:
        if transport not in ("serial", "can"):
            raise ValueError(f"transport={transport!r}: expected 'serial' or 'can'")
        self.opts = opts or EmulatorOptions()
        self.transport = transport
        self._can_args = (can_interface, can_channel)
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
            self.link = CanBusLink(*self._can_args)
        self.firmware = RigFirmware(self.opts)
        self._thread = threading.Thread(
            target=run_emulator, args=(self.link, self.opts), name="rig-emulator", daemon=True,
            kwargs={"stop": self.stop_event, "firmware": self.firmware, "stats": self.stats})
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
