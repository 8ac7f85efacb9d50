/* The peak seeking of the four-channel ABS in C: ecu.core.peak_seek.PyPeakSeek's per-period methods (begin,
 * target, record, end with _clear, _push_half and _step_targets), operation for operation.
 *
 * Bit-identity with the Python reference is by construction and is tested (tests/test_peak_seek_kernel.py), as
 * for controller_kernel.c: every Python float operation is one IEEE-754 double operation here, in the same order
 * and association; contraction into fused multiply-adds is off (setup.py and the pragma below). The state is the
 * object's: the scalars are C members by the Python names, ``targets`` and ``_halves`` stay the Python lists.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>

#include "peak_seek_api.h"
#include "py_items.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

typedef struct {
    PyObject_HEAD
    double n_min, frac, gain, step, lo, hi, top, v_min, road_change, resonance, split_ratio, split_low, target0;
    double n, s, d, share, seed_decel, seed_low, seed_high, seed_d;
    double k_seed, seed_drop, seed_sharp, seed_unpassed, seed_df, seed_sf, seed_dmax, seed_smax, seed_s0;
    int nh, phase, seed_n, entered;
    char enabled, quiet, on, high, seeded, fresh;
    PyObject *targets, *halves;
} Seek;

#define D(name, field) {name, T_DOUBLE, offsetof(Seek, field), 0, NULL}
#define I(name, field) {name, T_INT, offsetof(Seek, field), 0, NULL}
#define B(name, field) {name, T_BOOL, offsetof(Seek, field), 0, NULL}
#define O(name, field) {name, T_OBJECT_EX, offsetof(Seek, field), 0, NULL}

static PyMemberDef seek_members[] = {
    D("_n_min", n_min), D("_frac", frac), D("_gain", gain), D("_step", step), D("_lo", lo), D("_hi", hi),
    D("_top", top), D("_v_min", v_min), D("_road_change", road_change), D("_resonance", resonance),
    D("_split_ratio", split_ratio), D("_split_low", split_low), D("target0", target0), D("_n", n), D("_s", s),
    D("_d", d), D("_share", share), I("_nh", nh), I("_phase", phase), B("enabled", enabled), B("quiet", quiet),
    B("on", on), B("high", high), O("targets", targets), O("_halves", halves), D("_seed_decel", seed_decel),
    D("_seed_low", seed_low), D("_seed_high", seed_high), D("_seed_d", seed_d), I("_seed_n", seed_n),
    I("_entered", entered), B("seeded", seeded), B("_fresh", fresh), D("_k_seed", k_seed), D("_seed_drop", seed_drop),
    D("_seed_sharp", seed_sharp), D("_seed_unpassed", seed_unpassed), D("_seed_df", seed_df), D("_seed_sf", seed_sf),
    D("_seed_dmax", seed_dmax),
    D("_seed_smax", seed_smax), D("_seed_s0", seed_s0),
    {NULL}
};

static int seek_traverse(Seek *self, visitproc visit, void *arg)
{
    Py_VISIT(self->targets);
    Py_VISIT(self->halves);
    return 0;
}

static int seek_clear(Seek *self)
{
    Py_CLEAR(self->targets);
    Py_CLEAR(self->halves);
    return 0;
}

static void seek_dealloc(Seek *self)
{
    PyObject_GC_UnTrack(self);
    seek_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int check_state(Seek *self)
{
    if (self->targets == NULL || !PyList_CheckExact(self->targets) || PyList_GET_SIZE(self->targets) != 4
            || self->halves == NULL || !PyList_CheckExact(self->halves) || PyList_GET_SIZE(self->halves) != 12
            || self->nh < 1) {
        PyErr_SetString(PyExc_RuntimeError, "PeakSeek: its targets or halves are not as built");
        return -1;
    }
    return 0;
}

static int get(PyObject *list, Py_ssize_t i, double *out)  /* an item of a list check_state found intact */
{
    return as_double(PyList_GET_ITEM(list, i), out);
}

static int put_item(PyObject *list, Py_ssize_t i, PyObject *o)  /* borrowed o */
{
    Py_INCREF(o);
    list_set(list, i, o);
    return 0;
}

static int set_targets0(Seek *self)
{
    for (Py_ssize_t i = 0; i < 4; i++)
        if (put_double(self->targets, i, self->target0) < 0)
            return -1;
    return 0;
}

static int clear_halves(Seek *self)
{
    self->quiet = 0;
    self->n = self->s = self->d = self->share = 0.0;
    for (Py_ssize_t k = 0; k < 12; k++)
        if (put_double(self->halves, k, 0.0) < 0)
            return -1;
    return 0;
}

static void unseed(Seek *self)
{
    self->seeded = 0;
    self->fresh = 1;
    self->entered = 0;
    self->seed_d = 0.0;
    self->seed_df = self->seed_sf = self->seed_dmax = self->seed_smax = self->seed_s0 = 0.0;
}

/* begin on C values (its arguments parsed; mu_hat's first two items m0, m1): 0, or -1 with an exception set */
static int begin_d(PyObject *obj, long cycle, int braking, int front_active, double m0, double m1, int inertial_ok)
{
    Seek *self = (Seek *)obj;
    if (check_state(self) < 0)
        return -1;
    int split = front_active && ((m0 >= self->split_ratio * m1 && m1 <= self->split_low)
                                 || (m1 >= self->split_ratio * m0 && m0 <= self->split_low));
    int on = braking && inertial_ok && !split;
    if (!on) {
        if (set_targets0(self) < 0)
            return -1;
        if (self->on && clear_halves(self) < 0)
            return -1;
        unseed(self);
    }
    self->on = (char)on;
    long period = 2L * self->nh;
    long phase = cycle % period;
    if (phase < 0)
        phase += period;  /* Python's modulo */
    self->phase = (int)phase;
    self->high = self->phase < self->nh;
    return 0;
}

static PyObject *seek_begin(Seek *self, PyObject *const *args, Py_ssize_t nargsf, PyObject *kwnames)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    Py_ssize_t nkw = kwnames == NULL ? 0 : PyTuple_GET_SIZE(kwnames);
    if (nkw == 1 && nargs == 4 && PyUnicode_CompareWithASCIIString(PyTuple_GET_ITEM(kwnames, 0), "inertial_ok") == 0)
        nargs = 5;  /* inertial_ok by keyword: args[4] */
    else if (nkw != 0)
        nargs = -1;
    if (nargs < 4 || nargs > 5) {
        PyErr_SetString(PyExc_TypeError, "begin(cycle, braking, front_active, mu_hat, inertial_ok=True)");
        return NULL;
    }
    long cycle = PyLong_AsLong(args[0]);
    if (cycle == -1 && PyErr_Occurred())
        return NULL;
    int braking = PyObject_IsTrue(args[1]), front_active = PyObject_IsTrue(args[2]);
    int inertial_ok = nargs == 5 ? PyObject_IsTrue(args[4]) : 1;
    if (braking < 0 || front_active < 0 || inertial_ok < 0)
        return NULL;
    PyObject *o0 = PySequence_GetItem(args[3], 0);
    if (o0 == NULL)
        return NULL;
    PyObject *o1 = PySequence_GetItem(args[3], 1);
    if (o1 == NULL) {
        Py_DECREF(o0);
        return NULL;
    }
    double m0 = 0.0, m1 = 0.0;
    int rc = as_double(o0, &m0) < 0 || as_double(o1, &m1) < 0;
    Py_DECREF(o0);
    Py_DECREF(o1);
    if (rc || begin_d((PyObject *)self, cycle, braking, front_active, m0, m1, inertial_ok) < 0)
        return NULL;
    Py_RETURN_NONE;
}

/* target on C values: 0 with the slip target in *out, or -1 with an exception set */
static int target_d(PyObject *obj, long i, int active, double v_ref, double *out)
{
    Seek *self = (Seek *)obj;
    if (check_state(self) < 0)
        return -1;
    if (!self->on) {
        *out = self->target0;
        return 0;
    }
    if (i < 0 || i > 3) {
        PyErr_SetString(PyExc_IndexError, "PeakSeek.target: the wheel is 0..3");
        return -1;
    }
    if (i >= 2)
        put_item(self->targets, i, PyList_GET_ITEM(self->targets, i - 2));
    double lam;
    if (get(self->targets, i, &lam) < 0)
        return -1;
    if (v_ref < self->v_min) {
        *out = lam > self->target0 ? lam : self->target0;
        return 0;
    }
    if (active && i < 2 && !self->quiet) {
        lam = self->high ? lam * (1.0 + self->frac) : lam * (1.0 - self->frac);
        if (lam > self->hi)
            lam = self->hi;
    }
    *out = lam;
    return 0;
}

static PyObject *seek_target(Seek *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "target(i, active, v_ref) takes 3 arguments");
        return NULL;
    }
    if (check_state(self) < 0)
        return NULL;
    if (!self->on)
        return PyFloat_FromDouble(self->target0);
    long i = PyLong_AsLong(args[0]);
    if (i == -1 && PyErr_Occurred())
        return NULL;
    if (i < 0 || i > 3) {
        PyErr_SetString(PyExc_IndexError, "PeakSeek.target: the wheel is 0..3");
        return NULL;
    }
    int active = PyObject_IsTrue(args[1]);
    double v_ref, lam;
    if (active < 0 || as_double(args[2], &v_ref) < 0 || target_d((PyObject *)self, i, active, v_ref, &lam) < 0)
        return NULL;
    return PyFloat_FromDouble(lam);
}

/* record on C values: 0, or -1 with an exception set */
static int record_d(PyObject *obj, double slip, double decel, double share, double v_ref)
{
    Seek *self = (Seek *)obj;
    if (v_ref < self->v_min)
        return 0;
    if (!self->seeded) {
        if (check_state(self) < 0)
            return -1;
        self->entered += 1;
        self->seed_d += decel;
        if (self->entered == 1) {
            self->seed_df = decel;
            self->seed_sf = slip;
            self->seed_s0 = slip;
        } else {
            self->seed_df += self->k_seed * (decel - self->seed_df);
            self->seed_sf += self->k_seed * (slip - self->seed_sf);
        }
        if (self->seed_df > self->seed_dmax) {
            self->seed_dmax = self->seed_df;
            self->seed_smax = self->seed_sf;
        }
        if (self->entered >= self->seed_n) {
            double lam;
            if (self->seed_d / self->entered < self->seed_decel) {
                lam = self->seed_low;
            } else {
                lam = self->seed_high;
                if (self->seed_df < (1.0 - self->seed_drop) * self->seed_dmax) {
                    if (self->seed_smax < lam)
                        lam = self->seed_smax > self->seed_sharp ? self->seed_smax : self->seed_sharp;
                } else if (self->seed_smax > lam && self->seed_unpassed > lam && self->seed_s0 < lam
                           && self->fresh) {
                    lam = self->seed_smax < self->seed_unpassed ? self->seed_smax : self->seed_unpassed;
                }
            }
            lam = lam < self->lo ? self->lo : (lam > self->top ? self->top : lam);
            if (put_double(self->targets, 0, lam) < 0
                    || put_item(self->targets, 1, PyList_GET_ITEM(self->targets, 0)) < 0)
                return -1;
            self->seeded = 1;
            if (clear_halves(self) < 0)
                return -1;
        }
        return 0;
    }
    self->n += 1.0;
    self->s += slip;
    self->d += decel;
    self->share += share;
    return 0;
}


static PyObject *seek_record(Seek *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "record(slip_front, decel_mps2, front_share, v_ref) takes 4 arguments");
        return NULL;
    }
    double slip, decel, share, v_ref;
    if (as_double(args[0], &slip) < 0 || as_double(args[1], &decel) < 0 || as_double(args[2], &share) < 0
            || as_double(args[3], &v_ref) < 0 || record_d((PyObject *)self, slip, decel, share, v_ref) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static int push_half(Seek *self)
{
    PyObject *h = self->halves;
    for (Py_ssize_t k = 0; k < 8; k++)
        put_item(h, k, PyList_GET_ITEM(h, k + 4));
    double n = self->n;
    if (n >= self->n_min) {
        if (put_double(h, 8, 1.0) < 0 || put_double(h, 9, self->s / n) < 0 || put_double(h, 10, self->d / n) < 0
                || put_double(h, 11, self->share / n) < 0)
            return -1;
    } else if (put_double(h, 8, 0.0) < 0) {
        return -1;
    }
    self->n = self->s = self->d = self->share = 0.0;
    return 0;
}

static int step_targets(Seek *self)
{
    double h[12];
    for (Py_ssize_t k = 0; k < 12; k++)
        if (get(self->halves, k, &h[k]) < 0)
            return -1;
    if (h[0] == 0.0 || h[4] == 0.0 || h[8] == 0.0)
        return 0;
    double d_mean = (h[2] + h[6] + h[10]) * (1.0 / 3.0);
    if (fabs(h[10] - h[2]) > self->road_change * d_mean) {
        if (set_targets0(self) < 0)
            return -1;
        self->quiet = 0;
        unseed(self);
        self->fresh = 0;
        return 0;
    }
    double ds = h[5] - 0.5 * (h[1] + h[9]);
    double lam;
    if (get(self->targets, 0, &lam) < 0)
        return -1;
    if (ds <= 0.5 * self->frac * lam)
        return 0;
    if (ds > self->resonance * 2.0 * self->frac * lam) {
        self->quiet = 1;
        return 0;
    }
    double load = d_mean * (h[3] + h[7] + h[11]) * (1.0 / 3.0);
    if (load <= 0.1)
        return 0;
    if (ds == 0.0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    double step = self->gain * (h[6] - 0.5 * (h[2] + h[10])) / ds / load;
    if (step > self->step)
        step = self->step;
    else if (step < -self->step)
        step = -self->step;
    lam += step;
    lam = lam < self->lo ? self->lo : (lam > self->top ? self->top : lam);
    if (put_double(self->targets, 0, lam) < 0 || put_item(self->targets, 1, PyList_GET_ITEM(self->targets, 0)) < 0)
        return -1;
    return 0;
}

/* end: 0, or -1 with an exception set */
static int end_d(PyObject *obj)
{
    Seek *self = (Seek *)obj;
    if (check_state(self) < 0)
        return -1;
    if (!self->on)
        return 0;
    if (self->phase == self->nh - 1 || self->phase == 2 * self->nh - 1) {
        if (push_half(self) < 0)
            return -1;
        if (self->phase == 2 * self->nh - 1 && step_targets(self) < 0)
            return -1;
    }
    return 0;
}

static PyObject *seek_end(Seek *self, PyObject *Py_UNUSED(ignored))
{
    if (end_d((PyObject *)self) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static int flags_d(PyObject *obj, int which)
{
    return which ? ((Seek *)obj)->on : ((Seek *)obj)->enabled;
}

static PyMethodDef seek_methods[] = {
    {"begin", (PyCFunction)(void (*)(void))seek_begin, METH_FASTCALL | METH_KEYWORDS,
     PyDoc_STR("begin(cycle, braking, front_active, mu_hat, inertial_ok=True): start of a period (PyPeakSeek.begin).")},
    {"target", (PyCFunction)(void (*)(void))seek_target, METH_FASTCALL,
     PyDoc_STR("target(i, active, v_ref): the core's slip target of wheel i this period (PyPeakSeek.target).")},
    {"record", (PyCFunction)(void (*)(void))seek_record, METH_FASTCALL,
     PyDoc_STR("record(slip_front, decel_mps2, front_share, v_ref): a period's measurement (PyPeakSeek.record).")},
    {"end", (PyCFunction)seek_end, METH_NOARGS, PyDoc_STR("end(): end of a period (PyPeakSeek.end).")},
    {NULL}
};

static PyTypeObject SeekType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.core._native.peak_seek_kernel.PeakSeekCore",
    .tp_doc = PyDoc_STR("State and per-period methods of the four-channel ABS's peak seeking, compiled."),
    .tp_basicsize = sizeof(Seek),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)seek_dealloc,
    .tp_traverse = (traverseproc)seek_traverse,
    .tp_clear = (inquiry)seek_clear,
    .tp_methods = seek_methods,
    .tp_members = seek_members,
};

static PeakSeekApi peak_seek_api = {&SeekType, begin_d, target_d, record_d, end_d, flags_d};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.core._native.peak_seek_kernel",
    .m_doc = PyDoc_STR("The four-channel peak seeking's per-period methods, compiled from the same operations as "
                       "the Python ones."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_peak_seek_kernel(void)
{
    if (PyType_Ready(&SeekType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&SeekType);
    if (PyModule_AddObject(mod, "PeakSeekCore", (PyObject *)&SeekType) < 0) {
        Py_DECREF(&SeekType);
        Py_DECREF(mod);
        return NULL;
    }
    PyObject *cap = PyCapsule_New(&peak_seek_api, PEAK_SEEK_API_CAPSULE, NULL);
    if (cap == NULL || PyModule_AddObject(mod, "_C_API", cap) < 0) {
        Py_XDECREF(cap);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
