/* The loop's wait in slices, without the GIL between them (maglev_rt.runtime.clock).
 *
 * sleep_until(wake_ns, slice_ns): sleep on CLOCK_MONOTONIC (the clock of
 * time.monotonic_ns) until wake_ns, in slices of at most slice_ns (0: one sleep). The GIL
 * is released once for the whole wait, so other Python threads run while the loop waits
 * and the control thread takes the GIL back once, at the end: a Python loop of time.sleep
 * calls takes it back after every slice, and on a loaded machine each of those is a chance
 * to wait for a thread that holds it but was preempted.
 *
 * Signals: a signal delivered to this thread interrupts the wait at once, wherever it
 * lands. Between slices the thread's signals are blocked, and each slice is a ppoll that
 * unblocks them atomically, so a signal that arrives between two slices is pending when the
 * next one starts and ends it with EINTR (a plain sleep per slice would sleep through it: the
 * handler would run only after the whole wait). Its Python handler then runs (with the
 * GIL); an exception it raises ends the wait, otherwise the wait goes on. A process-directed
 * signal that the kernel gives another thread does not interrupt this one; its handler runs
 * when the wait ends (within the wait, at most one period of the loop).
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <poll.h>
#include <signal.h>
#include <time.h>

#define ABI 2

static long long now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* Sleep until wake_ns in slices with this thread's signals blocked between them: 0 at the
 * end, EINTR when a signal came, another errno on failure. */
static int wait_slices(long long wake_ns, long long slice_ns) {
    sigset_t all, old;
    sigfillset(&all);
    /* synchronous faults must never be blocked */
    sigdelset(&all, SIGSEGV);
    sigdelset(&all, SIGBUS);
    sigdelset(&all, SIGFPE);
    sigdelset(&all, SIGILL);
    int rc = pthread_sigmask(SIG_BLOCK, &all, &old);
    if (rc != 0)
        return rc;
    for (;;) {
        long long t = now_ns();
        if (wake_ns <= t) /* compared before subtracting: wake_ns may be far in the past */
            break;
        long long left = wake_ns - t;
        if (slice_ns > 0 && left > slice_ns)
            left = slice_ns;
        struct timespec ts = {(time_t)(left / 1000000000LL), (long)(left % 1000000000LL)};
        if (ppoll(NULL, 0, &ts, &old) < 0) { /* old: the mask the caller runs with */
            rc = errno;
            break;
        }
    }
    pthread_sigmask(SIG_SETMASK, &old, NULL); /* a signal pending now is delivered here */
    return rc;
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
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = wait_slices(wake_ns, slice_ns);
        Py_END_ALLOW_THREADS
        /* handlers of the signals that came (also one delivered as the mask was restored) */
        if (PyErr_CheckSignals() < 0)
            return NULL;
        if (rc == EINTR)
            continue;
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
