"""What the rig itself reports, held against what the daemon believes.

Once per fresh sample (``starting``, ``running``, ``landing``), :meth:`RigMonitor.check`
returns a fault reason or ``""``:

* **Sample age**: ``now - Sample.t_ns`` (for a rig link the rig's sampling time mapped to
  the host's clock, :mod:`hal.rig_link`) above ``max_sample_age_s`` for
  ``bad_sensor_samples`` samples in a row: ``sample age: ...``. Every backend fills ``t_ns``, so
  this also catches a simulated ``"delay"`` fault.
* **Watchdog**: the rig reports its watchdog tripped (latched) after it was armed in
  this session: ``rig watchdog tripped: ...`` at the first such sample.
* **Not armed**: the daemon arms the rig with every command, yet the rig reports it is
  not armed for ``rig_mismatch_samples`` samples in a row (another host disarmed it, the rig
  rebooted, ...): ``rig not armed: ...``.
* **Applied input**: the input the rig reports applying is farther than ``rig_u_tolerance_v``
  from every input written in the last three periods (the command reaches the rig one
  period or so after it was written, and the driver slews toward it) for
  ``rig_mismatch_samples`` samples in a row: ``rig applies another input: ...``.

Devices that do not report the rig's side (``Sample.rig_flags == -1``: the simulated rig,
a DAQ card) are judged on the age only. Per sample: comparisons and integer counters.
"""

from __future__ import annotations

import numpy as np

from hal.base import RIG_ARMED, RIG_WATCHDOG, Sample
from maglev_rt.config.schema import SafetyConfig


class RigMonitor:
    """The checks of the module docstring.

    Parameters
    ----------
    limits : the ``[safety]`` section (``max_sample_age_s``, ``bad_sensor_samples``,
        ``rig_u_tolerance_v``, ``rig_mismatch_samples``: the module docstring).
    """

    def __init__(self, limits: SafetyConfig) -> None:
        self.limit_age_ns = round(limits.max_sample_age_s * 1e9)
        self.age_samples = limits.bad_sensor_samples
        self.u_tolerance_v = limits.rig_u_tolerance_v
        self.mismatch_samples = limits.rig_mismatch_samples
        self._old = 0
        self._not_armed = 0
        self._off = 0
        self._armed_seen = False
        # the last three inputs written, newest first (an array: no float object survives)
        self._u = np.full(3, np.nan)
        self._max_age = np.zeros(1, dtype=np.int64)  # the largest sample age seen, ns

    @property
    def max_age_ns(self) -> int:
        """The largest sample age seen, ns (the summary)."""
        return int(self._max_age[0])

    def wrote(self, u_v: float) -> None:
        """The loop wrote ``u_v`` (V) to the device this cycle."""
        u = self._u
        u[2] = u[1]
        u[1] = u[0]
        u[0] = u_v

    def check(self, s: Sample, now_ns: int) -> str:
        """Judge one fresh sample read at ``now_ns``; ``""`` or the fault reason."""
        age = now_ns - s.t_ns
        if age > self._max_age[0]:
            self._max_age[0] = age
        if age > self.limit_age_ns:
            self._old += 1
            if self._old >= self.age_samples:
                return (f"sample age: {age * 1e-6:.1f} ms old when used (limit "
                        f"{self.limit_age_ns * 1e-6:.1f} ms) for {self._old} samples in a row")
        else:
            self._old = 0
        flags = s.rig_flags
        if flags < 0:
            return ""
        if flags & RIG_WATCHDOG and self._armed_seen:
            return ("rig watchdog tripped: the rig reports its watchdog latched (no valid"
                    " command in time); it holds the coil at its safe value")
        if not flags & RIG_ARMED:
            self._not_armed += 1
            if self._not_armed >= self.mismatch_samples:
                was = "after it was armed" if self._armed_seen else "since the start"
                return (f"rig not armed: the rig reports it is not applying the commands "
                        f"({self._not_armed} samples in a row, {was}; flags 0x{flags:02x})")
            return ""
        self._not_armed = 0
        self._armed_seen = True
        u = s.u_applied_v
        u1, u2, u3 = float(self._u[0]), float(self._u[1]), float(self._u[2])
        if u1 != u1:  # nothing written yet
            return ""
        lo, hi = u1, u1
        if u2 == u2:
            lo, hi = min(lo, u2), max(hi, u2)
        if u3 == u3:
            lo, hi = min(lo, u3), max(hi, u3)
        tol = self.u_tolerance_v
        if not lo - tol <= u <= hi + tol:  # also NaN
            self._off += 1
            if self._off >= self.mismatch_samples:
                return (f"rig applies another input: u_applied={u:.3f} V reported, "
                        f"{u1:.3f} V written (tolerance {tol} V) for {self._off} samples")
        else:
            self._off = 0
        return ""
