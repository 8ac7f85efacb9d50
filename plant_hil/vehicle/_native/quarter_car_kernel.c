/* The quarter car's period step in C: plant_hil.vehicle.model.PyQuarterCarState.advance, operation for
 * operation (in Python the vehicle's hot loop is ~821 of the ~4840 bytecodes of a lockstep period).
 *
 * Bit-identity with the Python step is by construction and is tested (tests/test_model_inlined.py):
 *   - every Python float operation is one IEEE-754 double operation here, in the same order, with the same
 *     association (Python evaluates a * b * c as (a * b) * c, and so does C);
 *   - contraction into fused multiply-adds is off (-ffp-contract=off in setup.py, and the pragma below: GCC's
 *     default in GNU C mode is "fast", which fuses on targets with FMA, aarch64 among them);
 *   - atan, sin and cos are the C library's, the functions CPython's math module calls;
 *   - no -ffast-math, no reordering; doubles only (x86-64 and aarch64 have no excess precision).
 *
 * The state lives in the object (C doubles, no Python float per field): advance allocates nothing.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

/* ------------------------------------------------------------------ the brake actuator's state */

typedef struct {
    PyObject_HEAD
    double beta;       /* 1 - exp(-h / tau) */
    double rate_step;  /* N m per substep */
    double tmax;       /* N m */
    double torque_nm;  /* applied torque, N m */
} BrakeActuatorCore;

static PyMemberDef actuator_members[] = {
    {"_beta", T_DOUBLE, offsetof(BrakeActuatorCore, beta), 0, "exact lag factor per substep"},
    {"_rate_step", T_DOUBLE, offsetof(BrakeActuatorCore, rate_step), 0, "rate limit per substep, N m"},
    {"_tmax", T_DOUBLE, offsetof(BrakeActuatorCore, tmax), 0, "torque limit, N m"},
    {"torque_nm", T_DOUBLE, offsetof(BrakeActuatorCore, torque_nm), 0, "applied torque, N m"},
    {NULL}
};

static PyTypeObject BrakeActuatorCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "plant_hil.vehicle._native.quarter_car_kernel.BrakeActuatorCore",
    .tp_doc = PyDoc_STR("State of the brake actuator (first-order lag with a rate limit), as C doubles."),
    .tp_basicsize = sizeof(BrakeActuatorCore),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_new = PyType_GenericNew,
    .tp_members = actuator_members,
};

/* ------------------------------------------------------------------ the quarter car's state and step */

typedef struct {
    PyObject_HEAD
    double m, j, r, fz, floor, stop, h;
    int n;
    double speed_mps, wheel_speed_radps, distance_m, wheel_angle_rad, time_s, stop_time_s, friction_force_n, slip;
    char stopped;
    PyObject *actuator;
} QuarterCarCore;

static PyMemberDef car_members[] = {
    {"_m", T_DOUBLE, offsetof(QuarterCarCore, m), 0, "mass, kg"},
    {"_j", T_DOUBLE, offsetof(QuarterCarCore, j), 0, "wheel inertia, kg m^2"},
    {"_r", T_DOUBLE, offsetof(QuarterCarCore, r), 0, "wheel radius, m"},
    {"_fz", T_DOUBLE, offsetof(QuarterCarCore, fz), 0, "normal load, N"},
    {"_floor", T_DOUBLE, offsetof(QuarterCarCore, floor), 0, "slip denominator floor, m/s"},
    {"_stop", T_DOUBLE, offsetof(QuarterCarCore, stop), 0, "stop speed, m/s"},
    {"_h", T_DOUBLE, offsetof(QuarterCarCore, h), 0, "substep, s"},
    {"_n", T_INT, offsetof(QuarterCarCore, n), 0, "substeps per period"},
    {"speed_mps", T_DOUBLE, offsetof(QuarterCarCore, speed_mps), 0, "vehicle speed, m/s"},
    {"wheel_speed_radps", T_DOUBLE, offsetof(QuarterCarCore, wheel_speed_radps), 0, "wheel speed, rad/s"},
    {"distance_m", T_DOUBLE, offsetof(QuarterCarCore, distance_m), 0, "distance since braking started, m"},
    {"wheel_angle_rad", T_DOUBLE, offsetof(QuarterCarCore, wheel_angle_rad), 0, "wheel angle, rad"},
    {"time_s", T_DOUBLE, offsetof(QuarterCarCore, time_s), 0, "simulated time, s"},
    {"stop_time_s", T_DOUBLE, offsetof(QuarterCarCore, stop_time_s), 0, "stop instant, s (inf until stopped)"},
    {"friction_force_n", T_DOUBLE, offsetof(QuarterCarCore, friction_force_n), 0, "tyre force, N"},
    {"slip", T_DOUBLE, offsetof(QuarterCarCore, slip), 0, "slip of the last substep"},
    {"stopped", T_BOOL, offsetof(QuarterCarCore, stopped), 0, "the vehicle has stopped"},
    {"actuator", T_OBJECT_EX, offsetof(QuarterCarCore, actuator), 0, "the brake actuator (BrakeActuatorCore)"},
    {NULL}
};

static void car_dealloc(QuarterCarCore *self)
{
    Py_CLEAR(self->actuator);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* advance(torque_cmd_nm, b, c, d, e): one control period holding the command; see the Python step. */
static PyObject *car_advance(QuarterCarCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "advance() takes 5 arguments (torque_cmd_nm, b, c, d, e), got %zd", nargs);
        return NULL;
    }
    double in[5];
    for (int i = 0; i < 5; i++) {
        in[i] = PyFloat_AsDouble(args[i]);  /* float, int or __float__, as Python's arithmetic takes them */
        if (in[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    PyObject *act_obj = self->actuator;
    if (act_obj == NULL || !PyObject_TypeCheck(act_obj, &BrakeActuatorCoreType)) {
        PyErr_SetString(PyExc_TypeError, "advance(): the car's actuator is not a BrakeActuatorCore");
        return NULL;
    }
    BrakeActuatorCore *act = (BrakeActuatorCore *)act_obj;
    const double torque_cmd_nm = in[0], b = in[1], c = in[2], d = in[3], e = in[4];
    const double h = self->h, r = self->r, j = self->j, m = self->m, fz = self->fz, floor_ = self->floor;
    const double stop = self->stop;
    const double tmax = act->tmax, beta = act->beta, rs = act->rate_step;
    const double cmd = torque_cmd_nm < 0.0 ? 0.0 : (torque_cmd_nm > tmax ? tmax : torque_cmd_nm);
    double tb = act->torque_nm;
    const double b1e = b * (1.0 - e);
    const double eb = e * b;
    const double dc = d * c;
    double v = self->speed_mps, w = self->wheel_speed_radps, x = self->distance_m, ang = self->wheel_angle_rad;
    double t = self->time_s;
    double fx = 0.0;
    double slip = self->slip;
    int stopped = self->stopped;
    for (int s = 0; s < self->n; s++) {
        double dtb = beta * (cmd - tb);  /* BrakeActuator.step */
        if (dtb > rs)
            dtb = rs;
        else if (dtb < -rs)
            dtb = -rs;
        tb += dtb;
        if (stopped) {
            t += h;
            continue;
        }
        const double wr = w * r;
        double den = v > wr ? v : wr;
        if (den < floor_)
            den = floor_;
        if (den == 0.0)
            goto zero_division;  /* each check where the Python step raises, leaving the state as it does */
        slip = (v - wr) / den;
        const double bl = b * slip;  /* tyre.mu_and_slope */
        const double phi = bl - e * (bl - atan(bl));
        const double mf_ang = c * atan(phi);
        if (isinf(mf_ang))
            goto domain_error;  /* math.sin(inf) raises */
        const double dphi = b1e + eb / (1.0 + bl * bl);
        fx = fz * (d * sin(mf_ang));
        const double dmu = dc * cos(mf_ang) * dphi / (1.0 + phi * phi);
        if (j == 0.0)
            goto zero_division;
        double dw = h * (r * fx - tb) / j;
        if (j * den == 0.0)
            goto zero_division;
        const double k = r * r * fz * dmu / (j * den);
        if (k > 0.0)
            dw /= 1.0 + h * k;
        double w_new = w + dw;
        if (w_new < 0.0)
            w_new = 0.0;
        if (m == 0.0)
            goto zero_division;
        double v_new = v - h * fx / m;
        if (v_new <= stop) {
            const double frac = v > v_new ? (v - stop) / (v - v_new) : 0.0;
            x += frac * h * 0.5 * (v + stop);
            self->stop_time_s = t + frac * h;
            v_new = 0.0;
            w_new = 0.0;
            stopped = 1;
        } else {
            x += h * 0.5 * (v + v_new);
        }
        ang += h * 0.5 * (w + w_new);
        v = v_new;
        w = w_new;
        t += h;
    }
    act->torque_nm = tb;
    self->stopped = (char)stopped;
    self->speed_mps = v;
    self->wheel_speed_radps = w;
    self->distance_m = x;
    self->wheel_angle_rad = ang;
    self->time_s = t;
    self->friction_force_n = fx;
    self->slip = slip;
    Py_RETURN_NONE;
zero_division:
    PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
    return NULL;
domain_error:
    PyErr_SetString(PyExc_ValueError, "math domain error");
    return NULL;
}

static PyMethodDef car_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))car_advance, METH_FASTCALL,
     PyDoc_STR("advance(torque_cmd_nm, b, c, d, e): integrate one control period holding the command (N m) on "
               "the road's Magic Formula (b, c, d, e); bit-identical to the Python step.")},
    {NULL}
};

static PyTypeObject QuarterCarCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "plant_hil.vehicle._native.quarter_car_kernel.QuarterCarCore",
    .tp_doc = PyDoc_STR("State and period step of the quarter car, compiled."),
    .tp_basicsize = sizeof(QuarterCarCore),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)car_dealloc,
    .tp_members = car_members,
    .tp_methods = car_methods,
};

static struct PyModuleDef kernel_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "plant_hil.vehicle._native.quarter_car_kernel",
    .m_doc = PyDoc_STR("The quarter car's period step, compiled from the same operations as the Python step."),
    .m_size = -1,
};

PyMODINIT_FUNC PyInit_quarter_car_kernel(void)
{
    if (PyType_Ready(&BrakeActuatorCoreType) < 0 || PyType_Ready(&QuarterCarCoreType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (mod == NULL)
        return NULL;
    Py_INCREF(&BrakeActuatorCoreType);
    if (PyModule_AddObject(mod, "BrakeActuatorCore", (PyObject *)&BrakeActuatorCoreType) < 0) {
        Py_DECREF(&BrakeActuatorCoreType);
        Py_DECREF(mod);
        return NULL;
    }
    Py_INCREF(&QuarterCarCoreType);
    if (PyModule_AddObject(mod, "QuarterCarCore", (PyObject *)&QuarterCarCoreType) < 0) {
        Py_DECREF(&QuarterCarCoreType);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
