"""What the rig itself reports, held against what the daemon believes.

Once per fresh sample (``starting``, ``running``, ``landing``), :meth:`RigMonitor.check`
returns a fault reason or ``""``:

* **Sample age**: ``now - Sample.t_ns`` (for a rig link the rig's sampling time mapped to
  the host's clock, :mod:`hal.rig_link`) above ``max_sample_age_s`` for
  ``age_samples`` samples in a row: ``sample age: ...``. Every backend fills ``t_ns``, so
  this also catches a simulated ``"delay"`` fault.
* **Watchdog**: the rig reports its watchdog tripped (latched) after it was armed in
  this session: ``rig watchdog tripped: ...`` at the first such sample.
* **Not armed**: the daemon arms the rig with every command, yet the rig reports it is
  not armed for ``mismatch_samples`` samples in a row (another host disarmed it, the rig
  rebooted, ...): ``rig not armed: ...``.
* **Applied input**: the input the rig reports applying is farther than ``u_tolerance_v``
  from every input written in the last three periods (the command reaches the rig one
  period or so after it was written, and the driver slews toward it) for
  ``mismatch_samples`` samples in a row: ``rig applies another input: ...``.

Devices that do not report the rig's side (``Sample.rig_flags == -1``: the simulated rig,
a DAQ card) are judged on the age only. Per sample: comparisons and integer counters.
"""

from __future__ import annotations

import math

from hal.base import RIG_ARMED, RIG_WATCHDOG, Sample


class RigMonitor:
    """The checks of the module docstring.

    Parameters
    ----------
    max_sample_age_s : oldest acceptable sample, s.
    age_samples : consecutive old samples that make a fault.
    u_tolerance_v : largest reported-versus-written input difference, V.
    mismatch_samples : consecutive samples of a mismatch (input or not armed) that make a
        fault.
    """

    def __init__(self, max_sample_age_s: float, age_samples: int, u_tolerance_v: float,
                 mismatch_samples: int) -> None:
        self.limit_age_ns = round(max_sample_age_s * 1e9)
        self.age_samples = int(age_samples)
        self.u_tolerance_v = float(u_tolerance_v)
        self.mismatch_samples = int(mismatch_samples)
        self._old = 0
        self._not_armed = 0
        self._off = 0
        self._armed_seen = False
        self._u1 = self._u2 = self._u3 = math.nan
        #: the newest sample's age, and the largest seen, ns (diagnostics, the summary)
        self.age_ns = 0
        self.max_age_ns = 0

    def wrote(self, u_v: float) -> None:
        """The loop wrote ``u_v`` (V) to the device this cycle."""
        self._u3 = self._u2
        self._u2 = self._u1
        self._u1 = u_v

    def check(self, s: Sample, now_ns: int) -> str:
        """Judge one fresh sample read at ``now_ns``; ``""`` or the fault reason."""
        age = now_ns - s.t_ns
        self.age_ns = age
        if age > self.max_age_ns:
            self.max_age_ns = age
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
        u1, u2, u3 = self._u1, self._u2, self._u3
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
