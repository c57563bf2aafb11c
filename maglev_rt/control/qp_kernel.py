"""The warm start's dense primitives, in C when it is built and in numpy otherwise.

:class:`~maglev_rt.control.qp.WarmStartSolver` spends its time in six operations on one
active set ``W`` of the one-sided stack ``S x <= b`` (``n`` variables, ``k = |W|`` rows,
KKT size ``m = n + k``): the certificate's KKT solve, the stationarity test, bordering and
downdating a KKT inverse, measuring (refining) a new one, and the new set's sorted rows.
:class:`NumpyKernel` does each with numpy calls (about 10 for the certificate, 20 for a new
set: each call costs a microsecond of dispatch, more with cold caches inside the loop).
:class:`CKernel` does each in one call of the extension module
``maglev_rt.control._qpkernel`` (``_qpkernel.c``, built by ``pip install`` when a C compiler
is there; the package works without it).

Both compute the same quantities; their answers differ by rounding only (numpy's products
go through BLAS, its sums are pairwise). ``kernel_choice("auto")`` picks C
when it is built, and numpy otherwise.

With C the warm start also runs its whole walk there: :func:`make_walker` builds the
extension's ``Walker``, which holds the factor cache and does the certificate, the
active-set changes and the new sets' factors of one solve in one call (the primitives
above, in the same order); :class:`CKernel` stays the primitives' own interface.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: The extension's ABI this module speaks (``_qpkernel.c``'s ``ABI``).
ABI = 2
#: ``controller.qp_kernel`` choices (:func:`kernel_choice`, ``WarmStartSolver(kernel=...)``).
KERNEL_CHOICES = ("auto", "c", "numpy")


def _load_c() -> tuple[ModuleType | None, str]:
    """The extension module and ``""``, or ``None`` and why it is not usable."""
    try:
        from maglev_rt.control import _qpkernel  # type: ignore[attr-defined]
    except ImportError as e:
        return None, (f"the compiled QP kernel is not built ({e}); install with a C "
                      "compiler (apt-get install gcc), then pip install -e . again")
    if getattr(_qpkernel, "ABI", None) != ABI:
        return None, (f"the compiled QP kernel is stale (ABI {getattr(_qpkernel, 'ABI', '?')}"
                      f", expected {ABI}); rebuild it with pip install -e .")
    return _qpkernel, ""


_C, C_MISSING = _load_c()
#: True when the compiled kernel is importable and current.
C_AVAILABLE = _C is not None


class SetFactors(Protocol):
    """One active set's preallocated arrays, as the kernels read them (``_ActiveSet``).

    ``idx`` (k,) its rows; ``kinv`` (m, m) its KKT inverse; ``hs`` (n, m) ``[H, S_W']`` and
    ``abs_hs`` its absolute values; ``rhs``, ``sol`` (m,) the KKT system's right side and
    solution, with the views ``rhs_f``, ``rhs_b`` (``rhs[:n]``, ``rhs[n:]``) and ``x``,
    ``lam`` (``sol[:n]``, ``sol[n:]``).
    """

    idx: IntArray
    kinv: FloatArray
    hs: FloatArray
    abs_hs: FloatArray
    rhs: FloatArray
    sol: FloatArray
    rhs_f: FloatArray
    rhs_b: FloatArray
    x: FloatArray
    lam: FloatArray


class Kernel(Protocol):
    """What the warm start asks of a kernel (see :class:`NumpyKernel` for the meanings)."""

    name: str
    where: IntArray

    def certify(self, e: SetFactors, f: FloatArray, x: FloatArray, primal_tol: float,
                dual_tol: float) -> bool: ...

    def stationary(self, e: SetFactors, f: FloatArray, kkt_rtol: float) -> bool: ...

    def border(self, kinv: FloatArray, k: int, j: int, at: int,
               piv_min: float) -> tuple[FloatArray, FloatArray | None]: ...

    def downdate(self, kinv: FloatArray, k: int, p: int) -> FloatArray: ...

    def with_row(self, idx: IntArray, j: int) -> tuple[IntArray, int]: ...

    def check(self, rows: IntArray, kinv: FloatArray, refine: bool,
              exact_resid: float) -> tuple[float, FloatArray, FloatArray]: ...


class _Stack:
    """What both kernels hold: the stack, its bounds, the KKT matrix of every row, and the
    last certificate's results.

    Parameters
    ----------
    s : (2 na, n) the one-sided stack ``S``.
    b : (2 na,) its bounds, refreshed in place by the solver every solve (held, not copied).
    kkt_all : (n + 2 na, n + 2 na) ``[H, S'; S, 0]``: each set's KKT matrix is a slice.

    Attributes
    ----------
    sx : (2 na,) ``S x - b`` of the last :meth:`certify`.
    where : (2,) intp, after :meth:`certify`: the most violated row (argmax of ``sx``) and
        the position of the smallest multiplier (-1 for the empty set).
    """

    def __init__(self, s: FloatArray, b: FloatArray, kkt_all: FloatArray) -> None:
        self.s, self.b, self.kkt_all = s, b, kkt_all
        self.n = s.shape[1]
        self.sx = np.empty(s.shape[0])
        self.where = np.zeros(2, dtype=np.intp)


class NumpyKernel(_Stack):
    """The primitives with numpy calls (the reference; no compiler needed; the parameters
    and attributes are :class:`_Stack`'s)."""

    name = "numpy"

    def __init__(self, s: FloatArray, b: FloatArray, kkt_all: FloatArray) -> None:
        super().__init__(s, b, kkt_all)
        n = self.n
        self._first_n = np.arange(n)
        self._eye = np.eye(2 * n + 1)  # an active set has at most n rows (n + 1 bordering)
        self._resid = np.empty(n)
        self._tmp = np.empty(n)
        self._tmp2 = np.empty(n)
        # index tables made once (np.delete / np.ix_ per change cost 5-20 us each):
        # _kkeep[k][p] the KKT indices without n + p, _kborder[k][p] puts the bordered
        # KKT index n + k at n + p
        keep = [[np.delete(np.arange(k), p) for p in range(k)] for k in range(n + 2)]
        self._kborder = [[np.concatenate((np.arange(n + p), [n + k],
                                          np.arange(n + p, n + k))).astype(np.intp)
                          for p in range(k + 1)] for k in range(n + 1)]
        self._kkeep = [[np.concatenate((np.arange(n), n + keep[k][p])).astype(np.intp)
                        for p in range(k)] for k in range(n + 2)]

    def certify(self, e: SetFactors, f: FloatArray, x: FloatArray, primal_tol: float,
                dual_tol: float) -> bool:
        """Solve the KKT system of ``e``, ``sol = kinv [-f; b_W]``, and certify it:
        ``S x <= b + primal_tol`` and every multiplier ``>= -dual_tol``; True (and ``x``,
        ``(n,)``, set) iff it holds (NaN fails)."""
        np.negative(f, out=e.rhs_f)
        self.b.take(e.idx, out=e.rhs_b, mode="clip")  # clip: no index buffer
        np.dot(e.kinv, e.rhs, out=e.sol)
        sx = self.sx
        np.dot(self.s, e.x, out=sx)
        np.subtract(sx, self.b, out=sx)
        # sx[argmax] rather than sx.max(): the reduction allocates ~1 kB of temporaries
        j = self.where[0] = sx.argmax()
        lam = e.lam
        p = self.where[1] = lam.argmin() if e.idx.size else -1
        if not sx[j] <= primal_tol:  # also rejects NaN
            return False
        if p >= 0 and not lam[p] >= -dual_tol:
            return False
        np.copyto(x, e.x)
        return True

    def stationary(self, e: SetFactors, f: FloatArray, kkt_rtol: float) -> bool:
        """``|H x + f + S_W' lam| <= kkt_rtol (1 + |H| |x| + |f| + |S_W'| |lam|)`` for every
        component of the solution of the last :meth:`certify` of ``e`` (``e.rhs`` is
        overwritten: the next certificate rebuilds it)."""
        r, t = self._resid, self._tmp
        np.dot(e.hs, e.sol, out=r)
        np.add(r, f, out=r)
        np.abs(r, out=r)
        np.abs(e.sol, out=e.rhs)
        np.dot(e.abs_hs, e.rhs, out=t)
        np.abs(f, out=self._tmp2)
        np.add(t, self._tmp2, out=t)
        t += 1.0
        t *= kkt_rtol
        np.subtract(r, t, out=r)
        return bool(r[r.argmax()] <= 0.0)

    def border(self, kinv: FloatArray, k: int, j: int, at: int,
               piv_min: float) -> tuple[FloatArray, FloatArray | None]:
        """Border ``kinv`` (``(m, m)``, ``k`` rows) with row ``j`` going to position ``at``:
        ``(r, kinv')``, or ``(r, None)`` when ``j`` depends on the rows (``k >= n`` or the
        pivot ``s_j' w[:n]`` is at most ``piv_min``); ``r = w[n:]``, ``w = kinv [s_j; 0]``
        (valid until the next border of a set of ``k`` rows: it may be a buffer).
        The new inverse is ``[kinv - w w'/piv, w/piv; w'/piv, -1/piv]``, reordered."""
        n = self.n
        s_j = self.s[j]
        w = kinv[:, :n] @ s_j
        piv = float(s_j @ w[:n])
        if k >= n or not piv > piv_min:
            return w[n:], None
        m = n + k
        out = np.empty((m + 1, m + 1))
        wp = w / piv
        np.subtract(kinv, np.outer(wp, w), out=out[:m, :m])
        out[:m, m] = out[m, :m] = wp
        out[m, m] = -1.0 / piv
        order = self._kborder[k][at]
        return w[n:], out.take(order, 0).take(order, 1)

    def with_row(self, idx: IntArray, j: int) -> tuple[IntArray, int]:
        """``idx`` (sorted, ``(k,)``) with ``j`` inserted, and the position it went to."""
        at = int(idx.searchsorted(j))
        return np.concatenate((idx[:at], (j,), idx[at:])).astype(np.intp, copy=False), at

    def downdate(self, kinv: FloatArray, k: int, p: int) -> FloatArray:
        """``kinv`` (``k`` rows) without row position ``p``: ``A - b c' / d`` of its blocks."""
        q = self.n + p
        keep = self._kkeep[k][p]
        col = kinv[keep, q]
        return kinv.take(keep, 0).take(keep, 1) - np.outer(col / kinv[q, q], kinv[q, keep])

    def check(self, rows: IntArray, kinv: FloatArray, refine: bool,
              exact_resid: float) -> tuple[float, FloatArray, FloatArray]:
        """Measure ``resid = ||K kinv - I||_inf`` of the KKT matrix ``K`` of ``rows``; refine
        ``kinv`` in place by one Newton-Schulz step first when ``refine`` or when the
        residual is above ``exact_resid``. Returns ``(resid, hs, |hs|)``, ``hs = K[:n]``
        (``(n, m)``); ``resid`` is NaN when ``kinv`` is not finite."""
        n, k = self.n, rows.size
        if not np.isfinite(kinv.sum()):  # NaN or inf anywhere shows in the sum
            hs = np.zeros((n, n + k))
            return float("nan"), hs, hs
        sel = np.concatenate((self._first_n, rows + n))
        kkt = self.kkt_all.take(sel, 0).take(sel, 1)
        eye = self._eye[:n + k, :n + k]
        err = kkt @ kinv
        err -= eye
        resid = float("nan")
        if not refine:
            resid = float(np.abs(err).sum(axis=1).max())
            refine = not resid <= exact_resid
        if refine:
            kinv -= kinv @ err
            np.dot(kkt, kinv, out=err)
            err -= eye
            resid = float(np.abs(err).sum(axis=1).max())
        hs = kkt[:n].copy()
        return resid, hs, np.abs(hs)


class CKernel(_Stack):
    """The primitives of :class:`NumpyKernel`, each one call of the compiled ``_qpkernel``
    (the parameters and attributes are :class:`_Stack`'s)."""

    name = "c"

    def __init__(self, s: FloatArray, b: FloatArray, kkt_all: FloatArray) -> None:
        if _C is None:
            raise RuntimeError(C_MISSING or "the compiled QP kernel is not built")
        super().__init__(s, b, kkt_all)
        self._c = _C
        n = self.n
        self._work = np.empty(3 * (2 * n + 1) ** 2)
        self._u = [np.empty(k) for k in range(n + 2)]
        self._rows = list(s)  # each row of S as a view made once
        self._w = [np.empty(n + k) for k in range(n + 2)]

    def certify(self, e: SetFactors, f: FloatArray, x: FloatArray, primal_tol: float,
                dual_tol: float) -> bool:
        return bool(self._c.certify(e.kinv, e.idx, f, self.b, self.s, e.rhs, e.sol, self.sx,
                                    x, self.where, primal_tol, dual_tol))

    def stationary(self, e: SetFactors, f: FloatArray, kkt_rtol: float) -> bool:
        return bool(self._c.stationary(e.hs, e.abs_hs, e.sol, f, kkt_rtol))

    def border(self, kinv: FloatArray, k: int, j: int, at: int,
               piv_min: float) -> tuple[FloatArray, FloatArray | None]:
        m = self.n + k
        out = np.empty((m + 1, m + 1))
        u = self._u[k]
        if self._c.border(kinv, self._rows[j], at, piv_min, out, u, self._w[k]):
            return u, out
        return u, None

    def with_row(self, idx: IntArray, j: int) -> tuple[IntArray, int]:
        out = np.empty(idx.size + 1, dtype=np.intp)
        return out, self._c.with_row(idx, j, out)

    def downdate(self, kinv: FloatArray, k: int, p: int) -> FloatArray:
        m = self.n + k
        out = np.empty((m - 1, m - 1))
        self._c.downdate(kinv, self.n, p, out)
        return out

    def check(self, rows: IntArray, kinv: FloatArray, refine: bool,
              exact_resid: float) -> tuple[float, FloatArray, FloatArray]:
        m = kinv.shape[0]
        hs = np.empty((self.n, m))
        abs_hs = np.empty((self.n, m))
        resid = self._c.check(self.kkt_all, rows, kinv, refine, exact_resid, hs, abs_hs,
                              self._work)
        return float(resid), hs, abs_hs


#: ``Walker.solve`` / ``walk_from`` results: the current set certified, the walk certified
#: a set, the walk failed (cap, a bad or dependent set, no certificate), the deadline passed.
WALK_WARM, WALK_CONTINUED, WALK_FAILED, WALK_TIME = 0, 1, 2, 3


def make_walker(s: FloatArray, b: FloatArray, kkt_all: FloatArray, f: FloatArray,
                x: FloatArray, piv_min: FloatArray, cache_size: int, max_changes: int,
                tols: tuple[float, float, float, float]) -> Any:
    """The compiled walk over the stack (``_qpkernel.Walker``), or a ``RuntimeError`` saying
    why it is not built.

    Parameters
    ----------
    s, b, kkt_all : the stack (``(2 na, n)``), its bounds (``(2 na,)``, refreshed in place
        by the caller) and ``[H, S'; S, 0]`` (``(n + 2 na, n + 2 na)``).
    f, x : ``(n,)`` the QP's gradient (written by the caller) and the answer (written by
        the walk on a certificate). All five are held, not copied, for the walker's life.
    piv_min : ``(2 na,)`` each row's pivot floor for the dependence test.
    cache_size : sets kept (at least 8; the oldest evicted first).
    max_changes : active-set changes per walk.
    tols : ``(primal_tol, dual_tol, kkt_rtol, exact_resid)``.

    The caller inserts the empty set (``insert(rows, H^-1)``) and calls ``set_empty()``
    before the first ``solve``.
    """
    if _C is None:
        raise RuntimeError(C_MISSING or "the compiled QP kernel is not built")
    return _C.Walker(s, b, kkt_all, f, x, np.ascontiguousarray(piv_min, dtype=float),
                     cache_size, max_changes, *tols)


def kernel_choice(choice: str) -> str:
    """The kernel ``choice`` picks: ``"c"`` (``"auto"`` when it is built, or ``"c"``; a
    ``RuntimeError`` saying why when ``"c"`` is not built) or ``"numpy"``; a ``ValueError``
    for an unknown choice."""
    if choice not in KERNEL_CHOICES:
        raise ValueError(f"QP kernel {choice!r}: expected one of {KERNEL_CHOICES}")
    if choice == "c" and _C is None:
        raise RuntimeError(C_MISSING or "the compiled QP kernel is not built")
    return "c" if choice == "c" or (choice == "auto" and C_AVAILABLE) else "numpy"
