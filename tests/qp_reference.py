"""The QP warm start's walk in numpy: the tests' reference for the compiled ``Walker``.

:class:`ReferenceSolver` is :class:`~maglev_rt.control.qp.WarmStartSolver` with its walk
(the certificate, the continuation, the polish's walk and the factor cache) done here,
a port of ``maglev_rt/control/_qpkernel.c`` function for function (``_certify`` is
``w_certify``, ``_added`` is ``w_added``, ...): the same sets in the same cache slots, the
same evictions, and the same floating-point operations in the same order. Every sum runs
left to right from 0.0 over products rounded first (:func:`_dot`, :func:`_matmul`: a
Python loop over the summed index of elementwise numpy operations), as the C loops do
without fused multiply-adds; numpy's ``@`` would not (its BLAS kernels block, vectorise
and fuse, its sums are pairwise). So the two walks agree bit for bit: the same status,
path and change count at every solve, the same answer to the last bit, evictions
included (``tests/test_qp_kernel.py``), except where a time budget is reached (this walk
reads ``qp._perf_ns``, which a test may replace; the compiled one ``CLOCK_MONOTONIC``) or
the compiled walk cannot get memory for a new set.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control import qp
from maglev_rt.control.qp import _EXACT_RESID, QpData, WarmStartSolver
from maglev_rt.control.qp_kernel import WALK_CONTINUED, WALK_FAILED, WALK_TIME, WALK_WARM

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
_NONE = -1  # no slot


def _dot(a: FloatArray, x: FloatArray) -> FloatArray:
    """``a @ x`` (``(r, c) @ (c,)``) as ``matvec`` sums it: ``y = 0; y += a[:, j] x[j]``."""
    y = np.zeros(a.shape[0])
    for j in range(a.shape[1]):
        y += a[:, j] * x[j]
    return y


def _matmul(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a @ b`` (``(m, m)``) as ``matmul`` sums it, over ``l`` in order from 0.0."""
    c = np.zeros((a.shape[0], b.shape[1]))
    for col in range(a.shape[1]):
        c += np.outer(a[:, col], b[col])
    return c


def _rownorm(e: FloatArray) -> float:
    """``max_i sum_j |e_ij|``, each row summed left to right (NaN if any is NaN)."""
    s = np.zeros(e.shape[0])
    for j in range(e.shape[1]):
        s += np.abs(e[:, j])
    return float(s.max())


class _Slot:
    """One cached set (``slot_t``): its sorted rows, KKT inverse and last solution."""

    __slots__ = ("bad", "idx", "kinv", "sol")

    def __init__(self) -> None:
        self.idx = np.zeros(0, dtype=np.intp)
        self.bad = True
        self.kinv = np.zeros((0, 0))
        self.sol = np.zeros(0)


class ReferenceSolver(WarmStartSolver):
    """The warm start with the numpy walk (the parameters are :class:`WarmStartSolver`'s).

    Attributes
    ----------
    made : sets made since setup (the empty set included).
    """

    def _setup(self, data: QpData) -> None:
        super()._setup(data)  # the stack, its factors (and a compiled walker, not used)
        self._slots: list[_Slot] = []
        self._key: dict[bytes, int] = {}
        self._head = 0
        self._cur = self._empty = _NONE
        self.made = 0
        self._where = [0, -1]  # the last certificate's most violated row, smallest lam
        empty = np.zeros(0, dtype=np.intp)
        self._insert(empty)
        self._cur = self._empty = self._lookup(empty)

    # ---------------------------------------------- WarmStartSolver's walk interface
    def _walk(self) -> int:
        if self._certify(self._cur):
            self.iterations = 0
            return WALK_WARM
        return self._walk_slot(self._cur, True, self._deadline_ns())

    def _walk_from(self, rows: IntArray) -> int:
        self._insert(rows)
        return self._walk_slot(self._lookup(rows), False, self._deadline_ns())

    def reset(self) -> None:
        self._cur = self._empty

    def warm(self) -> None:
        self._certify(self._cur)

    def active_rows(self) -> IntArray:
        return self._slots[self._cur].idx.copy()

    def start_from(self, rows: IntArray) -> bool:
        rows = np.ascontiguousarray(rows, dtype=np.intp)
        self._insert(rows)
        i = self._lookup(rows)
        if self._slots[i].bad:
            self._cur = self._empty
            return False
        self._cur = i
        return True

    def cached_sets(self) -> int:
        return len(self._key)

    def factors(self, rows: IntArray) -> FloatArray | None:
        """The cached KKT inverse of ``rows`` (``None``: not cached, or failed)."""
        i = self._lookup(np.asarray(rows, dtype=np.intp))
        return None if i == _NONE or self._slots[i].bad else self._slots[i].kinv

    # ------------------------------------------------------------- the cache
    def _lookup(self, rows: IntArray) -> int:
        return self._key.get(rows.tobytes(), _NONE)

    def _insert(self, rows: IntArray) -> None:
        """``WarmStartSolver._cached`` into this cache (``walker_insert``: refined)."""
        if self._lookup(rows) == _NONE:
            minv = self._minv(rows)
            self._store(rows, None if minv is None else self._assemble(rows, minv), True,
                        _NONE)

    def _slot(self, pin: int) -> int:
        """``w_slot``: a fresh slot, else the oldest not pinned (evicted)."""
        if len(self._slots) < self.cache_size:
            self._slots.append(_Slot())
            return len(self._slots) - 1
        for _ in range(self.cache_size):
            i = self._head
            self._head = (self._head + 1) % self.cache_size
            if i not in (self._cur, self._empty, pin):
                del self._key[self._slots[i].idx.tobytes()]
                return i
        raise AssertionError("every slot pinned")

    def _store(self, rows: IntArray, kinv: FloatArray | None, refine: bool, pin: int) -> int:
        """``w_store``: cache ``rows`` with ``kinv`` checked (refined in place), or bad."""
        bad = kinv is None or not self._check(rows, kinv, refine) <= self.kkt_rtol
        i = self._slot(pin)
        e = self._slots[i]
        e.idx, e.bad = rows.copy(), bad
        e.kinv = np.zeros((0, 0)) if bad or kinv is None else kinv.copy()
        e.sol = np.zeros(self._n + rows.size)
        self._key[rows.tobytes()] = i
        self.made += 1
        return i

    # ------------------------------------------------------------ primitives
    @property
    def _n(self) -> int:
        assert self.data is not None
        return self.data.n

    def _kkt(self, rows: IntArray) -> FloatArray:
        sel = np.concatenate((np.arange(self._n), self._n + rows))
        return self._kkt_all[np.ix_(sel, sel)]

    def _check(self, rows: IntArray, kinv: FloatArray, refine: bool) -> float:
        """``core_check``: ``||K kinv - I||_inf``, ``kinv`` refined first when ``refine``
        or when the residual is above ``_EXACT_RESID``; NaN when ``kinv`` is not finite."""
        if not np.isfinite(kinv).all():
            return math.nan
        kkt = self._kkt(rows)
        err = _matmul(kkt, kinv)
        err.flat[::kkt.shape[0] + 1] -= 1.0
        if not refine:
            resid = _rownorm(err)
            refine = not resid <= _EXACT_RESID
        if refine:
            kinv -= _matmul(kinv, err)
            err = _matmul(kkt, kinv)
            err.flat[::kkt.shape[0] + 1] -= 1.0
            resid = _rownorm(err)
        return resid

    def _certify(self, i: int) -> bool:
        """``w_certify``: the set's KKT solution, ``S x - b``, the most violated row and
        the smallest multiplier; True (and ``x`` set) iff it is feasible with the signs."""
        e = self._slots[i]
        if e.bad:
            return False
        d = self.data
        assert d is not None
        n, k = self._n, e.idx.size
        e.sol = _dot(e.kinv, np.concatenate((-d.f, self._b[e.idx])))
        sx = _dot(self._s, e.sol[:n]) - self._b
        j = int(np.argmax(sx))  # the first NaN, else the first largest (argext)
        p = int(np.argmin(e.sol[n:])) if k else -1
        self._where = [j, p]
        ok = bool(sx[j] <= self.primal_tol and (k == 0 or e.sol[n + p] >= -self.dual_tol))
        if ok:
            np.copyto(self.x, e.sol[:n])
        return ok

    def _stationary(self, i: int) -> bool:
        """``w_stationary``: ``|H x + f + S_W' lam| <= kkt_rtol (1 + |H| |x| + |f| +
        |S_W'| |lam|)`` in every component."""
        e = self._slots[i]
        d = self.data
        assert d is not None
        hs = self._kkt(e.idx)[:self._n]
        acc, t = np.zeros(self._n), np.zeros(self._n)
        for j in range(hs.shape[1]):
            acc += hs[:, j] * e.sol[j]
            t += np.abs(hs[:, j]) * abs(e.sol[j])
        acc = np.abs(acc + d.f)
        t = (t + np.abs(d.f) + 1.0) * self.kkt_rtol
        return bool(np.all(acc - t <= 0.0))

    def _border(self, kinv: FloatArray, k: int, j: int,
                at: int) -> tuple[FloatArray, FloatArray | None]:
        """``core_border``: ``(u, kinv')`` with row ``j`` at position ``at``, or ``(u, None)``
        when ``j`` depends on the rows (``k >= n`` or the pivot at most ``piv_min[j]``)."""
        n, m = self._n, self._n + k
        sj = self._s[j]
        w = _dot(kinv[:, :n], sj)
        piv = float(_dot(sj[None, :], w[:n])[0])
        u = w[n:].copy()
        if k >= n or not piv > self._piv_min[j]:
            return u, None
        out = np.empty((m + 1, m + 1))
        wp = w / piv
        out[:m, :m] = kinv - np.outer(wp, w)
        out[:m, m] = out[m, :m] = wp
        out[m, m] = -1.0 / piv
        order = np.r_[0:n + at, m, n + at:m]
        return u, out[np.ix_(order, order)]

    def _downdate(self, kinv: FloatArray, k: int, p: int) -> FloatArray:
        """``core_downdate``: ``kinv`` without the row position ``p``."""
        q = self._n + p
        keep = np.r_[0:q, q + 1:self._n + k]
        c = kinv[keep, q] / kinv[q, q]
        return kinv[np.ix_(keep, keep)] - np.outer(c, kinv[q, keep])

    # ------------------------------------------------------------------ walk
    def _dropped(self, i: int, p: int) -> int:
        """``w_dropped``: ``W - {W[p]}``."""
        e = self._slots[i]
        rows = np.delete(e.idx, p)
        found = self._lookup(rows)
        if found != _NONE:
            return found
        return self._store(rows, self._downdate(e.kinv, e.idx.size, p), False, i)

    def _added(self, i: int, j: int) -> int:
        """``w_added``: ``W + {j}`` by bordering; if ``j`` depends on ``W``, the swap."""
        n = self._n
        while True:
            e = self._slots[i]
            k = e.idx.size
            at = int(e.idx.searchsorted(j))
            rows = np.insert(e.idx, at, j)
            found = self._lookup(rows)
            if found != _NONE:
                return found
            u, out = self._border(e.kinv, k, j, at)
            if out is not None:
                return self._store(rows, out, False, i)
            big = 0.0
            for v in u.tolist():
                if abs(v) > big or math.isnan(v):
                    big = abs(v)
            tol = 1e-12 * (big if big > 1.0 else 1.0)
            p, best = -1, 0.0
            for q, uq in enumerate(u.tolist()):
                if not uq > tol:
                    continue
                lam = float(e.sol[n + q])
                ratio = lam if math.isnan(lam) else max(lam, 0.0) / uq
                if p < 0 or ratio < best or (math.isnan(ratio) and not math.isnan(best)):
                    p, best = q, ratio
                if math.isnan(best):
                    break
            if p < 0:
                return _NONE
            rows2 = np.delete(e.idx, p)
            smaller = self._lookup(rows2)
            if smaller == _NONE:
                kinv_s = self._downdate(e.kinv, k, p)
                at = int(rows2.searchsorted(j))
                rows = np.insert(rows2, at, j)
                found = self._lookup(rows)
                if found != _NONE:
                    return found
                _, out = self._border(kinv_s, k - 1, j, at)
                if out is not None:
                    return self._store(rows, out, False, i)
                smaller = self._store(rows2, kinv_s, False, i)
            if self._slots[smaller].bad or self._slots[smaller].idx.size >= k:
                return _NONE
            i = smaller

    def _walk_slot(self, i: int, tried: bool, deadline_ns: int) -> int:
        """``w_walk``: active-set changes from slot ``i`` until the certificate holds."""
        self.iterations = 0
        while i != _NONE and not self._slots[i].bad:
            if not tried and self._certify(i):
                if not self._stationary(i):
                    return WALK_FAILED
                self._cur = i
                return WALK_CONTINUED
            tried = False
            if self.iterations >= self._cap:
                return WALK_FAILED
            if deadline_ns >= 0 and qp._perf_ns() > deadline_ns:
                self._cur = i  # the next step continues from here
                return WALK_TIME
            self.iterations += 1
            j, p = self._where
            e = self._slots[i]
            if p >= 0 and e.sol[self._n + p] < -self.dual_tol:
                i = self._dropped(i, p)
            else:
                i = self._added(i, j)
        return WALK_FAILED
