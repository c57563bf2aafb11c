"""Identify a rig's physical parameters of eqs. (1)-(3) from a closed-loop record.

Model
-----
The plant is :func:`maglev_rt.control.plant.accel_v_per_s2` (eq. 3) driven by the
recorded coil voltage: in the period after sample ``k`` the driver moves from ``u[k-1]`` to
``u[k]`` at its slew rate, then holds (the daemon writes at most ``slew * T`` per sample,
so the ramp always ends within the period). Integrated with RK4, ``substeps`` per period.

Fit: multiple shooting (short-horizon output error)
---------------------------------------------------
The plant is open-loop unstable (``sqrt(alpha) ~ 29 /s`` at ``y = 0``): a simulation of the
whole record diverges within a fraction of a second, and an equation error on a numerical
second derivative drowns in sensor noise and is biased in closed loop (the controller
reacts to the noise in the regressors). So the record is cut into windows of ``window``
samples; each window starts from its own free initial state ``[y, dy/dt]`` (two nuisance
parameters per window) and is simulated with the recorded input. The residual is the
measured minus the simulated ``y`` at every sample. With white sensor noise and the true
model in the set this is the maximum-likelihood estimate, consistent in closed loop (the
input is known exactly; the noise at sample ``k`` does not enter any prediction of ``k``).
Solved by ``scipy.optimize.least_squares`` (trust-region reflective, a sparse Jacobian:
each window's residuals depend on its own two states and on the globals).

Parameters: ``K`` and ``i0`` always; the sensor's ``y0`` and ``gamma`` only when asked
(the caller checks the record spans enough travel: near one operating point they are
nearly collinear with ``K``). ``m`` and ``rho_i`` stay as configured: eq. (3) depends on
``K rho_i^2 / m`` and ``i0 / rho_i`` only, so they cannot be told apart from ``K``, ``i0``.
95 % intervals: ``1.96 sqrt(diag(s^2 (J'J)^-1))`` of the global block (the nuisance states
marginalised by the full inverse), ``s^2`` the residual variance.

Validation: the last ``validation_fraction`` of the windows is held out; with the fitted
globals fixed only their initial states are fitted, and the rms of their residuals is the
validation error (window-horizon prediction, the same measure as the fit's).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.plant import PlantParams, accel_v_per_s2

FloatArray = NDArray[np.float64]

#: Global parameters that can be fitted: name -> PlantParams field.
PARAM_FIELDS = {"K": "k_n_m2_per_a2", "i0": "i0_a", "y0": "y0_v", "gamma": "gamma_v_per_m"}
#: Their units (for printing).
PARAM_UNITS = {"K": "N m^2/A^2", "i0": "A", "y0": "V", "gamma": "V/m"}

SCIPY_MISSING = ("maglev-rt identify needs scipy (least squares): pip install "
                 "'maglev-rt[identify]'")


@dataclass
class Record:
    """The part of a closed-loop run used for identification (consecutive samples).

    Attributes
    ----------
    t_s : (n,) sample times, s. y_v : (n,) measured gap, V. u_v : (n,) coil voltage
    written at each sample (acting from it on), V.
    """

    t_s: FloatArray
    y_v: FloatArray
    u_v: FloatArray


@dataclass
class Fit:
    """What :func:`identify` found.

    Attributes
    ----------
    params : name -> value (SI units of :data:`PARAM_UNITS`), the fitted ones only.
    ci95 : name -> (low, high) 95 % confidence interval.
    fit_rms_v, validation_rms_v : rms residual on the fit and the held-out windows, V.
    plant : the nominal parameters with the fitted ones replaced.
    fit_windows, validation_windows : number of windows of each part.
    validation : (t_s, measured, predicted) of the held-out windows (NaN between windows).
    """

    params: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    fit_rms_v: float
    validation_rms_v: float
    plant: PlantParams
    fit_windows: int
    validation_windows: int
    validation: tuple[FloatArray, FloatArray, FloatArray] = field(repr=False)
    iterations: int = 0


def _with(p: PlantParams, names: list[str], theta: FloatArray, nominal: FloatArray) -> PlantParams:
    return replace(p, **{PARAM_FIELDS[n]: float(v * s)
                         for n, v, s in zip(names, theta, nominal, strict=True)})


class _Windows:
    """The windows' inputs, arranged for a vectorised simulation (windows along axis 0)."""

    def __init__(self, rec: Record, starts: NDArray[np.intp], window: int, slew_v_per_s: float,
                 substeps: int) -> None:
        idx = starts[:, None] + np.arange(window)[None, :]
        self.y_meas = rec.y_v[idx]                    # (w, W)
        self.u_from = rec.u_v[idx - 1]                # input at the start of each interval
        self.u_to = rec.u_v[idx]                      # written at each sample
        self.dt = np.diff(rec.t_s[np.minimum(idx, rec.t_s.size - 1)], axis=1)  # (w, W-1)
        self.slew = slew_v_per_s
        self.substeps = substeps
        self.n, self.window = starts.size, window

    def initial_guess(self, rec: Record, starts: NDArray[np.intp]) -> FloatArray:
        dt = rec.t_s[starts + 1] - rec.t_s[starts - 1]
        v0 = (rec.y_v[starts + 1] - rec.y_v[starts - 1]) / dt
        return np.column_stack([rec.y_v[starts], v0]).ravel()

    def simulate(self, p: PlantParams, x0: FloatArray) -> FloatArray:
        """(w, W) simulated gap of every window from its initial states ``x0`` (2w,)."""
        y = x0[0::2].copy()
        v = x0[1::2].copy()
        out = np.empty((self.n, self.window))
        out[:, 0] = y
        for i in range(self.window - 1):
            u0, u1 = self.u_from[:, i], self.u_to[:, i]
            du = u1 - u0
            ramp = np.abs(du) / self.slew if np.isfinite(self.slew) else np.zeros_like(du)
            h = self.dt[:, i] / self.substeps
            sgn = np.sign(du)

            def u_at(tau: FloatArray, u0: FloatArray = u0, u1: FloatArray = u1,
                     ramp: FloatArray = ramp, sgn: FloatArray = sgn) -> FloatArray:
                return np.where(tau >= ramp, u1, u0 + sgn * self.slew * tau)

            tau = np.zeros(self.n)
            for _ in range(self.substeps):
                ua, um, ub = u_at(tau), u_at(tau + 0.5 * h), u_at(tau + h)
                k1v = accel_v_per_s2(p, y, ua)
                k2v = accel_v_per_s2(p, y + 0.5 * h * v, um)
                v2 = v + 0.5 * h * k1v
                k3v = accel_v_per_s2(p, y + 0.5 * h * v2, um)
                v3 = v + 0.5 * h * k2v
                k4v = accel_v_per_s2(p, y + h * v3, ub)
                v4 = v + h * k3v
                y = y + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
                v = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
                tau = tau + h
            out[:, i + 1] = y
        return out


def _sparsity(n_windows: int, window: int, n_globals: int) -> NDArray[np.int8]:
    s = np.zeros((n_windows * window, 2 * n_windows + n_globals), dtype=np.int8)
    for j in range(n_windows):
        s[j * window:(j + 1) * window, 2 * j:2 * j + 2] = 1
    s[:, 2 * n_windows:] = 1
    return s


def identify(rec: Record, nominal: PlantParams, slew_v_per_s: float,
             fit_names: tuple[str, ...] = ("K", "i0"), window: int = 20,
             validation_fraction: float = 0.3, substeps: int = 4) -> Fit:
    """Fit ``fit_names`` of eq. (3) to ``rec`` (module docstring).

    Parameters
    ----------
    rec : consecutive closed-loop samples (at least ``window / (1 - validation_fraction) +
        window + 2``).
    nominal : the configured parameters (start of the fit; the others stay fixed).
    slew_v_per_s : the driver's slew rate, V/s (``inf``: none).
    fit_names : subset of :data:`PARAM_FIELDS`.
    window : samples per shooting window, >= 3.
    validation_fraction : share of the windows held out, in (0, 1).
    substeps : RK4 steps per sample period.

    Raises
    ------
    ImportError : scipy is not installed (message names the extra).
    ValueError : too short a record, or bad arguments.
    """
    try:
        from scipy.optimize import least_squares
    except ImportError as e:  # pragma: no cover - scipy is in the dev extra
        raise ImportError(SCIPY_MISSING) from e

    names = list(fit_names)
    unknown = [n for n in names if n not in PARAM_FIELDS]
    if unknown or not names:
        raise ValueError(f"fit parameters {names}: expected a subset of {list(PARAM_FIELDS)}")
    if window < 3 or not 0.0 < validation_fraction < 1.0:
        raise ValueError("window must be >= 3 and validation_fraction in (0, 1)")
    n = rec.t_s.size
    split = round(n * (1.0 - validation_fraction))
    n_fit = (split - 2) // window
    n_val = (n - split - 1) // window
    if n_fit < 3 or n_val < 1:
        need = round(4 * window / validation_fraction)
        raise ValueError(f"the record has {n} usable samples: too short for windows of "
                         f"{window} samples (need at least {need})")
    scale = np.array([getattr(nominal, PARAM_FIELDS[k]) for k in names], dtype=np.float64)
    scale = np.where(scale == 0.0, 1.0, np.abs(scale))
    g = np.array([getattr(nominal, PARAM_FIELDS[k]) for k in names]) / scale
    # continuation on the window length: short windows first (nearly convex: a poor start
    # cannot run away within them), each stage starting from the previous globals
    nfev = 0
    for w_len in dict.fromkeys((max(3, window // 4), max(3, window // 2), window)):
        starts = 1 + w_len * np.arange((split - 2) // w_len)
        fit_w = _Windows(rec, starts, w_len, slew_v_per_s, substeps)
        m = starts.size

        def residual(x: FloatArray, fit_w: _Windows = fit_w, m: int = m) -> FloatArray:
            p = _with(nominal, names, x[2 * m:], scale)
            return (fit_w.simulate(p, x[:2 * m]) - fit_w.y_meas).ravel()

        x0 = np.concatenate([fit_w.initial_guess(rec, starts), g])
        sol = least_squares(residual, x0, jac_sparsity=_sparsity(m, w_len, len(names)),
                            method="trf", x_scale="jac", xtol=1e-10, ftol=1e-10, max_nfev=200)
        g = sol.x[2 * m:]
        nfev += int(sol.nfev)
    val_starts = split + window * np.arange(n_val)
    val_w = _Windows(rec, val_starts, window, slew_v_per_s, substeps)
    fitted = _with(nominal, names, g, scale)
    jac = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    dof = max(1, jac.shape[0] - jac.shape[1])
    s2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(jac.T @ jac) * s2
    sd = np.sqrt(np.maximum(np.diag(cov)[2 * n_fit:], 0.0)) * scale
    values = g * scale
    params = {k: float(v) for k, v in zip(names, values, strict=True)}
    ci = {k: (float(v - 1.96 * d), float(v + 1.96 * d))
          for k, v, d in zip(names, values, sd, strict=True)}
    fit_rms = float(np.sqrt(np.mean(sol.fun ** 2)))

    # held-out windows: globals fixed, only their initial states fitted
    def val_residual(x: FloatArray) -> FloatArray:
        return (val_w.simulate(fitted, x) - val_w.y_meas).ravel()

    vsol = least_squares(val_residual, val_w.initial_guess(rec, val_starts),
                         jac_sparsity=_sparsity(val_w.n, window, 0), method="trf",
                         x_scale="jac", max_nfev=100)
    pred = val_w.simulate(fitted, vsol.x)
    idx = val_starts[:, None] + np.arange(window)[None, :]
    pad = np.full((val_w.n, 1), np.nan)
    t_v = np.hstack([rec.t_s[idx], pad]).ravel()
    meas = np.hstack([val_w.y_meas, pad]).ravel()
    predicted = np.hstack([pred, pad]).ravel()
    return Fit(params, ci, fit_rms, float(np.sqrt(np.mean(vsol.fun ** 2))), fitted,
               n_fit, val_w.n, (t_v, meas, predicted), nfev)
