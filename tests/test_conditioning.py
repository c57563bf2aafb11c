"""The conditioned condensed QP (``controller.prediction = "conditioned"``): the same
predictions and the same optimum as the plain one, and exact at long horizons.

Exactness at N = 200 is checked against the optimum of the plain problem built from the same
model in 80-digit decimal arithmetic (its Hessian's cond ~1e18 is out of reach of doubles),
with the active set read off the controller's answer and every KKT condition checked there.
"""

from __future__ import annotations

import decimal
from collections.abc import Callable
from decimal import Decimal

import numpy as np
import pytest

from maglev_rt.control import plant as pl
from maglev_rt.control.mpc import (
    MpcController,
    MpcSettings,
    augmented_model,
    condensed,
    conditioned_prediction,
)
from maglev_rt.control.qp import SOLVED, WarmStartSolver, make_solver
from tests.conftest import default_mpc_settings

MODEL = pl.prediction_model(pl.PlantParams(), 0.0, 0.005, "paper")


@pytest.mark.parametrize("eta", [0.0, 0.1])
@pytest.mark.parametrize(("n_pred", "n_ctrl"), [(20, 4), (20, 1), (20, 20), (50, 10)])
def test_conditioned_predictions_equal_the_plain_ones(eta: float, n_pred: int,
                                                      n_ctrl: int) -> None:
    a, b, c, _h = augmented_model(MODEL, eta)
    p, q = condensed(a, b, c, n_pred, n_ctrl)
    cp = conditioned_prediction(a, b, c, n_pred, n_ctrl)
    assert cp is not None
    rng = np.random.default_rng(0)
    for _ in range(10):
        xi = rng.normal(0, 0.3, a.shape[0])
        v = rng.normal(0, 0.3, n_ctrl)
        du = cp.lv @ v + cp.lx @ xi
        np.testing.assert_allclose(cp.p @ v + cp.q @ xi, p @ du + q @ xi, rtol=0, atol=1e-11)


def test_nothing_to_condition_without_an_unstable_mode() -> None:
    a = np.diag([0.9, 0.5])
    assert conditioned_prediction(a, np.ones((2, 1)), np.ones((1, 2)), 20, 4) is None


def _settings(n_pred: int, n_ctrl: int, prediction: str, eta: float = 0.0) -> MpcSettings:
    return default_mpc_settings(prediction_horizon=n_pred, control_horizon=n_ctrl, eta=eta,
                       du_max_v=0.25, u_min_v=-3.0, u_max_v=5.0, y_min_v=-0.9, y_max_v=0.9,
                       prediction=prediction)


def _closed_loop(ctrl: MpcController, n: int, seed: int,
                 check: Callable[[int, float, float, float, float], None] | None = None,
                 ) -> list[tuple[float, float, float, float]]:
    """Run ``ctrl`` in closed loop on its linear model (0.85 V steps and reversals, 0.01 V
    noise), calling ``check`` after each step; returns the controller's inputs."""
    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    u = MODEL.u_bar_v
    out = []
    for k in range(n):
        r = 0.85 if (k // 60) % 2 == 0 else -0.85
        y = float(x[0]) + rng.normal(0, 0.01)
        out.append((y, float(x[1]), u, r))
        assert ctrl.step(y, float(x[1]), u, r) == SOLVED, k
        if check is not None:
            check(k, y, float(x[1]), u, r)
        u = ctrl.u_cmd_v
        x = MODEL.ad @ x + MODEL.bd[:, 0] * (u - MODEL.u_bar_v)
    return out


def _closed_loop_states(n: int, seed: int) -> list[tuple[float, float, float, float]]:
    """Controller inputs that make the rate, input and output limits bind (N = 20, M = 4)."""
    return _closed_loop(MpcController(MODEL, _settings(20, 4, "plain"), make_solver("daqp")),
                        n, seed)


@pytest.mark.parametrize("eta", [0.0, 0.1])
def test_same_optimum_as_the_plain_formulation_at_n20(eta: float) -> None:
    plain = MpcController(MODEL, _settings(20, 4, "plain", eta), make_solver("piqp"))
    cond = MpcController(MODEL, _settings(20, 4, "conditioned", eta), make_solver("piqp"))
    assert cond.conditioned is not None and plain.conditioned is None
    assert np.linalg.cond(cond.k_unc) < np.linalg.cond(plain.k_unc)  # cond(H^-1) = cond(H)
    active = 0
    for y, yd, u, r in _closed_loop_states(360, 1):
        assert plain.step(y, yd, u, r) == SOLVED and cond.step(y, yd, u, r) == SOLVED
        np.testing.assert_allclose(cond.candidate_v, plain.candidate_v, rtol=0, atol=1e-9)
        assert abs(cond.slack_v - plain.slack_v) < 1e-9
        active += bool(np.any(np.abs(np.abs(plain.candidate_v) - 0.25) < 1e-9))
    assert active > 50  # the rate limit binds in a real share of the steps


# --------------------------------------------------------- exact reference, 80 digits
def _solve_dec(k: list[list[Decimal]], rhs: list[Decimal]) -> list[Decimal]:
    """Gaussian elimination with partial pivoting (decimal arithmetic)."""
    n = len(rhs)
    m = [[*row, rhs[i]] for i, row in enumerate(k)]
    for col in range(n):
        piv = max(range(col, n), key=lambda i: abs(m[i][col]))
        if m[piv][col] == 0:
            raise ZeroDivisionError("singular")
        m[col], m[piv] = m[piv], m[col]
        for i in range(col + 1, n):
            fac = m[i][col] / m[col][col]
            if fac:
                for j in range(col, n + 1):
                    m[i][j] -= fac * m[col][j]
    x = [Decimal(0)] * n
    for i in reversed(range(n)):
        x[i] = (m[i][n] - sum(m[i][j] * x[j] for j in range(i + 1, n))) / m[i][i]
    return x


def _exact_check(ctrl: MpcController, y: float, yd: float, u: float, r: float) -> float:
    """Distance of the controller's (moves, slack) to the exact optimum of the *plain* soft
    problem of the same model, all in 80-digit decimals; raises if the KKT conditions do
    not hold at the active set read off the controller's answer."""
    s = ctrl.settings
    n_pred, m = s.prediction_horizon, s.control_horizon
    with decimal.localcontext() as ctx:
        ctx.prec = 80
        a, b, c, _h = augmented_model(MODEL, 0.0)
        dA = [[Decimal(float(v)) for v in row] for row in a]
        dB = [Decimal(float(v)) for v in b[:, 0]]
        dC = [Decimal(float(v)) for v in c[0]]
        nx = len(dB)
        xi = [Decimal(y - MODEL.y_bar_v), Decimal(yd), Decimal(u - MODEL.u_bar_v)]

        def mv(mat: list[list[Decimal]], vec: list[Decimal]) -> list[Decimal]:
            return [sum((mat[i][j] * vec[j] for j in range(nx)), Decimal(0)) for i in range(nx)]

        # free response Q xi and impulse responses C A^k B
        qx, mk = [], []
        st, imp = xi, dB
        for _ in range(n_pred):
            mk.append(sum((dC[j] * imp[j] for j in range(nx)), Decimal(0)))
            st = mv(dA, st)
            imp = mv(dA, imp)
            qx.append(sum((dC[j] * st[j] for j in range(nx)), Decimal(0)))
        p = [[mk[i - j] if j <= i else Decimal(0) for j in range(m)] for i in range(n_pred)]
        nv = m + 1  # moves and the slack
        r_dev = Decimal(r - MODEL.y_bar_v)
        hq = [[sum((p[k][i] * p[k][j] for k in range(n_pred)), Decimal(0))
               + (Decimal(s.rho) if i == j else 0) for j in range(m)] + [Decimal(0)]
              for i in range(m)]
        hq.append([Decimal(0)] * m + [Decimal("0.01")])
        fq = [sum((p[k][i] * (qx[k] - r_dev) for k in range(n_pred)), Decimal(0))
              for i in range(m)] + [Decimal(s.slack_weight)]
        # one-sided rows a x <= b
        rows: list[tuple[list[Decimal], Decimal]] = []
        du_max = Decimal(s.du_max_v)
        for i in range(m):
            e = [Decimal(0)] * nv
            e[i] = Decimal(1)
            rows += [(e, du_max), ([-v for v in e], du_max)]
        assert s.u_min_v is not None and s.u_max_v is not None
        for i in range(m):
            e = [Decimal(1) if j <= i else Decimal(0) for j in range(m)] + [Decimal(0)]
            rows += [(e, Decimal(s.u_max_v) - Decimal(u)),
                     ([-v for v in e], Decimal(u) - Decimal(s.u_min_v))]
        ymax = Decimal(s.y_max_v - MODEL.y_bar_v)
        ymin = Decimal(s.y_min_v - MODEL.y_bar_v)
        for k in range(n_pred):
            rows += [(p[k] + [Decimal(-1)], ymax - qx[k]),
                     ([-v for v in p[k]] + [Decimal(-1)], qx[k] - ymin)]
        rows.append(([Decimal(0)] * m + [Decimal(-1)], Decimal(0)))
        cand = [Decimal(float(v)) for v in ctrl.candidate_v] + [Decimal(ctrl.slack_v)]
        act = _plain_rows(ctrl)
        na = len(act)
        kkt = [[Decimal(0)] * (nv + na) for _ in range(nv + na)]
        for i in range(nv):
            for j in range(nv):
                kkt[i][j] = hq[i][j]
        for t, ri in enumerate(act):
            for j in range(nv):
                kkt[nv + t][j] = kkt[j][nv + t] = rows[ri][0][j]
        sol = _solve_dec(kkt, [-v for v in fq] + [rows[ri][1] for ri in act])
        x, lam = sol[:nv], sol[nv:]
        worst_viol = max(sum((av[j] * x[j] for j in range(nv)), Decimal(0)) - bv
                         for av, bv in rows)
        assert worst_viol <= Decimal("1e-12"), worst_viol
        if lam:
            assert min(lam) >= Decimal("-1e-9"), min(lam)
        return float(max(abs(x[i] - cand[i]) for i in range(nv)))


def _plain_rows(ctrl: MpcController) -> list[int]:
    """The warm start's certified active set of the conditioned QP, as rows of the plain
    problem of :func:`_exact_check` (``[du+, du-] * M, [u+, u-] * M, [y_hi, y_lo] * N,
    slack``)."""
    s = ctrl.settings
    m, n_pred = s.control_horizon, s.prediction_horizon
    solver = ctrl.solver
    assert isinstance(solver, WarmStartSolver), "no certified active set"
    n = ctrl.qp.n
    na = n + ctrl.qp.m
    out = []
    for r in solver.active_rows().tolist():
        upper, base = r < na, r % na
        if base < n:
            if base < m - 1:
                out.append(2 * base + (0 if upper else 1))
            elif base == m:
                assert not upper
                out.append(4 * m + 2 * n_pred)  # slack >= 0
            else:
                raise AssertionError("omega has no bounds")
            continue
        t = base - n
        if ctrl._du_row:
            if t == 0:
                out.append(2 * (m - 1) + (0 if upper else 1))
                continue
            t -= 1
        if t < m:
            out.append(2 * m + 2 * t + (0 if upper else 1))
            continue
        t -= m
        if t < n_pred:  # [P 1] v >= y_min - Q xi: the lower side
            assert not upper
            out.append(4 * m + 2 * t + 1)
        else:
            assert upper
            out.append(4 * m + 2 * (t - n_pred))
    return out


@pytest.mark.parametrize("n_ctrl", [2, 4, 10])
def test_exact_at_n200(n_ctrl: int) -> None:
    """N = 200 (1 s of horizon at 200 Hz): every step within 1e-9 V of the exact optimum of
    the plain problem (whose double-precision Hessian has cond ~1e16-1e19), warm start and
    continuation included."""
    ctrl = MpcController(MODEL, _settings(200, n_ctrl, "conditioned"), make_solver("piqp"))
    assert np.linalg.cond(ctrl.k_unc) < 1e6  # cond(H^-1) = cond(H)
    worst = [0.0]
    active = [0]

    def check(k: int, y: float, yd: float, u: float, r: float) -> None:
        if k % 8 == 0:
            worst[0] = max(worst[0], _exact_check(ctrl, y, yd, u, r))
            active[0] += bool(np.any(np.abs(np.abs(ctrl.candidate_v) - 0.25) < 1e-9))

    _closed_loop(ctrl, 240, 2, check)
    assert worst[0] < 1e-9, worst
    assert active[0] >= 3


@pytest.mark.parametrize("output", ["soft", "hard", "off"])
@pytest.mark.parametrize(("du_max", "u_lim"), [(0.25, True), (None, True), (0.25, False),
                                               (None, False)])
@pytest.mark.parametrize("n_ctrl", [1, 4])
def test_same_optimum_for_every_constraint_setting(output: str, du_max: float | None,
                                                   u_lim: bool, n_ctrl: int) -> None:
    """Rate row or none, input rows or none, soft/hard/no output rows, M = 1 (the only
    variable is the unstable amplitude) and M = 4."""
    def settings(prediction: str) -> MpcSettings:
        return default_mpc_settings(prediction_horizon=20, control_horizon=n_ctrl, du_max_v=du_max,
                           u_min_v=-3.0 if u_lim else None, u_max_v=5.0 if u_lim else None,
                           y_min_v=-0.9, y_max_v=0.9, output_constraint=output,
                           prediction=prediction)
    plain = MpcController(MODEL, settings("plain"), make_solver("daqp"))
    cond = MpcController(MODEL, settings("conditioned"), make_solver("piqp"))
    for y, yd, u, r in _closed_loop_states(120, 3)[::4]:
        sp, sc = plain.step(y, yd, u, r), cond.step(y, yd, u, r)
        assert (sp == SOLVED) == (sc == SOLVED)  # hard limits may be infeasible for both
        if sp == SOLVED:
            np.testing.assert_allclose(cond.candidate_v, plain.candidate_v, rtol=0, atol=1e-8)
