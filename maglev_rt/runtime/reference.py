"""The reference: a profile of steps in time, overridden by runtime setpoint commands."""

from __future__ import annotations

import math
from collections.abc import Sequence


class Reference:
    """Piecewise-constant reference ``r(t)``.

    Parameters
    ----------
    steps : ``(t_s, r_v)`` pairs, ``t_s`` strictly increasing from >= 0; before the first
        step the reference is the first value.
    repeat : restart the profile after its last step (period = last ``t_s``, needs > 0).

    A setpoint command (:meth:`command`, from another thread) overrides the profile from
    the next cycle on; the profile does not resume.
    """

    def __init__(self, steps: Sequence[tuple[float, float]], repeat: bool = False) -> None:
        if not steps:
            raise ValueError("reference profile needs at least one step")
        self.times_s = [float(t) for t, _ in steps]
        self.values_v = [float(r) for _, r in steps]
        self.repeat = repeat and self.times_s[-1] > 0.0
        self._i = 0
        self._cycle_s = self.times_s[-1]
        self.override_v = math.nan  # written by the control-socket thread

    def command(self, r_v: float) -> None:
        """Set a new setpoint (already validated by the caller)."""
        self.override_v = r_v

    def value(self, t_s: float) -> float:
        """Reference at ``t_s`` (called with non-decreasing times; no allocation)."""
        o = self.override_v
        if o == o:  # not NaN
            return o
        if self.repeat:
            t_s = t_s % self._cycle_s
            if t_s < self.times_s[self._i]:
                self._i = 0
        times = self.times_s
        i = self._i
        while i + 1 < len(times) and t_s >= times[i + 1]:
            i += 1
        self._i = i
        return self.values_v[i]
