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
  from every input the rig may legitimately be applying, for ``rig_mismatch_samples``
  samples in a row: ``rig applies another input: ...``. It may be applying any input
  written in the last three periods (the command reaches the rig one period or so after
  it was written), or be on its way toward them: its driver slews at ``slew_v_per_s``
  (docs/serial-protocol.md, sections 1 and 4a), so when the daemon writes faster than
  that (a late sample gives the loop a stale cycle and, at its arrival, another one: two
  full slew steps in one rig period) the rig lags the ramp for as long as it lasts. The
  allowance is two slew-limited models of the driver, started where the rig reports it at
  arming, moved once per sample by ``slew_v_per_s`` times the rig's time since the last
  sample (its ``seq`` step times ``period_s``: the rig's own timer) toward the lowest and
  the highest of the last four inputs written (the last one, and the three before the
  previous sample); a driver that follows the daemon's commands, each reaching it within
  about three periods, stays between them (a rate limiter preserves order), one that
  applies something else leaves them.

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
    period_s : the rig's sample period, s (one ``seq`` step of its timer).
    slew_v_per_s : the rig driver's slew rate, V/s (``rig.slew_v_per_s``).
    """

    def __init__(self, limits: SafetyConfig, period_s: float, slew_v_per_s: float) -> None:
        self.limit_age_ns = round(limits.max_sample_age_s * 1e9)
        self.age_samples = limits.bad_sensor_samples
        self.u_tolerance_v = limits.rig_u_tolerance_v
        self.mismatch_samples = limits.rig_mismatch_samples
        self._old = 0
        self._not_armed = 0
        self._off = 0
        self._armed_seen = False
        self.step_v = slew_v_per_s * period_s  # the driver's largest move per rig period
        # the last four inputs written, newest first (an array: no float object survives)
        self._u = np.full(4, np.nan)
        # the slew-limited models (lowest, highest driver output allowed; NaN: not armed yet)
        self._m = np.full(2, np.nan)
        self._seq = np.zeros(1, dtype=np.int64)  # the rig's seq at the models' last move
        self._max_age = np.zeros(1, dtype=np.int64)  # the largest sample age seen, ns

    @property
    def max_age_ns(self) -> int:
        """The largest sample age seen, ns (the summary)."""
        return int(self._max_age[0])

    def wrote(self, u_v: float) -> None:
        """The loop wrote ``u_v`` (V) to the device this cycle."""
        u = self._u
        u[3] = u[2]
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
        u = s.u_applied_v
        m = self._m
        if not flags & RIG_ARMED:
            m[0] = m[1] = u  # the rig applies its own value: the models restart from there
            self._seq[0] = s.seq
            self._not_armed += 1
            if self._not_armed >= self.mismatch_samples:
                was = "after it was armed" if self._armed_seen else "since the start"
                return (f"rig not armed: the rig reports it is not applying the commands "
                        f"({self._not_armed} samples in a row, {was}; flags 0x{flags:02x})")
            return ""
        self._not_armed = 0
        self._armed_seen = True
        if m[0] != m[0]:  # no model yet (or the rig reported no input): start it here
            m[0] = m[1] = u
            self._seq[0] = s.seq
        w = self._u
        u1 = float(w[0])
        if u1 != u1:  # nothing written yet
            return ""
        # the band of the last three written (NaN: not written yet) ...
        lo, hi = u1, u1
        for j in (1, 2):
            x = float(w[j])
            if x == x:
                lo, hi = min(lo, x), max(hi, x)
        # ... and the models' move toward the last four since the last sample
        lt, ut = lo, hi
        x = float(w[3])
        if x == x:
            lt, ut = min(lt, x), max(ut, x)
        steps = s.seq - int(self._seq[0])
        self._seq[0] = s.seq
        step = self.step_v * steps if steps > 0 else 0.0
        m_lo, m_hi = float(m[0]), float(m[1])
        if m_lo == m_lo:
            m_lo = lt if abs(lt - m_lo) <= step else (m_lo + step if lt > m_lo else m_lo - step)
            m_hi = ut if abs(ut - m_hi) <= step else (m_hi + step if ut > m_hi else m_hi - step)
            m[0] = m_lo
            m[1] = m_hi
            lo, hi = min(lo, m_lo), max(hi, m_hi)
        tol = self.u_tolerance_v
        lo -= tol
        hi += tol
        if not lo <= u <= hi:  # also NaN
            self._off += 1
            if self._off >= self.mismatch_samples:
                return (f"rig applies another input: u_applied={u:.3f} V reported, "
                        f"{u1:.3f} V written, {lo:.3f} to {hi:.3f} V allowed (the inputs "
                        f"written, the rig's slew toward them and the tolerance {tol} V) "
                        f"for {self._off} samples")
        else:
            self._off = 0
        return ""
