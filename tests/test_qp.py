"""The QP layer on >= 10,000 QPs recorded from closed-loop runs with active constraints.

The warm-started path and piqp alone must agree with an independent solver (daqp) to
1e-6, and every warm-path answer must satisfy the KKT conditions (checked here from
scratch, not with the warm start's own multipliers).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from maglev_rt.control.qp import (
    BAD_ANSWER,
    BAD_DATA,
    FAILED,
    INFEASIBLE,
    MAX_ITER,
    NUMERICS,
    PATH_CONTINUED,
    PATH_FULL,
    PATH_INEXACT,
    PATH_NAMES,
    PATH_WARM,
    SOLVED,
    STATUS_NAMES,
    TIME_LIMIT,
    DaqpSolver,
    PiqpSolver,
    QpData,
    QpSolver,
    WarmStartSolver,
    make_solver,
)
from tests.qp_reference import ReferenceSolver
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
    paths = dict.fromkeys(PATH_NAMES, 0)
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
        if w.path in (PATH_WARM, PATH_CONTINUED) and not _kkt_ok(datas["warm"], w.x):
            kkt_fail += 1
    assert worst["warm"] < 1e-6, worst
    assert worst["piqp"] < 1e-6, worst
    assert kkt_fail == 0
    # the warm start is doing the work on most steps, the continuation when the set changes;
    # nothing is left uncertified
    assert paths[PATH_WARM] > 0.8 * len(log) and paths[PATH_CONTINUED] > 50, paths
    assert paths[PATH_INEXACT] == 0, paths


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


# ------------------------------------------------------------- continuation
def random_qp(rng: np.random.Generator, n: int, m: int) -> QpData:
    a = rng.standard_normal((n, n))
    d = QpData(a @ a.T + 0.1 * np.eye(n), rng.standard_normal((m, n)), np.full(n, -1.0),
               np.full(n, 1.0))
    d.lo[:] = -1.0
    d.hi[:] = 1.0
    return d


class _Fixed(QpSolver):
    """A backend that reports ``SOLVED`` with a fixed, wrong answer (for the polish)."""

    name = "fixed"

    def _setup(self, data: QpData) -> None:
        pass

    def _solve(self) -> int:
        self.x[:] = 0.0
        self.iterations = 7
        return SOLVED


def _walking_gradients() -> list[np.ndarray]:
    """300 gradients of a 5-variable QP that walk its optimum across many active sets."""
    return [4.0 * np.array([np.sin(t), np.cos(1.3 * t), np.sin(0.7 * t + 1), np.cos(t), 0.5])
            for t in np.linspace(0.0, 6.0, 300)]


def test_continuation_follows_active_set_changes() -> None:
    """Gradients that walk the optimum across many active sets: every change is
    certified by the continuation (no backend call), and the answers are daqp's."""
    rng = np.random.default_rng(1)
    d = random_qp(rng, 5, 8)
    dq = fresh_copy(d)
    w, ref = WarmStartSolver(PiqpSolver(max_iter=100)), DaqpSolver()
    w.setup(d)
    ref.setup(dq)
    counts = dict.fromkeys(PATH_NAMES, 0)
    for f in _walking_gradients():
        d.f[:] = dq.f[:] = f
        assert w.solve() == SOLVED and ref.solve() == SOLVED
        counts[w.path] += 1
        assert np.abs(w.x - ref.x).max() < 1e-7
        assert _kkt_ok(d, w.x)
    assert counts[PATH_CONTINUED] > 20 and counts[PATH_INEXACT] == 0, counts
    assert counts[PATH_FULL] <= 2, counts  # the continuation, not piqp, follows the changes


def test_continuation_borders_kkt_inverses_as_exact_as_an_inverse() -> None:
    """The continuation's sets are made by bordering or downdating a neighbour's KKT
    inverse (never from scratch: that is the backstop's polish only), and each is the KKT
    matrix's inverse to rounding, as ``np.linalg.inv`` computes it (read off the
    reference, which the compiled walk follows bit for bit: ``tests/test_qp_kernel.py``)."""
    rng = np.random.default_rng(1)
    d = random_qp(rng, 5, 8)
    dc = fresh_copy(d)
    w = ReferenceSolver(PiqpSolver(max_iter=100))
    w.setup(d)
    wc = WarmStartSolver(PiqpSolver(max_iter=100))
    wc.setup(dc)
    scratch: list[object] = []
    for s in (w, wc):  # a set from scratch starts from its range-space factor
        real = s._minv
        s._minv = lambda rows, real=real: scratch.append(rows) or real(rows)  # type: ignore[method-assign, misc]
    for f in _walking_gradients():
        d.f[:] = dc.f[:] = f
        assert w.solve() == SOLVED and wc.solve() == SOLVED
        assert wc.path == w.path and wc.iterations == w.iterations
    assert not scratch, scratch
    assert wc.cached_sets() == w.cached_sets()
    n = d.n
    entries = [e for e in w._slots if not e.bad and e.idx.size]
    assert len(entries) > 10, len(entries)
    for e in entries:
        sel = np.concatenate((np.arange(n), e.idx + n))
        ref = np.linalg.inv(w._kkt_all[np.ix_(sel, sel)])
        assert np.abs(e.kinv - ref).max() <= 1e-10 * np.abs(ref).max(), e.idx
        assert w._check(e.idx, e.kinv.copy(), False) <= w.kkt_rtol


def fresh_copy(d: QpData) -> QpData:
    c = QpData(d.h, d.g, d.xl, d.xu)
    c.f[:], c.lo[:], c.hi[:] = d.f, d.lo, d.hi
    return c


def test_continuation_at_a_degenerate_vertex() -> None:
    """More rows active at the optimum than variables (three lines through one point, and
    a row repeated): the swap rule or the backend still ends in the certified optimum."""
    h = np.eye(2)
    g = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    d = QpData(h, g, np.full(2, -5.0), np.full(2, 5.0))
    d.lo[:] = -np.inf
    d.hi[:] = [1.0, 1.0, 2.0, 2.0]
    w = WarmStartSolver(PiqpSolver(max_iter=100))
    w.setup(d)
    for f in ([0.0, 0.0], [-3.0, -3.0], [-3.0, 0.5], [-3.0, -3.0], [0.0, 0.0], [-3.0, -3.0]):
        d.f[:] = f
        assert w.solve() == SOLVED
        expect = np.minimum(-np.array(f), 1.0)
        assert np.abs(w.x - expect).max() < 1e-9, (f, w.x, PATH_NAMES[w.path])
        assert w.path != PATH_INEXACT


def test_a_swap_borders_the_smaller_set_without_making_it_an_entry() -> None:
    """A row that depends on the active set (two rows already active in 2 variables) is
    added by a swap: drop ``x <= 1``, add ``x + y <= 1.5``. The set in between is a step of
    the swap, not a set the walk stops at: no factor is made for it, and the walk still
    ends in the certified optimum (the compiled walk and the reference alike)."""
    d = QpData(np.eye(2), np.array([[1.0, 1.0]]), np.full(2, -5.0), np.full(2, 1.0))
    d.hi[:] = 10.0
    d.f[:] = [-3.0, -3.0]
    dc = fresh_copy(d)
    w = ReferenceSolver(PiqpSolver(max_iter=100))
    w.setup(d)
    wc = WarmStartSolver(PiqpSolver(max_iter=100))
    wc.setup(dc)
    for s in (w, wc):
        assert s.solve() == SOLVED and s.path == PATH_CONTINUED  # rows 0 then 1: x = y = 1
        np.testing.assert_allclose(s.x, [1.0, 1.0], atol=1e-12)
    sets_c = wc.cached_sets()
    assert w.factors(np.array([0, 1])) is not None and w._lookup(np.array([1])) == -1
    made: list[tuple[int, ...]] = []  # every new set is stored (and checked) there
    real = w._store
    w._store = lambda rows, *a: made.append(tuple(rows)) or real(rows, *a)  # type: ignore[method-assign]
    d.hi[:] = dc.hi[:] = 1.5  # row 2 (x + y <= 1.5) is violated and depends on rows 0 and 1
    for s in (w, wc):
        assert s.solve() == SOLVED and s.path == PATH_CONTINUED
        np.testing.assert_allclose(s.x, [0.75, 0.75], atol=1e-12)
    assert made == [(1, 2), (2,)], made  # the swap's result, then the drop; never (1,)
    assert wc.cached_sets() == sets_c + 2  # the same two sets
    assert wc._walker.has(np.array([1, 2])) and wc._walker.has(np.array([2]))
    assert not wc._walker.has(np.array([1]))


def test_continuation_cap_reached_falls_back_to_piqp() -> None:
    """``max_changes = 0``: an active-set change goes to piqp, polished and certified."""
    rng = np.random.default_rng(2)
    d = random_qp(rng, 4, 6)
    dq = fresh_copy(d)
    w, ref = WarmStartSolver(PiqpSolver(max_iter=100), max_changes=0), DaqpSolver()
    w.setup(d)
    ref.setup(dq)
    d.f[:] = dq.f[:] = [0.0, 0.0, 0.0, 0.0]
    assert w.solve() == SOLVED and w.path == PATH_WARM  # the unconstrained optimum, x = 0
    d.f[:] = dq.f[:] = [30.0, -20.0, 10.0, 5.0]  # far outside: several rows become active
    assert w.solve() == SOLVED and ref.solve() == SOLVED
    assert w.path == PATH_FULL and w.iterations > 0  # piqp's iterations
    assert np.abs(w.x - ref.x).max() < 1e-7
    assert w.solve() == SOLVED and w.path == PATH_WARM  # the polished set is kept


class _Counting(PiqpSolver):
    """piqp that counts its solves."""

    calls = 0

    def _solve(self) -> int:
        self.calls += 1
        return super()._solve()


def test_time_budget_stops_the_continuation_and_never_starts_the_backend(monkeypatch) -> None:
    """A solve past ``time_budget_ns`` returns ``TIME_LIMIT`` (the deadline monitor's
    ``qp_late``) without starting piqp; the walk's progress is kept: the next solve
    continues from the set it had reached and certifies the optimum exactly."""
    from maglev_rt.control import qp as qp_module

    rng = np.random.default_rng(2)
    d = random_qp(rng, 4, 6)
    dq = fresh_copy(d)
    far = [30.0, -20.0, 10.0, 5.0]  # several rows become active
    # the changes an unbounded continuation needs from x = 0 to there
    free = WarmStartSolver(PiqpSolver(max_iter=100))
    free.setup(fresh_copy(d))
    assert free.solve() == SOLVED
    free.data.f[:] = far  # type: ignore[union-attr]
    assert free.solve() == SOLVED and free.path == PATH_CONTINUED
    needed = free.iterations
    assert needed >= 3

    ticks = iter(range(10**6))  # a clock that advances 1 ns per reading
    monkeypatch.setattr(qp_module, "_perf_ns", lambda: next(ticks))
    backend = _Counting(max_iter=100)
    w, ref = ReferenceSolver(backend), DaqpSolver()  # the reference reads Python's clock
    w.setup(d)
    ref.setup(dq)
    assert w.solve() == SOLVED and w.path == PATH_WARM
    d.f[:] = dq.f[:] = far
    w.time_budget_ns = 2  # two changes, then the budget is spent
    assert w.solve() == TIME_LIMIT
    assert backend.calls == 0 and w.iterations == 2
    w.time_budget_ns = None
    assert w.solve() == SOLVED and ref.solve() == SOLVED
    assert w.path == PATH_CONTINUED and backend.calls == 0
    assert w.iterations == needed - 2  # continued from where the walk stopped
    assert np.abs(w.x - ref.x).max() < 1e-7


def test_time_budget_stops_the_compiled_walk_and_never_starts_the_backend() -> None:
    """The compiled walk reads the clock itself (``CLOCK_MONOTONIC``, ``perf_counter_ns``'s):
    with a budget of 1 ns it stops at its first change with ``TIME_LIMIT``, piqp is not
    started, and the next solve without a budget certifies the optimum from there."""
    rng = np.random.default_rng(2)
    d = random_qp(rng, 4, 6)
    dq = fresh_copy(d)
    backend = _Counting(max_iter=100)
    w, ref = WarmStartSolver(backend), DaqpSolver()
    w.setup(d)
    ref.setup(dq)
    assert w.solve() == SOLVED and w.path == PATH_WARM
    d.f[:] = dq.f[:] = [30.0, -20.0, 10.0, 5.0]
    w.time_budget_ns = 1
    assert w.solve() == TIME_LIMIT
    assert backend.calls == 0 and w.iterations == 0
    w.time_budget_ns = None
    assert w.solve() == SOLVED and ref.solve() == SOLVED
    assert w.path == PATH_CONTINUED and backend.calls == 0 and w.iterations >= 3
    assert np.abs(w.x - ref.x).max() < 1e-7


def test_a_solve_stopped_at_its_budget_is_judged_late() -> None:
    from maglev_rt.config.schema import DeadlineConfig
    from maglev_rt.runtime.deadline import QP_LATE, QP_MAX_ITER, DeadlineMonitor

    m = DeadlineMonitor(DeadlineConfig(), 0.005)
    assert m.judge_qp(TIME_LIMIT, 0) == QP_LATE  # whatever the time it reports
    assert m.judge_qp(SOLVED, 3_000_000) == QP_LATE
    assert m.judge_qp(SOLVED, 1_000) == 0
    assert m.judge_qp(MAX_ITER, 0) == QP_MAX_ITER


def test_the_session_gives_the_solver_the_period_as_budget_on_the_real_clock_only() -> None:
    from maglev_rt.config import Config
    from maglev_rt.runtime.session import build_session, qp_solvers

    cfg = Config()
    real = build_session(cfg, "real", 0.1, open_device=False)
    virtual = build_session(cfg, "virtual", 0.1, open_device=False)
    (s_real,), (s_virtual,) = qp_solvers(real.controller), qp_solvers(virtual.controller)
    assert s_real.time_budget_ns == round(cfg.loop.period_s * 1e9)
    assert s_virtual.time_budget_ns is None  # deterministic runs


def test_polish_failure_is_inexact_not_solved_exactly() -> None:
    """The backend says solved but no active set read off its answer certifies (and the
    continuation may not change any): the outcome is the ``inexact`` path, the backend's
    answer is returned as it is (the warm start keeps its previous set)."""
    d = QpData(np.eye(2), np.array([[1.0, 1.0]]), np.full(2, -5.0), np.full(2, 5.0))
    d.lo[:] = -np.inf
    d.hi[:] = 1.0
    w = WarmStartSolver(_Fixed(), max_changes=0)
    w.setup(d)
    d.f[:] = [-3.0, -3.0]  # optimum (0.5, 0.5) on the row; the backend says (0, 0)
    assert w.solve() == SOLVED
    assert w.path == PATH_INEXACT and np.all(w.x == 0.0) and w.iterations == 7
    w2 = WarmStartSolver(_Fixed())  # with the continuation, the backend is not needed
    d2 = fresh_copy(d)
    w2.setup(d2)
    assert w2.solve() == SOLVED and w2.path == PATH_CONTINUED
    assert np.abs(w2.x - 0.5).max() < 1e-12


def test_certificate_checks_the_kkt_residual() -> None:
    """A factor whose solution is feasible with the right signs but not stationary is
    rejected (a corrupted KKT inverse, in the reference: the compiled walk's factors are
    not reachable), and one made for an ill-posed set fails its measured residual."""
    rng = np.random.default_rng(3)
    d = random_qp(rng, 4, 6)
    w = ReferenceSolver(PiqpSolver(max_iter=100))
    w.setup(d)
    d.f[:] = 0.1
    assert w.solve() == SOLVED and w.path == PATH_WARM
    i = w._cur
    assert w._certify(i) and w._stationary(i)
    w._slots[i].kinv[:4, :4] *= 1.0 + 1e-6  # still feasible, multipliers still fine
    assert w._certify(i) and not w._stationary(i)
    # the residual of a factor is measured when it is made: nearly dependent rows fail it
    rows = np.array([4, 5])
    bad = w._assemble(rows, np.array([[1e17, 0.0], [0.0, 1.0]]))
    assert not w._check(rows, bad.copy(), True) <= w.kkt_rtol
    wc = WarmStartSolver(PiqpSolver(max_iter=100))
    wc.setup(fresh_copy(d))
    assert not wc._walker.insert(rows, bad)


def test_warm_changes_neither_the_answers_nor_the_paths(recorded) -> None:
    """The loop's prewarm (the certificate on the previous data) leaves every answer, path
    and iteration count as it would have been."""
    data, log = recorded
    plain, warmed = WarmStartSolver(PiqpSolver(max_iter=100)), WarmStartSolver(PiqpSolver(max_iter=100))
    d1, d2 = fresh(data), fresh(data)
    plain.setup(d1)
    warmed.setup(d2)
    for f, lo, hi in log[:3000]:
        warmed.warm()
        for d in (d1, d2):
            d.f[:], d.lo[:], d.hi[:] = f, lo, hi
        assert plain.solve() == warmed.solve() == SOLVED
        assert plain.path == warmed.path and plain.iterations == warmed.iterations
        assert np.array_equal(plain.x, warmed.x)


_WALKS = [WarmStartSolver, ReferenceSolver]


class _Infeasible(QpSolver):
    """A backend that reports every problem infeasible."""

    name = "infeasible"

    def _setup(self, data: QpData) -> None:
        pass

    def _solve(self) -> int:
        return INFEASIBLE


@pytest.mark.parametrize("walk", _WALKS)
def test_an_empty_set_that_fails_its_check_sends_every_solve_to_the_backend(walk: type) -> None:
    """An H so ill-conditioned (eigenvalues 1, 1e-3, 1e-10, rotated) that the empty set's
    KKT inverse fails its measured residual: setup does not raise, and the solve is the
    backend's, uncertified, in either walk."""
    qm, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))
    h = qm @ np.diag([1.0, 1e-3, 1e-10]) @ qm.T
    d = QpData(0.5 * (h + h.T), np.array([[1.0, 1.0, 0.0]]), np.full(3, -5.0), np.full(3, 5.0))
    d.hi[:] = 1.0
    d.f[:] = [0.1, 0.2, 0.3]
    w, ref = walk(DaqpSolver()), DaqpSolver()
    w.setup(d)
    ref.setup(fresh_copy(d))
    assert w.solve() == SOLVED and ref.solve() == SOLVED
    assert w.path == PATH_INEXACT and np.abs(w.x - ref.x).max() < 1e-6
    assert w.active_rows().size == 0


@pytest.mark.parametrize("walk", _WALKS)
def test_a_violated_zero_row_ends_the_walk_without_an_exception(walk: type) -> None:
    """``0 x <= -1`` depends on the empty set (no swap possible): the walk fails, the
    backend decides (here: infeasible), nothing raises."""
    d = QpData(np.eye(2), np.array([[0.0, 0.0]]), np.full(2, -5.0), np.full(2, 5.0))
    d.hi[:] = -1.0
    w = walk(_Infeasible())
    w.setup(d)
    assert w.solve() == INFEASIBLE


def test_a_float_time_budget_is_accepted() -> None:
    """``time_budget_ns`` set from ``period_s * 1e9`` without rounding still solves."""
    d = QpData(np.eye(2), np.array([[1.0, 1.0]]), np.full(2, -5.0), np.full(2, 5.0))
    d.hi[:] = 1.0
    d.f[:] = [-3.0, -3.0]
    w = WarmStartSolver(DaqpSolver())
    w.setup(d)
    w.time_budget_ns = 5e6  # type: ignore[assignment]
    assert w.solve() == SOLVED and w.path == PATH_CONTINUED
    np.testing.assert_allclose(w.x, [0.5, 0.5], atol=1e-12)


# ------------------------------------------------------------- the checks
_BACKENDS = {"daqp": lambda: make_solver("daqp", warm_start=False),
             "piqp": lambda: make_solver("piqp", warm_start=False),
             "warm+daqp": lambda: make_solver("daqp"), "warm+piqp": lambda: make_solver("piqp")}


def _zero_row_qp() -> QpData:
    """``x`` in the box [-1, 1]^2 and one row ``0 x in [lo, hi]`` (feasible at [-1, 1])."""
    d = QpData(np.eye(2), np.zeros((1, 2)), np.full(2, -1.0), np.full(2, 1.0))
    d.lo[:], d.hi[:] = -1.0, 1.0
    return d


@pytest.mark.parametrize("name", _BACKENDS)
def test_the_issues_reproduction_is_never_solved(name: str) -> None:
    """Issue 30: a NaN in the gradient, then an infeasible row (``0 x in [0.5, 1]``) with a
    clean gradient: neither is ``SOLVED`` (daqp said ``SOLVED`` with ``x = [nan, -0.1]``
    both times), each with its reason, and the next clean QP is solved exactly."""
    s = _BACKENDS[name]()
    d = _zero_row_qp()
    s.setup(d)
    d.f[:] = [0.1, 0.1]
    assert s.solve() == SOLVED and np.abs(s.x + 0.1).max() < 1e-8
    d.f[0] = np.nan
    assert s.solve() == BAD_DATA and s.reason == "f has a NaN or an infinity"
    d.f[:] = [0.1, 0.1]
    d.lo[:] = 0.5
    assert s.solve() == INFEASIBLE and np.isfinite(s.x).all()
    if "daqp" in name:
        assert s.reason == "update refused, daqp: EXIT_INFEASIBLE (-1)"
    d.lo[:] = -1.0
    d.f[:] = [-0.3, 2.0]
    assert s.solve() == SOLVED and s.reason == ""
    np.testing.assert_allclose(s.x, [0.3, -1.0], atol=1e-8)


class _Counted(QpSolver):
    """A backend that counts its solves and answers ``x = 0``."""

    name = "counted"
    calls = 0

    def _setup(self, data: QpData) -> None:
        pass

    def _solve(self) -> int:
        self.calls += 1
        self.x[:] = 0.0
        return SOLVED


@pytest.mark.parametrize(("where", "value", "reason"), [
    ("f", np.nan, "f has"), ("f", np.inf, "f has"), ("f", -np.inf, "f has"),
    ("lo", np.nan, "lo or hi"), ("hi", np.nan, "lo or hi"), ("lo", np.inf, "lo or hi"),
    ("hi", -np.inf, "lo or hi")])
@pytest.mark.parametrize("warm", [False, True])
def test_a_nan_or_inf_in_the_data_is_refused_before_any_solver_runs(
        where: str, value: float, reason: str, warm: bool) -> None:
    """``BAD_DATA`` with the vector named, the backend (and the warm start's walk) never
    called, no floating-point warning; ``lo = -inf`` and ``hi = +inf`` are no bound."""
    backend = _Counted()
    s: QpSolver = WarmStartSolver(backend) if warm else backend
    d = _zero_row_qp()
    s.setup(d)
    d.lo[:], d.hi[:] = -np.inf, np.inf
    assert s.solve() == SOLVED
    calls = backend.calls
    getattr(d, where)[0] = value
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert s.solve() == BAD_DATA
    assert s.reason.startswith(reason) and backend.calls == calls
    assert STATUS_NAMES[s.status] == "bad_data"


class _Answer(QpSolver):
    """A backend that reports ``SOLVED`` with the answer it is given."""

    name = "answer"

    def __init__(self, x: list[float]) -> None:
        super().__init__()
        self.answer = np.array(x)

    def _setup(self, data: QpData) -> None:
        pass

    def _solve(self) -> int:
        self.x[:] = self.answer
        return SOLVED


@pytest.mark.parametrize(("x", "status", "reason"), [
    ([0.5, 0.5], SOLVED, ""), ([1.0 + 9e-7, 0.0], SOLVED, ""),  # within answer_tol
    ([1.0 + 2e-6, 0.0], BAD_ANSWER, "outside"),  # the box
    ([0.9, 0.9], BAD_ANSWER, "outside"),  # the row x0 + x1 <= 1.5
    ([-0.9, -0.9], BAD_ANSWER, "outside"),  # the row's lower side, x0 + x1 >= -1
    ([np.nan, 0.0], BAD_ANSWER, "not finite"), ([np.inf, 0.0], BAD_ANSWER, "not finite"),
    ([0.0, -np.inf], BAD_ANSWER, "not finite")])
@pytest.mark.parametrize("warm", [False, True])
def test_every_answer_is_checked_against_its_bounds_and_rows(
        x: list[float], status: int, reason: str, warm: bool) -> None:
    """Whatever produced it (here a backend that says ``SOLVED``; behind the warm start its
    uncertified answer, the ``inexact`` path), an answer outside a bound or row by more
    than ``answer_tol`` or not finite is ``BAD_ANSWER``, judged ``qp_failed``."""
    from maglev_rt.config.schema import DeadlineConfig
    from maglev_rt.runtime.deadline import OK, QP_FAILED, DeadlineMonitor

    d = QpData(np.eye(2), np.array([[1.0, 1.0]]), np.full(2, -1.0), np.full(2, 1.0))
    d.lo[:], d.hi[:] = -1.0, 1.5
    d.f[:] = [-0.5, -0.5]  # optimum (0.5, 0.5): the walk certifies it, so no backend
    backend = _Answer(x)
    s: QpSolver = WarmStartSolver(backend, max_changes=0, active_tols=()) if warm else backend
    s.setup(d)
    d.f[:] = [-3.0, 0.2]  # outside the empty set's reach with no change allowed: backend
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert s.solve() == status, (s.reason, PATH_NAMES[s.path])
    assert reason in s.reason and (reason or s.reason == "")
    if warm and status == SOLVED:
        assert s.path == PATH_INEXACT
    judged = DeadlineMonitor(DeadlineConfig(), 0.005).judge_qp(s.status, 0)
    assert judged == (OK if status == SOLVED else QP_FAILED)


class _Model:
    """daqp's ``Model`` answering ``update`` and ``solve`` with given exit flags."""

    def __init__(self, update: int, flag: int) -> None:
        self.update_flag, self.flag = update, flag

    def update(self, **_: object) -> int:
        return self.update_flag

    def solve(self) -> tuple[np.ndarray, float, int, dict[str, int]]:
        return np.array([0.25, -0.25]), 0.0, self.flag, {"iterations": 3}


# daqp's constants.h: DAQP_EXIT_* and what each is here
_DAQP_CODES = [(2, SOLVED), (1, SOLVED), (-1, INFEASIBLE), (-2, NUMERICS), (-3, NUMERICS),
               (-4, MAX_ITER), (-5, NUMERICS), (-6, FAILED), (-7, TIME_LIMIT), (-8, FAILED),
               (-99, FAILED)]


@pytest.mark.parametrize(("flag", "status"), _DAQP_CODES)
def test_each_daqp_exit_flag_has_its_status_and_name(flag: int, status: int) -> None:
    """Every exit flag of daqp's ``constants.h`` from ``solve`` and from ``update`` (which
    refuses the data: then no solve runs and nothing of the previous answer is returned
    ``SOLVED``); an unknown flag is ``FAILED``. The real ones: the next test."""
    names = {-1: "EXIT_INFEASIBLE", -2: "EXIT_CYCLE", -3: "EXIT_UNBOUNDED",
             -4: "EXIT_ITERLIMIT", -5: "EXIT_NONCONVEX", -6: "EXIT_OVERDETERMINED_INITIAL",
             -7: "EXIT_TIMELIMIT", -8: "EXIT_UNSUPPORTED", -99: "unknown exit flag"}
    s = DaqpSolver()
    s.setup(_zero_row_qp())
    s._model = _Model(0, flag)
    assert s.solve() == status
    assert s.reason == ("" if flag > 0 else f"daqp: {names[flag]}" + (
        f" ({flag})" if flag != -99 else ""))
    np.testing.assert_array_equal(s.x, [0.25, -0.25] if flag > 0 else [0.0, 0.0])
    if flag < 0:
        s._model = _Model(flag, 1)
        s.x[:] = 0.0
        assert s.solve() == status and s.iterations == 0
        assert s.reason.startswith("update refused, daqp: " if flag != -99 else "daqp: unknown")
        assert np.all(s.x == 0.0)


def test_the_daqp_exit_flags_it_reaches_on_real_problems() -> None:
    """Real daqp: ``EXIT_INFEASIBLE`` from ``solve`` (two rows, ``x0 >= 1`` and ``x0 <= 0``)
    and from ``update`` (a zero row outside its bounds), ``EXIT_ITERLIMIT`` (one
    iteration allowed), ``EXIT_NONCONVEX`` at setup (an indefinite H)."""
    d = QpData(np.eye(2), np.array([[1.0, 0.0], [1.0, 0.0]]), np.full(2, -np.inf),
               np.full(2, np.inf))
    d.lo[:], d.hi[:] = [1.0, -np.inf], [np.inf, 0.0]
    s = DaqpSolver()
    s.setup(d)
    assert s.solve() == INFEASIBLE and s.reason == "daqp: EXIT_INFEASIBLE (-1)"
    d = _zero_row_qp()
    s = DaqpSolver()
    s.setup(d)
    d.lo[:] = 0.5
    assert s.solve() == INFEASIBLE and s.reason.startswith("update refused")
    rng = np.random.default_rng(0)
    d = QpData(np.eye(6), rng.standard_normal((12, 6)), np.full(6, -1.0), np.full(6, 1.0))
    d.lo[:], d.hi[:] = -0.1, 0.1
    s = DaqpSolver(max_iter=1)
    s.setup(d)
    d.f[:] = 10.0 * rng.standard_normal(6)
    assert s.solve() == MAX_ITER and s.reason == "daqp: EXIT_ITERLIMIT (-4)"
    with pytest.raises(ValueError, match="exit flag -5"):
        DaqpSolver().setup(QpData(np.diag([1.0, -1.0]), np.zeros((0, 2)), np.full(2, -1.0),
                                  np.full(2, 1.0)))


@pytest.mark.parametrize(("h", "g", "xl", "xu", "match"), [
    (np.diag([1.0, np.nan]), np.zeros((0, 2)), [-1, -1], [1, 1], "H has a NaN"),
    (np.eye(2), np.array([[np.inf, 0.0]]), [-1, -1], [1, 1], "G has a NaN or an infinity"),
    (np.eye(2), np.zeros((0, 2)), [np.nan, -1], [1, 1], "box bounds"),
    (np.eye(2), np.zeros((0, 2)), [np.inf, -1], [np.inf, 1], "box bounds"),
    (np.eye(2), np.zeros((0, 2)), [-1, -np.inf], [1, -np.inf], "box bounds")])
def test_a_nan_or_inf_in_the_fixed_data_is_refused_at_setup(h, g, xl, xu, match) -> None:
    with pytest.raises(ValueError, match=match):
        QpData(h, g, np.array(xl, dtype=float), np.array(xu, dtype=float))
