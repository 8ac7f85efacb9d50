/* The windowed least-squares estimator of eqs. (37)-(40) in C: ecu.core.lyapunov_switching.PyParameterErrorEstimator,
 * operation for operation (in Python its update is ~315 of the ECU's ~1900 bytecodes a cycle).
 *
 * Bit-identity with the Python estimator is by construction and is tested (tests/test_estimator_kernel.py):
 *   - every Python float operation is one IEEE-754 double operation here, in the same order and association;
 *   - contraction into fused multiply-adds is off (-ffp-contract=off in setup.py and the pragma below);
 *   - exp(-a dt) is computed by the Python wrapper (math.exp), not here;
 *   - the running sums are rebuilt every RESUM_EVERY pushes by plain left-to-right addition, as the Python
 *     estimator does (``_plain_sum``).
 *
 * The ring buffers are C arrays allocated once at construction; an update allocates only the Python floats it
 * publishes (theta_all, resid_all, bias_all, exc_all: lists owned by the object, items replaced in place).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>

#include "estimator_api.h"
#include "py_items.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

#define RESUM_EVERY 4096  /* = lyapunov_switching._RESUM_EVERY (tested) */

typedef struct {
    PyObject_HEAD
    double dt, alpha;
    int n, k;                 /* window samples, shapes */
    double *mem;              /* one block: zz, zy, zu (k x n each), yy (n), sums and filters (5 k) */
    double *zz, *zy, *zu, *yy, *sum_zz, *sum_zy, *sum_zu, *zetaf, *phi_prev;
    int idx, count, pushes, has_prev;
    double sum_yy, zf, uf, slip_prev, bu_prev, unc_prev;
    double excitation, theta_ls;
    PyObject *theta_all, *resid_all, *bias_all, *exc_all;  /* lists of k floats */
} Estimator;

static int lists_intact(Estimator *self)
{
    PyObject *lists[4] = {self->theta_all, self->resid_all, self->bias_all, self->exc_all};
    for (int i = 0; i < 4; i++) {
        if (lists[i] == NULL || !PyList_CheckExact(lists[i]) || PyList_GET_SIZE(lists[i]) != self->k) {
            PyErr_SetString(PyExc_RuntimeError, "estimator: its output lists were resized or replaced");
            return 0;
        }
    }
    return 1;
}

static int do_reset(Estimator *self)
{
    const int n = self->n, k = self->k;
    for (int i = 0; i < 3 * k * n + n + 5 * k; i++)
        self->mem[i] = 0.0;
    for (int s = 0; s < k; s++) {
        if (put_double(self->theta_all, s, Py_NAN) < 0 || put_double(self->resid_all, s, Py_NAN) < 0
                || put_double(self->bias_all, s, Py_NAN) < 0 || put_double(self->exc_all, s, 0.0) < 0)
            return -1;
    }
    self->idx = self->count = self->pushes = self->has_prev = 0;
    self->sum_yy = self->zf = self->uf = self->slip_prev = self->bu_prev = self->unc_prev = 0.0;
    self->excitation = 0.0;
    self->theta_ls = Py_NAN;
    return 0;
}

static PyObject *new_list(int k)
{
    PyObject *list = PyList_New(k);
    if (list == NULL)
        return NULL;
    for (int s = 0; s < k; s++) {
        PyObject *f = PyFloat_FromDouble(0.0);
        if (f == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, s, f);
    }
    return list;
}

/* __init__(period_s, alpha, window_samples, n_shapes=1); alpha = exp(-filter_a * period_s) */
static int est_init(Estimator *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"period_s", "alpha", "window_samples", "n_shapes", NULL};
    double dt, alpha;
    int n, k = 1;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "ddi|i", kwlist, &dt, &alpha, &n, &k))
        return -1;
    if (n < 1 || k < 1 || n > (1 << 24) || k > 64) {
        PyErr_Format(PyExc_ValueError, "estimator: window_samples must be 1..2^24 and n_shapes 1..64, got %d, %d",
                     n, k);
        return -1;
    }
    double *mem = PyMem_Calloc((size_t)(3 * k * n + n + 5 * k), sizeof(double));
    if (mem == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    PyObject *lists[4];
    for (int i = 0; i < 4; i++) {
        lists[i] = new_list(k);
        if (lists[i] == NULL) {
            for (int q = 0; q < i; q++)
                Py_DECREF(lists[q]);
            PyMem_Free(mem);
            return -1;
        }
    }
    PyMem_Free(self->mem);
    Py_XSETREF(self->theta_all, lists[0]);
    Py_XSETREF(self->resid_all, lists[1]);
    Py_XSETREF(self->bias_all, lists[2]);
    Py_XSETREF(self->exc_all, lists[3]);
    self->mem = mem;
    self->dt = dt;
    self->alpha = alpha;
    self->n = n;
    self->k = k;
    self->zz = mem;
    self->zy = mem + k * n;
    self->zu = mem + 2 * k * n;
    self->yy = mem + 3 * k * n;
    self->sum_zz = self->yy + n;
    self->sum_zy = self->sum_zz + k;
    self->sum_zu = self->sum_zy + k;
    self->zetaf = self->sum_zu + k;
    self->phi_prev = self->zetaf + k;
    return do_reset(self);
}

static void est_dealloc(Estimator *self)
{
    PyMem_Free(self->mem);
    Py_CLEAR(self->theta_all);
    Py_CLEAR(self->resid_all);
    Py_CLEAR(self->bias_all);
    Py_CLEAR(self->exc_all);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static double plain_sum(const double *x, int n)
{
    double acc = 0.0;
    for (int i = 0; i < n; i++)
        acc += x[i];
    return acc;
}

static void resum(Estimator *self)
{
    const int n = self->n;
    self->pushes = 0;
    for (int s = 0; s < self->k; s++) {
        self->sum_zz[s] = plain_sum(self->zz + s * n, n);
        self->sum_zy[s] = plain_sum(self->zy + s * n, n);
        self->sum_zu[s] = plain_sum(self->zu + s * n, n);
    }
    self->sum_yy = plain_sum(self->yy, n);
}

static int fit(Estimator *self)
{
    const double dt = self->dt, syy = self->sum_yy;
    double first_exc = 0.0, first_th = Py_NAN;
    for (int s = 0; s < self->k; s++) {
        const double szz = self->sum_zz[s];
        const double exc = szz * dt;
        double th = Py_NAN, r = Py_NAN, bias = Py_NAN;
        if (szz > 0.0) {
            const double szy = self->sum_zy[s];
            th = szy / szz;
            r = (syy - szy * th) / szz;
            r = r > 0.0 ? r : 0.0;
            bias = self->sum_zu[s] / szz;
        }
        if (put_double(self->exc_all, s, exc) < 0 || put_double(self->theta_all, s, th) < 0
                || put_double(self->resid_all, s, r) < 0 || put_double(self->bias_all, s, bias) < 0)
            return -1;
        if (s == 0) {
            first_exc = exc;
            first_th = th;
        }
    }
    self->excitation = first_exc;
    self->theta_ls = first_th;
    return 0;
}

/* The shared body of update and update_shapes; phis[s] for each shape. */
static int push(Estimator *self, double slip, const double *phis, double bu, double bu_unc)
{
    if (self->has_prev) {
        if (self->dt == 0.0) {
            PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
            return -1;
        }
        const double a = self->alpha;
        const double b1 = 1.0 - a;
        const double y = (slip - self->slip_prev) / self->dt - 0.5 * (bu + self->bu_prev);
        const double zf = a * self->zf + b1 * y;
        const double uf = a * self->uf + b1 * 0.5 * (bu_unc + self->unc_prev);
        self->zf = zf;
        self->uf = uf;
        const int i = self->idx, n = self->n;
        for (int s = 0; s < self->k; s++) {
            const double zeta = a * self->zetaf[s] + b1 * 0.5 * (phis[s] + self->phi_prev[s]);
            self->zetaf[s] = zeta;
            const double zz = zeta * zeta;
            const double zy = zeta * zf;
            const double zu = (zeta >= 0.0 ? zeta : -zeta) * uf;
            double *rz = self->zz + s * n, *ry = self->zy + s * n, *ru = self->zu + s * n;
            self->sum_zz[s] += zz - rz[i];
            self->sum_zy[s] += zy - ry[i];
            self->sum_zu[s] += zu - ru[i];
            rz[i] = zz;
            ry[i] = zy;
            ru[i] = zu;
        }
        const double yy = zf * zf;
        self->sum_yy += yy - self->yy[i];
        self->yy[i] = yy;
        self->idx = i + 1 == n ? 0 : i + 1;
        if (self->count < n)
            self->count += 1;
        self->pushes += 1;
        if (self->pushes >= RESUM_EVERY)
            resum(self);
        if (fit(self) < 0)
            return -1;
    }
    self->has_prev = 1;
    self->slip_prev = slip;
    self->bu_prev = bu;
    self->unc_prev = bu_unc;
    for (int s = 0; s < self->k; s++)
        self->phi_prev[s] = phis[s];
    return 0;
}

static int check_call(Estimator *self, Py_ssize_t nargs, const char *name)
{
    if (nargs < 3 || nargs > 4) {
        PyErr_Format(PyExc_TypeError, "%s() takes 3 or 4 arguments, got %zd", name, nargs);
        return -1;
    }
    return (self->mem == NULL || !lists_intact(self)) ? -1 : 0;
}

/* update(slip, phi, bu, bu_unc=0.0): one shape's regressor */
static PyObject *est_update(Estimator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_call(self, nargs, "update") < 0)
        return NULL;
    double v[4] = {0.0, 0.0, 0.0, 0.0};
    for (Py_ssize_t i = 0; i < nargs; i++)
        if (as_double(args[i], &v[i]) < 0)
            return NULL;
    if (self->k != 1) {  /* the Python estimator fails on this too (IndexError), after moving its filters */
        PyErr_SetString(PyExc_ValueError, "update(): the estimator has several shapes; use update_shapes()");
        return NULL;
    }
    if (push(self, v[0], &v[1], v[2], v[3]) < 0)
        return NULL;
    Py_RETURN_NONE;
}

/* update_shapes(slip, phis, bu, bu_unc=0.0): phis[s] for each shape */
static PyObject *est_update_shapes(Estimator *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (check_call(self, nargs, "update_shapes") < 0)
        return NULL;
    double phis[64];
    PyObject *seq = PySequence_Fast(args[1], "update_shapes(): phis must be a sequence");
    if (seq == NULL)
        return NULL;
    if (PySequence_Fast_GET_SIZE(seq) < self->k) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return NULL;
    }
    for (int s = 0; s < self->k; s++) {
        if (as_double(PySequence_Fast_GET_ITEM(seq, s), &phis[s]) < 0) {
            Py_DECREF(seq);
            return NULL;
        }
    }
    Py_DECREF(seq);
    double slip, bu, bu_unc = 0.0;
    if (as_double(args[0], &slip) < 0 || as_double(args[2], &bu) < 0 || (nargs == 4 && as_double(args[3], &bu_unc) < 0))
        return NULL;
    if (push(self, slip, phis, bu, bu_unc) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *est_reset(Estimator *self, PyObject *Py_UNUSED(ignored))
{
    if (self->mem == NULL || !lists_intact(self) || do_reset(self) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *est_gap(Estimator *self, PyObject *Py_UNUSED(ignored))
{
    self->has_prev = 0;
    Py_RETURN_NONE;
}

static PyObject *est_window_full(Estimator *self, void *Py_UNUSED(closure))
{
    return PyBool_FromLong(self->mem != NULL && self->count == self->n);
}

static PyMethodDef est_methods[] = {
    {"update", (PyCFunction)(void (*)(void))est_update, METH_FASTCALL,
     PyDoc_STR("update(slip, phi, bu, bu_unc=0.0): add this period's sample (one shape).")},
    {"update_shapes", (PyCFunction)(void (*)(void))est_update_shapes, METH_FASTCALL,
     PyDoc_STR("update_shapes(slip, phis, bu, bu_unc=0.0): add this period's sample, phis[s] per shape.")},
    {"reset", (PyCFunction)est_reset, METH_NOARGS, PyDoc_STR("Forget all data (filters at rest, empty window).")},
    {"gap", (PyCFunction)est_gap, METH_NOARGS, PyDoc_STR("Samples were lost: the next one starts a new difference.")},
    {NULL}
};

static PyMemberDef est_members[] = {
    {"excitation", T_DOUBLE, offsetof(Estimator, excitation), 0, "W of shape 0, 1/s"},
    {"theta_ls", T_DOUBLE, offsetof(Estimator, theta_ls), 0, "LS estimate of shape 0 (NaN until excited)"},
    {"theta_all", T_OBJECT_EX, offsetof(Estimator, theta_all), READONLY, "LS estimate per shape"},
    {"resid_all", T_OBJECT_EX, offsetof(Estimator, resid_all), READONLY, "R_s per shape"},
    {"bias_all", T_OBJECT_EX, offsetof(Estimator, bias_all), READONLY, "bias bound per shape"},
    {"exc_all", T_OBJECT_EX, offsetof(Estimator, exc_all), READONLY, "W_s per shape"},
    {"_n", T_INT, offsetof(Estimator, n), READONLY, "window samples"},
    {"_k", T_INT, offsetof(Estimator, k), READONLY, "shapes"},
    {"_count", T_INT, offsetof(Estimator, count), READONLY, "samples in the window"},
    {"_pushes", T_INT, offsetof(Estimator, pushes), READONLY, "pushes since the sums were rebuilt"},
    {"_slip_prev", T_DOUBLE, offsetof(Estimator, slip_prev), READONLY, "slip of the last sample"},
    {NULL}
};

static PyGetSetDef est_getset[] = {
    {"window_full", (getter)est_window_full, NULL, "True once T worth of samples has been collected", NULL},
    {NULL}
};

static PyTypeObject EstimatorType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.core._native.estimator_kernel.ParameterErrorEstimatorCore",
    .tp_doc = PyDoc_STR("Filtered regressors and windowed least squares (eqs. 37-40), compiled."),
    .tp_basicsize = sizeof(Estimator),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)est_init,
    .tp_dealloc = (destructor)est_dealloc,
    .tp_methods = est_methods,
    .tp_members = est_members,
    .tp_getset = est_getset,
};

/* ------------------------------------------------------------------ the C API (estimator_api.h) */

static int api_update(PyObject *obj, double slip, double phi, double bu, double bu_unc)
{
    Estimator *self = (Estimator *)obj;
    if (self->mem == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "estimator: not initialised");
        return -1;
    }
    if (!lists_intact(self))
        return -1;
    if (self->k != 1) {
        PyErr_SetString(PyExc_ValueError, "update(): the estimator has several shapes; use update_shapes()");
        return -1;
    }
    return push(self, slip, &phi, bu, bu_unc) < 0 ? -1 : 0;
}

static int api_window_full(PyObject *obj)
{
    Estimator *self = (Estimator *)obj;
    return self->mem != NULL && self->count == self->n;
}

static int api_results(PyObject *obj, double *theta, double *resid, double *bias, double *excitation)
{
    Estimator *self = (Estimator *)obj;
    if (self->mem == NULL || !lists_intact(self)) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_RuntimeError, "estimator: not initialised");
        return -1;
    }
    if (self->k < 1) {
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return -1;
    }
    if (as_double(PyList_GET_ITEM(self->theta_all, 0), theta) < 0
            || as_double(PyList_GET_ITEM(self->resid_all, 0), resid) < 0
            || as_double(PyList_GET_ITEM(self->bias_all, 0), bias) < 0)
        return -1;
    *excitation = self->excitation;
    return 0;
}

static EstimatorApi estimator_api = {&EstimatorType, api_update, api_window_full, api_results};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.core._native.estimator_kernel",
    .m_doc = PyDoc_STR("The ACM estimator's update, compiled from the same operations as the Python estimator."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_estimator_kernel(void)
{
    if (PyType_Ready(&EstimatorType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&EstimatorType);
    if (PyModule_AddObject(mod, "ParameterErrorEstimatorCore", (PyObject *)&EstimatorType) < 0
            || PyModule_AddIntConstant(mod, "RESUM_EVERY", RESUM_EVERY) < 0) {
        Py_DECREF(&EstimatorType);
        Py_DECREF(mod);
        return NULL;
    }
    PyObject *cap = PyCapsule_New(&estimator_api, ESTIMATOR_API_CAPSULE, NULL);
    if (cap == NULL || PyModule_AddObject(mod, "_C_API", cap) < 0) {
        Py_XDECREF(cap);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
