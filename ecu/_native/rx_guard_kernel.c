/* The guarded receive check in C: ecu.rx_guard's SequenceTracker (alive-counter verdict and commit, the resync
 * chain) and GuardedReceiver.decode (route by ID, the frame's decode, the counter check, the plausibility hook,
 * the counting), one call per received frame. ecu/rx_guard.py stays the reference: the same order of checks, the
 * same verdicts, counters and state after every frame (tests/test_rx_guard_kernel.py drives both with the same
 * random frame streams).
 *
 * What stays Python: the frame's decode (the C codec of frame_kernel.c, or its generated Python function) and the
 * plausibility check are called as the Python calls them; an exception either raises propagates as in Python.
 * Counters are C long long (a Python int never overflows; 2^63 frames do not arrive).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif

/* Python's a % m for m > 0: never negative. */
static long long py_mod(long long a, long long m)
{
    long long r = a % m;
    return r < 0 ? r + m : r;
}

/* ------------------------------------------------------------------------------------------ Tracker */

typedef struct {
    PyObject_HEAD
    int max_delta, modulus, resync_frames;
    int has_last, has_chain;
    long long last, chain_last, chain_len;
    long long accepted, lost, repeated, skipped, resyncs;
    PyObject *r_repeated, *r_skipped;  /* RejectReason.COUNTER_REPEATED, COUNTER_SKIPPED */
} Tracker;

static PyTypeObject TrackerType;

static int tracker_traverse(Tracker *self, visitproc visit, void *arg)
{
    Py_VISIT(self->r_repeated);
    Py_VISIT(self->r_skipped);
    return 0;
}

static int tracker_clear(Tracker *self)
{
    Py_CLEAR(self->r_repeated);
    Py_CLEAR(self->r_skipped);
    return 0;
}

static void tracker_dealloc(Tracker *self)
{
    PyObject_GC_UnTrack(self);
    tracker_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Tracker(max_delta, modulus, resync_frames, COUNTER_REPEATED, COUNTER_SKIPPED): the bounds are checked by the
 * Python SequenceTracker, which the receiver builds first (its ValueError messages). */
static int tracker_init(Tracker *self, PyObject *args, PyObject *kwds)
{
    int max_delta, modulus, resync_frames;
    PyObject *rep, *skip;
    if (!PyArg_ParseTuple(args, "iiiOO", &max_delta, &modulus, &resync_frames, &rep, &skip))
        return -1;
    if (modulus < 2 || !(1 <= max_delta && max_delta < modulus / 2) || resync_frames < 2) {
        PyErr_SetString(PyExc_ValueError, "Tracker: 1 <= max_delta < modulus // 2, resync_frames >= 2");
        return -1;
    }
    tracker_clear(self);
    self->max_delta = max_delta;
    self->modulus = modulus;
    self->resync_frames = resync_frames;
    self->has_last = self->has_chain = 0;
    self->last = self->chain_last = self->chain_len = 0;
    self->accepted = self->lost = self->repeated = self->skipped = self->resyncs = 0;
    Py_INCREF(rep);
    Py_INCREF(skip);
    self->r_repeated = rep;
    self->r_skipped = skip;
    return 0;
}

/* SequenceTracker.verdict: NULL (may be accepted, *periods set) or the reason (borrowed); no state change. */
static PyObject *t_verdict(const Tracker *t, long long counter, long long *periods)
{
    if (!t->has_last) {
        *periods = 1;
        return NULL;
    }
    const long long m = t->modulus;
    const long long d = py_mod(counter - t->last, m);
    if (d == 0) {
        *periods = 0;
        return t->r_repeated;
    }
    if (d <= t->max_delta) {
        *periods = d;
        return NULL;
    }
    if (t->has_chain && t->chain_len + 1 >= t->resync_frames) {
        const long long dc = py_mod(counter - t->chain_last, m);
        if (1 <= dc && dc <= t->max_delta) {
            *periods = dc;  /* the sender really moved on: follow it */
            return NULL;
        }
    }
    *periods = 0;
    return t->r_skipped;
}

/* SequenceTracker.accept */
static void t_accept(Tracker *t, long long counter, long long periods)
{
    if (t->has_last) {
        const long long d = py_mod(counter - t->last, t->modulus);
        if (d <= t->max_delta) {
            t->lost += d - 1;
        } else {
            t->resyncs += 1;
            t->lost += periods - 1;
        }
    }
    t->last = counter;
    t->has_last = 1;
    t->has_chain = 0;
    t->chain_len = 0;
    t->accepted += 1;
}

/* SequenceTracker.reject */
static void t_reject(Tracker *t, long long counter, PyObject *reason)
{
    if (reason == t->r_repeated) {
        t->repeated += 1;
        return;
    }
    t->skipped += 1;
    if (t->has_chain) {
        const long long dc = py_mod(counter - t->chain_last, t->modulus);
        if (1 <= dc && dc <= t->max_delta) {
            t->chain_len += 1;
            t->chain_last = counter;
            return;
        }
    }
    t->chain_len = 1;
    t->chain_last = counter;
    t->has_chain = 1;
}

static int as_counter(PyObject *o, long long *out)
{
    *out = PyLong_AsLongLong(o);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *tracker_verdict(Tracker *self, PyObject *arg)
{
    long long counter, periods;
    if (as_counter(arg, &counter) < 0)
        return NULL;
    PyObject *reason = t_verdict(self, counter, &periods);
    return Py_BuildValue("(OL)", reason ? reason : Py_None, periods);
}

static PyObject *tracker_accept(Tracker *self, PyObject *const *args, Py_ssize_t nargs)
{
    long long counter, periods;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "accept(counter, periods)");
        return NULL;
    }
    if (as_counter(args[0], &counter) < 0 || as_counter(args[1], &periods) < 0)
        return NULL;
    t_accept(self, counter, periods);
    Py_RETURN_NONE;
}

static PyObject *tracker_reject(Tracker *self, PyObject *const *args, Py_ssize_t nargs)
{
    long long counter;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "reject(counter, reason)");
        return NULL;
    }
    if (as_counter(args[0], &counter) < 0)
        return NULL;
    t_reject(self, counter, args[1]);
    Py_RETURN_NONE;
}

static PyObject *tracker_check(Tracker *self, PyObject *arg)
{
    long long counter, periods;
    if (as_counter(arg, &counter) < 0)
        return NULL;
    PyObject *reason = t_verdict(self, counter, &periods);
    if (reason == NULL) {
        t_accept(self, counter, periods);
        Py_RETURN_NONE;
    }
    t_reject(self, counter, reason);
    Py_INCREF(reason);
    return reason;
}

static PyObject *tracker_reset(Tracker *self, PyObject *Py_UNUSED(ignored))
{
    self->has_last = self->has_chain = 0;
    self->chain_len = 0;
    Py_RETURN_NONE;
}

static PyObject *get_opt(int has, long long v)
{
    if (!has)
        Py_RETURN_NONE;
    return PyLong_FromLongLong(v);
}

static int set_opt(PyObject *value, int *has, long long *v, const char *name)
{
    if (value == NULL) {
        PyErr_Format(PyExc_AttributeError, "cannot delete %s", name);
        return -1;
    }
    if (value == Py_None) {
        *has = 0;
        return 0;
    }
    long long x;
    if (as_counter(value, &x) < 0)
        return -1;
    *v = x;
    *has = 1;
    return 0;
}

static PyObject *tracker_get_last(Tracker *self, void *c) { return get_opt(self->has_last, self->last); }
static int tracker_set_last(Tracker *self, PyObject *v, void *c)
{
    return set_opt(v, &self->has_last, &self->last, "last");
}
static PyObject *tracker_get_chain(Tracker *self, void *c) { return get_opt(self->has_chain, self->chain_last); }
static int tracker_set_chain(Tracker *self, PyObject *v, void *c)
{
    return set_opt(v, &self->has_chain, &self->chain_last, "chain_last");
}

static PyGetSetDef tracker_getset[] = {
    {"last", (getter)tracker_get_last, (setter)tracker_set_last, "last accepted counter, or None", NULL},
    {"chain_last", (getter)tracker_get_chain, (setter)tracker_set_chain,
     "last counter of the candidate sequence, or None", NULL},
    {NULL}
};

static PyMemberDef tracker_members[] = {
    {"max_delta", T_INT, offsetof(Tracker, max_delta), READONLY, NULL},
    {"modulus", T_INT, offsetof(Tracker, modulus), READONLY, NULL},
    {"resync_frames", T_INT, offsetof(Tracker, resync_frames), READONLY, NULL},
    {"chain_len", T_LONGLONG, offsetof(Tracker, chain_len), 0, NULL},
    {"accepted", T_LONGLONG, offsetof(Tracker, accepted), 0, NULL},
    {"lost", T_LONGLONG, offsetof(Tracker, lost), 0, NULL},
    {"repeated", T_LONGLONG, offsetof(Tracker, repeated), 0, NULL},
    {"skipped", T_LONGLONG, offsetof(Tracker, skipped), 0, NULL},
    {"resyncs", T_LONGLONG, offsetof(Tracker, resyncs), 0, NULL},
    {NULL}
};

static PyMethodDef tracker_methods[] = {
    {"verdict", (PyCFunction)tracker_verdict, METH_O, PyDoc_STR("verdict(counter) -> (reason or None, periods)")},
    {"accept", (PyCFunction)(void (*)(void))tracker_accept, METH_FASTCALL, PyDoc_STR("accept(counter, periods)")},
    {"reject", (PyCFunction)(void (*)(void))tracker_reject, METH_FASTCALL, PyDoc_STR("reject(counter, reason)")},
    {"check", (PyCFunction)tracker_check, METH_O, PyDoc_STR("check(counter): verdict and commit in one")},
    {"reset", (PyCFunction)tracker_reset, METH_NOARGS, PyDoc_STR("reset(): the next frame is the first")},
    {NULL}
};

static PyTypeObject TrackerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu._native.rx_guard_kernel.Tracker",
    .tp_doc = PyDoc_STR("ecu.rx_guard.SequenceTracker in C (same attributes, methods and state)."),
    .tp_basicsize = sizeof(Tracker),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)tracker_init,
    .tp_dealloc = (destructor)tracker_dealloc,
    .tp_traverse = (traverseproc)tracker_traverse,
    .tp_clear = (inquiry)tracker_clear,
    .tp_methods = tracker_methods,
    .tp_members = tracker_members,
    .tp_getset = tracker_getset,
};

/* ------------------------------------------------------------------------------------------ Receiver */

#define MAX_ROUTES 64
#define MAX_PAIRS 8

/* An ecu.rx_guard.StepCheck read once (a frozen dataclass: it does not change): npairs 0 = call the check. */
typedef struct {
    int npairs;
    double max_step;
    Py_ssize_t value[MAX_PAIRS], valid[MAX_PAIRS];
} Step;

typedef struct {
    PyObject_HEAD
    int nroutes;
    PyObject *index;                 /* dict frame ID -> route index (a Python int): the Python's _route keys */
    PyObject *decode[MAX_ROUTES];    /* the frame's decode(msg) */
    Tracker *tracker[MAX_ROUTES];    /* or NULL */
    PyObject *check[MAX_ROUTES];     /* plausibility(prev, new, periods), or NULL */
    Step step[MAX_ROUTES];           /* the check, where it is a StepCheck C can run */
    PyObject *attrs;                 /* the GuardedReceiver's __dict__: its counters and reject_counts */
    PyObject *last_values;           /* dict frame ID -> last accepted values (plausibility) */
    PyObject *reason_type;           /* RejectReason */
    PyObject *r_decode_error, *r_unknown_id, *r_out_of_range;
} Receiver;

static PyObject *s_arbitration_id, *s_alive_counter, *s_accepted, *s_rejected, *s_implausible, *s_reject_counts,
    *one;

static int receiver_traverse(Receiver *self, visitproc visit, void *arg)
{
    Py_VISIT(self->index);
    for (int i = 0; i < self->nroutes; i++) {
        Py_VISIT(self->decode[i]);
        Py_VISIT(self->tracker[i]);
        Py_VISIT(self->check[i]);
    }
    Py_VISIT(self->attrs);
    Py_VISIT(self->last_values);
    Py_VISIT(self->reason_type);
    Py_VISIT(self->r_decode_error);
    Py_VISIT(self->r_unknown_id);
    Py_VISIT(self->r_out_of_range);
    return 0;
}

static int receiver_clear(Receiver *self)
{
    Py_CLEAR(self->index);
    for (int i = 0; i < self->nroutes; i++) {
        Py_CLEAR(self->decode[i]);
        Py_CLEAR(self->tracker[i]);
        Py_CLEAR(self->check[i]);
    }
    self->nroutes = 0;
    Py_CLEAR(self->attrs);
    Py_CLEAR(self->last_values);
    Py_CLEAR(self->reason_type);
    Py_CLEAR(self->r_decode_error);
    Py_CLEAR(self->r_unknown_id);
    Py_CLEAR(self->r_out_of_range);
    return 0;
}

static void receiver_dealloc(Receiver *self)
{
    PyObject_GC_UnTrack(self);
    receiver_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* The StepCheck chk (of type step_type) as a Step, or npairs 0 where C does not take it (max_step not a float, more
 * than MAX_PAIRS pairs, an index that is not a plain int >= 0). */
static void read_step(PyObject *chk, PyObject *step_type, Step *out)
{
    out->npairs = 0;
    if (step_type == NULL || (PyObject *)Py_TYPE(chk) != step_type)
        return;
    PyObject *ms = PyObject_GetAttrString(chk, "max_step"), *pairs = PyObject_GetAttrString(chk, "pairs");
    Py_XDECREF(ms);  /* the check holds them */
    Py_XDECREF(pairs);
    if (ms == NULL || pairs == NULL) {
        PyErr_Clear();
        return;
    }
    if (!PyFloat_CheckExact(ms) || !PyTuple_CheckExact(pairs) || PyTuple_GET_SIZE(pairs) > MAX_PAIRS)
        return;
    const Py_ssize_t n = PyTuple_GET_SIZE(pairs);
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *pair = PyTuple_GET_ITEM(pairs, k);
        if (!PyTuple_CheckExact(pair) || PyTuple_GET_SIZE(pair) != 2 || !PyLong_CheckExact(PyTuple_GET_ITEM(pair, 0))
                || !PyLong_CheckExact(PyTuple_GET_ITEM(pair, 1)))
            return;
        out->value[k] = PyLong_AsSsize_t(PyTuple_GET_ITEM(pair, 0));
        out->valid[k] = PyLong_AsSsize_t(PyTuple_GET_ITEM(pair, 1));
        if (out->value[k] < 0 || out->valid[k] < 0) {
            PyErr_Clear();
            return;
        }
    }
    out->max_step = PyFloat_AS_DOUBLE(ms);
    out->npairs = (int)n;
    if (n == 0)  /* no pair: always plausible; calling it says so too */
        out->npairs = 0;
}

/* Receiver(routes, attrs, last_values, RejectReason, (DECODE_ERROR, UNKNOWN_ID, OUT_OF_RANGE)[, StepCheck]) with
 * routes the dict frame ID -> (decode, Tracker or None, plausibility or None) of GuardedReceiver._route and attrs
 * its instance __dict__ (accepted, rejected, implausible, reject_counts are read and written there, as the
 * Python's self.accepted += 1 does). */
static int receiver_init(Receiver *self, PyObject *args, PyObject *kwds)
{
    PyObject *routes, *rc, *lv, *rtype, *reasons, *step_type = NULL;
    if (!PyArg_ParseTuple(args, "O!O!O!OO!|O", &PyDict_Type, &routes, &PyDict_Type, &rc, &PyDict_Type, &lv, &rtype,
                          &PyTuple_Type, &reasons, &step_type))
        return -1;
    if (PyDict_GET_SIZE(routes) > MAX_ROUTES || PyTuple_GET_SIZE(reasons) != 3 || !PyType_Check(rtype)) {
        PyErr_SetString(PyExc_ValueError, "Receiver: at most 64 routes, 3 reasons, RejectReason a type");
        return -1;
    }
    receiver_clear(self);
    self->index = PyDict_New();
    if (self->index == NULL)
        return -1;
    Py_ssize_t pos = 0;
    PyObject *key, *route;
    while (PyDict_Next(routes, &pos, &key, &route)) {
        if (!PyTuple_Check(route) || PyTuple_GET_SIZE(route) != 3) {
            PyErr_SetString(PyExc_ValueError, "Receiver: a route is (decode, tracker or None, check or None)");
            return -1;
        }
        PyObject *dec = PyTuple_GET_ITEM(route, 0), *tr = PyTuple_GET_ITEM(route, 1),
                 *chk = PyTuple_GET_ITEM(route, 2);
        if (tr != Py_None && !PyObject_TypeCheck(tr, &TrackerType)) {
            PyErr_SetString(PyExc_TypeError, "Receiver: a route's tracker is a rx_guard_kernel.Tracker or None");
            return -1;
        }
        const int i = self->nroutes;
        PyObject *idx = PyLong_FromLong(i);
        if (idx == NULL || PyDict_SetItem(self->index, key, idx) < 0) {
            Py_XDECREF(idx);
            return -1;
        }
        Py_DECREF(idx);
        Py_INCREF(dec);
        self->decode[i] = dec;
        self->tracker[i] = tr == Py_None ? NULL : (Tracker *)Py_NewRef(tr);
        self->check[i] = chk == Py_None ? NULL : Py_NewRef(chk);
        read_step(chk, step_type, &self->step[i]);
        self->nroutes = i + 1;
    }
    self->attrs = Py_NewRef(rc);
    self->last_values = Py_NewRef(lv);
    self->reason_type = Py_NewRef(rtype);
    self->r_decode_error = Py_NewRef(PyTuple_GET_ITEM(reasons, 0));
    self->r_unknown_id = Py_NewRef(PyTuple_GET_ITEM(reasons, 1));
    self->r_out_of_range = Py_NewRef(PyTuple_GET_ITEM(reasons, 2));
    return 0;
}

/* self.<name> += 1 on the receiver's __dict__ */
static int bump(Receiver *self, PyObject *name)
{
    PyObject *n = PyDict_GetItemWithError(self->attrs, name);  /* borrowed */
    if (n == NULL) {
        if (!PyErr_Occurred())
            PyErr_SetObject(PyExc_AttributeError, name);
        return -1;
    }
    PyObject *n1 = PyNumber_InPlaceAdd(n, one);
    if (n1 == NULL)
        return -1;
    const int err = PyDict_SetItem(self->attrs, name, n1);
    Py_DECREF(n1);
    return err;
}

/* GuardedReceiver._reject: counted, and the reason returned (a new reference), or NULL on an error. */
static PyObject *reject(Receiver *self, PyObject *reason)
{
    if (bump(self, s_rejected) < 0)
        return NULL;
    PyObject *rc = PyDict_GetItemWithError(self->attrs, s_reject_counts);
    if (rc == NULL) {
        if (!PyErr_Occurred())
            PyErr_SetObject(PyExc_AttributeError, s_reject_counts);
        return NULL;
    }
    Py_INCREF(rc);
    PyObject *n = PyObject_GetItem(rc, reason);
    PyObject *n1 = n == NULL ? NULL : PyNumber_InPlaceAdd(n, one);
    Py_XDECREF(n);
    const int err = n1 == NULL ? -1 : PyObject_SetItem(rc, reason, n1);
    Py_XDECREF(n1);
    Py_DECREF(rc);
    if (err < 0)
        return NULL;
    return Py_NewRef(reason);
}

/* StepCheck.__call__ in C: 1 plausible, 0 not, -1 where Python must run it (an index out of a tuple, a valid bit
 * that is not a bool, a value that is not a float: what the codec never decodes). */
static int step_plausible(const Step *s, PyObject *prev, PyObject *res, long long periods)
{
    if (!PyTuple_Check(prev) || !PyTuple_Check(res))
        return -1;
    const Py_ssize_t np = PyTuple_GET_SIZE(prev), nr = PyTuple_GET_SIZE(res);
    const double step = s->max_step * (double)periods;  /* float * int: the int as a double, exact here */
    for (int k = 0; k < s->npairs; k++) {
        const Py_ssize_t v = s->value[k], ok = s->valid[k];
        if (v >= np || v >= nr || ok >= np || ok >= nr)
            return -1;
        PyObject *pv = PyTuple_GET_ITEM(prev, ok), *nv = PyTuple_GET_ITEM(res, ok);
        if (!PyBool_Check(pv) || !PyBool_Check(nv))
            return -1;
        if (pv == Py_False || nv == Py_False)
            continue;
        PyObject *px = PyTuple_GET_ITEM(prev, v), *nx = PyTuple_GET_ITEM(res, v);
        if (!PyFloat_CheckExact(px) || !PyFloat_CheckExact(nx))
            return -1;
        if (fabs(PyFloat_AS_DOUBLE(nx) - PyFloat_AS_DOUBLE(px)) > step)
            return 0;
    }
    return 1;
}

/* check(prev, res, periods) on the last accepted values of fid: 1 plausible (or nothing to compare with), 0 not,
 * -1 an error. */
static int plausible(PyObject *check, const Step *s, PyObject *prev, PyObject *res, long long periods)
{
    if (s->npairs) {
        const int ok = step_plausible(s, prev, res, periods);
        if (ok >= 0)
            return ok;
    }
    PyObject *p = PyLong_FromLongLong(periods);
    if (p == NULL)
        return -1;
    Py_INCREF(prev);  /* the check runs Python code, which could drop the dict's reference */
    PyObject *args[3] = {prev, res, p};
    PyObject *ok = PyObject_Vectorcall(check, args, 3, NULL);
    Py_DECREF(prev);
    Py_DECREF(p);
    if (ok == NULL)
        return -1;
    const int truth = PyObject_IsTrue(ok);
    Py_DECREF(ok);
    return truth;
}

/* The last accepted values of fid (borrowed) or NULL (none, or None); *err set on a lookup error. */
static PyObject *previous(Receiver *self, PyObject *fid, int *err)
{
    PyObject *prev = PyDict_GetItemWithError(self->last_values, fid);
    *err = prev == NULL && PyErr_Occurred();
    return prev == Py_None ? NULL : prev;
}

static PyObject *accepted(Receiver *self, PyObject *res)
{
    if (bump(self, s_accepted) < 0) {
        Py_DECREF(res);
        return NULL;
    }
    return res;
}

static PyObject *receiver_decode(Receiver *self, PyObject *msg)
{
    PyObject *fid = PyObject_GetAttr(msg, s_arbitration_id);
    PyObject *idx = NULL;
    if (fid != NULL) {
        idx = PyDict_GetItemWithError(self->index, fid);  /* borrowed */
    }
    if (idx == NULL && PyErr_Occurred()) {
        Py_XDECREF(fid);
        if (PyErr_ExceptionMatches(PyExc_AttributeError) || PyErr_ExceptionMatches(PyExc_TypeError)) {
            PyErr_Clear();  /* not a can.Message (no arbitration_id) or an unhashable id: malformed */
            return reject(self, self->r_decode_error);
        }
        return NULL;
    }
    if (idx == NULL) {
        Py_DECREF(fid);
        return reject(self, self->r_unknown_id);
    }
    const long i = PyLong_AsLong(idx);
    PyObject *res = PyObject_Vectorcall(self->decode[i], &msg, 1, NULL);
    if (res == NULL) {
        Py_DECREF(fid);
        return NULL;
    }
    if ((PyObject *)Py_TYPE(res) == self->reason_type) {
        Py_DECREF(fid);
        PyObject *r = reject(self, res);
        Py_DECREF(res);
        return r;
    }
    Tracker *t = self->tracker[i];
    if (t == NULL) {
        Py_DECREF(fid);
        return accepted(self, res);
    }
    PyObject *check = self->check[i];
    PyObject *c_o = PyObject_GetAttr(res, s_alive_counter);
    long long counter = 0;
    if (c_o == NULL || as_counter(c_o, &counter) < 0)
        goto error;
    Py_DECREF(c_o);
    c_o = NULL;
    int err;
    if (t->has_last) {
        const long long d = py_mod(counter - t->last, t->modulus);
        if (0 < d && d <= t->max_delta) {
            /* the usual frame, next in sequence: verdict (None, d) and accept, as the Python inlines them */
            if (check != NULL) {
                PyObject *prev = previous(self, fid, &err);
                if (err)
                    goto error;
                if (prev != NULL) {
                    const int ok = plausible(check, &self->step[i], prev, res, d);
                    if (ok < 0)
                        goto error;
                    if (!ok) {
                        Py_DECREF(fid);
                        Py_DECREF(res);
                        return bump(self, s_implausible) < 0 ? NULL : reject(self, self->r_out_of_range);
                    }
                }
                if (PyDict_SetItem(self->last_values, fid, res) < 0)
                    goto error;
            }
            if (d != 1)
                t->lost += d - 1;
            t->last = counter;
            if (t->chain_len) {
                t->has_chain = 0;
                t->chain_len = 0;
            }
            t->accepted += 1;
            Py_DECREF(fid);
            return accepted(self, res);
        }
    }
    long long periods;
    PyObject *reason = t_verdict(t, counter, &periods);
    if (reason != NULL) {
        t_reject(t, counter, reason);
        Py_DECREF(fid);
        Py_DECREF(res);
        return reject(self, reason);
    }
    if (check != NULL) {
        PyObject *prev = previous(self, fid, &err);
        if (err)
            goto error;
        /* after a resync the sender was away for an unknown time: nothing to compare with */
        const int resync = t->has_last && py_mod(counter - t->last, t->modulus) > t->max_delta;
        if (prev != NULL && !resync) {
            const int ok = plausible(check, &self->step[i], prev, res, periods);
            if (ok < 0)
                goto error;
            if (!ok) {
                Py_DECREF(fid);
                Py_DECREF(res);
                return bump(self, s_implausible) < 0 ? NULL : reject(self, self->r_out_of_range);
            }
        }
        if (PyDict_SetItem(self->last_values, fid, res) < 0)
            goto error;
    }
    t_accept(t, counter, periods);
    Py_DECREF(fid);
    return accepted(self, res);
error:
    Py_XDECREF(c_o);
    Py_DECREF(fid);
    Py_DECREF(res);
    return NULL;
}

static PyMethodDef receiver_methods[] = {
    {"decode", (PyCFunction)receiver_decode, METH_O,
     PyDoc_STR("decode(msg): the decoded values or the RejectReason (GuardedReceiver.decode).")},
    {NULL}
};

static PyTypeObject ReceiverType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu._native.rx_guard_kernel.Receiver",
    .tp_doc = PyDoc_STR("ecu.rx_guard.GuardedReceiver's decode and counters in C."),
    .tp_basicsize = sizeof(Receiver),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)receiver_init,
    .tp_dealloc = (destructor)receiver_dealloc,
    .tp_traverse = (traverseproc)receiver_traverse,
    .tp_clear = (inquiry)receiver_clear,
    .tp_methods = receiver_methods,
};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu._native.rx_guard_kernel",
    .m_doc = PyDoc_STR("ecu.rx_guard's alive-counter tracker and guarded receive check in C."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_rx_guard_kernel(void)
{
    if (!(s_arbitration_id = PyUnicode_InternFromString("arbitration_id"))
            || !(s_alive_counter = PyUnicode_InternFromString("alive_counter"))
            || !(s_accepted = PyUnicode_InternFromString("accepted"))
            || !(s_rejected = PyUnicode_InternFromString("rejected"))
            || !(s_implausible = PyUnicode_InternFromString("implausible"))
            || !(s_reject_counts = PyUnicode_InternFromString("reject_counts")) || !(one = PyLong_FromLong(1)))
        return NULL;
    if (PyType_Ready(&TrackerType) < 0 || PyType_Ready(&ReceiverType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&TrackerType);
    Py_INCREF(&ReceiverType);
    if (PyModule_AddObject(mod, "Tracker", (PyObject *)&TrackerType) < 0
            || PyModule_AddObject(mod, "Receiver", (PyObject *)&ReceiverType) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
