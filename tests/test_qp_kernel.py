"""The warm start's compiled walk (``_qpkernel.c``) against its numpy port.

The reference (``tests/qp_reference.py``) does the compiled walk's floating-point
operations in the same order, so the two must agree bit for bit: the same status, path
and change count at every solve and the same answer to the last bit, on recorded MPC
QPs, on random QPs whose rows depend on the active set, on an ill-conditioned QP where a
set's measured residual sits at its threshold, and with a cache small enough to evict
again and again. Bad arguments are a ``ValueError``, never a crash; a missing or stale
build is an ``ImportError`` that says how to build it.

"""

from __future__ import annotations

import math
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import maglev_rt.control
from maglev_rt.config import Config, with_overrides
from maglev_rt.control import qp_kernel
from maglev_rt.control.qp import (
    PATH_CONTINUED,
    PATH_INEXACT,
    PATH_NAMES,
    SOLVED,
    DaqpSolver,
    PiqpSolver,
    QpData,
    WarmStartSolver,
    make_solver,
)
from maglev_rt.runtime.session import build_session, summarise
from tests.conftest import kept_bytes
from tests.qp_reference import ReferenceSolver
from tests.test_qp import fresh_copy, random_qp
from tools.qp_sequence import PROFILE, RUNS, Recorder, fresh, load, record_sequence, run_overrides

ROOT = Path(__file__).resolve().parents[1]
Log = list[tuple[np.ndarray, np.ndarray, np.ndarray]]


@pytest.fixture(scope="module")
def sequence() -> tuple[QpData, Log]:
    return record_sequence(2.0)


def _lockstep(data: QpData, log: Log, **kw: object) -> tuple[ReferenceSolver, set[str]]:
    """Both walks (piqp as the backstop, ``kw`` for both) over ``log`` side by side: every
    solve's status, path, change count, answer (to the last bit) and next start set the
    same. Returns the reference and the paths taken."""
    c = WarmStartSolver(PiqpSolver(max_iter=30), **kw)  # type: ignore[arg-type]
    r = ReferenceSolver(PiqpSolver(max_iter=30), **kw)  # type: ignore[arg-type]
    dc, dr = fresh(data), fresh(data)
    c.setup(dc)
    r.setup(dr)
    seen = set()
    for i, rec in enumerate(log):
        load(dc, rec)
        load(dr, rec)
        a = (c.solve(), c.path, c.iterations)
        b = (r.solve(), r.path, r.iterations)
        assert a == b, (i, a, b)
        assert np.array_equal(c.x, r.x), (i, np.abs(c.x - r.x).max())
        assert np.array_equal(c.active_rows(), r.active_rows()), i
        seen.add(PATH_NAMES[c.path])
    assert c.cached_sets() == r.cached_sets()
    return r, seen


def test_the_compiled_walk_is_the_reference_bit_for_bit_on_the_recorded_sequence(
        sequence) -> None:
    data, log = sequence
    r, seen = _lockstep(data, log)
    assert r.made == r.cached_sets() > 20  # nothing evicted
    assert seen >= {"warm", "continued"}, seen


def test_both_walks_take_the_same_steps_where_rows_depend_on_the_set() -> None:
    """More rows than variables (2-3 variables, 3-7 rows and the box), 150 far-apart
    gradients each: the dependent-row swap runs often, and the two walks give the same
    status, path, change count and answer (to the last bit) at every step."""
    steps = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        n, m = int(rng.integers(2, 4)), int(rng.integers(3, 8))
        d = random_qp(rng, n, m)
        dc = fresh_copy(d)
        wr = ReferenceSolver(DaqpSolver())
        wc = WarmStartSolver(DaqpSolver())
        wr.setup(d)
        wc.setup(dc)
        for step in range(150):
            d.f[:] = dc.f[:] = 6.0 * rng.standard_normal(n)
            a = (wr.solve(), wr.path, wr.iterations)
            b = (wc.solve(), wc.path, wc.iterations)
            assert a == b, (seed, step, a, b)
            assert np.array_equal(wr.x, wc.x), (seed, step)
            steps += a[1] == PATH_CONTINUED
    assert steps > 1000, steps


@pytest.fixture(scope="module")
def ill_conditioned() -> tuple[QpData, Log]:
    """QPs of the plain formulation at N = 50, M = 4 (``H`` near singular in doubles):
    a new set's measured KKT residual lands within rounding of ``kkt_rtol`` here (with
    numpy's own products instead of the C loops' order, the walks part on such a set)."""
    ov = run_overrides(0.01, 0.9, (-3.0, 5.0), PROFILE, 0)
    ov.update({"controller.prediction_horizon": 50, "controller.control_horizon": 4,
               "controller.prediction": "plain"})
    rec = Recorder(WarmStartSolver(DaqpSolver()))
    s = build_session(with_overrides(Config(), ov), "virtual", 1.0, solver=rec)
    s.run()
    return s.controller.qp, rec.log


def test_both_walks_agree_where_a_residual_sits_at_its_threshold(ill_conditioned) -> None:
    """Every set's check, pass or fail, is the same in both walks: the residuals near
    ``kkt_rtol`` (within a factor 2) are met, and some sets fail it."""
    data, log = ill_conditioned
    near: list[float] = []
    real = ReferenceSolver._check

    def spy(self: ReferenceSolver, rows: np.ndarray, kinv: np.ndarray, refine: bool) -> float:
        resid = real(self, rows, kinv, refine)
        if 0.5 * self.kkt_rtol <= resid <= 2.0 * self.kkt_rtol:
            near.append(resid)
        return resid

    ReferenceSolver._check = spy  # type: ignore[method-assign]
    try:
        _, seen = _lockstep(data, log)
    finally:
        ReferenceSolver._check = real  # type: ignore[method-assign]
    assert len(near) >= 2 and "continued" in seen, (near, seen)


def test_the_compiled_walk_keeps_nothing_over_sets_it_has_met(sequence) -> None:
    """Replayed a second time, the whole sequence (warm and continued solves, every
    active-set change) meets no new set and keeps nothing; what a solve allocates and frees
    is at most a few ints (the solve's clock readings), never an array."""
    data, log = sequence
    s = WarmStartSolver(PiqpSolver(max_iter=30))
    d = fresh(data)
    s.setup(d)
    for rec in log:
        load(d, rec)
        s.solve()
    sets = s.cached_sets()
    assert sets < s.cache_size  # so a new set would show in the count
    paths = set()

    def replay(per_solve: bool) -> tuple[int, int]:  # (kept over the replay, largest peak)
        for rec in log[:50]:  # a replay's first steps walk back from where the last ended
            load(d, rec)
            s.solve()
        peak = 0
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            for rec in log[50:]:
                load(d, rec)
                if per_solve:
                    tracemalloc.reset_peak()
                    before = tracemalloc.get_traced_memory()[0]
                    s.solve()
                    peak = max(peak, tracemalloc.get_traced_memory()[1] - before)
                else:
                    s.solve()
                paths.add(s.path)
            return tracemalloc.get_traced_memory()[0] - base, peak
        finally:
            tracemalloc.stop()

    kept, _ = replay(False)
    _, peak = replay(True)
    assert s.cached_sets() == sets, "the replay met new sets"
    assert {PATH_NAMES[p] for p in paths} == {"warm", "continued"}, paths
    assert kept <= 64 and peak <= 128, (kept, peak)


def test_with_evictions_the_walks_agree_and_the_answers_stay_exact(sequence) -> None:
    """With room for 8 sets both walks evict the oldest again and again, the same sets
    from the same slots (bit for bit in step), and every answer is the one with the whole
    cache to 1e-9."""
    data, log = sequence
    r, _ = _lockstep(data, log, cache_size=8)
    assert r.made > 3 * 8, r.made
    small, big = (WarmStartSolver(PiqpSolver(max_iter=30), cache_size=size) for size in (8, 1024))
    ds, db = fresh(data), fresh(data)
    small.setup(ds)
    big.setup(db)
    worst = 0.0
    for rec in log:
        load(ds, rec)
        load(db, rec)
        assert small.solve() == big.solve() == SOLVED
        worst = max(worst, float(np.abs(small.x - big.x).max()))
    assert worst <= 1e-9, worst


def test_an_eviction_never_takes_the_set_a_solve_starts_from(sequence) -> None:
    """Walks of one change in a cache of 8, with no polish (an uncertified answer keeps
    the start set): after every such solve the start set is still the one it was, however
    many sets its walk and the ones before made and evicted, and the empty set is still
    the empty set."""
    data, log = sequence
    kw = {"cache_size": 8, "max_changes": 1, "active_tols": ()}
    s = WarmStartSolver(PiqpSolver(max_iter=30), **kw)  # type: ignore[arg-type]
    s.setup(fresh(data))
    d = s.data
    assert d is not None
    kept = moved = 0
    for rec in log:
        before = s.active_rows()
        load(d, rec)
        assert s.solve() == SOLVED
        if s.path == PATH_INEXACT:
            assert np.array_equal(s.active_rows(), before), (before, s.active_rows())
            kept += before.size > 0
        else:
            moved += 1
            assert s.solve() == SOLVED and PATH_NAMES[s.path] == "warm"  # the set it reached
    assert kept > 20 and moved > 20, (kept, moved)
    s.reset()
    assert s.active_rows().size == 0
    r, _ = _lockstep(data, log, **kw)  # the same walks made and evicted many sets
    assert r.made > 3 * 8, r.made


def _walker_test_solver(data: QpData) -> WarmStartSolver:
    s = WarmStartSolver(make_solver("piqp", warm_start=False))
    s.setup(fresh(data))
    return s


def test_a_set_that_fails_its_check_is_kept_out_of_the_compiled_walk(sequence) -> None:
    """A KKT inverse made for nearly dependent rows fails its measured residual, and one
    that is not finite fails it too: the set is cached as failed, cannot be started from,
    and a walk from it fails at once."""
    data, _ = sequence
    s = _walker_test_solver(data)
    w = s._walker
    rows = np.array([4, 5])
    assert not w.insert(rows, s._assemble(rows, np.array([[1e17, 0.0], [0.0, 1.0]])))
    assert w.has(rows)
    assert not s.start_from(rows) and s.active_rows().size == 0
    assert w.walk_from(rows, -1) == qp_kernel.WALK_FAILED and w.iterations == 0
    rows = np.array([6])
    inf = s._assemble(rows, np.eye(1))
    inf[0, 0] = np.inf
    assert not w.insert(rows, inf) and not s.start_from(rows)


def test_nan_in_the_data_fails_the_certificate_and_writes_no_answer(sequence) -> None:
    data, log = sequence
    s = _walker_test_solver(data)
    d = s.data
    assert d is not None
    for rec in log[:200]:
        load(d, rec)
        assert s.solve() == SOLVED
    x = s.x.copy()
    d.f[0] = np.nan
    assert s._walker.solve(-1) == qp_kernel.WALK_FAILED
    assert np.array_equal(s.x, x)


def test_the_walker_rejects_bad_rows_and_arguments_with_an_error(sequence) -> None:
    data, _ = sequence
    s = _walker_test_solver(data)
    w = s._walker
    n = s.data.n  # type: ignore[union-attr]
    for rows, what in ((np.array([3, 1]), "not sorted"), (np.array([1, 1]), "repeated"),
                       (np.array([10**6]), "outside the stack"), (np.arange(n + 1), "rows for"),
                       (np.array([1], dtype=np.int32), "intp")):
        with pytest.raises(ValueError, match=what):
            w.has(rows)
    with pytest.raises(KeyError, match="not cached"):
        w.walk_from(np.array([0, 1]), -1)
    with pytest.raises(ValueError, match="kinv"):
        w.insert(np.array([0]), np.eye(n))  # (n + 1, n + 1) expected
    with pytest.raises(TypeError):
        w.solve()
    cls = type(w)
    args = [s._s, s._b, s._kkt_all, s.data.f, s.x, s._piv_min,  # type: ignore[union-attr]
            1024, 10, 1e-8, 1e-9, 1e-9, 1e-13]
    fresh_w = cls(*args)
    with pytest.raises(ValueError, match="set_empty"):
        fresh_w.solve(-1)  # no empty set yet
    for size in (4, 2**40):
        with pytest.raises(ValueError, match="cache_size"):
            cls(*args[:6], size, *args[7:])
    for bad in (s._s.astype(np.float32), s._s.astype(">f8")):  # not native float64
        with pytest.raises(ValueError, match="float64"):
            cls(bad, *args[1:])
    with pytest.raises(ValueError, match="shapes"):
        cls(s._s[:-1], *args[1:])
    with pytest.raises(ValueError, match="need both"):
        cls(s._s, *args[1:3], np.zeros(0), *args[4:])


def test_the_warm_path_allocates_nothing(sequence) -> None:
    """What 2,000 warm solves keep is a few ints replaced in place (constant), and 8,000
    keep no more: nothing grows per solve."""
    data, log = sequence
    s = _walker_test_solver(data)
    d = s.data
    assert d is not None
    for rec in log[:400]:
        load(d, rec)
        s.solve()
    assert PATH_NAMES[s.path] == "warm"
    for _ in range(50):
        s.solve()
    kept = []
    for n in (2000, 8000):
        kept.append(kept_bytes(s.solve, n))
        assert PATH_NAMES[s.path] == "warm"
    assert kept[0] < 256 and kept[1] <= kept[0] + 64, kept


def test_a_missing_build_is_an_import_error_saying_how_to_build_it(monkeypatch) -> None:
    monkeypatch.delattr(maglev_rt.control, "_qpkernel")
    monkeypatch.setitem(sys.modules, "maglev_rt.control._qpkernel", None)
    with pytest.raises(ImportError, match=r"not built.*pip install -e \..*C compiler"):
        qp_kernel._load()


def test_a_stale_build_is_refused(monkeypatch) -> None:
    """A module left from an older ``_qpkernel.c`` (another ABI) is not used."""
    from maglev_rt.control import _qpkernel  # type: ignore[attr-defined]

    monkeypatch.setattr(_qpkernel, "ABI", qp_kernel.ABI - 1)
    with pytest.raises(ImportError, match=r"stale.*pip install -e \."):
        qp_kernel._load()


def test_the_run_summary_names_the_compiled_walk() -> None:
    s = build_session(Config(), "virtual", 0.05)
    s.run()
    assert summarise(s)["qp_kernel"] == "c"


@pytest.mark.parametrize("prediction", ["conditioned", "plain"])
@pytest.mark.parametrize("eta", [0.0, 0.1])
def test_one_compiled_step_moves_as_the_python_step_does(prediction: str, eta: float) -> None:
    """``MpcController.step`` in one compiled call (the fill from the state, the walk, the
    checks and the moves: ``WarmStartSolver.solve_state``) gives the status, path and
    change count of the step done in Python around the same walk (the QP filled by numpy,
    ``solve``, the moves by numpy), and moves and slack within 1e-9 V, over a closed-loop
    run's states with every constraint kind active; a NaN in the state is ``BAD_DATA``
    in both, and the next step recovers."""
    from maglev_rt.control.mpc import MpcController
    from maglev_rt.control.qp import BAD_DATA

    ov = run_overrides(*RUNS[3], 3)  # the input and output limits bind
    ov.update({"controller.prediction": prediction, "controller.eta": eta})
    s = build_session(with_overrides(Config(), ov), "virtual", 3.0)
    ctrl = s.controller
    assert isinstance(ctrl, MpcController) and ctrl._fused
    inputs: list[tuple[float, ...]] = []
    step = ctrl.step

    def spy(*args: float) -> int:
        inputs.append(args)
        return step(*args)

    ctrl.step = spy  # type: ignore[method-assign, assignment]
    s.run()
    assert len(inputs) > 400
    fused = MpcController(s.model, ctrl.settings, make_solver("piqp"))
    slow = MpcController(s.model, ctrl.settings, make_solver("piqp"))
    slow._fused = False
    assert fused._fused
    nan_at = len(inputs) // 2
    paths = set()
    for i, args in enumerate(inputs):
        if i == nan_at:
            args = (math.nan, *args[1:])
        for c in (fused, slow):
            c.z = 0.01 * i % 0.3  # an integral state that moves
        a, b = fused.step(*args), slow.step(*args)
        fs, ss = fused.solver, slow.solver
        assert fs is not None and ss is not None
        assert (a, fs.path, fs.iterations) == (b, ss.path, ss.iterations), i
        if i == nan_at:
            assert a == BAD_DATA
            continue
        assert a == SOLVED, i
        np.testing.assert_allclose(fused.candidate_v, slow.candidate_v, rtol=0, atol=1e-9)
        assert abs(fused.slack_v - slow.slack_v) <= 1e-9 and fused.du_v == fused.candidate_v[0]
        paths.add(PATH_NAMES[fs.path])
    assert paths >= {"warm", "continued"}, paths


def test_the_compiled_step_refuses_a_program_that_does_not_fit() -> None:
    """``bind_program`` checks its arrays (vec must be the QP's own ``[f; lo; hi]``), and a
    step with the wrong number of state values is a ``ValueError``, never a crash."""
    s = make_solver("daqp")
    d = QpData(np.eye(3) * 2.0, np.array([[1.0, 1.0, 0.0], [0.0, 1.0, -1.0]]),
               np.full(3, -1.0), np.full(3, 1.0))
    d.lo[:], d.hi[:] = -0.5, 0.5
    s.setup(d)
    assert isinstance(s, WarmStartSolver)
    w = s._walker
    prog, z, cand = np.zeros((7, 3)), np.zeros(5), np.zeros(2)
    with pytest.raises(ValueError, match="vec must be"):
        w.bind_program(prog, d.vec.copy(), z, None, cand)
    with pytest.raises(ValueError, match="prog"):
        w.bind_program(np.zeros((7, 2)), d.vec, z, None, cand)
    with pytest.raises(ValueError, match="wm"):
        w.bind_program(prog, d.vec, z, np.zeros((2, 9)), cand)
    with pytest.raises(ValueError, match="state values"):
        w.step(-1, 1.0)
    assert s.bind_program(prog, z, None, cand)
    with pytest.raises(ValueError, match="state values"):
        w.step(-1, 1.0)
    with pytest.raises(TypeError):
        w.step(-1, "x", 1.0)
    prog[:, -1] = np.concatenate([np.zeros(3), d.lo, d.hi])  # f = 0, the bounds held
    z[-1] = 1.0
    assert s.solve_state(0.0, 0.0) == SOLVED and s.moved
    assert np.array_equal(cand, s.x[:2])
    cand.fill(7.0)
    assert s.solve() == SOLVED and (cand == 7.0).all()  # no state given: no moves written
