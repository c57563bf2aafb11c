/* The loop's wait in slices, without the GIL between them (maglev_rt.runtime.clock).
 *
 * sleep_until(wake_ns, slice_ns): sleep on CLOCK_MONOTONIC (the clock of
 * time.monotonic_ns) until wake_ns, in absolute slices of at most slice_ns (0: one
 * sleep). The GIL is released once for the whole wait, so other Python threads run
 * while the loop waits and the control thread takes the GIL back once, at the end: a
 * Python loop of time.sleep calls takes it back after every slice, and on a loaded
 * machine each of those is a chance to wait for a thread that holds it but was
 * preempted. A signal interrupts a slice: its Python handler runs (with the GIL), an
 * exception it raises ends the wait, otherwise the wait goes on.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <time.h>

#define ABI 1

static long long now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static PyObject *sleep_until(PyObject *self, PyObject *args) {
    (void)self;
    long long wake_ns, slice_ns;
    if (!PyArg_ParseTuple(args, "LL", &wake_ns, &slice_ns))
        return NULL;
    if (slice_ns < 0) {
        PyErr_SetString(PyExc_ValueError, "slice_ns must be >= 0");
        return NULL;
    }
    for (;;) {
        int rc = 0;
        Py_BEGIN_ALLOW_THREADS
        for (;;) {
            long long t = now_ns();
            if (t >= wake_ns)
                break;
            if (slice_ns > 0 && wake_ns - t > slice_ns)
                t += slice_ns;
            else
                t = wake_ns;
            struct timespec ts = {(time_t)(t / 1000000000LL), (long)(t % 1000000000LL)};
            rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
            if (rc == EINTR)
                break;
            if (rc != 0)
                break;
        }
        Py_END_ALLOW_THREADS
        if (rc == EINTR) {
            if (PyErr_CheckSignals() < 0)
                return NULL;
            continue;
        }
        if (rc != 0) {
            errno = rc;
            return PyErr_SetFromErrno(PyExc_OSError);
        }
        Py_RETURN_NONE;
    }
}

static PyMethodDef methods[] = {
    {"sleep_until", sleep_until, METH_VARARGS,
     "sleep_until(wake_ns, slice_ns): sleep on CLOCK_MONOTONIC until wake_ns in slices of "
     "at most slice_ns (0: one sleep), the GIL released once for the whole wait."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_wait", "The loop's wait in slices (maglev_rt.runtime.clock).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__wait(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "ABI", ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
