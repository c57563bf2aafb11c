"""Actuator limits applied to every voltage the daemon writes, whatever produced it: the
coil driver's range and slew rate (paper, section 2), per sample, on the host side."""

from __future__ import annotations

import math

from maglev_rt.config.schema import RigConfig


class ActuatorLimiter:
    """Saturation and per-sample slew limiting, applied in that order of priority.

    Parameters
    ----------
    rig : the ``[rig]`` section: saturation ``u_min_v``, ``u_max_v`` (V) and the largest
        rate of change ``slew_v_per_s`` (V/s).
    period_s : sample period, s; the largest step per write is ``slew_v_per_s * period_s``.
    u_initial_v : the value the driver holds before the first write, V (clipped).

    Attributes
    ----------
    u_v : the last value let through (what was written), V.
    held : whether the limits held the last value: it is at a saturation limit, moved by
        the full slew step, or differs from the request (the anti-windup's "held" test).
    """

    def __init__(self, rig: RigConfig, period_s: float, u_initial_v: float) -> None:
        self.u_min_v = rig.u_min_v
        self.u_max_v = rig.u_max_v
        self.step_v = rig.slew_v_per_s * period_s
        self.u_v = min(max(u_initial_v, rig.u_min_v), rig.u_max_v)
        self.held = False
        self._step_tol_v = self.step_v * (1.0 - 1e-9)

    def limit(self, u_request_v: float) -> float:
        """Return (and remember) the value to write for ``u_request_v`` (NaN: the last)."""
        if not math.isfinite(u_request_v):
            self.held = True
            return self.u_v
        last = self.u_v
        lo = last - self.step_v
        hi = last + self.step_v
        u = lo if u_request_v < lo else (hi if u_request_v > hi else u_request_v)
        if u <= self.u_min_v:
            u = self.u_min_v
            self.held = True
        elif u >= self.u_max_v:
            u = self.u_max_v
            self.held = True
        else:
            self.held = u != u_request_v or abs(u - last) >= self._step_tol_v
        self.u_v = u
        return u
