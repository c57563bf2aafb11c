"""The certified optimum of a recorded QP, in exact integer arithmetic (why and how:
BENCHMARKS.md, "How the reference solution is made exact").

The optimum of a strictly convex QP solves the KKT system ``[H A_W'; A_W 0] [x; lam] =
[-f; b_W]`` of its active set ``W``, and ``W`` is optimal iff that ``x`` satisfies every
inequality and every ``lam`` has its bound's sign (``>= 0`` upper, ``<= 0`` lower). Every
double is rational, so both are checked exactly with Python integers; floating point only
proposes candidate sets. Each set's KKT matrix is reduced once (fraction-free Bareiss:
``det K`` and ``adj K = det K * K^-1``, integer matrices) and cached.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.qp import QpData

FloatArray = NDArray[np.float64]
ObjArray = NDArray[np.object_]


def _scaled_ints(values: FloatArray, shift: int | None = None) -> tuple[ObjArray, int]:
    """Integers ``k`` and a shift ``s`` with ``values == k / 2**s`` exactly (finite values;
    ``s``: the smallest that makes them exact, or ``shift`` if given and large enough).

    Infinite entries become 0 (callers mask them).
    """
    flat = np.asarray(values, dtype=float).ravel()
    ratios = [float(v).as_integer_ratio() if np.isfinite(v) else (0, 1) for v in flat]
    if shift is None:
        shift = max(q.bit_length() - 1 for _, q in ratios)
    out = np.empty(flat.size, dtype=object)
    for i, (p, q) in enumerate(ratios):
        out[i] = p << (shift - (q.bit_length() - 1))
    return out.reshape(np.shape(values)), shift


def bareiss_adjugate(m: list[list[int]]) -> tuple[int, list[list[int]]]:
    """``(det, adj)`` of an integer matrix by fraction-free elimination (``adj = det * M^-1``).

    Raises
    ------
    ZeroDivisionError : the matrix is singular.
    """
    n = len(m)
    a = [list(row) + [1 if i == j else 0 for j in range(n)] for i, row in enumerate(m)]
    sign = 1
    prev = 1
    for k in range(n):
        piv = next((i for i in range(k, n) if a[i][k] != 0), None)
        if piv is None:
            raise ZeroDivisionError("singular KKT matrix")
        if piv != k:
            a[k], a[piv] = a[piv], a[k]
            sign = -sign
        akk = a[k][k]
        rk = a[k]
        for i in range(k + 1, n):
            ri = a[i]
            aik = ri[k]
            for j in range(k + 1, 2 * n):
                ri[j] = (akk * ri[j] - aik * rk[j]) // prev
            ri[k] = 0
        prev = akk
    det_u = a[n - 1][n - 1]  # = sign * det(M) (rows were swapped `sign` times)
    # back substitution, columns of det_u * M^-1 (integers: they are cofactors up to sign)
    adj = [[0] * n for _ in range(n)]
    for c in range(n):
        z = [0] * n
        for i in range(n - 1, -1, -1):
            s = det_u * a[i][n + c] - sum(a[i][j] * z[j] for j in range(i + 1, n))
            z[i] = s // a[i][i]
        for i in range(n):
            adj[i][c] = z[i]
    # det_u * M'^-1 with M' the row-swapped matrix equals det_u * M^-1 with the column
    # permutation already folded in by eliminating on [M | I] rows together.
    return det_u, adj


class ExactReference:
    """Certified optimum of QPs that share ``H``, ``G`` and the box of one :class:`QpData`.

    Parameters
    ----------
    data : the QP structure (``h``, ``g``, ``xl``, ``xu``; ``f``, ``lo``, ``hi`` are read
        per call from the arguments of :meth:`solve`).
    """

    def __init__(self, data: QpData) -> None:
        self.n, self.m = data.n, data.m
        self.h = np.triu(data.h) + np.triu(data.h, 1).T  # what piqp and OSQP read
        self.a_all = np.vstack([np.eye(self.n), data.g])
        self.xl, self.xu = data.xl.copy(), data.xu.copy()
        self._a_int, self._a_shift = _scaled_ints(self.a_all)
        kmat = np.block([[self.h, self.a_all.T]])
        _, self._k_shift = _scaled_ints(kmat)
        self._cache: dict[tuple[tuple[int, int], ...], tuple[int, ObjArray] | None] = {}
        self.unverified = 0

    # ----------------------------------------------------------------- pieces
    def _kkt(self, rows: tuple[tuple[int, int], ...]) -> tuple[int, ObjArray] | None:
        """``(det, adj)`` of the KKT matrix of active ``((row, side), ...)`` (None: singular)."""
        if rows in self._cache:
            return self._cache[rows]
        n = self.n
        idx = [r for r, _ in rows]
        k = len(idx)
        kkt = np.zeros((n + k, n + k))
        kkt[:n, :n] = self.h
        if k:
            aw = self.a_all[idx]
            kkt[:n, n:] = aw.T
            kkt[n:, :n] = aw
        try:
            det, adj = bareiss_adjugate(_scaled_ints(kkt, self._k_shift)[0].tolist())
            entry: tuple[int, ObjArray] | None = (det, np.array(adj, dtype=object))
        except ZeroDivisionError:
            entry = None
        if len(self._cache) > 4096:
            self._cache.clear()
        self._cache[rows] = entry
        return entry

    def _check(self, rows: tuple[tuple[int, int], ...], f: FloatArray, lo_all: FloatArray,
               hi_all: FloatArray) -> tuple[bool, FloatArray | None, int, int]:
        """Exact KKT solve and check of one active set.

        Returns
        -------
        ok, x (rounded to double; None if singular), worst violated row (-1 if none),
        worst wrong-sign active entry (-1 if none).
        """
        kk = self._kkt(rows)
        if kk is None:
            return False, None, -1, -1
        det, adj = kk
        n = self.n
        bw = [hi_all[r] if side > 0 else lo_all[r] for r, side in rows]
        rhs = np.concatenate([-f, np.array(bw, dtype=float)])
        r_int, r_shift = _scaled_ints(rhs)
        # K z = rhs  <=>  (2^s K) z = 2^s rhs = r_int * 2^(s - r_shift)
        z = adj.dot(r_int)
        e = self._k_shift - r_shift
        den = det
        if e >= 0:
            z = z * (1 << e)
        else:
            den = det << (-e)
        if den < 0:
            z, den = -z, -den
        x_num = z[:n]
        x = np.array([int(v) / den for v in x_num])
        # rows: a . x  vs bounds, exactly: (A_int x_num) / (2^sa den) <= b_int / 2^sb
        ax = self._a_int.dot(x_num)
        viol_worst, viol_row = 0.0, -1
        for bounds, upper in ((hi_all, True), (lo_all, False)):
            fin = np.isfinite(bounds)
            b_int, b_shift = _scaled_ints(np.where(fin, bounds, 0.0))
            lhs = ax * (1 << b_shift)
            rhs_b = b_int * ((1 << self._a_shift) * den)
            bad = (lhs > rhs_b) if upper else (lhs < rhs_b)
            bad = np.asarray(bad, dtype=bool) & fin
            if bad.any():
                axf = self.a_all @ x
                amount = np.where(bad, (axf - bounds) if upper else (bounds - axf), -np.inf)
                i = int(np.argmax(amount))
                if amount[i] > viol_worst or viol_row < 0:
                    viol_worst, viol_row = float(amount[i]), i
        # the active entry whose multiplier has the wrong sign by the most (the first of ties)
        wrong = [(abs(int(z[n + j])) / den, j) for j, (_r, side) in enumerate(rows)
                 if side * int(z[n + j]) < 0]
        sign_row = max(wrong, key=lambda w: w[0])[1] if wrong else -1
        return viol_row < 0 and sign_row < 0, x, viol_row, sign_row

    def _candidate(self, x: FloatArray, lo_all: FloatArray, hi_all: FloatArray,
                   tol: float) -> tuple[tuple[int, int], ...]:
        ax = self.a_all @ x
        up = np.isfinite(hi_all) & (hi_all - ax <= tol * (1.0 + np.abs(np.nan_to_num(hi_all))))
        dn = (np.isfinite(lo_all) & (ax - lo_all <= tol * (1.0 + np.abs(np.nan_to_num(lo_all))))
              & ~up)
        return self._independent([(int(i), 1 if up[i] else -1) for i in np.flatnonzero(up | dn)])

    def _independent(self, rows: Sequence[tuple[int, int]]) -> tuple[tuple[int, int], ...]:
        kept: list[tuple[int, int]] = []
        for r in rows:
            if len(kept) >= self.n:
                break
            cand = self.a_all[[i for i, _ in kept] + [r[0]]]
            if np.linalg.matrix_rank(cand, tol=1e-10 * max(1.0, float(np.abs(cand).max()))) \
                    == len(kept) + 1:
                kept.append(r)
        return tuple(sorted(kept))

    # ---------------------------------------------------------------- public
    def solve(self, f: FloatArray, lo: FloatArray, hi: FloatArray,
              hints: Sequence[FloatArray] = (),
              active_hint: Sequence[tuple[int, int]] | None = None) -> tuple[FloatArray, bool]:
        """The certified optimum for gradient ``f`` and row bounds ``lo``, ``hi``.

        Parameters
        ----------
        f, lo, hi : this QP's vectors.
        hints : approximate solutions (from any solvers) to read candidate active sets off.
        active_hint : an active set ``((row of [I; G], +1 upper / -1 lower), ...)``, tried
            first (daqp reports one).

        Returns
        -------
        (x, verified) : the optimum rounded to double, and whether it was certified (if no
        candidate could be certified, the first hint is returned with ``False``).
        """
        lo_all = np.concatenate([self.xl, lo])
        hi_all = np.concatenate([self.xu, hi])
        tried: set[tuple[tuple[int, int], ...]] = set()
        cands: list[tuple[tuple[int, int], ...]] = []
        if active_hint is not None:
            cands.append(self._independent(sorted(active_hint)))
        for x in hints:
            for tol in (1e-9, 1e-7, 1e-5, 1e-3):
                cands.append(self._candidate(x, lo_all, hi_all, tol))
        cands.append(())
        first: tuple[tuple[int, int], ...] | None = None
        for c in cands:
            if c in tried:
                continue
            tried.add(c)
            ok, xc, _, _ = self._check(c, f, lo_all, hi_all)
            if ok and xc is not None:
                return xc, True
            if first is None and xc is not None:
                first = c
        # exact add/drop steps from the first non-singular candidate
        w = list(first or ())
        for _ in range(4 * (self.n + 2)):
            rows = tuple(sorted(w))
            ok, xc, viol, wrong = self._check(rows, f, lo_all, hi_all)
            if ok and xc is not None:
                return xc, True
            if xc is None:
                break
            if wrong >= 0:
                w.remove(rows[wrong])
            elif viol >= 0:
                side = 1 if (self.a_all[viol] @ xc) > hi_all[viol] else -1
                w = [r for r in w if r[0] != viol] + [(viol, side)]
                w = list(self._independent(w)) if len(w) > self.n else w
        self.unverified += 1
        return (np.array(hints[0], dtype=float) if hints else np.zeros(self.n)), False


def max_violation(data: QpData, x: FloatArray, lo: FloatArray, hi: FloatArray) -> float:
    """Largest violation of the box and the row bounds by ``x`` (absolute, >= 0)."""
    gx = data.g @ x
    with np.errstate(invalid="ignore"):
        v = max(0.0, float(np.max(x - data.xu)), float(np.max(data.xl - x)))
        if data.m:
            v = max(v, float(np.max(gx - hi)), float(np.max(lo - gx)))
    return v


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench_exact``: certify the recorded sequence's optima."""
    import argparse
    import time

    from tools import bench_solvers, qp_sequence

    ap = argparse.ArgumentParser(
        prog="python -m tools.bench_exact",
        description="Record the QP sequence (tools.qp_sequence) and certify each QP's "
        "optimum exactly (integer KKT of the active set daqp proposes: every inequality and "
        "multiplier sign checked in rationals); print how many were certified, the time per "
        "QP, and how far the daemon's solver (maglev_rt) is from the certified optima.",
        epilog="example: python -m tools.bench_exact --record-s 1")
    ap.add_argument("--record-s", type=float, default=1.0,
                    help="simulated seconds of each of the 4 recording runs (default 1)")
    a = ap.parse_args(argv)
    if not a.record_s > 0:
        ap.error("--record-s must be > 0")
    data, log = qp_sequence.record_sequence(a.record_s)
    t0 = time.perf_counter()
    ref, unverified = bench_solvers.references(data, log)
    dt = time.perf_counter() - t0
    res = bench_solvers.replay(["maglev_rt"], data, log, 1)["maglev_rt"]
    assert res.xs is not None and res.status is not None
    err, viol, fails = bench_solvers.accuracy(data, log, res.xs, res.status, ref)
    print(f"{len(log)} QPs: {len(log) - unverified} certified ({unverified} not), "
          f"{1e3 * dt / len(log):.1f} ms per QP; maglev_rt: max error {err:.1e} V, max "
          f"violation {viol:.1e} V, {fails} failed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
