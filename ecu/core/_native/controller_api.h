/* The compiled controller's C API (controller_kernel.c exports it as the capsule
 * ecu.core._native.controller_kernel._C_API): four_channel_kernel.c calls a core's update on doubles and reads its
 * outputs from its struct, without a Python call and the float objects of its arguments and attributes. The
 * update is the one the method runs (ctrl_update: the compiled one-shape update, or the Python update with
 * slip_target = "peak"), so the results are the same bit for bit. */
#ifndef ABS_HIL_CONTROLLER_API_H
#define ABS_HIL_CONTROLLER_API_H

#include <Python.h>

#define CONTROLLER_API_CAPSULE "ecu.core._native.controller_kernel._C_API"

typedef struct {
    PyTypeObject *type;  /* AbsControllerCore: the functions below take an instance of it (or of a subclass) */
    /* core.update(w, v, demand) on doubles: 0 with the command (N m) in *u_out, or -1 with an exception set */
    int (*update)(PyObject *core, double wheel_speed_radps, double vehicle_speed_mps, double brake_demand_nm,
                  double *u_out);
    /* core.slip, core.mu_hat, core.active_model, core.switched_to */
    void (*outputs)(PyObject *core, double *slip, double *mu_hat, int *active_model, int *switched_to);
    void (*set_slip_target)(PyObject *core, double slip_target);  /* core.slip_target = x */
} ControllerApi;

#endif
