"""The rig's firmware logic: options, watchdog, command and config application,
SAMPLE/STATUS, and the pairing of each COMMAND with the SAMPLE it names."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

from hal.base import STATUS_INVALID, STATUS_STALE, HalReadError, HalWriteError, Sample
from hal.protocol import (
    FLAG_ARMED,
    FLAG_CMD_ARM,
    FLAG_CMD_CLEAR_WATCHDOG,
    FLAG_SENSOR_FAULT,
    FLAG_WATCHDOG,
    SAFE_U_V,
    VOLT_MAX_V,
    CommandMsg,
    ConfigMsg,
    SampleMsg,
    StatusMsg,
    clip_volts,
)
from hal.sim import FAULT_KINDS, SimRig
from maglev_rt.control.plant import PlantParams

#: Firmware version the emulator reports in STATUS.
FW_VERSION = (2, 0)
#: Models of the rig -> host byte stream (``--link``; :class:`hal.emulator.links.LinkModel`).
LINK_MODELS = ("ideal", "uart", "ftdi16", "ftdi1", "usb-fs")
#: Exit status of ``--die-after-s``.
EXIT_DIED = 3
#: The emulated rig's coil driver and sensor, fixed in its firmware (the paper's rig,
#: section 2; the sensor's range is the wire's).
RIG_HARDWARE: dict[str, Any] = {"actuator": "continuous-slew", "u_min_v": -3.0, "u_max_v": 5.0,
                                "slew_v_per_s": 50.0, "sensor_min_v": -VOLT_MAX_V,
                                "sensor_max_v": VOLT_MAX_V, "max_step_s": 0.0005}
#: Samples the rig remembers for pairing commands with them (80 ms at 5 ms).
PAIR_HISTORY = 16
#: How long a reboot (``reboot_at_s``) keeps the rig silent, s (the issue's rig: 7-14 ms).
REBOOT_S = 0.01


class AnswerPairing:
    """The rig's side of "every command names its sample" (``docs/serial-protocol.md``,
    section 4a: 0 ignored, then duplicate, reordered, stale, paired, in that order).

    :meth:`sent` records the last :data:`PAIR_HISTORY` SAMPLEs' sampling and send instants;
    :meth:`answer` counts a valid COMMAND's ``sample_seq`` (compared in the link's wire
    width, ``mask``) and, when paired, its latency and sample age (ns, the rig's clock).
    """

    def __init__(self) -> None:
        self._seq = [-1] * PAIR_HISTORY
        self._t_sampled = [0] * PAIR_HISTORY
        self._t_sent = [0] * PAIR_HISTORY
        self.newest = 0
        self._last: int | None = None
        self.paired = 0
        self.duplicate = 0
        self.stale = 0
        self.reordered = 0
        #: The last paired command's latency and sample age, ns (0 before any).
        self.s2c_ns = 0
        self.age_ns = 0

    def sent(self, seq: int, t_sampled_ns: int, t_sent_ns: int) -> None:
        """SAMPLE ``seq`` (the rig's full counter) sampled and sent at these instants."""
        i = seq % PAIR_HISTORY
        self._seq[i] = seq
        self._t_sampled[i] = t_sampled_ns
        self._t_sent[i] = t_sent_ns
        self.newest = seq

    def answer(self, s: int, t_ns: int, mask: int) -> bool:
        """Count a COMMAND naming sample ``s`` received at ``t_ns``; True if paired."""
        if s == 0:
            return False
        last = self._last
        if last is not None:
            if s == last:
                self.duplicate += 1
                return False
            if (s - last) & mask > mask >> 1:
                self.reordered += 1
                return False
        d = (self.newest - s) & mask
        i = (self.newest - d) % PAIR_HISTORY
        if d >= PAIR_HISTORY or self._seq[i] & mask != s:
            self.stale += 1  # no such sample remembered: not paired, not the new "last"
            return False
        self._last = s
        if d:
            self.stale += 1
        self.s2c_ns = t_ns - self._t_sent[i]
        self.age_ns = t_ns - self._t_sampled[i]
        self.paired += 1
        return True


@dataclasses.dataclass
class EmulatorOptions:
    """Everything the emulated rig is configured with: the ``maglev-rt emulate`` flags of
    the same names (``--help`` says what each does; ``hold_until_command`` is
    ``--no-hold``'s opposite). Times are s (``None``: never), voltages V; the knobs and what
    each ``sensor_fault`` (:data:`hal.sim.FAULT_KINDS`) looks like on the wire:
    docs/serial-protocol.md, section 7. In a thread, ``die_after_s`` closes the link and
    :func:`run_emulator` returns :data:`EXIT_DIED`.
    """

    period_s: float = 0.005
    watchdog_s: float = 0.05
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
    initial_y_v: float | None = None
    initial_u_v: float | None = None
    floor_y_v: float = 2.5
    hold_until_command: bool = True
    disarm_after_s: float | None = None
    reboot_at_s: float | None = None
    clock_step_at_s: float | None = None
    clock_step_s: float = -3.0
    sensor_fault: str | None = None
    fault_after_s: float = 1.0
    fault_duration_s: float | None = None
    fault_value_v: float | None = None
    fault_delay_s: float = 0.02
    link: str = "ideal"
    baudrate: int = 1_000_000

    @property
    def boot_y_v(self) -> float:
        """Where the sphere is at boot, V: ``initial_y_v``, or (``None``, the default) on
        its support at ``floor_y_v`` with the coil off (docs/serial-protocol.md, section 7)."""
        return self.floor_y_v if self.initial_y_v is None else self.initial_y_v

    def problems(self) -> list[str]:
        """Every invalid option, as a message naming it (empty when all are valid)."""
        out = []
        for name in ("period_s", "watchdog_s", "status_period_s", "k_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                out.append(f"{name}={v} must be > 0")
        for name in ("corrupt_rate", "drop_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                out.append(f"{name}={v} must be within [0, 1]")
        for name in ("noise_std_v", "delay_s", "fault_after_s", "stall_after_s", "die_after_s",
                     "duration_s", "disarm_after_s", "reboot_at_s", "clock_step_at_s"):
            v = getattr(self, name)
            if v is not None and not v >= 0.0:
                out.append(f"{name}={v} must be >= 0")
        if self.sensor_fault is not None and self.sensor_fault not in FAULT_KINDS:
            out.append(f"sensor_fault={self.sensor_fault!r}: expected one of "
                       f"{', '.join(FAULT_KINDS)}")
        if self.fault_duration_s is not None and not self.fault_duration_s > 0.0:
            out.append(f"fault_duration_s={self.fault_duration_s} must be > 0")
        if self.link not in LINK_MODELS:
            out.append(f"link={self.link!r}: expected one of {', '.join(LINK_MODELS)}")
        if not self.baudrate > 0:
            out.append(f"baudrate={self.baudrate} must be > 0")
        if not 0.0 < self.fault_delay_s <= 1.0:
            out.append(f"fault_delay_s={self.fault_delay_s} must be within (0, 1]")
        return out


class RigFirmware:
    """The rig's firmware logic, transport-free: commands in, samples and status out.

    Parameters
    ----------
    opts : emulator options.
    now_ns : clock (monotonic ns); the simulated rig integrates on it.
    params : plant parameters (default :class:`maglev_rt.control.plant.PlantParams`).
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
            initial_y_v=opts.boot_y_v, initial_u_v=opts.initial_u_v,
            floor_y_v=opts.floor_y_v, **RIG_HARDWARE,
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
        self.driver_errors = 0
        self.disabled = False
        #: The pairing of commands with samples (the runner feeds it).
        self.pairing = AnswerPairing()
        #: The sampling instant of the newest SAMPLE (ns, ``now_ns``'s clock).
        self.t_sample_ns = 0
        self._disarm_ns = (None if opts.disarm_after_s is None
                           else self.boot_ns + round(opts.disarm_after_s * 1e9))

    def reboot(self, t_ns: int) -> None:
        """Start over at ``t_ns`` as from power-on (``reboot_at_s``); the physics goes on."""
        self.boot_ns, self.seq, self.status_seq, self.commands_ok = t_ns, 0, 0, 0
        self.armed = self.tripped = False
        self.last_cmd_ns, self.last_cmd_seq, self.watchdog_trips = None, 0, 0
        self._watchdog_ns = round(self.opts.watchdog_s * 1e9)
        if self.started:
            self._drive(self.initial_u_v)

    def _start(self) -> None:
        self.sim.open()
        self.started = True
        self.started_ns = self._now_ns()
        o = self.opts
        if o.sensor_fault is not None:
            per = o.period_s
            self.sim.inject_fault(
                o.sensor_fault, after_reads=round(o.fault_after_s / per),
                count=None if o.fault_duration_s is None else max(1, round(o.fault_duration_s
                                                                            / per)),
                value_v=o.fault_value_v,
                delay_s=o.fault_delay_s if o.sensor_fault == "delay" else None)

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
        if self.disabled:
            return
        if self.tripped:
            if not cmd.flags & FLAG_CMD_CLEAR_WATCHDOG:
                return
            self.tripped = False
        if cmd.flags & FLAG_CMD_ARM:
            self.armed = True
            self._drive(cmd.u_v)
        else:
            self.armed = False
            self._drive(SAFE_U_V)

    def _drive(self, u_v: float) -> None:
        """Command the driver; an injected ``write_error`` leaves its input as it was."""
        try:
            self.sim.write(u_v)
        except HalWriteError:
            self.driver_errors += 1

    def on_config(self, cfg: ConfigMsg) -> None:
        """Apply one valid CONFIG: enforce its watchdog time from now on (reported in
        STATUS ``watchdog_ms``)."""
        self._watchdog_ns = cfg.watchdog_ms * 1_000_000

    @property
    def watchdog_ms(self) -> int:
        """The watchdog time enforced now, ms (``--watchdog-s`` until a CONFIG sets it)."""
        return min(round(self._watchdog_ns / 1e6), 0xFFFF)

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
        self._drive(SAFE_U_V)
        return True

    def tick(self, t_ns: int, due_ns: int | None = None, periods: int = 1) -> SampleMsg | None:
        """Take the sample due at ``due_ns`` (default ``t_ns``), read at ``t_ns`` (the
        simulated rig reads its own clock); ``None`` when an injected ``stale`` fault
        swallows it.

        The rig's timer never skips: the SAMPLE carries its scheduled instant as ``t_us``
        and ``seq`` advances by ``periods``, the periods elapsed since the last tick (more
        than 1 when the emulator was descheduled past whole periods: those samples are
        never taken, as a rig would have taken them, and the host counts them lost).
        """
        due = t_ns if due_ns is None else due_ns
        self.check_watchdog(t_ns)
        if self._disarm_ns is not None and t_ns >= self._disarm_ns and not self.disabled:
            self.disabled = True
            self.armed = False
            if self.started:
                self._drive(SAFE_U_V)
        flags = self.flags
        t_sample_ns = due
        if self.started:
            s = self._sample
            try:
                self.sim.read(s)
            except HalReadError:
                s.status = STATUS_INVALID
            if s.status == STATUS_STALE:
                return None
            if s.status == STATUS_INVALID or not math.isfinite(s.y_v):
                flags |= FLAG_SENSOR_FAULT
            y_v = s.y_v
            u_v = self.sim.u_applied_v
            t_sample_ns = due - max(0, t_ns - s.t_ns)  # a "delay" fault's age kept
        else:
            y_v = self.opts.boot_y_v
            u_v = self.initial_u_v
        self.seq += periods
        self.t_sample_ns = t_sample_ns
        t_us = (t_sample_ns - self.boot_ns) // 1000 & 0xFFFFFFFF
        return SampleMsg(self.seq, t_us, clip_volts(y_v), clip_volts(u_v), flags)

    def status(self, t_ns: int, frames_bad: int) -> StatusMsg:
        """A STATUS message for ``t_ns`` (with the pairing report)."""
        self.status_seq += 1
        p = self.pairing
        return StatusMsg(
            self.status_seq, (t_ns - self.boot_ns) // 1_000_000 & 0xFFFFFFFF, *FW_VERSION,
            self.flags, self.watchdog_ms, self.watchdog_trips,
            self.commands_ok, frames_bad, self.last_cmd_seq, p.s2c_ns // 1000,
            p.age_ns // 1000, p.duplicate, p.stale, p.reordered,
        )
