"""Physics of the Feedback Magnetic Levitation System (paper, section 2).

Pure functions of the physical parameters: the nonlinear model (eqs. 1-3), the
equilibrium input (eq. 4), the linearisation about any operating point (eq. 5) and
zero-order-hold discretisation for any period (eq. 18 at ``y_bar = 0``, ``T = 5 ms``).

Units: sensor voltage ``y`` in V, its rate in V/s, control voltage ``u`` in V, air
gap ``h`` in m, current ``i`` in A.

The printed ``Bd`` of eq. (18) is not the exact ZOH discretisation of the parameters of
section 2 (m = 2.12e-2 kg gives ``Bd = [[-0.01410], [-5.65102]]``) but that of m = 2.10e-2
kg (README, "The printed Bd of eq. (18)"). Both models are offered (:data:`MODEL_CHOICES`):
``"paper"`` uses eq. (18) exactly as printed and is the default, because the paper's
results were obtained with it; ``"derived"`` linearises the stated parameters about any
``y_bar`` and period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Prediction-model choices: eq. (18) as printed, or derived from the parameters.
MODEL_CHOICES = ("paper", "derived")

#: Eq. (18) exactly as printed in the paper (y_bar = 0 V, T = 5 ms).
PAPER_AD = np.array([[1.0108, 0.0050], [4.3185, 1.0108]])
PAPER_BD = np.array([[-0.0142], [-5.6779]])
PAPER_PERIOD_S = 0.005
PAPER_Y_BAR_V = 0.0


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the rig (section 2, measured by Grimm 2002).

    Attributes
    ----------
    m_kg : sphere mass.
    g_m_per_s2 : gravity.
    y0_v : sensor offset (``y = gamma*h + y0``).
    gamma_v_per_m : sensor gain.
    i0_a : driver current at ``u = 0``.
    rho_i_a_per_v : driver gain (``i = rho_i*u + i0``).
    k_n_m2_per_a2 : electromechanical gain ``K`` of ``f = K i^2 / h^2``.
    """

    m_kg: float = 2.12e-2
    g_m_per_s2: float = 9.8
    y0_v: float = -7.47
    gamma_v_per_m: float = 328.0
    i0_a: float = 0.514
    rho_i_a_per_v: float = 0.166
    k_n_m2_per_a2: float = 1.2e-4

    def scaled_k(self, k_scale: float) -> PlantParams:
        """Return a copy with ``K`` multiplied by ``k_scale`` (plant mismatch, 5.3)."""
        return replace(self, k_n_m2_per_a2=self.k_n_m2_per_a2 * k_scale)


def accel_v_per_s2(p: PlantParams, y_v: FloatArray | float,
                   u_v: FloatArray | float) -> FloatArray:
    """Right-hand side of eq. (3) for ``x2'``: sensor acceleration in V/s^2, for floats or
    arrays (same shapes, or broadcastable).

    The coil current cannot be negative: the driver gives ``i = max(rho_i u + i0, 0)``
    (``u = -3 V`` is "no current", so within [-3, 5] V this never binds).
    """
    i_a = np.maximum(p.rho_i_a_per_v * u_v + p.i0_a, 0.0)
    d = y_v - p.y0_v
    out: FloatArray = p.gamma_v_per_m * p.g_m_per_s2 - (
        p.k_n_m2_per_a2 * p.gamma_v_per_m**3 / p.m_kg) * (i_a * i_a) / (d * d)
    return out


def equilibrium_u_v(p: PlantParams, y_bar_v: float) -> float:
    """Equilibrium input ``u_bar`` in V holding the sphere at ``y_bar_v`` (eq. 4)."""
    return ((y_bar_v - p.y0_v) / p.gamma_v_per_m
            * math.sqrt(p.m_kg * p.g_m_per_s2 / p.k_n_m2_per_a2) - p.i0_a) / p.rho_i_a_per_v


def linearise(p: PlantParams, y_bar_v: float) -> tuple[FloatArray, FloatArray]:
    """Continuous-time linearisation about ``[y_bar, 0]`` (eq. 5).

    Returns
    -------
    a_c : (2, 2) ``[[0, 1], [alpha, 0]]``, 1/s and 1/s^2.
    b_c : (2, 1) ``[[0], [-beta]]``, V/s^2 per V.
    """
    d = y_bar_v - p.y0_v
    if d <= 0.0:
        raise ValueError(f"y_bar_v={y_bar_v} V must be above the sensor offset y0={p.y0_v} V")
    alpha = 2.0 * p.gamma_v_per_m * p.g_m_per_s2 / d
    beta = (2.0 * p.rho_i_a_per_v * p.gamma_v_per_m**2 / d
            * math.sqrt(p.k_n_m2_per_a2 * p.g_m_per_s2 / p.m_kg))
    return np.array([[0.0, 1.0], [alpha, 0.0]]), np.array([[0.0], [-beta]])


def _expm(a: FloatArray) -> FloatArray:
    """Matrix exponential by scaling and squaring with a 20-term Taylor series.

    Adequate (to machine precision) for the small, well-scaled matrices here.
    """
    norm = float(np.max(np.sum(np.abs(a), axis=1)))
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    s = a / (2.0**squarings)
    term = np.eye(a.shape[0])
    out = np.eye(a.shape[0])
    for k in range(1, 21):
        term = term @ s / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def discretise_zoh(a_c: FloatArray, b_c: FloatArray,
                   period_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation ``(Ad, Bd)`` of ``(A_c, B_c)`` for ``period_s``.

    Uses ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]``.

    Parameters
    ----------
    a_c : (n, n) continuous state matrix.
    b_c : (n, m) continuous input matrix.
    period_s : sample period in s, > 0.
    """
    if period_s <= 0.0:
        raise ValueError(f"period_s={period_s} must be > 0")
    n, m = b_c.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a_c
    big[:n, n:] = b_c
    e = _expm(big * period_s)
    return e[:n, :n].copy(), e[:n, n:].copy()


@dataclass(frozen=True)
class LinearModel:
    """Discrete prediction model in deviations from ``(y_bar_v, u_bar_v)``.

    Attributes
    ----------
    ad : (2, 2) state matrix.
    bd : (2, 1) input matrix.
    cd : (1, 2) output matrix ``[1, 0]``.
    y_bar_v, u_bar_v : operating point.
    period_s : sample period.
    choice : ``"paper"`` or ``"derived"``.
    """

    ad: FloatArray
    bd: FloatArray
    cd: FloatArray
    y_bar_v: float
    u_bar_v: float
    period_s: float
    choice: str


def prediction_model(p: PlantParams, y_bar_v: float, period_s: float,
                     choice: str = "paper") -> LinearModel:
    """Build the controller's prediction model.

    ``choice="paper"`` returns eq. (18) as printed, valid only at ``y_bar = 0 V`` and
    ``T = 5 ms`` (anything else is a ``ValueError``); ``"derived"`` linearises and
    discretises the given parameters. ``u_bar`` always comes from eq. (4) with ``p``.
    """
    u_bar = equilibrium_u_v(p, y_bar_v)
    cd = np.array([[1.0, 0.0]])
    if choice == "paper":
        if abs(y_bar_v - PAPER_Y_BAR_V) > 1e-12 or abs(period_s - PAPER_PERIOD_S) > 1e-12:
            raise ValueError("model 'paper' (eq. 18 as printed) exists only for y_bar=0 V and a"
                             f" 5 ms period; got y_bar={y_bar_v} V, period={period_s} s: use"
                             " model 'derived'")
        return LinearModel(PAPER_AD.copy(), PAPER_BD.copy(), cd, y_bar_v, u_bar, period_s, choice)
    if choice == "derived":
        a_c, b_c = linearise(p, y_bar_v)
        ad, bd = discretise_zoh(a_c, b_c, period_s)
        return LinearModel(ad, bd, cd, y_bar_v, u_bar, period_s, choice)
    raise ValueError(f"model choice {choice!r}: expected one of {MODEL_CHOICES}")
