/* A frame's unixdgram datagram built in C: the header (kind FRAME, flags, DLC, data length, arbitration ID, the
 * send timestamp, sender ID, sequence number; little endian, struct "<BBBBIdII") and then the data bytes, what
 * ecu/comms/unixbus_wire.py frame_datagram_py (its reference) builds with HEADER.pack and flags_of.
 *
 * frame_datagram(msg, ts, sender, seq) -> bytes, or None for what this path does not take (a DLC, data length,
 * identifier or number outside its header field, data that is not bytes / bytearray, a timestamp that is not a
 * float): the reference then builds it, or raises as struct does. tests/test_unixbus_wire.py: the same bytes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define HEADER_BYTES 24
#define FRAME 1

static PyObject *s_ext, *s_rtr, *s_err, *s_fd, *s_brs, *s_esi, *s_dlc, *s_data, *s_arb;

static int truth(PyObject *msg, PyObject *name) {
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) return -1;
    int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    return t;
}

/* the value of attribute ``name`` as an integer in [0, max]; -1 with no error set: outside it; -2: an error */
static long long field(PyObject *msg, PyObject *name, unsigned long long max) {
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) return -2;
    if (!PyLong_CheckExact(v)) { Py_DECREF(v); return -1; }
    int overflow = 0;
    long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    Py_DECREF(v);
    if (x == -1 && PyErr_Occurred()) return -2;
    if (overflow || x < 0 || (unsigned long long)x > max) return -1;
    return x;
}

static void put_u32(uint8_t *at, uint32_t v) {
    for (int i = 0; i < 4; i++) at[i] = (uint8_t)(v >> (8 * i));
}

static PyObject *frame_datagram(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "frame_datagram(msg, ts, sender, seq)");
        return NULL;
    }
    PyObject *msg = args[0];
    if (!PyFloat_CheckExact(args[1]) || !PyLong_CheckExact(args[2]) || !PyLong_CheckExact(args[3])) Py_RETURN_NONE;
    double ts = PyFloat_AS_DOUBLE(args[1]);
    unsigned long long sender = PyLong_AsUnsignedLongLong(args[2]);
    if (sender == (unsigned long long)-1 && PyErr_Occurred()) { PyErr_Clear(); Py_RETURN_NONE; }
    unsigned long long seq = PyLong_AsUnsignedLongLong(args[3]);
    if (seq == (unsigned long long)-1 && PyErr_Occurred()) { PyErr_Clear(); Py_RETURN_NONE; }
    if (sender > 0xFFFFFFFFull || seq > 0xFFFFFFFFull) Py_RETURN_NONE;
    PyObject *names[6] = {s_ext, s_rtr, s_err, s_fd, s_brs, s_esi};
    int flags = 0;
    for (int i = 0; i < 6; i++) {
        int t = truth(msg, names[i]);
        if (t < 0) return NULL;
        if (t) flags |= 1 << i;
    }
    long long dlc = field(msg, s_dlc, 0xFF);
    long long arb = field(msg, s_arb, 0xFFFFFFFFull);
    if (dlc == -2 || arb == -2) return NULL;
    if (dlc < 0 || arb < 0) Py_RETURN_NONE;
    PyObject *data = PyObject_GetAttr(msg, s_data);
    if (data == NULL) return NULL;
    const char *bytes;
    Py_ssize_t n;
    if (PyByteArray_CheckExact(data)) {
        bytes = PyByteArray_AS_STRING(data);
        n = PyByteArray_GET_SIZE(data);
    } else if (PyBytes_CheckExact(data)) {
        bytes = PyBytes_AS_STRING(data);
        n = PyBytes_GET_SIZE(data);
    } else {
        Py_DECREF(data);
        Py_RETURN_NONE;
    }
    if (n > 0xFF) { Py_DECREF(data); Py_RETURN_NONE; }
    PyObject *out = PyBytes_FromStringAndSize(NULL, HEADER_BYTES + n);
    if (out == NULL) { Py_DECREF(data); return NULL; }
    uint8_t *d = (uint8_t *)PyBytes_AS_STRING(out);
    d[0] = FRAME;
    d[1] = (uint8_t)flags;
    d[2] = (uint8_t)dlc;
    d[3] = (uint8_t)n;
    put_u32(d + 4, (uint32_t)arb);
    if (PyFloat_Pack8(ts, (char *)d + 8, 1) < 0) { Py_DECREF(data); Py_DECREF(out); return NULL; }
    put_u32(d + 16, (uint32_t)sender);
    put_u32(d + 20, (uint32_t)seq);
    memcpy(d + HEADER_BYTES, bytes, (size_t)n);
    Py_DECREF(data);
    return out;
}

static PyMethodDef methods[] = {
    {"frame_datagram", (PyCFunction)(void (*)(void))frame_datagram, METH_FASTCALL,
     "frame_datagram(msg, ts, sender, seq): the frame's unixdgram datagram, or None (module doc)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "datagram_kernel", "A frame's unixdgram datagram in C.",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_datagram_kernel(void) {
    const char *names[9] = {"is_extended_id", "is_remote_frame", "is_error_frame", "is_fd", "bitrate_switch",
                            "error_state_indicator", "dlc", "data", "arbitration_id"};
    PyObject **slots[9] = {&s_ext, &s_rtr, &s_err, &s_fd, &s_brs, &s_esi, &s_dlc, &s_data, &s_arb};
    for (int i = 0; i < 9; i++) {
        *slots[i] = PyUnicode_InternFromString(names[i]);
        if (*slots[i] == NULL) return NULL;
    }
    return PyModule_Create(&module);
}
