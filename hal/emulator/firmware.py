"""The rig's firmware logic: options, watchdog, command and config application,
SAMPLE/STATUS."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

from hal.base import Sample
from hal.protocol import (
    FLAG_ARMED,
    FLAG_CMD_ARM,
    FLAG_CMD_CLEAR_WATCHDOG,
    FLAG_WATCHDOG,
    SAFE_U_V,
    CommandMsg,
    ConfigMsg,
    SampleMsg,
    StatusMsg,
    clip_volts,
)
from hal.sim import SimRig
from maglev_rt.control.plant import PlantParams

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
    initial_y_v, initial_u_v : initial sensor voltage and coil input (None: u_bar, or the
        coil off (-3 V) when ``initial_y_v == floor_y_v``: the sphere on its support).
    floor_y_v : sensor voltage with the sphere resting on its support (the largest gap).
    hold_until_command : start the physics at the first valid command.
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
    initial_y_v: float = 0.0
    initial_u_v: float | None = None
    floor_y_v: float = 2.5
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
            initial_y_v=opts.initial_y_v, initial_u_v=opts.initial_u_v,
            floor_y_v=opts.floor_y_v,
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
        self.configs_ok = 0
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

    def on_config(self, cfg: ConfigMsg) -> None:
        """Apply one valid CONFIG: enforce its watchdog time from now on (reported in
        STATUS ``watchdog_ms``)."""
        self.configs_ok += 1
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
            self.flags, self.watchdog_ms, self.watchdog_trips,
            self.commands_ok, frames_bad, self.last_cmd_seq,
        )
