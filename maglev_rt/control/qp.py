"""Dense QP backends behind one small interface, and an exact active-set warm start.

The problem, fixed in structure at setup, with ``n`` variables and ``m`` general rows::

    minimise    1/2 x' H x + f' x
    subject to  lo <= G x <= hi          (m rows; one side may be +-inf)
                xl <= x  <= xu           (box; fixed at setup)

The controller writes ``f``, ``lo`` and ``hi`` of a :class:`QpData` in place every step
and calls :meth:`QpSolver.solve`, which returns a status int and leaves the answer in
the preallocated ``x``. A failed solve is a status value, never an exception.

Warm start (:class:`WarmStartSolver`)
-------------------------------------
piqp 0.7 has no warm-start API. Consecutive MPC steps usually share their active set, so
the wrapper first solves the equality-constrained KKT system of the previous optimal
active set ``W``::

    [H    A_W'] [x  ]   [-f ]
    [A_W  0   ] [lam] = [b_W]

and accepts ``x`` only if every inequality holds and every multiplier has the sign of
its bound (``lam >= 0`` on an upper bound, ``<= 0`` on a lower one): then it *is* the
optimum. Otherwise the backend runs; its active set is read off the solution, and the
answer is *polished* by the same KKT solve (so warm and full paths both return the
exact optimum to rounding). The KKT inverse of each active set met is computed once
and cached, so a steady-state step is two small matrix-vector products in place.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Solve statuses (ints so that a step allocates nothing).
SOLVED = 0
MAX_ITER = 1
INFEASIBLE = 2
NUMERICS = 3
FAILED = 4
STATUS_NAMES = {SOLVED: "solved", MAX_ITER: "max_iter", INFEASIBLE: "infeasible",
                NUMERICS: "numerics", FAILED: "failed"}

# Which path produced the answer.
PATH_WARM = 0
PATH_FULL = 1
PATH_FALLBACK = 2  # set by the deadline monitor, never by a solver
PATH_UNCONSTRAINED = 3
PATH_NAMES = {PATH_WARM: "warm", PATH_FULL: "full", PATH_FALLBACK: "fallback",
              PATH_UNCONSTRAINED: "unconstrained"}

#: Backend names accepted by :func:`make_solver`.
SOLVER_CHOICES = ("piqp", "daqp")


class QpData:
    """The QP's matrices (fixed) and per-step vectors (written in place by the caller).

    Parameters
    ----------
    h : (n, n) symmetric positive definite Hessian.
    g : (m, n) general constraint matrix (``m`` may be 0).
    xl, xu : (n,) box bounds (may be +-inf), fixed after setup.

    Attributes
    ----------
    f : (n,) gradient, written by the caller each step.
    lo, hi : (m,) row bounds, written by the caller each step.
    """

    def __init__(self, h: FloatArray, g: FloatArray, xl: FloatArray, xu: FloatArray) -> None:
        h = np.ascontiguousarray(h, dtype=float)
        g = np.ascontiguousarray(g, dtype=float)
        n = h.shape[0] if h.ndim == 2 else -1
        problems = []
        if h.ndim != 2 or h.shape != (n, n):
            problems.append(f"H must be square (n, n), got {h.shape}")
        elif not np.allclose(h, h.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(h).max()))):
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
        if np.any(self.xl > self.xu):
            raise ValueError("QP setup: box bounds xl > xu")
        self.f = np.zeros(n)
        self.lo = np.full(self.m, -np.inf)
        self.hi = np.full(self.m, np.inf)


class QpSolver(ABC):
    """One QP backend. Call :meth:`setup` once, then :meth:`solve` every step.

    Attributes (valid after each solve)
    -----------------------------------
    x : (n,) the answer (preallocated; overwritten in place).
    status : one of ``SOLVED``, ``MAX_ITER``, ``INFEASIBLE``, ``NUMERICS``, ``FAILED``.
    path : ``PATH_WARM`` or ``PATH_FULL``.
    iterations : backend iterations (0 on the warm path).
    solve_ns : wall time of the whole solve call, ns.
    """

    name = "qp"

    def __init__(self) -> None:
        self.data: QpData | None = None
        self.x = np.zeros(0)
        self.status = FAILED
        self.path = PATH_FULL
        self.iterations = 0
        self.solve_ns = 0

    def setup(self, data: QpData) -> None:
        """Validate and set up once (allocates; outside the real-time loop)."""
        self.data = data
        self.x = np.zeros(data.n)
        self._setup(data)

    @abstractmethod
    def _setup(self, data: QpData) -> None: ...

    @abstractmethod
    def _solve(self) -> int:
        """Solve with the current ``data`` vectors into ``self.x``; return a status."""

    def solve(self) -> int:
        """Solve the QP for the current ``f``, ``lo``, ``hi``; return the status."""
        t0 = time.perf_counter_ns()
        self.path = PATH_FULL
        self.status = self._solve()
        self.solve_ns = time.perf_counter_ns() - t0
        return self.status


class PiqpSolver(QpSolver):
    """piqp's dense interior-point solver, set up once and updated every step."""

    name = "piqp"
    _STATUS: ClassVar[dict[int, int]] = {
        1: SOLVED, -1: MAX_ITER, -2: INFEASIBLE, -3: INFEASIBLE, -8: NUMERICS}

    def __init__(self, max_iter: int = 30, eps_abs: float = 1e-9, eps_rel: float = 1e-10) -> None:
        super().__init__()
        import piqp

        self._piqp = piqp
        self._s: Any = None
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
        self._s = s

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        if d.m:
            self._s.update(c=d.f, h_l=d.lo, h_u=d.hi)
        else:
            self._s.update(c=d.f)
        code = int(self._s.solve())
        r = self._s.result
        self.iterations = int(r.info.iter)
        np.copyto(self.x, r.x)
        return self._STATUS.get(code, FAILED)


class DaqpSolver(QpSolver):
    """daqp's dual active-set solver (keeps its own active set between solves)."""

    name = "daqp"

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
        self._model.update(f=d.f, bupper=self._upper, blower=self._lower)
        x, _fval, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        if flag > 0:
            np.copyto(self.x, x)
            return SOLVED
        if flag == -2:  # DAQP_EXIT_INFEASIBLE
            return INFEASIBLE
        if flag == -4:  # DAQP_EXIT_ITERLIMIT
            return MAX_ITER
        return FAILED


class _ActiveSet:
    """Precomputed KKT inverse for one active set: rows of the one-sided stack ``S x <= b``.

    Attributes are preallocated, views included, so a solve with it allocates nothing.
    """

    __slots__ = ("idx", "kinv", "lam", "rhs", "rhs_b", "rhs_f", "sol", "x")

    def __init__(self, h: FloatArray, s_all: FloatArray, rows: NDArray[np.intp]) -> None:
        n = h.shape[0]
        k = rows.size
        kkt = np.zeros((n + k, n + k))
        kkt[:n, :n] = h
        kkt[:n, n:] = s_all[rows].T
        kkt[n:, :n] = s_all[rows]
        self.kinv = np.linalg.inv(kkt)
        self.idx = rows
        self.rhs = np.zeros(n + k)
        self.sol = np.zeros(n + k)
        self.rhs_f, self.rhs_b = self.rhs[:n], self.rhs[n:]
        self.x, self.lam = self.sol[:n], self.sol[n:]


class WarmStartSolver(QpSolver):
    """Exact warm start around any backend: previous active set first, backend if not optimal.

    Every constraint, box and rows alike, is written one-sided: ``S x <= b`` with
    ``S = [I; G; -I; -G]`` and ``b = [xu; hi; -xl; -lo]`` (infinite entries never bind). An
    active set is a set of rows of ``S``; its KKT solution is the optimum iff ``S x <= b``
    holds and every multiplier is ``>= 0``. A steady-state step is then about ten numpy
    calls on preallocated arrays.

    Parameters
    ----------
    backend : the solver run when the previous active set is not optimal.
    primal_tol : allowed violation of ``S x <= b`` for acceptance (absolute; the problem's
        variables and bounds are volts).
    dual_tol : allowed negative multiplier.
    active_tols : distances to a bound under which a backend solution's row is taken as
        active (relative to ``1 + |bound|``), tried in turn until the KKT check accepts one.
    cache_size : active sets whose KKT inverse is kept.
    """

    def __init__(self, backend: QpSolver, primal_tol: float = 1e-8, dual_tol: float = 1e-9,
                 active_tols: tuple[float, ...] = (1e-6, 1e-4, 1e-3),
                 cache_size: int = 256) -> None:
        super().__init__()
        self.backend = backend
        self.name = f"warm+{backend.name}"
        self.primal_tol = primal_tol
        self.dual_tol = dual_tol
        self.active_tols = active_tols
        self.cache_size = cache_size
        self._cache: dict[bytes, _ActiveSet | None] = {}
        self._current: _ActiveSet | None = None

    def _setup(self, data: QpData) -> None:
        self.backend.setup(data)
        n, m = data.n, data.m
        na = n + m
        self._na = na
        a_all = np.vstack([np.eye(n), data.g])
        self._s = np.vstack([a_all, -a_all])
        self._b = np.empty(2 * na)
        self._b[:n] = data.xu
        self._b[na:na + n] = -data.xl
        self._b_hi = self._b[n:na]  # views refreshed in place every solve
        self._b_lo = self._b[na + n:]
        self._sx = np.empty(2 * na)
        self._empty = self._entry(np.zeros(0, dtype=np.intp))
        self._current = self._empty

    def reset(self) -> None:
        """Forget the previous active set (the next solve starts from the empty set)."""
        if self.data is not None:
            self._current = self._empty

    def _entry(self, rows: NDArray[np.intp]) -> _ActiveSet | None:
        key = rows.tobytes()
        if key in self._cache:
            return self._cache[key]
        assert self.data is not None
        entry: _ActiveSet | None
        try:
            entry = _ActiveSet(self.data.h, self._s, rows)
            if not np.all(np.isfinite(entry.kinv)):
                entry = None
        except np.linalg.LinAlgError:
            entry = None
        if len(self._cache) >= self.cache_size:
            self._cache.clear()
        self._cache[key] = entry
        return entry

    def _try(self, entry: _ActiveSet) -> bool:
        """KKT-solve ``entry``'s active set; True (and ``x`` set) iff it is the optimum."""
        d = self.data
        assert d is not None
        np.negative(d.f, out=entry.rhs_f)
        np.take(self._b, entry.idx, out=entry.rhs_b, mode="clip")  # clip: no index buffer
        np.dot(entry.kinv, entry.rhs, out=entry.sol)
        sx = self._sx
        np.dot(self._s, entry.x, out=sx)
        np.subtract(sx, self._b, out=sx)
        # sx[argmax] rather than sx.max(): the reduction allocates ~1 kB of temporaries
        if not sx[sx.argmax()] <= self.primal_tol:  # also rejects NaN
            return False
        lam = entry.lam
        if entry.idx.size and not lam[lam.argmin()] >= -self.dual_tol:
            return False
        np.copyto(self.x, entry.x)
        return True

    def _active_from(self, x: FloatArray, tol: float) -> NDArray[np.intp]:
        """Rows of ``S`` within ``tol`` of their bound at ``x``, kept linearly independent
        (greedy Gram-Schmidt; at most ``n`` rows)."""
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
        return np.array(rows, dtype=np.intp)

    def _solve(self) -> int:
        d = self.data
        assert d is not None
        np.copyto(self._b_hi, d.hi)
        np.negative(d.lo, out=self._b_lo)
        entry = self._current
        if entry is not None and self._try(entry):
            self.path = PATH_WARM
            self.iterations = 0
            return SOLVED
        status = self.backend.solve()
        self.iterations = self.backend.iterations
        if status != SOLVED:
            return status
        # Polish to the exact optimum: read the active set off the backend's answer, with
        # a tolerance ladder (an interior-point answer may sit ~1e-5 off a bound on an
        # ill-conditioned problem); the exact KKT check decides, so a wrong guess only
        # costs time.
        for tol in self.active_tols:
            cand = self._entry(self._active_from(self.backend.x, tol))
            if cand is not None and self._try(cand):
                self._current = cand
                return SOLVED
        np.copyto(self.x, self.backend.x)
        self._current = None
        return SOLVED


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
