/* The QP warm start's walk in C: the type Walker (maglev_rt.control.qp_kernel builds it
 * for qp.WarmStartSolver and documents its arguments), the whole walk of one solve and its
 * factor cache, on six dense primitives (core_*: the certificate's KKT solve, bordering and
 * downdating a KKT inverse, measuring and refining a new one, a set's sorted rows).
 *
 * tests/qp_reference.py ports this file to numpy operation for operation (its docstring
 * says how, and when the two may differ): every sum runs left to right from 0.0 over
 * products rounded first, no fused multiply-add (whence the FP_CONTRACT below; GCC in ISO
 * C mode, setup.py's -std=c11, does not contract either).
 *
 * Arrays are float64 (intp for indices), C-contiguous, every shape checked (ValueError);
 * matrices are row-major, ``m`` is the KKT size ``n + k``; sizes are bounded (MAX_DIM) so
 * that no product of them overflows. ABI is bumped whenever a signature or a meaning
 * changes: a stale build is refused.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF /* a*b + c rounded twice, as in the reference */
#endif

#define ABI 4
#define MAX_DIM ((Py_ssize_t)1 << 20) /* rows, variables: products stay far below 2^63 */

/* The buffer's struct format without a native byte-order prefix (little-endian here). */
static const char *fmt_of(const Py_buffer *v) {
    const char *fmt = v->format ? v->format : "B";
    return fmt + (*fmt == '@' || *fmt == '=' || *fmt == '<');
}

/* A C-contiguous buffer of ``want`` items (-1: any) of format 'd' (or an intp format) into
   *v: its data, which the caller releases with *v; NULL (an exception set, nothing held). */
static void *take(Py_buffer *v, PyObject *o, int writable, int intp, Py_ssize_t want,
                  const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) < 0) return NULL;
    const char *fmt = fmt_of(v);
    int ok = fmt[0] != '\0' && fmt[1] == '\0' &&
             (intp ? (v->itemsize == (Py_ssize_t)sizeof(Py_ssize_t) &&
                      (*fmt == 'l' || *fmt == 'q' || *fmt == 'n'))
                   : (v->itemsize == (Py_ssize_t)sizeof(double) && *fmt == 'd'));
    Py_ssize_t len = 0;
    if (!ok)
        PyErr_Format(PyExc_ValueError, "%s: expected %s, got format %s", name,
                     intp ? "intp" : "float64", fmt);
    else if ((len = v->len / v->itemsize) > MAX_DIM * MAX_DIM)
        PyErr_Format(PyExc_ValueError, "%s: %zd items is too many", name, len);
    else if (want >= 0 && len != want)
        PyErr_Format(PyExc_ValueError, "%s: expected %zd items, got %zd", name, want, len);
    else
        return v->buf;
    PyBuffer_Release(v);
    return NULL;
}

static int nargs(Py_ssize_t got, Py_ssize_t want, const char *fn) {
    if (got == want) return 0;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", fn, want, got);
    return -1;
}

/* y = A x, A (rows, cols) with row stride ``lda``. */
static void matvec(const double *a, Py_ssize_t lda, Py_ssize_t rows, Py_ssize_t cols,
                   const double *x, double *y) {
    for (Py_ssize_t i = 0; i < rows; i++) {
        const double *ai = a + i * lda;
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < cols; j++) acc += ai[j] * x[j];
        y[i] = acc;
    }
}

/* C = A B, all (m, m). */
static void matmul(const double *restrict a, const double *restrict bm, double *restrict c,
                   Py_ssize_t m) {
    for (Py_ssize_t i = 0; i < m; i++) {
        double *ci = c + i * m;
        for (Py_ssize_t j = 0; j < m; j++) ci[j] = 0.0;
        for (Py_ssize_t l = 0; l < m; l++) {
            double ail = a[i * m + l];
            const double *bl = bm + l * m;
            for (Py_ssize_t j = 0; j < m; j++) ci[j] += ail * bl[j];
        }
    }
}

/* max_i sum_j |E_ij| for E (m, m); NaN if any entry is NaN. */
static double rownorm(const double *e, Py_ssize_t m) {
    double worst = 0.0;
    for (Py_ssize_t i = 0; i < m; i++) {
        double s = 0.0;
        for (Py_ssize_t j = 0; j < m; j++) s += fabs(e[i * m + j]);
        if (isnan(s)) return NAN;
        if (s > worst) worst = s;
    }
    return worst;
}

/* numpy's argmax / argmin: the first NaN if there is one, else the first extreme. */
static Py_ssize_t argext(const double *v, Py_ssize_t len, int want_max) {
    Py_ssize_t best = 0;
    for (Py_ssize_t i = 0; i < len; i++) {
        if (isnan(v[i])) return i;
        if (want_max ? v[i] > v[best] : v[i] < v[best]) best = i;
    }
    return best;
}

/* sx = S x - b for the stack S = [A; -A] (2 na rows, n columns): one product per row of A,
   its negation for the row of -A (negating a sum is exact, so this is the full product's
   value; a zero product sum may come out as -0.0 instead of 0.0, which compares equal). */
static void stack_resid(const double *s, Py_ssize_t na, Py_ssize_t n, const double *x,
                        const double *bb, double *sx) {
    for (Py_ssize_t r = 0; r < na; r++) {
        const double *ar = s + r * n;
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < n; j++) acc += ar[j] * x[j];
        sx[r] = acc - bb[r];
        sx[na + r] = -acc - bb[na + r];
    }
}

/* The certificate of one active set (k rows ``idx``, KKT inverse ``kinv`` (m, m)):
   sol = kinv [-f; b_W], sx = S x - b (S = [A; -A], 2 na rows), where = (argmax sx, argmin
   lam or -1); true iff S x <= b + primal_tol and lam >= -dual_tol (NaN fails). */
static int core_certify(Py_ssize_t n, Py_ssize_t k, const double *kinv, const Py_ssize_t *idx,
                        const double *f, const double *bb, const double *s, Py_ssize_t na,
                        double *rhs, double *sol, double *sx, Py_ssize_t *where,
                        double primal_tol, double dual_tol) {
    Py_ssize_t m = n + k, nb = 2 * na;
    for (Py_ssize_t i = 0; i < n; i++) rhs[i] = -f[i];
    for (Py_ssize_t i = 0; i < k; i++) rhs[n + i] = bb[idx[i]];
    matvec(kinv, m, m, m, rhs, sol);
    stack_resid(s, na, n, sol, bb, sx);
    Py_ssize_t jmax = argext(sx, nb, 1);
    Py_ssize_t p = k ? argext(sol + n, k, 0) : -1;
    where[0] = jmax;
    where[1] = p;
    return sx[jmax] <= primal_tol && (k == 0 || sol[n + p] >= -dual_tol);
}

/* Border kinv (m = n + k) with the row s_j going to position at: w = kinv [s_j; 0],
   u = w[n:]; true (and out (m+1, m+1) written) unless s_j depends on the rows. */
static int core_border(const double *kinv, Py_ssize_t n, Py_ssize_t k, const double *sj,
                       Py_ssize_t at, double piv_min, double *out, double *u, double *w) {
    Py_ssize_t m = n + k, m1 = m + 1;
    matvec(kinv, m, m, n, sj, w);
    double piv = 0.0;
    for (Py_ssize_t c = 0; c < n; c++) piv += sj[c] * w[c];
    for (Py_ssize_t i = 0; i < k; i++) u[i] = w[n + i];
    if (k >= n || !(piv > piv_min)) return 0;
    /* [kinv - w w'/piv, w/piv; w'/piv, -1/piv] with the new index moved to q = n + at:
       old index i goes to i + (i >= q) */
    Py_ssize_t q = n + at;
    for (Py_ssize_t i = 0; i < m; i++) {
        double wp = w[i] / piv;
        double *oi = out + (i + (i >= q)) * m1;
        const double *ki = kinv + i * m;
        for (Py_ssize_t j = 0; j < m; j++) oi[j + (j >= q)] = ki[j] - wp * w[j];
        oi[q] = wp;
    }
    double *oq = out + q * m1;
    for (Py_ssize_t j = 0; j < m; j++) oq[j + (j >= q)] = w[j] / piv;
    oq[q] = -1.0 / piv;
    return 1;
}

/* kinv (m, m) without the row position p (KKT index n + p), into out (m-1, m-1). */
static void core_downdate(const double *kinv, Py_ssize_t m, Py_ssize_t n, Py_ssize_t p,
                          double *out) {
    Py_ssize_t q = n + p;
    double d = kinv[q * m + q];
    for (Py_ssize_t i = 0, oi = 0; i < m; i++) {
        if (i == q) continue;
        double c = kinv[i * m + q] / d;
        double *orow = out + oi * (m - 1);
        for (Py_ssize_t j = 0, oj = 0; j < m; j++) {
            if (j == q) continue;
            orow[oj++] = kinv[i * m + j] - c * kinv[q * m + j];
        }
        oi++;
    }
}

/* The KKT matrix of the rows (k of them) from kkt_all (tot, tot) into kkt (m, m). */
static void kkt_of(const double *kall, Py_ssize_t tot, const Py_ssize_t *rows, Py_ssize_t n,
                   Py_ssize_t k, double *kkt) {
    Py_ssize_t m = n + k;
    for (Py_ssize_t i = 0; i < m; i++) {
        Py_ssize_t si = i < n ? i : n + rows[i - n];
        for (Py_ssize_t j = 0; j < m; j++) {
            Py_ssize_t sj = j < n ? j : n + rows[j - n];
            kkt[i * m + j] = kall[si * tot + sj];
        }
    }
}

/* ||K kinv - I||_inf of the rows' KKT matrix K, kinv refined in place by one Newton-Schulz
   step first when refine (or when the residual is above exact); NaN if kinv is not
   finite. work: 3 m^2 doubles, its first m^2 left holding K. */
static double core_check(const double *kall, Py_ssize_t tot, const Py_ssize_t *rows,
                         Py_ssize_t n, Py_ssize_t k, double *kinv, int refine, double exact,
                         double *work) {
    Py_ssize_t m = n + k;
    double *kkt = work, *err = work + m * m, *tmp = work + 2 * m * m;
    kkt_of(kall, tot, rows, n, k, kkt);
    for (Py_ssize_t i = 0; i < m * m; i++)
        if (!isfinite(kinv[i])) return NAN;
    double resid = 0.0;
    matmul(kkt, kinv, err, m);
    for (Py_ssize_t i = 0; i < m; i++) err[i * m + i] -= 1.0;
    if (!refine) {
        resid = rownorm(err, m);
        refine = !(resid <= exact);
    }
    if (refine) { /* one Newton-Schulz step: kinv -= kinv E */
        matmul(kinv, err, tmp, m);
        for (Py_ssize_t i = 0; i < m * m; i++) kinv[i] -= tmp[i];
        matmul(kkt, kinv, err, m);
        for (Py_ssize_t i = 0; i < m; i++) err[i * m + i] -= 1.0;
        resid = rownorm(err, m);
    }
    return resid;
}

/* Insert j into the sorted rows idx (k) into out (k + 1); the position it went to. */
static Py_ssize_t core_with_row(const Py_ssize_t *idx, Py_ssize_t k, Py_ssize_t j,
                                Py_ssize_t *out) {
    Py_ssize_t at = 0;
    while (at < k && idx[at] < j) at++; /* numpy's searchsorted, side "left" */
    memcpy(out, idx, (size_t)at * sizeof(Py_ssize_t));
    out[at] = j;
    memcpy(out + at + 1, idx + at, (size_t)(k - at) * sizeof(Py_ssize_t));
    return at;
}

/* The QP's data check (qp_kernel.Checker.data's codes): 1 when f has a NaN or an infinity,
   4 when b has a NaN or -inf (its +inf are absent bounds), else 0. */
static int check_data(const double *f, Py_ssize_t n, const double *b, Py_ssize_t nb) {
    int code = 0;
    for (Py_ssize_t i = 0; i < n; i++) code |= !isfinite(f[i]);
    for (Py_ssize_t i = 0; i < nb && !code; i++)
        code = isnan(b[i]) || b[i] == -INFINITY ? 4 : 0;
    return code;
}

/* The answer check over the stack S = [A; -A] (Checker.answer's codes): 2 when x is not
   finite, 3 when a row of S x - b exceeds tol (b = +inf: never; NaN: always), else 0. */
static int check_answer_stack(const double *s, Py_ssize_t na, Py_ssize_t n, const double *x,
                              const double *b, double tol, double *sx) {
    for (Py_ssize_t j = 0; j < n; j++)
        if (!isfinite(x[j])) return 2;
    stack_resid(s, na, n, x, b, sx);
    for (Py_ssize_t r = 0; r < 2 * na; r++)
        if (!(sx[r] <= tol)) return 3;
    return 0;
}

/* ------------------------------------------------------------------------------------
 * Walker: the warm start's whole walk in C.
 *
 * It holds the stack S, its bounds b (refreshed in place by the solver), kkt_all, the
 * solver's f and x (all held for the walker's life), and a cache of active sets: each
 * set's sorted rows, its KKT inverse, the solution of its last certificate, and whether
 * its measured KKT residual passed (a set that failed is cached as bad). Sets are found
 * by their rows (a hash of them); at most ``cache_size`` are kept, the oldest evicted
 * first, never the current set, the empty set, or a set the walk is standing on. Each
 * slot's memory is taken once, the first time it is filled (sized for KKT matrices up to
 * 2n + 1, one more than the largest set's: n rows, 2n), and reused after an eviction: a
 * walk over sets already met allocates nothing.
 * ------------------------------------------------------------------------------------ */

enum { W_WARM = 0, W_CONTINUED = 1, W_FAILED = 2, W_TIME = 3 };
#define NO_SLOT ((Py_ssize_t)-1)

typedef struct {
    Py_ssize_t k;    /* rows; -1: the slot is free */
    int bad;         /* its KKT residual failed: no factors */
    Py_ssize_t next; /* the next slot in its hash bucket */
    Py_ssize_t *idx; /* (n): the sorted rows */
    double *kinv;    /* (m, m), m = n + k, row-major */
    double *sol;     /* (m): the last certificate's [x; lam] */
    void *mem;
} slot_t;

typedef struct {
    PyObject_HEAD
    Py_ssize_t n, nb, tot, mmax, size, cap, used, head, nbuckets, cur, empty;
    Py_ssize_t iterations;
    double primal_tol, dual_tol, kkt_rtol, exact;
    Py_buffer held[5];
    int nheld;
    double *s, *b, *kall, *f, *x;
    /* bind(): the rows' bounds lo, hi (m each) that step() copies into b; its answer check */
    Py_buffer bounds[2];
    int nbounds;
    double *lo, *hi, answer_tol;
    Py_ssize_t m;
    /* bind_program(): vec = [f; lo; hi] = prog din, din = z[nmove:], the moves
       cand = wm z[:wcols] after z[:nmove] = x[:nmove] (wm NULL: cand = x[:nmove]) */
    Py_buffer program[5];
    int nprogram;
    double *prog, *vec, *z, *wm, *cand;
    Py_ssize_t nd, nmove, wcols;
    double *piv_min, *rhs, *sx, *w, *u, *scratch, *scratch2, *work;
    Py_ssize_t *rows, *rows2, *buckets;
    Py_ssize_t where[2];
    slot_t *slots;
} Walker;

static uint64_t rows_hash(const Py_ssize_t *rows, Py_ssize_t k) {
    uint64_t h = 1469598103934665603ULL ^ (uint64_t)k;
    for (Py_ssize_t i = 0; i < k; i++) {
        h ^= (uint64_t)rows[i];
        h *= 1099511628211ULL;
    }
    return h ^ (h >> 29);
}

static Py_ssize_t w_lookup(Walker *w, const Py_ssize_t *rows, Py_ssize_t k) {
    Py_ssize_t i = w->buckets[rows_hash(rows, k) & (uint64_t)(w->nbuckets - 1)];
    for (; i != NO_SLOT; i = w->slots[i].next) {
        slot_t *e = &w->slots[i];
        if (e->k == k && memcmp(e->idx, rows, (size_t)k * sizeof(Py_ssize_t)) == 0) return i;
    }
    return NO_SLOT;
}

static void w_unlink(Walker *w, Py_ssize_t i) {
    slot_t *e = &w->slots[i];
    Py_ssize_t *at = &w->buckets[rows_hash(e->idx, e->k) & (uint64_t)(w->nbuckets - 1)];
    while (*at != i) at = &w->slots[*at].next;
    *at = e->next;
    e->k = -1;
}

/* A slot to fill: a fresh one while there are, else the oldest not pinned (evicted).
   NO_SLOT when none can be had (memory, or every slot pinned). */
static Py_ssize_t w_slot(Walker *w, Py_ssize_t pin1, Py_ssize_t pin2) {
    Py_ssize_t i;
    if (w->used < w->size) {
        i = w->used;
        slot_t *e = &w->slots[i];
        size_t n = (size_t)w->n, mm = (size_t)w->mmax;
        e->mem = PyMem_RawMalloc(n * sizeof(Py_ssize_t) + (mm * mm + mm) * sizeof(double));
        if (e->mem == NULL) return NO_SLOT;
        e->kinv = (double *)e->mem;
        e->sol = e->kinv + mm * mm;
        e->idx = (Py_ssize_t *)(e->sol + mm);
        w->used++;
        return i;
    }
    for (Py_ssize_t tries = 0; tries < w->size; tries++) {
        i = w->head;
        w->head = (w->head + 1) % w->size;
        if (i != w->cur && i != w->empty && i != pin1 && i != pin2) {
            w_unlink(w, i);
            return i;
        }
    }
    return NO_SLOT;
}

/* Cache the rows with the KKT inverse kinv (or as bad when kinv is NULL or its measured
   residual fails), checked (refined when refine) on the way in; the slot, or NO_SLOT. */
static Py_ssize_t w_store(Walker *w, const Py_ssize_t *rows, Py_ssize_t k, double *kinv,
                          int refine, Py_ssize_t pin1, Py_ssize_t pin2) {
    Py_ssize_t m = w->n + k;
    int bad = kinv == NULL;
    if (!bad) {
        double r = core_check(w->kall, w->tot, rows, w->n, k, kinv, refine, w->exact, w->work);
        bad = !(r <= w->kkt_rtol); /* also NaN */
    }
    Py_ssize_t i = w_slot(w, pin1, pin2);
    if (i == NO_SLOT) return NO_SLOT;
    slot_t *e = &w->slots[i];
    e->k = k;
    e->bad = bad;
    memcpy(e->idx, rows, (size_t)k * sizeof(Py_ssize_t));
    if (!bad) memcpy(e->kinv, kinv, (size_t)(m * m) * sizeof(double));
    memset(e->sol, 0, (size_t)m * sizeof(double));
    Py_ssize_t *head = &w->buckets[rows_hash(rows, k) & (uint64_t)(w->nbuckets - 1)];
    e->next = *head;
    *head = i;
    return i;
}

/* The set's certificate on the current f, b (sol kept in the slot, x written iff true). */
static int w_certify(Walker *w, Py_ssize_t i) {
    slot_t *e = &w->slots[i];
    if (e->bad) return 0; /* only the empty set can be current and bad (an ill-posed H) */
    int ok = core_certify(w->n, e->k, e->kinv, e->idx, w->f, w->b, w->s, w->nb / 2, w->rhs,
                          e->sol, w->sx, w->where, w->primal_tol, w->dual_tol);
    if (ok) memcpy(w->x, e->sol, (size_t)w->n * sizeof(double));
    return ok;
}

/* Componentwise stationarity of the set's last certificate:
   |H x + f + S_W' lam| <= kkt_rtol (1 + |H| |x| + |f| + |S_W'| |lam|), every component. */
static int w_stationary(Walker *w, Py_ssize_t i) {
    slot_t *e = &w->slots[i];
    Py_ssize_t n = w->n, m = n + e->k;
    for (Py_ssize_t r = 0; r < n; r++) {
        const double *kr = w->kall + r * w->tot;
        double acc = 0.0, t = 0.0;
        for (Py_ssize_t j = 0; j < m; j++) {
            double hs = kr[j < n ? j : n + e->idx[j - n]];
            acc += hs * e->sol[j];
            t += fabs(hs) * fabs(e->sol[j]);
        }
        acc = fabs(acc + w->f[r]);
        t = (t + fabs(w->f[r]) + 1.0) * w->kkt_rtol;
        if (!(acc - t <= 0.0)) return 0;
    }
    return 1;
}

/* W - {W[p]}, by a downdate of the KKT inverse of W. */
static Py_ssize_t w_dropped(Walker *w, Py_ssize_t i, Py_ssize_t p) {
    slot_t *e = &w->slots[i];
    Py_ssize_t k = e->k;
    for (Py_ssize_t q = 0, o = 0; q < k; q++)
        if (q != p) w->rows[o++] = e->idx[q];
    Py_ssize_t found = w_lookup(w, w->rows, k - 1);
    if (found != NO_SLOT) return found;
    core_downdate(e->kinv, w->n + k, w->n, p, w->scratch);
    return w_store(w, w->rows, k - 1, w->scratch, 0, i, NO_SLOT);
}

/* W + {j}: border; if j depends on W, the dual step's swap (qp.WarmStartSolver's path 2). */
static Py_ssize_t w_added(Walker *w, Py_ssize_t i, Py_ssize_t j) {
    Py_ssize_t n = w->n;
    for (;;) {
        slot_t *e = &w->slots[i];
        Py_ssize_t k = e->k;
        Py_ssize_t at = core_with_row(e->idx, k, j, w->rows);
        Py_ssize_t found = w_lookup(w, w->rows, k + 1);
        if (found != NO_SLOT) return found;
        if (core_border(e->kinv, n, k, w->s + j * n, at, w->piv_min[j], w->scratch, w->u, w->w))
            return w_store(w, w->rows, k + 1, w->scratch, 0, i, NO_SLOT);
        double big = 0.0;
        for (Py_ssize_t q = 0; q < k; q++)
            if (fabs(w->u[q]) > big || isnan(fabs(w->u[q]))) big = fabs(w->u[q]);
        double tol = 1e-12 * (big > 1.0 ? big : 1.0); /* max(1, nan) is 1, as in Python */
        Py_ssize_t p = -1;
        double best = 0.0;
        for (Py_ssize_t q = 0; q < k; q++) {
            if (!(w->u[q] > tol)) continue;
            double lam = e->sol[n + q];
            double ratio = (lam > 0.0 ? lam : 0.0) / w->u[q];
            if (isnan(lam)) ratio = lam; /* np.maximum propagates NaN; argmin takes it */
            if (p < 0 || ratio < best || (isnan(ratio) && !isnan(best))) {
                p = q;
                best = ratio;
            }
            if (isnan(best)) break;
        }
        if (p < 0) return NO_SLOT;
        for (Py_ssize_t q = 0, o = 0; q < k; q++)
            if (q != p) w->rows2[o++] = e->idx[q];
        Py_ssize_t smaller = w_lookup(w, w->rows2, k - 1);
        if (smaller == NO_SLOT) {
            core_downdate(e->kinv, n + k, n, p, w->scratch2);
            at = core_with_row(w->rows2, k - 1, j, w->rows);
            found = w_lookup(w, w->rows, k);
            if (found != NO_SLOT) return found;
            if (core_border(w->scratch2, n, k - 1, w->s + j * n, at, w->piv_min[j], w->scratch,
                            w->u, w->w))
                return w_store(w, w->rows, k, w->scratch, 0, i, NO_SLOT);
            smaller = w_store(w, w->rows2, k - 1, w->scratch2, 0, i, NO_SLOT);
        }
        if (smaller == NO_SLOT || w->slots[smaller].bad || w->slots[smaller].k >= k)
            return NO_SLOT;
        i = smaller;
    }
}

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t); /* time.perf_counter_ns's clock on Linux */
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* The continuation: active-set changes from slot i until the certificate holds. */
static int w_walk(Walker *w, Py_ssize_t i, int tried, int64_t deadline) {
    w->iterations = 0;
    while (i != NO_SLOT && !w->slots[i].bad) {
        if (!tried && w_certify(w, i)) {
            if (!w_stationary(w, i)) return W_FAILED;
            w->cur = i;
            return W_CONTINUED;
        }
        tried = 0;
        if (w->iterations >= w->cap) return W_FAILED;
        if (deadline >= 0 && now_ns() > deadline) {
            w->cur = i; /* the next step continues from here */
            return W_TIME;
        }
        w->iterations++;
        Py_ssize_t p = w->where[1];
        slot_t *e = &w->slots[i];
        if (p >= 0 && e->sol[w->n + p] < -w->dual_tol)
            i = w_dropped(w, i, p);
        else
            i = w_added(w, i, w->where[0]);
    }
    return W_FAILED;
}

/* The deadline argument into *out; -1 (an exception set) when it is no int (a budget may
   be a float: ``budget``, its whole ns). */
static int deadline_arg_of(PyObject *o, int64_t *out, int budget) {
    if (budget && PyFloat_Check(o)) {
        double d = PyFloat_AS_DOUBLE(o);
        if (!(d > -9.2e18 && d < 9.2e18)) {
            PyErr_SetString(PyExc_ValueError, "step: budget_ns out of range");
            return -1;
        }
        *out = (int64_t)d;
        return 0;
    }
    long long v = PyLong_AsLongLong(o);
    *out = (int64_t)v;
    return v == -1 && PyErr_Occurred() ? -1 : 0;
}

static int deadline_arg(PyObject *o, int64_t *out) { return deadline_arg_of(o, out, 0); }

/* rows: a sorted intp array of distinct rows of the stack, at most n; its data in out. */
static Py_ssize_t rows_arg(Walker *w, PyObject *o, Py_ssize_t *out) {
    Py_buffer v;
    Py_ssize_t *r = take(&v, o, 0, 1, -1, "rows");
    if (!r) return -1;
    Py_ssize_t k = v.len / v.itemsize;
    if (k > w->n) {
        PyErr_Format(PyExc_ValueError, "rows: %zd rows for %zd variables", k, w->n);
        k = -1;
    }
    for (Py_ssize_t q = 0; k >= 0 && q < k; q++) {
        const char *why = r[q] < 0 || r[q] >= w->nb ? "a row outside the stack"
                          : q && r[q] == r[q - 1]     ? "a row repeated"
                          : q && r[q] < r[q - 1]      ? "not sorted"
                                                      : NULL;
        if (why) {
            PyErr_Format(PyExc_ValueError, "rows: %s (at %zd)", why, q);
            k = -1;
        }
    }
    if (k > 0) memcpy(out, r, (size_t)k * sizeof(Py_ssize_t));
    PyBuffer_Release(&v);
    return k;
}

static int ready(Walker *w) {
    if (w->cur != NO_SLOT) return 1;
    PyErr_SetString(PyExc_ValueError, "Walker: insert the empty set and call set_empty first");
    return 0;
}

static PyObject *walker_solve(Walker *w, PyObject *const *a, Py_ssize_t na) {
    int64_t deadline;
    if (!ready(w) || nargs(na, 1, "solve") < 0 || deadline_arg(a[0], &deadline) < 0)
        return NULL;
    if (w_certify(w, w->cur)) {
        w->iterations = 0;
        return PyLong_FromLong(W_WARM);
    }
    return PyLong_FromLong(w_walk(w, w->cur, 1, deadline));
}

/* step(budget_ns[, state...]): the whole solve in one call (qp.WarmStartSolver.solve and,
   with the state, mpc.MpcController.step): with a bound program, din[:nd - 1] = the state
   and vec = [f; lo; hi] = prog din; then b's row bounds from lo and hi, the data check, the
   current set's certificate or the walk from it (deadline: budget_ns after the call's start;
   -1: none), on a certificate the answer check and (given the state) the moves. Returns
   walk | check << 2 | iterations << 5 | ns spent << 16 (walk: W_*; check: the data or
   answer check's code, 0 passed; iterations below 2048, clipped). */
static PyObject *walker_step(Walker *w, PyObject *const *a, Py_ssize_t na) {
    int64_t t0 = now_ns(), budget;
    if (!ready(w)) return NULL;
    if (w->lo == NULL) {
        PyErr_SetString(PyExc_ValueError, "step: bind the row bounds first");
        return NULL;
    }
    if (na < 1) {
        nargs(na, 1, "step");
        return NULL;
    }
    if (deadline_arg_of(a[0], &budget, 1) < 0) return NULL;
    Py_ssize_t n = w->n, half = w->nb / 2, m = w->m;
    if (na > 1) {
        if (w->prog == NULL || na != w->nd) {
            PyErr_Format(PyExc_ValueError, "step: %zd state values for a program of %zd "
                         "(bind_program first)", na - 1, w->prog ? w->nd - 1 : 0);
            return NULL;
        }
        double *din = w->z + w->nmove;
        for (Py_ssize_t i = 1; i < na; i++) {
            double v = PyFloat_AsDouble(a[i]);
            if (v == -1.0 && PyErr_Occurred()) return NULL;
            din[i - 1] = v;
        }
        matvec(w->prog, w->nd, n + 2 * m, w->nd, din, w->vec);
    }
    double *b = w->b;
    for (Py_ssize_t i = 0; i < m; i++) {
        b[n + i] = w->hi[i];
        b[half + n + i] = -w->lo[i];
    }
    int check = check_data(w->f, n, b, w->nb), walk = W_FAILED;
    w->iterations = 0;
    if (!check) {
        int64_t deadline = budget < 0 ? -1 : budget > INT64_MAX - t0 ? -1 : t0 + budget;
        walk = w_certify(w, w->cur) ? W_WARM : w_walk(w, w->cur, 1, deadline);
        if (walk == W_WARM || walk == W_CONTINUED) {
            check = check_answer_stack(w->s, half, n, w->x, b, w->answer_tol, w->sx);
            if (!check && na > 1) { /* the moves only for a step from the state */
                memcpy(w->z, w->x, (size_t)w->nmove * sizeof(double));
                if (w->wm != NULL)
                    matvec(w->wm, w->wcols, w->nmove, w->wcols, w->z, w->cand);
                else
                    memcpy(w->cand, w->x, (size_t)w->nmove * sizeof(double));
            }
        }
    }
    long long iters = w->iterations < 2047 ? (long long)w->iterations : 2047;
    long long spent = (long long)(now_ns() - t0);
    return PyLong_FromLongLong((long long)walk | (long long)check << 2 | iters << 5 |
                               spent << 16);
}

/* bind(lo, hi, answer_tol): the row bounds (m each, read by every step) and the answer
   check's tolerance; replaces an earlier binding. */
static PyObject *walker_bind(Walker *w, PyObject *const *a, Py_ssize_t na) {
    if (nargs(na, 3, "bind") < 0) return NULL;
    double tol = PyFloat_AsDouble(a[2]);
    if (tol == -1.0 && PyErr_Occurred()) return NULL;
    Py_buffer v[2];
    double *lo = take(&v[0], a[0], 0, 0, w->m, "lo");
    if (!lo) return NULL;
    double *hi = take(&v[1], a[1], 0, 0, w->m, "hi");
    if (!hi) {
        PyBuffer_Release(&v[0]);
        return NULL;
    }
    for (int i = 0; i < w->nbounds; i++) PyBuffer_Release(&w->bounds[i]);
    w->bounds[0] = v[0];
    w->bounds[1] = v[1];
    w->nbounds = 2;
    w->lo = lo;
    w->hi = hi;
    w->answer_tol = tol;
    Py_RETURN_NONE;
}

/* bind_program(prog, vec, z, wm or None, cand): the controller's affine program (the
   attributes' comment in the struct); vec's three parts must be the walker's f and the
   bound lo and hi themselves (the same memory). z[-1] is the caller's constant 1. */
static PyObject *walker_bind_program(Walker *w, PyObject *const *a, Py_ssize_t na) {
    if (nargs(na, 5, "bind_program") < 0) return NULL;
    if (w->lo == NULL) {
        PyErr_SetString(PyExc_ValueError, "bind_program: bind the row bounds first");
        return NULL;
    }
    Py_buffer v[5];
    int got = 0;
    double *vec = NULL, *z = NULL, *cand = NULL, *prog = NULL, *wm = NULL;
    Py_ssize_t nvec = w->n + 2 * w->m, nz, nmove, nd, wcols = 0;
    if (!(vec = take(&v[got], a[1], 1, 0, nvec, "vec"))) goto fail;
    got++;
    if (!(z = take(&v[got], a[2], 1, 0, -1, "z"))) goto fail;
    nz = v[got++].len / (Py_ssize_t)sizeof(double);
    if (!(cand = take(&v[got], a[4], 1, 0, -1, "cand"))) goto fail;
    nmove = v[got++].len / (Py_ssize_t)sizeof(double);
    nd = nz - nmove;
    if (vec != w->f || (w->m && (vec + w->n != w->lo || vec + w->n + w->m != w->hi)) ||
        nmove < 1 ||
        nmove > w->n || nd < 1) {
        PyErr_SetString(PyExc_ValueError, "bind_program: vec must be [f; lo; hi] (the "
                        "walker's f, the bound lo and hi), 1 <= len(cand) <= n < len(z)");
        goto fail;
    }
    if (!(prog = take(&v[got++], a[0], 0, 0, nvec * nd, "prog"))) goto fail;
    if (a[3] != Py_None) {
        if (!(wm = take(&v[got], a[3], 0, 0, -1, "wm"))) goto fail;
        wcols = v[got++].len / (Py_ssize_t)sizeof(double) / nmove;
        if (wcols * nmove * (Py_ssize_t)sizeof(double) != v[got - 1].len || wcols < nmove ||
            wcols > nz) {
            PyErr_SetString(PyExc_ValueError, "bind_program: wm must be (len(cand), c), "
                            "len(cand) <= c <= len(z)");
            goto fail;
        }
    }
    for (int i = 0; i < w->nprogram; i++) PyBuffer_Release(&w->program[i]);
    for (int i = 0; i < got; i++) w->program[i] = v[i];
    w->nprogram = got;
    w->prog = prog;
    w->vec = vec;
    w->z = z;
    w->wm = wm;
    w->cand = cand;
    w->nd = nd;
    w->nmove = nmove;
    w->wcols = wcols;
    Py_RETURN_NONE;
fail:
    while (got > 0) PyBuffer_Release(&v[--got]);
    return NULL;
}

static PyObject *walker_walk_from(Walker *w, PyObject *const *a, Py_ssize_t na) {
    int64_t deadline;
    if (!ready(w) || nargs(na, 2, "walk_from") < 0 || deadline_arg(a[1], &deadline) < 0)
        return NULL;
    Py_ssize_t k = rows_arg(w, a[0], w->rows2);
    if (k < 0) return NULL;
    Py_ssize_t i = w_lookup(w, w->rows2, k);
    if (i == NO_SLOT) {
        PyErr_SetString(PyExc_KeyError, "walk_from: the rows are not cached (insert them)");
        return NULL;
    }
    return PyLong_FromLong(w_walk(w, i, 0, deadline));
}

static PyObject *walker_warm(Walker *w, PyObject *unused) {
    (void)unused;
    if (!ready(w)) return NULL;
    w_certify(w, w->cur);
    Py_RETURN_NONE;
}

static PyObject *walker_has(Walker *w, PyObject *o) {
    Py_ssize_t k = rows_arg(w, o, w->rows2);
    if (k < 0) return NULL;
    return PyBool_FromLong(w_lookup(w, w->rows2, k) != NO_SLOT);
}

static PyObject *walker_insert(Walker *w, PyObject *const *a, Py_ssize_t na) {
    if (nargs(na, 2, "insert") < 0) return NULL;
    Py_ssize_t k = rows_arg(w, a[0], w->rows2);
    if (k < 0) return NULL;
    Py_ssize_t i = w_lookup(w, w->rows2, k);
    if (i != NO_SLOT) return PyBool_FromLong(!w->slots[i].bad);
    double *kinv = NULL;
    if (a[1] != Py_None) {
        Py_buffer v;
        Py_ssize_t m = w->n + k;
        double *src = take(&v, a[1], 0, 0, m * m, "kinv");
        if (!src) return NULL;
        memcpy(w->scratch, src, (size_t)(m * m) * sizeof(double));
        PyBuffer_Release(&v);
        kinv = w->scratch;
    }
    i = w_store(w, w->rows2, k, kinv, 1, NO_SLOT, NO_SLOT);
    if (i == NO_SLOT) return PyErr_NoMemory();
    return PyBool_FromLong(!w->slots[i].bad);
}

static PyObject *walker_set_current(Walker *w, PyObject *o) {
    Py_ssize_t k = rows_arg(w, o, w->rows2);
    if (k < 0) return NULL;
    Py_ssize_t i = w_lookup(w, w->rows2, k);
    if (i == NO_SLOT || w->slots[i].bad) Py_RETURN_FALSE;
    w->cur = i;
    Py_RETURN_TRUE;
}

static PyObject *walker_reset(Walker *w, PyObject *unused) {
    (void)unused;
    if (!ready(w)) return NULL;
    w->cur = w->empty;
    Py_RETURN_NONE;
}

static PyObject *walker_current_rows(Walker *w, PyObject *o) {
    if (!ready(w)) return NULL;
    Py_buffer v;
    Py_ssize_t *out = take(&v, o, 1, 1, w->n, "out");
    if (!out) return NULL;
    Py_ssize_t k = w->slots[w->cur].k;
    memcpy(out, w->slots[w->cur].idx, (size_t)k * sizeof(Py_ssize_t));
    PyBuffer_Release(&v);
    return PyLong_FromSsize_t(k);
}

static void walker_dealloc(Walker *w) {
    if (w->slots)
        for (Py_ssize_t i = 0; i < w->used; i++) PyMem_RawFree(w->slots[i].mem);
    PyMem_RawFree(w->slots);
    PyMem_RawFree(w->buckets);
    PyMem_RawFree(w->piv_min);
    for (int i = 0; i < w->nheld; i++) PyBuffer_Release(&w->held[i]);
    for (int i = 0; i < w->nbounds; i++) PyBuffer_Release(&w->bounds[i]);
    for (int i = 0; i < w->nprogram; i++) PyBuffer_Release(&w->program[i]);
    Py_TYPE(w)->tp_free((PyObject *)w);
}

/* Walker(...): the arguments of qp_kernel's docstring. */
static PyObject *walker_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    PyObject *o[6];
    Py_ssize_t size, cap;
    double pt, dt, kr, ex;
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "Walker takes positional arguments only");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOnndddd", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &size, &cap, &pt, &dt, &kr, &ex))
        return NULL;
    Walker *w = (Walker *)type->tp_alloc(type, 0);
    if (w == NULL) return NULL;
    w->slots = NULL;
    const char *names[5] = {"s", "b", "kkt_all", "f", "x"};
    double **ptr[5] = {&w->s, &w->b, &w->kall, &w->f, &w->x};
    for (int i = 0; i < 5; i++) {
        Py_buffer *v = &w->held[i];
        int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (i == 4 ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(o[i], v, flags) < 0) goto fail;
        w->nheld++;
        if (v->itemsize != (Py_ssize_t)sizeof(double) || strcmp(fmt_of(v), "d") != 0) {
            PyErr_Format(PyExc_ValueError, "Walker: %s must be float64", names[i]);
            goto fail;
        }
        *ptr[i] = (double *)v->buf;
    }
    Py_ssize_t n = w->held[3].len / (Py_ssize_t)sizeof(double);
    Py_ssize_t nb = w->held[1].len / (Py_ssize_t)sizeof(double);
    Py_ssize_t tot = n + nb;
    if (n <= 0 || nb <= 0) {
        PyErr_Format(PyExc_ValueError, "Walker: %zd variables, %zd rows (need both)", n, nb);
        goto fail;
    }
    if (n > MAX_DIM || nb > MAX_DIM) { /* so no product of two sizes overflows */
        PyErr_Format(PyExc_ValueError, "Walker: sizes %zd, %zd out of range", n, nb);
        goto fail;
    }
    if (w->held[0].len != nb * n * (Py_ssize_t)sizeof(double) ||
        w->held[2].len != tot * tot * (Py_ssize_t)sizeof(double) ||
        w->held[4].len != n * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "Walker: shapes of s, kkt_all, x do not match n %zd, "
                     "%zd rows", n, nb);
        goto fail;
    }
    if (nb % 2 || nb / 2 < n) {
        PyErr_Format(PyExc_ValueError, "Walker: %zd rows is not a stack [A; -A] of %zd "
                     "variables", nb, n);
        goto fail;
    }
    for (Py_ssize_t i = 0, half = nb / 2 * n; i < half; i++)
        if (w->s[half + i] != -w->s[i]) { /* NaN too */
            PyErr_SetString(PyExc_ValueError, "Walker: s must be the stack [A; -A]");
            goto fail;
        }
    if (size < 8 || size > MAX_DIM || cap < 0) {
        PyErr_Format(PyExc_ValueError, "Walker: cache_size %zd (8 to %zd), max_changes %zd",
                     size, MAX_DIM, cap);
        goto fail;
    }
    w->n = n;
    w->nb = nb;
    w->m = nb / 2 - n;
    w->tot = tot;
    w->mmax = 2 * n + 1;
    w->size = size;
    w->cap = cap;
    w->primal_tol = pt;
    w->dual_tol = dt;
    w->kkt_rtol = kr;
    w->exact = ex;
    w->nbuckets = 16;
    while (w->nbuckets < 2 * size) w->nbuckets *= 2;
    Py_ssize_t mm = w->mmax;
    size_t dbl = (size_t)(nb + mm + nb + mm + n + 2 * mm * mm + 3 * mm * mm);
    w->piv_min = PyMem_RawMalloc(dbl * sizeof(double) + (size_t)(2 * (n + 1)) * sizeof(Py_ssize_t));
    w->buckets = PyMem_RawMalloc((size_t)w->nbuckets * sizeof(Py_ssize_t));
    w->slots = PyMem_RawCalloc((size_t)size, sizeof(slot_t));
    if (!w->piv_min || !w->buckets || !w->slots) {
        PyErr_NoMemory();
        goto fail;
    }
    w->rhs = w->piv_min + nb;
    w->sx = w->rhs + mm;
    w->w = w->sx + nb;
    w->u = w->w + mm;
    w->scratch = w->u + n;
    w->scratch2 = w->scratch + mm * mm;
    w->work = w->scratch2 + mm * mm;
    w->rows = (Py_ssize_t *)(w->work + 3 * mm * mm);
    w->rows2 = w->rows + n + 1;
    for (Py_ssize_t i = 0; i < w->nbuckets; i++) w->buckets[i] = NO_SLOT;
    Py_buffer pv;
    double *pm = take(&pv, o[5], 0, 0, nb, "piv_min");
    if (!pm) goto fail;
    memcpy(w->piv_min, pm, (size_t)nb * sizeof(double));
    PyBuffer_Release(&pv);
    /* the empty set: its KKT inverse is H^-1, i.e. what the caller inserts first */
    w->cur = w->empty = NO_SLOT;
    return (PyObject *)w;
fail:
    Py_DECREF(w);
    return NULL;
}

/* set_empty(): after insert(empty rows, H^-1): the empty set becomes the current one and
   is never evicted. If it failed its check (H too ill-conditioned), every walk from it
   fails at once and the backend solves. */
static PyObject *walker_set_empty(Walker *w, PyObject *unused) {
    (void)unused;
    Py_ssize_t i = w_lookup(w, w->rows2, 0);
    if (i == NO_SLOT) {
        PyErr_SetString(PyExc_ValueError, "set_empty: the empty set is not cached");
        return NULL;
    }
    w->cur = w->empty = i;
    Py_RETURN_NONE;
}

static PyObject *walker_get_iterations(Walker *w, void *c) {
    (void)c;
    return PyLong_FromSsize_t(w->iterations);
}

static PyObject *walker_get_sets(Walker *w, void *c) {
    (void)c;
    Py_ssize_t live = 0;
    for (Py_ssize_t i = 0; i < w->used; i++) live += w->slots[i].k >= 0;
    return PyLong_FromSsize_t(live);
}

static PyMethodDef walker_methods[] = {
    {"solve", (PyCFunction)(void (*)(void))walker_solve, METH_FASTCALL,
     "solve(deadline_ns) -> 0 warm, 1 continued, 2 failed, 3 time limit (-1: no deadline)."},
    {"step", (PyCFunction)(void (*)(void))walker_step, METH_FASTCALL,
     "step(budget_ns[, state...]) -> walk | check << 2 | iterations << 5 | ns << 16."},
    {"bind", (PyCFunction)(void (*)(void))walker_bind, METH_FASTCALL,
     "bind(lo, hi, answer_tol): the row bounds step() reads, its answer check's tolerance."},
    {"bind_program", (PyCFunction)(void (*)(void))walker_bind_program, METH_FASTCALL,
     "bind_program(prog, vec, z, wm or None, cand): step() fills the QP and the moves."},
    {"walk_from", (PyCFunction)(void (*)(void))walker_walk_from, METH_FASTCALL,
     "walk_from(rows, deadline_ns): the walk from a cached set (the backstop's polish)."},
    {"warm", (PyCFunction)walker_warm, METH_NOARGS, "The current set's certificate."},
    {"has", (PyCFunction)walker_has, METH_O, "has(rows): the set is cached."},
    {"insert", (PyCFunction)(void (*)(void))walker_insert, METH_FASTCALL,
     "insert(rows, kinv or None): cache a set made from scratch (refined, checked)."},
    {"set_current", (PyCFunction)walker_set_current, METH_O,
     "set_current(rows) -> bool: start the next solve from a cached, good set."},
    {"set_empty", (PyCFunction)walker_set_empty, METH_NOARGS,
     "Make the cached empty set the current one (and never evicted)."},
    {"reset", (PyCFunction)walker_reset, METH_NOARGS, "Start the next solve from the empty set."},
    {"current_rows", (PyCFunction)walker_current_rows, METH_O,
     "current_rows(out (n,) intp) -> k: the current set's rows in out[:k]."},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef walker_getset[] = {
    {"iterations", (getter)walker_get_iterations, NULL, "changes of the last walk", NULL},
    {"sets", (getter)walker_get_sets, NULL, "sets cached now (good and bad)", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

static PyTypeObject WalkerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "maglev_rt.control._qpkernel.Walker",
    .tp_basicsize = sizeof(Walker),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The warm start's walk and factor cache (see _qpkernel.c).",
    .tp_new = walker_new,
    .tp_dealloc = (destructor)walker_dealloc,
    .tp_methods = walker_methods,
    .tp_getset = walker_getset,
};

/* Checker(s, b, f, x): the QP's data and answer checks over buffers held for its life (no
   buffer export per call: qp.QpSolver.solve calls them every solve). data(): 1 when f has a
   NaN or an infinity, 4 when b has a NaN or -inf (its +inf are absent bounds), else 0.
   answer(tol): 2 when x is not finite, 3 when a row of s x - b exceeds tol, else 0. */
typedef struct {
    PyObject_HEAD
    Py_buffer v[4]; /* s, b, f, x */
    int held;
    Py_ssize_t n, rows;
} Checker;

static void checker_dealloc(Checker *c) {
    for (int i = 0; i < c->held; i++) PyBuffer_Release(&c->v[i]);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static PyObject *checker_new(PyTypeObject *type, PyObject *args, PyObject *kw) {
    (void)kw;
    PyObject *o[4];
    const char *names[4] = {"Checker: s", "Checker: b", "Checker: f", "Checker: x"};
    if (!PyArg_ParseTuple(args, "OOOO:Checker", &o[0], &o[1], &o[2], &o[3])) return NULL;
    Checker *c = (Checker *)type->tp_alloc(type, 0);
    if (c == NULL) return NULL;
    for (; c->held < 4; c->held++)
        if (!take(&c->v[c->held], o[c->held], 0, 0, -1, names[c->held])) goto fail;
    c->n = c->v[2].len / (Py_ssize_t)sizeof(double);
    c->rows = c->v[1].len / (Py_ssize_t)sizeof(double);
    if (c->v[3].len != c->v[2].len || c->v[0].len != c->v[1].len * c->n) {
        PyErr_SetString(PyExc_ValueError, "Checker: expected s (rows, n), b (rows,), f, x (n,)");
        goto fail;
    }
    return (PyObject *)c;
fail:
    Py_DECREF(c);
    return NULL;
}

static PyObject *checker_data(Checker *c, PyObject *unused) {
    (void)unused;
    return PyLong_FromLong(check_data(c->v[2].buf, c->n, c->v[1].buf, c->rows));
}

static PyObject *checker_answer(Checker *c, PyObject *tol_o) {
    double tol = PyFloat_AsDouble(tol_o);
    if (tol == -1.0 && PyErr_Occurred()) return NULL;
    const double *s = c->v[0].buf, *b = c->v[1].buf, *x = c->v[3].buf;
    int code = 0;
    for (Py_ssize_t j = 0; j < c->n && !code; j++) code = isfinite(x[j]) ? 0 : 2;
    for (Py_ssize_t i = 0; i < c->rows && !code; i++) {
        double sx = 0.0;
        for (Py_ssize_t j = 0; j < c->n; j++) sx += s[i * c->n + j] * x[j];
        code = sx - b[i] <= tol ? 0 : 3; /* b = +inf: -inf; NaN: refused */
    }
    return PyLong_FromLong(code);
}

static PyMethodDef checker_methods[] = {
    {"data", (PyCFunction)checker_data, METH_NOARGS, "0; 1: f, 4: b has a bad value"},
    {"answer", (PyCFunction)checker_answer, METH_O,
     "answer(tol): 0; 2: x not finite, 3: x outside a row by more than tol"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CheckerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "maglev_rt.control._qpkernel.Checker",
    .tp_basicsize = sizeof(Checker),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Checker(s, b, f, x): the QP's data and answer checks over held buffers.",
    .tp_new = checker_new,
    .tp_dealloc = (destructor)checker_dealloc,
    .tp_methods = checker_methods,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_qpkernel",
                                    "The QP warm start's walk in C.", -1, NULL};

PyMODINIT_FUNC PyInit__qpkernel(void) {
    if (PyType_Ready(&WalkerType) < 0 || PyType_Ready(&CheckerType) < 0) return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL) return NULL;
    if (PyModule_AddIntConstant(mod, "ABI", ABI) < 0 ||
        PyModule_AddObjectRef(mod, "Walker", (PyObject *)&WalkerType) < 0 ||
        PyModule_AddObjectRef(mod, "Checker", (PyObject *)&CheckerType) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
