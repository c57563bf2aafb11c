"""State estimation: the sphere's speed (and an input disturbance) from the position sensor.

One small interface, :class:`Estimator`, two implementations:

* :class:`DerivativeEstimator`: the paper's numerical derivative (section 5.4),
  ``dy/dt ~ (y_k - y_{k-1}) / T``, the position passed through.
* :class:`KalmanEstimator`: a steady-state (constant-gain) Kalman filter on the
  controller's discrete linear model, optionally with a constant input-disturbance
  state for offset-free control.

Both publish their result in :attr:`Estimator.x_hat`, ``[y, dy/dt, d]`` overwritten in
place by every :meth:`Estimator.update` (``y`` absolute; ``d = 0.0`` when not estimated).
The disturbance's convention: the plant behaves as ``x+ = Ad x + Bd (u + d)`` in
deviations from ``(y_bar, u_bar)``, so a controller adds ``d`` to its ``u`` deviation when
it predicts, and applies ``u_dev = v - d`` to obtain an effective input ``v``.

Real-time discipline: the constructors do all the matrix work (the Riccati iteration
included); :meth:`Estimator.update` is plain float arithmetic on precomputed scalar
coefficients plus element writes into ``x_hat``: no arrays are created per sample (tested
with ``tracemalloc``). This module imports numpy only; scipy is used by the tests alone.

Inputs are not screened: the caller (the supervisor) passes only finite measurements. A
NaN passed to :meth:`Estimator.update` poisons the estimate until :meth:`Estimator.reset`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.plant import LinearModel

FloatArray = NDArray[np.float64]

#: Estimator kinds accepted by :func:`make_estimator`.
ESTIMATOR_KINDS = ("derivative", "kalman")


class RiccatiConvergenceError(RuntimeError):
    """The discrete Riccati iteration did not converge (undetectable model or bad noise)."""


class Estimator(ABC):
    """Speed (and disturbance) estimator fed once per sample.

    Attributes
    ----------
    x_hat : (3,) float64, preallocated, overwritten in place by :meth:`update`:
        ``[y in V, dy/dt in V/s, input disturbance d in V]``.
    period_s : sample period in s.
    """

    x_hat: FloatArray
    period_s: float

    @abstractmethod
    def reset(self, y_v: float, u_v: float) -> None:
        """Start at rest at sensor voltage ``y_v`` (V) with input ``u_v`` (V) in effect.

        Sets ``x_hat = [y_v, 0, 0]``.
        """

    @abstractmethod
    def predict(self, u_applied_prev_v: float) -> None:
        """No new measurement this sample (a stale read): advance the estimate without one
        (with the input applied over the interval that just ended). Allocates nothing."""

    @abstractmethod
    def update(self, y_v: float, u_applied_prev_v: float) -> None:
        """Take the new measurement ``y_v`` (V, absolute) and the input ``u_applied_prev_v``
        (V, absolute) that was applied over the interval that just ended; update
        :attr:`x_hat` in place. Allocates nothing."""


class DerivativeEstimator(Estimator):
    """The paper's numerical derivative: ``x_hat = [y_k, (y_k - y_{k-1}) / T, 0]``.

    Parameters
    ----------
    period_s : sample period ``T`` in s, > 0.
    """

    def __init__(self, period_s: float) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s={period_s} must be > 0")
        self.period_s = float(period_s)
        self._inv_period = 1.0 / self.period_s
        self._y_prev_v = 0.0
        self.x_hat = np.zeros(3)

    def reset(self, y_v: float, u_v: float) -> None:
        """Start at rest at ``y_v``: the first derivative is taken against ``y_v``."""
        self._y_prev_v = float(y_v)
        self.x_hat.fill(0.0)
        self.x_hat[0] = self._y_prev_v

    def update(self, y_v: float, u_applied_prev_v: float) -> None:
        """``x_hat[0] = y_k``, ``x_hat[1] = (y_k - y_{k-1}) / T``; the input is unused."""
        y = float(y_v)
        self.x_hat[0] = y
        self.x_hat[1] = (y - self._y_prev_v) * self._inv_period
        self._y_prev_v = y

    def predict(self, u_applied_prev_v: float) -> None:
        """No new sample: extrapolate ``y`` with the last rate; the next derivative is taken
        against this extrapolation, so a missing sample does not show as a zero speed."""
        self.x_hat[0] += self.x_hat[1] * self.period_s
        self._y_prev_v = float(self.x_hat[0])


class TrueStateSource(Protocol):
    """Anything exposing the true state of a simulated plant (``hal.sim.SimRig`` does)."""

    @property
    def y_true_v(self) -> float: ...

    @property
    def ydot_true_v_per_s(self) -> float: ...


class OracleEstimator(Estimator):
    """The simulated plant's true, noise-free ``[y, dy/dt]`` (simulated rig only).

    The paper's sections 5.1-5.3 feed the controller the measured state ``x = [y, dy/dt]``;
    only section 5.4 estimates the speed. This reproduces that assumption. The measurement
    handed to :meth:`update` is ignored.

    Parameters
    ----------
    source : the simulated rig, read after its sample was taken.
    period_s : sample period, s.
    """

    def __init__(self, source: TrueStateSource, period_s: float) -> None:
        self.source = source
        self.period_s = float(period_s)
        self.x_hat = np.zeros(3)

    def reset(self, y_v: float, u_v: float) -> None:
        self.update(y_v, u_v)

    def update(self, y_v: float, u_applied_prev_v: float) -> None:
        self.x_hat[0] = self.source.y_true_v
        self.x_hat[1] = self.source.ydot_true_v_per_s

    def predict(self, u_applied_prev_v: float) -> None:
        self.update(0.0, u_applied_prev_v)


def solve_riccati_iteration(f: FloatArray, h: FloatArray, q: FloatArray, r: float, *,
                            tol: float = 1e-12, max_iter: int = 200_000) -> tuple[FloatArray, int]:
    """Steady-state prediction covariance of a Kalman filter by iterating the Riccati equation.

    Iterates ``P <- F P F' + Q - F P H' (H P H' + r)^-1 H P F'`` from ``P = Q`` until the
    largest change is below ``tol`` times the largest entry of ``P``.

    Parameters
    ----------
    f : (n, n) state transition matrix.
    h : (1, n) measurement matrix (one output).
    q : (n, n) process-noise covariance, symmetric positive semidefinite.
    r : measurement-noise variance, > 0.
    tol : relative convergence tolerance.
    max_iter : iteration budget.

    Returns
    -------
    p : (n, n) steady-state a-priori covariance ``P(k|k-1)``.
    iterations : number of iterations used.

    Raises
    ------
    RiccatiConvergenceError
        If ``max_iter`` iterations do not converge or the iterate stops being finite.
    """
    p = q.copy()
    ht = h.T
    for it in range(1, max_iter + 1):
        fp = f @ p
        s = float((h @ p @ ht)[0, 0]) + r
        fph = fp @ ht  # (n, 1)
        p_new = fp @ f.T + q - (fph @ fph.T) / s
        p_new = 0.5 * (p_new + p_new.T)
        scale = float(np.max(np.abs(p_new)))
        if not scale < 1e100:  # also catches NaN
            raise RiccatiConvergenceError(
                f"Riccati iteration diverged (covariance entries ~{scale:.1e}) after {it}"
                " iterations: is the model detectable from the measurement?")
        delta = float(np.max(np.abs(p_new - p)))
        p = p_new
        if delta <= tol * scale:
            return p, it
    raise RiccatiConvergenceError(
        f"Riccati iteration did not converge in {max_iter} iterations (last relative change"
        f" {delta / max(scale, 1e-300):.3e} > tol {tol:.1e}); check the noise settings"
        " (a zero or tiny disturbance_std_v makes convergence very slow)")


class KalmanEstimator(Estimator):
    """Steady-state Kalman filter on the discrete linear model, in deviations.

    Internal state ``z = [y - y_bar, dy/dt]`` (``n = 2``), or with ``disturbance=True``
    ``z = [y - y_bar, dy/dt, d]`` (``n = 3``), with

    ``z+ = F z + G (u - u_bar) + w``,  ``y - y_bar = H z + v``,

    ``F = [[Ad, Bd], [0, 1]]``, ``G = [Bd; 0]``, ``H = [Cd, 0]`` (the disturbance enters
    like the input). Noise model: a piecewise-constant acceleration ``a ~ N(0, q_a^2)``
    (``q_a = process_std_v_per_s2``) per sample, entering through ``[T^2/2, T]``; the
    disturbance follows a random walk with step std ``disturbance_std_v`` per sample;
    ``v ~ N(0, measurement_std_v^2)``.

    Order of operations in :meth:`update` (``y_k`` the new measurement, ``u_{k-1}`` the
    input held over the interval that just ended)::

        predict:  z(k|k-1) = F z(k-1|k-1) + G (u_{k-1} - u_bar)
        correct:  z(k|k)   = z(k|k-1) + L ((y_k - y_bar) - H z(k|k-1))

    so the published estimate ``x_hat`` is the filtered one, using ``y_k``. ``L`` is the
    steady-state gain ``P H' / (H P H' + r)`` with ``P`` the a-priori covariance from the
    discrete Riccati equation, iterated once at construction
    (:func:`solve_riccati_iteration`). The two steps are fused into
    ``z(k|k) = Phi z(k-1|k-1) + Gamma (u_{k-1} - u_bar) + L (y_k - y_bar)`` with
    ``Phi = (I - L H) F``, ``Gamma = (I - L H) G``, evaluated in plain floats.

    Parameters
    ----------
    model : the controller's prediction model (``ad`` (2, 2), ``bd`` (2, 1), ``cd`` (1, 2),
        operating point ``y_bar_v``, ``u_bar_v``, ``period_s``).
    measurement_std_v : sensor noise std in V, > 0 (this and the next three: the
        ``[estimator]`` keys of the same names).
    process_std_v_per_s2 : acceleration noise std in V/s^2, >= 0.
    disturbance : estimate a constant input disturbance (offset-free control).
    disturbance_std_v : random-walk step std of ``d`` per sample in V, > 0 if
        ``disturbance`` (it sets how fast ``d`` is learnt); ignored otherwise.
    max_iter : Riccati iteration budget.

    Attributes
    ----------
    gain : (n,) steady-state Kalman gain ``L``.
    p_prior : (n, n) steady-state a-priori covariance ``P(k|k-1)``.
    f, g, h, q : (n, n), (n,), (1, n), (n, n) the filter's model matrices.
    n_states : 2 or 3.
    """

    def __init__(self, model: LinearModel, *, measurement_std_v: float,
                 process_std_v_per_s2: float, disturbance: bool, disturbance_std_v: float,
                 max_iter: int = 200_000) -> None:
        ad = np.asarray(model.ad, dtype=np.float64)
        bd = np.asarray(model.bd, dtype=np.float64).reshape(-1)
        cd = np.asarray(model.cd, dtype=np.float64).reshape(-1)
        if ad.shape != (2, 2) or bd.shape != (2,) or cd.shape != (2,):
            raise ValueError(f"model: expected ad (2, 2), bd (2, 1), cd (1, 2); got ad {ad.shape},"
                             f" bd {np.shape(model.bd)}, cd {np.shape(model.cd)}")
        if not measurement_std_v > 0.0:
            raise ValueError(f"measurement_std_v={measurement_std_v} must be > 0")
        if not process_std_v_per_s2 >= 0.0:
            raise ValueError(f"process_std_v_per_s2={process_std_v_per_s2} must be >= 0")
        if disturbance and not disturbance_std_v > 0.0:
            raise ValueError(f"disturbance_std_v={disturbance_std_v} must be > 0 when "
                             "disturbance=True")
        self.period_s = float(model.period_s)
        self.y_bar_v = float(model.y_bar_v)
        self.u_bar_v = float(model.u_bar_v)
        self.disturbance = bool(disturbance)
        n = 3 if disturbance else 2
        self.n_states = n
        t = self.period_s

        f = np.zeros((n, n))
        f[:2, :2] = ad
        g = np.zeros(n)
        g[:2] = bd
        h = np.zeros((1, n))
        h[0, :2] = cd
        gw = np.array([0.5 * t * t, t])
        q = np.zeros((n, n))
        q[:2, :2] = np.outer(gw, gw) * process_std_v_per_s2**2
        if disturbance:
            f[:2, 2] = bd
            f[2, 2] = 1.0
            q[2, 2] = disturbance_std_v**2
        r = float(measurement_std_v) ** 2

        p, _ = solve_riccati_iteration(f, h, q, r, max_iter=max_iter)
        gain = (p @ h.T).reshape(-1) / (float((h @ p @ h.T)[0, 0]) + r)
        ilh = np.eye(n) - np.outer(gain, h[0])
        phi = ilh @ f
        gamma = ilh @ g

        self.f, self.g, self.h, self.q = f, g, h, q
        self.measurement_var_v2 = r
        self.p_prior = p
        self.gain = gain

        # Fused update coefficients as plain floats, padded to 3 states (zeros for d when
        # the disturbance is not estimated, so d stays exactly 0).
        def pad3(a: FloatArray) -> list[float]:  # (n,) or (n, n) -> (3,) or (3, 3), flat
            out = np.zeros((3,) * a.ndim)
            out[(slice(0, n),) * a.ndim] = a
            return list(out.ravel().tolist())

        (self._p00, self._p01, self._p02, self._p10, self._p11, self._p12,
         self._p20, self._p21, self._p22) = pad3(phi)
        self._g0, self._g1, self._g2 = pad3(gamma)
        self._l0, self._l1, self._l2 = pad3(gain)
        # prediction only (a stale sample): z+ = F z + G du, padded the same way
        (self._f00, self._f01, self._f02, self._f10, self._f11, self._f12,
         self._f20, self._f21, self._f22) = pad3(f)
        self._b0, self._b1, self._b2 = pad3(g)
        self._z0 = self._z1 = self._z2 = 0.0
        self.x_hat = np.array([self.y_bar_v, 0.0, 0.0])

    def reset(self, y_v: float, u_v: float) -> None:
        """Start at rest at ``y_v``: ``z = [y_v - y_bar, 0, 0]``.

        The disturbance starts at 0 (the model is trusted until the data say otherwise);
        ``u_v`` is not needed by the filter, the input comes with every :meth:`update`.
        """
        self._z0, self._z1, self._z2 = float(y_v) - self.y_bar_v, 0.0, 0.0
        self.x_hat.fill(0.0)
        self.x_hat[0] = float(y_v)

    def take_over(self, other: KalmanEstimator) -> None:
        """Continue ``other``'s estimate (a filter rebuilt with other noise settings, the same
        model: a live retune); float copies only."""
        self._z0, self._z1, self._z2 = other._z0, other._z1, other._z2
        self.x_hat[0], self.x_hat[1], self.x_hat[2] = other.x_hat[0], other.x_hat[1], other.x_hat[2]

    def update(self, y_v: float, u_applied_prev_v: float) -> None:
        """Predict with ``u_applied_prev_v``, correct with ``y_v`` (see the class docstring)."""
        du = float(u_applied_prev_v) - self.u_bar_v
        dy = float(y_v) - self.y_bar_v
        z0, z1, z2 = self._z0, self._z1, self._z2
        n0 = self._p00 * z0 + self._p01 * z1 + self._p02 * z2 + self._g0 * du + self._l0 * dy
        n1 = self._p10 * z0 + self._p11 * z1 + self._p12 * z2 + self._g1 * du + self._l1 * dy
        n2 = self._p20 * z0 + self._p21 * z1 + self._p22 * z2 + self._g2 * du + self._l2 * dy
        self._z0, self._z1, self._z2 = n0, n1, n2
        self.x_hat[0], self.x_hat[1], self.x_hat[2] = n0 + self.y_bar_v, n1, n2

    def predict(self, u_applied_prev_v: float) -> None:
        """No new measurement: the model's one-step prediction with the applied input."""
        du = float(u_applied_prev_v) - self.u_bar_v
        z0, z1, z2 = self._z0, self._z1, self._z2
        n0 = self._f00 * z0 + self._f01 * z1 + self._f02 * z2 + self._b0 * du
        n1 = self._f10 * z0 + self._f11 * z1 + self._f12 * z2 + self._b1 * du
        n2 = self._f20 * z0 + self._f21 * z1 + self._f22 * z2 + self._b2 * du
        self._z0, self._z1, self._z2 = n0, n1, n2
        self.x_hat[0], self.x_hat[1], self.x_hat[2] = n0 + self.y_bar_v, n1, n2


def make_estimator(kind: str, model: LinearModel, **options: Any) -> Estimator:
    """Build an estimator by name: ``make_estimator(model=m, **asdict(cfg.estimator))``.

    Parameters
    ----------
    kind : ``"derivative"`` or ``"kalman"``.
    model : the prediction model; ``"derivative"`` uses only ``model.period_s``.
    **options : keyword arguments of :class:`KalmanEstimator` (``measurement_std_v``,
        ``process_std_v_per_s2``, ``disturbance``, ``disturbance_std_v``, ``tol``,
        ``max_iter``); unused by ``"derivative"``.

    Raises
    ------
    ValueError
        On an unknown ``kind``.
    """
    if kind == "derivative":
        return DerivativeEstimator(model.period_s)
    if kind == "kalman":
        return KalmanEstimator(model, **options)
    raise ValueError(f"estimator kind {kind!r}: expected one of {ESTIMATOR_KINDS}")

