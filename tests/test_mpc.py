"""The condensed MPC: predictions, closed form, constraints, fallback, no allocation."""

import tracemalloc

import numpy as np
import pytest

from maglev_rt.control import plant as pl
from maglev_rt.control.mpc import MpcController, augmented_model
from maglev_rt.control.qp import SOLVED, make_solver
from tests.conftest import default_mpc_settings

P = pl.PlantParams()
MODEL = pl.prediction_model(P, 0.0, 0.005, "paper")


def simulate_augmented(eta: float, xi0: np.ndarray, du: np.ndarray, r_dev: float,
                       n_pred: int) -> np.ndarray:
    """Step-by-step simulation of eq. (9)/(15): the outputs y_a[k+1..k+N]."""
    a, b, c, h = augmented_model(MODEL, eta)
    xi = xi0.copy()
    out = []
    for i in range(n_pred):
        move = du[i] if i < du.size else 0.0
        xi = a @ xi + b[:, 0] * move + h[:, 0] * r_dev
        out.append(c @ xi)
    return np.concatenate(out)


@pytest.mark.parametrize("eta", [0.0, 0.1])
@pytest.mark.parametrize(("n_pred", "n_ctrl"), [(20, 4), (6, 5), (10, 1)])
def test_condensed_predictions_equal_step_by_step(eta: float, n_pred: int, n_ctrl: int) -> None:
    s = default_mpc_settings(prediction_horizon=n_pred, control_horizon=n_ctrl, eta=eta)
    c = MpcController(MODEL, s, None)
    rng = np.random.default_rng(1)
    for _ in range(5):
        y, yd, u_prev, r = rng.normal(0, 0.3), rng.normal(0, 2), MODEL.u_bar_v + rng.normal(0, 0.2), 0.3
        c.z = rng.normal(0, 0.5)
        du = rng.normal(0, 0.1, n_ctrl)
        xi0 = np.array([y - MODEL.y_bar_v, yd, u_prev - MODEL.u_bar_v] + ([c.z] if eta > 0 else []))
        # P_a dU + Q_a xi_a + V R (eq. 11, 15-17), in deviations
        pred = c.p_a @ du + c.q_a @ xi0 + c.v @ np.full(c.v.shape[1], r - MODEL.y_bar_v)
        ref = simulate_augmented(eta, xi0, du, r - MODEL.y_bar_v, n_pred)
        np.testing.assert_allclose(pred, ref, rtol=1e-10, atol=1e-10)


def test_p_matrix_structure_matches_eq11() -> None:
    c = MpcController(MODEL, default_mpc_settings(prediction_horizon=20, control_horizon=4), None)
    a, b, cc, _ = augmented_model(MODEL, 0.0)
    p = c.p_a
    assert p.shape == (20, 4)
    assert np.all(p[np.triu_indices(4, 1)] == 0.0)
    assert p[19, 3] == pytest.approx((cc @ np.linalg.matrix_power(a, 16) @ b).item())
    np.testing.assert_allclose(c.q_a[2], (cc @ np.linalg.matrix_power(a, 3))[0])


def test_closed_form_equals_qp_when_nothing_is_active() -> None:
    s = default_mpc_settings()
    qp = MpcController(MODEL, s, make_solver("piqp"))
    cf = MpcController(MODEL, s, None)
    for r in (0.0, 0.01, -0.02):
        assert qp.step(0.0, 0.0, MODEL.u_bar_v, r) == SOLVED
        cf.step(0.0, 0.0, MODEL.u_bar_v, r)
        np.testing.assert_allclose(qp.candidate_v, cf.candidate_v, atol=1e-9)
        # the paper's formula, written out
        p, q = cf.p_a, cf.q_a
        xi = np.array([0.0, 0.0, 0.0])
        du = np.linalg.solve(p.T @ p + s.rho * np.eye(4), p.T @ (np.full(20, r) - q @ xi))
        np.testing.assert_allclose(cf.candidate_v, du, atol=1e-12)


def test_constraints_bind_and_soft_slack_is_reported() -> None:
    s = default_mpc_settings(y_min_v=-0.5, y_max_v=0.5, output_constraint="soft", rho=1.0)
    c = MpcController(MODEL, s, make_solver("piqp"))
    # far from the reference: the rate limit binds (the paper's rho = 1)
    assert c.step(0.0, 0.0, MODEL.u_bar_v, 0.45) == SOLVED
    assert abs(c.du_v) == pytest.approx(0.25, abs=1e-9)
    # already falling fast past the output limit: hard would be infeasible, soft reports slack
    assert c.step(0.6, 30.0, MODEL.u_bar_v, 0.45) == SOLVED
    assert c.slack_v > 1e-3
    hard = MpcController(MODEL, default_mpc_settings(y_min_v=-0.5, y_max_v=0.5, output_constraint="hard"),
                         make_solver("piqp"))
    assert hard.step(0.6, 30.0, MODEL.u_bar_v, 0.45) != SOLVED  # a status, not an exception
    assert hard.du_v == 0.0


def test_fallback_shifts_the_last_plan_then_holds() -> None:
    c = MpcController(MODEL, default_mpc_settings(), make_solver("piqp"))
    c.step(0.0, 0.0, MODEL.u_bar_v, 0.3)
    c.commit()
    plan = c.plan_v.copy()
    u = MODEL.u_bar_v + c.du_v
    assert c.fallback_du(u) == pytest.approx(np.clip(plan[1], -0.25, 0.25))
    assert c.fallback_du(u) == pytest.approx(np.clip(plan[2], -0.25, 0.25))
    assert c.fallback_du(u) == pytest.approx(np.clip(plan[3], -0.25, 0.25))
    assert c.fallback_du(u) == 0.0
    # near the input limit the shifted move is clipped to stay feasible
    c.step(0.0, 0.0, MODEL.u_bar_v, 0.3)
    c.commit()
    assert c.fallback_du(4.99) <= 0.01 + 1e-12


def test_a_step_that_is_not_committed_leaves_the_previous_plan() -> None:
    """A late solve: its answer is not applied, so the fallback shifts the *previous* plan."""
    c = MpcController(MODEL, default_mpc_settings(), make_solver("piqp"))
    c.step(0.0, 0.0, MODEL.u_bar_v, 0.3)
    c.commit()
    old = c.plan_v.copy()
    u = MODEL.u_bar_v + c.du_v
    c.step(0.01, -1.0, u, 0.3)  # solved, but (say) late: not committed
    assert not np.allclose(c.candidate_v, old)
    np.testing.assert_array_equal(c.plan_v, old)
    assert c.fallback_du(u) == pytest.approx(np.clip(old[1], -0.25, 0.25))


def test_hold_integral_makes_the_first_move_zero() -> None:
    c = MpcController(MODEL, default_mpc_settings(eta=0.1), make_solver("piqp"))
    u_held = MODEL.u_bar_v + 0.3  # what another law (the capture) found to hold the sphere
    c.hold_integral(0.05, 0.0, u_held, 0.05)
    assert c.z != 0.0
    assert c.step(0.05, 0.0, u_held, 0.05) == SOLVED and abs(c.du_v) < 1e-6
    plain = MpcController(MODEL, default_mpc_settings(eta=0.0), None)
    plain.hold_integral(0.05, 0.0, u_held, 0.05)
    assert plain.z == 0.0  # nothing to set without integral action


def test_take_over_continues_the_integral_state_and_the_plan() -> None:
    main = MpcController(MODEL, default_mpc_settings(eta=0.1), make_solver("piqp"))
    backup = MpcController(MODEL, default_mpc_settings(eta=0.1), None)
    main.z = 0.7
    main.step(0.0, 0.0, MODEL.u_bar_v, 0.1)
    main.commit()
    main.fallback_du(MODEL.u_bar_v)
    backup.take_over(main)
    assert backup.z == 0.7
    np.testing.assert_array_equal(backup.plan_v, main.plan_v)
    assert backup.fallback_du(MODEL.u_bar_v) == main.fallback_du(MODEL.u_bar_v)


def test_integral_state_follows_eq14() -> None:
    c = MpcController(MODEL, default_mpc_settings(eta=0.1), make_solver("piqp"))
    c.step(0.1, 0.0, MODEL.u_bar_v, 0.2)
    assert c.z == 0.0  # only integrate() moves it (the caller's anti-windup rule)
    c.integrate()
    assert c.z == pytest.approx(0.1)
    c.step(0.15, 0.0, MODEL.u_bar_v, 0.2)
    c.integrate()
    assert c.z == pytest.approx(0.15)
    c.reset()
    assert c.z == 0.0


@pytest.mark.parametrize("solver", ["piqp", "daqp", None])
@pytest.mark.parametrize(("eta", "y_v", "r_v"), [(0.05, 0.1, 0.1), (0.0, 0.01, 1.0)])
def test_steady_state_step_retains_nothing(solver: str | None, eta: float, y_v: float,
                                             r_v: float) -> None:
    """Holding a setpoint (integral on), and pinned at the rate limit (an active set)."""
    c = MpcController(MODEL, default_mpc_settings(eta=eta), make_solver(solver) if solver else None)
    for _ in range(50):  # warm up: caches, first active set
        c.step(y_v, 0.0, MODEL.u_bar_v, r_v)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(2000):
            c.step(y_v, 0.0, MODEL.u_bar_v, r_v)
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert now - base < 512, f"{now - base} bytes kept over 2000 steps"
    assert peak - base < 4096, f"peak {peak - base} bytes within a step"


def test_settings_the_matrices_cannot_be_built_from_are_refused() -> None:
    """What the schema checks is not checked again; what would crash the build is."""
    with pytest.raises(ValueError, match="control_horizon=5"):
        MpcController(MODEL, default_mpc_settings(prediction_horizon=4, control_horizon=5), None)
    with pytest.raises(ValueError, match="both be set"):
        MpcController(MODEL, default_mpc_settings(u_max_v=None), None)


@pytest.mark.parametrize("prediction", ["conditioned", "plain"])
@pytest.mark.parametrize("output", ["soft", "hard", "off"])
@pytest.mark.parametrize(("eta", "du_max", "u_lim"), [(0.1, 0.25, (-3.0, 5.0)),
                                                      (0.0, None, (-3.0, 5.0)),
                                                      (0.1, 0.25, (None, None))])
def test_the_affine_program_fills_the_qp_as_the_step_by_step_fill_does(
        prediction: str, output: str, eta: float, du_max: float | None,
        u_lim: tuple[float | None, float | None]) -> None:
    """One product (``_fill_qp``) gives the QP's ``f``, ``lo`` and ``hi`` of
    eqs. (12)-(13) as the step-by-step fill (``_gradient``, ``_fill_bounds``) does, to
    rounding, for states, references and inputs across the operating range; the rows
    without a bound keep it."""
    s = default_mpc_settings(prediction=prediction, output_constraint=output, eta=eta, du_max_v=du_max,
                    u_min_v=u_lim[0], u_max_v=u_lim[1], y_min_v=-1.5, y_max_v=1.8)
    c = MpcController(MODEL, s, make_solver("piqp"))
    d = c.qp
    rng = np.random.default_rng(7)
    for _ in range(50):
        y, dy, u_prev, r, dist = rng.uniform([-2, -40, -3, -1.5, -0.3], [2, 40, 5, 1.8, 0.3])
        c.z = float(rng.uniform(-1, 1))
        c._fill_state(y, dy, u_prev, dist)
        c._fill_qp(r, u_prev)
        new = d.f.copy(), d.lo.copy(), d.hi.copy()
        c._gradient(r, c._f_du)
        c._fill_bounds(u_prev)
        for got, want in zip(new, (d.f, d.lo, d.hi), strict=True):
            assert np.array_equal(np.isfinite(got), np.isfinite(want))
            fin = np.isfinite(want)
            np.testing.assert_allclose(got[fin], want[fin], rtol=1e-12, atol=1e-12)
            assert np.array_equal(got[~fin], want[~fin])
