"""Tests of maglev_rt.control.estimator: derivative, steady-state Kalman filter, factory."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.linalg

from maglev_rt.control.estimator import (
    DerivativeEstimator,
    Estimator,
    KalmanEstimator,
    RiccatiConvergenceError,
    make_estimator,
    solve_riccati_iteration,
)
from maglev_rt.control.plant import LinearModel, PlantParams, prediction_model
from tests.conftest import kalman_options

PERIOD_S = 0.005


@pytest.fixture(scope="module")
def model() -> LinearModel:
    return prediction_model(PlantParams(), 0.0, PERIOD_S, "paper")


def _feedback_gain(model: LinearModel) -> np.ndarray:
    """A stabilising state-feedback gain (discrete LQR via scipy) for test data."""
    a, b = model.ad, model.bd
    p = scipy.linalg.solve_discrete_are(a, b, np.diag([100.0, 0.01]), np.array([[1.0]]))
    return np.linalg.solve(b.T @ p @ b + 1.0, b.T @ p @ a).reshape(-1)


def _simulate(
    model: LinearModel,
    steps: int,
    *,
    meas_std_v: float,
    accel_std_v_per_s2: float,
    d_true_v: float,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop data from the linear model (true-state feedback, random reference).

    Returns absolute y measurements (steps,), true states in deviations (steps, 2), and
    the absolute inputs applied over each preceding interval (steps,).
    """
    rng = np.random.default_rng(seed)
    k_fb = _feedback_gain(model)
    t = model.period_s
    gw = np.array([0.5 * t * t, t])
    x = np.zeros(2)
    u_prev = 0.0  # deviation
    ys = np.empty(steps)
    xs = np.empty((steps, 2))
    us = np.empty(steps)
    ref = 0.0
    for k in range(steps):
        x = model.ad @ x + model.bd.reshape(-1) * (u_prev + d_true_v)
        x = x + gw * rng.normal(0.0, accel_std_v_per_s2)
        xs[k] = x
        ys[k] = model.y_bar_v + x[0] + rng.normal(0.0, meas_std_v)
        us[k] = model.u_bar_v + u_prev
        if k % 100 == 0:
            ref = rng.uniform(-0.2, 0.2)
        u_prev = float(-k_fb @ (x - np.array([ref, 0.0]))) + 0.3 * ref - d_true_v
    return ys, xs, us


def _run(est: Estimator, ys: np.ndarray, us: np.ndarray) -> np.ndarray:
    est.reset(float(ys[0]), float(us[0]))
    out = np.empty((len(ys), 3))
    for k in range(len(ys)):
        est.update(float(ys[k]), float(us[k]))
        out[k] = est.x_hat
    return out


def test_derivative_exact_on_ramp() -> None:
    est = DerivativeEstimator(PERIOD_S)
    slope_v_per_s = 3.7
    est.reset(0.1, 2.6)
    assert est.x_hat.tolist() == [0.1, 0.0, 0.0]
    for k in range(1, 50):
        y = 0.1 + slope_v_per_s * k * PERIOD_S
        est.update(y, 2.6)
        assert est.x_hat[0] == y
        assert est.x_hat[1] == pytest.approx(slope_v_per_s, rel=1e-9)
        assert est.x_hat[2] == 0.0


def test_x_hat_is_preallocated_and_reused(model: LinearModel) -> None:
    for est in (DerivativeEstimator(PERIOD_S),
                KalmanEstimator(model, **kalman_options(disturbance=True))):
        buf = est.x_hat
        assert buf.shape == (3,) and buf.dtype == np.float64
        est.reset(0.0, model.u_bar_v)
        est.update(0.01, model.u_bar_v)
        assert est.x_hat is buf


def test_gain_matches_scipy_dare(model: LinearModel) -> None:
    for disturbance in (False, True):
        est = KalmanEstimator(
            model, measurement_std_v=0.01, process_std_v_per_s2=30.0,
            disturbance=disturbance, disturbance_std_v=0.003,
        )
        p_ref = scipy.linalg.solve_discrete_are(
            est.f.T, est.h.T, est.q, np.array([[est.measurement_var_v2]])
        )
        np.testing.assert_allclose(est.p_prior, p_ref, rtol=1e-8, atol=1e-14)
        l_ref = (p_ref @ est.h.T).reshape(-1) / (est.h @ p_ref @ est.h.T + 0.01**2)[0, 0]
        np.testing.assert_allclose(est.gain, l_ref, rtol=1e-8)
        # the filter error dynamics are stable
        assert np.max(np.abs(np.linalg.eigvals(est.f - np.outer(est.f @ est.gain, est.h)))) < 1


def test_riccati_nonconvergence_is_a_clear_error(model: LinearModel) -> None:
    with pytest.raises(RiccatiConvergenceError, match="did not converge in 3"):
        KalmanEstimator(model, **kalman_options(max_iter=3))
    # an undetectable unstable mode: the measurement sees nothing, the iterate grows
    f = np.array([[1.5, 0.0], [0.0, 0.5]])
    with pytest.raises(RiccatiConvergenceError):
        solve_riccati_iteration(f, np.array([[0.0, 1.0]]), np.eye(2), 1.0, max_iter=5000)


def test_update_order_predict_then_correct(model: LinearModel) -> None:
    est = KalmanEstimator(model, **kalman_options(disturbance=True))
    est.reset(0.05, model.u_bar_v + 0.1)
    z = np.array([0.05, 0.0, 0.0])
    y, u = 0.07, model.u_bar_v + 0.2
    z_pred = est.f @ z + est.g * (u - model.u_bar_v)
    z_filt = z_pred + est.gain * ((y - model.y_bar_v) - (est.h @ z_pred)[0])
    est.update(y, u)
    np.testing.assert_allclose(est.x_hat, z_filt + np.array([model.y_bar_v, 0, 0]), atol=1e-12)


def test_kalman_beats_derivative_on_noisy_linear_data(model: LinearModel) -> None:
    ys, xs, us = _simulate(
        model, 3000, meas_std_v=0.01, accel_std_v_per_s2=20.0, d_true_v=0.0, seed=1
    )
    kal = _run(KalmanEstimator(model, **kalman_options(measurement_std_v=0.01,
                                                       process_std_v_per_s2=20.0,
                                                       disturbance=False)), ys, us)
    der = _run(DerivativeEstimator(PERIOD_S), ys, us)
    skip = 100
    err_k = np.sqrt(np.mean((kal[skip:, 1] - xs[skip:, 1]) ** 2))
    err_d = np.sqrt(np.mean((der[skip:, 1] - xs[skip:, 1]) ** 2))
    assert err_k < 0.3 * err_d, (err_k, err_d)
    # position too: filtered better than raw
    pos_k = np.sqrt(np.mean((kal[skip:, 0] - model.y_bar_v - xs[skip:, 0]) ** 2))
    assert pos_k < 0.01
    assert np.all(kal[:, 2] == 0.0)


def test_disturbance_state_converges_to_injected_offset(model: LinearModel) -> None:
    d_true = -0.3  # about what a 10 % low K needs at y = 0
    ys, xs, us = _simulate(
        model, 2000, meas_std_v=0.01, accel_std_v_per_s2=5.0, d_true_v=d_true, seed=2
    )
    est = KalmanEstimator(
        model, measurement_std_v=0.01, process_std_v_per_s2=5.0,
        disturbance=True, disturbance_std_v=0.002,
    )
    out = _run(est, ys, us)
    assert np.mean(out[1000:, 2]) == pytest.approx(d_true, abs=0.01)
    assert np.std(out[1000:, 2]) < 0.03
    # with the disturbance modelled the speed estimate is unbiased
    assert abs(np.mean(out[1000:, 1] - xs[1000:, 1])) < 0.05


def test_disturbance_sign_convention(model: LinearModel) -> None:
    """Noise-free: a plant driven with u + d is explained by x_hat[2] = d exactly."""
    ys, xs, us = _simulate(model, 1500, meas_std_v=0.0, accel_std_v_per_s2=0.0,
                           d_true_v=0.25, seed=3)
    est = KalmanEstimator(model, **kalman_options(disturbance=True, disturbance_std_v=0.005))
    out = _run(est, ys, us)
    assert out[-1, 2] == pytest.approx(0.25, abs=1e-6)
    assert out[-1, 1] == pytest.approx(xs[-1, 1], abs=1e-5)


@pytest.mark.parametrize("kind", ["derivative", "kalman", "kalman_d"])
def test_update_allocates_nothing(model: LinearModel, kind: str) -> None:
    est: Estimator
    if kind == "derivative":
        est = DerivativeEstimator(PERIOD_S)
    else:
        est = KalmanEstimator(model, **kalman_options(disturbance=(kind == "kalman_d")))
    rng = np.random.default_rng(0)
    ys = (0.01 * rng.standard_normal(2500)).tolist()
    u = model.u_bar_v
    est.reset(0.0, u)
    for y in ys[:500]:
        est.update(y, u)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for y in ys[500:]:
            est.update(y, u)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 400


def test_make_estimator(model: LinearModel) -> None:
    d = make_estimator("derivative", model)
    assert isinstance(d, DerivativeEstimator) and d.period_s == PERIOD_S
    k = make_estimator("kalman", model, **kalman_options(disturbance=True, measurement_std_v=0.02))
    assert isinstance(k, KalmanEstimator) and k.n_states == 3
    with pytest.raises(ValueError, match=r"'kalmann'.*expected one of"):
        make_estimator("kalmann", model)
    assert isinstance(make_estimator("derivative", model, **kalman_options()),
                      DerivativeEstimator)  # the section's Kalman keys are unused
    with pytest.raises(TypeError):
        make_estimator("kalman", model, **kalman_options(bogus=1))


def test_bad_arguments(model: LinearModel) -> None:
    with pytest.raises(ValueError, match="period_s"):
        DerivativeEstimator(0.0)
    with pytest.raises(ValueError, match="measurement_std_v"):
        KalmanEstimator(model, **kalman_options(measurement_std_v=0.0))
    with pytest.raises(ValueError, match="disturbance_std_v"):
        KalmanEstimator(model, **kalman_options(disturbance=True, disturbance_std_v=0.0))


def test_reset_and_derived_model() -> None:
    m = prediction_model(PlantParams(), 0.5, 0.002, "derived")
    est = KalmanEstimator(m, **kalman_options(disturbance=True))
    est.reset(0.5, m.u_bar_v)
    assert est.x_hat.tolist() == [0.5, 0.0, 0.0]
    for _ in range(100):
        est.update(0.5, m.u_bar_v)  # at rest at the operating point: stays there
    np.testing.assert_allclose(est.x_hat, [0.5, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("disturbance", [False, True])
def test_kalman_predict_is_the_model_step_without_a_measurement(
    model: LinearModel, disturbance: bool
) -> None:
    k = KalmanEstimator(model, **kalman_options(disturbance=disturbance))
    k.reset(0.05, model.u_bar_v)
    k.update(0.06, model.u_bar_v + 0.1)
    n = k.f.shape[0]
    z = np.array([k.x_hat[0] - model.y_bar_v, k.x_hat[1], k.x_hat[2]])[:n]
    k.predict(model.u_bar_v + 0.2)
    want = k.f @ z + np.asarray(k.g).reshape(-1) * 0.2
    np.testing.assert_allclose(k.x_hat[:n] - [model.y_bar_v, 0.0, 0.0][:n], want, atol=1e-12)


def test_derivative_predict_extrapolates_and_keeps_the_rate() -> None:
    d = DerivativeEstimator(PERIOD_S)
    d.reset(0.0, 0.0)
    d.update(0.01, 0.0)  # 2 V/s
    d.predict(0.0)  # a stale sample: no zero-speed glitch
    assert d.x_hat[1] == pytest.approx(2.0) and d.x_hat[0] == pytest.approx(0.02)
    d.update(0.03, 0.0)
    assert d.x_hat[1] == pytest.approx(2.0)

