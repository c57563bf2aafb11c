"""Dense QP backends behind one small interface, and an exact active-set warm start.

The problem, fixed in structure at setup, with ``n`` variables and ``m`` general rows::

    minimise    1/2 x' H x + f' x
    subject to  lo <= G x <= hi          (m rows; one side may be +-inf)
                xl <= x  <= xu           (box; fixed at setup)

The controller writes ``f``, ``lo`` and ``hi`` of a :class:`QpData` in place every step
and calls :meth:`QpSolver.solve`, which returns a status int and leaves the answer in
the preallocated ``x``. A failed solve is a status value, never an exception, and no
answer is ``SOLVED`` unchecked: :meth:`QpSolver.solve` refuses data with a NaN or an
infinity where none may be (``BAD_DATA``) before any solver runs, and checks every answer
against the bounds and rows, whatever produced it (``BAD_ANSWER``).

The exact warm start (:class:`WarmStartSolver`; its paths: README, "The control law") runs around
either backend; its walk is the compiled ``Walker`` of :mod:`maglev_rt.control.qp_kernel`.

The module is one piece (over 450 lines) because the warm start works on the backends' own
data layout and statuses (it runs one as its backstop and polishes its answer): split
apart, each piece would need the others' internals.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

# Solve statuses and answer paths (ints: no object per step): their names in
# maglev_rt.control.codes, the one table of every code's name.
from maglev_rt.control.codes import (  # noqa: F401 (re-exported)
    BAD_ANSWER,
    BAD_DATA,
    FAILED,
    INFEASIBLE,
    MAX_ITER,
    NUMERICS,
    PATH_CONTINUED,
    PATH_FALLBACK,
    PATH_FULL,
    PATH_INEXACT,
    PATH_NAMES,
    PATH_UNCONSTRAINED,
    PATH_WARM,
    SOLVED,
    STATUS_NAMES,
    TIME_LIMIT,
)
from maglev_rt.control.qp_kernel import WALK_CONTINUED, WALK_TIME, WALK_WARM, Checker, Walker

FloatArray = NDArray[np.float64]
_perf_ns = time.perf_counter_ns

#: ``solver.reason`` of each failed check (``qp_kernel.Checker``'s codes).
_CHECK_REASONS = ("", "f has a NaN or an infinity", "the answer is not finite",
                  "the answer is outside a bound or row by more than answer_tol",
                  "lo or hi has a NaN, lo = +inf or hi = -inf")

#: The path of a walk's code (``WALK_WARM``, ``WALK_CONTINUED``).
_WALK_PATH = (PATH_WARM, PATH_CONTINUED)

#: Backend names accepted by :func:`make_solver`.
SOLVER_CHOICES = ("piqp", "daqp")


class QpData:
    """The QP's matrices (fixed) and per-step vectors (written in place by the caller).

    Parameters
    ----------
    h : (n, n) symmetric positive definite Hessian (finite).
    g : (m, n) general constraint matrix (``m`` may be 0; finite).
    xl, xu : (n,) box bounds (``xl`` may be -inf, ``xu`` +inf; no NaN), fixed after setup.

    Attributes
    ----------
    f : (n,) gradient, written by the caller each step.
    lo, hi : (m,) row bounds, written by the caller each step.
    vec : (n + 2 m,) ``[f; lo; hi]``: the three are views of it (one product can fill all).
    """

    def __init__(self, h: FloatArray, g: FloatArray, xl: FloatArray, xu: FloatArray) -> None:
        h = np.ascontiguousarray(h, dtype=float)
        g = np.ascontiguousarray(g, dtype=float)
        n = h.shape[0] if h.ndim == 2 else -1
        problems = [f"{k} has a NaN or an infinity" for k, a in (("H", h), ("G", g))
                    if not np.isfinite(a).all()]
        if h.ndim != 2 or h.shape != (n, n):
            problems.append(f"H must be square (n, n), got {h.shape}")
        elif not problems and not np.allclose(h, h.T, rtol=0.0,
                                              atol=1e-12 * max(1.0, float(np.abs(h).max()))):
            problems.append("H must be symmetric")
        if g.ndim != 2 or g.shape[1] != n:
            problems.append(f"G must be (m, {n}), got {g.shape}")
        for name, v in (("xl", xl), ("xu", xu)):
            if np.shape(v) != (n,):
                problems.append(f"{name} must have shape ({n},), got {np.shape(v)}")
        if problems:
            raise ValueError("QP setup: " + "; ".join(problems))
        self.n = n
        self.m = g.shape[0]
        self.h = h
        self.g = g
        self.xl = np.array(xl, dtype=float)
        self.xu = np.array(xu, dtype=float)
        if not (np.all(self.xl <= self.xu) and np.all(self.xl < np.inf)
                and np.all(self.xu > -np.inf)):
            raise ValueError("QP setup: box bounds need xl <= xu, no NaN, xl < inf, xu > -inf")
        m = self.m
        self.vec = np.zeros(n + 2 * m)
        self.f, self.lo, self.hi = self.vec[:n], self.vec[n:n + m], self.vec[n + m:]
        self.lo.fill(-np.inf)
        self.hi.fill(np.inf)


class QpSolver(ABC):
    """One QP backend. Call :meth:`setup` once, then :meth:`solve` every step.

    Attributes (valid after each solve)
    -----------------------------------
    x : (n,) the answer (preallocated; overwritten in place).
    status : one of ``SOLVED``, ``MAX_ITER``, ``INFEASIBLE``, ``NUMERICS``, ``FAILED``,
        ``TIME_LIMIT``, ``BAD_DATA``, ``BAD_ANSWER``.
    reason : why the last solve is not ``SOLVED`` when the checks below or daqp's exit
        flag say (a constant string; ``""`` otherwise).
    path : ``PATH_WARM``, ``PATH_CONTINUED``, ``PATH_FULL`` or ``PATH_INEXACT``.
    iterations : backend iterations (0 on the warm path; active-set changes on ``continued``).
    solve_ns : wall time of the whole solve call, ns.
    time_budget_ns : wall-clock budget of a solve, ns (``None``: none; the real clock's
        session sets the period): the warm start stops there with ``TIME_LIMIT``.
    answer_tol : the answer check's tolerance, V (absolute; ``1e-6``: daqp's own primal
        tolerance).

    Checks (:meth:`solve`, every backend; docs/faults.md): ``f`` finite, ``lo``, ``hi`` free
    of NaN, ``lo < inf``, ``hi > -inf`` before the solver runs (else ``BAD_DATA``); a
    ``SOLVED`` answer finite and within every bound and row by ``answer_tol`` (else
    ``BAD_ANSWER``).
    """

    name = "qp"
    time_budget_ns: int | None = None
    answer_tol = 1e-6
    _answer_tol = 1e-6
    #: The last solve wrote the controller's moves too (``WarmStartSolver.bind_program``).
    moved = False

    def __init__(self) -> None:
        self.data: QpData | None = None
        self.x = np.zeros(0)
        self.status = FAILED
        self.path = PATH_FULL
        self.iterations = 0
        self.solve_ns = 0
        self.reason = ""
        self._t0_ns = 0

    def setup(self, data: QpData) -> None:
        """Set up once (allocates). Every constraint is also one row of ``S x <= b``, ``S = [I;
        G; -I; -G]``, ``b = [xu; hi; -xl; -lo]`` (refreshed by every :meth:`solve`)."""
        self.data = data
        n, na = data.n, data.n + data.m
        self.x = np.zeros(n)
        a_all = np.vstack([np.eye(n), data.g])
        self._s = np.vstack([a_all, -a_all])
        self._b = np.concatenate([data.xu, data.hi, -data.xl, -data.lo])
        self._b_hi, self._b_lo = self._b[n:na], self._b[na + n:]
        self._checker = Checker(self._s, self._b, data.f, self.x)
        self._setup(data)

    @abstractmethod
    def _setup(self, data: QpData) -> None: ...

    @abstractmethod
    def _solve(self) -> int:
        """Solve with the current ``data`` vectors into ``self.x``; return a status."""

    def warm(self) -> None:  # noqa: B027 (a no-op by design for the plain backends)
        """Touch what the next :meth:`solve` will, without changing the answer (the loop's
        busy-wait calls it); nothing by default."""

    def solve(self) -> int:
        """Solve the QP for the current ``f``, ``lo``, ``hi``; return the status (checked)."""
        t0 = _perf_ns()
        self._t0_ns = t0
        self.path = PATH_FULL
        self.reason = ""
        d = self.data
        assert d is not None
        np.copyto(self._b_hi, d.hi)
        np.negative(d.lo, self._b_lo)
        code = self._checker.data()  # in C, one pass over the vectors
        if code == 0:
            status = self._solve()
            code = self._checker.answer(self.answer_tol) if status == SOLVED else 0
            self.status = status if code == 0 else BAD_ANSWER
        else:
            self.status = BAD_DATA
        if code:
            self.reason = _CHECK_REASONS[code]
        self.solve_ns = _perf_ns() - t0
        return self.status

    def _spent(self) -> bool:
        """The running solve is past ``time_budget_ns``."""
        budget = self.time_budget_ns
        return budget is not None and _perf_ns() - self._t0_ns > budget


class PiqpSolver(QpSolver):
    """piqp's dense interior-point solver, set up once and updated every step."""

    name = "piqp"
    _STATUS: ClassVar[dict[int, int]] = {
        1: SOLVED, -1: MAX_ITER, -2: INFEASIBLE, -3: INFEASIBLE, -8: NUMERICS}

    def __init__(self, max_iter: int = 30, eps_abs: float = 1e-9, eps_rel: float = 1e-10) -> None:
        super().__init__()
        import piqp

        self._piqp = piqp
        self._piqp_s: Any = None
        self.max_iter = max_iter
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel

    def _setup(self, data: QpData) -> None:
        both_inf = np.flatnonzero(~np.isfinite(data.lo) & ~np.isfinite(data.hi))
        if both_inf.size:  # piqp would zero these rows of G for good (LIBRARY-NOTES)
            raise ValueError(f"QP setup: rows {both_inf.tolist()} have no finite bound; "
                             "fill the bounds before setup or remove the rows")
        s = self._piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.compute_timings = False
        s.settings.max_iter = self.max_iter
        s.settings.eps_abs = self.eps_abs
        s.settings.eps_rel = self.eps_rel
        # the default duality-gap tolerance (1e-8) stops ~1e-4 short of the optimum on this
        # ill-conditioned problem; the residual tolerances alone do not catch it
        s.settings.eps_duality_gap_abs = self.eps_abs * 1e-3
        s.settings.eps_duality_gap_rel = self.eps_rel * 1e-2
        g = data.g if data.m else None
        lo = data.lo if data.m else None
        hi = data.hi if data.m else None
        box = bool(np.isfinite(data.xl).any() or np.isfinite(data.xu).any())
        s.setup(np.triu(data.h), data.f, None, None, g, lo, hi,
                data.xl if box else None, data.xu if box else None)
        self._piqp_s = s

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        if d.m:
            self._piqp_s.update(c=d.f, h_l=d.lo, h_u=d.hi)
        else:
            self._piqp_s.update(c=d.f)
        code = int(self._piqp_s.solve())
        r = self._piqp_s.result
        self.iterations = int(r.info.iter)
        np.copyto(self.x, r.x)
        return self._STATUS.get(code, FAILED)


class DaqpSolver(QpSolver):
    """daqp's dual active-set solver (keeps its own active set between solves).

    Its exit flags (daqp's ``constants.h``: ``DAQP_EXIT_*``) map to statuses in ``_EXIT``,
    ``reason`` naming the flag. ``Model.update`` returns one too: when it refuses the new
    bounds (``EXIT_INFEASIBLE``, a zero row outside them) daqp keeps the previous problem,
    so no solve follows.
    """

    name = "daqp"
    _EXIT: ClassVar[dict[int, tuple[int, str]]] = {
        1: (SOLVED, ""), 2: (SOLVED, ""),  # EXIT_OPTIMAL, EXIT_SOFT_OPTIMAL (no soft rows)
        -1: (INFEASIBLE, "daqp: EXIT_INFEASIBLE (-1)"), -2: (NUMERICS, "daqp: EXIT_CYCLE (-2)"),
        -3: (NUMERICS, "daqp: EXIT_UNBOUNDED (-3)"), -4: (MAX_ITER, "daqp: EXIT_ITERLIMIT (-4)"),
        -5: (NUMERICS, "daqp: EXIT_NONCONVEX (-5)"),
        -6: (FAILED, "daqp: EXIT_OVERDETERMINED_INITIAL (-6)"),
        -7: (TIME_LIMIT, "daqp: EXIT_TIMELIMIT (-7)"), -8: (FAILED, "daqp: EXIT_UNSUPPORTED (-8)")}
    _UPDATE: ClassVar[dict[int, tuple[int, str]]] = {
        k: (st, "update refused, " + r) for k, (st, r) in _EXIT.items() if k < 0}
    _UNKNOWN = (FAILED, "daqp: unknown exit flag")

    def __init__(self, max_iter: int = 1000) -> None:
        super().__init__()
        import daqp

        self._daqp = daqp
        self._model: Any = None
        self.max_iter = max_iter

    def _setup(self, data: QpData) -> None:
        n = data.n
        # stacked [box; rows] bounds: the box is fixed at setup, the rows are copied per
        # solve into views made once (daqp takes +-inf as no bound)
        self._upper = np.concatenate([data.xu, data.hi])
        self._lower = np.concatenate([data.xl, data.lo])
        self._upper_rows, self._lower_rows = self._upper[n:], self._lower[n:]
        self._model = self._daqp.Model()
        self._model.settings = {"iter_limit": self.max_iter}
        a = data.g if data.m else np.zeros((0, n))
        code = self._model.setup(data.h, data.f, a, self._upper, self._lower)
        code = code[0] if isinstance(code, tuple) else code
        if code < 0:
            raise ValueError(f"daqp setup failed with exit flag {code}")

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        np.copyto(self._upper_rows, d.hi)
        np.copyto(self._lower_rows, d.lo)
        code = int(self._model.update(f=d.f, bupper=self._upper, blower=self._lower))
        if code < 0:
            self.iterations = 0
            status, self.reason = self._UPDATE.get(code, self._UNKNOWN)
            return status
        x, _fval, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        status, self.reason = self._EXIT.get(int(flag), self._UNKNOWN)
        if status == SOLVED:
            np.copyto(self.x, x)
        return status


#: A KKT inverse updated from a neighbour's whose measured residual is at most this is kept
#: without the Newton-Schulz refinement (a refined one is at the level of rounding).
_EXACT_RESID = 1e-13


class WarmStartSolver(QpSolver):
    """Exact warm start around any backend: previous active set, continuation, backend.

    Every constraint is one row of ``S x <= b`` (:meth:`QpSolver.setup`); an active set is a
    set of its rows, certified optimal when its KKT solution satisfies ``S x <= b +
    primal_tol``, every multiplier is ``>= -dual_tol`` and the KKT residual is at most
    ``kkt_rtol``. The paths (README, "The control law"): ``warm`` (the previous set
    certifies), ``continued`` (active-set changes from it, at most ``max_changes``),
    ``full`` (the backend's answer, its active set read off with ``active_tols`` and
    certified or continued from), ``inexact`` (the backend's answer, uncertified, if it
    passes the answer check). The walk and the factor cache are the compiled ``Walker``;
    only a set made from scratch is assembled here, from ``H^-1`` and the Gram matrix. The
    tests' numpy port (``tests/qp_reference.py``) agrees with it bit for bit except where a
    time budget is reached (each reads its own clock) or the compiled walk cannot get
    memory for a new set (its walk then fails to the backend).

    Past ``time_budget_ns`` the solve returns ``TIME_LIMIT`` without starting the backend (one
    already running is not interrupted); the sets met stay cached and the next step
    continues from the set the walk reached.

    Parameters
    ----------
    backend : the solver run when the continuation does not certify.
    primal_tol : allowed violation of ``S x <= b`` for acceptance (absolute; the problem's
        variables and bounds are volts).
    dual_tol : allowed negative multiplier.
    kkt_rtol : allowed relative KKT residual.
    active_tols : distances to a bound under which a backend solution's row is taken as
        active (relative to ``1 + |bound|``), tried in turn until the certificate accepts one.
    max_changes : cap on the continuation's active-set changes (``None``: ``2 n + 2``).
    cache_size : active sets whose factors are kept (at least 8; the oldest is evicted
        first, never the set a walk starts from or stands on, nor the empty set).
    """

    #: Who runs the walk (the run summary's ``qp_kernel``): always the compiled one.
    kernel_name = "c"

    def __init__(self, backend: QpSolver, primal_tol: float = 1e-8, dual_tol: float = 1e-9,
                 kkt_rtol: float = 1e-9, active_tols: tuple[float, ...] = (1e-6, 1e-4, 1e-3),
                 max_changes: int | None = None, cache_size: int = 1024) -> None:
        super().__init__()
        if cache_size < 8:
            raise ValueError(f"cache_size {cache_size}: at least 8 (the sets a walk stands on)")
        self.backend = backend
        self.name = f"warm+{backend.name}"
        self.primal_tol = primal_tol
        self.dual_tol = dual_tol
        self.kkt_rtol = kkt_rtol
        self.active_tols = active_tols
        self.max_changes = max_changes
        self.cache_size = cache_size
        self._walker: Any = None  # the compiled walk, made at setup

    def _setup(self, data: QpData) -> None:
        # the backend's answer is polished, and this solve's own check judges what is
        # returned: the backend's check only refuses an answer that is not finite
        self.backend.answer_tol = float(np.finfo(float).max)
        self.backend.setup(data)
        n, m = data.n, data.m
        na = n + m
        self._cap = 2 * n + 2 if self.max_changes is None else self.max_changes
        a_all = self._s[:na]  # the stack S x <= b: QpSolver.setup
        # factors, once: H^-1, S H^-1 and the Gram S H^-1 S' of the two-sided rows (the
        # one-sided stack's is the same up to the rows' signs), for a set made from scratch
        self._hinv = np.linalg.solve(data.h, np.eye(n))
        self._hinv = 0.5 * (self._hinv + self._hinv.T)
        self._sh = self._s @ self._hinv
        self._gram = a_all @ self._hinv @ a_all.T
        self._sign = np.concatenate([np.ones(na), -np.ones(na)])
        self._base = np.concatenate([np.arange(na), np.arange(na)])
        # the dependence test's pivot floor of each row, 1e-10 of its own H^-1 norm
        self._piv_min = 1e-10 * np.diag(self._gram)[self._base]
        kkt_all = np.zeros((n + 2 * na, n + 2 * na))  # [H, S'; S, 0]: each set's KKT is a slice
        kkt_all[:n, :n] = data.h
        kkt_all[:n, n:] = self._s.T
        kkt_all[n:, :n] = self._s
        self._kkt_all = kkt_all
        self._rows_out = np.zeros(n, dtype=np.intp)
        self._walker = Walker(self._s, self._b, kkt_all, data.f, self.x, self._piv_min,
                              self.cache_size, self._cap, self.primal_tol, self.dual_tol,
                              self.kkt_rtol, _EXACT_RESID)
        self._cached(np.zeros(0, dtype=np.intp))
        self._walker.set_empty()
        self._walker.bind(data.lo, data.hi, self.answer_tol)
        # a subclass with its own walk (the tests' numpy reference) solves the long way
        self._compiled = type(self)._walk is WarmStartSolver._walk
        self._step = self._walker.step

    @property
    def answer_tol(self) -> float:
        """The answer check's tolerance (QpSolver's); the walker holds a copy."""
        return self._answer_tol

    @answer_tol.setter
    def answer_tol(self, tol: float) -> None:
        self._answer_tol = tol
        if getattr(self, "_walker", None) is not None and self.data is not None:
            self._walker.bind(self.data.lo, self.data.hi, tol)

    def bind_program(self, prog: FloatArray, z: FloatArray, wm: FloatArray | None,
                     cand: FloatArray) -> bool:
        """Let :meth:`solve_state` fill the QP and write the moves (one compiled call):
        ``[f; lo; hi] = prog din`` with ``din = z[len(cand):]`` (its last entry 1, the rest
        :meth:`solve_state`'s arguments), and after a certified answer ``z[:len(cand)] =
        x[:len(cand)]``, ``cand = wm z[:wm.shape[1]]`` (``wm`` None: ``cand = x[:len(cand)]``).
        False (nothing bound) for a subclass with its own walk."""
        if not self._compiled or self.data is None:
            return False
        self._walker.bind_program(prog, self.data.vec, z, wm, cand)
        return True

    def solve(self) -> int:
        """:meth:`QpSolver.solve` in one compiled call (the bounds refreshed, the data
        checked, the walk, the answer checked); the backend only when the walk fails."""
        if not self._compiled:
            return super().solve()
        budget = self.time_budget_ns
        return self._books(self._step(-1 if budget is None else budget))

    def solve_state(self, *state: float) -> int:
        """:meth:`solve` after the bound program filled the QP from ``state`` (``din[:-1]``
        of :meth:`bind_program`); ``moved`` says whether the moves were written too."""
        budget = self.time_budget_ns
        return self._books(self._step(-1 if budget is None else budget, *state))

    def _books(self, r: int) -> int:
        """The compiled step's result ``walk | check << 2 | changes << 5 | ns << 16`` into
        ``status``, ``path``, ``iterations``, ``solve_ns``; the backend if the walk failed."""
        code = r & 31
        if code < 2:  # certified, the answer check passed
            self.iterations = (r >> 5) & 2047
            self.moved = True
            self.path = _WALK_PATH[code]
            self.reason = ""
            self.status = SOLVED
            self.solve_ns = r >> 16
            return SOLVED
        self.moved = False
        t0 = _perf_ns() - (r >> 16)  # the step's start (its clock is perf_counter_ns's)
        self._t0_ns = t0
        walk, check = code & 3, code >> 2
        if check not in (1, 4):  # refused data leaves the last solve's count, as before
            self.iterations = (r >> 5) & 2047
        self.reason = ""
        self.path = PATH_FULL
        if check == 0:
            status = self._after_walk(walk)
            check = self._checker.answer(self._answer_tol) if status == SOLVED else 0
            self.status = status if check == 0 else BAD_ANSWER
        elif check in (2, 3):  # a certified answer failed its check
            self.path = _WALK_PATH[walk]
            self.status = BAD_ANSWER
        else:
            self.status = BAD_DATA
        if check:
            self.reason = _CHECK_REASONS[check]
        self.solve_ns = _perf_ns() - t0
        return self.status

    def reset(self) -> None:
        """Forget the previous active set (the next solve starts from the empty set)."""
        if self._walker is not None:
            self._walker.reset()

    def warm(self) -> None:
        """The warm path's certificate on the previous step's data (its answer, if it
        certifies, is the previous answer again; ``path`` and the timings are untouched)."""
        if self._walker is not None:
            self._walker.warm()

    def active_rows(self) -> NDArray[np.intp]:
        """The rows of ``S`` in the active set the next solve starts from, sorted (a copy)."""
        k = self._walker.current_rows(self._rows_out)
        return self._rows_out[:k].copy()

    def start_from(self, rows: NDArray[np.intp]) -> bool:
        """Start the next solve from the active set ``rows`` (sorted rows of ``S``; its
        factors made from scratch when they are not cached): True, or False and the empty
        set when they fail the KKT check (a bank's take-over carries the active set)."""
        rows = np.ascontiguousarray(rows, dtype=np.intp)
        self._cached(rows)
        if self._walker.set_current(rows):
            return True
        self._walker.reset()
        return False

    def cached_sets(self) -> int:
        """Active sets in the factor cache now (those whose factors failed included)."""
        return int(self._walker.sets)

    # ------------------------------------------------------------- factors
    def _minv(self, rows: NDArray[np.intp]) -> FloatArray | None:
        """The range-space factor ``(S_W H^-1 S_W')^-1`` of ``rows`` from the two-sided Gram
        and the rows' signs, or None when it is singular or not finite."""
        base, sign = self._base[rows], self._sign[rows]
        gw = self._gram[np.ix_(base, base)] * np.outer(sign, sign)
        try:
            mi: FloatArray = (np.asarray(np.linalg.solve(gw, np.eye(rows.size)), dtype=float)
                              if rows.size else gw)
        except np.linalg.LinAlgError:
            return None
        return mi if math.isfinite(float(mi.sum())) else None

    def _assemble(self, rows: NDArray[np.intp], minv: FloatArray) -> FloatArray:
        """The KKT inverse ``[H, S_W'; S_W, 0]^-1`` of ``rows`` from ``minv`` (no inverse;
        its lower right block is ``-minv``; refined and checked when it is cached)."""
        assert self.data is not None
        n, k = self.data.n, rows.size
        shw = self._sh.take(rows, 0)  # S_W H^-1, (k, n)
        t = shw.T @ minv
        kinv = np.empty((n + k, n + k))
        np.subtract(self._hinv, t @ shw, out=kinv[:n, :n])
        kinv[:n, n:] = t
        kinv[n:, :n] = t.T
        np.negative(minv, out=kinv[n:, n:])
        return kinv

    def _cached(self, rows: NDArray[np.intp]) -> None:
        """Make sure the walk's cache holds ``rows`` (assembled here when it does not; the
        walker refines it and caches it as failed past ``kkt_rtol``)."""
        if not self._walker.has(rows):
            minv = self._minv(rows)
            self._walker.insert(rows, None if minv is None else self._assemble(rows, minv))

    # ---------------------------------------------------------------- walk
    def _deadline_ns(self) -> int:
        """The compiled walk's deadline (``perf_counter_ns``; -1: none)."""
        budget = self.time_budget_ns
        return -1 if budget is None else int(self._t0_ns + budget)

    def _walk(self) -> int:
        """Paths 1 and 2: the current set's certificate, else the continuation from it
        (``WALK_*``; ``x``, ``iterations`` and the current set follow)."""
        code = int(self._walker.solve(self._deadline_ns()))
        self.iterations = self._walker.iterations
        return code

    def _walk_from(self, rows: NDArray[np.intp]) -> int:
        """The continuation from the set ``rows`` (made from scratch when not cached):
        ``WALK_CONTINUED`` (``x`` and the current set are its certified answer),
        ``WALK_TIME`` (the walk stopped at the deadline) or ``WALK_FAILED``."""
        self._cached(rows)
        return int(self._walker.walk_from(rows, self._deadline_ns()))

    def _solve(self) -> int:
        return self._after_walk(self._walk())

    def _after_walk(self, code: int) -> int:
        """The solve after the walk's ``code``: its answer, or the backend's, polished."""
        if code in (WALK_WARM, WALK_CONTINUED):
            self.path = PATH_WARM if code == WALK_WARM else PATH_CONTINUED
            return SOLVED
        if code == WALK_TIME or self._spent():
            return TIME_LIMIT  # the sets met are cached: the next step's walk is faster
        status = self.backend.solve()
        self.iterations = self.backend.iterations
        if status != SOLVED:
            self.reason = self.backend.reason
            return status
        # Polish to the exact optimum: read the active set off the backend's answer, with
        # a tolerance ladder (an interior-point answer may sit ~1e-5 off a bound on an
        # ill-conditioned problem), and continue from it if it is not quite right; the
        # certificate decides, so a wrong guess only costs time.
        iters = self.iterations
        for tol in self.active_tols:
            code = self._walk_from(self._active_from(self.backend.x, tol))
            if code in (WALK_CONTINUED, WALK_TIME) or self._spent():
                self.iterations = iters
                return SOLVED if code == WALK_CONTINUED else TIME_LIMIT
        self.iterations = iters
        np.copyto(self.x, self.backend.x)
        self.path = PATH_INEXACT
        return SOLVED

    def _active_from(self, x: FloatArray, tol: float) -> NDArray[np.intp]:
        """Rows of ``S`` within ``tol`` of their bound at ``x``, kept linearly independent
        (greedy Gram-Schmidt; at most ``n`` rows), sorted."""
        finite = np.isfinite(self._b)
        b = np.where(finite, self._b, 0.0)
        slack = b - self._s @ x
        cand = np.flatnonzero(finite & (slack <= tol * (1.0 + np.abs(b))))
        n = x.shape[0]
        basis: list[FloatArray] = []
        rows: list[int] = []
        for j in cand:
            v = self._s[j].copy()
            for q in basis:
                v -= (v @ q) * q
            norm = float(np.linalg.norm(v))
            if norm > 1e-9 * float(np.linalg.norm(self._s[j])):
                basis.append(v / norm)
                rows.append(int(j))
                if len(rows) == n:
                    break
        return np.array(sorted(rows), dtype=np.intp)


def make_solver(name: str, warm_start: bool = True, max_iter: int = 30) -> QpSolver:
    """Build a backend by name (``"piqp"`` or ``"daqp"``), wrapped in the warm start.

    ``max_iter`` caps the backend's iterations (the deadline monitor measures time).
    """
    backend: QpSolver
    if name == "piqp":
        backend = PiqpSolver(max_iter=max_iter)
    elif name == "daqp":
        backend = DaqpSolver(max_iter=max(max_iter, 100))
    else:
        raise ValueError(f"QP solver {name!r}: expected one of {SOLVER_CHOICES}")
    return WarmStartSolver(backend) if warm_start else backend
