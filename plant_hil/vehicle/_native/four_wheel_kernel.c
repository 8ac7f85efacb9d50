/* The four-wheel vehicle's substep loop in C: plant_hil.vehicle.four_wheel.integrate_py, operation for operation.
 *
 * Bit-identity with the Python loop is by construction and is tested (tests/test_four_wheel_vehicle.py):
 *   - every Python float operation is one IEEE-754 double operation here, in the same order, with the same
 *     association (Python evaluates a * b * c as (a * b) * c, and so does C);
 *   - contraction into fused multiply-adds is off (-ffp-contract=off in setup.py, and the pragma below);
 *   - atan, sin, cos and sqrt are the C library's, the functions CPython's math module calls;
 *   - no -ffast-math, no reordering; doubles only.
 *
 * step(st, w, pw, slip, fz, fl, cmd, geo, surf): every argument a writable buffer of doubles (array('d')) in the
 * layout of four_wheel.py (S_* indices; per wheel geo x, y, r, gain and surf b, c, d, e, b(1-e), e b, d c, k_y).
 * It allocates nothing.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#endif
#if defined(__clang__)
#pragma clang fp contract(off)
#endif

enum {
    S_VX, S_VY, S_R, S_PSI, S_Y, S_X, S_AX, S_AY, S_T, S_STOPPED, S_STOP_T, S_PMC, S_CD, S_SD, S_BRAKING, S_H, S_N,
    S_M, S_IZ, S_J, S_TMAX, S_BETA, S_BSTEP, S_DSTEP, S_FLOOR, S_STOP, S_FZF0, S_FZR0, S_PITCH, S_ROLLF, S_ROLLR,
    ST_SIZE
};
#define GEO_STRIDE 4
#define SURF_STRIDE 8
#define NBUF 9

static void integrate(double *st, double *w, double *pw, double *slip, double *fzs, double *fls, const double *cmd,
                      const double *geo, const double *surf)
{
    const double h = st[S_H];
    const double m = st[S_M], iz = st[S_IZ], jw = st[S_J];
    const double tmax = st[S_TMAX], beta = st[S_BETA], bstep = st[S_BSTEP], dstep = st[S_DSTEP];
    const double floor_ = st[S_FLOOR], stop = st[S_STOP];
    const double fzf0 = st[S_FZF0], fzr0 = st[S_FZR0], pitch = st[S_PITCH], rollf = st[S_ROLLF], rollr = st[S_ROLLR];
    const double pmc = st[S_PMC], cd = st[S_CD], sd = st[S_SD];
    const int braking = st[S_BRAKING] != 0.0;
    double vx = st[S_VX], vy = st[S_VY], r = st[S_R];
    double psi = st[S_PSI], y = st[S_Y], x = st[S_X];
    double ax = st[S_AX], ay = st[S_AY];
    double t_since = st[S_T];
    const int n = (int)st[S_N];
    for (int step = 0; step < n; step++) {
        double shift = pitch * ax;
        double ff = fzf0 - shift;
        double fr = fzr0 + shift;
        double df = rollf * ay;
        double dr_ = rollr * ay;
        fzs[0] = ff - df;
        fzs[1] = ff + df;
        fzs[2] = fr - dr_;
        fzs[3] = fr + dr_;
        double sfx = 0.0, sfy = 0.0, mz = 0.0;
        for (int i = 0; i < 4; i++) {
            const double *g = geo + GEO_STRIDE * i;
            const double *sf = surf + SURF_STRIDE * i;
            const double xi = g[0], yi = g[1], ri = g[2], gi = g[3];
            const double b = sf[0], c = sf[1], d = sf[2], e = sf[3], b1e = sf[4], eb = sf[5], dc = sf[6], ky = sf[7];
            double p = pw[i];
            double dp = beta * (cmd[i] - p);
            if (dp > bstep)
                dp = bstep;
            else if (dp < -dstep)
                dp = -dstep;
            p += dp;
            if (p > pmc)
                p = pmc;
            else if (p < 0.0)
                p = 0.0;
            pw[i] = p;
            double tb = gi * p;
            if (tb > tmax)
                tb = tmax;
            double fz = fzs[i];
            if (fz < 0.0) {
                fz = 0.0;
                fzs[i] = 0.0;
            }
            double vxi = vx - yi * r;
            double vyi = vy + xi * r;
            double vl, vt;
            if (i < 2) {
                vl = vxi * cd + vyi * sd;
                vt = vyi * cd - vxi * sd;
            } else {
                vl = vxi;
                vt = vyi;
            }
            double wi = w[i];
            double wr = wi * ri;
            double den = vl > wr ? vl : (wr > -vl ? wr : -vl);
            if (den < floor_)
                den = floor_;
            double sx = (vl - wr) / den;
            double sy = ky * vt / den;
            double s2 = sx * sx + sy * sy;
            double fl, ft, dfl;
            if (s2 > 1e-24) {
                double s = sqrt(s2);
                double bl = b * s;
                double phi = bl - e * (bl - atan(bl));
                double ang = c * atan(phi);
                double muv = d * sin(ang);
                double dmu = dc * cos(ang) * (b1e + eb / (1.0 + bl * bl)) / (1.0 + phi * phi);
                double ux = sx / s;
                double uy = sy / s;
                double f = fz * muv;
                fl = f * ux;
                ft = f * uy;
                dfl = fz * (dmu * ux * ux + muv / s * uy * uy);
            } else {
                fl = 0.0;
                ft = 0.0;
                dfl = fz * b * dc;
            }
            double dw = h * (ri * fl - tb) / jw;
            double kk = ri * ri * dfl / (jw * den);
            if (kk > 0.0) {
                if (vl >= wr && vl > floor_)
                    dw += h * h * ri * dfl * (1.0 - sx) / (jw * den) * ax;
                dw /= 1.0 + h * kk;
            }
            double wn = wi + dw;
            w[i] = wn > 0.0 ? wn : 0.0;
            slip[i] = sx;
            fls[i] = fl;
            double fxb, fyb;
            if (i < 2) {
                fxb = ft * sd - fl * cd;
                fyb = -fl * sd - ft * cd;
            } else {
                fxb = -fl;
                fyb = -ft;
            }
            sfx += fxb;
            sfy += fyb;
            mz += xi * fyb - yi * fxb;
        }
        ax = sfx / m;
        ay = sfy / m;
        double vxn = vx + h * (ax + vy * r);
        double vyn = vy + h * (ay - vx * r);
        double rn = r + h * mz / iz;
        y += h * (vx * sin(psi) + vy * cos(psi));
        psi += h * r;
        if (braking) {
            double sp = sqrt(vx * vx + vy * vy);
            double spn = sqrt(vxn * vxn + vyn * vyn);
            if (spn <= stop) {
                double frac = sp > spn ? (sp - stop) / (sp - spn) : 0.0;
                x += frac * h * 0.5 * (sp + stop);
                st[S_STOP_T] = t_since + frac * h;
                st[S_STOPPED] = 1.0;
                vx = vy = r = ax = ay = 0.0;
                w[0] = w[1] = w[2] = w[3] = 0.0;
                break;
            }
            x += h * 0.5 * (sp + spn);
        }
        vx = vxn;
        vy = vyn;
        r = rn;
        t_since += h;
    }
    st[S_VX] = vx;
    st[S_VY] = vy;
    st[S_R] = r;
    st[S_PSI] = psi;
    st[S_Y] = y;
    st[S_X] = x;
    st[S_AX] = ax;
    st[S_AY] = ay;
}

static const Py_ssize_t min_len[NBUF] = {ST_SIZE, 4, 4, 4, 4, 4, 4, 4 * GEO_STRIDE, 4 * SURF_STRIDE};

static PyObject *step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != NBUF) {
        PyErr_Format(PyExc_TypeError, "step() takes %d buffers (st, w, pw, slip, fz, fl, cmd, geo, surf)", NBUF);
        return NULL;
    }
    Py_buffer views[NBUF];
    int got = 0;
    PyObject *result = NULL;
    for (; got < NBUF; got++) {
        if (PyObject_GetBuffer(args[got], &views[got], PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
            goto done;
        if (views[got].itemsize != sizeof(double) || views[got].format == NULL || strcmp(views[got].format, "d") != 0
            || views[got].len / (Py_ssize_t)sizeof(double) < min_len[got]) {
            got++;
            PyErr_Format(PyExc_ValueError, "step() argument %d: a buffer of at least %zd doubles", got,
                         min_len[got - 1]);
            goto done;
        }
    }
    integrate((double *)views[0].buf, (double *)views[1].buf, (double *)views[2].buf, (double *)views[3].buf,
              (double *)views[4].buf, (double *)views[5].buf, (const double *)views[6].buf,
              (const double *)views[7].buf, (const double *)views[8].buf);
    result = Py_None;
    Py_INCREF(result);
done:
    for (int i = 0; i < got; i++)
        PyBuffer_Release(&views[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL,
     PyDoc_STR("step(st, w, pw, slip, fz, fl, cmd, geo, surf): one control period (four_wheel.integrate_py).")},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "plant_hil.vehicle._native.four_wheel_kernel",
    PyDoc_STR("The four-wheel vehicle's substep loop, compiled (bit-identical to four_wheel.integrate_py)."), -1,
    methods, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit_four_wheel_kernel(void)
{
    return PyModule_Create(&module);
}
