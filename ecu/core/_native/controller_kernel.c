/* One period of the ABS slip controller in C: ecu.core.controller.PyAbsController.update for one regressor shape
 * (ACS, and ACM with slip_target = "fixed": the paper's controller), operation for operation (in Python that
 * update is ~640 of the ECU's ~1900 bytecodes a cycle). With slip_target = "peak" the update is the Python one.
 *
 * Bit-identity with the Python controller is by construction and is tested (tests/test_controller_kernel.py):
 *   - every Python float operation is one IEEE-754 double operation here, in the same order and association
 *     (Python's a * b * c is (a * b) * c; -x * y is (-x) * y);
 *   - contraction into fused multiply-adds is off (-ffp-contract=off in setup.py and the pragma below);
 *   - atan, sin and sqrt are the C library's, the functions CPython's math module calls;
 *   - where the Python code would raise (a division by zero, sin of an infinity), this raises the same error.
 *
 * The state is the object's: the scalars are C members (the Python code reads and writes them by the same names),
 * the lists it shares with the Python code (v_est, the actuator model's delay line and lags) are updated in place.
 * The estimator is called through its methods (the compiled one, _native/estimator_kernel.c, or the Python one).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>

#include "controller_api.h"
#include "estimator_api.h"
#include "api_guard.h"
#include "py_items.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

typedef struct {
    PyObject_HEAD
    /* published state (AbsController's documented attributes) */
    double theta_hat, mu_hat, slip_target, switch_delta_v, slip, error, phi, u_a, u_s;
    double torque_cmd_nm, torque_est_nm, torque_unc_nm, theta_ls, ls_spread, ls_bias;
    int active_model, shape, switched_to, rejected_inputs;
    char clipped, ls_trusted;
    PyObject *mode, *v_est;
    /* configuration (set by PyAbsController.__init__) */
    double dt, l1, p, gamma, tmin, tmax, vc, dm, delta, exc_min, spread2_max, bias_max, ls_lo, ls_hi;
    double torque_max, beta, beta_slow, v_min, v_adapt, v_floor, fz, m, j, r;
    int dwell, d_nom, dwell_left, probe_left;
    char peak;
    PyObject *models, *shapes, *shape_targets, *phis, *cmd_hist, *lag, *estimator;
    PyObject *mode_active, *mode_passive;  /* EcuMode.ACTIVE / PASSIVE */
} Controller;

static PyObject *s_update, *s_gap, *s_window_full, *s_theta_all, *s_resid_all, *s_bias_all, *s_excitation;
static PyObject *s_reference_update;

#define D(name, field, doc) {name, T_DOUBLE, offsetof(Controller, field), 0, doc}
#define I(name, field, doc) {name, T_INT, offsetof(Controller, field), 0, doc}
#define B(name, field, doc) {name, T_BOOL, offsetof(Controller, field), 0, doc}
#define O(name, field, doc) {name, T_OBJECT_EX, offsetof(Controller, field), 0, doc}

static PyMemberDef ctrl_members[] = {
    D("theta_hat", theta_hat, NULL), D("mu_hat", mu_hat, NULL), D("slip_target", slip_target, NULL),
    D("switch_delta_v", switch_delta_v, NULL), D("slip", slip, NULL), D("error", error, NULL), D("phi", phi, NULL),
    D("u_a", u_a, NULL), D("u_s", u_s, NULL), D("torque_cmd_nm", torque_cmd_nm, NULL),
    D("torque_est_nm", torque_est_nm, NULL), D("torque_unc_nm", torque_unc_nm, NULL),
    D("theta_ls", theta_ls, NULL), D("ls_spread", ls_spread, NULL), D("ls_bias", ls_bias, NULL),
    I("active_model", active_model, NULL), I("shape", shape, NULL), I("switched_to", switched_to, NULL),
    I("rejected_inputs", rejected_inputs, NULL), B("clipped", clipped, NULL), B("ls_trusted", ls_trusted, NULL),
    O("mode", mode, NULL), O("v_est", v_est, NULL),
    D("_dt", dt, NULL), D("_l1", l1, NULL), D("_p", p, NULL), D("_gamma", gamma, NULL), D("_tmin", tmin, NULL),
    D("_tmax", tmax, NULL), D("_vc", vc, NULL), D("_dm", dm, NULL), D("_delta", delta, NULL),
    D("_exc_min", exc_min, NULL), D("_spread2_max", spread2_max, NULL), D("_bias_max", bias_max, NULL),
    D("_ls_lo", ls_lo, NULL), D("_ls_hi", ls_hi, NULL), D("_torque_max", torque_max, NULL), D("_beta", beta, NULL),
    D("_beta_slow", beta_slow, NULL),
    D("_v_min", v_min, NULL), D("_v_adapt", v_adapt, NULL), D("_v_floor", v_floor, NULL), D("_fz", fz, NULL),
    D("_m", m, NULL), D("_j", j, NULL), D("_r", r, NULL),
    I("_dwell", dwell, NULL), I("_d_nom", d_nom, NULL), I("_dwell_left", dwell_left, NULL),
    I("_probe_left", probe_left, NULL), B("_peak", peak, NULL),
    O("_models", models, NULL), O("_shapes", shapes, NULL), O("_shape_targets", shape_targets, NULL),
    O("_phis", phis, NULL), O("_cmd_hist", cmd_hist, NULL), O("_lag", lag, NULL),
    {"_estimator", T_OBJECT, offsetof(Controller, estimator), 0, "the estimator, or None (ACS)"},
    O("_mode_active", mode_active, NULL), O("_mode_passive", mode_passive, NULL),
    {NULL}
};

static int ctrl_traverse(Controller *self, visitproc visit, void *arg)
{
    Py_VISIT(self->mode);
    Py_VISIT(self->v_est);
    Py_VISIT(self->models);
    Py_VISIT(self->shapes);
    Py_VISIT(self->shape_targets);
    Py_VISIT(self->phis);
    Py_VISIT(self->cmd_hist);
    Py_VISIT(self->lag);
    Py_VISIT(self->estimator);
    Py_VISIT(self->mode_active);
    Py_VISIT(self->mode_passive);
    return 0;
}

static int ctrl_clear(Controller *self)
{
    Py_CLEAR(self->mode);
    Py_CLEAR(self->v_est);
    Py_CLEAR(self->models);
    Py_CLEAR(self->shapes);
    Py_CLEAR(self->shape_targets);
    Py_CLEAR(self->phis);
    Py_CLEAR(self->cmd_hist);
    Py_CLEAR(self->lag);
    Py_CLEAR(self->estimator);
    Py_CLEAR(self->mode_active);
    Py_CLEAR(self->mode_passive);
    return 0;
}

static void ctrl_dealloc(Controller *self)
{
    PyObject_GC_UnTrack(self);
    ctrl_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ------------------------------------------------------------------ helpers */

static int zero_division(void)
{
    PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
    return -1;
}

static int set_mode(Controller *self, PyObject *mode)
{
    Py_INCREF(mode);
    Py_XSETREF(self->mode, mode);
    return 0;
}

static int check_state(Controller *self)
{
    if (self->v_est == NULL || !PyList_CheckExact(self->v_est) || self->cmd_hist == NULL
            || !PyList_CheckExact(self->cmd_hist) || self->lag == NULL || !PyList_CheckExact(self->lag)
            || (PyList_GET_SIZE(self->lag) != PyList_GET_SIZE(self->cmd_hist)
                && PyList_GET_SIZE(self->lag) != 2 * PyList_GET_SIZE(self->cmd_hist))
            || PyList_GET_SIZE(self->cmd_hist) < 1
            || self->d_nom < 0 || self->d_nom >= PyList_GET_SIZE(self->lag)
            || self->models == NULL || !PyTuple_CheckExact(self->models)
            || PyList_GET_SIZE(self->v_est) != 1 + PyTuple_GET_SIZE(self->models)
            || self->shapes == NULL || !PyTuple_CheckExact(self->shapes) || PyTuple_GET_SIZE(self->shapes) < 1
            || !PyTuple_CheckExact(PyTuple_GET_ITEM(self->shapes, 0))
            || PyTuple_GET_SIZE(PyTuple_GET_ITEM(self->shapes, 0)) != 3
            || self->phis == NULL || !PyList_CheckExact(self->phis) || PyList_GET_SIZE(self->phis) < 1
            || self->shape_targets == NULL || !PyTuple_CheckExact(self->shape_targets)
            || self->mode_active == NULL || self->mode_passive == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "AbsController: its state lists, tuples or modes are not as built");
        return -1;
    }
    return 0;
}

/* The compiled estimator's C API, when its module is built: an estimator that is a ParameterErrorEstimatorCore
 * whose update and results no subclass or instance overrides (api_guard.h) is called on doubles; any other through
 * its Python methods and attributes. Both give the same values. */
static const EstimatorApi *est_api;
static ApiGuard est_guard = {
    .capsule = ESTIMATOR_API_CAPSULE,
    .names = {"update", "window_full", "theta_all", "resid_all", "bias_all", "excitation"},
};

static PyObject *call_est(Controller *self, PyObject *name)
{
    PyObject *args[1] = {self->estimator};
    return PyObject_VectorcallMethod(name, args, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

/* PyAbsController._actuator_model: returns the nominal torque, sets torque_unc_nm. */
static int actuator_model(Controller *self, double *t_est)
{
    PyObject *hist = self->cmd_hist, *lag = self->lag;
    const Py_ssize_t n = PyList_GET_SIZE(hist);
    PyObject *cmd = PyFloat_FromDouble(self->torque_cmd_nm);
    if (cmd == NULL)
        return -1;
    /* hist.pop(); hist.insert(0, torque_cmd_nm) */
    PyObject **items = ((PyListObject *)hist)->ob_item;
    PyObject *last = items[n - 1];
    memmove(items + 1, items, (size_t)(n - 1) * sizeof(PyObject *));
    items[0] = cmd;
    Py_DECREF(last);
    const double beta = self->beta;
    double h, l;
    if (item_double(hist, 0, &h) < 0 || item_double(lag, 0, &l) < 0)
        return -1;
    double t = l + beta * (h - l);
    if (put_double(lag, 0, t) < 0)
        return -1;
    double lo = t, hi = t;
    for (Py_ssize_t d = 1; d < n; d++) {
        if (item_double(hist, d, &h) < 0 || item_double(lag, d, &l) < 0)
            return -1;
        t = l + beta * (h - l);
        if (put_double(lag, d, t) < 0)
            return -1;
        if (t < lo)
            lo = t;
        else if (t > hi)
            hi = t;
    }
    if (PyList_GET_SIZE(lag) > n) {  /* the slowest lag (actuator_tau_max_s), every delay too */
        const double beta_slow = self->beta_slow;
        for (Py_ssize_t d = 0; d < n; d++) {
            if (item_double(hist, d, &h) < 0 || item_double(lag, n + d, &l) < 0)
                return -1;
            t = l + beta_slow * (h - l);
            if (put_double(lag, n + d, t) < 0)
                return -1;
            if (t < lo)
                lo = t;
            else if (t > hi)
                hi = t;
        }
    }
    self->torque_unc_nm = hi - lo;
    return item_double(lag, self->d_nom, t_est);
}

static int fill_nan(PyObject *list)
{
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(list); i++)
        if (put_double(list, i, Py_NAN) < 0)
            return -1;
    return 0;
}

static PyObject *est_list_item0(PyObject *est, PyObject *name, double *out)
{
    PyObject *list = PyObject_GetAttr(est, name);
    if (list == NULL)
        return NULL;
    if (!PyList_Check(list) || PyList_GET_SIZE(list) < 1) {
        Py_DECREF(list);
        PyErr_SetString(PyExc_IndexError, "list index out of range");
        return NULL;
    }
    *out = PyFloat_AsDouble(PyList_GET_ITEM(list, 0));
    if (*out == -1.0 && PyErr_Occurred()) {
        Py_DECREF(list);
        return NULL;
    }
    return list;
}

/* PyAbsController._switching (probe/dwell bookkeeping, the window test) then _switching_one_shape. */
static int switching_one_shape(Controller *self, PyObject *est, int fast, int adapting, double e)
{
    if (self->dwell_left > 0)
        self->dwell_left -= 1;
    if (self->probe_left > 0) {
        self->probe_left -= 1;
        if (self->probe_left == 0) {
            if (self->shape < 0 || self->shape >= PyTuple_GET_SIZE(self->shape_targets)) {
                PyErr_SetString(PyExc_IndexError, "tuple index out of range");
                return -1;
            }
            if (item_double(self->shape_targets, self->shape, &self->slip_target) < 0)
                return -1;
        }
    }
    int full = 0;
    if (adapting && fast) {
        full = est_api->window_full(est);
    } else if (adapting) {
        PyObject *wf = PyObject_GetAttr(est, s_window_full);
        if (wf == NULL)
            return -1;
        full = PyObject_IsTrue(wf);
        Py_DECREF(wf);
        if (full < 0)
            return -1;
    }
    if (!(adapting && full)) {
        self->theta_ls = self->ls_spread = self->ls_bias = Py_NAN;
        self->ls_trusted = 0;
        return fill_nan(self->v_est);
    }
    double th, r, bias, exc = 0.0;
    if (fast) {
        if (est_api->results(est, &th, &r, &bias, &exc) < 0)
            return -1;
    } else {
        PyObject *l1 = est_list_item0(est, s_theta_all, &th);
        if (l1 == NULL)
            return -1;
        Py_DECREF(l1);
        PyObject *l2 = est_list_item0(est, s_resid_all, &r);
        if (l2 == NULL)
            return -1;
        Py_DECREF(l2);
        PyObject *l3 = est_list_item0(est, s_bias_all, &bias);
        if (l3 == NULL)
            return -1;
        Py_DECREF(l3);
    }
    self->theta_ls = th;
    if (r < 0.0) {  /* math.sqrt of a negative number */
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    self->ls_spread = sqrt(r);
    self->ls_bias = bias;
    PyObject *v_est = self->v_est;
    if (self->gamma == 0.0)
        return zero_division();
    const double k = 0.5 / self->gamma;
    const double vr = 0.5 * self->p * e * e + k * r;
    double d = th - self->theta_hat;
    const double v0 = vr + k * d * d;
    if (put_double(v_est, 0, v0) < 0)
        return -1;
    int best = 0;
    double best_v = 0.0;
    const Py_ssize_t nm = PyTuple_GET_SIZE(self->models);
    for (Py_ssize_t i = 1; i <= nm; i++) {
        double mu;
        if (item_double(self->models, i - 1, &mu) < 0)
            return -1;
        d = th - mu;
        const double v = vr + k * d * d;
        if (put_double(v_est, i, v) < 0)
            return -1;
        if (best == 0 || v < best_v) {
            best = (int)i;
            best_v = v;
        }
    }
    if (!fast && attr_double(est, s_excitation, &exc) < 0)
        return -1;
    const int trusted = exc >= self->exc_min && bias <= self->bias_max && self->ls_lo <= th && th <= self->ls_hi
                        && r <= self->spread2_max;
    self->ls_trusted = (char)trusted;
    if (trusted && self->dwell_left == 0 && best_v - v0 < -self->delta) {  /* _switch_to(best, best_v - v0) */
        self->switch_delta_v = best_v - v0;
        if (item_double(self->models, best - 1, &self->theta_hat) < 0)
            return -1;
        self->active_model = best;
        self->switched_to = best;
        self->dwell_left = self->dwell;
    }
    return 0;
}

/* update(wheel_speed_radps, vehicle_speed_mps, brake_demand_nm) -> torque command, N m */
/* The one-shape update on doubles (ctrl_update without its argument parsing): 0 with the command in *u_out, or
 * -1 with an exception set. */
static int ctrl_step(Controller *self, double w, double v, double demand, double *u_out)
{
    if (check_state(self) < 0)
        return -1;
    PyObject *est = (self->estimator != NULL && self->estimator != Py_None) ? self->estimator : NULL;
    if (!(w - w == 0.0 && v - v == 0.0 && demand - demand == 0.0)) {
        self->rejected_inputs += 1;
        if (est != NULL) {  /* sample_gap() */
            PyObject *res = call_est(self, s_gap);
            if (res == NULL)
                return -1;
            Py_DECREF(res);
        }
        double u = self->torque_cmd_nm;
        if (demand == demand && u > demand)
            u = demand > 0.0 ? demand : 0.0;
        *u_out = u;
        return 0;
    }
    const double r = self->r;
    const double v_den = v > self->v_floor ? v : self->v_floor;
    if (v_den == 0.0) {
        zero_division();
        return -1;
    }
    const double slip = (v - w * r) / v_den;
    self->slip = slip;
    double t_est;
    if (actuator_model(self, &t_est) < 0)
        return -1;
    self->torque_est_nm = t_est;
    double limit = demand < self->torque_max ? demand : self->torque_max;
    if (limit < 0.0)
        limit = 0.0;
    self->switched_to = 0;

    const double jw = self->j;
    if (jw * v_den == 0.0) {
        zero_division();
        return -1;
    }
    const double b = r / (jw * v_den);  /* input_gain */
    double sb, sc, se;
    PyObject *sh = PyTuple_GET_ITEM(self->shapes, 0);
    if (item_double(sh, 0, &sb) < 0 || item_double(sh, 1, &sc) < 0 || item_double(sh, 2, &se) < 0)
        return -1;
    const double bl = sb * slip;  /* mf_shape */
    const double ang = sc * atan(bl - se * (bl - atan(bl)));
    if (isinf(ang)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    const double g = sin(ang);
    if (self->m == 0.0 || jw == 0.0) {
        zero_division();
        return -1;
    }
    double phi = -(self->fz / v_den) * ((1.0 - slip) / self->m + r * r / jw) * g;  /* regressor */
    if (put_double(self->phis, 0, phi) < 0)
        return -1;
    self->phi = phi;
    const int fast = est != NULL ? api_guard_applies(&est_guard, est) : 0;
    if (fast < 0)
        return -1;
    if (fast) {
        if (est_api->update(est, slip, phi, b * t_est, b * self->torque_unc_nm) < 0)
            return -1;
    } else if (est != NULL) {
        PyObject *a[5] = {est, PyFloat_FromDouble(slip), PyFloat_FromDouble(phi), PyFloat_FromDouble(b * t_est),
                          PyFloat_FromDouble(b * self->torque_unc_nm)};
        PyObject *res = NULL;
        if (a[1] != NULL && a[2] != NULL && a[3] != NULL && a[4] != NULL)
            res = PyObject_VectorcallMethod(s_update, a, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        for (int i = 1; i < 5; i++)
            Py_XDECREF(a[i]);
        if (res == NULL)
            return -1;
        Py_DECREF(res);
    }
    if (v < self->v_min || limit <= 0.0) {
        set_mode(self, self->mode_passive);
        self->mu_hat = self->theta_hat;
        self->error = 0.0;
        self->u_a = self->u_s = 0.0;
        self->torque_cmd_nm = limit;
        *u_out = limit;
        return 0;
    }
    set_mode(self, self->mode_active);
    const int adapting = v >= self->v_adapt;
    if (est != NULL) {
        if (switching_one_shape(self, est, fast, adapting, self->slip_target - slip) < 0)
            return -1;
        phi = self->phi;
    }
    const double e = self->slip_target - slip;
    self->error = e;
    const double theta = self->theta_hat;
    self->mu_hat = theta;
    if (b == 0.0) {
        zero_division();
        return -1;
    }
    const double u_a = (-phi * theta + self->l1 * e) / b;  /* adaptive_control */
    double u_s = 0.0;  /* supervisory_control */
    if (!(0.5 * self->p * e * e <= self->vc)) {
        const double magnitude = fabs(u_a) + (fabs(phi) * self->tmax + fabs(self->l1 * e) + self->dm) / b;
        u_s = e >= 0.0 ? magnitude : -magnitude;
    }
    self->u_a = u_a;
    self->u_s = u_s;
    double u = u_a + u_s;
    int clipped = 1;
    if (u < 0.0)
        u = 0.0;
    else if (u > limit)
        u = limit;
    else if (u == u)
        clipped = 0;
    else {  /* non-finite law: hold the last command, within [0, limit] */
        u = self->torque_cmd_nm;
        if (u > limit)
            u = limit;
        else if (!(u >= 0.0))
            u = 0.0;
    }
    self->torque_cmd_nm = u;
    self->clipped = (char)clipped;
    if (adapting && !clipped) {  /* project(theta, adaptation_rate(e, phi, p, gamma), dt, tmin, tmax) */
        const double rate = -self->gamma * self->p * e * phi;
        double th = theta + self->dt * rate;
        if (th > self->tmax)
            th = self->tmax;
        else if (th < self->tmin)
            th = self->tmin;
        self->theta_hat = th;
    }
    *u_out = u;
    return 0;
}


static PyObject *ctrl_update(Controller *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "update() takes 3 arguments (wheel_speed_radps, vehicle_speed_mps, "
                     "brake_demand_nm), got %zd", nargs);
        return NULL;
    }
    if (self->peak) {  /* several regressor shapes: the Python update */
        PyObject *call[4] = {(PyObject *)self, args[0], args[1], args[2]};
        return PyObject_VectorcallMethod(s_reference_update, call, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    }
    double in[3];
    for (int i = 0; i < 3; i++) {
        in[i] = PyFloat_AsDouble(args[i]);
        if (in[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double u;
    if (ctrl_step(self, in[0], in[1], in[2], &u) < 0)
        return NULL;
    return PyFloat_FromDouble(u);
}

/* trace_row(buffer, offset, time_s, n_v): the row ecu.measurement.EcuTrace.record packs with struct "=<n>d" (the
 * columns of ecu.measurement.ecu_columns + STREAM_EXTRA), written at byte ``offset`` of the writable ``buffer``
 * straight from the state: time_s, slip, mu_hat, theta_ls, v_est (n_v values), active_model, torque_cmd_nm, u_a,
 * u_s, mode, slip_target, shape, ls_trusted (1.0 / 0.0), ls_spread, ls_bias, torque_est_nm, switched_to and
 * switch_delta_v (0.0 without a switch). Each value is the double struct's "d" makes of the same attribute (an
 * int converts exactly). Returns switched_to, or -1 with nothing written when v_est does not hold n_v values
 * (the caller then packs its own row). */
static PyObject *ctrl_trace_row(Controller *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "trace_row(buffer, offset, time_s, n_v) takes 4 arguments");
        return NULL;
    }
    const Py_ssize_t offset = PyLong_AsSsize_t(args[1]);
    if (offset == -1 && PyErr_Occurred())
        return NULL;
    const double time_s = PyFloat_AsDouble(args[2]);
    if (time_s == -1.0 && PyErr_Occurred())
        return NULL;
    const Py_ssize_t n_v = PyLong_AsSsize_t(args[3]);
    if (n_v == -1 && PyErr_Occurred())
        return NULL;
    PyObject *ve = self->v_est;
    if (ve == NULL || !PyList_Check(ve) || PyList_GET_SIZE(ve) != n_v)
        return PyLong_FromLong(-1);
    const Py_ssize_t ncol = 4 + n_v + 13;
    double row[4 + 64 + 13];
    if (n_v > 64)
        return PyLong_FromLong(-1);
    Py_ssize_t c = 0;
    row[c++] = time_s;
    row[c++] = self->slip;
    row[c++] = self->mu_hat;
    row[c++] = self->theta_ls;
    for (Py_ssize_t i = 0; i < n_v; i++) {
        const double v = PyFloat_AsDouble(PyList_GET_ITEM(ve, i));
        if (v == -1.0 && PyErr_Occurred())
            return NULL;
        row[c++] = v;
    }
    if (self->mode == NULL) {
        PyErr_SetString(PyExc_AttributeError, "mode");
        return NULL;
    }
    const double mode = PyFloat_AsDouble(self->mode);
    if (mode == -1.0 && PyErr_Occurred())
        return NULL;
    const int to = self->switched_to;
    row[c++] = (double)self->active_model;
    row[c++] = self->torque_cmd_nm;
    row[c++] = self->u_a;
    row[c++] = self->u_s;
    row[c++] = mode;
    row[c++] = self->slip_target;
    row[c++] = (double)self->shape;
    row[c++] = self->ls_trusted ? 1.0 : 0.0;
    row[c++] = self->ls_spread;
    row[c++] = self->ls_bias;
    row[c++] = self->torque_est_nm;
    row[c++] = (double)to;
    row[c++] = to ? self->switch_delta_v : 0.0;
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_WRITABLE) < 0)
        return NULL;
    if (offset < 0 || offset > view.len - (Py_ssize_t)(ncol * sizeof(double))) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "trace_row: the row does not fit the buffer at that offset");
        return NULL;
    }
    memcpy((char *)view.buf + offset, row, (size_t)ncol * sizeof(double));
    PyBuffer_Release(&view);
    return PyLong_FromLong(to);
}

static PyMethodDef ctrl_methods[] = {
    {"trace_row", (PyCFunction)(void (*)(void))ctrl_trace_row, METH_FASTCALL,
     PyDoc_STR("trace_row(buffer, offset, time_s, n_v): the ECU trace's row of this state written into buffer at "
               "offset (ecu.measurement.EcuTrace.record); returns switched_to, or -1 if v_est has not n_v values.")},
    {"update", (PyCFunction)(void (*)(void))ctrl_update, METH_FASTCALL,
     PyDoc_STR("update(wheel_speed_radps, vehicle_speed_mps, brake_demand_nm): one control period; returns the "
               "brake torque command in N m (see PyAbsController.update, to which it is bit-identical).")},
    {NULL}
};

static PyTypeObject ControllerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.core._native.controller_kernel.AbsControllerCore",
    .tp_doc = PyDoc_STR("State and one-shape period update of the ABS slip controller, compiled."),
    .tp_basicsize = sizeof(Controller),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)ctrl_dealloc,
    .tp_traverse = (traverseproc)ctrl_traverse,
    .tp_clear = (inquiry)ctrl_clear,
    .tp_methods = ctrl_methods,
    .tp_members = ctrl_members,
};

/* ------------------------------------------------------------------ the C API (controller_api.h) */

static int api_update(PyObject *obj, double w, double v, double demand, double *u_out)
{
    Controller *self = (Controller *)obj;
    if (!self->peak)
        return ctrl_step(self, w, v, demand, u_out);
    /* several regressor shapes: the Python update, as ctrl_update calls it */
    PyObject *a1 = PyFloat_FromDouble(w), *a2 = PyFloat_FromDouble(v), *a3 = PyFloat_FromDouble(demand);
    PyObject *res = NULL;
    if (a1 != NULL && a2 != NULL && a3 != NULL) {
        PyObject *call[4] = {obj, a1, a2, a3};
        res = PyObject_VectorcallMethod(s_reference_update, call, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    }
    Py_XDECREF(a1);
    Py_XDECREF(a2);
    Py_XDECREF(a3);
    if (res == NULL)
        return -1;
    *u_out = PyFloat_AsDouble(res);
    Py_DECREF(res);
    return (*u_out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static void api_outputs(PyObject *obj, double *slip, double *mu_hat, int *active_model, int *switched_to)
{
    Controller *self = (Controller *)obj;
    *slip = self->slip;
    *mu_hat = self->mu_hat;
    *active_model = self->active_model;
    *switched_to = self->switched_to;
}

static void api_set_slip_target(PyObject *obj, double slip_target)
{
    ((Controller *)obj)->slip_target = slip_target;
}

static ControllerApi controller_api = {&ControllerType, api_update, api_outputs, api_set_slip_target};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.core._native.controller_kernel",
    .m_doc = PyDoc_STR("The ABS controller's one-shape update, compiled from the same operations as the Python one."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_controller_kernel(void)
{
    if (!(s_update = PyUnicode_InternFromString("update")) || !(s_gap = PyUnicode_InternFromString("gap"))
            || !(s_window_full = PyUnicode_InternFromString("window_full"))
            || !(s_theta_all = PyUnicode_InternFromString("theta_all"))
            || !(s_resid_all = PyUnicode_InternFromString("resid_all"))
            || !(s_bias_all = PyUnicode_InternFromString("bias_all"))
            || !(s_excitation = PyUnicode_InternFromString("excitation"))
            || !(s_reference_update = PyUnicode_InternFromString("_reference_update")))
        return NULL;
    if (API_GUARD_IMPORT(est_guard, EstimatorApi, est_api) < 0)
        return NULL;
    if (PyType_Ready(&ControllerType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&ControllerType);
    if (PyModule_AddObject(mod, "AbsControllerCore", (PyObject *)&ControllerType) < 0) {
        Py_DECREF(&ControllerType);
        Py_DECREF(mod);
        return NULL;
    }
    PyObject *cap = PyCapsule_New(&controller_api, CONTROLLER_API_CAPSULE, NULL);
    if (cap == NULL || PyModule_AddObject(mod, "_C_API", cap) < 0) {
        Py_XDECREF(cap);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
