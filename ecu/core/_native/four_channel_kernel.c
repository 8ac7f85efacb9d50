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
 *
 * The update reads as the Python one: abs_update calls one static function per phase of PyFourChannelAbs.update
 * (its module docstring's numbered steps), in its order, each named after the step or the method it mirrors; a
 * Period carries what one phase hands to the next (the Python update's locals). A phase returns -1 with the
 * Python exception set, and abs_update then returns NULL having released what the period holds.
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

/* after the pragma: their functions get the options of this file's, as when they were defined here */
#include "py_items.h"
#include "four_channel_state.h"

#define ZERO_SPEED_MPS 0.5
#define ZERO_REF_MPS 5.0
#define RELEASED_BAR 1.0 /* input_supervision._RELEASED_BAR */
#define FROZEN_DECEL_MPS2 1.5 /* input_supervision._FROZEN_DECEL_MPS2 */
#define LOAD_SCALE_MIN 0.2
#define NOT_HELD 1e9

/* ------------------------------------------------------------------ calls into the parts */

static PyObject *s_update, *s_torque_unknown, *s_sample_gap, *s_slip, *s_mu_hat, *s_active_model, *s_switched_to;
static PyObject *s_slip_target, *s_speed_mps, *s_accel_mps2, *s_wheel_speed_mps, *s_wheel_accel_mps2;
static PyObject *s_anchor_wheel, *s_offset_mps2, *s_enabled, *s_on, *s_begin, *s_target, *s_record, *s_end;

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

/* update()'s arguments, the state's lists and the tuples _gain, _fz_static, _thresholds as C values (the Python
 * update reads them where it uses them; none of them changes in between) */
static int read_period(Abs4 *self, PyObject *const *args, Py_ssize_t nargs, Period *P)
{
    if (nargs < 7 || nargs > 9) {
        PyErr_SetString(PyExc_TypeError, "update(wheel_speed_radps, wheel_valid, pedal_pressure_bar, accel_x_mps2, "
                        "accel_y_mps2, yaw_rate_radps, inertial_valid, wheel_received=None, inertial_received=None) "
                        "takes 7 to 9 arguments");
        return -1;
    }
    if (check_state(self) < 0)
        return -1;
    P->wheel_speed = args[0];
    for (int i = 0; i < 4; i++)
        if (item_double(P->wheel_speed, i, &P->w_in[i]) < 0 || item_truth(args[1], i, &P->valid[i]) < 0)
            return -1;
    for (int i = 0; i < 4; i++)  /* None (or left out): every wheel's frame came */
        if (nargs < 8 || args[7] == Py_None)
            P->received[i] = 1;
        else if (item_truth(args[7], i, &P->received[i]) < 0)
            return -1;
    if (as_double(args[2], &P->pedal_in) < 0 || as_double(args[3], &P->ax) < 0 || as_double(args[4], &P->ay) < 0
            || as_double(args[5], &P->yaw) < 0)
        return -1;
    if ((P->inertial_valid = PyObject_IsTrue(args[6])) < 0)
        return -1;
    if (nargs < 9 || args[8] == Py_None)  /* None (or left out): the Inertial frame came */
        P->inertial_received = 1;
    else if ((P->inertial_received = PyObject_IsTrue(args[8])) < 0)
        return -1;
    if (load_period(self, P) < 0)
        return -1;
    for (int i = 0; i < 4; i++)
        if (as_double(PyTuple_GET_ITEM(self->gain, i), &P->gain[i]) < 0)
            return -1;
    for (int i = 0; i < 2; i++)
        if (as_double(PyTuple_GET_ITEM(self->fz_static, i), &P->fz_static[i]) < 0)
            return -1;
    for (int i = 0; i < 5; i++)
        if (as_double(PyTuple_GET_ITEM(self->thresholds, i), &P->th[i]) < 0)
            return -1;
    return 0;
}

/* ------------------------------------------------------------------ the phases, in update()'s order */

/* InputSupervision._inertial_trusted: the inertial sensor's last valid sample is within the timeout and the sensor
 * is not lost */
static int inertial_trusted(const Abs4 *self)
{
    return !self->inertial_fault && self->inertial_missing <= self->inertial_timeout_n;
}

/* InputSupervision._supervise_wheels: the reference's speed (read once: the inertial correction below adds to this
 * value), then each wheel's frame timeout, missing and zero runs */
static int wheel_supervision(Abs4 *self, Period *P)
{
    PyObject *ref = self->reference;
    if ((P->fast_ref = api_guard_applies(&ref_guard, ref)) < 0)
        return -1;
    if (P->fast_ref) {
        ref_api->state(ref, &P->rs);
        P->ref_speed = P->rs.speed_mps;
    } else if (attr_double(ref, s_speed_mps, &P->ref_speed) < 0) {
        return -1;
    }
    const int zero_ref = P->ref_speed > ZERO_REF_MPS;
    /* the inertial sensor's last sample (this period's comes after the wheels), while it is trusted */
    const int frozen_check = zero_ref && self->ax < -FROZEN_DECEL_MPS2 && inertial_trusted(self);
    for (int i = 0; i < 4; i++) {
        double w = P->w_in[i];
        if (P->received[i]) {
            P->frame_missing[i] = 0;
            P->comm[i] = 0;
            if (P->valid[i] && w - w == 0.0 && w >= 0.0) {
                P->missing[i] = 0;
                /* P->out holds last period's commands until per_wheel writes this period's */
                if (zero_ref && (!P->braking || P->out[i] <= RELEASED_BAR) && w * self->car_r < ZERO_SPEED_MPS) {
                    P->zero[i] += 1;
                    if (P->zero[i] > (P->braking ? self->zero_released_n : self->zero_n))
                        P->fault[i] = 1;
                } else if (P->zero[i]) {
                    P->zero[i] = 0;
                }
                if (frozen_check && w == P->last_w[i] && w * self->car_r >= ZERO_SPEED_MPS) {
                    P->frozen[i] += 1;
                    if (P->frozen[i] > self->frozen_n)
                        P->fault[i] = 1;
                } else if (P->frozen[i]) {
                    P->frozen[i] = 0;
                }
                P->last_w[i] = w;
                P->ok[i] = !P->fault[i];
            } else {
                P->missing[i] += 1;
                if (P->missing[i] > self->timeout_n)
                    P->fault[i] = 1;
                P->ok[i] = 0;
            }
        } else {
            P->frame_missing[i] += 1;
            if (P->frame_missing[i] > self->frame_timeout_n)
                P->comm[i] = 1;
            P->ok[i] = 0;
        }
        P->lost[i] = P->fault[i] || P->comm[i];
    }
    return 0;
}

/* InputSupervision._supervise_inertial: its hold and the reference's trapezoid correction */
static int inertial_supervision(Abs4 *self, Period *P)
{
    const double ax = P->ax, ay = P->ay, yaw = P->yaw;
    const int came = P->inertial_received;
    if (came) {
        self->inertial_frame_missing = 0;
        self->inertial_comm_lost = 0;
    } else {
        self->inertial_frame_missing += 1;
        if (self->inertial_frame_missing > self->inertial_timeout_n) {
            self->inertial_comm_lost = 1;
            self->inertial_bad = 0;
        }
    }
    if (P->inertial_valid && ax - ax == 0.0 && ay - ay == 0.0 && -self->ax_max <= ax && ax <= self->ax_max
            && yaw - yaw == 0.0) {
        int n = self->inertial_missing + 1;
        if (n <= self->inertial_timeout_n && !self->inertial_fault) {
            const double corrected = P->ref_speed + 0.5 * (double)n * self->dt * (ax - self->ax);
            if (P->fast_ref) {
                ref_api->set_speed(self->reference, corrected);
            } else {
                PyObject *f = PyFloat_FromDouble(corrected);
                if (f == NULL)
                    return -1;
                int rc = PyObject_SetAttr(self->reference, s_speed_mps, f);
                Py_DECREF(f);
                if (rc < 0)
                    return -1;
            }
        }
        self->inertial_missing = 0;
        self->inertial_bad = 0;
        self->ax = ax;
        self->ay = ay;
    } else {
        self->inertial_missing += 1;
        if (self->inertial_bad || came) {
            self->inertial_bad += 1;
            if (came && self->inertial_bad > self->inertial_timeout_n)  /* a frame, not silence, says so */
                self->inertial_fault = 1;
        }
    }
    P->inertial_ok = inertial_trusted(self);
    return 0;
}

/* update(), "2. degraded mode (0 normal .. 3 no function)": a wheel whose sensor or frame is lost */
static void degraded_mode(Abs4 *self, Period *P)
{
    const int f0 = P->lost[0], f1 = P->lost[1], f2 = P->lost[2], f3 = P->lost[3];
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
    P->deg = deg;
    set_obj(&self->degraded, PyTuple_GET_ITEM(self->degraded_members, deg));
    self->abs_warning_lamp = deg != 0;
    self->ebd_warning_lamp = deg == 3;
}

/* update(), "3. reference speed and dynamic loads": ref.update on _wheel_ok (written back first), what the
 * reference publishes, the load shift and whether to regulate */
static int reference_speed(Abs4 *self, Period *P)
{
    PyObject *ref = self->reference, **L = self->lists;
    for (Py_ssize_t i = 0; i < 4; i++) {
        put_bool(L[L_OK], i, P->ok[i]);
        put_bool(L[L_FAULT], i, P->fault[i]);
        put_bool(L[L_COMM], i, P->comm[i]);
        put_bool(L[L_LOST], i, P->lost[i]);
    }
    const int abs_any = P->active[0] || P->active[1] || P->active[2] || P->active[3];
    if (P->fast_ref) {
        if (ref_api->update(ref, P->w_in, P->ok, self->ax, self->ay, P->inertial_ok, P->braking, abs_any,
                            &P->v_ref) < 0)
            return -1;
        if ((P->v_ref_o = PyFloat_FromDouble(P->v_ref)) == NULL)
            return -1;
        ref_api->state(ref, &P->rs);
        P->a = P->rs.accel_mps2;
        P->aw = P->rs.anchor_wheel;
        P->v_wheel = P->rs.wheel_speed_mps;
        P->w_acc = P->rs.wheel_accel_mps2;
        Py_INCREF(P->v_wheel);
        Py_INCREF(P->w_acc);
    } else {
        PyObject *ax_o = PyFloat_FromDouble(self->ax), *ay_o = PyFloat_FromDouble(self->ay);
        if (ax_o == NULL || ay_o == NULL) {
            Py_XDECREF(ax_o);
            Py_XDECREF(ay_o);
            return -1;
        }
        PyObject *rargs[8] = {ref, P->wheel_speed, L[L_OK], ax_o, ay_o, PyBool_FromLong(P->inertial_ok),
                              PyBool_FromLong(P->braking), PyBool_FromLong(abs_any)};
        P->v_ref_o = PyObject_VectorcallMethod(s_update, rargs, 8 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(ax_o);
        Py_DECREF(ay_o);
        Py_DECREF(rargs[5]);
        Py_DECREF(rargs[6]);
        Py_DECREF(rargs[7]);
        if (P->v_ref_o == NULL)
            return -1;
        if (as_double(P->v_ref_o, &P->v_ref) < 0 || attr_double(ref, s_accel_mps2, &P->a) < 0
                || attr_long(ref, s_anchor_wheel, &P->aw) < 0)
            return -1;
        if (!(P->v_wheel = PyObject_GetAttr(ref, s_wheel_speed_mps))
                || !(P->w_acc = PyObject_GetAttr(ref, s_wheel_accel_mps2)))
            return -1;
    }
    if (P->a < -self->decel_max)
        P->a = -self->decel_max;
    else if (P->a > 0.0)
        P->a = 0.0;
    P->shift = self->fz_shift * P->a;
    P->regulate = P->deg <= 1 && P->braking && P->v_ref >= self->abs_min_v;
    return 0;
}

/* update(), "if pw >= 0 and pw != aw": the core of the wheel anchored last period forgets that window */
static int anchor_handover(Abs4 *self, Period *P)
{
    const long pw = self->prev_anchor;
    if (pw >= 0 && pw != P->aw) {
        if (pw > 3) {
            PyErr_SetString(PyExc_IndexError, "FourChannelAbs: _prev_anchor is not a wheel");
            return -1;
        }
        PyObject *core = PyList_GET_ITEM(self->cores, pw);
        PyObject *r1 = call0(core, s_torque_unknown);
        if (r1 == NULL)
            return -1;
        Py_DECREF(r1);
        if ((r1 = call0(core, s_sample_gap)) == NULL)
            return -1;
        Py_DECREF(r1);
        if (pw >= 2) {
            self->recover = (int)pw;
            self->recover_cap = P->out[pw ^ 1];
        }
    }
    self->prev_anchor = (int)P->aw;
    return 0;
}

/* update(), "seek = pk.enabled; if seek: pk.begin(...); seek = pk.on" */
static int seek_begin(Abs4 *self, Period *P)
{
    PyObject *pk = self->seek;
    if ((P->fast_seek = api_guard_applies(&seek_guard, pk)) < 0)
        return -1;
    int seek = seek_flag(pk, P->fast_seek, 0);
    if (seek < 0)
        return -1;
    if (seek && P->fast_seek) {
        if (seek_api->begin(pk, self->cycle, P->braking, P->active[0] || P->active[1], P->mu[0], P->mu[1],
                            P->inertial_ok) < 0
                || (seek = seek_api->flag(pk, 1)) < 0)
            return -1;
    } else if (seek) {
        PyObject *cyc = PyLong_FromLong(self->cycle);
        if (cyc == NULL)
            return -1;
        PyObject *bargs[6] = {pk, cyc, PyBool_FromLong(P->braking), PyBool_FromLong(P->active[0] || P->active[1]),
                              self->lists[L_MU], PyBool_FromLong(P->inertial_ok)};
        PyObject *r1 = PyObject_VectorcallMethod(s_begin, bargs, 6 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(cyc);
        Py_DECREF(bargs[2]);
        Py_DECREF(bargs[3]);
        Py_DECREF(bargs[5]);
        if (r1 == NULL)
            return -1;
        Py_DECREF(r1);
        if ((seek = seek_flag(pk, 0, 1)) < 0)
            return -1;
    }
    P->seek = seek;
    return 0;
}

/* update(), "4.-5.", the wheel loop's "if pk.enabled: core.slip_target = pk.target(i, active[i], v_ref)" */
static int slip_target(Abs4 *self, Period *P, int i, PyObject *core, int fast)
{
    PyObject *pk = self->seek;
    const int enabled = seek_flag(pk, P->fast_seek, 0);
    if (enabled < 0)
        return -1;
    if (enabled && P->fast_seek && fast) {
        double t;
        if (seek_api->target(pk, i, P->active[i], P->v_ref, &t) < 0)
            return -1;
        ctrl_api->set_slip_target(core, t);
    } else if (enabled) {
        PyObject *idx = PyLong_FromLong(i);
        if (idx == NULL)
            return -1;
        PyObject *targs[4] = {pk, idx, P->active[i] ? Py_True : Py_False, P->v_ref_o};
        PyObject *target = PyObject_VectorcallMethod(s_target, targs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(idx);
        if (target == NULL)
            return -1;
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
            return -1;
    }
    return 0;
}

/* update(), "4.-5.", the wheel loop's "u = core.update(...)" and the core's outputs (slip, mu_hat, active_model,
 * switched_to) for a compiled core (controller_api.h): 0 with u and the slip, or -1 */
static int core_update_c(Abs4 *self, Period *P, int i, PyObject *core, double w, double demand, double *u,
                         double *slip)
{
    PyObject **L = self->lists;
    double mu;
    int model, switched;
    if (ctrl_api->update(core, w, P->v_ref, demand, u) < 0)
        return -1;
    ctrl_api->outputs(core, slip, &mu, &model, &switched);
    P->slip[i] = *slip;
    P->mu[i] = mu;
    if (put_double(L[L_SLIP], i, *slip) < 0 || put_double(L[L_MU], i, mu) < 0 || put_long(L[L_MODEL], i, model) < 0)
        return -1;
    if (switched) {
        P->switches[i] += 1;
        PyObject *ev = Py_BuildValue("(iii)", self->cycle, i, switched);
        if (ev == NULL || PyList_Append(self->switch_events, ev) < 0) {
            Py_XDECREF(ev);
            return -1;
        }
        Py_DECREF(ev);
    }
    return 0;
}

/* the same for any other core, through its Python method and attributes (their objects go into the lists) */
static int core_update_py(Abs4 *self, Period *P, int i, PyObject *core, double w, double demand, double *u,
                          double *slip)
{
    PyObject **L = self->lists;
    PyObject *a1 = PyFloat_FromDouble(w), *a3 = PyFloat_FromDouble(demand);
    if (a1 == NULL || a3 == NULL) {
        Py_XDECREF(a1);
        Py_XDECREF(a3);
        return -1;
    }
    PyObject *uargs[4] = {core, a1, P->v_ref_o, a3};
    PyObject *u_o = PyObject_VectorcallMethod(s_update, uargs, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(a1);
    Py_DECREF(a3);
    if (u_o == NULL)
        return -1;
    int rc = as_double(u_o, u);
    Py_DECREF(u_o);
    if (rc < 0)
        return -1;
    PyObject *slip_o = PyObject_GetAttr(core, s_slip), *mu_o = PyObject_GetAttr(core, s_mu_hat);
    PyObject *model_o = PyObject_GetAttr(core, s_active_model);
    PyObject *sw_o = PyObject_GetAttr(core, s_switched_to);
    if (slip_o == NULL || mu_o == NULL || model_o == NULL || sw_o == NULL
            || as_double(slip_o, &P->slip[i]) < 0 || as_double(mu_o, &P->mu[i]) < 0) {
        Py_XDECREF(slip_o);
        Py_XDECREF(mu_o);
        Py_XDECREF(model_o);
        Py_XDECREF(sw_o);
        return -1;
    }
    *slip = P->slip[i];
    list_set(L[L_SLIP], i, slip_o);
    list_set(L[L_MU], i, mu_o);
    list_set(L[L_MODEL], i, model_o);
    int switched = PyObject_IsTrue(sw_o);
    if (switched < 0) {
        Py_DECREF(sw_o);
        return -1;
    }
    if (switched) {
        P->switches[i] += 1;
        PyObject *ev = Py_BuildValue("(iiO)", self->cycle, i, sw_o);
        if (ev == NULL || PyList_Append(self->switch_events, ev) < 0) {
            Py_XDECREF(ev);
            Py_DECREF(sw_o);
            return -1;
        }
        Py_DECREF(ev);
    }
    Py_DECREF(sw_o);
    return 0;
}

/* update(), "4.-5.", the wheel loop's activation and release of wheel i, and its handback's start */
static void activation(Abs4 *self, Period *P, int i, int was, double p, double slip, double wa)
{
    const double on_slip = P->th[0], on_decel = P->th[1], on_decel_slip = P->th[2], off_slip = P->th[3];
    const double off_accel = P->th[4], pedal = P->pedal;
    if (!P->regulate) {
        P->active[i] = 0;
        P->release[i] = 0;
    } else if (!P->active[i]) {
        if (slip >= on_slip || (wa <= on_decel && slip >= on_decel_slip)) {
            P->active[i] = 1;
            P->release[i] = 0;
        }
    } else if (p >= pedal - 1e-9 && slip < off_slip && wa < off_accel) {
        P->release[i] += 1;
        if (P->release[i] >= self->release_n) {
            P->active[i] = 0;
            P->release[i] = 0;
        }
    } else {
        P->release[i] = 0;
    }
    if (was && !P->active[i] && P->braking)
        P->handback[i] = P->out[i];
}

/* update(), "4.-5. per wheel: core, activation, release": the wheel loop */
static int per_wheel(Abs4 *self, Period *P)
{
    const double fz_nom = self->fz_nom, core_r = self->core_r, held_margin = self->held_margin, pedal = P->pedal;
    for (int i = 0; i < 4; i++) {
        double g = P->gain[i];
        double fz0 = P->fz_static[i >> 1];
        double fz = i < 2 ? fz0 - P->shift : fz0 + P->shift;
        if (fz < LOAD_SCALE_MIN * fz0)
            fz = LOAD_SCALE_MIN * fz0;
        P->load[i] = fz;
        int was = P->active[i];
        if (!P->ok[i]) {
            P->core_p[i] = pedal;
            /* a sample missing, the wheel not yet lost: the channel stays in ABS and holds its command; the
             * low-speed floor then judges it on the reference's last wheel acceleration, as the Python does */
            PyObject *r1 = call0(PyList_GET_ITEM(self->cores, i), s_sample_gap);
            if (r1 == NULL)
                return -1;
            Py_DECREF(r1);
            if (P->lost[i] || !P->regulate)
                P->active[i] = 0;
            P->release[i] = 0;
            if (as_double(PyList_GET_ITEM(P->w_acc, i), &P->wacc[i]) < 0)
                return -1;
            continue;
        }
        if (i == P->aw)
            continue;
        double s = fz / fz_nom;
        PyObject *core = PyList_GET_ITEM(self->cores, i);
        const int fast = api_guard_applies(&core_guard, core);
        if (fast < 0)
            return -1;
        if (slip_target(self, P, i, core, fast) < 0)
            return -1;
        double held = P->held[i] + held_margin;
        double demand = held > pedal ? pedal : held;
        double vw;
        if (as_double(PyList_GET_ITEM(P->v_wheel, i), &vw) < 0)
            return -1;
        double u, slip;
        if (fast) {
            if (core_update_c(self, P, i, core, vw / core_r, demand * g / s, &u, &slip) < 0)
                return -1;
        } else if (core_update_py(self, P, i, core, vw / core_r, demand * g / s, &u, &slip) < 0) {
            return -1;
        }
        double p = u * s / g;
        P->core_p[i] = p;
        double wa;
        if (as_double(PyList_GET_ITEM(P->w_acc, i), &wa) < 0)
            return -1;
        P->wacc[i] = wa;
        activation(self, P, i, was, p, slip, wa);
    }
    return 0;
}

/* update(), "if seek and active[0] and active[1] and ...: pk.record(...)": the car's deceleration measures the
 * front tyres' force */
static int seek_record(Abs4 *self, Period *P)
{
    if (!(P->seek && P->active[0] && P->active[1] && P->held[0] == NOT_HELD && P->held[1] == NOT_HELD && P->aw < 0))
        return 0;
    PyObject *pk = self->seek;
    double off;
    if (P->fast_ref) {
        ref_api->state(self->reference, &P->rs);
        off = P->rs.offset_mps2;
    } else if (attr_double(self->reference, s_offset_mps2, &off) < 0) {
        return -1;
    }
    double *ld = P->load;
    const double sf = 0.5 * (P->slip[0] + P->slip[1]), dc = off - self->ax;
    const double share = (ld[0] + ld[1]) / (ld[0] + ld[1] + ld[2] + ld[3]);
    if (P->fast_seek)
        return seek_api->record(pk, sf, dc, share, P->v_ref) < 0 ? -1 : 0;
    PyObject *x1 = PyFloat_FromDouble(sf);
    PyObject *x2 = PyFloat_FromDouble(dc);
    PyObject *x3 = PyFloat_FromDouble(share);
    if (x1 == NULL || x2 == NULL || x3 == NULL) {
        Py_XDECREF(x1);
        Py_XDECREF(x2);
        Py_XDECREF(x3);
        return -1;
    }
    PyObject *rcargs[5] = {pk, x1, x2, x3, P->v_ref_o};
    PyObject *r2 = PyObject_VectorcallMethod(s_record, rcargs, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(x1);
    Py_DECREF(x2);
    Py_DECREF(x3);
    if (r2 == NULL)
        return -1;
    Py_DECREF(r2);
    return 0;
}

/* update(), the loop after it (handback, the held command of a wheel whose sample is missing, min(pedal, core
 * command)) and "reduced strategy: a wheel without a sensor gets a share of the other wheel of its axle" */
static void wheel_commands(Abs4 *self, Period *P)
{
    const double pedal = P->pedal;
    for (int i = 0; i < 4; i++) {
        double hb = P->handback[i];
        if (hb >= 0.0) {
            hb += self->handback_step;
            P->handback[i] = (hb < pedal && P->braking) ? hb : -1.0;
        }
        if (!P->ok[i] && !P->lost[i] && P->regulate) {
            if (P->out[i] > pedal)
                P->out[i] = pedal;
            continue;
        }
        double p = P->core_p[i];
        p = (P->active[i] && p < pedal) ? p : pedal;
        P->out[i] = (P->handback[i] < 0.0 || p < P->handback[i]) ? p : P->handback[i];
    }
    if (P->deg == 1)
        for (int i = 0; i < 4; i++)
            if (P->lost[i])
                P->out[i] = self->lost_frac * P->out[i ^ 1];
}

/* PyFourChannelAbs._ebd (ecu.core.ebd.RearEbd) */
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

/* update(), "6.-7. rear axle: select-low in ABS, else EBD" */
static void rear_axle(Abs4 *self, Period *P)
{
    const int deg = P->deg;
    P->rear_abs = P->active[2] || P->active[3];
    if (deg <= 1 && P->rear_abs) {
        double lo = P->out[2] < P->out[3] ? P->out[2] : P->out[3];
        int rc = self->recover;
        const double m0 = P->mu[0], m1 = P->mu[1], sr = self->split_ratio, sl = self->split_low;
        if (rc >= 0 && (rc > 3 || deg != 0 || P->aw >= 0 || !P->active[rc]
                        || P->slip[rc] >= self->recover_slip * P->slip[rc ^ 1]
                        || (m0 >= sr * m1 && m1 <= sl) || (m1 >= sr * m0 && m0 <= sl)))
            rc = self->recover = -1;
        if (rc >= 0) {
            /* the re-anchored rear wheel spins back down on its own core's pressure, bounded above the other's */
            lo = lo < self->recover_cap ? lo : self->recover_cap;
            P->out[rc ^ 1] = lo;
            const double top = lo * self->recover_lead;
            if (P->out[rc] > top)
                P->out[rc] = top;
        } else
            P->out[2] = P->out[3] = lo;
        self->ebd_active = 0;
        self->ebd_limit = lo;
    } else if (deg <= 2 && P->braking) {
        ebd(self, P, P->pedal);
    } else {
        self->ebd_active = 0;
    }
}

/* update(), "8.", front wheel i while the other (j) is in ABS: its lead, and the split-mu slip governor */
static void yaw_delay(Abs4 *self, Period *P, int i, int j)
{
    const double pedal = P->pedal;
    double lead = P->lead[i] + self->yaw_step;
    P->lead[i] = lead < self->lead_max ? lead : self->lead_max;
    double lim = P->out[j] + P->lead[i];
    if (P->out[i] > lim)
        P->out[i] = lim;
    double mj = P->mu[j];
    if (self->split_on && P->mu[i] >= self->split_ratio * mj && mj <= self->split_low) {
        double gv = P->gov[i];
        if (gv < 0.0)
            gv = P->out[i];
        if (P->slip[i] > self->split_slip) {
            gv -= self->gov_down;
        } else {
            double top = P->out[i] + self->gov_up;
            gv = gv + self->gov_up < top ? gv + self->gov_up : top;
        }
        gv = gv < P->out[j] ? P->out[j] : (gv > pedal ? pedal : gv);
        P->gov[i] = gv;
        if (P->out[i] > gv)
            P->out[i] = gv;
    } else {
        P->gov[i] = -1.0;
    }
}

/* update(), "8. front yaw-moment build-up delay (or the comparison strategies)" */
static void front_axle(Abs4 *self, Period *P)
{
    if (self->front == 2) {
        if (P->active[0] || P->active[1]) {
            double lo = P->out[0] < P->out[1] ? P->out[0] : P->out[1];
            P->out[0] = P->out[1] = lo;
        }
    } else if (self->front == 0 && P->deg == 0 && P->v_ref >= self->yaw_min_v) {
        for (int i = 0; i < 2; i++) {
            int j = 1 - i;
            if (P->active[j] && P->braking) {
                yaw_delay(self, P, i, j);
            } else {
                P->lead[i] = 0.0;
                P->gov[i] = -1.0;
            }
        }
    } else {
        P->lead[0] = P->lead[1] = 0.0;
    }
}

/* update(), "9. re-anchoring of the reference" */
static int reanchoring(Abs4 *self, Period *P)
{
    const long aw = P->aw;
    if (aw >= 0 && P->regulate) {
        if (aw > 3) {
            PyErr_SetString(PyExc_IndexError, "FourChannelAbs: the reference's anchor_wheel is not a wheel");
            return -1;
        }
        double p_inertia = self->anchor_inertia * (-P->a) / P->gain[aw];
        double p = self->anchor_frac * P->out[aw] + p_inertia;
        if (p < P->out[aw])
            P->out[aw] = p;
    }
    return 0;
}

/* update(), "if self._floor_frac > 0.0:  # 10. low-speed floor": ecu.core.low_speed_floor.LowSpeedFloor._floor */
static void low_speed_floor(Abs4 *self, Period *P)
{
    const double pedal = P->pedal, on_decel = P->th[1];
    for (int i = 0; i < 4; i++) {
        if (!P->active[i] || pedal <= self->idle || i == P->aw) {
            P->floor_mean[i] = 0.0;
            P->floor_n[i] = 0;
            P->floor_off[i] = 0;
        } else if (P->v_ref >= self->floor_v) {
            P->floor_mean[i] = P->floor_n[i] == 0 ? P->out[i]
                                                  : P->floor_mean[i] + self->floor_k * (P->out[i] - P->floor_mean[i]);
            P->floor_n[i] += 1;
            P->floor_off[i] = 0;
        } else if (P->floor_n[i] >= self->floor_n_min && !P->floor_off[i]) {
            if (P->slip[i] > self->floor_slip || P->wacc[i] < on_decel) {
                P->floor_off[i] = 1;
            } else {
                double f = self->floor_frac * P->floor_mean[i];
                if (f > pedal)
                    f = pedal;
                if (P->out[i] < f)
                    P->out[i] = f;
            }
        }
    }
}

/* update(), "held_p[i] = out[i] if ok[i] and active[i] and out[i] < core_p[i] - 1e-9 and i != aw else _NOT_HELD", then
 * "if pk.enabled: pk.end()" */
static int held_and_seek_end(Abs4 *self, Period *P)
{
    for (int i = 0; i < 4; i++)
        P->held[i] = (P->ok[i] && P->active[i] && P->out[i] < P->core_p[i] - 1e-9 && i != P->aw) ? P->out[i]
                                                                                             : NOT_HELD;
    PyObject *pk = self->seek;
    const int enabled = seek_flag(pk, P->fast_seek, 0);
    if (enabled < 0)
        return -1;
    if (enabled && P->fast_seek) {
        if (seek_api->end(pk) < 0)
            return -1;
    } else if (enabled) {
        PyObject *r1 = call0(pk, s_end);
        if (r1 == NULL)
            return -1;
        Py_DECREF(r1);
    }
    return 0;
}

/* update(), the end: FAILSAFE passes the driver's pressure; else ACTIVE or PASSIVE */
static void ecu_mode(Abs4 *self, Period *P)
{
    if (P->deg == 3) {
        for (int i = 0; i < 4; i++)
            P->out[i] = P->pedal;
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 2));
    } else if (P->rear_abs || self->ebd_active || P->active[0] || P->active[1]) {
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 0));
    } else {
        set_obj(&self->mode, PyTuple_GET_ITEM(self->modes, 1));
    }
}

/* ------------------------------------------------------------------ update */

/* PyFourChannelAbs.update: the phases in its order; the first that fails (-1, its exception set) ends the period */
static PyObject *abs_update(Abs4 *self, PyObject *const *args, Py_ssize_t nargs)
{
    Period P;
    P.v_ref_o = P.v_wheel = P.w_acc = NULL;
    memset(P.wacc, 0, sizeof P.wacc);
    PyObject *result = NULL;
    if (read_period(self, args, nargs, &P) < 0)
        goto done;
    self->cycle += 1;
    P.pedal = (P.pedal_in == P.pedal_in && P.pedal_in > 0.0) ? P.pedal_in : 0.0;
    P.braking = P.pedal > self->idle;
    if (wheel_supervision(self, &P) < 0 || inertial_supervision(self, &P) < 0)
        goto done;
    degraded_mode(self, &P);
    if (reference_speed(self, &P) < 0 || anchor_handover(self, &P) < 0 || seek_begin(self, &P) < 0
            || per_wheel(self, &P) < 0 || seek_record(self, &P) < 0)
        goto done;
    wheel_commands(self, &P);
    rear_axle(self, &P);
    front_axle(self, &P);
    if (reanchoring(self, &P) < 0)
        goto done;
    if (self->floor_frac > 0.0)
        low_speed_floor(self, &P);
    if (held_and_seek_end(self, &P) < 0)
        goto done;
    ecu_mode(self, &P);
    if (store_period(self, &P) < 0)
        goto done;
    result = self->lists[L_OUT];
    Py_INCREF(result);
done:
    Py_XDECREF(P.v_wheel);
    Py_XDECREF(P.w_acc);
    Py_XDECREF(P.v_ref_o);
    return result;
}

static PyMethodDef abs_methods[] = {
    {"update", (PyCFunction)(void (*)(void))abs_update, METH_FASTCALL,
     PyDoc_STR("update(wheel_speed_radps, wheel_valid, pedal_pressure_bar, accel_x_mps2, accel_y_mps2, "
               "yaw_rate_radps, inertial_valid, wheel_received=None, inertial_received=None, /): one period; "
               "returns the four pressure commands in bar (see PyFourChannelAbs.update, to which it is "
               "bit-identical).")},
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
