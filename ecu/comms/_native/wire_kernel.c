/* The length on the wire of a Classical CAN frame, in C: the timed bus's per-frame count (ecu.comms.frame_time).
 *
 * classic_bits(arbitration_id, extended, remote, dlc, data) -> bits, or None for a frame this count does not take
 * (an identifier wider than its format, more than 8 data bytes, a DLC that does not match the data): the Python
 * path then says why. The frame is laid out bit by bit as ISO 11898-1 has it (SOF, identifier, RTR / SRR + IDE,
 * reserved bits, DLC, data, CRC-15 over all of them), stuffed from SOF to the last CRC bit (a stuff bit after a
 * run of 5 equal bits, which starts the next run), then 13 bits: CRC delimiter, ACK slot, ACK delimiter, 7 EOF,
 * 3 intermission. The Python reference (frame_time.frame_bits) gives the same number for every frame (tested).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

#define MAX_RAW_BITS (1 + 11 + 2 + 18 + 3 + 4 + 64 + 15)

static void put(uint8_t *bits, int *n, uint32_t value, int width) {
    for (int i = width - 1; i >= 0; i--) bits[(*n)++] = (uint8_t)((value >> i) & 1u);
}

static PyObject *classic_bits(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "classic_bits(arbitration_id, extended, remote, dlc, data)");
        return NULL;
    }
    unsigned long ident = PyLong_AsUnsignedLong(args[0]);
    if (ident == (unsigned long)-1 && PyErr_Occurred()) return NULL;
    int extended = PyObject_IsTrue(args[1]);
    int remote = PyObject_IsTrue(args[2]);
    long dlc = PyLong_AsLong(args[3]);
    if (extended < 0 || remote < 0 || (dlc == -1 && PyErr_Occurred())) return NULL;
    Py_buffer buf;
    if (PyObject_GetBuffer(args[4], &buf, PyBUF_SIMPLE) < 0) return NULL;
    Py_ssize_t n = remote ? 0 : buf.len;
    if (ident >= (extended ? (1ul << 29) : (1ul << 11)) || n > 8 || dlc < 0 || dlc > 15
        || (!remote && (dlc > 8 ? 8 : dlc) != n)) {
        PyBuffer_Release(&buf);
        Py_RETURN_NONE;
    }
    uint8_t bits[MAX_RAW_BITS];
    int nb = 0;
    bits[nb++] = 0; /* SOF */
    if (extended) {
        put(bits, &nb, (uint32_t)(ident >> 18), 11);
        bits[nb++] = 1; /* SRR */
        bits[nb++] = 1; /* IDE */
        put(bits, &nb, (uint32_t)(ident & 0x3FFFFu), 18);
    } else {
        put(bits, &nb, (uint32_t)ident, 11);
    }
    bits[nb++] = (uint8_t)remote; /* RTR */
    bits[nb++] = 0;               /* IDE (base) or r1 (extended) */
    bits[nb++] = 0;               /* r0 */
    put(bits, &nb, (uint32_t)dlc, 4);
    const uint8_t *data = (const uint8_t *)buf.buf;
    for (Py_ssize_t i = 0; i < n; i++) put(bits, &nb, data[i], 8);
    PyBuffer_Release(&buf);
    uint32_t crc = 0;
    for (int i = 0; i < nb; i++) {
        uint32_t next = bits[i] ^ ((crc >> 14) & 1u);
        crc = (crc << 1) & 0x7FFFu;
        if (next) crc ^= 0x4599u;
    }
    put(bits, &nb, crc, 15);
    int run = 0, last = -1, stuff = 0;
    for (int i = 0; i < nb; i++) {
        int b = bits[i];
        if (b == last) {
            run++;
        } else {
            run = 1;
            last = b;
        }
        if (run == 5) { /* the stuff bit (complement) starts the next run; also after the last CRC bit */
            stuff++;
            run = 1;
            last = 1 - b;
        }
    }
    return PyLong_FromLong(nb + stuff + 13);
}

static PyMethodDef wire_methods[] = {
    {"classic_bits", (PyCFunction)(void (*)(void))classic_bits, METH_FASTCALL,
     "Length on the wire (bits, intermission included) of a Classical CAN frame, or None if it is not one."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef wire_module = {PyModuleDef_HEAD_INIT, "wire_kernel", NULL, -1, wire_methods,
                                         NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_wire_kernel(void) { return PyModule_Create(&wire_module); }
