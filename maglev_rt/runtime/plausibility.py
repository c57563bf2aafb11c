"""Plausibility of the sensor reading against what the coil is doing.

Two tests, run once per fresh sample while the controller flies the sphere (the
supervisor's ``running`` and ``landing``); each returns a fault reason or ``""``.

**Stuck sensor.** A live sensor is never constant to the last bit for long: the paper's
0.01 V of noise is 20 LSB of the rig's 0.5 mV fixed point. A run of fresh readings
equal to the last bit is a stuck sensor when either

* it is ``stuck_samples`` long and the sensor was live before the freeze: it showed
  noise, not just motion (in the ``stuck_samples`` readings before it, at least a third
  of the steps of at least :data:`NOISE_STEP_V` reversed the direction of the previous
  one: white noise reverses about two steps in three, a sphere moving smoothly or
  through the LSBs of a noise-free sensor almost never), or
* it is 3 readings long or more and the linear model, fed the inputs applied in the last
  ``stuck_samples`` periods of the freeze (as deviations from the input at the freeze,
  from rest), predicts a motion of more than ``stuck_motion_v``: the coil pushed and the
  reading did not move. (The horizon is fixed: the model is open-loop unstable, so a
  prediction over the whole freeze would amplify any rounding of the input without bound.)

What neither test can see (a reading frozen where a noise-free loop holds the sphere):
docs/faults.md, "Limits, stated honestly".

**Implausible reading.** A steady-state Kalman filter on the linear model, with an input
disturbance state (which absorbs a constant model mismatch such as the paper's
``K x 0.9``), predicts each reading from the previous estimate and the applied input.
The innovation (measurement minus prediction) is small noise when the reading follows
the physics; its mean magnitude over ``implausible_window_samples`` samples beyond
``implausible_innovation_v`` is a reading the coil cannot explain (a sensor that drifts
off, or follows another signal such as pick-up). One innovation beyond
``implausible_jump_v`` faults at once: a reading that jumped (a sensor stuck at another
value), which the filter would otherwise absorb within a few samples while the
controller, misled, throws the sphere at the magnet. The filter advances by the time
between two samples (their ``t_ns``, in periods), so a skipped period or a lost sample is
predicted over the right interval; a gap longer than :data:`MAX_GAP_PERIODS` restarts the
test. The input is the one the rig reports applying (``Sample.u_applied_v``) where it
reports one, else the one written. (The innovations measured: docs/faults.md.) Per
sample: float arithmetic on attributes and lists made at setup (nothing accumulates).
"""

from __future__ import annotations

import numpy as np

from maglev_rt.config.schema import EstimatorConfig, SafetyConfig
from maglev_rt.control.estimator import KalmanEstimator
from maglev_rt.control.plant import LinearModel

#: A change between two readings of at least this much counts as sensor noise, V (a fifth
#: of the wire's 0.5 mV LSB; a noise-free simulation settling in its last bits is not live).
NOISE_STEP_V = 1e-4
#: Longest gap between two samples the innovation filter predicts across, periods.
MAX_GAP_PERIODS = 8
#: Random-walk step of the innovation filter's disturbance state per sample, V: fast enough
#: to absorb a model mismatch (K x 0.9) within a few periods.
DISTURBANCE_STD_V = 0.01


class PlausibilityMonitor:
    """The two tests of the module docstring.

    Parameters
    ----------
    model : the controller's linear model (``ad`` (2, 2), ``bd`` (2, 1), ``y_bar_v``,
        ``u_bar_v``).
    limits : the ``[safety]`` section (``stuck_*``, ``implausible_*``, and the envelope
        ``y_min_v``, ``y_max_v``: outside it the linear model is no yardstick, and the
        innovation is not counted).
    noise : the ``[estimator]`` section: the innovation filter's noise model.
    """

    def __init__(self, model: LinearModel, limits: SafetyConfig,
                 noise: EstimatorConfig) -> None:
        self.limits = limits
        self.period_s = float(model.period_s)
        self._period_ns = round(model.period_s * 1e9)
        ad = np.asarray(model.ad, float)
        bd = np.asarray(model.bd, float).reshape(-1)
        cd = np.asarray(model.cd, float).reshape(-1)
        n_st = limits.stuck_samples
        g = np.empty(n_st)  # impulse response C A^m B, m = 0 .. n_st - 1 (V per V)
        z = bd.copy()
        for m in range(n_st):
            g[m] = cd @ z
            z = ad @ z
        self._g_chrono = np.ascontiguousarray(g[::-1])  # oldest input first
        self._du = np.zeros(n_st)  # input deviations since the freeze, oldest first
        kf = KalmanEstimator(model, measurement_std_v=noise.measurement_std_v,
                             process_std_v_per_s2=noise.process_std_v_per_s2,
                             disturbance=True, disturbance_std_v=DISTURBANCE_STD_V)
        # the filter's matrices as Python floats (scalar arithmetic beats numpy at 3 x 3)
        self._f = [[float(v) for v in row] for row in kf.f]
        self._gv = [float(v) for v in kf.g]
        self._l = [float(v) for v in kf.gain]
        self._hv = [float(v) for v in kf.h[0]]
        self._y_bar = float(kf.y_bar_v)
        self._u_bar = float(kf.u_bar_v)
        # state: plain attributes (set by reset) and fixed-size lists; a value replaces the
        # previous one
        self._ring = [0.0] * limits.implausible_window_samples
        self._changes = [0] * limits.stuck_samples
        self.reset(float("nan"), self._u_bar)

    def reset(self, y_v: float, u_v: float) -> None:
        """Start over at ``y_v`` with ``u_v`` applied (the loop calls it when it takes off)."""
        # the filter state (deviations; a priori during a call)
        self._z0 = (y_v - self._y_bar) if y_v == y_v else 0.0
        self._z1 = self._z2 = 0.0
        self._y_last = float(y_v)
        self._u_freeze = float(u_v)
        self._d_last = self._motion = self._sum = 0.0
        self._t_last = -1  # t_ns of the previous sample (-1: none)
        self._frozen = self._live = self._n_changes = self._k = self._j = self._n = 0
        self._ring[:] = [0.0] * len(self._ring)
        self._changes[:] = [0] * len(self._changes)  # not known to be live until it shows noise

    def _advance(self, du: float) -> None:
        """The filter's prediction one period ahead with input deviation ``du``."""
        f, g = self._f, self._gv
        z0, z1, z2 = self._z0, self._z1, self._z2
        f0, f1, f2 = f
        self._z0 = f0[0] * z0 + f0[1] * z1 + f0[2] * z2 + g[0] * du
        self._z1 = f1[0] * z0 + f1[1] * z1 + f1[2] * z2 + g[1] * du
        self._z2 = f2[0] * z0 + f2[1] * z1 + f2[2] * z2 + g[2] * du

    def check(self, y_v: float, u_applied_prev_v: float, t_ns: int | None = None) -> str:
        """Judge one fresh, finite reading ``y_v`` (V) sampled at ``t_ns`` (``Sample.t_ns``;
        ``None``: one period after the previous one) after ``u_applied_prev_v`` (V) acted.
        Returns ``""`` or the fault reason."""
        lim = self.limits
        gap = 1
        if t_ns is not None:
            t_last = self._t_last
            if t_last >= 0:
                gap = (t_ns - t_last + self._period_ns // 2) // self._period_ns
            self._t_last = t_ns
        if gap > MAX_GAP_PERIODS:
            self.reset(y_v, u_applied_prev_v)
            self._t_last = -1 if t_ns is None else t_ns
            return ""
        du_bar = u_applied_prev_v - self._u_bar
        for _ in range(gap - 1):
            self._advance(du_bar)
        # --- stuck: frozen to the last bit
        n_st = lim.stuck_samples
        y_last = self._y_last
        frozen = self._frozen
        if y_v == y_last:
            if frozen == 0:
                self._live = 1 if 3 * self._n_changes >= n_st else 0
                self._u_freeze = u_applied_prev_v
                self._motion = 0.0
                self._du[:] = 0.0
            frozen += 1
            du = self._du
            du[:-1] = du[1:]
            du[-1] = u_applied_prev_v - self._u_freeze
            m = abs(float(du @ self._g_chrono))
            if m > self._motion:
                self._motion = m
            changed = 0
        else:
            d = y_v - y_last
            changed = 0
            if d >= NOISE_STEP_V or d <= -NOISE_STEP_V:
                changed = 1 if d * self._d_last < 0.0 else 0  # a reversal: noise
                self._d_last = d
            frozen = 0
        self._frozen = frozen
        k = self._k
        changes = self._changes
        self._n_changes += changed - changes[k]
        changes[k] = changed
        self._k = (k + 1) % n_st
        self._y_last = y_v
        reason = ""
        live = bool(self._live)
        motion = self._motion
        if (frozen + 1 >= n_st and live) or (frozen >= 2 and motion > lim.stuck_motion_v):
            why = ("the sensor was live before" if live else
                   f"the applied input should have moved it {motion:.3f} V")
            reason = (f"stuck sensor: y={y_v:.4f} V unchanged to the last bit for "
                      f"{frozen + 1} samples ({(frozen + 1) * self.period_s:.3f} s); {why}")
        # --- implausible: mean innovation of the model-based filter
        self._advance(du_bar)  # the a-priori state
        h, gain = self._hv, self._l
        e = y_v - self._y_bar - (h[0] * self._z0 + h[1] * self._z1 + h[2] * self._z2)
        self._z0 += gain[0] * e
        self._z1 += gain[1] * e
        self._z2 += gain[2] * e
        w = lim.implausible_window_samples
        j = self._j
        a = e if e >= 0.0 else -e
        if not lim.y_min_v <= y_v <= lim.y_max_v:
            a = 0.0
        ring = self._ring
        self._sum += a - ring[j]
        ring[j] = a
        self._j = (j + 1) % w
        if self._n < w:
            self._n += 1
        total = self._sum
        if not reason and a > lim.implausible_jump_v:
            reason = (f"implausible reading: y={y_v:.4f} V jumped {e:+.3f} V from the model's"
                      f" prediction in one sample (limit {lim.implausible_jump_v} V)")
        if not reason and self._n >= w and total > lim.implausible_innovation_v * w:
            reason = (f"implausible reading: y={y_v:.4f} V, the model's prediction from the"
                      f" applied input is off by {total / w:.3f} V on average over {w}"
                      f" samples (limit {lim.implausible_innovation_v} V)")
        return reason
