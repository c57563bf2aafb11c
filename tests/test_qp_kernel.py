"""The warm start's compiled kernel (``_qpkernel.c``) against its numpy twin.

Each primitive is run by both kernels on the same active sets (those a replay of recorded
QPs meets) and must give the same numbers to rounding; the whole recorded sequence must
give the same answers and paths; bad arguments are a ``ValueError``, never a crash; and a
missing build is a clear configuration error for ``qp_kernel = "c"``, not a traceback.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.control import qp_kernel
from maglev_rt.control.qp import (
    PATH_CONTINUED,
    PATH_INEXACT,
    PATH_NAMES,
    SOLVED,
    DaqpSolver,
    QpData,
    WarmStartSolver,
    make_solver,
)
from maglev_rt.control.qp_kernel import CKernel, NumpyKernel, kernel_choice
from tests.conftest import kept_bytes
from tests.test_qp import fresh_copy, random_qp
from tools.qp_sequence import fresh, load, record_sequence

ROOT = Path(__file__).resolve().parents[1]
needs_c = pytest.mark.requires("qp_kernel")


@pytest.fixture(scope="module")
def sequence() -> tuple[QpData, list]:
    return record_sequence(2.0)


def _replayed(data: QpData, log: list, kernel: str) -> WarmStartSolver:
    d = fresh(data)
    s = make_solver("piqp", kernel=kernel)
    assert isinstance(s, WarmStartSolver)
    s.setup(d)
    for rec in log:
        load(d, rec)
        s.solve()
    return s


@needs_c
def test_c_and_numpy_kernels_agree_on_every_primitive(sequence) -> None:
    data, log = sequence
    s = _replayed(data, log[:1500], "numpy")  # the numpy walk keeps its sets as objects
    kc, kn = CKernel(s._s, s._b, s._kkt_all), NumpyKernel(s._s, s._b, s._kkt_all)
    entries = [e for e in s._cache.values() if e is not None]
    assert len(entries) > 10 and max(e.idx.size for e in entries) >= 3
    f = s.data.f
    rng = np.random.default_rng(1)
    n = s.data.n
    for e in entries:
        k = e.idx.size
        xs = []
        for kern in (kc, kn):
            x = np.full(n, np.nan)
            ok = kern.certify(e, f, x, s.primal_tol, s.dual_tol)
            xs.append((ok, e.sol.copy(), kern.sx.copy(), kern.where.copy(), x,
                       kern.stationary(e, f, s.kkt_rtol)))
        (ok_c, sol_c, sx_c, where_c, x_c, st_c), (ok_n, sol_n, sx_n, where_n, _, st_n) = xs
        assert ok_c == ok_n and st_c == st_n
        np.testing.assert_allclose(sol_c, sol_n, rtol=1e-9, atol=1e-9)
        fin = np.isfinite(sx_n)
        np.testing.assert_allclose(sx_c[fin], sx_n[fin], rtol=1e-9, atol=1e-9)
        assert np.array_equal(np.isfinite(sx_c), fin)
        # the most violated row and the smallest multiplier: the same up to rounding ties
        assert sx_n[where_c[0]] >= sx_n[where_n[0]] - 1e-12
        if k:
            lam_n = sol_n[n:]
            assert lam_n[where_c[1]] <= lam_n[where_n[1]] + 1e-12
        else:
            assert where_c[1] == where_n[1] == -1
        if ok_c:
            np.testing.assert_array_equal(x_c, sol_c[:n])
        for j in rng.choice(np.flatnonzero(np.isfinite(s._b)), 4, replace=False):
            if j in e.idx:
                continue
            rows_c, at_c = kc.with_row(e.idx, int(j))
            rows_n, at_n = kn.with_row(e.idx, int(j))
            assert at_c == at_n and np.array_equal(rows_c, rows_n)
            piv_min = 1e-10 * float(s._gram[s._base[j], s._base[j]])
            u_c, b_c = kc.border(e.kinv, k, int(j), at_c, piv_min)
            u_n, b_n = kn.border(e.kinv, k, int(j), at_n, piv_min)
            np.testing.assert_allclose(u_c, u_n, rtol=1e-9, atol=1e-12)
            assert (b_c is None) == (b_n is None)
            if b_c is not None and b_n is not None:
                # the pivot s_j' w cancels |s_j|'|w| down to piv: both kernels' rounding is
                # amplified by that ratio (a near-dependent row: the check judges the set)
                w_n = e.kinv[:, :n] @ s._s[j]
                piv = float(s._s[j] @ w_n[:n])
                cancel = float(np.abs(s._s[j]) @ np.abs(w_n[:n])) / piv
                tol = 1e-12 * max(1.0, cancel) * float(np.abs(b_n).max())
                assert np.abs(b_c - b_n).max() <= max(tol, 1e-9), (e.idx, j, cancel)
                for refine in (False, True):
                    r_c, hs_c, a_c = kc.check(rows_c, b_c.copy(), refine, 1e-13)
                    r_n, hs_n, _ = kn.check(rows_n, b_n.copy(), refine, 1e-13)
                    # the same residual up to its own rounding (summation orders differ)
                    assert max(r_c, r_n) <= 10 * min(r_c, r_n) + 1e-11, (r_c, r_n)
                    np.testing.assert_array_equal(hs_c, hs_n)
                    np.testing.assert_array_equal(a_c, np.abs(hs_n))
        for p in range(k):
            np.testing.assert_allclose(kc.downdate(e.kinv, k, p), kn.downdate(e.kinv, k, p),
                                       rtol=1e-12, atol=1e-12)


@needs_c
def test_both_kernels_give_the_same_answers_and_paths_on_the_recorded_sequence(sequence) -> None:
    data, log = sequence
    out = {}
    for kernel in ("c", "numpy"):
        d = fresh(data)
        s = make_solver("piqp", kernel=kernel)
        s.setup(d)
        xs, paths = np.empty((len(log), d.n)), []
        for i, rec in enumerate(log):
            load(d, rec)
            s.solve()
            xs[i] = s.x
            paths.append((s.path, s.iterations))
        out[kernel] = xs, paths, s.cached_sets()
    (xc, pc, nc), (xn, pn, nn) = out["c"], out["numpy"]
    assert pc == pn, "the walks took different paths or changes"  # the compiled walk: C
    assert {PATH_NAMES[p] for p, _ in pc} >= {"warm", "continued"}
    assert np.abs(xc - xn).max() <= 1e-9
    assert nc == nn > 20  # the same sets met


def _walker_test_solver(data: QpData, cache_size: int = 1024) -> WarmStartSolver:
    s = WarmStartSolver(make_solver("piqp", warm_start=False), kernel="c",
                        cache_size=cache_size)
    s.setup(fresh(data))
    return s


@needs_c
def test_the_compiled_walk_keeps_nothing_over_sets_it_has_met(sequence) -> None:
    """Replayed a second time, the whole sequence (warm and continued solves, every
    active-set change) meets no new set and keeps nothing; what a solve allocates and frees
    is at most a few ints (the solve's clock readings), never an array."""
    data, log = sequence
    s = _walker_test_solver(data)
    d = s.data
    assert d is not None
    for rec in log:
        load(d, rec)
        s.solve()
    made = s._walker.made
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
    assert s._walker.made == made, "the replay met new sets"
    assert {PATH_NAMES[p] for p in paths} == {"warm", "continued"}, paths
    assert kept <= 64 and peak <= 128, (kept, peak)


@needs_c
def test_the_compiled_walks_cache_is_bounded_and_keeps_the_answers_exact(sequence) -> None:
    """With room for 8 sets the walk evicts the oldest again and again: every answer is
    the numpy walk's to 1e-9."""
    data, log = sequence
    small = _walker_test_solver(data, cache_size=8)
    ref = make_solver("piqp", kernel="numpy")
    ref.setup(fresh(data))
    for d in (small.data, ref.data):
        assert d is not None
    worst = 0.0
    for rec in log:
        load(small.data, rec)  # type: ignore[arg-type]
        load(ref.data, rec)  # type: ignore[arg-type]
        assert small.solve() == ref.solve() == SOLVED
        worst = max(worst, float(np.abs(small.x - ref.x).max()))
    assert small._walker.made > 3 * 8 and worst <= 1e-9, (small._walker.made, worst)


@needs_c
def test_an_eviction_never_takes_the_set_a_solve_starts_from(sequence) -> None:
    """Walks of one change in a cache of 8, with no polish (an uncertified answer keeps
    the start set): after every such solve the start set is still the one it was, however
    many sets its walk and the ones before made and evicted, and the empty set is still
    the empty set."""
    data, log = sequence
    s = WarmStartSolver(make_solver("piqp", warm_start=False), kernel="c", cache_size=8,
                        max_changes=1, active_tols=())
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
    assert kept > 20 and moved > 20 and s._walker.made > 3 * 8, (kept, moved, s._walker.made)
    s.reset()
    assert s.active_rows().size == 0


@needs_c
def test_both_walks_take_the_same_steps_where_rows_depend_on_the_set() -> None:
    """More rows than variables (2-3 variables, 3-7 rows and the box), 150 far-apart
    gradients each: the dependent-row swap runs often, and the two walks give the same
    status, path and change count at every step, and the same answer to 1e-9."""
    steps = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        n, m = int(rng.integers(2, 4)), int(rng.integers(3, 8))
        d = random_qp(rng, n, m)
        dc = fresh_copy(d)
        wn = WarmStartSolver(DaqpSolver(), kernel="numpy")
        wc = WarmStartSolver(DaqpSolver(), kernel="c")
        wn.setup(d)
        wc.setup(dc)
        for step in range(150):
            d.f[:] = dc.f[:] = 6.0 * rng.standard_normal(n)
            a = (wn.solve(), wn.path, wn.iterations)
            b = (wc.solve(), wc.path, wc.iterations)
            assert a == b, (seed, step, a, b)
            assert np.abs(wn.x - wc.x).max() <= 1e-9
            steps += a[1] == PATH_CONTINUED
    assert steps > 1000, steps


@needs_c
def test_a_set_that_fails_its_check_is_kept_out_of_the_compiled_walk(sequence) -> None:
    """A KKT inverse made for nearly dependent rows fails its measured residual: the set is
    cached as failed, cannot be started from, and a walk from it fails at once."""
    data, _ = sequence
    s = _walker_test_solver(data)
    w = s._walker
    rows = np.array([4, 5])
    assert not w.insert(rows, s._assemble(rows, np.array([[1e17, 0.0], [0.0, 1.0]])))
    assert w.has(rows) and not w.factors(rows, np.zeros((s.data.n + 2,) * 2))  # type: ignore[union-attr]
    assert not s.start_from(rows) and s.active_rows().size == 0
    assert w.walk_from(rows, -1) == qp_kernel.WALK_FAILED and w.iterations == 0


@needs_c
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
    args = [s._s, s._b, s._kkt_all, s.data.f, s.x, np.array(s._piv_min),  # type: ignore[union-attr]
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


@needs_c
def test_nan_in_the_data_fails_the_certificate_in_both_kernels(sequence) -> None:
    data, log = sequence
    s = _replayed(data, log[:200], "numpy")
    e = s._current
    assert e is not None
    kc, kn = CKernel(s._s, s._b, s._kkt_all), NumpyKernel(s._s, s._b, s._kkt_all)
    f = s.data.f.copy()
    f[0] = np.nan
    for kern in (kc, kn):
        x = np.zeros(s.data.n)
        assert not kern.certify(e, f, x, 1e-8, 1e-9)
        assert not np.isnan(x).any()
    bad = e.kinv.copy()
    bad[0, 0] = np.inf
    for kern in (kc, kn):
        resid, _, _ = kern.check(e.idx, bad.copy(), False, 1e-13)
        assert np.isnan(resid)


@needs_c
def test_the_c_kernel_rejects_wrong_shapes_and_types_with_a_value_error(sequence) -> None:
    data, log = sequence
    s = _replayed(data, log[:200], "numpy")
    e, k = s._current, CKernel(s._s, s._b, s._kkt_all)
    assert e is not None
    c = k._c
    f, x = s.data.f, np.zeros(s.data.n)
    good = [e.kinv, e.idx, f, k.b, k.s, e.rhs, e.sol, k.sx, x, k.where, 1e-8, 1e-9]
    assert c.certify(*good) in (True, False)
    cases = {
        "kinv": (0, e.kinv[:-1]),                     # wrong size
        "float32": (2, f.astype(np.float32)),          # wrong type
        "idx": (1, e.idx.astype(np.int32)),            # wrong index type
        "row outside": (1, np.full(e.idx.size, 10_000, dtype=np.intp)),
        "read-only": (5, np.frombuffer(bytes(e.rhs.nbytes))),
        "strided": (8, np.zeros(2 * s.data.n)[::2]),
    }
    for name, (i, bad) in cases.items():
        args = list(good)
        args[i] = bad
        with pytest.raises((ValueError, BufferError, TypeError)):
            c.certify(*args)
        assert name  # each case raised
    with pytest.raises(TypeError, match="takes 12 arguments"):
        c.certify(*good[:-1])
    with pytest.raises(ValueError, match="no variables or no rows"):
        c.certify(e.kinv[:1, :1] if e.idx.size == 0 else np.eye(e.idx.size),
                  e.idx, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(e.idx.size),
                  np.zeros(e.idx.size), np.zeros(0), np.zeros(0), k.where, 1e-8, 1e-9)
    m = e.kinv.shape[0]
    with pytest.raises(ValueError):  # n < 0 would index before the matrix
        c.downdate(e.kinv, -1, 0, np.empty((m - 1) ** 2))
    with pytest.raises(ValueError, match="outside the stack"):  # n + row would overflow
        c.check(k.kkt_all, np.array([2**63 - 1] * e.idx.size or [2**63 - 1]),
                np.eye(s.data.n + max(e.idx.size, 1)), False, 1e-13,
                np.empty(s.data.n * (s.data.n + max(e.idx.size, 1))),
                np.empty(s.data.n * (s.data.n + max(e.idx.size, 1))), k._work)
    assert c.with_row(e.idx, np.int64(3), np.empty(e.idx.size + 1, dtype=np.intp)) >= 0
    with pytest.raises(ValueError, match="outside"):
        c.border(e.kinv, k.s[0], e.idx.size + 5, 0.0, np.empty((e.kinv.shape[0] + 1) ** 2),
                 np.empty(e.idx.size), np.empty(e.kinv.shape[0]))


@needs_c
def test_the_warm_path_allocates_nothing_with_either_kernel(sequence) -> None:
    """What 2,000 warm solves keep is a few ints replaced in place (constant), and 8,000
    keep no more: nothing grows per solve."""
    data, log = sequence
    for kernel in ("c", "numpy"):
        s = _replayed(data, log[:400], kernel)
        assert PATH_NAMES[s.path] == "warm"
        for _ in range(50):
            s.solve()
        kept = []
        for n in (2000, 8000):
            kept.append(kept_bytes(s.solve, n))
            assert PATH_NAMES[s.path] == "warm"
        assert kept[0] < 256 and kept[1] <= kept[0] + 64, (kernel, kept)


def test_kernel_choice_without_the_build_says_why(monkeypatch) -> None:
    monkeypatch.setattr(qp_kernel, "_C", None)
    monkeypatch.setattr(qp_kernel, "C_AVAILABLE", False)
    monkeypatch.setattr(qp_kernel, "C_MISSING", "the compiled QP kernel is not built (test)")
    assert kernel_choice("auto") == kernel_choice("numpy") == "numpy"
    with pytest.raises(RuntimeError, match="not built"):
        kernel_choice("c")
    with pytest.raises(ValueError, match="expected one of"):
        kernel_choice("fortran")
    with pytest.raises(RuntimeError, match="not built"):
        CKernel(np.eye(2), np.zeros(2), np.eye(4))


@needs_c
def test_a_stale_build_is_refused(monkeypatch) -> None:
    """A module left from an older ``_qpkernel.c`` (another ABI) is not used."""
    from maglev_rt.control import _qpkernel  # type: ignore[attr-defined]

    monkeypatch.setattr(_qpkernel, "ABI", qp_kernel.ABI - 1)
    mod, why = qp_kernel._load_c()
    assert mod is None and "stale" in why


def run_cli_without(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``maglev-rt *args`` with ``module`` hidden from the import system (as where the
    extension was not built)."""
    hide = (f"import sys; sys.modules[{module!r}] = None; "
            "from maglev_rt.cli import main; sys.exit(main(sys.argv[1:]))")
    return subprocess.run([sys.executable, "-c", hide, *args], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


def check_c_without_the_build(tmp_path: Path, hidden: str, key: str, fallback: str,
                              warning: str, summary_key: str) -> None:
    """``key`` (``section.name``) with the extension ``hidden`` from the import system (as
    on a machine without a compiler): ``check-config`` with ``"c"`` names the key and the
    reason, exit 2; ``"auto"`` and ``fallback`` are fine there, and a run with ``"auto"``
    says ``warning`` at start and names ``fallback`` as ``summary_key`` in its summary."""
    section, name = key.rsplit(".", 1)
    for value, want in (('"c"', 2), ('"auto"', 0), (f'"{fallback}"', 0)):
        cfg = tmp_path / f"k{want}{value.strip(chr(34))}.toml"
        cfg.write_text(f"[{section}]\n{name} = {value}\n")
        r = run_cli_without(hidden, "check-config", str(cfg))
        assert r.returncode == want, (value, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr
        if want == 2:
            assert key in r.stderr and "not built" in r.stderr
            assert f'"auto" or "{fallback}"' in r.stderr
    stats = tmp_path / "s.json"
    r = run_cli_without(hidden, "run", "--config", str(tmp_path / "k0auto.toml"), "--clock",
                        "virtual", "--duration", "0.5", "--quiet", "--no-record",
                        "--stats-json", str(stats))
    assert r.returncode == 0, r.stderr
    assert warning in r.stdout + r.stderr
    assert json.loads(stats.read_text())[summary_key] == fallback


def check_c_is_accepted(tmp_path: Path, key: str, fallback_text: str,
                        summary_key: str) -> None:
    """With the build, ``key = "c"`` passes ``check-config``, a run with it does not fall
    back (no ``fallback_text``) and names ``"c"`` as ``summary_key``."""
    section, name = key.rsplit(".", 1)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[{section}]\n{name} = \"c\"\n")
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "check-config", str(cfg)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    stats = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg),
                        "--clock", "virtual", "--duration", "0.5", "--quiet", "--no-record",
                        "--stats-json", str(stats)], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert fallback_text not in r.stdout + r.stderr
    assert json.loads(stats.read_text())[summary_key] == "c"


def test_qp_kernel_c_without_the_build_is_a_config_error(tmp_path: Path) -> None:
    check_c_without_the_build(tmp_path, "maglev_rt.control._qpkernel", "controller.qp_kernel",
                              "numpy", "the QP warm start runs on numpy calls", "qp_kernel")


@needs_c
def test_with_the_build_c_is_accepted_and_named_in_the_summary(tmp_path: Path) -> None:
    check_c_is_accepted(tmp_path, "controller.qp_kernel", "numpy calls", "qp_kernel")
