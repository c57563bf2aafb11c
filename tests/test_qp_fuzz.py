"""Fuzz that stays in the project (issue 30): the QP walk differentially, the C primitives
by their arguments. ``make sanitize`` runs this file under AddressSanitizer and
UndefinedBehaviorSanitizer too.

Differential: on adversarial QPs (rows that depend on others, zero rows, rows scaled by
1e-4 to 1e4, the whole problem's objective scaled by 1e-6 to 1e6 and its variables by
1e-3 to 1e3, NaN and infinities injected into ``f``, ``lo`` and ``hi``, a cache of 8 sets
churned by far-apart gradients) the compiled walk (:class:`WarmStartSolver`) and its numpy
reference (``tests/qp_reference.py``) must agree bit for bit at every solve (status, path,
change count, answer, next start set), and every ``SOLVED`` answer must be feasible
(checked here from scratch, to ``answer_tol``) and optimal against quadprog, an independent
dual active-set solver: the objective no more than ``1e-7 (1 + |J|)`` above quadprog's
(the objective: an answer's error in ``x`` may be as large as the stated tolerances allow
on an ill-conditioned problem; in ``J`` it is second order), and where quadprog finds the
problem infeasible, feasible to ``answer_tol``. A fixed seed budget keeps the file under
about 30 s.

Arguments: the extensions' entry points called with wrong shapes, dtypes, byte orders,
non-contiguous arrays, huge and negative sizes, NaN and infinite numbers and objects that
are not numbers end in an exception (``ValueError``, ``TypeError``, ...) or a result,
never in a crash (a crash ends the whole test run: CI fails).
"""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from hal.sim_plant import Plant
from maglev_rt.control import qp_kernel
from maglev_rt.control.qp import (
    BAD_DATA,
    PATH_CONTINUED,
    PATH_NAMES,
    SOLVED,
    STATUS_NAMES,
    DaqpSolver,
    PiqpSolver,
    QpData,
    QpSolver,
    WarmStartSolver,
)
from maglev_rt.runtime import _wait  # type: ignore[attr-defined]
from tests.qp_reference import ReferenceSolver

quadprog = pytest.importorskip("quadprog", reason="quadprog: pip install -e '.[dev]'")

KINDS = ("dependent", "zero", "scaled", "objective", "variables", "churn")
PROBLEMS_PER_KIND = 60
STEPS = 60
ERRORS = (ValueError, TypeError, KeyError, BufferError, OverflowError, MemoryError)


def _qp(rng: np.random.Generator, kind: str) -> tuple[QpData, float]:
    """An adversarial QP of ``kind`` and the scale of its variables."""
    n, m = int(rng.integers(2, 6)), int(rng.integers(2, 9))
    a = rng.standard_normal((n, n))
    h = a @ a.T + 0.05 * np.eye(n)
    g = rng.standard_normal((m, n))
    lo, hi = -rng.uniform(0.2, 2.0, m), rng.uniform(0.2, 2.0, m)
    lo[rng.random(m) < 0.2] = -np.inf
    t = 1.0  # the variables' scale
    if kind == "dependent":  # copies, sign flips and sums of other rows
        for i in range(1, m):
            j = int(rng.integers(0, i))
            r = rng.random()
            g[i] = g[j] if r < 0.4 else -g[j] if r < 0.6 else g[j] + g[int(rng.integers(0, i))]
    elif kind == "zero":  # rows of zeros, their bounds around 0 (infeasible ones: below)
        g[rng.random(m) < 0.4] = 0.0
    elif kind == "scaled":  # each row and its bounds by 1e-4 .. 1e4
        r = 10.0 ** rng.uniform(-4, 4, m)
        g, lo, hi = g * r[:, None], lo * r, hi * r
    elif kind == "objective":
        h = h * 10.0 ** rng.uniform(-6, 6)
    elif kind == "variables":
        t = float(10.0 ** rng.uniform(-3, 3))
        lo, hi, g = lo * t, hi * t, g.copy()
    box = np.full(n, 3.0 * t)
    box[rng.random(n) < 0.3] = np.inf
    d = QpData(h, g, -box, box)
    d.lo[:], d.hi[:] = lo, hi
    return d, t


def _quadprog(d: QpData) -> tuple[np.ndarray | None, bool]:
    """quadprog's answer (``None``: it failed) and whether it found the rows infeasible."""
    a = np.vstack([np.eye(d.n), d.g])
    lo, hi = np.concatenate([d.xl, d.lo]), np.concatenate([d.xu, d.hi])
    up, dn = np.isfinite(hi), np.isfinite(lo)
    c = np.vstack([a[dn], -a[up]]).T
    b = np.concatenate([lo[dn], -hi[up]])
    try:
        return quadprog.solve_qp(d.h, -d.f, c, b, 0)[0], False
    except ValueError as e:
        return None, "inconsistent" in str(e)


def _violation(d: QpData, x: np.ndarray) -> float:
    a = np.vstack([np.eye(d.n), d.g])
    lo, hi = np.concatenate([d.xl, d.lo]), np.concatenate([d.xu, d.hi])
    ax = a @ x
    with np.errstate(invalid="ignore"):
        return float(max(np.max(ax - hi), np.max(lo - ax)))


def _objective(d: QpData, x: np.ndarray) -> float:
    return float(0.5 * x @ d.h @ x + d.f @ x)


def _inject(rng: np.random.Generator, d: QpData) -> bool:
    """Put a NaN or an infinity into f, lo or hi 10 % of the time; True when it did."""
    if rng.random() >= 0.1:
        return False
    where = [d.f, d.lo, d.hi][int(rng.integers(0, 3))]
    bad = [np.nan, np.inf, -np.inf][int(rng.integers(0, 3))]
    if (where is d.lo and bad == -np.inf) or (where is d.hi and bad == np.inf):
        bad = np.nan  # those are "no bound"
    where[int(rng.integers(0, where.size))] = bad
    return True


def test_the_compiled_walk_agrees_with_its_reference_and_quadprog_on_adversarial_qps(
        ) -> None:
    """The differential fuzz (module docstring); its figures in the assertion messages."""
    figures: Counter[str] = Counter()
    t0 = time.perf_counter()
    for kind_no, kind in enumerate(KINDS):
        for seed in range(PROBLEMS_PER_KIND):
            rng = np.random.default_rng(1000 * kind_no + seed)
            d, t = _qp(rng, kind)
            dr = QpData(d.h, d.g, d.xl, d.xu)
            dr.lo[:], dr.hi[:] = d.lo, d.hi
            backend: Callable[[], QpSolver] = (
                DaqpSolver if seed % 2 else lambda: PiqpSolver(max_iter=100))
            c, r = (cls(backend(), cache_size=8) for cls in (WarmStartSolver, ReferenceSolver))
            c.setup(d)
            r.setup(dr)
            scale = t * float(np.abs(d.h).max())
            lo0, hi0 = d.lo.copy(), d.hi.copy()
            for step in range(STEPS):
                d.f[:] = scale * 4.0 * rng.standard_normal(d.n)
                d.lo[:], d.hi[:] = lo0, hi0
                if rng.random() < 0.3:  # move the rows' bounds; sometimes past each other
                    shift = t * rng.uniform(-1.5, 1.5, d.m)
                    d.lo[:] += shift
                    d.hi[:] += shift * rng.uniform(0.0, 1.2, d.m)
                injected = _inject(rng, d)
                dr.f[:], dr.lo[:], dr.hi[:] = d.f, d.lo, d.hi
                a = (c.solve(), c.path, c.iterations)
                b = (r.solve(), r.path, r.iterations)
                where = (kind, seed, step)
                assert a == b, (where, a, b)
                assert np.array_equal(c.x, r.x, equal_nan=True), where
                assert np.array_equal(c.active_rows(), r.active_rows()), where
                figures["solves"] += 1
                figures[STATUS_NAMES[a[0]]] += 1
                if injected:
                    assert a[0] == BAD_DATA, (where, STATUS_NAMES[a[0]])
                    continue
                if a[0] != SOLVED:
                    continue
                figures[PATH_NAMES[a[1]]] += 1
                assert _violation(d, c.x) <= c.answer_tol, where
                xq, infeasible = _quadprog(d)
                if xq is None:
                    figures["quadprog_infeasible" if infeasible else "quadprog_failed"] += 1
                    continue
                figures["compared"] += 1
                jc, jq = _objective(d, c.x), _objective(d, xq)
                assert jc <= jq + 1e-7 * (1.0 + abs(jq)), (where, jc, jq, PATH_NAMES[a[1]])
            assert c.cached_sets() == r.cached_sets()
            figures["evictions"] += max(0, r.made - c.cache_size)
    figures["seconds"] = round(time.perf_counter() - t0)
    assert figures["compared"] > 1000 and figures["bad_data"] > 100, figures
    assert figures["continued"] > 200 and figures["evictions"] > 100, figures
    assert figures["full"] + figures["inexact"] > 50, figures


# ------------------------------------------------------------------ arguments
def _arrays(rng: np.random.Generator, n: int) -> list[Any]:
    """Arguments of every wrong kind, and some right ones, for an array of ``n`` floats."""
    good = rng.standard_normal(n)
    return [good, good.astype(np.float32), good.astype(">f8"), good.astype(np.int64),
            good.astype(complex), np.repeat(good, 2)[::2], good[:-1], np.zeros(0),
            np.zeros((n, 1)), good.reshape(1, n), np.array(1.0), np.zeros(10**6),
            np.full(n, np.nan), np.full(n, np.inf), good.astype(object), good.tolist(),
            None, "s", b"\x00" * 8 * n, memoryview(good), memoryview(good.astype(np.float32)),
            np.zeros(n, dtype=bool), good.copy().view(np.int64)]


def _call(f: Callable[..., Any], *args: Any) -> None:
    with contextlib.suppress(ERRORS):
        f(*args)


def _walker() -> tuple[WarmStartSolver, list[Any]]:
    d = QpData(np.eye(3) * 2.0, np.array([[1.0, 1.0, 0.0], [0.0, 1.0, -1.0]]),
               np.full(3, -1.0), np.full(3, 1.0))
    d.lo[:], d.hi[:] = -0.5, 0.5
    s = WarmStartSolver(DaqpSolver())
    s.setup(d)
    return s, [s._s, s._b, s._kkt_all, d.f, s.x, s._piv_min, 16, 8, 1e-8, 1e-9, 1e-9, 1e-13]


def test_the_walker_takes_wrong_arguments_with_an_error_never_a_crash() -> None:
    """Every constructor argument replaced in turn by every wrong kind (and sizes, caps and
    tolerances by huge, negative, NaN and non-number values); then each method on a
    working walker with rows of every wrong kind, and the walker still solves."""
    rng = np.random.default_rng(5)
    s, args = _walker()
    cls = qp_kernel.Walker
    numbers = [0, -1, 7, 2**31, 2**62, 2**63, -(2**63), 2**80, 1e300, math.nan, math.inf,
               -math.inf, "8", None, 1.5, True]
    for i in range(len(args)):
        for bad in (_arrays(rng, np.size(args[i])) if i < 6 else numbers):
            trial = list(args)
            trial[i] = bad
            try:
                made = cls(*trial)
            except ERRORS:
                continue
            _call(made.insert, np.zeros(0, dtype=np.intp), s._hinv)  # and it walks
            _call(made.set_empty)
            _call(made.solve, -1)
            _call(made.walk_from, np.array([0, 4], dtype=np.intp), -1)
            if i < 6 and isinstance(bad, np.ndarray) and bad.ndim == 2:
                trial[i] = np.asfortranarray(np.zeros((2 * bad.shape[0], 2)))[:, ::2]
                _call(cls, *trial)
    _call(cls, *args[:5])
    _call(cls, *args, 1)
    with pytest.raises(TypeError):
        cls(*args, cache_size=8)
    w = s._walker
    rows: list[Any] = [np.array(r, dtype=np.int64).astype(dt) for dt in (np.intp, np.int32, np.uint64, float)
                       for r in ([], [0], [1, 0], [0, 0], [-1], [2**62], [0, 1, 2, 3],
                                 list(range(20)))]
    rows += [np.arange(6, dtype=np.intp)[::2], None, [0, 1], "x", np.array([[0, 1]])]
    for r in rows:
        for method in (w.has, w.set_current):
            _call(method, r)
        _call(w.insert, r, None)
        for kinv in (np.eye(4), np.eye(5), np.full((4, 4), np.nan), np.eye(4)[::-1].T, 3):
            _call(w.insert, r, kinv)
        for deadline in (-1, 0, 2**63, -(2**63), 1.5, None):
            _call(w.walk_from, r, deadline)
        _call(w.current_rows, r)
    for deadline in (-1, 0, 2**63, 2**70, -(2**63), 1.5, None, "x"):
        _call(w.solve, deadline)
    _call(w.solve)
    _call(w.solve, -1, -1)
    s.reset()
    s.data.f[:] = [5.0, -5.0, 1.0]  # type: ignore[union-attr]
    assert s.solve() == SOLVED and s.path == PATH_CONTINUED


def test_the_plant_and_the_wait_take_wrong_arguments_with_an_error_never_a_crash() -> None:
    """The compiled plant built and driven with NaN, infinite, huge, negative and
    non-number values (step counts kept finite or refused: a huge finite one would
    integrate for hours, issue 30 item 2), the compiled wait with out-of-range and wrong
    types (never waiting more than a millisecond)."""
    rng = np.random.default_rng(9)
    odd = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -0.0, 5e-324, "1", None, 2**80]
    nominal = [2e-4, 1e-3, 0.5, 0.9, 0.0, 2.5, 1e-4, 0.0, 0.0, False]
    for _ in range(400):
        args: list[Any] = list(nominal)
        for i in rng.choice(9, int(rng.integers(1, 4)), replace=False):
            args[i] = odd[int(rng.integers(0, len(odd)))]
        try:
            p = Plant(*args)
        except ERRORS:
            continue
        if not p.max_step_s >= 1e-6:  # too many steps to run here (refused or not)
            continue
        for _ in range(3):
            dt = [0.005, math.nan, math.inf, 1e300, -1.0, 0.0][int(rng.integers(0, 6))]
            _call(p.integrate, dt, odd[int(rng.integers(0, 8))], rng.standard_normal())
            _call(p.advance, 0.0, dt, 0.0, odd[int(rng.integers(0, 8))], 0.002, 1.0)
    p = Plant(*nominal)
    for bad in ((), (1.0,), (1.0, 2.0, "x"), (None, 0.0, 0.0), (0.005, 0.0, 0.0, 0.0)):
        _call(p.integrate, *bad)
        _call(p.advance, *bad)
    now = time.monotonic_ns()
    for wait_args in ((now, 0), (now + 10**6, 10**5), (-(2**62), 0), (0, 2**63 - 1), (now, -1), (2**63, 0), (now, 2**64), (1.5, 0), ("x", 0),
                      (now,), (now, 0, 0), ()):
        _call(_wait.sleep_until, *wait_args)
    assert time.monotonic_ns() - now < 2e9


def test_the_wait_for_a_wake_time_at_the_bottom_of_its_range_returns_at_once() -> None:
    """Found by the argument fuzz above: ``sleep_until(-2**63, 0)`` (a time long past)
    returns at once, as ``sleep_until(-2**62, 0)`` does (``wake_ns - now`` overflowed and
    slept for centuries; the wait now compares before it subtracts)."""
    code = "from maglev_rt.runtime import _wait; _wait.sleep_until(-(2**63), 0)"
    try:
        done = subprocess.run([sys.executable, "-c", code], timeout=2.0, check=False)
    except subprocess.TimeoutExpired:
        pytest.fail("sleep_until(-2**63, 0) still waiting after 2 s")
    assert done.returncode == 0  # (under make sanitize: UBSan's signed overflow report)
