/* The warm start's six dense primitives in C (maglev_rt.control.qp_kernel wraps them).
 *
 * Each function does what one method of qp_kernel.NumpyKernel does with numpy calls, in
 * one call: no temporaries, no dispatch per operation. The arrays are float64 (intp for
 * indices), C-contiguous and preallocated by the caller; every shape is checked, a wrong
 * one raises ValueError. Matrices are row-major, ``m`` is the KKT size ``n + k``.
 *
 *   certify(kinv, idx, f, b, s, rhs, sol, sx, x, where, primal_tol, dual_tol) -> bool
 *   stationary(hs, abs_hs, sol, f, kkt_rtol) -> bool
 *   border(kinv, s_j, at, piv_min, out, u, w) -> bool
 *   downdate(kinv, n, p, out) -> None
 *   check(kkt_all, rows, kinv, refine, exact_resid, hs, abs_hs, work) -> float
 *   with_row(idx, j, out) -> int
 *
 * Arguments must not overlap (the outputs are written while the inputs are read). Sizes
 * are bounded (MAX_DIM) so that no product of them overflows.
 *
 * ABI is bumped whenever a signature or a meaning changes: a stale build is refused.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define ABI 1
#define MAX_DIM ((Py_ssize_t)1 << 20) /* rows, variables: products stay far below 2^63 */

typedef struct {
    Py_buffer v[12];
    int held;
} bufs_t;

static void release(bufs_t *b) {
    for (int i = 0; i < b->held; i++) PyBuffer_Release(&b->v[i]);
    b->held = 0;
}

/* Take a C-contiguous buffer of ``want`` items of format 'd' (or an intp format). */
static void *take(bufs_t *b, PyObject *o, int writable, int intp, Py_ssize_t want,
                  const char *name) {
    Py_buffer *v = &b->v[b->held];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) < 0) return NULL;
    b->held++;
    const char *fmt = v->format ? v->format : "B";
    if (*fmt == '@' || *fmt == '=' || *fmt == '<') fmt++;
    int ok = fmt[0] != '\0' && fmt[1] == '\0' &&
             (intp ? (v->itemsize == (Py_ssize_t)sizeof(Py_ssize_t) &&
                      (*fmt == 'l' || *fmt == 'q' || *fmt == 'n'))
                   : (v->itemsize == (Py_ssize_t)sizeof(double) && *fmt == 'd'));
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "%s: expected %s, got format %s", name,
                     intp ? "intp" : "float64", fmt);
        return NULL;
    }
    Py_ssize_t len = v->len / v->itemsize;
    if (len > MAX_DIM * MAX_DIM) {
        PyErr_Format(PyExc_ValueError, "%s: %zd items is too many", name, len);
        return NULL;
    }
    if (want >= 0 && len != want) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd items, got %zd", name, want, len);
        return NULL;
    }
    return v->buf;
}

static Py_ssize_t items(bufs_t *b) { return b->v[b->held - 1].len / b->v[b->held - 1].itemsize; }

/* An index argument (int or numpy integer) into *out; -1 with an exception set if not. */
static int index_arg(PyObject *o, Py_ssize_t *out) {
    PyObject *i = PyNumber_Index(o);
    if (i == NULL) return -1;
    *out = PyNumber_AsSsize_t(i, PyExc_OverflowError);
    Py_DECREF(i);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int float_arg(PyObject *o, double *out) {
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* Every size of one call at most MAX_DIM (so no product of two overflows). */
static int dims_ok(Py_ssize_t a, Py_ssize_t b, const char *fn) {
    if (a >= 0 && b >= 0 && a <= MAX_DIM && b <= MAX_DIM) return 0;
    PyErr_Format(PyExc_ValueError, "%s: sizes %zd, %zd out of range", fn, a, b);
    return -1;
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

static PyObject *certify(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 12, "certify") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    double *f, *bb, *s, *kinv, *rhs, *sol, *sx, *x;
    Py_ssize_t *idx, *where;
    double primal_tol, dual_tol;
    if (float_arg(a[10], &primal_tol) < 0 || float_arg(a[11], &dual_tol) < 0) return NULL;
    if (!(f = take(&b, a[2], 0, 0, -1, "f"))) goto done;
    Py_ssize_t n = items(&b);
    if (!(idx = take(&b, a[1], 0, 1, -1, "idx"))) goto done;
    Py_ssize_t k = items(&b), m = n + k;
    if (!(bb = take(&b, a[3], 0, 0, -1, "b"))) goto done;
    Py_ssize_t nb = items(&b);
    if (dims_ok(m, nb, "certify") < 0) goto done;
    if (n == 0 || nb == 0) {
        PyErr_SetString(PyExc_ValueError, "certify: no variables or no rows");
        goto done;
    }
    if (!(kinv = take(&b, a[0], 0, 0, m * m, "kinv")) ||
        !(s = take(&b, a[4], 0, 0, nb * n, "s")) ||
        !(rhs = take(&b, a[5], 1, 0, m, "rhs")) || !(sol = take(&b, a[6], 1, 0, m, "sol")) ||
        !(sx = take(&b, a[7], 1, 0, nb, "sx")) || !(x = take(&b, a[8], 1, 0, n, "x")) ||
        !(where = take(&b, a[9], 1, 1, 2, "where")))
        goto done;
    for (Py_ssize_t i = 0; i < k; i++) {
        if (idx[i] < 0 || idx[i] >= nb) {
            PyErr_Format(PyExc_ValueError, "idx: row %zd outside 0..%zd", idx[i], nb - 1);
            goto done;
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) rhs[i] = -f[i];
    for (Py_ssize_t i = 0; i < k; i++) rhs[n + i] = bb[idx[i]];
    matvec(kinv, m, m, m, rhs, sol);
    for (Py_ssize_t r = 0; r < nb; r++) {
        const double *sr = s + r * n;
        double acc = 0.0;
        for (Py_ssize_t c = 0; c < n; c++) acc += sr[c] * sol[c];
        sx[r] = acc - bb[r];
    }
    Py_ssize_t jmax = argext(sx, nb, 1);
    Py_ssize_t p = k ? argext(sol + n, k, 0) : -1;
    where[0] = jmax;
    where[1] = p;
    int ok = sx[jmax] <= primal_tol && (k == 0 || sol[n + p] >= -dual_tol);
    if (ok) memcpy(x, sol, (size_t)n * sizeof(double));
    res = PyBool_FromLong(ok);
done:
    release(&b);
    return res;
}

static PyObject *stationary(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 5, "stationary") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    double *hs, *ahs, *sol, *f;
    double rtol;
    if (float_arg(a[4], &rtol) < 0) return NULL;
    if (!(f = take(&b, a[3], 0, 0, -1, "f"))) goto done;
    Py_ssize_t n = items(&b);
    if (!(sol = take(&b, a[2], 0, 0, -1, "sol"))) goto done;
    Py_ssize_t m = items(&b);
    if (dims_ok(n, m, "stationary") < 0) goto done;
    if (!(hs = take(&b, a[0], 0, 0, n * m, "hs")) || !(ahs = take(&b, a[1], 0, 0, n * m, "abs_hs")))
        goto done;
    int ok = 1;
    for (Py_ssize_t i = 0; i < n && ok; i++) {
        double r = 0.0, t = 0.0;
        for (Py_ssize_t j = 0; j < m; j++) {
            r += hs[i * m + j] * sol[j];
            t += ahs[i * m + j] * fabs(sol[j]);
        }
        r = fabs(r + f[i]);
        t = (t + fabs(f[i]) + 1.0) * rtol;
        ok = r - t <= 0.0; /* NaN: not stationary */
    }
    res = PyBool_FromLong(ok);
done:
    release(&b);
    return res;
}

static PyObject *border(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 7, "border") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    double *kinv, *sj, *out, *u, *w;
    Py_ssize_t at;
    double piv_min;
    if (index_arg(a[2], &at) < 0 || float_arg(a[3], &piv_min) < 0) return NULL;
    if (!(sj = take(&b, a[1], 0, 0, -1, "s_j"))) goto done;
    Py_ssize_t n = items(&b);
    if (!(u = take(&b, a[5], 1, 0, -1, "u"))) goto done;
    Py_ssize_t k = items(&b), m = n + k, m1 = m + 1;
    if (dims_ok(n, k, "border") < 0) goto done;
    if (!(kinv = take(&b, a[0], 0, 0, m * m, "kinv")) ||
        !(out = take(&b, a[4], 1, 0, m1 * m1, "out")) ||
        !(w = take(&b, a[6], 1, 0, m, "w")))
        goto done;
    if (at < 0 || at > k) {
        PyErr_Format(PyExc_ValueError, "at: %zd outside 0..%zd", at, k);
        goto done;
    }
    matvec(kinv, m, m, n, sj, w);
    double piv = 0.0;
    for (Py_ssize_t c = 0; c < n; c++) piv += sj[c] * w[c];
    for (Py_ssize_t i = 0; i < k; i++) u[i] = w[n + i];
    if (k >= n || !(piv > piv_min)) {
        res = Py_NewRef(Py_False);
        goto done;
    }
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
    res = Py_NewRef(Py_True);
done:
    release(&b);
    return res;
}

static PyObject *downdate(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 4, "downdate") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    double *kinv, *out;
    Py_ssize_t n, p;
    if (index_arg(a[1], &n) < 0 || index_arg(a[2], &p) < 0) return NULL;
    if (!(kinv = take(&b, a[0], 0, 0, -1, "kinv"))) goto done;
    Py_ssize_t m = (Py_ssize_t)(sqrt((double)items(&b)) + 0.5);
    if (m * m != items(&b) || n < 0 || m <= n || p < 0 || p >= m - n) {
        PyErr_Format(PyExc_ValueError, "downdate: kinv of %zd items, n %zd, p %zd",
                     items(&b), n, p);
        goto done;
    }
    if (!(out = take(&b, a[3], 1, 0, (m - 1) * (m - 1), "out"))) goto done;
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
    res = Py_NewRef(Py_None);
done:
    release(&b);
    return res;
}

static PyObject *check(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 8, "check") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    double *kall, *kinv, *hs, *ahs, *work;
    Py_ssize_t *rows;
    int refine = PyObject_IsTrue(a[3]);
    double exact;
    if (refine < 0 || float_arg(a[4], &exact) < 0) return NULL;
    if (!(rows = take(&b, a[1], 0, 1, -1, "rows"))) goto done;
    Py_ssize_t k = items(&b);
    if (!(kinv = take(&b, a[2], 1, 0, -1, "kinv"))) goto done;
    Py_ssize_t m = (Py_ssize_t)(sqrt((double)items(&b)) + 0.5), n = m - k;
    if (m * m != items(&b) || n <= 0) {
        PyErr_Format(PyExc_ValueError, "check: kinv of %zd items for %zd rows", items(&b), k);
        goto done;
    }
    if (!(kall = take(&b, a[0], 0, 0, -1, "kkt_all"))) goto done;
    Py_ssize_t tot = (Py_ssize_t)(sqrt((double)items(&b)) + 0.5);
    if (tot * tot != items(&b) || tot < m) {
        PyErr_Format(PyExc_ValueError, "check: kkt_all of %zd items", items(&b));
        goto done;
    }
    if (!(hs = take(&b, a[5], 1, 0, n * m, "hs")) ||
        !(ahs = take(&b, a[6], 1, 0, n * m, "abs_hs")) ||
        !(work = take(&b, a[7], 1, 0, -1, "work")))
        goto done;
    if (items(&b) < 3 * m * m) {
        PyErr_Format(PyExc_ValueError, "check: work needs %zd items", 3 * m * m);
        goto done;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        if (rows[i] < 0 || rows[i] >= tot - n) {
            PyErr_Format(PyExc_ValueError, "rows: row %zd outside the stack", rows[i]);
            goto done;
        }
    }
    double *kkt = work, *err = work + m * m, *tmp = work + 2 * m * m;
    for (Py_ssize_t i = 0; i < m; i++) {
        Py_ssize_t si = i < n ? i : n + rows[i - n];
        for (Py_ssize_t j = 0; j < m; j++) {
            Py_ssize_t sj = j < n ? j : n + rows[j - n];
            kkt[i * m + j] = kall[si * tot + sj];
        }
    }
    memcpy(hs, kkt, (size_t)(n * m) * sizeof(double));
    for (Py_ssize_t i = 0; i < n * m; i++) ahs[i] = fabs(hs[i]);
    double resid = 0.0;
    for (Py_ssize_t i = 0; i < m * m; i++) {
        if (!isfinite(kinv[i])) {
            res = PyFloat_FromDouble(NAN);
            goto done;
        }
    }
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
    res = PyFloat_FromDouble(resid);
done:
    release(&b);
    return res;
}

static PyObject *with_row(PyObject *self, PyObject *const *a, Py_ssize_t na) {
    (void)self;
    if (nargs(na, 3, "with_row") < 0) return NULL;
    bufs_t b = {.held = 0};
    PyObject *res = NULL;
    Py_ssize_t *idx, *out;
    Py_ssize_t j;
    if (index_arg(a[1], &j) < 0) return NULL;
    if (!(idx = take(&b, a[0], 0, 1, -1, "idx"))) goto done;
    Py_ssize_t k = items(&b);
    if (!(out = take(&b, a[2], 1, 1, k + 1, "out"))) goto done;
    Py_ssize_t at = 0;
    while (at < k && idx[at] < j) at++; /* numpy's searchsorted, side "left" */
    memcpy(out, idx, (size_t)at * sizeof(Py_ssize_t));
    out[at] = j;
    memcpy(out + at + 1, idx + at, (size_t)(k - at) * sizeof(Py_ssize_t));
    res = PyLong_FromSsize_t(at);
done:
    release(&b);
    return res;
}

static PyMethodDef methods[] = {
    {"certify", (PyCFunction)(void (*)(void))certify, METH_FASTCALL,
     "The warm path's KKT solve and certificate of one active set."},
    {"stationary", (PyCFunction)(void (*)(void))stationary, METH_FASTCALL,
     "Componentwise stationarity of a KKT solution."},
    {"border", (PyCFunction)(void (*)(void))border, METH_FASTCALL,
     "Border a KKT inverse with one row (False: the row depends on the set)."},
    {"downdate", (PyCFunction)(void (*)(void))downdate, METH_FASTCALL,
     "The KKT inverse without one active row."},
    {"check", (PyCFunction)(void (*)(void))check, METH_FASTCALL,
     "Measure (and refine) a KKT inverse; fill the set's [H, S_W'] and its abs."},
    {"with_row", (PyCFunction)(void (*)(void))with_row, METH_FASTCALL,
     "Insert row j into the sorted rows idx (into out); return its position."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_qpkernel",
                                    "The warm start's dense primitives in C.", -1, methods};

PyMODINIT_FUNC PyInit__qpkernel(void) {
    PyObject *mod = PyModule_Create(&module);
    if (mod && PyModule_AddIntConstant(mod, "ABI", ABI) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
