/* The compiled estimator's C API (estimator_kernel.c exports it as the capsule
 * ecu.core._native.estimator_kernel._C_API): controller_kernel.c adds a sample and reads the window's results on
 * C values, the very function and fields the estimator's method and attributes use (the same results bit for
 * bit). */
#ifndef ABS_HIL_ESTIMATOR_API_H
#define ABS_HIL_ESTIMATOR_API_H

#include <Python.h>

#define ESTIMATOR_API_CAPSULE "ecu.core._native.estimator_kernel._C_API"

typedef struct {
    PyTypeObject *type;  /* ParameterErrorEstimatorCore: the functions take an instance of it (or of a subclass) */
    /* est.update(slip, phi, bu, bu_unc): 0, or -1 with an exception set */
    int (*update)(PyObject *est, double slip, double phi, double bu, double bu_unc);
    int (*window_full)(PyObject *est);  /* est.window_full */
    /* est.theta_all[0], est.resid_all[0], est.bias_all[0], est.excitation: 0, or -1 with an exception set */
    int (*results)(PyObject *est, double *theta, double *resid, double *bias, double *excitation);
} EstimatorApi;

#endif
