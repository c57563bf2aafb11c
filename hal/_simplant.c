/* The simulated rig's plant for Python: firmware/host/plant.c (compiled in) as a type.
 *
 *   Plant(cg, ck, rho, i0, y0, floor_v, max_step_s, y, v, on_floor)
 *   Plant.advance(e0_s, e1_s, u_from_v, rate_v_per_s, dur_s, u_target_v) -> None
 *   Plant.integrate(dt_s, u0, rate) -> None
 *   attributes y, v, on_floor, stuck, substeps, floor_contacts and the parameters
 *
 * The physics and its reference (tests/plant_reference.py, the same trajectory to the last
 * bit) are plant.h's. The methods take positional arguments only; a step count that is not
 * finite or above 1e15 is a ValueError (the reference: ValueError for NaN, OverflowError
 * for inf, a very long loop for a huge finite one); on_floor and stuck take bools only.
 * A call allocates nothing.
 *
 * ABI is bumped whenever a signature or a meaning changes: a stale build is refused.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <structmember.h>

#include "plant.h"

#define ABI 1

typedef struct {
    PyObject_HEAD
    plant_t p;
} plant_object;

static int plant_init(plant_object *self, PyObject *args, PyObject *kwds) {
    static char *names[] = {"cg", "ck", "rho", "i0", "y0", "floor_v", "max_step_s",
                            "y", "v", "on_floor", NULL};
    plant_t *p = &self->p;
    int on_floor = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "dddddddddp", names, &p->cg, &p->ck,
                                     &p->rho, &p->i0, &p->y0, &p->floor_v, &p->max_step_s,
                                     &p->y, &p->v, &on_floor))
        return -1;
    if (!(p->max_step_s > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "max_step_s must be > 0");
        return -1;
    }
    p->on_floor = (char)(on_floor != 0);
    p->stuck = 0;
    p->substeps = 0;
    p->floor_contacts = 0;
    return 0;
}

/* Read nargs doubles (ints accepted) into out; 0, or -1 with an exception set. */
static int doubles(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, double *out,
                   const char *name) {
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s() takes %zd arguments (%zd given)", name, want,
                     nargs);
        return -1;
    }
    for (Py_ssize_t i = 0; i < want; i++) {
        out[i] = PyFloat_AsDouble(args[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static PyObject *no_step_count(void) {
    PyErr_SetString(PyExc_ValueError, "integrate: dt_s / max_step_s gives no finite step count");
    return NULL;
}

static PyObject *plant_advance_py(plant_object *self, PyObject *const *args, Py_ssize_t nargs) {
    double a[6];
    PyThreadState *ts = NULL;
    int rc;
    if (doubles(args, nargs, 6, a, "advance") < 0) return NULL;
    /* a runaway step count runs without the GIL: the daemon's watchdog thread ends the run */
    if (a[1] - a[0] > 1e5 * self->p.max_step_s) ts = PyEval_SaveThread();
    rc = plant_advance(&self->p, a[0], a[1], a[2], a[3], a[4], a[5]);
    if (ts != NULL) PyEval_RestoreThread(ts);
    if (rc < 0) return no_step_count();
    Py_RETURN_NONE;
}

static PyObject *plant_integrate_py(plant_object *self, PyObject *const *args,
                                    Py_ssize_t nargs) {
    double a[3];
    if (doubles(args, nargs, 3, a, "integrate") < 0) return NULL;
    if (plant_integrate(&self->p, a[0], a[1], a[2]) < 0) return no_step_count();
    Py_RETURN_NONE;
}

static PyMethodDef plant_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))plant_advance_py, METH_FASTCALL,
     "advance(e0_s, e1_s, u_from_v, rate_v_per_s, dur_s, u_target_v): integrate from e0_s "
     "to e1_s (s since the command) under the driver's ramp, then its target."},
    {"integrate", (PyCFunction)(void (*)(void))plant_integrate_py, METH_FASTCALL,
     "integrate(dt_s, u0, rate): RK4 over dt_s seconds with the input u0 + rate * s."},
    {NULL, NULL, 0, NULL}};

#define MEMBER(name, type) {#name, type, offsetof(plant_object, p.name), 0, NULL}
static PyMemberDef plant_members[] = {
    MEMBER(cg, T_DOUBLE),       MEMBER(ck, T_DOUBLE),       MEMBER(rho, T_DOUBLE),
    MEMBER(i0, T_DOUBLE),       MEMBER(y0, T_DOUBLE),       MEMBER(floor_v, T_DOUBLE),
    MEMBER(max_step_s, T_DOUBLE), MEMBER(y, T_DOUBLE),      MEMBER(v, T_DOUBLE),
    MEMBER(on_floor, T_BOOL),   MEMBER(stuck, T_BOOL),      MEMBER(substeps, T_LONGLONG),
    MEMBER(floor_contacts, T_LONGLONG),
    {NULL, 0, 0, 0, NULL}};

static PyTypeObject plant_type = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hal._simplant.Plant",
    .tp_doc = "The simulated plant (RK4 of eq. 3 with its stops), firmware/host/plant.c.",
    .tp_basicsize = sizeof(plant_object),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)plant_init,
    .tp_methods = plant_methods,
    .tp_members = plant_members,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_simplant",
                                    "The simulated rig's plant in C.", -1, NULL};

PyMODINIT_FUNC PyInit__simplant(void) {
    if (PyType_Ready(&plant_type) < 0) return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (!mod) return NULL;
    if (PyModule_AddIntConstant(mod, "ABI", ABI) < 0 ||
        PyModule_AddObjectRef(mod, "Plant", (PyObject *)&plant_type) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
