"""The QP solvers side by side: adapters, a recorded sequence replayed in rounds.

Every solver is a :class:`~maglev_rt.control.qp.QpSolver` doing its library's per-step work
inside :meth:`solve` (the time around ``solve()`` is "update + solve from Python" for all);
it replays a sequence (:func:`replay`) and plugs into ``MpcController`` (the scaling study).

- ``maglev_rt``: what the daemon builds (``make_solver`` with the default config: exact
  active-set warm start around piqp, ``qp_max_iter`` = 30); ``maglev_rt_daqp``: the same
  warm start around daqp (``controller.solver = "daqp"``); ``maglev_rt_daqp_nowarm``: daqp
  alone through maglev_rt's wrapper (``warm_start = false``; daqp keeps its own active set).
- ``piqp``: maglev_rt's piqp backend alone (set up once, ``update`` each step; its tight
  duality-gap tolerances), ``max_iter`` = 100.
- ``daqp``: ``daqp.Model`` set up once, ``update(f, bupper, blower)`` (keeps its active set).
- ``osqp``: ``osqp.OSQP`` set up once, ``update(q, l, u)``, warm starting and polishing on,
  default tolerances (1e-3).
- ``quadprog``: ``quadprog.solve_qp`` on the rows with a finite bound (no setup exists).
- ``proxsuite``: proxqp dense, set up once, ``update(g, l, u)``, warm started from the
  previous result, ``eps_abs`` 1e-9 (``pip install proxsuite``; skipped when absent).
- ``qpoases``: qpOASES's ``QProblem`` with its MPC options, ``init`` once, ``hotstart`` each
  step (:mod:`tools.qpoases_hot`: a C++ binding built against ``cmeel-qpoases``; skipped
  when that or ``g++`` is absent).
- ``cvxpy``: a DPP problem with parameters ``f``, ``lo``, ``hi`` compiled once, then
  ``problem.solve()`` with cvxpy's default choices (it picks its solver; see the report).
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.qp import (
    FAILED,
    INFEASIBLE,
    MAX_ITER,
    NUMERICS,
    SOLVED,
    DaqpSolver,
    PiqpSolver,
    QpData,
    QpSolver,
    make_solver,
)
from maglev_rt.runtime.stats import percentiles
from tools.bench_exact import ExactReference, max_violation
from tools.qp_sequence import QpRecord, fresh, load
from tools.qpoases_hot import QpoasesHot
from tools.qpoases_hot import missing as qpoases_missing

FloatArray = NDArray[np.float64]
T = TypeVar("T")


# ------------------------------------------------------------------ adapters
class _Stacked(QpSolver):
    """Bounds on the rows of ``[I; G]`` (``_a``) stacked once (``_lo``, ``_up``; ``_lo_fin``,
    ``_up_fin``: the rows with a finite one); :meth:`_stack` copies the current row bounds
    into their tails in place, each step."""

    def _setup(self, data: QpData) -> None:
        n = data.n
        self._a = np.vstack([np.eye(n), data.g])
        self._lo = np.concatenate([data.xl, data.lo])
        self._up = np.concatenate([data.xu, data.hi])
        self._lo_rows, self._up_rows = self._lo[n:], self._up[n:]
        self._lo_fin = np.flatnonzero(np.isfinite(self._lo))
        self._up_fin = np.flatnonzero(np.isfinite(self._up))

    def _stack(self) -> QpData:
        d = self.data
        assert d is not None
        np.copyto(self._lo_rows, d.lo)
        np.copyto(self._up_rows, d.hi)
        return d


class DaqpDirect(_Stacked):
    """``daqp.Model`` with bounds on ``[x; G x]`` stacked once; keeps the last multipliers."""

    name = "daqp"

    def _setup(self, data: QpData) -> None:
        import daqp

        super()._setup(data)
        self._model = daqp.Model()
        code = self._model.setup(data.h, data.f, data.g, self._up, self._lo)
        code = code[0] if isinstance(code, tuple) else code
        if code < 0:
            raise ValueError(f"daqp setup failed with exit flag {code}")
        self.lam = np.zeros(data.n + data.m)

    def _solve(self) -> int:
        # daqp's exit flags as maglev_rt's daqp backend reads them (a refused update: no solve)
        code = int(self._model.update(f=self._stack().f, bupper=self._up, blower=self._lo))
        if code < 0:
            return DaqpSolver._UPDATE.get(code, DaqpSolver._UNKNOWN)[0]
        x, _fval, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        if flag > 0:
            np.copyto(self.x, x)
            self.lam = info["lam"]
        return DaqpSolver._EXIT.get(int(flag), DaqpSolver._UNKNOWN)[0]

    def active_set(self) -> list[tuple[int, int]]:
        """Rows of ``[I; G]`` with a nonzero multiplier and their side (+1 upper)."""
        return [(int(i), 1 if self.lam[i] > 0 else -1) for i in np.flatnonzero(self.lam)]


class OsqpDirect(_Stacked):
    """``osqp.OSQP`` on ``l <= [I; G] x <= u``: set up once, warm started and polished."""

    name = "osqp"

    def _setup(self, data: QpData) -> None:
        import osqp
        import scipy.sparse as sp

        super()._setup(data)
        self._p = osqp.OSQP()
        self._p.setup(sp.csc_matrix(np.triu(data.h)), data.f, sp.csc_matrix(self._a), self._lo,
                      self._up,
                      verbose=False, polishing=True, warm_starting=True)
        st = osqp.SolverStatus
        self._ok = (int(st.OSQP_SOLVED), int(st.OSQP_SOLVED_INACCURATE))
        self._infeas = (int(st.OSQP_PRIMAL_INFEASIBLE), int(st.OSQP_DUAL_INFEASIBLE))

    def _solve(self) -> int:
        self._p.update(q=self._stack().f, l=self._lo, u=self._up)
        r = self._p.solve(raise_error=False)
        self.iterations = int(r.info.iter)
        st = r.info.status_val
        if st in self._ok:
            np.copyto(self.x, r.x)
            return SOLVED
        if st in self._infeas:
            return INFEASIBLE
        return MAX_ITER


class QuadprogDirect(_Stacked):
    """``quadprog.solve_qp(H, -f, C, b)`` with ``C' x >= b`` from the finite bounds."""

    name = "quadprog"

    def _setup(self, data: QpData) -> None:
        import quadprog

        super()._setup(data)
        self._qp = quadprog.solve_qp
        self._c = np.ascontiguousarray(np.vstack([self._a[self._lo_fin],
                                                  -self._a[self._up_fin]]).T)
        self._qb = np.empty(self._lo_fin.size + self._up_fin.size)
        self._neg_f = np.empty(data.n)
        self._h = data.h.copy()

    def _solve(self) -> int:
        d = self._stack()
        b, k = self._qb, self._lo_fin.size
        np.take(self._lo, self._lo_fin, out=b[:k])
        np.take(self._up, self._up_fin, out=b[k:])
        np.negative(b[k:], out=b[k:])
        np.negative(d.f, out=self._neg_f)
        try:
            x, _obj, _xu, it, _lag, _act = self._qp(self._h, self._neg_f, self._c, b, 0)
        except ValueError as e:
            return INFEASIBLE if "inconsistent" in str(e) else NUMERICS
        self.iterations = int(it[0])
        np.copyto(self.x, x)
        return SOLVED


class CvxpyParam(_Stacked):
    """A cvxpy problem with parameters, compiled once; ``problem.solve()`` per step."""

    name = "cvxpy"

    def _setup(self, data: QpData) -> None:
        import warnings

        import cvxpy as cp

        # cvxpy warns on every "optimal_inaccurate" answer; the status is counted instead
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        super()._setup(data)
        self._x = cp.Variable(data.n)
        self._f = cp.Parameter(data.n)
        self._lo_v, self._hi_v = np.empty(self._lo_fin.size), np.empty(self._up_fin.size)
        self._lo_p, self._hi_p = cp.Parameter(self._lo_v.size), cp.Parameter(self._hi_v.size)
        obj = 0.5 * cp.quad_form(self._x, cp.psd_wrap(data.h)) + self._f @ self._x
        cons = [self._a[self._lo_fin] @ self._x >= self._lo_p,
                self._a[self._up_fin] @ self._x <= self._hi_p]
        self._prob = cp.Problem(cp.Minimize(obj), cons)
        if not self._prob.is_dpp():
            raise ValueError("cvxpy problem is not DPP")
        self._load()
        self._prob.solve()  # compile once (outside the timed calls)
        self.solver_name = str(self._prob.solver_stats.solver_name)
        self.bench_note = f"cvxpy chose {self.solver_name}"

    def _load(self) -> None:
        self._f.value = self._stack().f
        self._lo_p.value = np.take(self._lo, self._lo_fin, out=self._lo_v)
        self._hi_p.value = np.take(self._up, self._up_fin, out=self._hi_v)

    def _solve(self) -> int:
        self._load()
        try:
            self._prob.solve()
        except Exception:  # cvxpy raises SolverError on numerical trouble
            return NUMERICS
        st = self._prob.status
        self.iterations = int(self._prob.solver_stats.num_iters or 0)
        if st in ("optimal", "optimal_inaccurate") and self._x.value is not None:
            np.copyto(self.x, self._x.value)
            return SOLVED
        return INFEASIBLE if "infeasible" in str(st) else FAILED


class ProxsuiteDense(QpSolver):
    """proxsuite's dense proxqp with the box as box constraints, set up once, ``update(g, l,
    u)`` each step, warm started from the previous result; ``eps_abs`` 1e-9 (the exact
    solvers' level; its default 1e-5 would be judged by the same accuracy columns)."""

    name = "proxsuite"
    _BIG = 1e20  # proxsuite's "no bound"

    def _setup(self, data: QpData) -> None:
        import proxsuite

        px = proxsuite.proxqp
        self._qp = px.dense.QP(data.n, 0, data.m, True)
        st = self._qp.settings
        st.eps_abs, st.eps_rel, st.verbose = 1e-9, 0.0, False
        st.initial_guess = px.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._ok = px.QPSolverOutput.PROXQP_SOLVED
        self._infeasible = (px.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE,
                            px.QPSolverOutput.PROXQP_DUAL_INFEASIBLE)
        self._lo, self._hi = np.empty(data.m), np.empty(data.m)
        self._xl = np.clip(data.xl, -self._BIG, self._BIG)
        self._xu = np.clip(data.xu, -self._BIG, self._BIG)
        self._load()
        self._qp.init(data.h, data.f, None, None, data.g, self._lo, self._hi, self._xl,
                      self._xu)
        self._qp.solve()  # a previous result to warm start from (an update before crashes)

    def _load(self) -> None:
        d = self.data
        assert d is not None
        np.clip(d.lo, -self._BIG, self._BIG, out=self._lo)
        np.clip(d.hi, -self._BIG, self._BIG, out=self._hi)

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        self._load()
        self._qp.update(g=d.f, l=self._lo, u=self._hi, l_box=self._xl, u_box=self._xu)
        self._qp.solve()
        r = self._qp.results
        self.iterations = int(r.info.iter)
        if r.info.status == self._ok:
            np.copyto(self.x, r.x)
            return SOLVED
        return INFEASIBLE if r.info.status in self._infeasible else MAX_ITER


#: Benchmark name -> (modules it needs, factory); see the module docstring.
SOLVERS: dict[str, tuple[tuple[str, ...], Callable[[], QpSolver]]] = {
    "maglev_rt": (("piqp",), lambda: make_solver("piqp")),
    "piqp": (("piqp",), lambda: PiqpSolver(max_iter=100)),
    "daqp": (("daqp",), DaqpDirect), "osqp": (("osqp", "scipy.sparse"), OsqpDirect),
    "quadprog": (("quadprog",), QuadprogDirect), "cvxpy": (("cvxpy",), CvxpyParam),
    "maglev_rt_daqp": (("daqp",), lambda: make_solver("daqp")),
    "maglev_rt_daqp_nowarm": (("daqp",), lambda: make_solver("daqp", False)),
    "proxsuite": (("proxsuite",), ProxsuiteDense), "qpoases": ((), QpoasesHot),
}
#: Requirements beyond modules: name -> why it cannot run here (None: it can).
CHECKS: dict[str, Callable[[], str | None]] = {"qpoases": qpoases_missing}


def make(name: str) -> QpSolver:
    """A fresh, not yet set up, solver by benchmark name (see the module docstring)."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}")
    return SOLVERS[name][1]()


def available(names: Sequence[str] = tuple(SOLVERS)) -> tuple[list[str], dict[str, str]]:
    """``(usable names, {skipped name: reason})`` (an optional solver may be missing)."""
    ok, skipped = [], {}
    for n in names:
        try:
            for module in SOLVERS[n][0]:
                __import__(module)
            why = CHECKS[n]() if n in CHECKS else None
        except ImportError as e:
            why = f"not installed ({e}); pip install 'maglev-rt[bench]'"
        if why is None:
            ok.append(n)
        else:
            skipped[n] = why
    return ok, skipped


def us_stats(t_us: FloatArray | list[float]) -> dict[str, float]:
    """``median_us``, ``p99_us`` and ``max_us`` of times in us."""
    p = percentiles(np.asarray(t_us, dtype=float))
    return {"median_us": p["p50"], "p99_us": p["p99"], "max_us": p["max"]}


# -------------------------------------------------------------------- rounds
def rotated(names: Sequence[T], r: int) -> list[T]:
    """``names`` rotated by round ``r``: each alternative leads a round in turn."""
    k = r % len(names)
    return [*names[k:], *names[:k]]


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null (OSQP's C code prints "Polishing not needed")."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


@contextlib.contextmanager
def timed() -> Iterator[None]:
    """Around timed calls: a collection first, then the collector off, fd 1 quiet."""
    gc.collect()
    gc.disable()
    try:
        with quiet_stdout():
            yield
    finally:
        gc.enable()


# -------------------------------------------------------------------- replay
@dataclass
class Replay:
    """One solver's replay of a sequence over all rounds."""

    times_us: list[FloatArray] = field(default_factory=list)  # per round
    iters: NDArray[np.int64] | None = None
    xs: FloatArray | None = None  # answers of the first round
    status: NDArray[np.int64] | None = None
    paths: NDArray[np.int64] | None = None  # qp.PATH_* of the first round
    note: str = ""


def replay(names: Sequence[str], data: QpData, log: Sequence[QpRecord], rounds: int,
           progress: Callable[[str], None] = lambda s: None,
           warm_passes: int = 0) -> dict[str, Replay]:
    """Replay ``log`` in order through each solver, ``rounds`` times, solvers interleaved.

    Each round sets every solver up afresh (a warm start or cache starts cold, as in a
    new daemon) and runs them in a rotated order; the collector is off during the timed
    calls of every solver alike. ``warm_passes``: untimed passes over ``log`` with the same
    solver before the timed one (the warm start's factor cache has then met every set).
    """
    out = {n: Replay() for n in names}
    k = len(log)
    for r in range(rounds):
        for name in rotated(names, r):
            progress(f"qp round {r + 1}/{rounds}: {name}")
            d = fresh(data)
            s = make(name)
            with quiet_stdout():
                s.setup(d)
            res = out[name]
            t = np.empty(k)
            first = r == 0
            if first:
                res.xs = np.empty((k, d.n))
                res.iters, res.status, res.paths = (np.empty(k, dtype=np.int64)
                                                    for _ in range(3))
            with timed():
                for _ in range(warm_passes):  # untimed: the factor cache meets the sets
                    for rec in log:
                        load(d, rec)
                        s.solve()
                for i, rec in enumerate(log):
                    load(d, rec)
                    t0 = time.perf_counter_ns()
                    st = s.solve()
                    t[i] = (time.perf_counter_ns() - t0) * 1e-3
                    if first:
                        res.xs[i] = s.x  # type: ignore[index]
                        res.iters[i] = s.iterations  # type: ignore[index]
                        res.status[i] = st  # type: ignore[index]
                        res.paths[i] = s.path  # type: ignore[index]
            res.times_us.append(t)
            if first:  # what the adapter has to say of its first round (cvxpy, qpoases)
                res.note = str(getattr(s, "bench_note", ""))
    return out


def references(data: QpData, log: Sequence[QpRecord],
               hints: dict[str, FloatArray] | None = None,
               progress: Callable[[str], None] = lambda s: None) -> tuple[FloatArray, int]:
    """Certified optimum of every QP of ``log`` (:mod:`tools.bench_exact`), and how many
    could not be certified (those keep daqp's answer)."""
    ref = ExactReference(data)
    d = fresh(data)
    dq = DaqpDirect()
    dq.setup(d)
    out = np.empty((len(log), data.n))
    for i, (f, lo, hi) in enumerate(log):
        if i % 500 == 0:
            progress(f"exact reference {i}/{len(log)}")
        load(d, (f, lo, hi))
        ok = dq.solve() == SOLVED
        h = [dq.x.copy()] if ok else []
        h += [v[i] for v in (hints or {}).values()]
        out[i], _ = ref.solve(f, lo, hi, h, dq.active_set() if ok else None)
    return out, ref.unverified


def accuracy(data: QpData, log: Sequence[QpRecord], xs: FloatArray, status: NDArray[np.int64],
             ref: FloatArray) -> tuple[float, float, int]:
    """``(max |x - x*|, max constraint violation, failed solves)`` over the solved QPs."""
    ok = status == SOLVED
    err = float(np.abs(xs[ok] - ref[ok]).max()) if ok.any() else float("nan")
    viol = max((max_violation(data, xs[i], lo, hi) for i, (_f, lo, hi) in enumerate(log)
                if ok[i]), default=float("nan"))
    return err, viol, int((~ok).sum())


def summary(res: dict[str, Replay]) -> dict[str, dict[str, Any]]:
    """Medians, p99, maxima, iterations and per-round ratios to maglev_rt's."""
    out: dict[str, dict[str, Any]] = {}
    o = res.get("maglev_rt")
    for name, r in res.items():
        assert r.iters is not None
        out[name] = us_stats(np.concatenate(r.times_us)) | {
            "iters_median": float(np.median(r.iters)),
            "ratio_to_maglev_rt_per_round": [] if o is None else [
                float(np.median(t) / np.median(t0)) for t, t0 in zip(r.times_us, o.times_us,
                                                                     strict=True)],
            "note": r.note}
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench_solvers``: the recorded sequence through the solvers."""
    import argparse
    import dataclasses
    import json

    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_solvers",
        description="Record the QP sequence (tools.qp_sequence: closed-loop virtual-time runs "
        "of the daemon), replay it in order through each solver (rounds interleaved, fresh "
        "setup each round, collector off) and judge every answer against the certified exact "
        "optimum (tools.bench_exact). Prints median / p99 / max us per solve and the max "
        "error; this is tools.bench's 'qp' part.",
        epilog="solvers: " + ", ".join(SOLVERS) + " (one missing from the environment is "
        "skipped with the reason). Example: python -m tools.bench_solvers --solvers "
        "maglev_rt daqp --rounds 3")
    ap.add_argument("--solvers", nargs="+", choices=tuple(SOLVERS), default=list(SOLVERS),
                    metavar="NAME", help="which solvers (default: all)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds (default 2)")
    ap.add_argument("--record-s", type=float, default=2.6,
                    help="simulated seconds of each of the 4 recording runs (default 2.6)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    a = ap.parse_args(argv)
    if a.rounds < 1 or not a.record_s > 0:
        ap.error("--rounds must be >= 1 and --record-s > 0")
    from tools.bench import QUICK, Progress, _clean, run_qp

    plan = dataclasses.replace(QUICK, record_s=a.record_s, qp_rounds=a.rounds,
                               solvers=tuple(a.solvers), profile=False)
    out = run_qp(plan, Progress())
    print(f"{out['qp_sequence']['qps']} QPs, {a.rounds} rounds")
    print(f"{'solver':24s} {'median us':>10} {'p99 us':>9} {'max us':>9} {'max err V':>10}")
    for name, q in out["qp"].items():
        print(f"{name:24s} {q['median_us']:10.2f} {q['p99_us']:9.2f} {q['max_us']:9.1f} "
              f"{q['max_err']:10.1e}")
    for name, why in out["skipped_solvers"].items():
        print(f"{name}: skipped, {why}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(_clean(out), f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
