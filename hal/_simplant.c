/* The simulated rig's plant in C: hal.sim_plant.PyPlant, operation for operation.
 *
 *   Plant(cg, ck, rho, i0, y0, floor_v, max_step_s, y, v, on_floor)
 *   Plant.advance(e0_s, e1_s, u_from_v, rate_v_per_s, dur_s, u_target_v) -> None
 *   Plant.integrate(dt_s, u0, rate) -> None
 *   attributes y, v, on_floor, stuck, substeps, floor_contacts and the parameters
 *
 * Every expression is the Python reference's, in the same order, in IEEE double: built
 * with -ffp-contract=off (no fused multiply-add) and without fast-math, both give the same
 * trajectory to the last bit (tests/test_sim_plant.py). A call allocates nothing.
 *
 * Where the two differ (never on a trajectory): the C methods take positional arguments
 * only; a step count that is not finite or above 1e15 is a ValueError (Python: ValueError
 * for NaN, OverflowError for inf, a very long loop for a huge finite one); the attributes
 * on_floor and stuck take bools only.
 *
 * ABI is bumped whenever a signature or a meaning changes: a stale build is refused.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stddef.h>
#include <structmember.h>

#define ABI 1
#define MAGNET_CONTACT_V 1e-9

typedef struct {
    PyObject_HEAD
    double cg, ck, rho, i0, y0, floor_v, max_step_s;
    double y, v;
    char on_floor, stuck;
    long long substeps, floor_contacts;
} plant_t;

static int plant_init(plant_t *self, PyObject *args, PyObject *kwds) {
    static char *names[] = {"cg", "ck", "rho", "i0", "y0", "floor_v", "max_step_s",
                            "y", "v", "on_floor", NULL};
    int on_floor = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "dddddddddp", names, &self->cg, &self->ck,
                                     &self->rho, &self->i0, &self->y0, &self->floor_v,
                                     &self->max_step_s, &self->y, &self->v, &on_floor))
        return -1;
    if (!(self->max_step_s > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "max_step_s must be > 0");
        return -1;
    }
    self->on_floor = (char)(on_floor != 0);
    self->stuck = 0;
    self->substeps = 0;
    self->floor_contacts = 0;
    return 0;
}

static double sq_pos(double i) { return i > 0.0 ? i * i : 0.0; }

/* 0, or -1 with ValueError for a step count that is not finite or above 1e15 (see the
 * header for how the reference differs there). */
static int integrate(plant_t *p, double dt_s, double u0, double rate) {
    double n_f = ceil(dt_s / p->max_step_s - 1e-9);
    if (!isfinite(n_f) || n_f > 1e15) {
        PyErr_SetString(PyExc_ValueError,
                        "integrate: dt_s / max_step_s gives no finite step count");
        return -1;
    }
    long long n = n_f < 1.0 ? 1 : (long long)n_f;
    double h = dt_s / (double)n;
    double hh = 0.5 * h;
    double h6 = h / 6.0;
    const double cg = p->cg, ck = p->ck, rho = p->rho, i0 = p->i0, y0 = p->y0;
    const double floor_v = p->floor_v, contact = MAGNET_CONTACT_V;
    double y = p->y, v = p->v;
    int on_floor = p->on_floor, stuck = p->stuck;
    p->substeps += n;
    const int is_const = rate == 0.0;
    double ia2 = 0.0, im2 = 0.0, ib2 = 0.0;
    if (is_const) ia2 = im2 = ib2 = sq_pos(rho * u0 + i0);
    for (long long j = 0; j < (stuck ? 0 : n); j++) {
        if (!is_const) {
            double ua = u0 + rate * ((double)j * h);
            ia2 = sq_pos(rho * ua + i0);
            im2 = sq_pos(rho * (ua + rate * hh) + i0);
            ib2 = sq_pos(rho * (ua + rate * h) + i0);
        }
        double d;
        if (on_floor) {
            d = floor_v - y0;
            if (cg - ck * ia2 / (d * d) >= 0.0) continue; /* gravity wins */
            on_floor = 0;
        }
        d = y - y0;
        if (d <= contact) { stuck = 1; break; }
        double k1v = cg - ck * ia2 / (d * d);
        double y2 = y + hh * v;
        double v2 = v + hh * k1v;
        d = y2 - y0;
        if (d <= contact) { stuck = 1; break; }
        double k2v = cg - ck * im2 / (d * d);
        double y3 = y + hh * v2;
        double v3 = v + hh * k2v;
        d = y3 - y0;
        if (d <= contact) { stuck = 1; break; }
        double k3v = cg - ck * im2 / (d * d);
        double y4 = y + h * v3;
        double v4 = v + h * k3v;
        d = y4 - y0;
        if (d <= contact) { stuck = 1; break; }
        double k4v = cg - ck * ib2 / (d * d);
        y = y + h6 * (v + 2.0 * v2 + 2.0 * v3 + v4);
        v = v + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if (y - y0 <= contact) { stuck = 1; break; }
        if (y >= floor_v) {
            y = floor_v;
            v = 0.0;
            on_floor = 1;
            p->floor_contacts += 1;
        }
    }
    if (stuck) {
        y = y0;
        v = 0.0;
        on_floor = 0;
    }
    p->y = y;
    p->v = v;
    p->on_floor = (char)on_floor;
    p->stuck = (char)stuck;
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

static PyObject *plant_advance(plant_t *self, PyObject *const *args, Py_ssize_t nargs) {
    double a[6];
    if (doubles(args, nargs, 6, a, "advance") < 0) return NULL;
    double e0 = a[0], e1 = a[1], u_from = a[2], rate = a[3], dur = a[4], u_target = a[5];
    if (e0 < dur) {
        double seg = e1 < dur ? e1 : dur;
        if (integrate(self, seg - e0, u_from + rate * e0, rate) < 0) return NULL;
        e0 = seg;
    }
    if (e1 > e0 && integrate(self, e1 - e0, u_target, 0.0) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *plant_integrate(plant_t *self, PyObject *const *args, Py_ssize_t nargs) {
    double a[3];
    if (doubles(args, nargs, 3, a, "integrate") < 0) return NULL;
    if (integrate(self, a[0], a[1], a[2]) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef plant_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))plant_advance, METH_FASTCALL,
     "advance(e0_s, e1_s, u_from_v, rate_v_per_s, dur_s, u_target_v): integrate from e0_s "
     "to e1_s (s since the command) under the driver's ramp, then its target."},
    {"integrate", (PyCFunction)(void (*)(void))plant_integrate, METH_FASTCALL,
     "integrate(dt_s, u0, rate): RK4 over dt_s seconds with the input u0 + rate * s."},
    {NULL, NULL, 0, NULL}};

#define MEMBER(name, type) {#name, type, offsetof(plant_t, name), 0, NULL}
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
    .tp_doc = "The simulated plant (RK4 of eq. 3 with its stops), as hal.sim_plant.PyPlant.",
    .tp_basicsize = sizeof(plant_t),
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
