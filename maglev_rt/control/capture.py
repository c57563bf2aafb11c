"""Lift-off and capture: the sphere from rest on its support into the MPC's envelope.

The MPC's model is linear around ``y_bar`` (section 3); on its support the sphere is far
from it (on the simulated rig ``y = 2.5 V``, a 30.4 mm gap against 22.8 mm at 0 V), outside
the envelope the supervisor allows the MPC, and it does not move at all until the magnet
pulls harder than gravity. The capture law therefore uses the nonlinear model, eq. (3),
``y'' = gamma g - K i^2 gamma^3 / (m (y - y0)^2)``, directly: it asks for an acceleration
``a*`` and applies the current that makes it at the measured gap (exact input-output
linearisation),

    ``i = (y - y0) sqrt((gamma g - a*) m / (K gamma^3))``,  ``u = (i - i0) / rho_i``,

with ``a*`` a PID of the error to a reference ramp, all three closed-loop poles at
``-p`` (``p = bandwidth_rad_per_s``):

    ``a* = -3p (ydot - rdot) - 3p^2 (y - r) - p^3 q``,  ``q = sum (y - r) T``.

The integral ``q`` absorbs a wrong ``K`` (a plant 10 % weaker than the model needs 5 %
more current); it moves only on :meth:`CaptureLaw.integrate`, which the loop calls only
when the limiter did not hold the input and the sphere has left its support (before
lift-off the error grows by construction: integrating it would be wind-up). While the
sphere rests on the support the growing error raises the current until it lifts off.

The supervisor ramps the reference and decides the hand-over to the MPC (at the first
reference value, settled); this module is only the law. numpy-free float arithmetic,
allocation-free per step.
"""

from __future__ import annotations

import math

from maglev_rt.control.plant import PlantParams

#: The sphere has left its support once it is this far above its resting reading, V
#: (five times the paper's 0.01 V sensor noise).
LIFT_OFF_V = 0.05


class CaptureLaw:
    """Feedback-linearising PID for lift-off and capture (module docstring).

    Parameters
    ----------
    params : the rig's nominal physical parameters (those of the controller's model).
    period_s : sample period T, s.
    bandwidth_rad_per_s : ``p``, the closed-loop poles at ``-p``, rad/s (> 0).

    Attributes
    ----------
    u_cmd_v : the last command, V (before the actuator limits).
    lifted : whether the sphere has left its support since :meth:`reset`.
    """

    def __init__(self, params: PlantParams, period_s: float,
                 bandwidth_rad_per_s: float = 20.0) -> None:
        if not bandwidth_rad_per_s > 0.0:
            raise ValueError(f"bandwidth_rad_per_s={bandwidth_rad_per_s} must be > 0")
        p = bandwidth_rad_per_s
        self.kd = 3.0 * p
        self.kp = 3.0 * p * p
        self.ki = p * p * p
        self.period_s = period_s
        self._cg = params.gamma_v_per_m * params.g_m_per_s2
        self._inv_ck = params.m_kg / (params.k_n_m2_per_a2 * params.gamma_v_per_m**3)
        self._y0 = params.y0_v
        self._i0 = params.i0_a
        self._rho = params.rho_i_a_per_v
        self._q = 0.0
        self._e = 0.0
        self._y_rest_v = math.inf
        self.lifted = False
        self.u_cmd_v = 0.0

    def reset(self, y_rest_v: float) -> None:
        """Start a capture from rest at ``y_rest_v`` (V): integral cleared, not lifted."""
        self._q = 0.0
        self._e = 0.0
        self._y_rest_v = y_rest_v
        self.lifted = False

    def step(self, y_v: float, ydot_v_per_s: float, r_v: float, rdot_v_per_s: float) -> float:
        """The coil voltage for this sample (V), tracking ``r_v`` moving at ``rdot_v_per_s``."""
        e = y_v - r_v
        self._e = e
        if not self.lifted and y_v <= self._y_rest_v - LIFT_OFF_V:
            self.lifted = True
        a = -self.kd * (ydot_v_per_s - rdot_v_per_s) - self.kp * e - self.ki * self._q
        gap = y_v - self._y0
        i2 = (self._cg - a) * self._inv_ck
        i = gap * math.sqrt(i2) if i2 > 0.0 and gap > 0.0 else 0.0
        self.u_cmd_v = (i - self._i0) / self._rho
        return self.u_cmd_v

    def integrate(self) -> None:
        """Integrate the last step's error (the caller applies the anti-windup rule)."""
        if self.lifted:
            self._q += self._e * self.period_s
