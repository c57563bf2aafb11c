"""The QP layer on >= 10,000 QPs recorded from closed-loop runs with active constraints.

The warm-started path and piqp alone must agree with an independent solver (daqp) to
1e-6, and every warm-path answer must satisfy the KKT conditions (checked here from
scratch, not with the warm start's own multipliers).
"""

from __future__ import annotations

import numpy as np
import pytest

from maglev_rt.control.qp import (
    PATH_FULL,
    PATH_WARM,
    SOLVED,
    DaqpSolver,
    PiqpSolver,
    QpData,
    WarmStartSolver,
)
from tools.qp_sequence import fresh, record_sequence


@pytest.fixture(scope="module")
def recorded() -> tuple[QpData, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """>= 10,000 QPs: 0.85 V steps and reversals, noise, tight output limits, a weak driver."""
    data, log = record_sequence(13.0)
    assert len(log) >= 10_000
    return data, log


def _kkt_ok(d: QpData, x: np.ndarray, tol: float = 1e-7) -> bool:
    """Primal feasibility, stationarity and multiplier signs, from scratch."""
    a = np.vstack([np.eye(d.n), d.g])
    lo, hi = np.concatenate([d.xl, d.lo]), np.concatenate([d.xu, d.hi])
    ax = a @ x
    scale = 1.0 + np.abs(np.where(np.isfinite(hi), hi, 0.0))
    if np.any(ax > hi + tol * scale) or np.any(ax < lo - tol * np.abs(np.where(np.isfinite(lo), lo, 0)) - tol):
        return False
    up = np.isfinite(hi) & (np.abs(ax - hi) <= 1e-8 * scale)
    dn = np.isfinite(lo) & (np.abs(ax - lo) <= 1e-8 * (1 + np.abs(np.where(np.isfinite(lo), lo, 0)))) & ~up
    act = np.flatnonzero(up | dn)
    grad = d.h @ x + d.f
    if act.size == 0:
        return bool(np.linalg.norm(grad) <= 1e-7 * (1 + np.linalg.norm(d.f)))
    lam, *_ = np.linalg.lstsq(a[act].T, -grad, rcond=None)
    resid = np.linalg.norm(a[act].T @ lam + grad)
    signs = np.where(up[act], 1.0, -1.0) * lam
    return bool(resid <= 1e-7 * (1 + np.linalg.norm(d.f)) and signs.min() >= -1e-7)


def test_recorded_qps_exercise_every_constraint(recorded) -> None:
    data, log = recorded
    ref = DaqpSolver()
    d = fresh(data)
    ref.setup(d)
    m = 4
    active = {"du": 0, "u": 0, "y": 0, "slack": 0}
    for f, lo, hi in log:
        d.f[:], d.lo[:], d.hi[:] = f, lo, hi
        assert ref.solve() == SOLVED
        x = ref.x
        active["du"] += bool(np.any(np.abs(np.abs(x[:m]) - 0.25) < 1e-9))
        gx = d.g @ x
        active["u"] += bool(np.any((np.abs(gx[:m] - lo[:m]) < 1e-9) | (np.abs(gx[:m] - hi[:m]) < 1e-9)))
        ylo = np.abs(gx[m:m + 20] - lo[m:m + 20]) < 1e-9
        yhi = np.abs(gx[m + 20:] - hi[m + 20:]) < 1e-9
        active["y"] += bool(np.any(ylo | yhi))
        active["slack"] += bool(x[-1] > 1e-9)
    # every kind of constraint is active in a real share of the sequence
    assert active["du"] > 500 and active["u"] > 50 and active["y"] > 50, active


def test_warm_path_and_piqp_agree_with_daqp(recorded) -> None:
    data, log = recorded
    solvers = {"warm": WarmStartSolver(PiqpSolver(max_iter=100)), "piqp": PiqpSolver(max_iter=100),
               "daqp": DaqpSolver()}
    datas = {k: fresh(data) for k in solvers}
    for k, s in solvers.items():
        s.setup(datas[k])
    worst = {"warm": 0.0, "piqp": 0.0}
    paths = {PATH_WARM: 0, PATH_FULL: 0}
    kkt_fail = 0
    for f, lo, hi in log:
        for k, s in solvers.items():
            dd = datas[k]
            dd.f[:], dd.lo[:], dd.hi[:] = f, lo, hi
            assert s.solve() == SOLVED, k
        ref = solvers["daqp"].x
        scale = 1.0 + np.abs(ref).max()
        for k in worst:
            worst[k] = max(worst[k], float(np.abs(solvers[k].x - ref).max() / scale))
        w = solvers["warm"]
        paths[w.path] += 1
        if w.path == PATH_WARM and not _kkt_ok(datas["warm"], w.x):
            kkt_fail += 1
    assert worst["warm"] < 1e-6, worst
    assert worst["piqp"] < 1e-6, worst
    assert kkt_fail == 0
    # the warm start is doing the work on most steps, and piqp still runs when the set changes
    assert paths[PATH_WARM] > 0.8 * len(log) and paths[PATH_FULL] > 50, paths


def test_failed_solve_is_a_status_not_an_exception() -> None:
    h = np.eye(2)
    g = np.array([[1.0, 0.0], [1.0, 0.0]])
    for s in (PiqpSolver(), DaqpSolver(), WarmStartSolver(PiqpSolver())):
        d = QpData(h, g, np.full(2, -np.inf), np.full(2, np.inf))
        d.lo[:] = [1.0, -np.inf]
        d.hi[:] = [np.inf, 0.0]  # x0 >= 1 and x0 <= 0: infeasible
        s.setup(d)
        assert s.solve() != SOLVED


def test_shapes_are_validated_once_at_setup() -> None:
    with pytest.raises(ValueError, match="G must be"):
        QpData(np.eye(3), np.zeros((2, 2)), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="xl must have shape"):
        QpData(np.eye(2), np.zeros((1, 2)), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="symmetric"):
        QpData(np.array([[1.0, 1.0], [0.0, 1.0]]), np.zeros((0, 2)), np.zeros(2), np.zeros(2))
    d = QpData(np.eye(2), np.ones((1, 2)), np.full(2, -1.0), np.full(2, 1.0))
    with pytest.raises(ValueError, match="no finite bound"):
        PiqpSolver().setup(d)  # both bounds infinite: piqp would silently zero the row
