/* The compiled peak seeking's C API (peak_seek_kernel.c exports it as the capsule
 * ecu.core._native.peak_seek_kernel._C_API): four_channel_kernel.c runs a PeakSeekCore's per-period methods on C
 * values, the very functions its methods run once their arguments are parsed (the same results bit for bit). */
#ifndef ABS_HIL_PEAK_SEEK_API_H
#define ABS_HIL_PEAK_SEEK_API_H

#include <Python.h>

#define PEAK_SEEK_API_CAPSULE "ecu.core._native.peak_seek_kernel._C_API"

typedef struct {
    PyTypeObject *type;  /* PeakSeekCore: the functions below take an instance of it (or of a subclass) */
    /* each returns 0, or -1 with an exception set */
    int (*begin)(PyObject *seek, long cycle, int braking, int front_active, double mu_hat_0, double mu_hat_1,
                 int inertial_ok);
    int (*target)(PyObject *seek, long wheel, int active, double v_ref, double *slip_target);
    int (*record)(PyObject *seek, double slip_front, double decel_mps2, double front_share, double v_ref);
    int (*end)(PyObject *seek);
    int (*flag)(PyObject *seek, int which);  /* which 0: seek.enabled; 1: seek.on */
} PeakSeekApi;

#endif
