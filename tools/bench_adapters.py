"""QP solver adapters: every solver of the comparison as a :class:`~maglev_rt.control.qp.QpSolver`.

Each adapter does what its library needs per step (copy bounds into its own arrays,
assign parameters, ...) inside :meth:`solve`, so the time measured around ``solve()`` is
"update + solve from Python" for all of them.

- ``maglev_rt``: what the daemon builds (``make_solver`` with the default config:
  exact active-set warm start around piqp, ``qp_max_iter`` = 30, ``qp_kernel = "auto"``:
  the compiled kernel where it is built); ``maglev_rt_numpy``: the same with
  ``qp_kernel = "numpy"`` (the warm start's dense work in numpy calls).
- ``maglev_rt_daqp``: the same warm start around daqp (``controller.solver = "daqp"``), an
  extra row: the daemon's other configured backend; ``maglev_rt_daqp_nowarm``: daqp alone
  through maglev_rt's wrapper (``solver = "daqp"``, ``warm_start = false``; daqp keeps its
  own active set between solves).
- ``piqp``: maglev_rt's piqp backend alone (set up once, ``update`` each step; its tight
  duality-gap tolerances), ``max_iter`` = 100.
- ``daqp``: ``daqp.Model`` set up once, ``update(f, bupper, blower)`` (keeps its active set),
  default settings.
- ``osqp``: ``osqp.OSQP`` set up once, ``update(q, l, u)``, warm starting and polishing on,
  default tolerances (1e-3).
- ``quadprog``: ``quadprog.solve_qp`` on the rows with a finite bound (no setup exists).
- ``cvxpy``: a DPP problem with parameters ``f``, ``lo``, ``hi`` compiled once, then
  ``problem.solve()`` with cvxpy's default choices (it picks its solver; see the report).

An optional solver that cannot be imported is skipped with the reason (:func:`available`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.qp import (
    FAILED,
    INFEASIBLE,
    MAX_ITER,
    NUMERICS,
    SOLVED,
    PiqpSolver,
    QpData,
    QpSolver,
    make_solver,
)

FloatArray = NDArray[np.float64]

SOLVERS = ("maglev_rt", "maglev_rt_numpy", "piqp", "daqp", "osqp", "quadprog", "cvxpy",
           "maglev_rt_daqp", "maglev_rt_daqp_nowarm")


class DaqpDirect(QpSolver):
    """``daqp.Model`` with bounds on ``[x; G x]`` stacked once; keeps the last multipliers."""

    name = "daqp"

    def _setup(self, data: QpData) -> None:
        import daqp

        n = data.n
        self._up = np.concatenate([data.xu, data.hi])
        self._lo = np.concatenate([data.xl, data.lo])
        self._up_rows, self._lo_rows = self._up[n:], self._lo[n:]
        self._model = daqp.Model()
        code = self._model.setup(data.h, data.f, data.g, self._up, self._lo)
        code = code[0] if isinstance(code, tuple) else code
        if code < 0:
            raise ValueError(f"daqp setup failed with exit flag {code}")
        self.lam = np.zeros(n + data.m)

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        np.copyto(self._up_rows, d.hi)
        np.copyto(self._lo_rows, d.lo)
        self._model.update(f=d.f, bupper=self._up, blower=self._lo)
        x, _fval, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        if flag > 0:
            np.copyto(self.x, x)
            self.lam = info["lam"]
            return SOLVED
        return INFEASIBLE if flag == -2 else MAX_ITER if flag == -4 else FAILED

    def active_set(self) -> list[tuple[int, int]]:
        """Rows of ``[I; G]`` with a nonzero multiplier and their side (+1 upper)."""
        return [(int(i), 1 if self.lam[i] > 0 else -1) for i in np.flatnonzero(self.lam)]


class OsqpDirect(QpSolver):
    """``osqp.OSQP`` on ``l <= [I; G] x <= u``: set up once, warm started and polished."""

    name = "osqp"

    def _setup(self, data: QpData) -> None:
        import osqp
        import scipy.sparse as sp

        n = data.n
        self._l = np.concatenate([data.xl, data.lo])
        self._u = np.concatenate([data.xu, data.hi])
        self._l_rows, self._u_rows = self._l[n:], self._u[n:]
        a = sp.csc_matrix(np.vstack([np.eye(n), data.g]))
        self._p = osqp.OSQP()
        self._p.setup(sp.csc_matrix(np.triu(data.h)), data.f, a, self._l, self._u,
                      verbose=False, polishing=True, warm_starting=True)
        st = osqp.SolverStatus
        self._ok = (int(st.OSQP_SOLVED), int(st.OSQP_SOLVED_INACCURATE))
        self._infeas = (int(st.OSQP_PRIMAL_INFEASIBLE), int(st.OSQP_DUAL_INFEASIBLE))

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        np.copyto(self._l_rows, d.lo)
        np.copyto(self._u_rows, d.hi)
        self._p.update(q=d.f, l=self._l, u=self._u)
        r = self._p.solve(raise_error=False)
        self.iterations = int(r.info.iter)
        st = r.info.status_val
        if st in self._ok:
            np.copyto(self.x, r.x)
            return SOLVED
        if st in self._infeas:
            return INFEASIBLE
        return MAX_ITER


def _finite_rows(data: QpData) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
    """``(A_all, rows with a finite lower bound, rows with a finite upper bound)``."""
    a_all = np.vstack([np.eye(data.n), data.g])
    lo_all = np.concatenate([data.xl, data.lo])
    hi_all = np.concatenate([data.xu, data.hi])
    return a_all, np.flatnonzero(np.isfinite(lo_all)), np.flatnonzero(np.isfinite(hi_all))


class QuadprogDirect(QpSolver):
    """``quadprog.solve_qp(H, -f, C, b)`` with ``C' x >= b`` from the finite bounds."""

    name = "quadprog"

    def _setup(self, data: QpData) -> None:
        import quadprog

        self._qp = quadprog.solve_qp
        n = data.n
        a_all, lo_rows, hi_rows = _finite_rows(data)
        self._c = np.ascontiguousarray(np.vstack([a_all[lo_rows], -a_all[hi_rows]]).T)
        self._box_lo = lo_rows[lo_rows < n]
        self._box_hi = hi_rows[hi_rows < n]
        self._g_lo = lo_rows[lo_rows >= n] - n
        self._g_hi = hi_rows[hi_rows >= n] - n
        self._b = np.empty(lo_rows.size + hi_rows.size)
        self._nlo = lo_rows.size
        self._neg_f = np.empty(n)
        self._h = data.h.copy()

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        b, k = self._b, self._nlo
        nb = self._box_lo.size
        b[:nb] = d.xl[self._box_lo]
        b[nb:k] = d.lo[self._g_lo]
        nbh = self._box_hi.size
        np.negative(d.xu[self._box_hi], out=b[k:k + nbh])
        np.negative(d.hi[self._g_hi], out=b[k + nbh:])
        np.negative(d.f, out=self._neg_f)
        try:
            x, _obj, _xu, it, _lag, _act = self._qp(self._h, self._neg_f, self._c, b, 0)
        except ValueError as e:
            return INFEASIBLE if "inconsistent" in str(e) else NUMERICS
        self.iterations = int(it[0])
        np.copyto(self.x, x)
        return SOLVED


class CvxpyParam(QpSolver):
    """A cvxpy problem with parameters, compiled once; ``problem.solve()`` per step."""

    name = "cvxpy"

    def _setup(self, data: QpData) -> None:
        import warnings

        import cvxpy as cp

        # cvxpy warns on every "optimal_inaccurate" answer; the status is counted instead
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        a_all, lo_rows, hi_rows = _finite_rows(data)
        n = data.n
        self._x = cp.Variable(n)
        self._f = cp.Parameter(n)
        self._lo_p = cp.Parameter(lo_rows.size)
        self._hi_p = cp.Parameter(hi_rows.size)
        self._lo_rows = lo_rows[lo_rows >= n] - n
        self._hi_rows = hi_rows[hi_rows >= n] - n
        self._box_lo = data.xl[lo_rows[lo_rows < n]]
        self._box_hi = data.xu[hi_rows[hi_rows < n]]
        self._lo_v = np.empty(lo_rows.size)
        self._hi_v = np.empty(hi_rows.size)
        obj = 0.5 * cp.quad_form(self._x, cp.psd_wrap(data.h)) + self._f @ self._x
        cons = [a_all[lo_rows] @ self._x >= self._lo_p, a_all[hi_rows] @ self._x <= self._hi_p]
        self._prob = cp.Problem(cp.Minimize(obj), cons)
        if not self._prob.is_dpp():
            raise ValueError("cvxpy problem is not DPP")
        self._load()
        self._prob.solve()  # compile once (outside the timed calls)
        self.solver_name = str(self._prob.solver_stats.solver_name)

    def _load(self) -> None:
        d = self.data
        assert d is not None
        nb = self._box_lo.size
        self._lo_v[:nb] = self._box_lo
        self._lo_v[nb:] = d.lo[self._lo_rows]
        nbh = self._box_hi.size
        self._hi_v[:nbh] = self._box_hi
        self._hi_v[nbh:] = d.hi[self._hi_rows]
        self._f.value = d.f
        self._lo_p.value = self._lo_v
        self._hi_p.value = self._hi_v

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


def make(name: str, max_iter: int = 30) -> QpSolver:
    """A fresh, not yet set up, solver by benchmark name (see the module docstring)."""
    if name == "maglev_rt":
        return make_solver("piqp", True, max_iter)
    if name == "maglev_rt_numpy":
        return make_solver("piqp", True, max_iter, kernel="numpy")
    if name == "maglev_rt_daqp":
        return make_solver("daqp", True, max_iter)
    if name == "maglev_rt_daqp_nowarm":
        return make_solver("daqp", False, max_iter)
    if name == "piqp":
        return PiqpSolver(max_iter=100)
    if name == "daqp":
        return DaqpDirect()
    if name == "osqp":
        return OsqpDirect()
    if name == "quadprog":
        return QuadprogDirect()
    if name == "cvxpy":
        return CvxpyParam()
    raise ValueError(f"unknown solver {name!r}")


def available(names: Sequence[str] = SOLVERS) -> tuple[list[str], dict[str, str]]:
    """``(usable names, {skipped name: reason})`` (an optional solver may be missing)."""
    mods = {"maglev_rt": "piqp", "maglev_rt_numpy": "piqp", "maglev_rt_daqp": "daqp",
            "maglev_rt_daqp_nowarm": "daqp", "piqp": "piqp", "daqp": "daqp",
            "osqp": "osqp", "quadprog": "quadprog", "cvxpy": "cvxpy"}
    ok, skipped = [], {}
    for n in names:
        try:
            __import__(mods[n])
            if n == "osqp":
                __import__("scipy.sparse")
            ok.append(n)
        except ImportError as e:
            skipped[n] = f"not installed ({e}); pip install 'maglev-rt[bench]'"
    return ok, skipped
