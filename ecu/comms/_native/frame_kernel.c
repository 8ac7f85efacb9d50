/* The compiled codec's hot path in C: encode and decode of one DBC frame from a table derived at load time from
 * the cantools Message (ecu.comms.compiled.native_tables; no layout is written here), bit-identical to the
 * generated Python functions of ecu.comms.compiled, which stay the reference and the slow path.
 *
 * The C path takes the common case only: a tuple or list of plain floats / ints / bools to encode, a can.Message
 * with plain int / bool / bytes fields to decode, values that need no error. Everything else (a value to refuse,
 * an odd type, a malformed message, an exception from the tracker it must map) is handed to the Python function,
 * so every error, message and reject is the Python codec's by construction. Tested against it and against
 * cantools on 10^5 signal sets and raw payloads per frame (tests/test_codec_compiled.py, test_frame_kernel.py).
 *
 * Supported frames (the rest stay Python): little-endian integer signals of at most 53 bits in at most 8 bytes
 * (a CAN FD frame: at most 64), identity or linear scaling, no multiplexing, conversions none / bool / a value
 * table, E2E profile 2 with the CRC in byte 0 and the counter in the low nibble of byte 1. A frame of up to 8
 * bytes is one 64-bit word; a longer one is read and written field by field, each field through the at most 8
 * bytes it spans (53 bits from any bit of a byte end within 60 bits), which is what Python's one int does.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

#define MAX_FIELDS 64
#define MAX_LENGTH 64  /* a CAN FD frame's data */
enum { PHYS = 0, BOOL = 1, ENUM = 2, ROLL = 3 };          /* encode policy */
enum { SC_IDENTITY = 0, SC_LINEAR = 1 };                   /* cantools conversion */
enum { CV_NONE = 0, CV_BOOL = 1, CV_TABLE = 2 };           /* decode conversion */

typedef struct {
    int kind, scaling, conv, pos, bits, is_signed, dec_check;
    double lo, hi, scale, offset, dec_lo, dec_hi;
    PyObject *table;  /* dict raw -> value (CV_TABLE) */
} Field;

typedef struct {
    PyObject_HEAD
    long frame_id;
    int is_extended, length, nfields, e2e, is_fd, brs;
    Field f[MAX_FIELDS];
    uint8_t data_ids[16];
    PyObject *py_encode, *py_decode, *msg_type, *tuple_cls;
    PyObject *r_unknown_id, *r_decode_error, *r_bad_dlc, *r_bad_crc, *r_out_of_range;
    PyObject *frame_id_obj, *is_ext_obj, *dlc_obj;
} Frame;

static uint8_t T[256];  /* CRC-8/H2F, poly 0x2F, MSB first */
static PyObject *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_is_error_frame, *s_data, *s_dlc,
    *s_check, *s_timestamp, *s_channel, *s_is_fd, *s_is_rx, *s_bitrate_switch, *s_esi, *s_zero_float;
static PyObject *caught;  /* (AttributeError, TypeError, IndexError, ValueError): what the Python decode maps */

static int frame_traverse(Frame *self, visitproc visit, void *arg)
{
    for (int i = 0; i < self->nfields; i++)
        Py_VISIT(self->f[i].table);
    Py_VISIT(self->py_encode);
    Py_VISIT(self->py_decode);
    Py_VISIT(self->msg_type);
    Py_VISIT(self->tuple_cls);
    Py_VISIT(self->r_unknown_id);
    Py_VISIT(self->r_decode_error);
    Py_VISIT(self->r_bad_dlc);
    Py_VISIT(self->r_bad_crc);
    Py_VISIT(self->r_out_of_range);
    return 0;
}

static int frame_clear(Frame *self)
{
    for (int i = 0; i < self->nfields; i++)
        Py_CLEAR(self->f[i].table);
    Py_CLEAR(self->py_encode);
    Py_CLEAR(self->py_decode);
    Py_CLEAR(self->msg_type);
    Py_CLEAR(self->tuple_cls);
    Py_CLEAR(self->r_unknown_id);
    Py_CLEAR(self->r_decode_error);
    Py_CLEAR(self->r_bad_dlc);
    Py_CLEAR(self->r_bad_crc);
    Py_CLEAR(self->r_out_of_range);
    Py_CLEAR(self->frame_id_obj);
    Py_CLEAR(self->is_ext_obj);
    Py_CLEAR(self->dlc_obj);
    return 0;
}

static void frame_dealloc(Frame *self)
{
    PyObject_GC_UnTrack(self);
    frame_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int get_d(PyObject *t, Py_ssize_t i, double *out)
{
    *out = PyFloat_AsDouble(PyTuple_GET_ITEM(t, i));
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int get_i(PyObject *t, Py_ssize_t i, int *out)
{
    long v = PyLong_AsLong(PyTuple_GET_ITEM(t, i));
    if (v == -1 && PyErr_Occurred())
        return -1;
    *out = (int)v;
    return 0;
}

/* Frame(frame_id, is_extended, length, fields, data_ids or None, py_encode, py_decode, message_type, tuple_cls,
 *       reasons[, is_fd, bitrate_switch]) with fields a tuple of (kind, scaling, conv, pos, bits, is_signed,
 *       dec_check, lo, hi, scale, offset, dec_lo, dec_hi, table or None) and reasons (UNKNOWN_ID, DECODE_ERROR,
 *       BAD_DLC, BAD_CRC, OUT_OF_RANGE). */
static int frame_init(Frame *self, PyObject *args, PyObject *kwds)
{
    long frame_id;
    int is_ext, length, is_fd = 0, brs = 0;
    PyObject *fields, *ids, *py_enc, *py_dec, *mtype, *tcls, *reasons;
    if (!PyArg_ParseTuple(args, "lpiO!OOOOOO!|pp", &frame_id, &is_ext, &length, &PyTuple_Type, &fields, &ids,
                          &py_enc, &py_dec, &mtype, &tcls, &PyTuple_Type, &reasons, &is_fd, &brs))
        return -1;
    frame_clear(self);
    Py_ssize_t n = PyTuple_GET_SIZE(fields);
    if (length < 0 || length > (is_fd ? MAX_LENGTH : 8) || n < 1 || n > MAX_FIELDS
            || PyTuple_GET_SIZE(reasons) != 5 || (brs && !is_fd)) {
        PyErr_SetString(PyExc_ValueError, "Frame: length 0..8 (CAN FD: 0..64), 1..64 fields, 5 reject reasons, "
                                          "bit rate switch only on CAN FD");
        return -1;
    }
    self->is_fd = is_fd;
    self->brs = brs;
    self->frame_id = frame_id;
    self->is_extended = is_ext;
    self->length = length;
    self->nfields = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *t = PyTuple_GET_ITEM(fields, i);
        Field *f = &self->f[i];
        if (!PyTuple_Check(t) || PyTuple_GET_SIZE(t) != 14) {
            PyErr_SetString(PyExc_ValueError, "Frame: a field is a 14-tuple");
            return -1;
        }
        if (get_i(t, 0, &f->kind) < 0 || get_i(t, 1, &f->scaling) < 0 || get_i(t, 2, &f->conv) < 0
                || get_i(t, 3, &f->pos) < 0 || get_i(t, 4, &f->bits) < 0 || get_i(t, 5, &f->is_signed) < 0
                || get_i(t, 6, &f->dec_check) < 0 || get_d(t, 7, &f->lo) < 0 || get_d(t, 8, &f->hi) < 0
                || get_d(t, 9, &f->scale) < 0 || get_d(t, 10, &f->offset) < 0 || get_d(t, 11, &f->dec_lo) < 0
                || get_d(t, 12, &f->dec_hi) < 0)
            return -1;
        if (f->bits < 1 || f->bits > 53 || f->pos < 0 || f->pos + f->bits > 8 * length || f->kind < 0
                || f->kind > 3 || f->scaling < 0 || f->scaling > 1 || f->conv < 0 || f->conv > 2) {
            PyErr_SetString(PyExc_ValueError, "Frame: a field's layout is outside what the C codec takes");
            return -1;
        }
        PyObject *table = PyTuple_GET_ITEM(t, 13);
        f->table = NULL;
        if (f->conv == CV_TABLE) {
            if (!PyDict_Check(table)) {
                PyErr_SetString(PyExc_ValueError, "Frame: a value-table field needs its dict");
                return -1;
            }
            Py_INCREF(table);
            f->table = table;
        }
        self->nfields = (int)i + 1;
    }
    self->e2e = ids != Py_None;
    if (self->e2e) {
        if (!PyTuple_Check(ids) || PyTuple_GET_SIZE(ids) != 16 || length < 2) {
            PyErr_SetString(PyExc_ValueError, "Frame: E2E needs 16 data IDs and 2+ bytes");
            return -1;
        }
        for (int i = 0; i < 16; i++) {
            long v = PyLong_AsLong(PyTuple_GET_ITEM(ids, i));
            if (v == -1 && PyErr_Occurred())
                return -1;
            if (v < 0 || v > 255) {
                PyErr_SetString(PyExc_ValueError, "Frame: data IDs are bytes");
                return -1;
            }
            self->data_ids[i] = (uint8_t)v;
        }
    }
    PyObject **slots[] = {&self->py_encode, &self->py_decode, &self->msg_type, &self->tuple_cls};
    PyObject *vals[] = {py_enc, py_dec, mtype, tcls};
    for (int i = 0; i < 4; i++) {
        Py_INCREF(vals[i]);
        *slots[i] = vals[i];
    }
    PyObject **rs[] = {&self->r_unknown_id, &self->r_decode_error, &self->r_bad_dlc, &self->r_bad_crc,
                       &self->r_out_of_range};
    for (int i = 0; i < 5; i++) {
        PyObject *r = PyTuple_GET_ITEM(reasons, i);
        Py_INCREF(r);
        *rs[i] = r;
    }
    self->frame_id_obj = PyLong_FromLong(frame_id);
    self->is_ext_obj = PyBool_FromLong(is_ext);
    self->dlc_obj = PyLong_FromLong(length);
    if (!self->frame_id_obj || !self->dlc_obj)
        return -1;
    if (!PyType_Check(mtype) || !PyType_Check(tcls) || !PyType_IsSubtype((PyTypeObject *)tcls, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "Frame: message_type and tuple_cls must be types (tuple_cls a tuple)");
        return -1;
    }
    return 0;
}

/* Python's round(x) for a float (float.__round__ without ndigits): half to even. x finite, |x| < 2^62. */
static int64_t py_round(double x)
{
    double rounded = round(x);
    if (fabs(x - rounded) == 0.5)
        rounded = 2.0 * round(x / 2.0);
    return (int64_t)rounded;
}

static uint8_t crc_of(const uint8_t *d, int length, const uint8_t *ids)
{
    uint8_t c = 0xFF;
    for (int i = 1; i < length; i++)
        c = T[c ^ d[i]];
    return T[c ^ ids[d[1] & 15]];
}

/* An int the generated code treats as a plain int: int itself, bool, or a subclass that keeps int's conversions,
 * comparisons and truth value (IntEnum, IntFlag: what int(v), v != int(v), isfinite(v), v < K and `if v` do
 * on it is what they do on its value). */
static int plain_int(PyObject *v, int64_t *out)
{
    if (!PyLong_CheckExact(v)) {
        if (!PyLong_Check(v))
            return 0;
        PyTypeObject *t = Py_TYPE(v);
        PyNumberMethods *n = t->tp_as_number, *ln = PyLong_Type.tp_as_number;
        if (!PyBool_Check(v) && (n == NULL || n->nb_int != ln->nb_int || n->nb_float != ln->nb_float
                                 || n->nb_index != ln->nb_index || n->nb_bool != ln->nb_bool
                                 || t->tp_richcompare != PyLong_Type.tp_richcompare))
            return 0;
    }
    int overflow = 0;
    long long ll = PyLong_AsLongLongAndOverflow(v, &overflow);
    if (overflow || (ll == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    if (ll > (1LL << 53) || ll < -(1LL << 53))  /* beyond what a double holds exactly */
        return 0;
    *out = ll;
    return 1;
}

/* One value to its raw field, or 0 where the Python codec must run (it refuses the value, or its type is not
 * plain). */
static int to_raw(const Field *f, PyObject *v, uint64_t *out)
{
    int64_t r;
    double x;
    int64_t iv;
    if (f->kind == PHYS) {
        if (PyFloat_CheckExact(v)) {
            x = PyFloat_AS_DOUBLE(v);
            if (!isfinite(x))
                return 0;
        } else if (plain_int(v, &iv)) {
            x = (double)iv;  /* exact: |iv| <= 2^53 */
        } else {
            return 0;
        }
        if (x < f->lo)
            x = f->lo;
        else if (x > f->hi)
            x = f->hi;
        if (f->scaling == SC_LINEAR)
            x = (x - f->offset) / f->scale;
        if (!(fabs(x) < 4.0e18))
            return 0;
        r = py_round(x);
    } else {
        if (!plain_int(v, &iv))
            return 0;
        if (f->kind == BOOL) {
            iv = iv != 0;
        } else if (f->kind == ROLL) {
            if (iv < 0)
                return 0;
            iv &= (int64_t)((1ULL << f->bits) - 1);
        } else if (!(f->lo <= (double)iv && (double)iv <= f->hi)) {
            return 0;
        }
        if (f->scaling == SC_LINEAR) {
            x = ((double)iv - f->offset) / f->scale;
            if (!(fabs(x) < 4.0e18))
                return 0;
            r = py_round(x);
        } else {
            r = iv;
        }
    }
    const uint64_t mask = (1ULL << f->bits) - 1;
    if (f->is_signed) {
        const int64_t half = (int64_t)1 << (f->bits - 1);
        if (r < -half || r > half - 1)
            return 0;
        *out = (uint64_t)r & mask;
    } else {
        if (r < 0 || (uint64_t)r > mask)
            return 0;
        *out = (uint64_t)r;
    }
    return 1;
}

static int set(PyObject *m, PyObject *name, PyObject *v)
{
    return PyObject_SetAttr(m, name, v);
}

static PyObject *frame_encode(Frame *self, PyObject *values)
{
    PyObject *seq = NULL;
    if (PyTuple_CheckExact(values) || PyList_CheckExact(values))
        seq = values;
    if (seq == NULL || PySequence_Fast_GET_SIZE(seq) != self->nfields)
        return PyObject_CallOneArg(self->py_encode, values);
    PyObject **items = PySequence_Fast_ITEMS(seq);
    uint8_t d[MAX_LENGTH] = {0};
    if (self->length <= 8) {
        uint64_t word = 0;
        for (int i = 0; i < self->nfields; i++) {
            uint64_t raw;
            if (!to_raw(&self->f[i], items[i], &raw))
                return PyObject_CallOneArg(self->py_encode, values);
            word |= raw << self->f[i].pos;
        }
        for (int i = 0; i < 8; i++)
            d[i] = (uint8_t)(word >> (8 * i));
    } else {
        for (int i = 0; i < self->nfields; i++) {
            uint64_t raw;
            if (!to_raw(&self->f[i], items[i], &raw))
                return PyObject_CallOneArg(self->py_encode, values);
            const int b = self->f[i].pos >> 3;
            const uint64_t v = raw << (self->f[i].pos & 7);  /* < 2^60: raw < 2^53 */
            for (int k = 0; k < 8 && b + k < self->length; k++)
                d[b + k] |= (uint8_t)(v >> (8 * k));
        }
    }
    if (self->e2e)
        d[0] = crc_of(d, self->length, self->data_ids) ^ 0xFF;
    PyObject *data = PyByteArray_FromStringAndSize((const char *)d, self->length);
    if (data == NULL)
        return NULL;
    /* as ecu.comms.codec._new_message: can.Message.__new__ (object's: tp_alloc), then its fields */
    PyTypeObject *mt = (PyTypeObject *)self->msg_type;
    PyObject *m = mt->tp_alloc(mt, 0);
    if (m == NULL) {
        Py_DECREF(data);
        return NULL;
    }
    if (set(m, s_timestamp, s_zero_float) < 0 || set(m, s_arbitration_id, self->frame_id_obj) < 0
            || set(m, s_is_extended_id, self->is_ext_obj) < 0 || set(m, s_is_remote_frame, Py_False) < 0
            || set(m, s_is_error_frame, Py_False) < 0 || set(m, s_channel, Py_None) < 0
            || set(m, s_is_fd, self->is_fd ? Py_True : Py_False) < 0 || set(m, s_is_rx, Py_False) < 0
            || set(m, s_bitrate_switch, self->brs ? Py_True : Py_False) < 0 || set(m, s_esi, Py_False) < 0
            || set(m, s_data, data) < 0
            || set(m, s_dlc, self->dlc_obj) < 0) {
        Py_DECREF(data);
        Py_DECREF(m);
        return NULL;
    }
    Py_DECREF(data);
    return m;
}

/* An attribute of the message that must be an exact int (bool: exact bool); NULL + no error: not plain. */
static PyObject *plain_attr(PyObject *msg, PyObject *name, int want_bool)
{
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) {
        PyErr_Clear();
        return NULL;
    }
    if (want_bool ? !PyBool_Check(v) : !PyLong_CheckExact(v)) {
        Py_DECREF(v);
        return NULL;
    }
    return v;
}

static PyObject *ret(PyObject *r)
{
    Py_INCREF(r);
    return r;
}

/* decode(msg, tracker=None): the decoded value tuple, or the RejectReason; never raises (as the Python one). */
static PyObject *frame_decode(Frame *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 1 || nargs > 2) {
        PyErr_Format(PyExc_TypeError, "decode() takes 1 or 2 arguments, got %zd", nargs);
        return NULL;
    }
    PyObject *msg = args[0];
    PyObject *tracker = nargs == 2 ? args[1] : Py_None;
    if ((PyObject *)Py_TYPE(msg) != self->msg_type)
        goto python;
    PyObject *aid = plain_attr(msg, s_arbitration_id, 0);
    if (aid == NULL)
        goto python;
    int overflow = 0;
    long long id = PyLong_AsLongLongAndOverflow(aid, &overflow);
    Py_DECREF(aid);
    if (overflow || (id == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        goto python;
    }
    PyObject *ext = plain_attr(msg, s_is_extended_id, 1);
    if (ext == NULL)
        goto python;
    const int is_ext = ext == Py_True;
    Py_DECREF(ext);
    if (id != self->frame_id || is_ext != self->is_extended)
        return ret(self->r_unknown_id);
    PyObject *rem = plain_attr(msg, s_is_remote_frame, 1);
    if (rem == NULL)
        goto python;
    const int is_rem = rem == Py_True;
    Py_DECREF(rem);
    PyObject *err = plain_attr(msg, s_is_error_frame, 1);
    if (err == NULL)
        goto python;
    const int is_err = err == Py_True;
    Py_DECREF(err);
    if (is_rem || is_err)
        return ret(self->r_decode_error);
    PyObject *data = PyObject_GetAttr(msg, s_data);
    if (data == NULL) {
        PyErr_Clear();
        goto python;
    }
    const uint8_t *d;
    Py_ssize_t len;
    if (PyByteArray_CheckExact(data)) {
        d = (const uint8_t *)PyByteArray_AS_STRING(data);
        len = PyByteArray_GET_SIZE(data);
    } else if (PyBytes_CheckExact(data)) {
        d = (const uint8_t *)PyBytes_AS_STRING(data);
        len = PyBytes_GET_SIZE(data);
    } else {
        Py_DECREF(data);
        goto python;
    }
    PyObject *dlc_o = plain_attr(msg, s_dlc, 0);
    if (dlc_o == NULL) {
        Py_DECREF(data);
        goto python;
    }
    long long dlc = PyLong_AsLongLongAndOverflow(dlc_o, &overflow);
    Py_DECREF(dlc_o);
    if (overflow || (dlc == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        Py_DECREF(data);
        goto python;
    }
    if (dlc != self->length || len != self->length) {
        Py_DECREF(data);
        return ret(self->r_bad_dlc);
    }
    uint8_t buf[MAX_LENGTH] = {0};
    memcpy(buf, d, (size_t)len);  /* a copy: the tracker below runs Python code, which could change the data */
    Py_DECREF(data);
    if (self->e2e) {
        const uint8_t crc = (uint8_t)(crc_of(buf, self->length, self->data_ids) ^ 0xFFu);
        if (crc != buf[0])
            return ret(self->r_bad_crc);
        if (tracker != Py_None) {
            PyObject *ctr = PyLong_FromLong(buf[1] & 15);
            if (ctr == NULL)
                return NULL;
            PyObject *call[2] = {tracker, ctr};
            PyObject *reason = PyObject_VectorcallMethod(s_check, call, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
            Py_DECREF(ctr);
            if (reason == NULL) {
                if (PyErr_ExceptionMatches(caught)) {  /* the Python decode's except clause */
                    PyErr_Clear();
                    return ret(self->r_decode_error);
                }
                return NULL;
            }
            if (reason != Py_None)
                return reason;
            Py_DECREF(reason);
        }
    }
    uint64_t word = 0;
    const int one_word = self->length <= 8;
    if (one_word)
        for (int i = 0; i < self->length; i++)
            word |= (uint64_t)buf[i] << (8 * i);
    /* First every field and its range check (the Python decode checks them all before it converts any), then
     * the conversions. */
    int64_t raws[MAX_FIELDS];
    double ps[MAX_FIELDS];
    for (int i = 0; i < self->nfields; i++) {
        const Field *f = &self->f[i];
        uint64_t u;
        if (one_word) {
            u = (word >> f->pos) & ((1ULL << f->bits) - 1);
        } else {
            const int b = f->pos >> 3;
            uint64_t w = 0;
            for (int k = 0; k < 8 && b + k < self->length; k++)
                w |= (uint64_t)buf[b + k] << (8 * k);
            u = (w >> (f->pos & 7)) & ((1ULL << f->bits) - 1);
        }
        int64_t raw = (int64_t)u;
        if (f->is_signed && (u >> (f->bits - 1)) & 1)
            raw -= (int64_t)1 << f->bits;
        const double p = f->scaling == SC_LINEAR ? (double)raw * f->scale + f->offset : (double)raw;
        if (f->dec_check && (p < f->dec_lo || p > f->dec_hi))
            return ret(self->r_out_of_range);
        raws[i] = raw;
        ps[i] = p;
    }
    PyObject *out = PyTuple_New(self->nfields);
    if (out == NULL)
        return NULL;
    for (int i = 0; i < self->nfields; i++) {
        const Field *f = &self->f[i];
        PyObject *v;
        if (f->conv == CV_BOOL)
            v = PyBool_FromLong(f->scaling == SC_LINEAR ? ps[i] != 0.0 : raws[i] != 0);
        else if (f->scaling == SC_LINEAR)
            v = PyFloat_FromDouble(ps[i]);
        else
            v = PyLong_FromLongLong(raws[i]);
        if (v == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        if (f->conv == CV_TABLE) {
            PyObject *e = PyDict_GetItemWithError(f->table, v);  /* borrowed */
            if (e == NULL) {  /* as the Python decode's EN[p]: a KeyError, which it does not catch */
                if (!PyErr_Occurred())
                    PyErr_SetObject(PyExc_KeyError, v);
                Py_DECREF(v);
                Py_DECREF(out);
                return NULL;
            }
            Py_DECREF(v);
            Py_INCREF(e);
            v = e;
        }
        PyTuple_SET_ITEM(out, i, v);
    }
    /* tuple.__new__(tuple_cls, out) */
    PyObject *targs = PyTuple_Pack(1, out);
    Py_DECREF(out);
    if (targs == NULL)
        return NULL;
    PyObject *res = PyTuple_Type.tp_new((PyTypeObject *)self->tuple_cls, targs, NULL);
    Py_DECREF(targs);
    return res;
python:
    if (nargs == 2)
        return PyObject_CallFunctionObjArgs(self->py_decode, msg, tracker, NULL);
    return PyObject_CallOneArg(self->py_decode, msg);
}

static PyMethodDef frame_methods[] = {
    {"encode", (PyCFunction)frame_encode, METH_O,
     PyDoc_STR("encode(values): the frame as a can.Message (the Python codec's result and errors).")},
    {"decode", (PyCFunction)(void (*)(void))frame_decode, METH_FASTCALL,
     PyDoc_STR("decode(msg, tracker=None): the value tuple or the RejectReason; never raises.")},
    {NULL}
};

static PyTypeObject FrameType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ecu.comms._native.frame_kernel.Frame",
    .tp_doc = PyDoc_STR("One DBC frame's encode and decode, compiled from its table (ecu.comms.compiled)."),
    .tp_basicsize = sizeof(Frame),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)frame_init,
    .tp_dealloc = (destructor)frame_dealloc,
    .tp_traverse = (traverseproc)frame_traverse,
    .tp_clear = (inquiry)frame_clear,
    .tp_methods = frame_methods,
};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "ecu.comms._native.frame_kernel",
    .m_doc = PyDoc_STR("The compiled codec's per-frame encode/decode in C (tables from the DBC, at load)."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_frame_kernel(void)
{
    for (int byte = 0; byte < 256; byte++) {
        unsigned crc = (unsigned)byte;
        for (int k = 0; k < 8; k++)
            crc = (crc & 0x80) ? ((crc << 1) ^ 0x2F) & 0xFF : (crc << 1) & 0xFF;
        T[byte] = (uint8_t)crc;
    }
    struct { PyObject **p; const char *s; } names[] = {
        {&s_arbitration_id, "arbitration_id"}, {&s_is_extended_id, "is_extended_id"},
        {&s_is_remote_frame, "is_remote_frame"}, {&s_is_error_frame, "is_error_frame"}, {&s_data, "data"},
        {&s_dlc, "dlc"}, {&s_check, "check"}, {&s_timestamp, "timestamp"}, {&s_channel, "channel"},
        {&s_is_fd, "is_fd"}, {&s_is_rx, "is_rx"}, {&s_bitrate_switch, "bitrate_switch"},
        {&s_esi, "error_state_indicator"}};
    for (size_t i = 0; i < sizeof(names) / sizeof(names[0]); i++)
        if (!(*names[i].p = PyUnicode_InternFromString(names[i].s)))
            return NULL;
    if (!(s_zero_float = PyFloat_FromDouble(0.0)))
        return NULL;
    caught = PyTuple_Pack(4, PyExc_AttributeError, PyExc_TypeError, PyExc_IndexError, PyExc_ValueError);
    if (caught == NULL || PyType_Ready(&FrameType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    PyObject *table = PyBytes_FromStringAndSize((const char *)T, 256);
    Py_INCREF(&FrameType);
    if (table == NULL || PyModule_AddObject(mod, "Frame", (PyObject *)&FrameType) < 0
            || PyModule_AddObject(mod, "CRC8_H2F_TABLE", table) < 0) {
        Py_XDECREF(table);
        Py_DECREF(&FrameType);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
