/* One ODT's DTO packed in C: the PID, the timestamp and each whole measurement converted and written into the
 * DTO's bytearray, as the generated Python of ecu/xcp/daq_plan.py (its reference) packs them with Conversion's
 * steps: scale, NaN to 0, saturation to the raw range, round half to even (nearbyint in the default rounding
 * mode); a float saturated to +-F32_MAX, NaN to 0, stored as IEEE binary32 (PyFloat_Pack4, what struct's 'f'
 * calls). Bytes of the struct not written (gaps, the room of copied entries) are 0x00, as struct's pad bytes are.
 *
 * pack_odt(buf, plan, cycle, *values) -> None. ``plan``: the bytes of daq_plan.kernel_plan: header
 * (pid u8, stamp u8, count u8, size u8), then per value (pos u8, code u8, 6 pad, inv_scale f64, lo i64, hi i64),
 * little endian; ``code``: the struct format character ('B', 'b', 'H', 'h', 'I', 'i', 'f'). ``values``: the
 * measurements' values (anything float() takes but str), in plan order. A value float() refuses raises
 * TypeError; then the buffer's bytes are undefined (as a failed generated sampler leaves them half packed).
 * tests/test_xcp_daq_plan.py: byte for byte the Python sampler's DTOs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define HEADER_BYTES 4
#define ENTRY_BYTES 32
#define F32_MAX 3.4e38

typedef struct {
    uint8_t pos, code, pad[6];
    double inv_scale;
    int64_t lo, hi;
} Entry;

static int put_int(uint8_t *at, uint8_t code, int64_t v) {
    int bytes;
    switch (code) {
    case 'B': case 'b': bytes = 1; break;
    case 'H': case 'h': bytes = 2; break;
    case 'I': case 'i': bytes = 4; break;
    default: PyErr_Format(PyExc_ValueError, "pack_odt: format %c", code); return -1;
    }
    uint64_t u = (uint64_t)v;
    for (int i = 0; i < bytes; i++) at[i] = (uint8_t)(u >> (8 * i));
    return 0;
}

static PyObject *pack_odt(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs < 3 || !PyByteArray_CheckExact(args[0]) || !PyBytes_CheckExact(args[1])) {
        PyErr_SetString(PyExc_TypeError, "pack_odt(buf: bytearray, plan: bytes, cycle: int, *values)");
        return NULL;
    }
    const uint8_t *plan = (const uint8_t *)PyBytes_AS_STRING(args[1]);
    Py_ssize_t plan_len = PyBytes_GET_SIZE(args[1]);
    if (plan_len < HEADER_BYTES) goto bad_plan;
    uint8_t pid = plan[0], stamp = plan[1], count = plan[2], size = plan[3];
    if (plan_len != HEADER_BYTES + (Py_ssize_t)count * ENTRY_BYTES) goto bad_plan;
    if (nargs - 3 != count) {
        PyErr_Format(PyExc_TypeError, "pack_odt: %d values, %zd given", count, nargs - 3);
        return NULL;
    }
    if (PyByteArray_GET_SIZE(args[0]) < size) {
        PyErr_SetString(PyExc_ValueError, "pack_odt: the buffer is shorter than the plan");
        return NULL;
    }
    uint8_t *buf = (uint8_t *)PyByteArray_AS_STRING(args[0]);
    memset(buf, 0, size);
    buf[0] = pid;
    if (stamp) {
        unsigned long long c = PyLong_AsUnsignedLongLongMask(args[2]);
        if (c == (unsigned long long)-1 && PyErr_Occurred()) return NULL;
        buf[1] = (uint8_t)(c & 0xFF);
        buf[2] = (uint8_t)((c >> 8) & 0xFF);
    }
    for (int i = 0; i < count; i++) {
        Entry e;
        memcpy(&e, plan + HEADER_BYTES + i * ENTRY_BYTES, sizeof e);
        PyObject *value = args[3 + i];
        if (PyUnicode_Check(value) || PyBytes_Check(value) || PyByteArray_Check(value)) {
            PyErr_SetString(PyExc_TypeError, "pack_odt: a measurement's value must be a number");
            return NULL;
        }
        double v = PyFloat_AsDouble(value);
        if (v == -1.0 && PyErr_Occurred()) return NULL;
        if ((unsigned)e.pos + (e.code == 'f' ? 4u : 0u) > size) goto bad_plan;
        if (e.code == 'f') {
            if (!(-F32_MAX < v && v < F32_MAX)) v = (v != v) ? 0.0 : copysign(F32_MAX, v);
            if (PyFloat_Pack4(v, (char *)buf + e.pos, 1) < 0) return NULL;
            continue;
        }
        double x = v * e.inv_scale;
        if (x != x) x = 0.0;
        int64_t raw;
        if (x <= (double)e.lo) raw = e.lo;
        else if (x >= (double)e.hi) raw = e.hi;
        else raw = (int64_t)nearbyint(x);
        if (put_int(buf + e.pos, e.code, raw) < 0) return NULL;
    }
    Py_RETURN_NONE;
bad_plan:
    PyErr_SetString(PyExc_ValueError, "pack_odt: a malformed plan");
    return NULL;
}

static PyMethodDef methods[] = {
    {"pack_odt", (PyCFunction)(void (*)(void))pack_odt, METH_FASTCALL,
     "pack_odt(buf, plan, cycle, *values): one ODT's DTO packed into buf (module doc)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "dto_kernel", "One ODT's DTO packed in C.", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_dto_kernel(void) { return PyModule_Create(&module); }
