/* One period of the four-channel ABS logic in C: ecu.core.four_channel.PyFourChannelAbs.update (with _ebd and _floor),
 * operation for operation. What it calls stays what it is: each wheel's core (AbsController, compiled or not),
 * the reference speed (ReferenceSpeed) and the peak seeking (PeakSeek) are called through their methods and
 * attributes, in the order the Python update calls them.
 *
 * Bit-identity with the Python reference is by construction and is tested (tests/test_four_channel_kernel.py), as
 * for controller_kernel.c: every Python float operation is one IEEE-754 double operation here, in the same order
 * and association; contraction into fused multiply-adds is off (setup.py and the pragma below).
 *
 * The state is the object's: the scalars are C members (the Python code reads and writes them by the same names);
 * the per-wheel lists it shares with the Python code and the application (pressure_cmd_bar, slip, abs_active,
 * ...) are read at the start of a period and their changed items written back, ``_wheel_ok`` before the
 * reference speed reads it.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <string.h>

#include "controller_api.h"
#include "peak_seek_api.h"
#include "reference_api.h"
#include "api_guard.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

#define ZERO_SPEED_MPS 0.5
#define ZERO_REF_MPS 5.0
#define LOAD_SCALE_MIN 0.2
#define NOT_HELD 1e9

/* the per-wheel lists, in this order */
enum { L_OUT, L_SLIP, L_MU, L_MODEL, L_ACTIVE, L_FAULT, L_SWITCHES, L_LOAD, L_OK, L_MISSING, L_ZERO, L_RELEASE,
       L_CORE_P, L_HELD, L_HANDBACK, L_FLOOR_MEAN, L_FLOOR_N, L_FLOOR_OFF, N_LISTS };

typedef struct {
    PyObject_HEAD
    double dt, car_r, decel_max, fz_shift, fz_nom, core_r, ax_max, abs_min_v, yaw_min_v, idle, lost_frac;
    double anchor_frac, anchor_inertia, yaw_step, lead_max, ebd_dump, ebd_rise, handback_step, held_margin;
    double split_slip, split_ratio, split_low, gov_down, gov_up, ebd_limit, ax, ay, ebd_on, ebd_diff_dump;
    int release_n, timeout_n, inertial_timeout_n, zero_n, front, inertial_missing, cycle, prev_anchor, recover;
    double recover_lead, recover_slip, recover_cap, floor_v, floor_frac, floor_k, floor_slip;
    int floor_n_min;
    char split_on, inertial_fault, ebd_active, abs_warning_lamp, ebd_warning_lamp;
    PyObject *degraded, *mode, *cores, *reference, *seek, *gain, *fz_static, *thresholds, *switch_events;
    PyObject *lead, *gov, *degraded_members, *modes;
    PyObject *lists[N_LISTS];
} Abs4;

#define D(name, field) {name, T_DOUBLE, offsetof(Abs4, field), 0, NULL}
#define I(name, field) {name, T_INT, offsetof(Abs4, field), 0, NULL}
#define B(name, field) {name, T_BOOL, offsetof(Abs4, field), 0, NULL}
#define O(name, field) {name, T_OBJECT_EX, offsetof(Abs4, field), 0, NULL}
#define LI(k, name) {name, T_OBJECT_EX, offsetof(Abs4, lists) + (k) * sizeof(PyObject *), 0, NULL}

static PyMemberDef abs_members[] = {
    D("_dt", dt), D("_car_r", car_r), D("_decel_max", decel_max), D("_fz_shift_per_mps2", fz_shift),
    D("_fz_nom", fz_nom), D("_core_r", core_r), D("_ax_max", ax_max), D("_abs_min_v", abs_min_v),
    D("_yaw_min_v", yaw_min_v), D("_idle", idle), D("_lost_frac", lost_frac), D("_anchor_frac", anchor_frac),
    D("_anchor_inertia", anchor_inertia), D("_yaw_step", yaw_step), D("_lead_max", lead_max),
    D("_ebd_dump", ebd_dump), D("_ebd_rise", ebd_rise), D("_handback_step", handback_step),
    D("_held_margin", held_margin), D("_split_slip", split_slip), D("_split_ratio", split_ratio),
    D("_split_low", split_low), D("_gov_down", gov_down), D("_gov_up", gov_up), D("_ebd_limit", ebd_limit),
    D("_ax", ax), D("_ay", ay), D("_ebd_on", ebd_on), D("_ebd_diff_dump", ebd_diff_dump),
    I("_release_n", release_n), I("_timeout_n", timeout_n), I("_inertial_timeout_n", inertial_timeout_n),
    I("_zero_n", zero_n), I("_front", front), I("_inertial_missing", inertial_missing), I("cycle", cycle),
    I("_prev_anchor", prev_anchor), I("_recover", recover), D("_recover_lead", recover_lead),
    D("_recover_slip", recover_slip), D("_recover_cap", recover_cap), D("_floor_v", floor_v),
    D("_floor_frac", floor_frac), D("_floor_k", floor_k), D("_floor_slip", floor_slip),
    I("_floor_n_min", floor_n_min),
    B("_split_on", split_on), B("inertial_fault", inertial_fault), B("ebd_active", ebd_active),
    B("abs_warning_lamp", abs_warning_lamp), B("ebd_warning_lamp", ebd_warning_lamp),
    O("degraded", degraded), O("mode", mode), O("cores", cores), O("reference", reference), O("seek", seek),
    O("_gain", gain), O("_fz_static", fz_static), O("_thresholds", thresholds), O("switch_events", switch_events),
    O("_lead", lead), O("_gov", gov), O("_degraded_members", degraded_members), O("_modes", modes),
    LI(L_OUT, "pressure_cmd_bar"), LI(L_SLIP, "slip"), LI(L_MU, "mu_hat"), LI(L_MODEL, "active_model"),
    LI(L_ACTIVE, "abs_active"), LI(L_FAULT, "sensor_fault"), LI(L_SWITCHES, "switches"), LI(L_LOAD, "load_n"),
    LI(L_OK, "_wheel_ok"), LI(L_MISSING, "_missing"), LI(L_ZERO, "_zero_run"), LI(L_RELEASE, "_release_run"),
    LI(L_CORE_P, "_core_p"), LI(L_HELD, "_held"), LI(L_HANDBACK, "_handback"),
    LI(L_FLOOR_MEAN, "_floor_mean"), LI(L_FLOOR_N, "_floor_n"), LI(L_FLOOR_OFF, "_floor_off"),
    {NULL}
};

#define N_OBJS 13
static PyObject **abs_objs(Abs4 *self, int i)
{
    PyObject **all[N_OBJS] = {&self->degraded, &self->mode, &self->cores, &self->reference, &self->seek, &self->gain,
                              &self->fz_static, &self->thresholds, &self->switch_events, &self->lead, &self->gov,
                              &self->degraded_members, &self->modes};
    return all[i];
}

static int abs_traverse(Abs4 *self, visitproc visit, void *arg)
{
    for (int i = 0; i < N_OBJS; i++)
        Py_VISIT(*abs_objs(self, i));
    for (int i = 0; i < N_LISTS; i++)
        Py_VISIT(self->lists[i]);
    return 0;
}

static int abs_clear(Abs4 *self)
{
    for (int i = 0; i < N_OBJS; i++)
        Py_CLEAR(*abs_objs(self, i));
    for (int i = 0; i < N_LISTS; i++)
        Py_CLEAR(self->lists[i]);
    return 0;
}

static void abs_dealloc(Abs4 *self)
{
    PyObject_GC_UnTrack(self);
    abs_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ------------------------------------------------------------------ helpers */

static PyObject *s_update, *s_torque_unknown, *s_sample_gap, *s_slip, *s_mu_hat, *s_active_model, *s_switched_to;
static PyObject *s_slip_target, *s_speed_mps, *s_accel_mps2, *s_wheel_speed_mps, *s_wheel_accel_mps2;
static PyObject *s_anchor_wheel, *s_offset_mps2, *s_enabled, *s_on, *s_begin, *s_target, *s_record, *s_end;

static int as_double(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int item_double(PyObject *seq, Py_ssize_t i, double *out)  /* list, tuple or any sequence */
{
    if (PyList_CheckExact(seq))
        return as_double(PyList_GET_ITEM(seq, i), out);
    if (PyTuple_CheckExact(seq))
        return as_double(PyTuple_GET_ITEM(seq, i), out);
    PyObject *o = PySequence_GetItem(seq, i);
    if (o == NULL)
        return -1;
    int rc = as_double(o, out);
    Py_DECREF(o);
    return rc;
}

static int item_truth(PyObject *seq, Py_ssize_t i, int *out)
{
    PyObject *o;
    if (PyList_CheckExact(seq))
        o = PyList_GET_ITEM(seq, i);
    else if (PyTuple_CheckExact(seq))
        o = PyTuple_GET_ITEM(seq, i);
    else {
        o = PySequence_GetItem(seq, i);
        if (o == NULL)
            return -1;
        *out = PyObject_IsTrue(o);
        Py_DECREF(o);
        return *out < 0 ? -1 : 0;
    }
    *out = PyObject_IsTrue(o);
    return *out < 0 ? -1 : 0;
}

static int attr_double(PyObject *obj, PyObject *name, double *out)
{
    PyObject *o = PyObject_GetAttr(obj, name);
    if (o == NULL)
        return -1;
    int rc = as_double(o, out);
    Py_DECREF(o);
    return rc;
}

static int attr_long(PyObject *obj, PyObject *name, long *out)
{
    PyObject *o = PyObject_GetAttr(obj, name);
    if (o == NULL)
        return -1;
    *out = PyLong_AsLong(o);
    Py_DECREF(o);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static void list_set(PyObject *list, Py_ssize_t i, PyObject *o)  /* steals o */
{
    PyObject *old = PyList_GET_ITEM(list, i);
    PyList_SET_ITEM(list, i, o);
    Py_XDECREF(old);
}

static int put_double(PyObject *list, Py_ssize_t i, double x)
{
    PyObject *cur = PyList_GET_ITEM(list, i);
    if (PyFloat_CheckExact(cur)) {
        double was = PyFloat_AS_DOUBLE(cur);
        if (memcmp(&x, &was, sizeof x) == 0)
            return 0;
    }
    PyObject *f = PyFloat_FromDouble(x);
    if (f == NULL)
        return -1;
    list_set(list, i, f);
    return 0;
}

static int put_long(PyObject *list, Py_ssize_t i, long x)
{
    PyObject *cur = PyList_GET_ITEM(list, i);
    if (PyLong_CheckExact(cur)) {
        long was = PyLong_AsLong(cur);
        if (was == x && !PyErr_Occurred())
            return 0;
        PyErr_Clear();
    }
    PyObject *o = PyLong_FromLong(x);
    if (o == NULL)
        return -1;
    list_set(list, i, o);
    return 0;
}

static void put_bool(PyObject *list, Py_ssize_t i, int x)
{
    PyObject *b = x ? Py_True : Py_False;
    if (PyList_GET_ITEM(list, i) == b)
        return;
    Py_INCREF(b);
    list_set(list, i, b);
}

static PyObject *call0(PyObject *obj, PyObject *name)
{
    PyObject *args[1] = {obj};
    return PyObject_VectorcallMethod(name, args, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

/* The compiled controller's C API, when its module is built: a core that is an AbsControllerCore whose update and
 * outputs are the compiled ones (no subclass or instance overrides them; api_guard.h) is called on doubles and read
 * from its struct; any other core through its Python methods and attributes. Both give the same values. */
static const ControllerApi *ctrl_api;
static ApiGuard core_guard = {
    .capsule = CONTROLLER_API_CAPSULE,
    .names = {"update", "slip_target", "slip", "mu_hat", "active_model", "switched_to"},
};

/* The same for the peak seeking: a PeakSeekCore whose methods and flags no subclass or instance overrides. */
static const PeakSeekApi *seek_api;
static ApiGuard seek_guard = {
    .capsule = PEAK_SEEK_API_CAPSULE,
    .names = {"begin", "target", "record", "end", "enabled", "on"},
};

static int seek_flag(PyObject *pk, int fast, int which)  /* pk.enabled (0) or pk.on (1): 0/1, or -1 */
{
    if (fast)
        return seek_api->flag(pk, which);
    PyObject *o = PyObject_GetAttr(pk, which ? s_on : s_enabled);
    if (o == NULL)
        return -1;
    int t = PyObject_IsTrue(o);
    Py_DECREF(o);
    return t;
}

/* The same for the reference speed: a ReferenceSpeedCore whose update and published attributes are its own. */
static const ReferenceApi *ref_api;
static ApiGuard ref_guard = {
    .capsule = REFERENCE_API_CAPSULE,
    .names = {"update", "speed_mps", "accel_mps2", "offset_mps2", "anchor_wheel", "wheel_speed_mps",
              "wheel_accel_mps2"},
};

/* what one period works on: the lists' items */
typedef struct {
    double out[4], slip[4], load[4], core_p[4], held[4], handback[4], lead[2], gov[2], mu[4], floor_mean[4];
    long missing[4], zero[4], release[4], switches[4], floor_n[4];
    int active[4], fault[4], ok[4], floor_off[4];
} Period;

static int load_period(Abs4 *self, Period *P)
{
    PyObject **L = self->lists;
    for (Py_ssize_t i = 0; i < 4; i++) {
        int t;
        if (as_double(PyList_GET_ITEM(L[L_OUT], i), &P->out[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_SLIP], i), &P->slip[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_MU], i), &P->mu[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_LOAD], i), &P->load[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_CORE_P], i), &P->core_p[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_HELD], i), &P->held[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_HANDBACK], i), &P->handback[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_FLOOR_MEAN], i), &P->floor_mean[i]) < 0)
            return -1;
        P->missing[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_MISSING], i));
        P->zero[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_ZERO], i));
        P->release[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_RELEASE], i));
        P->switches[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_SWITCHES], i));
        P->floor_n[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_FLOOR_N], i));
        if (PyErr_Occurred())
            return -1;
        if ((t = PyObject_IsTrue(PyList_GET_ITEM(L[L_ACTIVE], i))) < 0)
            return -1;
        P->active[i] = t;
        if ((t = PyObject_IsTrue(PyList_GET_ITEM(L[L_FAULT], i))) < 0)
            return -1;
        P->fault[i] = t;
        if ((t = PyObject_IsTrue(PyList_GET_ITEM(L[L_OK], i))) < 0)
            return -1;
        P->ok[i] = t;
        if ((t = PyObject_IsTrue(PyList_GET_ITEM(L[L_FLOOR_OFF], i))) < 0)
            return -1;
        P->floor_off[i] = t;
    }
    for (Py_ssize_t i = 0; i < 2; i++)
        if (as_double(PyList_GET_ITEM(self->lead, i), &P->lead[i]) < 0
                || as_double(PyList_GET_ITEM(self->gov, i), &P->gov[i]) < 0)
            return -1;
    return 0;
}

/* everything but slip, mu_hat and active_model (written as the cores' objects in the wheel loop) and _wheel_ok
 * (written before the reference speed reads it) */
static int store_period(Abs4 *self, Period *P)
{
    PyObject **L = self->lists;
    for (Py_ssize_t i = 0; i < 4; i++) {
        put_bool(L[L_ACTIVE], i, P->active[i]);
        put_bool(L[L_FAULT], i, P->fault[i]);
        put_bool(L[L_FLOOR_OFF], i, P->floor_off[i]);
        if (put_double(L[L_OUT], i, P->out[i]) < 0 || put_double(L[L_LOAD], i, P->load[i]) < 0
                || put_double(L[L_CORE_P], i, P->core_p[i]) < 0 || put_double(L[L_HELD], i, P->held[i]) < 0
                || put_double(L[L_HANDBACK], i, P->handback[i]) < 0 || put_long(L[L_MISSING], i, P->missing[i]) < 0
                || put_long(L[L_ZERO], i, P->zero[i]) < 0 || put_long(L[L_RELEASE], i, P->release[i]) < 0
                || put_long(L[L_SWITCHES], i, P->switches[i]) < 0
                || put_double(L[L_FLOOR_MEAN], i, P->floor_mean[i]) < 0 || put_long(L[L_FLOOR_N], i, P->floor_n[i]) < 0)
            return -1;
    }
    for (Py_ssize_t i = 0; i < 2; i++)
        if (put_double(self->lead, i, P->lead[i]) < 0 || put_double(self->gov, i, P->gov[i]) < 0)
            return -1;
    return 0;
}

static int check_state(Abs4 *self)
{
    for (int i = 0; i < N_LISTS; i++)
        if (self->lists[i] == NULL || !PyList_CheckExact(self->lists[i]) || PyList_GET_SIZE(self->lists[i]) != 4)
            goto bad;
    if (self->lead == NULL || !PyList_CheckExact(self->lead) || PyList_GET_SIZE(self->lead) != 2
            || self->gov == NULL || !PyList_CheckExact(self->gov) || PyList_GET_SIZE(self->gov) != 2
            || self->cores == NULL || !PyList_CheckExact(self->cores) || PyList_GET_SIZE(self->cores) != 4
            || self->gain == NULL || !PyTuple_CheckExact(self->gain) || PyTuple_GET_SIZE(self->gain) != 4
            || self->fz_static == NULL || !PyTuple_CheckExact(self->fz_static)
            || PyTuple_GET_SIZE(self->fz_static) != 2
            || self->thresholds == NULL || !PyTuple_CheckExact(self->thresholds)
            || PyTuple_GET_SIZE(self->thresholds) != 5
            || self->degraded_members == NULL || !PyTuple_CheckExact(self->degraded_members)
            || PyTuple_GET_SIZE(self->degraded_members) != 4
            || self->modes == NULL || !PyTuple_CheckExact(self->modes) || PyTuple_GET_SIZE(self->modes) != 3
            || self->switch_events == NULL || !PyList_Check(self->switch_events)
            || self->reference == NULL || self->seek == NULL)
        goto bad;
    return 0;
bad:
    PyErr_SetString(PyExc_RuntimeError, "FourChannelAbs: its per-wheel lists, tuples or parts are not as built");
    return -1;
}

static void set_obj(PyObject **slot, PyObject *o)
{
    Py_INCREF(o);
    Py_XSETREF(*slot, o);
}

/* PyFourChannelAbs._ebd */
static void ebd(Abs4 *self, Period *P, double pedal)
{
    int n_f = 0;
    double s_f = 0.0;
    for (int i = 0; i < 2; i++)
        if (P->ok[i]) {
            s_f += P->slip[i];
            n_f += 1;
        }
    double s_r = -1.0;
    for (int i = 2; i < 4; i++)
        if (P->ok[i] && P->slip[i] > s_r)
            s_r = P->slip[i];
    if (n_f == 0 || s_r < -0.5) {
        self->ebd_active = 0;
        return;
    }
    double diff = s_r - s_f / (double)n_f;
    if (!self->ebd_active) {
        if (diff < self->ebd_on)
            return;
        self->ebd_active = 1;
        self->ebd_limit = P->out[2] < P->out[3] ? P->out[2] : P->out[3];
    }
    if (diff >= self->ebd_diff_dump) {
        self->ebd_limit -= self->ebd_dump;
        if (self->ebd_limit < 0.0)
            self->ebd_limit = 0.0;
    } else if (diff < self->ebd_on) {
        self->ebd_limit += self->ebd_rise;
        if (self->ebd_limit >= pedal) {
            self->ebd_active = 0;
            return;
        }
    }
    double lim = self->ebd_limit;
    if (P->out[2] > lim)
        P->out[2] = lim;
    if (P->out[3] > lim)
        P->out[3] = lim;
}

/* ------------------------------------------------------------------ update */

static PyObject *abs_update(Abs4 *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "update(wheel_speed_radps, wheel_valid, pedal_pressure_bar, accel_x_mps2, "
                        "accel_y_mps2, yaw_rate_radps, inertial_valid) takes 7 arguments");
        return NULL;
    }
    if (check_state(self) < 0)
        return NULL;
    PyObject *wheel_speed = args[0], *ref = self->reference, *pk = self->seek, **L = self->lists;
    double w_in[4], pedal_in, ax, ay, yaw;
    int valid[4];
    for (int i = 0; i < 4; i++)
        if (item_double(wheel_speed, i, &w_in[i]) < 0 || item_truth(args[1], i, &valid[i]) < 0)
            return NULL;
    if (as_double(args[2], &pedal_in) < 0 || as_double(args[3], &ax) < 0 || as_double(args[4], &ay) < 0
            || as_double(args[5], &yaw) < 0)
        return NULL;
    const int inertial_valid = PyObject_IsTrue(args[6]);
    if (inertial_valid < 0)
        return NULL;
    Period P;
    double wacc[4] = {0.0, 0.0, 0.0, 0.0};  /* the wheels' acceleration this period, for the low-speed floor */
    if (load_period(self, &P) < 0)
        return NULL;
    double gain[4], fz_static[2], th[5];
    for (int i = 0; i < 4; i++)
        if (as_double(PyTuple_GET_ITEM(self->gain, i), &gain[i]) < 0)
            return NULL;
    for (int i = 0; i < 2; i++)
        if (as_double(PyTuple_GET_ITEM(self->fz_static, i), &fz_static[i]) < 0)
            return NULL;
    for (int i = 0; i < 5; i++)
        if (as_double(PyTuple_GET_ITEM(self->thresholds, i), &th[i]) < 0)
            return NULL;

    self->cycle += 1;
    const double pedal = (pedal_in == pedal_in && pedal_in > 0.0) ? pedal_in : 0.0;
    const int braking = pedal > self->idle;
    /* 1. sensor supervision */
    const int fast_ref = api_guard_applies(&ref_guard, ref);
    if (fast_ref < 0)
        return NULL;
    RefState rs;
    double ref_speed;
    if (fast_ref) {
        ref_api->state(ref, &rs);
        ref_speed = rs.speed_mps;
    } else if (attr_double(ref, s_speed_mps, &ref_speed) < 0) {
        return NULL;
    }
    const int zero_check = !braking && ref_speed > ZERO_REF_MPS;
    for (int i = 0; i < 4; i++) {
        double w = w_in[i];
        if (valid[i] && w - w == 0.0 && w >= 0.0) {
            P.missing[i] = 0;
            if (zero_check && w * self->car_r < ZERO_SPEED_MPS) {
                P.zero[i] += 1;
                if (P.zero[i] > self->zero_n)
                    P.fault[i] = 1;
            } else if (P.zero[i]) {
                P.zero[i] = 0;
            }
            P.ok[i] = !P.fault[i];
        } else {
            P.missing[i] += 1;
            if (P.missing[i] > self->timeout_n)
                P.fault[i] = 1;
            P.ok[i] = 0;
        }
    }
    if (inertial_valid && ax - ax == 0.0 && ay - ay == 0.0 && -self->ax_max <= ax && ax <= self->ax_max
            && yaw - yaw == 0.0) {
        int n = self->inertial_missing + 1;
        if (n <= self->inertial_timeout_n && !self->inertial_fault) {
            const double corrected = ref_speed + 0.5 * (double)n * self->dt * (ax - self->ax);
            if (fast_ref) {
                ref_api->set_speed(ref, corrected);
            } else {
                PyObject *f = PyFloat_FromDouble(corrected);
                if (f == NULL)
                    return NULL;
                int rc = PyObject_SetAttr(ref, s_speed_mps, f);
                Py_DECREF(f);
                if (rc < 0)
                    return NULL;
            }
        }
        self->inertial_missing = 0;
        self->ax = ax;
        self->ay = ay;
    } else {
        self->inertial_missing += 1;
        if (self->inertial_missing > self->inertial_timeout_n)
            self->inertial_fault = 1;
    }
    const int inertial_ok = !self->inertial_fault;
    /* 2. degraded mode */
    const int f0 = P.fault[0], f1 = P.fault[1], f2 = P.fault[2], f3 = P.fault[3];
    const int lost = f0 + f1 + f2 + f3;
    int deg;
    if (lost == 0)
        deg = 0;
    else if (lost == 1)
        deg = 1;
    else if (!(f0 && f1) && !(f2 && f3))
        deg = 2;
    else
        deg = 3;
    set_obj(&self->degraded, PyTuple_GET_ITEM(self->degraded_members, deg));
    self->abs_warning_lamp = deg != 0;
    self->ebd_warning_lamp = deg == 3;
    /* 3. reference speed and dynamic loads */
    for (Py_ssize_t i = 0; i < 4; i++) {
        put_bool(L[L_OK], i, P.ok[i]);
        put_bool(L[L_FAULT], i, P.fault[i]);
    }
    const int abs_any = P.active[0] || P.active[1] || P.active[2] || P.active[3];
    PyObject *v_wheel = NULL, *w_acc = NULL, *result = NULL, *v_ref_o = NULL;
    double v_ref, a;
    long aw;
    if (fast_ref) {
        if (ref_api->update(ref, w_in, P.ok, self->ax, self->ay, inertial_ok, braking, abs_any, &v_ref) < 0)
            return NULL;
        if ((v_ref_o = PyFloat_FromDouble(v_ref)) == NULL)
            return NULL;
        ref_api->state(ref, &rs);
        a = rs.accel_mps2;
        aw = rs.anchor_wheel;
        v_wheel = rs.wheel_speed_mps;
        w_acc = rs.wheel_accel_mps2;
        Py_INCREF(v_wheel);
        Py_INCREF(w_acc);
    } else {
        PyObject *ax_o = PyFloat_FromDouble(self->ax), *ay_o = PyFloat_FromDouble(self->ay);
        if (ax_o == NULL || ay_o == NULL) {
            Py_XDECREF(ax_o);
            Py_XDECREF(ay_o);
            return NULL;
        }
        PyObject *rargs[8] = {ref, wheel_speed, L[L_OK], ax_o, ay_o, PyBool_FromLong(inertial_ok),
                              PyBool_FromLong(braking), PyBool_FromLong(abs_any)};
        v_ref_o = PyObject_VectorcallMethod(s_update, rargs, 8 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(ax_o);
        Py_DECREF(ay_o);
        Py_DECREF(rargs[5]);
        Py_DECREF(rargs[6]);
        Py_DECREF(rargs[7]);
        if (v_ref_o == NULL)
            return NULL;
        if (as_double(v_ref_o, &v_ref) < 0 || attr_double(ref, s_accel_mps2, &a) < 0
                || attr_long(ref, s_anchor_wheel, &aw) < 0)
            goto done;
        if (!(v_wheel = PyObject_GetAttr(ref, s_wheel_speed_mps))
                || !(w_acc = PyObject_GetAttr(ref, s_wheel_accel_mps2)))
            goto done;
    }
    if (a < -self->decel_max)
        a = -self->decel_max;
    else if (a > 0.0)
        a = 0.0;
    const double shift = self->fz_shift * a;
    const int regulate = deg <= 1 && braking && v_ref >= self->abs_min_v;
    const long pw = self->prev_anchor;
    if (pw >= 0 && pw != aw) {
        if (pw > 3) {
            PyErr_SetString(PyExc_IndexError, "FourChannelAbs: _prev_anchor is not a wheel");
            goto done;
        }
        PyObject *core = PyList_GET_ITEM(self->cores, pw);
        PyObject *r1 = call0(core, s_torque_unknown);
        if (r1 == NULL)
            goto done;
        Py_DECREF(r1);
        if ((r1 = call0(core, s_sample_gap)) == NULL)
            goto done;
        Py_DECREF(r1);
        if (pw >= 2) {
            self->recover = (int)pw;
            self->recover_cap = P.out[pw ^ 1];
        }
    }
    self->prev_anchor = (int)aw;
    const double on_slip = th[0], on_decel = th[1], on_decel_slip = th[2], off_slip = th[3], off_accel = th[4];
    const int fast_seek = api_guard_applies(&seek_guard, pk);
    if (fast_seek < 0)
        goto done;
    int seek = seek_flag(pk, fast_seek, 0);
    if (seek < 0)
        goto done;
    if (seek && fast_seek) {
        if (seek_api->begin(pk, self->cycle, braking, P.active[0] || P.active[1], P.mu[0], P.mu[1], inertial_ok) < 0
                || (seek = seek_api->flag(pk, 1)) < 0)
            goto done;
    } else if (seek) {
        PyObject *cyc = PyLong_FromLong(self->cycle);
        if (cyc == NULL)
            goto done;
        PyObject *bargs[6] = {pk, cyc, PyBool_FromLong(braking), PyBool_FromLong(P.active[0] || P.active[1]),
                              L[L_MU], PyBool_FromLong(inertial_ok)};
        PyObject *r1 = PyObject_VectorcallMethod(s_begin, bargs, 6 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(cyc);
        Py_DECREF(bargs[2]);
        Py_DECREF(bargs[3]);
        Py_DECREF(bargs[5]);
        if (r1 == NULL)
            goto done;
        Py_DECREF(r1);
        if ((seek = seek_flag(pk, 0, 1)) < 0)
            goto done;
    }
    const double fz_nom = self->fz_nom, core_r = self->core_r, held_margin = self->held_margin;
    /* 4.-5. per wheel: core, activation, release */
    for (int i = 0; i < 4; i++) {
        double g = gain[i];
        double fz0 = fz_static[i >> 1];
        double fz = i < 2 ? fz0 - shift : fz0 + shift;
        if (fz < LOAD_SCALE_MIN * fz0)
            fz = LOAD_SCALE_MIN * fz0;
        P.load[i] = fz;
        int was = P.active[i];
        if (!P.ok[i]) {
            P.core_p[i] = pedal;
            P.active[i] = 0;
            P.release[i] = 0;
            continue;
        }
        if (i == aw)
            continue;
        double s = fz / fz_nom;
        PyObject *core = PyList_GET_ITEM(self->cores, i);
        const int fast = api_guard_applies(&core_guard, core);
        if (fast < 0)
            goto done;
        const int enabled = seek_flag(pk, fast_seek, 0);
        if (enabled < 0)
            goto done;
        if (enabled && fast_seek && fast) {
            double t;
            if (seek_api->target(pk, i, P.active[i], v_ref, &t) < 0)
                goto done;
            ctrl_api->set_slip_target(core, t);
        } else if (enabled) {
            PyObject *idx = PyLong_FromLong(i);
            if (idx == NULL)
                goto done;
            PyObject *targs[4] = {pk, idx, P.active[i] ? Py_True : Py_False, v_ref_o};
            PyObject *target = PyObject_VectorcallMethod(s_target, targs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
            Py_DECREF(idx);
            if (target == NULL)
                goto done;
            int rc;
            if (fast) {
                double t;
                rc = as_double(target, &t);
                if (rc == 0)
                    ctrl_api->set_slip_target(core, t);
            } else {
                rc = PyObject_SetAttr(core, s_slip_target, target);
            }
            Py_DECREF(target);
            if (rc < 0)
                goto done;
        }
        double held = P.held[i] + held_margin;
        double demand = held > pedal ? pedal : held;
        double vw;
        if (as_double(PyList_GET_ITEM(v_wheel, i), &vw) < 0)
            goto done;
        double u, slip;
        if (fast) {
            double mu;
            int model, switched;
            if (ctrl_api->update(core, vw / core_r, v_ref, demand * g / s, &u) < 0)
                goto done;
            ctrl_api->outputs(core, &slip, &mu, &model, &switched);
            P.slip[i] = slip;
            P.mu[i] = mu;
            if (put_double(L[L_SLIP], i, slip) < 0 || put_double(L[L_MU], i, mu) < 0
                    || put_long(L[L_MODEL], i, model) < 0)
                goto done;
            if (switched) {
                P.switches[i] += 1;
                PyObject *ev = Py_BuildValue("(iii)", self->cycle, i, switched);
                if (ev == NULL || PyList_Append(self->switch_events, ev) < 0) {
                    Py_XDECREF(ev);
                    goto done;
                }
                Py_DECREF(ev);
            }
        } else {
            PyObject *a1 = PyFloat_FromDouble(vw / core_r), *a3 = PyFloat_FromDouble(demand * g / s);
            if (a1 == NULL || a3 == NULL) {
                Py_XDECREF(a1);
                Py_XDECREF(a3);
                goto done;
            }
            PyObject *uargs[4] = {core, a1, v_ref_o, a3};
            PyObject *u_o = PyObject_VectorcallMethod(s_update, uargs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
            Py_DECREF(a1);
            Py_DECREF(a3);
            if (u_o == NULL)
                goto done;
            int rc = as_double(u_o, &u);
            Py_DECREF(u_o);
            if (rc < 0)
                goto done;
            PyObject *slip_o = PyObject_GetAttr(core, s_slip), *mu_o = PyObject_GetAttr(core, s_mu_hat);
            PyObject *model_o = PyObject_GetAttr(core, s_active_model);
            PyObject *sw_o = PyObject_GetAttr(core, s_switched_to);
            if (slip_o == NULL || mu_o == NULL || model_o == NULL || sw_o == NULL
                    || as_double(slip_o, &P.slip[i]) < 0 || as_double(mu_o, &P.mu[i]) < 0) {
                Py_XDECREF(slip_o);
                Py_XDECREF(mu_o);
                Py_XDECREF(model_o);
                Py_XDECREF(sw_o);
                goto done;
            }
            slip = P.slip[i];
            list_set(L[L_SLIP], i, slip_o);
            list_set(L[L_MU], i, mu_o);
            list_set(L[L_MODEL], i, model_o);
            int switched = PyObject_IsTrue(sw_o);
            if (switched < 0) {
                Py_DECREF(sw_o);
                goto done;
            }
            if (switched) {
                P.switches[i] += 1;
                PyObject *ev = Py_BuildValue("(iiO)", self->cycle, i, sw_o);
                if (ev == NULL || PyList_Append(self->switch_events, ev) < 0) {
                    Py_XDECREF(ev);
                    Py_DECREF(sw_o);
                    goto done;
                }
                Py_DECREF(ev);
            }
            Py_DECREF(sw_o);
        }
        double p = u * s / g;
        P.core_p[i] = p;
        double wa;
        if (as_double(PyList_GET_ITEM(w_acc, i), &wa) < 0)
            goto done;
        wacc[i] = wa;
        if (!regulate) {
            P.active[i] = 0;
            P.release[i] = 0;
        } else if (!P.active[i]) {
            if (slip >= on_slip || (wa <= on_decel && slip >= on_decel_slip)) {
                P.active[i] = 1;
                P.release[i] = 0;
            }
        } else if (p >= pedal - 1e-9 && slip < off_slip && wa < off_accel) {
            P.release[i] += 1;
            if (P.release[i] >= self->release_n) {
                P.active[i] = 0;
                P.release[i] = 0;
            }
        } else {
            P.release[i] = 0;
        }
        if (was && !P.active[i] && braking)
            P.handback[i] = P.out[i];
    }
    if (seek && P.active[0] && P.active[1] && P.held[0] == NOT_HELD && P.held[1] == NOT_HELD && aw < 0) {
        double off;
        if (fast_ref) {
            ref_api->state(ref, &rs);
            off = rs.offset_mps2;
        } else if (attr_double(ref, s_offset_mps2, &off) < 0) {
            goto done;
        }
        double *ld = P.load;
        const double sf = 0.5 * (P.slip[0] + P.slip[1]), dc = off - self->ax;
        const double share = (ld[0] + ld[1]) / (ld[0] + ld[1] + ld[2] + ld[3]);
        if (fast_seek) {
            if (seek_api->record(pk, sf, dc, share, v_ref) < 0)
                goto done;
            goto recorded;
        }
        PyObject *x1 = PyFloat_FromDouble(sf);
        PyObject *x2 = PyFloat_FromDouble(dc);
        PyObject *x3 = PyFloat_FromDouble(share);
        if (x1 == NULL || x2 == NULL || x3 == NULL) {
            Py_XDECREF(x1);
            Py_XDECREF(x2);
            Py_XDECREF(x3);
            goto done;
        }
        PyObject *rcargs[5] = {pk, x1, x2, x3, v_ref_o};
        PyObject *r2 = PyObject_VectorcallMethod(s_record, rcargs, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(x1);
        Py_DECREF(x2);
        Py_DECREF(x3);
        if (r2 == NULL)
            goto done;
        Py_DECREF(r2);
    }
recorded:
    for (int i = 0; i < 4; i++) {
        double hb = P.handback[i];
        if (hb >= 0.0) {
            hb += self->handback_step;
            P.handback[i] = (hb < pedal && braking) ? hb : -1.0;
        }
        if (!P.ok[i] && !P.fault[i] && regulate) {
            if (P.out[i] > pedal)
                P.out[i] = pedal;
            continue;
        }
        double p = P.core_p[i];
        p = (P.active[i] && p < pedal) ? p : pedal;
        P.out[i] = (P.handback[i] < 0.0 || p < P.handback[i]) ? p : P.handback[i];
    }
    if (deg == 1)
        for (int i = 0; i < 4; i++)
            if (P.fault[i])
                P.out[i] = self->lost_frac * P.out[i ^ 1];
    /* 6.-7. rear axle: select-low in ABS, else EBD */
    const int rear_abs = P.active[2] || P.active[3];
    if (deg <= 1 && rear_abs) {
        double lo = P.out[2] < P.out[3] ? P.out[2] : P.out[3];
        int rc = self->recover;
        const double m0 = P.mu[0], m1 = P.mu[1], sr = self->split_ratio, sl = self->split_low;
        if (rc >= 0 && (rc > 3 || deg != 0 || aw >= 0 || !P.active[rc]
                        || P.slip[rc] >= self->recover_slip * P.slip[rc ^ 1]
                        || (m0 >= sr * m1 && m1 <= sl) || (m1 >= sr * m0 && m0 <= sl)))
            rc = self->recover = -1;
        if (rc >= 0) {
            /* the re-anchored rear wheel spins back down on its own core's pressure, bounded above the other's */
            lo = lo < self->recover_cap ? lo : self->recover_cap;
            P.out[rc ^ 1] = lo;
            const double top = lo * self->recover_lead;
            if (P.out[rc] > top)
                P.out[rc] = top;
        } else
            P.out[2] = P.out[3] = lo;
        self->ebd_active = 0;
        self->ebd_limit = lo;
    } else if (deg <= 2 && braking) {
        ebd(self, &P, pedal);
    } else {
        self->ebd_active = 0;
    }
    /* 8. front yaw-moment build-up delay (or the comparison strategies) */
    if (self->front == 2) {
        if (P.active[0] || P.active[1]) {
            double lo = P.out[0] < P.out[1] ? P.out[0] : P.out[1];
            P.out[0] = P.out[1] = lo;
        }
    } else if (self->front == 0 && deg == 0 && v_ref >= self->yaw_min_v) {
        for (int i = 0; i < 2; i++) {
            int j = 1 - i;
            if (P.active[j] && braking) {
                double lead = P.lead[i] + self->yaw_step;
                P.lead[i] = lead < self->lead_max ? lead : self->lead_max;
                double lim = P.out[j] + P.lead[i];
                if (P.out[i] > lim)
                    P.out[i] = lim;
                double mj = P.mu[j];
                if (self->split_on && P.mu[i] >= self->split_ratio * mj && mj <= self->split_low) {
                    double gv = P.gov[i];
                    if (gv < 0.0)
                        gv = P.out[i];
                    if (P.slip[i] > self->split_slip) {
                        gv -= self->gov_down;
                    } else {
                        double top = P.out[i] + self->gov_up;
                        gv = gv + self->gov_up < top ? gv + self->gov_up : top;
                    }
                    gv = gv < P.out[j] ? P.out[j] : (gv > pedal ? pedal : gv);
                    P.gov[i] = gv;
                    if (P.out[i] > gv)
                        P.out[i] = gv;
                } else {
                    P.gov[i] = -1.0;
                }
            } else {
                P.lead[i] = 0.0;
                P.gov[i] = -1.0;
            }
        }
    } else {
        P.lead[0] = P.lead[1] = 0.0;
    }
    /* 9. re-anchoring of the reference */
    if (aw >= 0 && regulate) {
        if (aw > 3) {
            PyErr_SetString(PyExc_IndexError, "FourChannelAbs: the reference's anchor_wheel is not a wheel");
            goto done;
        }
        double p_inertia = self->anchor_inertia * (-a) / gain[aw];
        double p = self->anchor_frac * P.out[aw] + p_inertia;
        if (p < P.out[aw])
            P.out[aw] = p;
    }
    if (self->floor_frac > 0.0) {
        /* 10. low-speed floor (ecu.core.low_speed_floor.LowSpeedFloor._floor) */
        for (int i = 0; i < 4; i++) {
            if (!P.active[i] || pedal <= self->idle || i == aw) {
                P.floor_mean[i] = 0.0;
                P.floor_n[i] = 0;
                P.floor_off[i] = 0;
            } else if (v_ref >= self->floor_v) {
                P.floor_mean[i] = P.floor_n[i] == 0 ? P.out[i]
                                                    : P.floor_mean[i] + self->floor_k * (P.out[i] - P.floor_mean[i]);
                P.floor_n[i] += 1;
                P.floor_off[i] = 0;
            } else if (P.floor_n[i] >= self->floor_n_min && !P.floor_off[i]) {
                if (P.slip[i] > self->floor_slip || wacc[i] < on_decel) {
                    P.floor_off[i] = 1;
                } else {
                    double f = self->floor_frac * P.floor_mean[i];
                    if (f > pedal)
                        f = pedal;
                    if (P.out[i] < f)
                        P.out[i] = f;
                }
            }
        }
    }
    for (int i = 0; i < 4; i++)
        P.held[i] = (P.active[i] && P.out[i] < P.core_p[i] - 1e-9 && i != aw) ? P.out[i] : NOT_HELD;
    {
        const int enabled = seek_flag(pk, fast_seek, 0);
        if (enabled < 0)
            goto done;
        if (enabled && fast_seek) {
            if (seek_api->end(pk) < 0)
                goto done;
        } else if (enabled) {
            PyObject *r1 = call0(pk, s_end);
            if (r1 == NULL)
                goto done;
            Py_DECREF(r1);
        }
    }
    if (deg == 3) {
        for (int i = 0; i < 4; i++)
            P.out[i] = pedal;
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 2));
    } else if (rear_abs || self->ebd_active || P.active[0] || P.active[1]) {
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 0));
    } else {
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 1));
    }
    if (store_period(self, &P) < 0)
        goto done;
    result = L[L_OUT];
    Py_INCREF(result);
done:
    Py_XDECREF(v_wheel);
    Py_XDECREF(w_acc);
    Py_XDECREF(v_ref_o);
    return result;
}

static PyMethodDef abs_methods[] = {
    {"update", (PyCFunction)(void (*)(void))abs_update, METH_FASTCALL,
     PyDoc_STR("update(wheel_speed_radps, wheel_valid, pedal_pressure_bar, accel_x_mps2, accel_y_mps2, "
               "yaw_rate_radps, inertial_valid): one period; returns the four pressure commands in bar (see "
               "PyFourChannelAbs.update, to which it is bit-identical).")},
    {NULL}
};

static PyTypeObject AbsType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.core._native.four_channel_kernel.FourChannelCore",
    .tp_doc = PyDoc_STR("State and period update of the four-channel ABS logic, compiled."),
    .tp_basicsize = sizeof(Abs4),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)abs_dealloc,
    .tp_traverse = (traverseproc)abs_traverse,
    .tp_clear = (inquiry)abs_clear,
    .tp_methods = abs_methods,
    .tp_members = abs_members,
};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.core._native.four_channel_kernel",
    .m_doc = PyDoc_STR("The four-channel ABS logic's update, compiled from the same operations as the Python one."),
    .m_size = -1,
};

#define INTERN(var, text) if (!((var) = PyUnicode_InternFromString(text))) return NULL

PyMODINIT_FUNC PyInit_four_channel_kernel(void)
{
    INTERN(s_update, "update"); INTERN(s_torque_unknown, "torque_unknown"); INTERN(s_sample_gap, "sample_gap");
    INTERN(s_slip, "slip"); INTERN(s_mu_hat, "mu_hat"); INTERN(s_active_model, "active_model");
    INTERN(s_switched_to, "switched_to"); INTERN(s_slip_target, "slip_target"); INTERN(s_speed_mps, "speed_mps");
    INTERN(s_accel_mps2, "accel_mps2"); INTERN(s_wheel_speed_mps, "wheel_speed_mps");
    INTERN(s_wheel_accel_mps2, "wheel_accel_mps2"); INTERN(s_anchor_wheel, "anchor_wheel");
    INTERN(s_offset_mps2, "offset_mps2"); INTERN(s_enabled, "enabled"); INTERN(s_on, "on");
    INTERN(s_begin, "begin"); INTERN(s_target, "target"); INTERN(s_record, "record"); INTERN(s_end, "end");
    if (API_GUARD_IMPORT(core_guard, ControllerApi, ctrl_api) < 0
            || API_GUARD_IMPORT(ref_guard, ReferenceApi, ref_api) < 0
            || API_GUARD_IMPORT(seek_guard, PeakSeekApi, seek_api) < 0)
        return NULL;
    if (PyType_Ready(&AbsType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&AbsType);
    if (PyModule_AddObject(mod, "FourChannelCore", (PyObject *)&AbsType) < 0) {
        Py_DECREF(&AbsType);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
