/* One period of the four-channel ECU's reference speed in C: ecu.core.reference_speed.PyReferenceSpeed.update
 * (with _anchor, _median_ok, _n_agreeing, _learn_radius and _max_ok), operation for operation.
 *
 * Bit-identity with the Python reference is by construction and is tested (tests/test_reference_kernel.py), as
 * for controller_kernel.c: every Python float operation is one IEEE-754 double operation here, in the same order
 * and association; contraction into fused multiply-adds is off (setup.py and the pragma below).
 *
 * The state is the object's: the scalars are C members (the Python code reads and writes them by the same names),
 * the per-wheel lists it shares with the Python code (wheel_speed_mps, radius_scale, spike, ...) are read at the
 * start of a period and their changed items written back at its end. ``_tmp`` is the Python median's scratch
 * list: the compiled median sorts a C array instead and leaves it alone.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>

#include "reference_api.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

#include "py_items.h"

#define SPIKE_RESYNC 5
#define ANCHOR_MEASURE_CYCLES 10
#define ANCHOR_DECAY_MAX 0.8 /* reference_speed._ANCHOR_DECAY_MAX */
static const double DECEL_MAX_MPS2 = 1.2 * 9.81;

typedef struct {
    PyObject_HEAD
    /* published state */
    double speed_mps, accel_mps2, offset_mps2, drift_bound_mps;
    int anchor_wheel, anchors;
    char learning;
    /* private state */
    double a_hold, v_before;
    int anchor_n, anchor_measure, since_anchor, next_anchor;
    char started;
    /* configuration (set by PyReferenceSpeed.__init__) */
    double dt, r, k1, k2, b_max, agree, lat_max, learn_v, radius_k, scale_lo, scale_hi, k_up, k_down, stable;
    double impl_frac, impl_abs, step_max, drift_accel, drift_wheel, anchor_frac, anchor_v, k_anchor, settle_mps;
    double a_beta, wa_beta;
    int impl_n, anchor_min_n, anchor_max_n;
    /* the per-wheel lists */
    PyObject *wheel_speed_mps, *radius_scale, *spike, *prev, *spike_run, *above_run, *prev_v, *wheel_accel, *tmp;
    PyObject *gap_ring, *close_ring, *skipped;
} Ref;

#define D(name, field) {name, T_DOUBLE, offsetof(Ref, field), 0, NULL}
#define I(name, field) {name, T_INT, offsetof(Ref, field), 0, NULL}
#define B(name, field) {name, T_BOOL, offsetof(Ref, field), 0, NULL}
#define O(name, field) {name, T_OBJECT_EX, offsetof(Ref, field), 0, NULL}

static PyMemberDef ref_members[] = {
    D("speed_mps", speed_mps), D("accel_mps2", accel_mps2), D("offset_mps2", offset_mps2),
    D("drift_bound_mps", drift_bound_mps), I("anchor_wheel", anchor_wheel), I("anchors", anchors),
    B("learning", learning),
    D("_a_hold", a_hold), D("_v_before", v_before), I("_anchor_n", anchor_n), I("_anchor_measure", anchor_measure),
    I("_since_anchor", since_anchor), I("_next_anchor", next_anchor), B("_started", started),
    D("_dt", dt), D("_r", r), D("_k1", k1), D("_k2", k2), D("_b_max", b_max), D("_agree", agree),
    D("_lat_max", lat_max), D("_learn_v", learn_v), D("_radius_k", radius_k), D("_scale_lo", scale_lo),
    D("_scale_hi", scale_hi), D("_k_up", k_up), D("_k_down", k_down), D("_stable", stable),
    D("_impl_frac", impl_frac), D("_impl_abs", impl_abs), D("_step_max", step_max), D("_drift_accel", drift_accel),
    D("_drift_wheel", drift_wheel), D("_anchor_frac", anchor_frac), D("_anchor_v", anchor_v),
    D("_k_anchor", k_anchor), D("_settle_mps", settle_mps), D("_a_beta", a_beta), D("_wa_beta", wa_beta),
    I("_impl_n", impl_n), I("_anchor_min_n", anchor_min_n), I("_anchor_max_n", anchor_max_n),
    O("wheel_speed_mps", wheel_speed_mps), O("radius_scale", radius_scale), O("spike", spike), O("_prev", prev),
    O("_spike_run", spike_run), O("_above_run", above_run), O("_prev_v", prev_v), O("_wheel_accel", wheel_accel),
    O("_tmp", tmp), O("_gap_ring", gap_ring), O("_close_ring", close_ring), O("_skipped", skipped),
    {NULL}
};

#define N_REF_LISTS 12
static PyObject **ref_lists(Ref *self, int i)
{
    PyObject **all[] = {&self->wheel_speed_mps, &self->radius_scale, &self->spike, &self->prev, &self->spike_run,
                        &self->above_run, &self->prev_v, &self->wheel_accel, &self->tmp, &self->gap_ring,
                        &self->close_ring, &self->skipped};
    return i < N_REF_LISTS ? all[i] : NULL;
}

static int ref_traverse(Ref *self, visitproc visit, void *arg)
{
    for (int i = 0; i < N_REF_LISTS; i++)
        Py_VISIT(*ref_lists(self, i));
    return 0;
}

static int ref_clear(Ref *self)
{
    for (int i = 0; i < N_REF_LISTS; i++)
        Py_CLEAR(*ref_lists(self, i));
    return 0;
}

static void ref_dealloc(Ref *self)
{
    PyObject_GC_UnTrack(self);
    ref_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ------------------------------------------------------------------ helpers */

static int load_doubles(PyObject *list, double *out, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PyList_GET_ITEM(list, i));
        if (out[i] == -1.0 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

static int load_ints(PyObject *list, long *out)
{
    for (Py_ssize_t i = 0; i < 4; i++) {
        out[i] = PyLong_AsLong(PyList_GET_ITEM(list, i));
        if (out[i] == -1 && PyErr_Occurred())
            return -1;
    }
    return 0;
}

/* py_items.h's put_double / put_long against the value this kernel wrote last (its C state) instead of the
 * list's: the same item written only when it changed, without reading the Python object back */
static int put_double_was(PyObject *list, Py_ssize_t i, double x, double was)
{
    if (memcmp(&x, &was, sizeof x) == 0 && PyFloat_CheckExact(PyList_GET_ITEM(list, i)))
        return 0;
    PyObject *f = PyFloat_FromDouble(x);
    if (f == NULL)
        return -1;
    PyObject *old = PyList_GET_ITEM(list, i);
    PyList_SET_ITEM(list, i, f);
    Py_XDECREF(old);
    return 0;
}

static int put_long_was(PyObject *list, Py_ssize_t i, long x, long was)
{
    if (x == was)
        return 0;
    PyObject *o = PyLong_FromLong(x);
    if (o == NULL)
        return -1;
    PyObject *old = PyList_GET_ITEM(list, i);
    PyList_SET_ITEM(list, i, o);
    Py_XDECREF(old);
    return 0;
}

static int is_list(PyObject *o, Py_ssize_t n)
{
    return o != NULL && PyList_CheckExact(o) && PyList_GET_SIZE(o) >= n;
}

/* _median_in_place: insertion sort of t[:n], then the median (0.0 for none) */
static double median(double *t, int n)
{
    for (int i = 1; i < n; i++) {
        double x = t[i];
        int j = i - 1;
        while (j >= 0 && t[j] > x) {
            t[j + 1] = t[j];
            j--;
        }
        t[j + 1] = x;
    }
    if (n == 0)
        return 0.0;
    return n % 2 ? t[n / 2] : 0.5 * (t[n / 2 - 1] + t[n / 2]);
}

/* what one period works on: the lists' items, loaded once */
typedef struct {
    double w[4], vw[4], scale[4], prev[4], prev_v[4], wacc[4];
    double vw0[4], scale0[4], prev0[4], prev_v0[4], wacc0[4];
    long spike_run[4], above[4], spike_run0[4], above0[4], skipped[4], skipped0[4];
    int ok[4], spike[4];
} Period;

static void end_anchor(Ref *self, int w)
{
    self->anchor_wheel = -1;
    self->since_anchor = 0;
    self->anchors += 1;
    self->drift_bound_mps = 0.0;
    self->next_anchor = 5 - w;
}

/* PyReferenceSpeed._anchor; -1.0 with an exception set on an error (the estimate itself is never negative here:
 * the caller clips only afterwards, so the error is told by PyErr_Occurred) */
static double anchor(Ref *self, Period *P, double v, int inertial_ok)
{
    int w = self->anchor_wheel;
    if (w < 0) {
        if (v > self->anchor_v && self->drift_bound_mps > self->anchor_frac * v) {
            int cand = self->next_anchor;
            if (cand < 0 || cand > 3) {
                PyErr_SetString(PyExc_IndexError, "ReferenceSpeed: _next_anchor is not a wheel");
                return -1.0;
            }
            if (!P->ok[cand])
                cand = 5 - cand;
            if (cand < 0 || cand > 3) {
                PyErr_SetString(PyExc_IndexError, "ReferenceSpeed: _next_anchor is not a wheel");
                return -1.0;
            }
            if (P->ok[cand]) {
                self->anchor_wheel = cand;
                self->anchor_n = 0;
                self->anchor_measure = 0;
            }
        }
        return v;
    }
    if (w > 3) {
        PyErr_SetString(PyExc_IndexError, "ReferenceSpeed: anchor_wheel is not a wheel");
        return -1.0;
    }
    if (!P->ok[w]) {
        self->anchor_wheel = -1;
        return v;
    }
    int n = self->anchor_n;
    double gap = P->vw[w] - v;
    PyObject *ring = self->gap_ring;
    Py_ssize_t len = PyList_GET_SIZE(ring);
    Py_ssize_t slot = n % len;
    double old = PyFloat_AsDouble(PyList_GET_ITEM(ring, slot));
    if (old == -1.0 && PyErr_Occurred())
        return -1.0;
    double closing = gap - old;
    if (put_double_was(ring, slot, gap, old) < 0)
        return -1.0;
    double before = PyFloat_AsDouble(PyList_GET_ITEM(self->close_ring, slot));
    if (before == -1.0 && PyErr_Occurred())
        return -1.0;
    if (put_double_was(self->close_ring, slot, closing, before) < 0)
        return -1.0;
    self->anchor_n = n = n + 1;
    if (self->anchor_measure == 0) {
        int settled = n > len && n >= self->anchor_min_n && closing < self->settle_mps;
        if (settled) {
            self->anchor_measure = 1;
            self->v_before = v;
        } else if (n >= self->anchor_max_n) {
            /* not settled: the rest of an exponential spin-up from two spans' closings (PyReferenceSpeed._anchor) */
            double q = n > 2 * len && before > 0.0 && closing > 0.0 ? closing / before : 1.0;
            double err = q <= ANCHOR_DECAY_MAX ? gap + closing * q / (1.0 - q) : 2.0 * self->drift_bound_mps + 1.0;
            if (-self->drift_bound_mps <= err && err <= self->drift_bound_mps)
                v += err;
            else if (gap > 0.0)
                v += gap;
            end_anchor(self, w);
        }
        return v;
    }
    v += self->k_anchor * (P->vw[w] - v);
    self->anchor_measure += 1;
    if (self->anchor_measure > ANCHOR_MEASURE_CYCLES) {
        if (!inertial_ok && self->since_anchor > 0) {
            double a = self->a_hold + (v - self->v_before) / ((double)self->since_anchor * self->dt);
            self->a_hold = a > 0.0 ? 0.0 : (a < -DECEL_MAX_MPS2 ? -DECEL_MAX_MPS2 : a);
        }
        end_anchor(self, w);
    }
    return v;
}

static void learn_radius(Ref *self, Period *P)
{
    const double r = self->r;
    double t[4];
    int n = 0;
    for (int i = 0; i < 4; i++)
        if (P->ok[i])
            t[n++] = P->w[i] * r;
    double raw_med = median(t, n);
    if (raw_med <= 0.0)
        return;
    for (int i = 0; i < 4; i++) {
        if (!P->ok[i])
            continue;
        double raw = P->w[i] * r;
        if (raw <= 0.0)
            continue;
        double s = P->scale[i] + self->radius_k * (raw_med / raw - P->scale[i]);
        double lo = self->scale_lo, hi = self->scale_hi;
        P->scale[i] = s < lo ? lo : (s > hi ? hi : s);
    }
}

static int store(Ref *self, Period *P)
{
    for (Py_ssize_t i = 0; i < 4; i++) {
        put_bool(self->spike, i, P->spike[i]);
        if (put_double_was(self->wheel_speed_mps, i, P->vw[i], P->vw0[i]) < 0
                || put_double_was(self->radius_scale, i, P->scale[i], P->scale0[i]) < 0
                || put_double_was(self->prev, i, P->prev[i], P->prev0[i]) < 0
                || put_double_was(self->prev_v, i, P->prev_v[i], P->prev_v0[i]) < 0
                || put_double_was(self->wheel_accel, i, P->wacc[i], P->wacc0[i]) < 0
                || put_long_was(self->spike_run, i, P->spike_run[i], P->spike_run0[i]) < 0
                || put_long_was(self->above_run, i, P->above[i], P->above0[i]) < 0
                || put_long_was(self->skipped, i, P->skipped[i], P->skipped0[i]) < 0)
            return -1;
    }
    return 0;
}

/* ------------------------------------------------------------------ update */

static int check_lists(Ref *self)
{
    if (!is_list(self->wheel_speed_mps, 4) || !is_list(self->radius_scale, 4) || !is_list(self->spike, 4)
            || !is_list(self->prev, 4) || !is_list(self->spike_run, 4) || !is_list(self->above_run, 4)
            || !is_list(self->prev_v, 4) || !is_list(self->wheel_accel, 4) || !is_list(self->gap_ring, 2)
            || !is_list(self->close_ring, PyList_GET_SIZE(self->gap_ring)) || !is_list(self->skipped, 4)) {
        PyErr_SetString(PyExc_RuntimeError, "ReferenceSpeed: its per-wheel lists are not as built");
        return -1;
    }
    return 0;
}

/* The update on C values (ref_update without its argument parsing; P holds the wheel speeds and wheel_ok):
 * 0 with the reference speed in *v_out, or -1 with an exception set. */
static int ref_step(Ref *self, Period *P_in, double ax, double ay, int inertial_ok, int braking, int abs_any,
                    double *v_out)
{
    Period P = *P_in;
    if (load_doubles(self->wheel_speed_mps, P.vw, 4) < 0 || load_doubles(self->radius_scale, P.scale, 4) < 0
            || load_doubles(self->prev, P.prev, 4) < 0 || load_doubles(self->prev_v, P.prev_v, 4) < 0
            || load_doubles(self->wheel_accel, P.wacc, 4) < 0 || load_ints(self->spike_run, P.spike_run) < 0
            || load_ints(self->above_run, P.above) < 0 || load_ints(self->skipped, P.skipped) < 0)
        return -1;
    memcpy(P.vw0, P.vw, sizeof P.vw);
    memcpy(P.scale0, P.scale, sizeof P.scale);
    memcpy(P.prev0, P.prev, sizeof P.prev);
    memcpy(P.prev_v0, P.prev_v, sizeof P.prev_v);
    memcpy(P.wacc0, P.wacc, sizeof P.wacc);
    memcpy(P.spike_run0, P.spike_run, sizeof P.spike_run);
    memcpy(P.above0, P.above, sizeof P.above);
    memcpy(P.skipped0, P.skipped, sizeof P.skipped);

    const double dt = self->dt, r = self->r;
    /* 1. corrected wheel speeds, spikes rejected */
    int n_ok = 0;
    const int started = self->started;
    for (int i = 0; i < 4; i++) {
        P.spike[i] = 0;
        if (!P.ok[i]) {
            P.spike_run[i] = 0;
            P.skipped[i] += 1;
            continue;
        }
        double raw = P.w[i] * r;
        const long n = P.skipped[i] + 1;  /* the last sample taken is n periods old */
        if (started && fabs(raw - P.prev[i]) > self->step_max * (double)n && P.spike_run[i] < SPIKE_RESYNC) {
            P.spike_run[i] += 1;
            P.spike[i] = 1;
            P.skipped[i] = n;
            continue;
        }
        P.spike_run[i] = 0;
        P.prev[i] = raw;
        double vi = raw * P.scale[i];
        if (started) {
            double acc = (vi - P.prev_v[i]) / (dt * (double)n);
            P.wacc[i] += self->wa_beta * (acc - P.wacc[i]);
        }
        P.skipped[i] = 0;
        P.prev_v[i] = vi;
        P.vw[i] = vi;
        n_ok += 1;
    }
    if (!self->started) {
        if (n_ok > 0) {
            self->started = 1;
            double best = 0.0;
            for (int i = 0; i < 4; i++)
                if (P.ok[i] && P.vw[i] > best)
                    best = P.vw[i];
            self->speed_mps = best;
        }
        if (store(self, &P) < 0)
            return -1;
        *v_out = self->speed_mps;
        return 0;
    }
    const double v_old = self->speed_mps;
    double v = v_old;
    const double a_in = inertial_ok ? ax - self->offset_mps2 : self->a_hold;
    /* 2. unbraked rolling: observer of speed and offset, radius learning */
    self->learning = 0;
    int stable_now = 1;
    if (!braking && !abs_any && n_ok >= 2) {
        double t[4];
        int n = 0;
        for (int i = 0; i < 4; i++)
            if (P.ok[i] && !P.spike[i])
                t[n++] = P.vw[i];
        const double med = median(t, n);
        const double tol = self->agree * med + self->impl_abs;
        int agree = 0;
        for (int i = 0; i < 4; i++)
            if (P.ok[i] && !P.spike[i] && fabs(P.vw[i] - med) <= tol)
                agree += 1;
        const double z = med;
        if (agree >= 2) {
            double e = z - v;
            if (inertial_ok)
                v += dt * (a_in + self->k1 * e);
            else
                v += dt * self->k1 * e;
            if (inertial_ok) {
                double b = self->offset_mps2 - dt * self->k2 * e;
                self->offset_mps2 = (-self->b_max <= b && b <= self->b_max) ? b
                                    : (b > 0.0 ? self->b_max : -self->b_max);
            }
            if (med > self->learn_v && fabs(ay) < self->lat_max && agree == n_ok) {
                self->learning = 1;
                learn_radius(self, &P);
            }
        } else {
            v += dt * a_in;
        }
        self->drift_bound_mps = 0.0;
        self->anchor_wheel = -1;
        self->anchor_n = self->anchor_measure = 0;
        self->since_anchor = 0;
    } else {
        /* 3. braking: integrated deceleration, lifted by the fastest plausible wheel */
        v += dt * a_in;
        double z = -1.0;
        const double top = v + (v * self->impl_frac + self->impl_abs);
        for (int i = 0; i < 4; i++) {
            if (!P.ok[i] || P.spike[i])
                continue;
            double vi = P.vw[i];
            if (vi > top) {
                P.above[i] += 1;
                if (P.above[i] < self->impl_n)
                    continue;
            } else if (P.above[i]) {
                P.above[i] = 0;
            }
            if (vi > z)
                z = vi;
        }
        int lifted = 0;
        stable_now = 0;
        if (z >= 0.0) {
            double y = z - v;
            if (y > 0.0) {
                v += self->k_up * y;
                lifted = 1;
            } else if (!inertial_ok && !abs_any && -y < self->stable * v) {
                stable_now = 1;
                v += self->k_down * y;
            }
        }
        if (lifted || stable_now)
            self->drift_bound_mps = 0.0;
        else
            self->drift_bound_mps += dt * (inertial_ok ? self->drift_accel : self->drift_wheel);
        self->since_anchor = stable_now ? 0 : self->since_anchor + 1;
        v = anchor(self, &P, v, inertial_ok);
        if (PyErr_Occurred())
            return -1;
    }
    if (v < 0.0)
        v = 0.0;
    self->speed_mps = v;
    const double acc = (v - v_old) / dt;
    self->accel_mps2 += self->a_beta * (acc - self->accel_mps2);
    if (stable_now) {
        double a = self->accel_mps2;
        self->a_hold = a > 0.0 ? 0.0 : (a < -DECEL_MAX_MPS2 ? -DECEL_MAX_MPS2 : a);
    }
    if (store(self, &P) < 0)
        return -1;
    *v_out = v;
    return 0;
}

static PyObject *ref_update(Ref *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "update(wheel_speed_radps, wheel_ok, accel_x_mps2, accel_y_mps2, "
                        "inertial_ok, braking, abs_any) takes 7 arguments");
        return NULL;
    }
    if (check_lists(self) < 0)
        return NULL;
    Period P;
    for (int i = 0; i < 4; i++)
        if (item_double(args[0], i, &P.w[i]) < 0 || item_truth(args[1], i, &P.ok[i]) < 0)
            return NULL;
    const double ax = PyFloat_AsDouble(args[2]);
    if (ax == -1.0 && PyErr_Occurred())
        return NULL;
    const double ay = PyFloat_AsDouble(args[3]);
    if (ay == -1.0 && PyErr_Occurred())
        return NULL;
    const int inertial_ok = PyObject_IsTrue(args[4]), braking = PyObject_IsTrue(args[5]);
    const int abs_any = PyObject_IsTrue(args[6]);
    if (inertial_ok < 0 || braking < 0 || abs_any < 0)
        return NULL;
    double v;
    if (ref_step(self, &P, ax, ay, inertial_ok, braking, abs_any, &v) < 0)
        return NULL;
    return PyFloat_FromDouble(v);
}

static PyObject *ref_get_wheel_accel(Ref *self, void *Py_UNUSED(closure))
{
    if (self->wheel_accel == NULL) {
        PyErr_SetString(PyExc_AttributeError, "_wheel_accel");
        return NULL;
    }
    Py_INCREF(self->wheel_accel);
    return self->wheel_accel;
}

static PyGetSetDef ref_getset[] = {
    {"wheel_accel_mps2", (getter)ref_get_wheel_accel, NULL,
     PyDoc_STR("Filtered circumferential acceleration of each corrected wheel speed (m/s^2): _wheel_accel, as "
               "PyReferenceSpeed.wheel_accel_mps2."), NULL},
    {NULL}
};

static PyMethodDef ref_methods[] = {
    {"update", (PyCFunction)(void (*)(void))ref_update, METH_FASTCALL,
     PyDoc_STR("update(wheel_speed_radps, wheel_ok, accel_x_mps2, accel_y_mps2, inertial_ok, braking, abs_any): "
               "one period; returns the reference speed in m/s (see PyReferenceSpeed.update, to which it is "
               "bit-identical).")},
    {NULL}
};

static PyTypeObject RefType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.core._native.reference_kernel.ReferenceSpeedCore",
    .tp_doc = PyDoc_STR("State and period update of the four-channel ECU's reference speed, compiled."),
    .tp_basicsize = sizeof(Ref),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)ref_dealloc,
    .tp_traverse = (traverseproc)ref_traverse,
    .tp_clear = (inquiry)ref_clear,
    .tp_methods = ref_methods,
    .tp_members = ref_members,
    .tp_getset = ref_getset,
};

/* ------------------------------------------------------------------ the C API (reference_api.h) */

static int api_update(PyObject *obj, const double *w, const int *ok, double ax, double ay, int inertial_ok,
                      int braking, int abs_any, double *v_out)
{
    Ref *self = (Ref *)obj;
    if (check_lists(self) < 0)
        return -1;
    Period P;
    for (int i = 0; i < 4; i++) {
        P.w[i] = w[i];
        P.ok[i] = ok[i];
    }
    return ref_step(self, &P, ax, ay, inertial_ok, braking, abs_any, v_out);
}

static void api_state(PyObject *obj, RefState *out)
{
    Ref *self = (Ref *)obj;
    out->speed_mps = self->speed_mps;
    out->accel_mps2 = self->accel_mps2;
    out->offset_mps2 = self->offset_mps2;
    out->anchor_wheel = self->anchor_wheel;
    out->wheel_speed_mps = self->wheel_speed_mps;
    out->wheel_accel_mps2 = self->wheel_accel;
}

static void api_set_speed(PyObject *obj, double speed_mps)
{
    ((Ref *)obj)->speed_mps = speed_mps;
}

static ReferenceApi reference_api = {&RefType, api_update, api_state, api_set_speed};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.core._native.reference_kernel",
    .m_doc = PyDoc_STR("The four-channel reference speed's update, compiled from the same operations as the "
                       "Python one."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_reference_kernel(void)
{
    if (PyType_Ready(&RefType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&RefType);
    if (PyModule_AddObject(mod, "ReferenceSpeedCore", (PyObject *)&RefType) < 0) {
        Py_DECREF(&RefType);
        Py_DECREF(mod);
        return NULL;
    }
    PyObject *cap = PyCapsule_New(&reference_api, REFERENCE_API_CAPSULE, NULL);
    if (cap == NULL || PyModule_AddObject(mod, "_C_API", cap) < 0) {
        Py_XDECREF(cap);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
