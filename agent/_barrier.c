/* The backup barrier of agent.safety.backup_barrier, compiled.
 *
 * The same arithmetic as the numpy reference (agent.safety.backup_barrier_reference), one
 * operation at a time in the same order, so on the same libm the numbers are the same bit
 * for bit: built with -ffp-contract=off (no fused multiply-adds), no fast-math. numpy's
 * minimum/maximum propagate NaN; so do nan_min/nan_max here.
 *
 * Why compiled: at a fleet's sizes (a few robots states against tens of others, 21 time
 * samples) the numpy version spends its time in per-call overhead (about 80 calls), and
 * the filter evaluates it up to five times a tick.
 *
 * Units: m, rad, s, world frame, as in the reference's docstring.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

static inline double nan_min(double a, double b) {
    if (a != a) return a;
    if (b != b) return b;
    return a < b ? a : b;
}

static inline double nan_max(double a, double b) {
    if (a != a) return a;
    if (b != b) return b;
    return a > b ? a : b;
}

static inline double sign_of(double x) {
    if (x > 0.0) return 1.0;
    if (x < 0.0) return -1.0;
    return x == 0.0 ? 0.0 : x; /* +0.0 for either zero, NaN stays: as np.sign */
}

/* rectangle_distance: signed distance of a point at (ahead, aside), body frame, to the
 * rectangle from rear behind to front ahead and half_width to each side; or, for a point
 * beyond a corner (both offsets positive) farther than ``below`` along either axis, that
 * offset: hypot(x, y) >= max(x, y) (hypot is faithfully rounded), so the caller's running
 * minimum ``below`` is kept either way, and hypot, the kernel's dearest call, is skipped. */
static inline double rectangle_distance(double ahead, double aside, double centre_offset,
                                        double half_length, double half_width, double below) {
    double qx = fabs(ahead - centre_offset) - half_length;
    double qy = fabs(aside) - half_width;
    double inside = nan_min(nan_max(qx, qy), 0.0);
    qx = nan_max(qx, 0.0);
    qy = nan_max(qy, 0.0);
    /* hypot(x, +-0) is |x| exactly (C99 F.10.4.3): most samples lie beside an edge. */
    if (qy == 0.0) return qx + inside;
    if (qx == 0.0) return qy + inside;
    if (qx > below) return qx;
    if (qy > below) return qy;
    return hypot(qx, qy) + inside;
}

/* First index k with tau[k] >= x (np.searchsorted, side "left"). */
static Py_ssize_t search_left(const double *tau, Py_ssize_t n, double x) {
    if (x != x) return n; /* NaN sorts last */
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (tau[mid] < x) lo = mid + 1; else hi = mid;
    }
    return lo;
}

enum {
    P_DECEL, P_ALPHA, P_CLEARANCE,
    P_FRONT, P_REAR, P_HALF,             /* the robot's footprint (to points) */
    P_PAIR_FRONT,                        /* its front lengthened by turn_room (to robots) */
    P_N_FRONT, P_N_REAR, P_N_HALF,       /* the neighbours' footprint */
    P_COUNT
};

typedef struct {
    Py_buffer buf;
    int held;
} Buffer;

static int get_buffer(PyObject *obj, Buffer *b, int writable, Py_ssize_t items, const char *name) {
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->buf, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    b->held = 1;
    const char *fmt = b->buf.format ? b->buf.format : "B";
    if (b->buf.itemsize != 8 || b->buf.len != items * 8 || strcmp(fmt, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "backup_barrier kernel: %s needs %zd contiguous float64 items", name, items);
        return -1;
    }
    return 0;
}

static void release(Buffer *bufs, int n) {
    for (int i = 0; i < n; i++)
        if (bufs[i].held) PyBuffer_Release(&bufs[i].buf);
}

/* backup_barrier(C, N, K, params, p, theta, v, omega|None, elapsed, pos, vel, coop, D,
 *                body, robot_body, theta_other, tau, h_out, body_out|None)
 *
 * C robot states p (C,2), theta (C,), v (C,), omega (C,) or None, each against the N
 * others as they are elapsed (C,) s after the observation: pos (N,2), vel (N,2), coop,
 * D, body, robot_body (1.0 where set), theta_other (N,); tau (K,). h_out (C,N) and
 * body_out (C,N) are written. Returns the number of samples evaluated. */
static PyObject *backup_barrier(PyObject *self, PyObject *args) {
    enum { B_P, B_THETA, B_V, B_OMEGA, B_ELAPSED, B_POS, B_VEL, B_COOP, B_D, B_BODY, B_ROBOT, B_THETA_O,
           B_TAU, B_H, B_BODY_OUT, B_COUNT };
    Py_ssize_t C, N, K;
    PyObject *params_obj, *objs[B_COUNT];
    if (!PyArg_ParseTuple(args, "nnnOOOOOOOOOOOOOOOO", &C, &N, &K, &params_obj,
                          &objs[0], &objs[1], &objs[2], &objs[3], &objs[4], &objs[5], &objs[6], &objs[7],
                          &objs[8], &objs[9], &objs[10], &objs[11], &objs[12], &objs[13], &objs[14]))
        return NULL;
    if (C < 0 || N < 0 || N > 4096 || K < 1 || K > 64) {
        PyErr_SetString(PyExc_ValueError, "backup_barrier kernel: bad sizes (at most 4096 others, 1 to 64 samples)");
        return NULL;
    }
    double prm[P_COUNT];
    if (!PyTuple_Check(params_obj) || PyTuple_GET_SIZE(params_obj) != P_COUNT) {
        PyErr_SetString(PyExc_ValueError, "backup_barrier kernel: params needs a tuple of 10 floats");
        return NULL;
    }
    for (int i = 0; i < P_COUNT; i++) {
        prm[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(params_obj, i));
        if (prm[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    const int has_omega = objs[B_OMEGA] != Py_None, has_body_out = objs[B_BODY_OUT] != Py_None;
    const Py_ssize_t sizes[B_COUNT] = {C * 2, C, C, C, C, N * 2, N * 2, N, N, N, N, N, K, C * N, C * N};
    const char *names[B_COUNT] = {"p", "theta", "v", "omega", "elapsed", "pos", "vel", "coop", "D", "body",
                                  "robot_body", "theta_other", "tau", "h_out", "body_out"};
    Buffer bufs[B_COUNT];
    memset(bufs, 0, sizeof bufs);
    for (int i = 0; i < B_COUNT; i++) {
        if ((i == B_OMEGA && !has_omega) || (i == B_BODY_OUT && !has_body_out)) continue;
        if (get_buffer(objs[i], &bufs[i], i >= B_H, sizes[i], names[i]) < 0) {
            release(bufs, B_COUNT);
            return NULL;
        }
    }
    const double *p = bufs[B_P].buf.buf, *theta = bufs[B_THETA].buf.buf, *v = bufs[B_V].buf.buf;
    const double *omega = has_omega ? bufs[B_OMEGA].buf.buf : NULL, *elapsed = bufs[B_ELAPSED].buf.buf;
    const double *pos = bufs[B_POS].buf.buf, *vel = bufs[B_VEL].buf.buf, *coop = bufs[B_COOP].buf.buf;
    const double *D = bufs[B_D].buf.buf, *body = bufs[B_BODY].buf.buf, *robot_body = bufs[B_ROBOT].buf.buf;
    const double *theta_other = bufs[B_THETA_O].buf.buf, *tau = bufs[B_TAU].buf.buf;
    double *h_out = bufs[B_H].buf.buf, *body_out = has_body_out ? bufs[B_BODY_OUT].buf.buf : NULL;

    const double decel = prm[P_DECEL], alpha = prm[P_ALPHA], clearance = prm[P_CLEARANCE];
    int turning = 0;
    if (has_omega && alpha > 0.0)
        for (Py_ssize_t c = 0; c < C; c++)
            if (omega[c] != 0.0) turning = 1;
    /* The others (Others.path): cooperating ones brake at decel along their velocity
     * (time-equivalent motion), the rest keep it; from the first sample at which none of
     * them moves, and the robot stands (and has stopped turning), every later sample
     * repeats the last, so only the samples up to it are evaluated (as the reference). */
    double speed_o[4096];
    int any_coop = 0, moving = 0;
    double stop_coop = 0.0; /* speeds are >= 0: starting at 0 changes no maximum */
    for (Py_ssize_t n = 0; n < N; n++) {
        speed_o[n] = hypot(vel[2 * n], vel[2 * n + 1]);
        if (coop[n] != 0.0) {
            stop_coop = nan_max(stop_coop, speed_o[n] / decel);
            any_coop = 1;
        } else if (vel[2 * n] != 0.0 || vel[2 * n + 1] != 0.0) {
            moving = 1;
        }
    }
    Py_ssize_t still = 0;
    double t_abs[64];
    for (Py_ssize_t c = 0; c < C; c++) {
        Py_ssize_t s_c = 0;
        if (moving) {
            s_c = K;
        } else if (any_coop) {
            for (Py_ssize_t k = 0; k < K; k++) t_abs[k] = elapsed[c] + tau[k];
            s_c = search_left(t_abs, K, stop_coop);
        }
        if (s_c > still) still = s_c;
    }
    double max_stop = 0.0, max_turn = 0.0;
    for (Py_ssize_t c = 0; c < C; c++) max_stop = nan_max(max_stop, fabs(v[c]) / decel);
    Py_ssize_t s_me = search_left(tau, K, max_stop);
    if (s_me > still) still = s_me;
    if (turning) {
        for (Py_ssize_t c = 0; c < C; c++) max_turn = nan_max(max_turn, fabs(omega[c]) / alpha);
        Py_ssize_t s = search_left(tau, K, max_turn);
        if (s > still) still = s;
    }
    const Py_ssize_t Ke = still + 1 < K ? still + 1 : K;

    const double pt_offset = 0.5 * (prm[P_FRONT] - prm[P_REAR]), pt_half = 0.5 * (prm[P_FRONT] + prm[P_REAR]);
    const double mine_front = prm[P_PAIR_FRONT], rear = prm[P_REAR], half = prm[P_HALF];
    const double n_front = prm[P_N_FRONT], n_rear = prm[P_N_REAR], n_half = prm[P_N_HALF];
    const double box_offset[2] = {0.5 * (mine_front - rear), 0.5 * (n_front - n_rear)};
    const double box_half[2] = {0.5 * (mine_front + rear), 0.5 * (n_front + n_rear)};
    const double box_width[2] = {half, n_half};
    const double mine[5][2] = {{mine_front, half}, {mine_front, -half}, {-rear, half}, {-rear, -half}, {0.0, 0.0}};
    const double theirs[5][2] = {{n_front, n_half}, {n_front, -n_half}, {-n_rear, n_half}, {-n_rear, -n_half}, {0.0, 0.0}};
    const double half_decel = 0.5 * decel, half_alpha = 0.5 * alpha;

    double me_x[64], me_y[64], cos_h[64], sin_h[64], ox[64], oy[64];
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t c = 0; c < C; c++) {
        const double speed = fabs(v[c]), sv = sign_of(v[c]), stop = speed / decel;
        const double ct = cos(theta[c]), st = sin(theta[c]);
        for (Py_ssize_t k = 0; k < Ke; k++) {
            const double t = nan_min(tau[k], stop);
            const double s_me = sv * (t * (speed - half_decel * t));
            me_x[k] = p[2 * c] + s_me * ct;
            me_y[k] = p[2 * c + 1] + s_me * st;
            if (turning) {
                const double w = omega[c], tw = nan_min(tau[k], fabs(w) / alpha);
                const double heading = theta[c] + (w * tw - sign_of(w) * half_alpha * tw * tw);
                cos_h[k] = cos(heading);
                sin_h[k] = sin(heading);
            } else {
                cos_h[k] = ct;
                sin_h[k] = st;
            }
        }
        for (Py_ssize_t n = 0; n < N; n++) {
            const double vx = vel[2 * n], vy = vel[2 * n + 1];
            const int brake = coop[n] != 0.0;
            const double sp = speed_o[n], sp_stop = sp / decel, sp_div = nan_max(sp, 1e-9);
            for (Py_ssize_t k = 0; k < Ke; k++) {
                const double t_abs_k = elapsed[c] + tau[k];
                double move = t_abs_k;
                if (brake) {
                    const double t = nan_min(t_abs_k, sp_stop);
                    move = t * (sp - half_decel * t) / sp_div;
                }
                ox[k] = pos[2 * n] + move * vx;
                oy[k] = pos[2 * n + 1] + move * vy;
            }
            double d2 = INFINITY, rect = INFINITY; /* nan_min(inf, x) is x: no first sample apart */
            for (Py_ssize_t k = 0; k < Ke; k++) {
                const double dx = me_x[k] - ox[k], dy = me_y[k] - oy[k];
                d2 = nan_min(d2, dx * dx + dy * dy);
            }
            double h = sqrt(d2) - D[n];
            double body_h = INFINITY;
            if (body[n] != 0.0) {
                /* Point minus robot, in the robot's frame (heading per sample when turning). */
                for (Py_ssize_t k = 0; k < Ke; k++) {
                    const double rx = ox[k] - me_x[k], ry = oy[k] - me_y[k];
                    const double ahead = rx * cos_h[k] + ry * sin_h[k];
                    const double aside = ry * cos_h[k] - rx * sin_h[k];
                    const double d = rectangle_distance(ahead, aside, pt_offset, pt_half, half, rect);
                    rect = nan_min(rect, d);
                }
                body_h = rect - clearance;
                h = nan_min(h, body_h);
            } else if (robot_body[n] != 0.0) {
                /* Footprint to footprint, the robot's heading held: the corners of each
                 * against the other's rectangle, either way round. */
                const double co = cos(theta_other[n]), so = sin(theta_other[n]);
                for (Py_ssize_t k = 0; k < Ke; k++) {
                    const double dx = me_x[k] - ox[k], dy = me_y[k] - oy[k];
                    for (int j = 0; j < 5; j++) {
                        const double t0 = theirs[j][0], t1 = theirs[j][1];
                        double x = (-dx + co * t0) - so * t1, y = (-dy + so * t0) + co * t1;
                        double d = rectangle_distance(x * ct + y * st, y * ct - x * st,
                                                      box_offset[0], box_half[0], box_width[0], rect);
                        rect = nan_min(rect, d);
                        const double m0 = mine[j][0], m1 = mine[j][1];
                        x = (dx + ct * m0) - st * m1;
                        y = (dy + st * m0) + ct * m1;
                        d = rectangle_distance(x * co + y * so, y * co - x * so,
                                               box_offset[1], box_half[1], box_width[1], rect);
                        rect = nan_min(rect, d);
                    }
                }
                body_h = rect - clearance;
                h = nan_min(h, body_h);
            }
            h_out[c * N + n] = h;
            if (body_out) body_out[c * N + n] = body_h;
        }
    }
    Py_END_ALLOW_THREADS
    release(bufs, B_COUNT);
    return PyLong_FromSsize_t(Ke);
}

static PyMethodDef methods[] = {
    {"backup_barrier", backup_barrier, METH_VARARGS, "agent.safety.backup_barrier's kernel (see agent/_barrier.c)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "agent._barrier", NULL, -1, methods};

PyMODINIT_FUNC PyInit__barrier(void) { return PyModule_Create(&module); }
