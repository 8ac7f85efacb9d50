/* The four-channel kernel's state (four_channel_kernel.c): the object, whose C members the Python code
 * (ecu.core.four_channel.PyFourChannelAbs) reads and writes by the same names, and a Period, one update's working
 * copy of the per-wheel lists with what its phases hand on.
 *
 * What must hold: load_period and store_period run only on a state check_state accepted (exact lists of 4 or 2,
 * tuples of their sizes), so their unchecked item accesses are in bounds; store_period writes back each item the
 * period owns (py_items.h: an unchanged one keeps its object). */
#ifndef ABS_HIL_FOUR_CHANNEL_STATE_H
#define ABS_HIL_FOUR_CHANNEL_STATE_H

#include <Python.h>
#include <structmember.h>

#include "py_items.h"
#include "reference_api.h"

/* ------------------------------------------------------------------ the object */

/* the per-wheel lists, in this order */
enum { L_OUT, L_SLIP, L_MU, L_MODEL, L_ACTIVE, L_FAULT, L_SWITCHES, L_LOAD, L_OK, L_MISSING, L_ZERO, L_RELEASE,
       L_CORE_P, L_HELD, L_HANDBACK, L_FLOOR_MEAN, L_FLOOR_N, L_FLOOR_OFF, L_COMM, L_LOST, L_FRAME_MISSING,
       L_FROZEN, L_LAST_W, N_LISTS };

typedef struct {
    PyObject_HEAD
    double dt, car_r, decel_max, fz_shift, fz_nom, core_r, ax_max, abs_min_v, yaw_min_v, idle, lost_frac;
    double anchor_frac, anchor_inertia, yaw_step, lead_max, ebd_dump, ebd_rise, handback_step, held_margin;
    double split_slip, split_ratio, split_low, gov_down, gov_up, ebd_limit, ax, ay, ebd_on, ebd_diff_dump;
    int release_n, timeout_n, frame_timeout_n, inertial_timeout_n, zero_n, zero_released_n, frozen_n, front,
        inertial_missing, inertial_frame_missing, inertial_bad, cycle, prev_anchor, recover;
    double recover_lead, recover_slip, recover_cap, floor_v, floor_frac, floor_k, floor_slip;
    int floor_n_min;
    char split_on, inertial_fault, inertial_comm_lost, ebd_active, abs_warning_lamp, ebd_warning_lamp;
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
    I("_release_n", release_n), I("_timeout_n", timeout_n), I("_frame_timeout_n", frame_timeout_n),
    I("_inertial_timeout_n", inertial_timeout_n),
    I("_zero_n", zero_n), I("_zero_released_n", zero_released_n), I("_frozen_n", frozen_n), I("_front", front),
    I("_inertial_missing", inertial_missing),
    I("_inertial_frame_missing", inertial_frame_missing), I("_inertial_bad", inertial_bad), I("cycle", cycle),
    I("_prev_anchor", prev_anchor), I("_recover", recover), D("_recover_lead", recover_lead),
    D("_recover_slip", recover_slip), D("_recover_cap", recover_cap), D("_floor_v", floor_v),
    D("_floor_frac", floor_frac), D("_floor_k", floor_k), D("_floor_slip", floor_slip),
    I("_floor_n_min", floor_n_min),
    B("_split_on", split_on), B("inertial_fault", inertial_fault), B("inertial_comm_lost", inertial_comm_lost),
    B("ebd_active", ebd_active),
    B("abs_warning_lamp", abs_warning_lamp), B("ebd_warning_lamp", ebd_warning_lamp),
    O("degraded", degraded), O("mode", mode), O("cores", cores), O("reference", reference), O("seek", seek),
    O("_gain", gain), O("_fz_static", fz_static), O("_thresholds", thresholds), O("switch_events", switch_events),
    O("_lead", lead), O("_gov", gov), O("_degraded_members", degraded_members), O("_modes", modes),
    LI(L_OUT, "pressure_cmd_bar"), LI(L_SLIP, "slip"), LI(L_MU, "mu_hat"), LI(L_MODEL, "active_model"),
    LI(L_ACTIVE, "abs_active"), LI(L_FAULT, "sensor_fault"), LI(L_SWITCHES, "switches"), LI(L_LOAD, "load_n"),
    LI(L_OK, "_wheel_ok"), LI(L_MISSING, "_missing"), LI(L_ZERO, "_zero_run"), LI(L_RELEASE, "_release_run"),
    LI(L_CORE_P, "_core_p"), LI(L_HELD, "_held"), LI(L_HANDBACK, "_handback"),
    LI(L_FLOOR_MEAN, "_floor_mean"), LI(L_FLOOR_N, "_floor_n"), LI(L_FLOOR_OFF, "_floor_off"),
    LI(L_COMM, "comm_lost"), LI(L_LOST, "_lost"), LI(L_FRAME_MISSING, "_frame_missing"),
    LI(L_FROZEN, "_frozen_run"), LI(L_LAST_W, "_last_w"),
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

/* ------------------------------------------------------------------ one period's state */

/* What one period works on, handed from phase to phase: the lists' items (read by load_period, written back by
 * store_period), the arguments and the tuples as doubles, and what a phase finds for the later ones (the locals of
 * the Python update, by the same names). v_ref_o, v_wheel and w_acc are owned references (abs_update releases
 * them, NULL or not); wheel_speed is borrowed from the arguments. */
typedef struct {
    /* the lists' items */
    double out[4], slip[4], load[4], core_p[4], held[4], handback[4], lead[2], gov[2], mu[4], floor_mean[4];
    double last_w[4];
    long missing[4], zero[4], release[4], switches[4], floor_n[4], frame_missing[4], frozen[4];
    int active[4], fault[4], ok[4], floor_off[4], comm[4], lost[4];
    /* the arguments (wheel_speed as given: the Python reference speed is called on it) and the tuples */
    PyObject *wheel_speed;
    double w_in[4], pedal_in, ax, ay, yaw;
    int valid[4], received[4], inertial_valid, inertial_received;
    double gain[4], fz_static[2], th[5];
    /* found by the phases, in their order */
    double pedal, ref_speed, v_ref, a, shift;
    int braking, fast_ref, inertial_ok, deg, regulate, fast_seek, seek, rear_abs;
    long aw;
    RefState rs;
    double wacc[4];  /* the wheels' acceleration this period, for the low-speed floor */
    PyObject *v_ref_o, *v_wheel, *w_acc;  /* v_ref as a float; the reference's wheel_speed_mps, wheel_accel_mps2 */
} Period;

static int load_period(Abs4 *self, Period *P)
{
    PyObject **L = self->lists;
    for (Py_ssize_t i = 0; i < 4; i++) {
        if (as_double(PyList_GET_ITEM(L[L_OUT], i), &P->out[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_SLIP], i), &P->slip[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_MU], i), &P->mu[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_LOAD], i), &P->load[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_CORE_P], i), &P->core_p[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_HELD], i), &P->held[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_HANDBACK], i), &P->handback[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_FLOOR_MEAN], i), &P->floor_mean[i]) < 0
                || as_double(PyList_GET_ITEM(L[L_LAST_W], i), &P->last_w[i]) < 0)
            return -1;
        P->missing[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_MISSING], i));
        P->zero[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_ZERO], i));
        P->release[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_RELEASE], i));
        P->switches[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_SWITCHES], i));
        P->floor_n[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_FLOOR_N], i));
        P->frame_missing[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_FRAME_MISSING], i));
        P->frozen[i] = PyLong_AsLong(PyList_GET_ITEM(L[L_FROZEN], i));
        if (PyErr_Occurred())
            return -1;
        if (load_bool(L[L_ACTIVE], i, &P->active[i]) < 0 || load_bool(L[L_FAULT], i, &P->fault[i]) < 0
                || load_bool(L[L_OK], i, &P->ok[i]) < 0 || load_bool(L[L_FLOOR_OFF], i, &P->floor_off[i]) < 0
                || load_bool(L[L_COMM], i, &P->comm[i]) < 0 || load_bool(L[L_LOST], i, &P->lost[i]) < 0)
            return -1;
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
        put_bool(L[L_COMM], i, P->comm[i]);
        put_bool(L[L_LOST], i, P->lost[i]);
        if (put_double(L[L_OUT], i, P->out[i]) < 0 || put_double(L[L_LOAD], i, P->load[i]) < 0
                || put_double(L[L_CORE_P], i, P->core_p[i]) < 0 || put_double(L[L_HELD], i, P->held[i]) < 0
                || put_double(L[L_HANDBACK], i, P->handback[i]) < 0 || put_long(L[L_MISSING], i, P->missing[i]) < 0
                || put_long(L[L_ZERO], i, P->zero[i]) < 0 || put_long(L[L_RELEASE], i, P->release[i]) < 0
                || put_long(L[L_SWITCHES], i, P->switches[i]) < 0
                || put_double(L[L_FLOOR_MEAN], i, P->floor_mean[i]) < 0 || put_long(L[L_FLOOR_N], i, P->floor_n[i]) < 0
                || put_long(L[L_FRAME_MISSING], i, P->frame_missing[i]) < 0
                || put_long(L[L_FROZEN], i, P->frozen[i]) < 0 || put_double(L[L_LAST_W], i, P->last_w[i]) < 0)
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

#endif
