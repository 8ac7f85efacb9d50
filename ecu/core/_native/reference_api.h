/* The compiled reference speed's C API (reference_kernel.c exports it as the capsule
 * ecu.core._native.reference_kernel._C_API): four_channel_kernel.c runs a ReferenceSpeedCore's update on C values
 * and reads what it publishes from its struct, the very function and fields its method and attributes use (the
 * same results bit for bit). */
#ifndef ABS_HIL_REFERENCE_API_H
#define ABS_HIL_REFERENCE_API_H

#include <Python.h>

#define REFERENCE_API_CAPSULE "ecu.core._native.reference_kernel._C_API"

typedef struct {
    double speed_mps, accel_mps2, offset_mps2;
    int anchor_wheel;
    PyObject *wheel_speed_mps, *wheel_accel_mps2;  /* borrowed: the reference's own lists of 4 floats */
} RefState;

typedef struct {
    PyTypeObject *type;  /* ReferenceSpeedCore: the functions below take an instance of it (or of a subclass) */
    /* reference.update(w, ok, a_x, a_y, inertial_ok, braking, abs_any) on C values (w, ok: 4 each): 0 with the
     * reference speed (m/s) in *v_out, or -1 with an exception set */
    int (*update)(PyObject *reference, const double *wheel_speed_radps, const int *wheel_ok, double accel_x_mps2,
                  double accel_y_mps2, int inertial_ok, int braking, int abs_any, double *v_out);
    void (*state)(PyObject *reference, RefState *out);  /* its published attributes */
    void (*set_speed)(PyObject *reference, double speed_mps);  /* reference.speed_mps = x */
} ReferenceApi;

#endif
