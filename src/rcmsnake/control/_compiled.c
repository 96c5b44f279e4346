/* The compiled control step of rcmsnake: Controller.step fused for the built-in fixtures.
 *
 * One call computes what the Python path computes -- the coupled robot's kinematics, the
 * rows and boxes of the built-in fixtures, the objective with the shaft-centring task, one
 * DAQP solve, and the exact check with its halvings -- into buffers allocated once, and
 * answers None whenever a step leaves what it covers (recovery, conflicts, a solver
 * failure, halvings exhausted, a non-finite input), so that the caller runs the Python path,
 * which stays the reference. Every formula below mirrors, operation for operation, the
 * Python code it replaces (kinematics/arm.py, kinematics/robot.py, kinematics/sdm.py,
 * control/fixtures/, control/controller.py); the module must be built without contracting
 * multiplications and additions into FMAs (setup.py passes -ffp-contract=off).
 *
 * DAQP is reached through its documented C API (daqp_quadprog, daqp_default_settings and
 * the DAQPProblem / DAQPResult / DAQPSettings structs of its C documentation), whose
 * addresses the Python side finds in the installed daqp module and verifies against daqp's
 * Python API at first use (rcmsnake/control/compiled.py); if that check fails, the step
 * calls daqp.solve through Python instead.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#ifdef _WIN32
#include <windows.h>
#else
#include <time.h>
#endif

#define NQ 7              /* configuration: six arm joints and the cable */
#define NJ 6              /* arm joints */
#define MAX_HORNER 64     /* Bernstein coefficients */
#define MAX_TASKS 8
#define DAQP_INF 1e30     /* DAQP's "no bound" (solvers.py: _INF) */

static double now(void) {
#ifdef _WIN32
    LARGE_INTEGER f, c;
    QueryPerformanceFrequency(&f);
    QueryPerformanceCounter(&c);
    return (double)c.QuadPart / (double)f.QuadPart;
#else
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
}

/* ------------------------------------------------------------------------- the robot */

enum { SDM_BERNSTEIN = 0, SDM_ARC = 1, SDM_EXTERNAL = 2 };  /* external: evaluated by the caller */

typedef struct {
    double d[NJ], a[NJ], ca[NJ], sa[NJ];   /* D-H table (DHArm._d, _a, _ca, _sa) */
    double tool_length, cr, sr;            /* CoupledRobot.tool_length, _roll_cs */
    double cable_lo, cable_hi;             /* sdm.cable_range */
    int sdm_kind;
    /* SDMModel._hot */
    double inv_length, n_minus_1;
    int horner_n;
    double w[MAX_HORNER], dw[MAX_HORNER];
    double sines[12];
    /* ConstantCurvatureSDM */
    double arc_length, tendon_offset;
} Robot;

/* Everything of one configuration the step uses (RobotState's quantities). */
typedef struct {
    double q[NQ];
    double R[9];          /* flange rotation, row-major (RobotState._rot) */
    double p[3];          /* flange origin = a point of the shaft axis */
    double tip[3];
    double base[3];       /* snake base */
    double J[3 * NQ];     /* linear tip Jacobian, row-major */
    double cols[NJ][6];   /* per arm joint: flange linear velocity, joint axis (_cols) */
} Kin;

/* Python's `x ** y` on floats is libm's pow. GCC rewrites pow(x, 2.0) as x * x, which
   rounds differently in the last bit for about 1 cable in 1000 (the constant-curvature
   model's versine): the library's pow is called through a pointer it cannot see through. */
static double (*volatile libm_pow)(double, double) = pow;

/* SDMModel._eval / ConstantCurvatureSDM._eval */
static void sdm_eval(const Robot *r, double c, double *x, double *z, double *dx, double *dz) {
    if (r->sdm_kind == SDM_BERNSTEIN) {
        double t = c * r->inv_length;
        double l = 1.0 - t;
        double s = t / l;
        double acc = 0.0, dacc = 0.0;
        for (int k = 0; k < r->horner_n; k++) {
            acc = acc * s + r->w[k];
            dacc = dacc * s + r->dw[k];
        }
        double ln1 = pow(l, r->n_minus_1);
        double xv = acc * ln1 * l;
        double dxv = dacc * ln1;
        const double *h = r->sines;
        double p1 = h[1] * xv + h[2];
        double p2 = h[5] * xv + h[6];
        double p3 = h[9] * xv + h[10];
        *x = xv;
        *z = h[0] * sin(p1) + h[4] * sin(p2) + h[8] * sin(p3);
        *dx = dxv;
        *dz = (h[3] * cos(p1) + h[7] * cos(p2) + h[11] * cos(p3)) * dxv;
    } else {
        double big_l = r->arc_length;
        double k = 1.0 / r->tendon_offset;
        double th = c * k;
        double xv, zv, dx_dth, dz_dth;
        if (fabs(th) < 1e-2) {
            double t2 = th * th;
            xv = big_l * th * (0.5 - t2 * (1.0 / 24.0 - t2 / 720.0));
            zv = big_l * (1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 / 5040.0)));
            dx_dth = big_l * (0.5 - t2 * (1.0 / 8.0 - t2 / 144.0));
            dz_dth = big_l * th * (-1.0 / 3.0 + t2 * (1.0 / 30.0 - t2 / 840.0));
        } else {
            double s = sin(th);
            double co = cos(th);
            double versine = 2.0 * libm_pow(sin(0.5 * th), 2.0);
            xv = big_l * versine / th;
            zv = big_l * s / th;
            dx_dth = big_l * (th * s - versine) / (th * th);
            dz_dth = big_l * (th * co - s) / (th * th);
        }
        *x = xv;
        *z = zv;
        *dx = dx_dth * k;
        *dz = dz_dth * k;
    }
}

static void kin_compute_local(const Robot *rb, const double *q, double tx, double tz, double dx,
                              double dz, Kin *out);

/* DHArm.chain followed by RobotState.__init__ */
static void kin_compute(const Robot *rb, const double *q, Kin *out) {
    double cable = q[6];
    if (cable < rb->cable_lo) cable = rb->cable_lo;   /* min(max(c, lo), hi) */
    if (cable > rb->cable_hi) cable = rb->cable_hi;
    double tx, tz, dx, dz;
    sdm_eval(rb, cable, &tx, &tz, &dx, &dz);
    kin_compute_local(rb, q, tx, tz, dx, dz, out);
}

/* The same with the SDM's tip (tx, 0, tz) and derivative (dx, 0, dz) in the snake-base
   frame given. */
static void kin_compute_local(const Robot *rb, const double *q, double tx, double tz, double dx,
                              double dz, Kin *out) {
    double fr[NJ][9], fp[NJ][3];   /* frames 0..5 (frame 0 the base) */
    double r[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0};
    double px = 0.0, py = 0.0, pz = 0.0;
    memcpy(out->q, q, sizeof(double) * NQ);
    for (int i = 0; i < NJ; i++) {
        memcpy(fr[i], r, sizeof r);
        fp[i][0] = px; fp[i][1] = py; fp[i][2] = pz;
        double ct = cos(q[i]), st = sin(q[i]);
        double di = rb->d[i], ai = rb->a[i], ca = rb->ca[i], sa = rb->sa[i];
        double r00 = r[0], r01 = r[1], r02 = r[2], r10 = r[3], r11 = r[4], r12 = r[5];
        double r20 = r[6], r21 = r[7], r22 = r[8];
        double x0 = r00 * ct + r01 * st, x1 = r10 * ct + r11 * st, x2 = r20 * ct + r21 * st;
        double y0 = r01 * ct - r00 * st, y1 = r11 * ct - r10 * st, y2 = r21 * ct - r20 * st;
        double ny0 = y0 * ca + r02 * sa, ny1 = y1 * ca + r12 * sa, ny2 = y2 * ca + r22 * sa;
        double nz0 = r02 * ca - y0 * sa, nz1 = r12 * ca - y1 * sa, nz2 = r22 * ca - y2 * sa;
        px += r02 * di + x0 * ai;
        py += r12 * di + x1 * ai;
        pz += r22 * di + x2 * ai;
        r[0] = x0; r[1] = ny0; r[2] = nz0;
        r[3] = x1; r[4] = ny1; r[5] = nz1;
        r[6] = x2; r[7] = ny2; r[8] = nz2;
    }
    double cr = rb->cr, sr = rb->sr, length = rb->tool_length;
    double fx = cr * tx, fy = sr * tx, fz = length + tz;
    double ox = r[0] * fx + r[1] * fy + r[2] * fz;
    double oy = r[3] * fx + r[4] * fy + r[5] * fz;
    double oz = r[6] * fx + r[7] * fy + r[8] * fz;
    double ex = px + ox, ey = py + oy, ez = pz + oz;
    double gx = cr * dx, gy = sr * dx, gz = dz;
    for (int i = 0; i < NJ; i++) {
        const double *ri = fr[i], *pi = fp[i];
        double zx = ri[2], zy = ri[5], zz = ri[8];
        double ax = px - pi[0], ay = py - pi[1], az = pz - pi[2];
        double bx = ex - pi[0], by = ey - pi[1], bz = ez - pi[2];
        double *c = out->cols[i];
        c[0] = zy * az - zz * ay;
        c[1] = zz * ax - zx * az;
        c[2] = zx * ay - zy * ax;
        c[3] = zx; c[4] = zy; c[5] = zz;
        out->J[i] = zy * bz - zz * by;
        out->J[NQ + i] = zz * bx - zx * bz;
        out->J[2 * NQ + i] = zx * by - zy * bx;
    }
    out->J[6] = r[0] * gx + r[1] * gy + r[2] * gz;
    out->J[NQ + 6] = r[3] * gx + r[4] * gy + r[5] * gz;
    out->J[2 * NQ + 6] = r[6] * gx + r[7] * gy + r[8] * gz;
    memcpy(out->R, r, sizeof r);
    out->p[0] = px; out->p[1] = py; out->p[2] = pz;
    out->tip[0] = ex; out->tip[1] = ey; out->tip[2] = ez;
    out->base[0] = px + length * r[2];
    out->base[1] = py + length * r[5];
    out->base[2] = pz + length * r[8];
}

/* RobotState._axis_rates: d(axis)/dq_i = z_i x axis */
static void axis_rates(const Kin *k, double rates[NJ][3]) {
    double ax = k->R[2], ay = k->R[5], az = k->R[8];
    for (int i = 0; i < NJ; i++) {
        double zx = k->cols[i][3], zy = k->cols[i][4], zz = k->cols[i][5];
        rates[i][0] = zy * az - zz * ay;
        rates[i][1] = zz * ax - zx * az;
        rates[i][2] = zx * ay - zy * ax;
    }
}

/* RobotState.closest_point: the closest point of the shaft axis to `pt` and its (3, 7)
   Jacobian, row-major. */
static void closest_point(const Kin *k, const double rates[NJ][3], const double *pt,
                          double closest[3], double jac[3 * NQ]) {
    double ax = k->R[2], ay = k->R[5], az = k->R[8];
    double fx = k->p[0], fy = k->p[1], fz = k->p[2];
    double wx = fx - pt[0], wy = fy - pt[1], wz = fz - pt[2];
    double s = -(ax * wx + ay * wy + az * wz);
    closest[0] = fx + s * ax;
    closest[1] = fy + s * ay;
    closest[2] = fz + s * az;
    for (int i = 0; i < NJ; i++) {
        double vx = k->cols[i][0], vy = k->cols[i][1], vz = k->cols[i][2];
        double dx = rates[i][0], dy = rates[i][1], dz = rates[i][2];
        double t = ax * vx + ay * vy + az * vz + wx * dx + wy * dy + wz * dz;
        jac[i] = vx + s * dx - ax * t;
        jac[NQ + i] = vy + s * dy - ay * t;
        jac[2 * NQ + i] = vz + s * dz - az * t;
    }
    jac[6] = jac[NQ + 6] = jac[2 * NQ + 6] = 0.0;
}

/* Python's min(a, b): a unless b < a */
static inline double pymin(double a, double b) { return b < a ? b : a; }

/* numpy's small matrix products (through its BLAS) round differently per output entry:
   fused multiply-adds, in an order that depends on the kernel and the entry. The Python
   side finds, per entry, which of these formulas reproduces numpy bit for bit
   (compiled._formula_codes) and the kernel evaluates that one.
   comb3: the sum of a_k b_k over k = 0, 1, 2; code = 6 * shape + permutation (i, j, k). */
static const int PERM3[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};

static inline double comb3(double a0, double b0, double a1, double b1, double a2, double b2,
                           int code) {
    const double a[3] = {a0, a1, a2}, b[3] = {b0, b1, b2};
    const int *p = PERM3[code % 6];
    int i = p[0], j = p[1], k = p[2];
    switch (code / 6) {
    case 0: return (a[i] * b[i] + a[j] * b[j]) + a[k] * b[k];
    case 1: return fma(a[k], b[k], fma(a[j], b[j], a[i] * b[i]));
    case 2: return fma(a[k], b[k], a[i] * b[i] + a[j] * b[j]);
    case 3: return fma(a[j], b[j], a[i] * b[i]) + a[k] * b[k];
    case 4: return a[i] * b[i] + fma(a[j], b[j], a[k] * b[k]);
    default: return fma(a[i], b[i], fma(a[j], b[j], a[k] * b[k]));
    }
}

/* comb2: the sum of a_k b_k over k = 0, 1 */
static inline double comb2(double a0, double b0, double a1, double b1, int code) {
    switch (code) {
    case 0: return a0 * b0 + a1 * b1;
    case 1: return fma(a1, b1, a0 * b0);
    default: return fma(a0, b0, a1 * b1);
    }
}

/* Which formula each product of the Python path uses, per output entry. */
typedef struct {
    int dot;              /* 1-D @ 1-D of length 3 */
    int rtr[NQ * NQ];     /* R.T @ R, R (3, 7) */
    int rtx[NQ];          /* R.T @ x, x (3,) */
    int vj[NQ];           /* v @ J, v (3,), J (3, 7) */
    int skew[3 * NJ];     /* S @ J, S (3, 3), J (3, 6) */
} Formulas;

#define DOT3(F, a, b) comb3((a)[0], (b)[0], (a)[1], (b)[1], (a)[2], (b)[2], (F)->dot)

/* ---------------------------------------------------------------------- the fixtures */

enum {
    FX_RCM = 1, FX_INSERTION = 2, FX_CABLE = 3, FX_JOINT_POSITION = 4, FX_JOINT_VELOCITY = 5,
    FX_CONE = 6, FX_PLANE_TIP = 7, FX_PLANE_BASE = 8,
};

/* Parameter layouts (packed by each fixture's _pack(), in control/fixtures/):
   RCM: point(3), radius, apothem, m, cos_sin(2m)          rows m
   INSERTION: point(3), min_depth, max_depth, safety       rows 2
   CABLE: box_lo, box_hi, lo, hi                           box (recoverable)
   JOINT_POSITION: box_lo(7), box_hi(7), lo(6), hi(6)      box (recoverable)
   JOINT_VELOCITY: lb(7), ub(7)                            box (speed)
   CONE: hole_axis(3), cos, max_angle                      rows 1
   PLANE_*: normal(3), point(3), safety                    rows 1 */

typedef struct {
    int kind;
    int nrows;
    const double *par;
    const int *codes;   /* RCM: (m, 3) for cos_sin @ basis, (m, 7) normals @ jac, (m,) normals @ u */
} FixtureSpec;

static double fixture_margin(const FixtureSpec *f, const Kin *k, const Formulas *F) {
    const double *p = f->par;
    switch (f->kind) {
    case FX_RCM: {   /* radius - rcm_distance(state, point) */
        double ax = k->R[2], ay = k->R[5], az = k->R[8];
        double wx = k->p[0] - p[0], wy = k->p[1] - p[1], wz = k->p[2] - p[2];
        double t = ax * wx + ay * wy + az * wz;
        double ux = wx - t * ax, uy = wy - t * ay, uz = wz - t * az;
        return p[3] - sqrt(ux * ux + uy * uy + uz * uz);
    }
    case FX_INSERTION: {
        double v[3] = {k->base[0] - p[0], k->base[1] - p[1], k->base[2] - p[2]};
        double axis[3] = {k->R[2], k->R[5], k->R[8]};
        double depth = DOT3(F, axis, v);
        return pymin(depth - p[3], p[4] - depth);
    }
    case FX_CABLE: {
        double cable = k->q[6];
        return pymin(cable - p[2], p[3] - cable);
    }
    case FX_JOINT_POSITION: {
        double m = INFINITY;
        for (int i = 0; i < NJ; i++) {
            double a = k->q[i];
            /* min(m, a - lo, hi - a) */
            double lo = a - p[14 + i], hi = p[20 + i] - a;
            double best = m;
            if (lo < best) best = lo;
            if (hi < best) best = hi;
            m = best;
        }
        return m;
    }
    case FX_JOINT_VELOCITY:
        return INFINITY;
    case FX_CONE: {
        double axis[3] = {k->R[2], k->R[5], k->R[8]};
        double c = DOT3(F, p, axis);
        c = c < 1.0 ? c : 1.0;           /* max(-1.0, min(1.0, c)), NaN as Python has it */
        c = c > -1.0 ? c : -1.0;
        return p[4] - acos(c);
    }
    case FX_PLANE_TIP:
    case FX_PLANE_BASE: {
        const double *b = f->kind == FX_PLANE_TIP ? k->tip : k->base;
        double v[3] = {b[0] - p[3], b[1] - p[4], b[2] - p[5]};
        return DOT3(F, p, v);
    }
    }
    return NAN;
}

/* ------------------------------------------------------------------------ DAQP's C API */

/* The documented structs of DAQP's C interface, leading fields only; zeroed padding stands
   for fields later versions append (the documentation initialises the problem with its
   leading fields and lets the rest be zero, and so do we). */
typedef struct {
    int n, m, ms;
    double *H, *f, *A, *bupper, *blower;
    int *sense;
    int *break_points;
    int nh;
    int problem_type;
    char reserved[256];
} DaqpProblem;

typedef struct {
    double *x, *lam;
    double fval, soft_slack;
    int exitflag, iter, nodes;
    double solve_time, setup_time;
    char reserved[256];
} DaqpResult;

typedef union {
    double primal_tol;      /* the first field of DAQPSettings in every release */
    char bytes[2048];
    double align;
} DaqpSettings;

typedef void (*daqp_quadprog_fn)(void *res, void *qp, void *settings);
typedef void (*daqp_default_settings_fn)(void *settings);

static daqp_quadprog_fn g_quadprog = NULL;
static DaqpSettings g_settings;        /* daqp_default_settings() with primal_tol set */

/* ---------------------------------------------------------------- Python object types */

typedef struct {
    PyObject_HEAD
    Kin k;
    int nf;
    double *margins;        /* nf margins at this state, or NULL */
    PyObject *fixtures;     /* the tuple of fixtures they belong to (or NULL) */
    PyObject *cache[10];    /* Python views, built on request */
} KinObject;

static PyTypeObject Kin_Type;

enum { C_Q, C_TIP, C_AXIS_POINT, C_AXIS, C_BASE, C_TIPJ, C_ARMJ, C_ROT, C_COLS, C_MARGINS };

static void Kin_dealloc(KinObject *self) {
    for (int i = 0; i < 10; i++) Py_XDECREF(self->cache[i]);
    Py_XDECREF(self->fixtures);
    PyMem_Free(self->margins);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static KinObject *kin_new(const Kin *k, int nf, const double *margins, PyObject *fixtures) {
    KinObject *o = PyObject_New(KinObject, &Kin_Type);
    if (o == NULL) return NULL;
    o->k = *k;
    o->nf = 0;
    o->margins = NULL;
    o->fixtures = NULL;
    memset(o->cache, 0, sizeof o->cache);
    if (margins != NULL) {
        o->margins = PyMem_Malloc(sizeof(double) * (nf > 0 ? nf : 1));
        if (o->margins == NULL) {
            Py_DECREF(o);
            return (KinObject *)PyErr_NoMemory();
        }
        memcpy(o->margins, margins, sizeof(double) * nf);
        o->nf = nf;
        Py_INCREF(fixtures);
        o->fixtures = fixtures;
    }
    return o;
}

/* A read-only float64 array holding a copy of `data`. */
static PyObject *frozen_array(int nd, npy_intp *dims, const double *data) {
    PyObject *arr = PyArray_SimpleNew(nd, dims, NPY_DOUBLE);
    if (arr == NULL) return NULL;
    npy_intp n = 1;
    for (int i = 0; i < nd; i++) n *= dims[i];
    memcpy(PyArray_DATA((PyArrayObject *)arr), data, sizeof(double) * n);
    PyArray_CLEARFLAGS((PyArrayObject *)arr, NPY_ARRAY_WRITEABLE);
    return arr;
}

static PyObject *vec3(const double *v) {
    npy_intp d = 3;
    return frozen_array(1, &d, v);
}

static PyObject *Kin_build(KinObject *self, int which) {
    const Kin *k = &self->k;
    switch (which) {
    case C_Q: { npy_intp d = NQ; return frozen_array(1, &d, k->q); }
    case C_TIP: return vec3(k->tip);
    case C_AXIS_POINT: return vec3(k->p);
    case C_AXIS: { double a[3] = {k->R[2], k->R[5], k->R[8]}; return vec3(a); }
    case C_BASE: return vec3(k->base);
    case C_TIPJ: { npy_intp d[2] = {3, NQ}; return frozen_array(2, d, k->J); }
    case C_ARMJ: {
        double j[36];
        for (int r = 0; r < 6; r++)
            for (int c = 0; c < NJ; c++) j[r * NJ + c] = k->cols[c][r];
        npy_intp d[2] = {6, NJ};
        return frozen_array(2, d, j);
    }
    case C_ROT: {
        PyObject *l = PyList_New(9);
        if (l == NULL) return NULL;
        for (int i = 0; i < 9; i++) {
            PyObject *v = PyFloat_FromDouble(k->R[i]);
            if (v == NULL) { Py_DECREF(l); return NULL; }
            PyList_SET_ITEM(l, i, v);
        }
        return l;
    }
    case C_COLS: {
        PyObject *l = PyList_New(NJ);
        if (l == NULL) return NULL;
        for (int i = 0; i < NJ; i++) {
            PyObject *t = PyTuple_New(6);
            if (t == NULL) { Py_DECREF(l); return NULL; }
            for (int j = 0; j < 6; j++) {
                PyObject *v = PyFloat_FromDouble(k->cols[i][j]);
                if (v == NULL) { Py_DECREF(t); Py_DECREF(l); return NULL; }
                PyTuple_SET_ITEM(t, j, v);
            }
            PyList_SET_ITEM(l, i, t);
        }
        return l;
    }
    case C_MARGINS: {
        if (self->margins == NULL) Py_RETURN_NONE;
        PyObject *t = PyTuple_New(self->nf);
        if (t == NULL) return NULL;
        for (int i = 0; i < self->nf; i++) {
            PyObject *v = PyFloat_FromDouble(self->margins[i]);
            if (v == NULL) { Py_DECREF(t); return NULL; }
            PyTuple_SET_ITEM(t, i, v);
        }
        return t;
    }
    }
    Py_RETURN_NONE;
}

static PyObject *Kin_get(KinObject *self, void *closure) {
    int which = (int)(intptr_t)closure;
    if (self->cache[which] == NULL) {
        self->cache[which] = Kin_build(self, which);
        if (self->cache[which] == NULL) return NULL;
    }
    Py_INCREF(self->cache[which]);
    return self->cache[which];
}

static PyObject *Kin_get_fixtures(KinObject *self, void *closure) {
    (void)closure;
    if (self->fixtures == NULL) Py_RETURN_NONE;
    Py_INCREF(self->fixtures);
    return self->fixtures;
}

static PyGetSetDef Kin_getset[] = {
    {"q", (getter)Kin_get, NULL, "configuration (7,)", (void *)C_Q},
    {"tip", (getter)Kin_get, NULL, "SDM tip [m]", (void *)C_TIP},
    {"axis_point", (getter)Kin_get, NULL, "flange origin [m]", (void *)C_AXIS_POINT},
    {"axis", (getter)Kin_get, NULL, "shaft direction", (void *)C_AXIS},
    {"snake_base", (getter)Kin_get, NULL, "snake base [m]", (void *)C_BASE},
    {"tip_jacobian", (getter)Kin_get, NULL, "tip Jacobian (3, 7)", (void *)C_TIPJ},
    {"arm_jacobian", (getter)Kin_get, NULL, "arm Jacobian (6, 6)", (void *)C_ARMJ},
    {"rot", (getter)Kin_get, NULL, "flange rotation, 9 floats row-major", (void *)C_ROT},
    {"cols", (getter)Kin_get, NULL, "per joint: flange velocity and axis", (void *)C_COLS},
    {"margins", (getter)Kin_get, NULL, "exact margins at this state, or None", (void *)C_MARGINS},
    {"fixtures", (getter)Kin_get_fixtures, NULL, "the fixtures of `margins`", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject Kin_Type = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rcmsnake.control._compiled.Kin",
    .tp_basicsize = sizeof(KinObject),
    .tp_dealloc = (destructor)Kin_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Kinematic quantities of one configuration, computed by the compiled step.",
    .tp_getset = Kin_getset,
};

/* Slot offsets of the Python KernelState (a RobotState subclass), given at set-up. */
static PyTypeObject *g_state_type = NULL;      /* KernelState */
static PyTypeObject *g_robot_state_type = NULL; /* RobotState */
static PyTypeObject *g_result_type = NULL;      /* the StepResult subclass of compiled steps */
static Py_ssize_t g_off_kin, g_off_rates, g_off_axisj, g_off_closest, g_off_margins;
static PyObject *g_status_ok, *g_status_scaled;
static PyObject *g_empty_tuple, *g_empty_str;
static PyObject *g_halved_messages;             /* tuple: message for n halvings */
static PyObject *g_daqp_solve = NULL;           /* daqp.solve, when the C API is not used */
static PyObject *g_daqp_kwargs = NULL;
/* interned names */
static PyObject *s_dq, *s_q, *s_status, *s_state, *s_tip_error, *s_violated, *s_conflicting,
    *s_backtracks, *s_message, *s_build_time, *s_solve_time, *s_step_time, *s_lazy,
    *s_cached_margins, *s_tip, *s_tip_jacobian, *s_axis_point, *s_snake_base, *s_rot, *s_cols,
    *s_target_attr;

static inline void set_slot(PyObject *obj, Py_ssize_t off, PyObject *value) {
    PyObject **slot = (PyObject **)((char *)obj + off);
    PyObject *old = *slot;
    Py_INCREF(value);
    *slot = value;
    Py_XDECREF(old);
}

static PyObject *make_state(KinObject *kin) {
    PyObject *st = g_state_type->tp_alloc(g_state_type, 0);
    if (st == NULL) return NULL;
    set_slot(st, g_off_kin, (PyObject *)kin);
    set_slot(st, g_off_rates, Py_None);
    set_slot(st, g_off_axisj, Py_None);
    set_slot(st, g_off_closest, Py_None);
    set_slot(st, g_off_margins, Py_None);
    return st;
}

/* The Kin of a KernelState, or NULL when it has none (a state made by hand). */
static KinObject *state_kin(PyObject *st) {
    PyObject *kin = *(PyObject **)((char *)st + g_off_kin);
    return kin != NULL && Py_IS_TYPE(kin, &Kin_Type) ? (KinObject *)kin : NULL;
}

/* ------------------------------------------------------------------------ the kernel */

typedef struct {
    PyObject_HEAD
    Robot robot;
    int nf;                    /* fixtures */
    FixtureSpec *fx;
    double *par;               /* packed fixture parameters */
    int *codes;                /* formula codes of the RCM fixtures */
    Formulas F;
    int K;                     /* rows */
    PyObject *fixtures;        /* the controller's fixtures tuple (identity of margins) */
    double w2[NQ * NQ];
    double max_step;           /* < 0: unbounded */
    int ntasks;
    int task_kind[MAX_TASKS];                   /* 0: ShaftCenteringTask, 1: PostureTask */
    double task_point[MAX_TASKS][3], task_gain[MAX_TASKS];
    PyObject *task_obj[MAX_TASKS];              /* a PostureTask: its target is read each step */
    double task_diag[MAX_TASKS][NQ], task_weights[MAX_TASKS][NQ], task_target[MAX_TASKS][NQ];
    int task_has_target[MAX_TASKS];
    double pull_back;
    int max_backtracks;
    double exact_tol, cable_tol, reading_slack;
    int direct;                /* solve through DAQP's C API */
    /* buffers (numpy arrays, so that daqp.solve can take them too) */
    PyObject *aP, *ac, *aG, *abu, *abl, *asense;
    double *P, *c, *G, *bu, *bl;
    int *sense;
    double *h_raw, *h, *h_hold, *lam, *margins0, *margins1;
    double lb[NQ], ub[NQ];
    PyObject *solve_args;      /* (P, c, G, bu, bl, sense) */
    int busy;                  /* a step is using the buffers (see Kernel_step) */
} KernelObject;

static void Kernel_dealloc(KernelObject *self) {
    for (int t = 0; t < MAX_TASKS; t++) Py_XDECREF(self->task_obj[t]);
    Py_XDECREF(self->fixtures);
    Py_XDECREF(self->aP); Py_XDECREF(self->ac); Py_XDECREF(self->aG);
    Py_XDECREF(self->abu); Py_XDECREF(self->abl); Py_XDECREF(self->asense);
    Py_XDECREF(self->solve_args);
    PyMem_Free(self->fx);
    PyMem_Free(self->par);
    PyMem_Free(self->codes);
    PyMem_Free(self->h_raw);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Read `n` floats of a Python sequence into `out`. */
static int read_floats(PyObject *seq, double *out, Py_ssize_t n, const char *what) {
    /* a tuple copy: a float's __float__ cannot change the sequence being read */
    PyObject *fast = PySequence_Tuple(seq);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values, got %zd", what, n,
                     PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
        if (out[i] == -1.0 && PyErr_Occurred()) { Py_DECREF(fast); return -1; }
    }
    Py_DECREF(fast);
    return 0;
}

static PyObject *new_buffer(int nd, npy_intp *dims, int type) {
    PyObject *a = PyArray_ZEROS(nd, dims, type, 0);
    return a;
}

static int read_ints(PyObject *seq, int *out, Py_ssize_t n, int hi, const char *what) {
    PyObject *fast = PySequence_Tuple(seq);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values, got %zd", what, n,
                     PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(fast, i));
        if (v == -1 && PyErr_Occurred()) { Py_DECREF(fast); return -1; }
        if (v < 0 || v >= hi) {
            PyErr_Format(PyExc_ValueError, "%s: formula code %ld out of range", what, v);
            Py_DECREF(fast);
            return -1;
        }
        out[i] = (int)v;
    }
    Py_DECREF(fast);
    return 0;
}

/* The number of parameters a fixture kind packs, for `rows` rows (-1: unknown kind). */
static Py_ssize_t params_of(int kind, int rows) {
    switch (kind) {
    case FX_RCM: return 6 + 2 * (Py_ssize_t)rows;
    case FX_INSERTION: return rows == 2 ? 6 : -1;
    case FX_CABLE: return rows == 0 ? 4 : -1;
    case FX_JOINT_POSITION: return rows == 0 ? 26 : -1;
    case FX_JOINT_VELOCITY: return rows == 0 ? 14 : -1;
    case FX_CONE: return rows == 1 ? 5 : -1;
    case FX_PLANE_TIP: case FX_PLANE_BASE: return rows == 1 ? 7 : -1;
    }
    return -1;
}

/* The robot pack: (d6, a6, ca6, sa6, tool_length, cr, sr, cable_lo, cable_hi, sdm_kind,
   sdm_params); an external SDM only where `external_ok`. */
static int parse_robot(PyObject *robot, Robot *rb, int external_ok) {
    PyObject *d, *a, *ca, *sa, *sdm_params;
    int sdm_kind;
    memset(rb, 0, sizeof *rb);
    if (!PyArg_ParseTuple(robot, "OOOOdddddiO", &d, &a, &ca, &sa, &rb->tool_length, &rb->cr,
                          &rb->sr, &rb->cable_lo, &rb->cable_hi, &sdm_kind, &sdm_params))
        return -1;
    if (read_floats(d, rb->d, NJ, "d") || read_floats(a, rb->a, NJ, "a") ||
        read_floats(ca, rb->ca, NJ, "ca") || read_floats(sa, rb->sa, NJ, "sa"))
        return -1;
    rb->sdm_kind = sdm_kind;
    if (sdm_kind == SDM_BERNSTEIN) {
        PyObject *w, *dw, *sines;
        if (!PyArg_ParseTuple(sdm_params, "ddOOO", &rb->inv_length, &rb->n_minus_1, &w, &dw,
                              &sines))
            return -1;
        Py_ssize_t n = PySequence_Size(w);
        if (n < 1 || n > MAX_HORNER) {
            PyErr_SetString(PyExc_ValueError, "unsupported Bernstein degree");
            return -1;
        }
        rb->horner_n = (int)n;
        if (read_floats(w, rb->w, n, "w") || read_floats(dw, rb->dw, n, "dw") ||
            read_floats(sines, rb->sines, 12, "sines"))
            return -1;
    } else if (sdm_kind == SDM_ARC) {
        if (!PyArg_ParseTuple(sdm_params, "dd", &rb->arc_length, &rb->tendon_offset)) return -1;
    } else if (!(sdm_kind == SDM_EXTERNAL && external_ok)) {
        PyErr_SetString(PyExc_ValueError, "unknown SDM kind");
        return -1;
    }
    return 0;
}

/* Kernel(robot, fixtures, objective, formulas, fixture_tuple, direct)
     robot: (d6, a6, ca6, sa6, tool_length, cr, sr, cable_lo, cable_hi, sdm_kind, sdm_params)
       sdm_params: (inv_length, n_minus_1, w, dw, sines12) or (length, tendon_offset)
     fixtures: sequence of (kind, nrows, params, codes); codes: 11 m ints for an RCM of
       m sides (cos_sin @ basis, normals @ jac, normals @ u), none otherwise
     formulas: (dot, rtr49, rtx7, vj7, skew18), codes of comb3
     objective: (w2_49, max_step_or_None, tasks ((point3, gain), ...), pull_back,
                 max_backtracks, exact_tol, cable_tol, reading_slack) */
static int Kernel_init(KernelObject *self, PyObject *args, PyObject *kwds) {
    PyObject *robot, *fixtures, *objective, *formulas, *fixture_tuple;
    int direct;
    (void)kwds;
    if (g_state_type == NULL || g_result_type == NULL || g_daqp_solve == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "call setup() before making a kernel");
        return -1;
    }
    if (self->fx != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "a kernel is initialised once");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOO!p", &robot, &fixtures, &objective, &formulas,
                          &PyTuple_Type, &fixture_tuple, &direct))
        return -1;
    {
        PyObject *rtr, *rtx, *vj, *skew;
        if (!PyArg_ParseTuple(formulas, "iOOOO", &self->F.dot, &rtr, &rtx, &vj, &skew) ||
            read_ints(rtr, self->F.rtr, NQ * NQ, 36, "rtr") || read_ints(rtx, self->F.rtx, NQ, 36, "rtx") ||
            read_ints(vj, self->F.vj, NQ, 36, "vj") || read_ints(skew, self->F.skew, 3 * NJ, 36, "skew"))
            return -1;
        if (self->F.dot < 0 || self->F.dot >= 36) {
            PyErr_SetString(PyExc_ValueError, "dot: formula code out of range");
            return -1;
        }
    }
    if (parse_robot(robot, &self->robot, 0)) return -1;

    PyObject *fxs = PySequence_Tuple(fixtures);   /* a copy: see read_floats */
    if (fxs == NULL) return -1;
    Py_ssize_t nf = PySequence_Fast_GET_SIZE(fxs);
    self->nf = (int)nf;
    self->fx = PyMem_Calloc(nf > 0 ? nf : 1, sizeof(FixtureSpec));
    Py_ssize_t npar = 0, ncodes = 0;
    int *nparams = PyMem_Calloc(nf > 0 ? nf : 1, sizeof(int));
    if (self->fx == NULL || nparams == NULL) { Py_DECREF(fxs); PyMem_Free(nparams); PyErr_NoMemory(); return -1; }
    for (Py_ssize_t i = 0; i < nf; i++) {
        PyObject *spec = PySequence_Fast_GET_ITEM(fxs, i), *params, *codes;
        if (!PyTuple_Check(spec) ||
            !PyArg_ParseTuple(spec, "iiOO", &self->fx[i].kind, &self->fx[i].nrows, &params, &codes)) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "fixture spec must be a tuple");
            Py_DECREF(fxs); PyMem_Free(nparams); return -1;
        }
        nparams[i] = (int)PySequence_Size(params);
        if (nparams[i] < 0 || self->fx[i].nrows < 0 || self->fx[i].nrows > 100000 ||
            params_of(self->fx[i].kind, self->fx[i].nrows) != nparams[i]) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "malformed fixture spec");
            Py_DECREF(fxs); PyMem_Free(nparams); return -1;
        }
        npar += nparams[i];
        if (self->fx[i].kind == FX_RCM) ncodes += 11 * (Py_ssize_t)self->fx[i].nrows;
    }
    self->par = PyMem_Calloc(npar > 0 ? npar : 1, sizeof(double));
    self->codes = PyMem_Calloc(ncodes > 0 ? ncodes : 1, sizeof(int));
    if (self->par == NULL || self->codes == NULL) { Py_DECREF(fxs); PyMem_Free(nparams); PyErr_NoMemory(); return -1; }
    npar = 0;
    ncodes = 0;
    int K = 0;
    for (Py_ssize_t i = 0; i < nf; i++) {
        PyObject *spec = PySequence_Fast_GET_ITEM(fxs, i);
        if (read_floats(PyTuple_GET_ITEM(spec, 2), self->par + npar, nparams[i], "fixture")) {
            Py_DECREF(fxs); PyMem_Free(nparams); return -1;
        }
        self->fx[i].par = self->par + npar;
        npar += nparams[i];
        if (self->fx[i].kind == FX_RCM) {
            int m = self->fx[i].nrows;
            if (m < 1 || (int)self->fx[i].par[5] != m) {
                PyErr_SetString(PyExc_ValueError, "malformed RCM spec");
                Py_DECREF(fxs); PyMem_Free(nparams); return -1;
            }
            int *codes = self->codes + ncodes;
            /* cos_sin @ basis codes are comb2 codes (0..2), the others comb3 (0..35) */
            if (read_ints(PyTuple_GET_ITEM(spec, 3), codes, 11 * (Py_ssize_t)m, 36, "rcm codes")) {
                Py_DECREF(fxs); PyMem_Free(nparams); return -1;
            }
            for (int j = 0; j < 3 * m; j++)
                if (codes[j] > 2) {
                    PyErr_SetString(PyExc_ValueError, "rcm codes: comb2 code out of range");
                    Py_DECREF(fxs); PyMem_Free(nparams); return -1;
                }
            self->fx[i].codes = codes;
            ncodes += 11 * (Py_ssize_t)m;
        }
        K += self->fx[i].nrows;
    }
    Py_DECREF(fxs);
    PyMem_Free(nparams);
    self->K = K;
    Py_INCREF(fixture_tuple);
    self->fixtures = fixture_tuple;

    PyObject *w2, *max_step, *tasks;
    if (!PyArg_ParseTuple(objective, "OOOdiddd", &w2, &max_step, &tasks, &self->pull_back,
                          &self->max_backtracks, &self->exact_tol, &self->cable_tol,
                          &self->reading_slack))
        return -1;
    if (read_floats(w2, self->w2, NQ * NQ, "w2")) return -1;
    if (max_step == Py_None) {
        self->max_step = -1.0;
    } else {
        self->max_step = PyFloat_AsDouble(max_step);
        if (PyErr_Occurred()) return -1;
    }
    PyObject *ts = PySequence_Tuple(tasks);
    if (ts == NULL) return -1;
    self->ntasks = (int)PySequence_Fast_GET_SIZE(ts);
    if (self->ntasks > MAX_TASKS) { Py_DECREF(ts); PyErr_SetString(PyExc_ValueError, "too many tasks"); return -1; }
    for (int i = 0; i < self->ntasks; i++) {
        PyObject *spec = PySequence_Fast_GET_ITEM(ts, i), *a, *b;
        int kind;
        double gain;
        if (!PyArg_ParseTuple(spec, "iOOd", &kind, &a, &b, &gain)) {
            Py_DECREF(ts);
            return -1;
        }
        self->task_kind[i] = kind;
        if (kind == 0) {   /* (0, point, None, gain) */
            self->task_gain[i] = gain;
            if (read_floats(a, self->task_point[i], 3, "task point")) { Py_DECREF(ts); return -1; }
        } else if (kind == 1) {   /* (1, task, (diag, weights), 0) */
            PyObject *dw0, *dw1;
            if (!PyArg_ParseTuple(b, "OO", &dw0, &dw1) ||
                read_floats(dw0, self->task_diag[i], NQ, "posture diagonal") ||
                read_floats(dw1, self->task_weights[i], NQ, "posture weights")) {
                Py_DECREF(ts);
                return -1;
            }
            Py_INCREF(a);
            self->task_obj[i] = a;
        } else {
            Py_DECREF(ts);
            PyErr_SetString(PyExc_ValueError, "unknown task kind");
            return -1;
        }
    }
    Py_DECREF(ts);
    self->direct = direct && g_quadprog != NULL;

    npy_intp d77[2] = {NQ, NQ}, d7 = NQ, dG[2] = {K, NQ}, dm = NQ + K;
    self->aP = new_buffer(2, d77, NPY_DOUBLE);
    self->ac = new_buffer(1, &d7, NPY_DOUBLE);
    self->aG = new_buffer(2, dG, NPY_DOUBLE);
    self->abu = new_buffer(1, &dm, NPY_DOUBLE);
    self->abl = new_buffer(1, &dm, NPY_DOUBLE);
    self->asense = new_buffer(1, &dm, NPY_INT);
    if (!self->aP || !self->ac || !self->aG || !self->abu || !self->abl || !self->asense) return -1;
    self->P = PyArray_DATA((PyArrayObject *)self->aP);
    self->c = PyArray_DATA((PyArrayObject *)self->ac);
    self->G = PyArray_DATA((PyArrayObject *)self->aG);
    self->bu = PyArray_DATA((PyArrayObject *)self->abu);
    self->bl = PyArray_DATA((PyArrayObject *)self->abl);
    self->sense = PyArray_DATA((PyArrayObject *)self->asense);
    self->solve_args = PyTuple_Pack(6, self->aP, self->ac, self->aG, self->abu, self->abl,
                                    self->asense);
    if (self->solve_args == NULL) return -1;
    /* h_raw, h, h_hold (K each), lam (7 + K), margins before and after (nf each) */
    self->h_raw = PyMem_Calloc(3 * (size_t)K + NQ + K + 2 * (size_t)nf + 1, sizeof(double));
    if (self->h_raw == NULL) { PyErr_NoMemory(); return -1; }
    self->h = self->h_raw + K;
    self->h_hold = self->h + K;
    self->lam = self->h_hold + K;
    self->margins0 = self->lam + NQ + K;
    self->margins1 = self->margins0 + nf;
    return 0;
}

/* The solve of one QP (P, c, G, h-in-bu, lb/ub-in-bu/bl): 1 and x filled when DAQP found a
   solution (exitflag 1 or 2, x finite), 0 when not, -1 on a Python error. */
static int kernel_solve(KernelObject *self, const double *h, double *x, double *solve_time) {
    int K = self->K;
    for (int i = 0; i < NQ; i++) {
        self->bu[i] = isfinite(self->ub[i]) ? self->ub[i] : DAQP_INF;
        self->bl[i] = isfinite(self->lb[i]) ? self->lb[i] : -DAQP_INF;
    }
    for (int i = 0; i < K; i++) {
        self->bu[NQ + i] = h[i];
        self->bl[NQ + i] = -DAQP_INF;
    }
    int flag;
    double t0 = now();
    if (self->direct && g_quadprog != NULL) {   /* unbound since: through Python below */
        DaqpProblem qp;
        DaqpResult res;
        memset(&qp, 0, sizeof qp);
        memset(&res, 0, sizeof res);
        qp.n = NQ;
        qp.m = NQ + K;
        qp.ms = NQ;
        qp.H = self->P;
        qp.f = self->c;
        qp.A = K ? self->G : NULL;
        qp.bupper = self->bu;
        qp.blower = self->bl;
        qp.sense = self->sense;
        memset(self->sense, 0, sizeof(int) * (NQ + K));
        res.x = x;
        res.lam = self->lam;
        g_quadprog(&res, &qp, &g_settings);
        flag = res.exitflag;
        *solve_time += now() - t0;
    } else {
        memset(self->sense, 0, sizeof(int) * (NQ + K));
        PyObject *out = PyObject_Call(g_daqp_solve, self->solve_args, g_daqp_kwargs);
        *solve_time += now() - t0;
        if (out == NULL) {   /* the Python path says why (as a SolverError) */
            PyErr_Clear();
            return 0;
        }
        PyObject *xo = PyTuple_Check(out) && PyTuple_GET_SIZE(out) >= 3 ? PyTuple_GET_ITEM(out, 0) : NULL;
        flag = xo ? (int)PyLong_AsLong(PyTuple_GET_ITEM(out, 2)) : 0;
        if (PyErr_Occurred()) { PyErr_Clear(); Py_DECREF(out); return 0; }
        if (flag == 1 || flag == 2) {
            PyArrayObject *xa = (PyArrayObject *)PyArray_FROMANY(xo, NPY_DOUBLE, 1, 1, NPY_ARRAY_CARRAY_RO);
            if (xa == NULL || PyArray_DIM(xa, 0) != NQ) {
                Py_XDECREF(xa);
                PyErr_Clear();
                Py_DECREF(out);
                return 0;
            }
            memcpy(x, PyArray_DATA(xa), sizeof(double) * NQ);
            Py_DECREF(xa);
        }
        Py_DECREF(out);
    }
    if (flag != 1 && flag != 2) return 0;
    for (int i = 0; i < NQ; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

/* The fixtures' rows at `k` into G, h_raw, and their boxes intersected into lb, ub;
   0, or 1 when the step is not covered (position boxes that do not intersect, NaN). */
static int kernel_rows(KernelObject *self, const Kin *k) {
    const Formulas *F = &self->F;
    double rates[NJ][3];
    axis_rates(k, rates);
    double speed_lb[NQ], speed_ub[NQ], pos_lb[NQ], pos_ub[NQ];
    for (int i = 0; i < NQ; i++) {
        speed_lb[i] = pos_lb[i] = -INFINITY;
        speed_ub[i] = pos_ub[i] = INFINITY;
    }
    double *G = self->G, *h = self->h_raw;
    int row = 0;
    for (int f = 0; f < self->nf; f++) {
        const FixtureSpec *fs = &self->fx[f];
        const double *p = fs->par;
        switch (fs->kind) {
        case FX_RCM: {
            double closest[3], jac[3 * NQ];
            closest_point(k, rates, p, closest, jac);
            double u[3] = {closest[0] - p[0], closest[1] - p[1], closest[2] - p[2]};
            /* VirtualRCM._face_normals */
            double ax = k->R[2], ay = k->R[5], az = k->R[8], rx, ry, rz;
            if (fabs(ax) < 0.9) {
                rx = 1.0 - ax * ax; ry = -ax * ay; rz = -ax * az;
            } else {
                rx = -ay * ax; ry = 1.0 - ay * ay; rz = -ay * az;
            }
            double n = 1.0 / sqrt(rx * rx + ry * ry + rz * rz);
            rx = rx * n; ry = ry * n; rz = rz * n;
            double b0[3] = {rx, ry, rz};
            double b1[3] = {ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx};
            double apothem = p[4];
            int m = (int)p[5];
            const double *cs = p + 6;
            const int *csb = fs->codes, *nj = csb + 3 * m, *nu = nj + NQ * m;
            for (int i = 0; i < m; i++, row++) {
                double c0 = cs[2 * i], c1 = cs[2 * i + 1];
                double nv[3];
                for (int j = 0; j < 3; j++) nv[j] = comb2(c0, b0[j], c1, b1[j], csb[3 * i + j]);
                double *g = G + row * NQ;
                for (int j = 0; j < NQ; j++)
                    g[j] = comb3(nv[0], jac[j], nv[1], jac[NQ + j], nv[2], jac[2 * NQ + j],
                                 nj[NQ * i + j]);
                h[row] = apothem - comb3(nv[0], u[0], nv[1], u[1], nv[2], u[2], nu[i]);
            }
            break;
        }
        case FX_INSERTION: {
            double ax = k->R[2], ay = k->R[5], az = k->R[8];
            double wx = k->p[0] - p[0], wy = k->p[1] - p[1], wz = k->p[2] - p[2];
            double *g0 = G + row * NQ, *g1 = g0 + NQ;
            for (int i = 0; i < NJ; i++) {
                const double *c = k->cols[i];
                g0[i] = ax * c[0] + ay * c[1] + az * c[2] + wx * rates[i][0] + wy * rates[i][1] +
                        wz * rates[i][2];
                g1[i] = -g0[i];
            }
            g0[6] = 0.0;
            g1[6] = -0.0;
            double v[3] = {k->base[0] - p[0], k->base[1] - p[1], k->base[2] - p[2]};
            double axis[3] = {ax, ay, az};
            double depth = DOT3(F, axis, v);
            double m = p[5];
            h[row] = p[4] - m - depth;
            h[row + 1] = depth - p[3] - m;
            row += 2;
            break;
        }
        case FX_CONE: {
            double *g = G + row * NQ;
            for (int i = 0; i < NJ; i++)
                g[i] = -comb3(p[0], rates[i][0], p[1], rates[i][1], p[2], rates[i][2], F->vj[i]);
            g[6] = -comb3(p[0], 0.0, p[1], 0.0, p[2], 0.0, F->vj[6]);
            double axis[3] = {k->R[2], k->R[5], k->R[8]};
            h[row] = DOT3(F, p, axis) - p[3];
            row += 1;
            break;
        }
        case FX_PLANE_TIP:
        case FX_PLANE_BASE: {
            double jac[3 * NQ];
            const double *pt;
            if (fs->kind == FX_PLANE_TIP) {
                memcpy(jac, k->J, sizeof jac);
                pt = k->tip;
            } else {   /* RobotState.point_jacobian(snake_base - axis_point) */
                pt = k->base;
                double ox = k->base[0] - k->p[0], oy = k->base[1] - k->p[1], oz = k->base[2] - k->p[2];
                const double S[3][3] = {{0.0, -oz, oy}, {oz, 0.0, -ox}, {-oy, ox, 0.0}};
                for (int i = 0; i < NJ; i++) {
                    const double *c = k->cols[i];
                    /* jac[:3] - skew(o) @ jac[3:] */
                    for (int r = 0; r < 3; r++)
                        jac[r * NQ + i] = c[r] - comb3(S[r][0], c[3], S[r][1], c[4], S[r][2], c[5],
                                                       F->skew[r * NJ + i]);
                }
                jac[6] = jac[NQ + 6] = jac[2 * NQ + 6] = 0.0;
            }
            double *g = G + row * NQ;
            for (int j = 0; j < NQ; j++)
                g[j] = -comb3(p[0], jac[j], p[1], jac[NQ + j], p[2], jac[2 * NQ + j], F->vj[j]);
            double v[3] = {pt[0] - p[3], pt[1] - p[4], pt[2] - p[5]};
            h[row] = DOT3(F, p, v) - p[6];
            row += 1;
            break;
        }
        case FX_CABLE: {   /* box_lo - q, box_hi - q on the cable only */
            double lo = p[0] - k->q[6], hi = p[1] - k->q[6];
            /* np.maximum / np.minimum: NaN propagates */
            if (isnan(lo) || isnan(hi)) return 1;
            if (lo > pos_lb[6]) pos_lb[6] = lo;
            if (hi < pos_ub[6]) pos_ub[6] = hi;
            break;
        }
        case FX_JOINT_POSITION: {
            for (int i = 0; i < NQ; i++) {
                double lo = p[i] - k->q[i], hi = p[NQ + i] - k->q[i];
                if (isnan(lo) || isnan(hi)) return 1;
                if (lo > pos_lb[i]) pos_lb[i] = lo;
                if (hi < pos_ub[i]) pos_ub[i] = hi;
            }
            break;
        }
        case FX_JOINT_VELOCITY: {
            for (int i = 0; i < NQ; i++) {
                double lo = p[i], hi = p[NQ + i];
                if (isnan(lo) || isnan(hi)) return 1;
                if (lo > speed_lb[i]) speed_lb[i] = lo;
                if (hi < speed_ub[i]) speed_ub[i] = hi;
            }
            break;
        }
        default:
            return 1;
        }
    }
    for (int i = 0; i < NQ; i++) {
        if (pos_lb[i] > pos_ub[i]) return 1;   /* disjoint position boxes: Python names them */
        double lo = pos_lb[i] < 0.0 ? pos_lb[i] : 0.0;   /* np.minimum(pos_lb, 0) */
        double hi = pos_ub[i] > 0.0 ? pos_ub[i] : 0.0;
        self->lb[i] = speed_lb[i] > lo ? speed_lb[i] : lo;
        self->ub[i] = speed_ub[i] < hi ? speed_ub[i] : hi;
        if (self->lb[i] > self->ub[i]) return 1;
    }
    return 0;
}

static void kernel_margins(KernelObject *self, const Kin *k, double *out) {
    for (int f = 0; f < self->nf; f++) out[f] = fixture_margin(&self->fx[f], k, &self->F);
}

/* The objective of track mode: P = R'R + W^2 (+ tasks), c = -R'dx (- tasks). */
static void kernel_objective(KernelObject *self, const Kin *k, const double *dx) {
    double *P = self->P, *c = self->c;
    const double *R = k->J;
    const Formulas *F = &self->F;
    for (int i = 0; i < NQ; i++) {
        for (int j = 0; j < NQ; j++)
            P[i * NQ + j] = comb3(R[i], R[j], R[NQ + i], R[NQ + j], R[2 * NQ + i], R[2 * NQ + j],
                                  F->rtr[i * NQ + j]) + self->w2[i * NQ + j];
        c[i] = -comb3(R[i], dx[0], R[NQ + i], dx[1], R[2 * NQ + i], dx[2], F->rtx[i]);
    }
    if (self->ntasks) {
        double rates[NJ][3];
        axis_rates(k, rates);
        for (int t = 0; t < self->ntasks; t++) {
            if (self->task_kind[t] == 1) {
                /* PostureTask: R = diag(d), s = w * (target - q); R'R and R's have one product
                   per entry (numpy's sums add exact zeros), none without a target */
                const double *d = self->task_diag[t], *w = self->task_weights[t];
                const double *tq = self->task_target[t];
                int has = self->task_has_target[t];
                for (int i = 0; i < NQ; i++) {
                    for (int j = 0; j < NQ; j++) P[i * NQ + j] += (has && i == j) ? d[i] * d[i] : 0.0;
                    c[i] -= has ? d[i] * (w[i] * (tq[i] - k->q[i])) : 0.0;
                }
                continue;
            }
            double closest[3], jac[3 * NQ], Rt[3 * NQ], st[3];
            double g = self->task_gain[t];
            const double *pt = self->task_point[t];
            closest_point(k, rates, pt, closest, jac);
            for (int i = 0; i < 3 * NQ; i++) Rt[i] = g * jac[i];
            for (int i = 0; i < 3; i++) st[i] = -g * (closest[i] - pt[i]);
            for (int i = 0; i < NQ; i++) {
                for (int j = 0; j < NQ; j++)
                    P[i * NQ + j] += comb3(Rt[i], Rt[j], Rt[NQ + i], Rt[NQ + j], Rt[2 * NQ + i],
                                           Rt[2 * NQ + j], F->rtr[i * NQ + j]);
                c[i] -= comb3(Rt[i], st[0], Rt[NQ + i], st[1], Rt[2 * NQ + i], st[2], F->rtx[i]);
            }
        }
    }
}

/* A float64 vector of `n` values from `obj` (a C-contiguous float64 ndarray of shape (n,)),
   all finite; 0 on success, 1 when not covered. */
/* float64 data the kernel may read as C doubles: the type number alone does not say
   that ('>f8' has NPY_DOUBLE too), so byte order, alignment and layout are checked. */
static inline int plain_doubles(PyArrayObject *a) {
    return PyArray_TYPE(a) == NPY_DOUBLE && PyArray_ISNOTSWAPPED(a) && PyArray_ISCARRAY_RO(a);
}

static int read_vector(PyObject *obj, double *out, int n) {
    if (!PyArray_CheckExact(obj)) return 1;
    PyArrayObject *a = (PyArrayObject *)obj;
    if (PyArray_NDIM(a) != 1 || PyArray_DIM(a, 0) != n || !plain_doubles(a)) return 1;
    memcpy(out, PyArray_DATA(a), sizeof(double) * (size_t)n);
    for (int i = 0; i < n; i++)
        if (!isfinite(out[i])) return 1;
    return 0;
}

static int read_matrix(PyObject *obj, double *out, int rows, int cols) {
    if (!PyArray_CheckExact(obj)) return 1;
    PyArrayObject *a = (PyArrayObject *)obj;
    if (PyArray_NDIM(a) != 2 || PyArray_DIM(a, 0) != rows || PyArray_DIM(a, 1) != cols ||
        !plain_doubles(a))
        return 1;
    memcpy(out, PyArray_DATA(a), sizeof(double) * (size_t)rows * (size_t)cols);
    return 0;
}

/* The quantities of a RobotState made by the Python path, read as it holds them. */
static int read_robot_state(PyObject *st, Kin *k) {
    int bad = 1;
    PyObject *q = PyObject_GetAttr(st, s_q), *tip = PyObject_GetAttr(st, s_tip),
             *ap = PyObject_GetAttr(st, s_axis_point), *base = PyObject_GetAttr(st, s_snake_base),
             *J = PyObject_GetAttr(st, s_tip_jacobian), *rot = PyObject_GetAttr(st, s_rot),
             *cols = PyObject_GetAttr(st, s_cols);
    if (!q || !tip || !ap || !base || !J || !rot || !cols) goto done;
    if (read_vector(q, k->q, NQ) || read_vector(tip, k->tip, 3) || read_vector(ap, k->p, 3) ||
        read_vector(base, k->base, 3) || read_matrix(J, k->J, 3, NQ))
        goto done;
    if (!PyList_Check(rot) || PyList_GET_SIZE(rot) != 9 || !PyList_Check(cols) ||
        PyList_GET_SIZE(cols) != NJ)
        goto done;
    /* Floats only, read without calling back into Python: a __float__ could change the
       list under the loop. Anything else is the Python path's to judge. */
    for (int i = 0; i < 9; i++) {
        PyObject *v = PyList_GET_ITEM(rot, i);
        if (!PyFloat_Check(v)) goto done;
        k->R[i] = PyFloat_AS_DOUBLE(v);
    }
    for (int i = 0; i < NJ; i++) {
        PyObject *c = PyList_GET_ITEM(cols, i);
        if (!PyTuple_Check(c) || PyTuple_GET_SIZE(c) != 6) goto done;
        for (int j = 0; j < 6; j++) {
            PyObject *v = PyTuple_GET_ITEM(c, j);
            if (!PyFloat_Check(v)) goto done;
            k->cols[i][j] = PyFloat_AS_DOUBLE(v);
        }
    }
    bad = 0;
done:
    PyErr_Clear();
    Py_XDECREF(q); Py_XDECREF(tip); Py_XDECREF(ap); Py_XDECREF(base); Py_XDECREF(J);
    Py_XDECREF(rot); Py_XDECREF(cols);
    return bad;
}

/* Margins a Python RobotState caches for `fixtures` (state.cached_margins(fixtures)):
   1 and filled, 0 when none, -1 when not covered. */
static int read_cached_margins(PyObject *st, PyObject *fixtures, double *out, int nf) {
    PyObject *m = PyObject_CallMethodOneArg(st, s_cached_margins, fixtures);
    if (m == NULL) { PyErr_Clear(); return -1; }
    if (m == Py_None) { Py_DECREF(m); return 0; }
    int ok = PyTuple_Check(m) && PyTuple_GET_SIZE(m) == nf;
    for (int i = 0; ok && i < nf; i++) {
        out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(m, i));
        if (PyErr_Occurred()) { PyErr_Clear(); ok = 0; }
    }
    Py_DECREF(m);
    return ok ? 1 : -1;
}

static PyObject *vector_array(const double *v, int n) {
    npy_intp d = n;
    PyObject *a = PyArray_SimpleNew(1, &d, NPY_DOUBLE);
    if (a != NULL) memcpy(PyArray_DATA((PyArrayObject *)a), v, sizeof(double) * n);
    return a;
}

/* Kernel.step(controller, q, target, tip) -> StepResult, or None: not covered. */
static PyObject *kernel_step(KernelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "step(controller, q, target, tip)");
        return NULL;
    }
    double t0 = now();
    PyObject *controller = args[0], *qo = args[1], *target_o = args[2], *tip_o = args[3];
    const int nf = self->nf;
    double *m0 = self->margins0, *m1 = self->margins1;
    Kin cur;
    const Kin *kc;
    KinObject *kin_in = NULL;   /* borrowed, used only before any call into Python */
    int have_m0 = 0;
    PyObject *state_in = NULL;  /* the state of `problem` (lazy), new reference */

    if (self->h_raw == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "the kernel was not initialised");
        return NULL;
    }
    if (Py_IS_TYPE(qo, g_state_type)) {
        kin_in = state_kin(qo);
        if (kin_in == NULL) Py_RETURN_NONE;   /* the Python path says what is wrong */
        /* A copy: the state's slot could be reassigned by Python code the step calls. */
        cur = kin_in->k;
        kc = &cur;
        if (kin_in->margins != NULL && kin_in->fixtures == self->fixtures && kin_in->nf == nf) {
            memcpy(m0, kin_in->margins, sizeof(double) * nf);
            have_m0 = 1;
        }
        Py_INCREF(qo);
        state_in = qo;
    } else if (g_robot_state_type != NULL && PyObject_TypeCheck(qo, g_robot_state_type)) {
        if (read_robot_state(qo, &cur)) Py_RETURN_NONE;
        int got = read_cached_margins(qo, self->fixtures, m0, nf);
        if (got < 0) Py_RETURN_NONE;
        have_m0 = got;
        kc = &cur;   /* state_in: a KernelState of these values, made below (the caller's
                        arrays may change later) */
    } else {
        double q[NQ];
        if (read_vector(qo, q, NQ)) Py_RETURN_NONE;
        /* CoupledRobot.state(q, measured=True): the cable within the reading slack */
        double lo = self->robot.cable_lo, hi = self->robot.cable_hi, s = self->reading_slack;
        if (!(lo - s <= q[6] && q[6] <= hi + s)) Py_RETURN_NONE;
        kin_compute(&self->robot, q, &cur);
        kc = &cur;
    }
    double target[3], tip[3];
    if (read_vector(target_o, target, 3)) goto fallback;
    if (tip_o == Py_None) {
        memcpy(tip, kc->tip, sizeof tip);
    } else if (read_vector(tip_o, tip, 3)) {
        goto fallback;
    }
    if (!have_m0) kernel_margins(self, kc, m0);
    for (int f = 0; f < nf; f++)
        if (!(m0[f] >= -self->exact_tol)) goto fallback;   /* violated (or NaN): recovery */

    /* TipPositionTask.error */
    double dx[3] = {target[0] - tip[0], target[1] - tip[1], target[2] - tip[2]};
    if (self->max_step >= 0.0) {
        double norm = sqrt(DOT3(&self->F, dx, dx));
        if (norm > self->max_step) {
            double scale = self->max_step / norm;
            dx[0] = dx[0] * scale; dx[1] = dx[1] * scale; dx[2] = dx[2] * scale;
        }
    }
    double ex = target[0] - tip[0], ey = target[1] - tip[1], ez = target[2] - tip[2];
    double err = sqrt(ex * ex + ey * ey + ez * ez);

    if (kernel_rows(self, kc)) goto fallback;
    const int K = self->K;
    int outside = 0;
    for (int i = 0; i < K * NQ; i++)
        if (!isfinite(self->G[i])) goto fallback;
    for (int i = 0; i < K; i++) {
        double v = self->h_raw[i];
        if (isnan(v)) goto fallback;
        if (v < 0.0) {
            outside = 1;
            self->h[i] = self->pull_back * v;
            self->h_hold[i] = 0.0;
        } else {
            self->h[i] = self->h_hold[i] = v;
        }
    }
    for (int t = 0; t < self->ntasks; t++) {
        if (self->task_kind[t] != 1) continue;
        PyObject *target_q = PyObject_GetAttr(self->task_obj[t], s_target_attr);
        if (target_q == NULL) { PyErr_Clear(); goto fallback; }
        self->task_has_target[t] = target_q != Py_None;
        int bad = target_q != Py_None && read_vector(target_q, self->task_target[t], NQ);
        Py_DECREF(target_q);
        if (bad) goto fallback;
    }
    kernel_objective(self, kc, dx);
    double t1 = now();

    double x[NQ], solve_time = 0.0;
    int found = kernel_solve(self, self->h, x, &solve_time);
    if (found < 0) goto error;
    if (!found && outside) {
        int lower = 0;
        for (int i = 0; i < K; i++)
            if (self->h[i] < self->h_hold[i]) lower = 1;
        if (lower) {
            found = kernel_solve(self, self->h_hold, x, &solve_time);
            if (found < 0) goto error;
        }
    }
    if (!found) goto fallback;   /* solver_failed: the Python path reports it */
    double dq[NQ];
    for (int i = 0; i < NQ; i++) {
        double v = x[i] > self->lb[i] ? x[i] : self->lb[i];   /* np.maximum */
        dq[i] = v < self->ub[i] ? v : self->ub[i];            /* np.minimum */
    }

    /* The exact check (Controller._exact_failures), halving the step on failure. */
    const double lo = self->robot.cable_lo, hi = self->robot.cable_hi;
    const double slack = (lo <= kc->q[6] && kc->q[6] <= hi) ? self->cable_tol : self->reading_slack;
    int backtracks = 0;
    Kin next;
    double q_new[NQ];
    for (;;) {
        for (int i = 0; i < NQ; i++) q_new[i] = kc->q[i] + dq[i];
        int ok = lo - slack <= q_new[6] && q_new[6] <= hi + slack;
        if (ok) {
            kin_compute(&self->robot, q_new, &next);
            kernel_margins(self, &next, m1);
            for (int f = 0; f < nf; f++) {
                double limit = pymin(-self->exact_tol, m0[f]);
                if (!(m1[f] >= limit)) { ok = 0; break; }
            }
        }
        if (ok) break;
        if (backtracks == self->max_backtracks) goto fallback;   /* the Python path holds */
        for (int i = 0; i < NQ; i++) dq[i] = 0.5 * dq[i];
        backtracks++;
    }

    /* The result: a compiled StepResult with the new state and a lazy problem. */
    {
        KinObject *kin = kin_new(&next, nf, m1, self->fixtures);
        if (kin == NULL) goto error;
        PyObject *state = make_state(kin);
        Py_DECREF(kin);
        if (state == NULL) goto error;
        if (state_in == NULL) {
            KinObject *ki = kin_new(kc, nf, m0, self->fixtures);
            if (ki == NULL) { Py_DECREF(state); goto error; }
            state_in = make_state(ki);
            Py_DECREF(ki);
            if (state_in == NULL) { Py_DECREF(state); goto error; }
        }
        PyObject *dq_a = vector_array(dq, NQ), *q_a = vector_array(q_new, NQ);
        /* copies: the problem is built later, and the caller may change its arrays */
        PyObject *target_c = vector_array(target, 3);
        PyObject *tip_c = tip_o == Py_None ? Py_NewRef(Py_None) : vector_array(tip, 3);
        PyObject *lazy = target_c && tip_c ? PyTuple_Pack(4, controller, state_in, target_c, tip_c)
                                           : NULL;
        Py_XDECREF(target_c);
        Py_XDECREF(tip_c);
        PyObject *err_o = PyFloat_FromDouble(err), *bt = PyLong_FromLong(backtracks);
        PyObject *message = backtracks == 0 ? g_empty_str
            : (backtracks < PyTuple_GET_SIZE(g_halved_messages) ? PyTuple_GET_ITEM(g_halved_messages, backtracks) : NULL);
        PyObject *dict = PyDict_New();
        PyObject *result = NULL;
        double t2 = now();
        PyObject *tb = PyFloat_FromDouble(t1 - t0), *ts = PyFloat_FromDouble(solve_time),
                 *tt = PyFloat_FromDouble(t2 - t0);
        int made = dq_a && q_a && lazy && err_o && bt && dict && tb && ts && tt;
        if (made && message == NULL) {
            message = PyUnicode_FromFormat("step halved %d time(s) by the exact check", backtracks);
            made = message != NULL;
        } else if (message != NULL) {
            Py_INCREF(message);
        }
        if (made) {
            made = !PyDict_SetItem(dict, s_dq, dq_a) && !PyDict_SetItem(dict, s_q, q_a) &&
                   !PyDict_SetItem(dict, s_status, backtracks ? g_status_scaled : g_status_ok) &&
                   !PyDict_SetItem(dict, s_state, state) &&
                   !PyDict_SetItem(dict, s_tip_error, err_o) &&
                   !PyDict_SetItem(dict, s_violated, g_empty_tuple) &&
                   !PyDict_SetItem(dict, s_conflicting, g_empty_tuple) &&
                   !PyDict_SetItem(dict, s_backtracks, bt) &&
                   !PyDict_SetItem(dict, s_message, message) &&
                   !PyDict_SetItem(dict, s_build_time, tb) &&
                   !PyDict_SetItem(dict, s_solve_time, ts) &&
                   !PyDict_SetItem(dict, s_step_time, tt) &&
                   !PyDict_SetItem(dict, s_lazy, lazy);
        }
        if (made) {
            result = g_result_type->tp_alloc(g_result_type, 0);
            if (result != NULL && PyObject_GenericSetDict(result, dict, NULL) < 0) Py_CLEAR(result);
        }
        Py_XDECREF(dq_a); Py_XDECREF(q_a); Py_XDECREF(lazy); Py_XDECREF(err_o); Py_XDECREF(bt);
        Py_XDECREF(message); Py_XDECREF(dict); Py_XDECREF(tb); Py_XDECREF(ts); Py_XDECREF(tt);
        Py_DECREF(state);
        Py_DECREF(state_in);
        return result;
    }

fallback:
    Py_XDECREF(state_in);
    Py_RETURN_NONE;
error:
    Py_XDECREF(state_in);
    return NULL;
}

/* The step uses the kernel's buffers across calls into Python (daqp.solve releases the GIL,
   a posture target is read), so a second thread stepping the same controller meanwhile
   would overwrite them: it runs the Python path instead, which shares nothing. The flag is
   tested and set while this thread holds the GIL. */
static PyObject *Kernel_step(KernelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (self->busy) Py_RETURN_NONE;
    self->busy = 1;
    PyObject *result = kernel_step(self, args, nargs);
    self->busy = 0;
    return result;
}

/* Kernel.state(q) -> KernelState of q (no checks: q must be valid for the model). */
static int kernel_ready(KernelObject *self) {
    if (self->h_raw == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "the kernel was not initialised");
        return 0;
    }
    return 1;
}

static PyObject *Kernel_state(KernelObject *self, PyObject *qo) {
    double q[NQ];
    if (!kernel_ready(self)) return NULL;
    if (read_vector(qo, q, NQ)) {
        PyErr_SetString(PyExc_ValueError, "q must be a finite float64 array of shape (7,)");
        return NULL;
    }
    Kin k;
    kin_compute(&self->robot, q, &k);
    KinObject *kin = kin_new(&k, 0, NULL, NULL);
    if (kin == NULL) return NULL;
    PyObject *st = make_state(kin);
    Py_DECREF(kin);
    return st;
}

/* Kernel.problem_arrays() -> (P, c, G, h, h_hold, lb, ub) of the last step (for tests). */
static PyObject *Kernel_last_problem(KernelObject *self, PyObject *unused) {
    (void)unused;
    if (!kernel_ready(self)) return NULL;
    npy_intp d77[2] = {NQ, NQ}, dG[2] = {self->K, NQ}, dk = self->K;
    PyObject *P = frozen_array(2, d77, self->P), *c = vector_array(self->c, NQ),
             *G = frozen_array(2, dG, self->G), *h = frozen_array(1, &dk, self->h),
             *hh = frozen_array(1, &dk, self->h_hold), *lb = vector_array(self->lb, NQ),
             *ub = vector_array(self->ub, NQ);
    PyObject *out = NULL;
    if (P && c && G && h && hh && lb && ub) out = PyTuple_Pack(7, P, c, G, h, hh, lb, ub);
    Py_XDECREF(P); Py_XDECREF(c); Py_XDECREF(G); Py_XDECREF(h); Py_XDECREF(hh);
    Py_XDECREF(lb); Py_XDECREF(ub);
    return out;
}

static PyObject *Kernel_get_direct(KernelObject *self, void *closure) {
    (void)closure;
    return PyBool_FromLong(self->direct && g_quadprog != NULL);
}

static PyObject *Kernel_get_rows(KernelObject *self, void *closure) {
    (void)closure;
    if (!kernel_ready(self)) return NULL;
    return PyLong_FromLong(self->K);
}

static PyMethodDef Kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Kernel_step, METH_FASTCALL,
     "step(controller, q, target, tip) -> StepResult, or None when the step is not covered"},
    {"state", (PyCFunction)Kernel_state, METH_O, "state(q) -> KernelState"},
    {"last_problem", (PyCFunction)Kernel_last_problem, METH_NOARGS,
     "(P, c, G, h, h_hold, lb, ub) of the last step"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Kernel_getset[] = {
    {"direct", (getter)Kernel_get_direct, NULL, "True when DAQP is called through its C API", NULL},
    {"rows", (getter)Kernel_get_rows, NULL, "number of constraint rows", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject Kernel_Type = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rcmsnake.control._compiled.Kernel",
    .tp_basicsize = sizeof(KernelObject),
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The compiled control step of one controller's packed set-up.",
    .tp_methods = Kernel_methods,
    .tp_getset = Kernel_getset,
    .tp_init = (initproc)Kernel_init,
    .tp_new = PyType_GenericNew,
};

/* ----------------------------------------------------------------- plain kinematics */

typedef struct {
    PyObject_HEAD
    Robot robot;
    int ready;
} KinematicsObject;

static int Kinematics_init(KinematicsObject *self, PyObject *args, PyObject *kwds) {
    PyObject *robot;
    (void)kwds;
    if (g_state_type == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "call setup() before making kinematics");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "O", &robot)) return -1;
    self->ready = 0;
    if (parse_robot(robot, &self->robot, 1)) return -1;
    self->ready = 1;
    return 0;
}

/* Kinematics.state(q, slack) -> KernelState of q, or None when q is not a finite float64
   (7,) array with the cable inside the calibrated range widened by `slack` (the caller
   then asks CoupledRobot.state, which says what is wrong). */
static PyObject *Kinematics_state(KinematicsObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2 && nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "state(q, slack[, tx, tz, dx, dz])");
        return NULL;
    }
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "the kinematics were not initialised");
        return NULL;
    }
    double q[NQ], slack = PyFloat_AsDouble(args[1]);
    if (slack == -1.0 && PyErr_Occurred()) return NULL;
    if (read_vector(args[0], q, NQ)) Py_RETURN_NONE;
    const Robot *rb = &self->robot;
    if (!(rb->cable_lo - slack <= q[6] && q[6] <= rb->cable_hi + slack)) Py_RETURN_NONE;
    Kin k;
    if (nargs == 6) {
        double v[4];
        for (int i = 0; i < 4; i++) {
            v[i] = PyFloat_AsDouble(args[2 + i]);
            if (v[i] == -1.0 && PyErr_Occurred()) return NULL;
        }
        kin_compute_local(rb, q, v[0], v[1], v[2], v[3], &k);
    } else if (rb->sdm_kind == SDM_EXTERNAL) {
        PyErr_SetString(PyExc_TypeError, "an external SDM needs its tip and derivative");
        return NULL;
    } else {
        kin_compute(rb, q, &k);
    }
    KinObject *kin = kin_new(&k, 0, NULL, NULL);
    if (kin == NULL) return NULL;
    PyObject *st = make_state(kin);
    Py_DECREF(kin);
    return st;
}

static PyMethodDef Kinematics_methods[] = {
    {"state", (PyCFunction)(void (*)(void))Kinematics_state, METH_FASTCALL,
     "state(q, slack[, tx, tz, dx, dz]) -> KernelState, or None for a q the model refuses"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject Kinematics_Type = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rcmsnake.control._compiled.Kinematics",
    .tp_basicsize = sizeof(KinematicsObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The coupled robot's kinematics (RobotState's quantities), compiled.",
    .tp_methods = Kinematics_methods,
    .tp_init = (initproc)Kinematics_init,
    .tp_new = PyType_GenericNew,
};

/* geometry(state, target, point, hole_axis_or_None, dot_code) -> (distance of the tip from
   target, distance of the shaft axis from point, insertion depth past point, angle of the
   shaft to hole_axis or NaN), as np.linalg.norm, rcm_distance, insertion_depth and
   ShaftConeFixture.angle compute them. */
static PyObject *mod_geometry(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs != 5 || !Py_IS_TYPE(args[0], g_state_type) || state_kin(args[0]) == NULL) {
        PyErr_SetString(PyExc_TypeError, "geometry(KernelState, target, point, axis, dot_code)");
        return NULL;
    }
    /* the code first: its __index__ could run Python code that replaces the state's Kin */
    long code = PyLong_AsLong(args[4]);
    if (code == -1 && PyErr_Occurred()) return NULL;
    if (code < 0 || code >= 36) {
        PyErr_SetString(PyExc_ValueError, "dot_code out of range");
        return NULL;
    }
    double target[3], pt[3], hole[3];
    int has_axis = args[3] != Py_None;
    if (read_vector(args[1], target, 3) || read_vector(args[2], pt, 3) ||
        (has_axis && read_vector(args[3], hole, 3))) {
        PyErr_SetString(PyExc_ValueError,
                        "target, point and axis must be finite native float64 (3,) arrays");
        return NULL;
    }
    const Kin *k = &state_kin(args[0])->k;   /* no call into Python from here on */
    Formulas F;
    F.dot = (int)code;
    double e[3] = {k->tip[0] - target[0], k->tip[1] - target[1], k->tip[2] - target[2]};
    double err = sqrt(DOT3(&F, e, e));
    double ax = k->R[2], ay = k->R[5], az = k->R[8];
    double wx = k->p[0] - pt[0], wy = k->p[1] - pt[1], wz = k->p[2] - pt[2];
    double t = ax * wx + ay * wy + az * wz;
    double ux = wx - t * ax, uy = wy - t * ay, uz = wz - t * az;
    double dist = sqrt(ux * ux + uy * uy + uz * uz);
    double axis[3] = {ax, ay, az};
    double v[3] = {k->base[0] - pt[0], k->base[1] - pt[1], k->base[2] - pt[2]};
    double depth = DOT3(&F, axis, v);
    double angle = NAN;
    if (has_axis) {
        double c = DOT3(&F, hole, axis);
        c = c < 1.0 ? c : 1.0;
        c = c > -1.0 ? c : -1.0;
        angle = acos(c);
    }
    return Py_BuildValue("(dddd)", err, dist, depth, angle);
}

/* ------------------------------------------------------------------ plant drives */

/* numpy's maximum / minimum: NaN when either is NaN */
static inline double np_max(double a, double b) { return (a != a || b != b) ? (a != a ? a : b) : (a > b ? a : b); }
static inline double np_min(double a, double b) { return (a != a || b != b) ? (a != a ? a : b) : (a < b ? a : b); }

/* clip(x, lo, hi[, add]) -> np.minimum(np.maximum(x + add, lo), hi) as a new array; all
   float64 arrays of one shape (n,) (what KinematicPlant.apply computes twice a tick). */
static PyObject *mod_clip(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs != 3 && nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "clip(x, lo, hi[, add])");
        return NULL;
    }
    PyArrayObject *a[4];
    npy_intp n = -1;
    for (Py_ssize_t i = 0; i < nargs; i++) {
        if (!PyArray_Check(args[i]) || PyArray_TYPE((PyArrayObject *)args[i]) != NPY_DOUBLE ||
            PyArray_NDIM((PyArrayObject *)args[i]) != 1 ||
            !PyArray_ISNOTSWAPPED((PyArrayObject *)args[i]) ||
            !PyArray_ISALIGNED((PyArrayObject *)args[i])) {
            PyErr_SetString(PyExc_TypeError, "clip takes 1-D native float64 arrays");
            return NULL;
        }
        a[i] = (PyArrayObject *)args[i];
        if (n < 0) n = PyArray_DIM(a[i], 0);
        if (PyArray_DIM(a[i], 0) != n) {
            PyErr_SetString(PyExc_ValueError, "clip: arrays of different lengths");
            return NULL;
        }
    }
    PyObject *out = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
    if (out == NULL) return NULL;
    double *o = PyArray_DATA((PyArrayObject *)out);
#define AT(k, i) (*(const double *)(PyArray_BYTES(a[k]) + (i) * PyArray_STRIDE(a[k], 0)))
    for (npy_intp i = 0; i < n; i++) {
        double x = nargs == 4 ? AT(0, i) + AT(3, i) : AT(0, i);
        o[i] = np_min(np_max(x, AT(1, i)), AT(2, i));
    }
#undef AT
    return out;
}

/* ---------------------------------------------------------------------- log rows */

/* csv_block(rows) -> the rows as csv.writer writes them, each float as '%.9g' % x (both
   through PyOS_double_to_string) and the last field, a str, as is, each line ended by
   "\r\n"; None when a row holds anything else, or a str that csv would quote (the caller
   then formats the block in Python). */
static PyObject *mod_csv_block(PyObject *mod, PyObject *rows) {
    (void)mod;
    if (!PyList_Check(rows)) {
        PyErr_SetString(PyExc_TypeError, "csv_block takes a list of tuples");
        return NULL;
    }
    Py_ssize_t n = PyList_GET_SIZE(rows), cap = 256 * (n + 1), len = 0;
    char *buf = PyMem_Malloc(cap);
    if (buf == NULL) return PyErr_NoMemory();
    for (Py_ssize_t r = 0; r < n; r++) {
        PyObject *row = PyList_GET_ITEM(rows, r);
        if (!PyTuple_Check(row) || PyTuple_GET_SIZE(row) < 1) goto unsupported;
        Py_ssize_t m = PyTuple_GET_SIZE(row);
        for (Py_ssize_t j = 0; j < m; j++) {
            PyObject *v = PyTuple_GET_ITEM(row, j);
            const char *text;
            char *owned = NULL;
            Py_ssize_t tlen;
            if (j < m - 1) {
                if (!PyFloat_Check(v)) goto unsupported;
                owned = PyOS_double_to_string(PyFloat_AS_DOUBLE(v), 'g', 9, 0, NULL);
                if (owned == NULL) { PyMem_Free(buf); return PyErr_NoMemory(); }
                text = owned;
                tlen = (Py_ssize_t)strlen(owned);
            } else {
                if (!PyUnicode_Check(v)) goto unsupported;
                text = PyUnicode_AsUTF8AndSize(v, &tlen);
                if (text == NULL) { PyMem_Free(buf); return NULL; }
                for (Py_ssize_t i = 0; i < tlen; i++)
                    if (text[i] == ',' || text[i] == '"' || text[i] == '\r' || text[i] == '\n')
                        goto unsupported;
                if (tlen == 0 && m == 1) goto unsupported;   /* csv writes "" for it */
            }
            if (len + tlen + 4 > cap) {
                Py_ssize_t bigger = 2 * cap + tlen + 4;
                char *grown = PyMem_Realloc(buf, bigger);
                if (grown == NULL) { PyMem_Free(owned); PyMem_Free(buf); return PyErr_NoMemory(); }
                buf = grown;
                cap = bigger;
            }
            memcpy(buf + len, text, tlen);
            len += tlen;
            buf[len++] = j < m - 1 ? ',' : '\r';
            if (j == m - 1) buf[len++] = '\n';
            PyMem_Free(owned);
        }
    }
    {
        PyObject *out = PyUnicode_DecodeUTF8(buf, len, NULL);
        PyMem_Free(buf);
        return out;
    }
unsupported:
    PyMem_Free(buf);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------ module functions */

static int member_offset(PyObject *type, const char *name, Py_ssize_t *out) {
    PyObject *d = PyObject_GetAttrString(type, name);
    if (d == NULL) return -1;
    if (!Py_IS_TYPE(d, &PyMemberDescr_Type)) {
        Py_DECREF(d);
        PyErr_Format(PyExc_TypeError, "%s is not a slot", name);
        return -1;
    }
    PyMemberDef *m = ((PyMemberDescrObject *)d)->d_member;
    if (m->type != T_OBJECT_EX) {
        Py_DECREF(d);
        PyErr_Format(PyExc_TypeError, "%s is not an object slot", name);
        return -1;
    }
    *out = m->offset;
    Py_DECREF(d);
    return 0;
}

/* setup(KernelState, RobotState, CompiledStepResult, status_ok, status_scaled, halved_messages,
         daqp_solve, daqp_kwargs) */
static PyObject *mod_setup(PyObject *mod, PyObject *args) {
    PyObject *state_type, *robot_state_type, *result_type, *ok, *scaled, *messages, *solve, *kwargs;
    (void)mod;
    if (!PyArg_ParseTuple(args, "O!O!O!OOO!OO!", &PyType_Type, &state_type, &PyType_Type,
                          &robot_state_type, &PyType_Type, &result_type, &ok, &scaled,
                          &PyTuple_Type, &messages, &solve, &PyDict_Type, &kwargs))
        return NULL;
    if (!PyType_IsSubtype((PyTypeObject *)state_type, (PyTypeObject *)robot_state_type)) {
        PyErr_SetString(PyExc_TypeError, "the state type must subclass RobotState");
        return NULL;
    }
    if (member_offset(state_type, "_kin", &g_off_kin) ||
        member_offset(robot_state_type, "_rates", &g_off_rates) ||
        member_offset(robot_state_type, "_axis_jacobian", &g_off_axisj) ||
        member_offset(robot_state_type, "_closest", &g_off_closest) ||
        member_offset(robot_state_type, "_margins", &g_off_margins))
        return NULL;
    Py_INCREF(state_type); Py_XSETREF(g_state_type, (PyTypeObject *)state_type);
    Py_INCREF(robot_state_type); Py_XSETREF(g_robot_state_type, (PyTypeObject *)robot_state_type);
    Py_INCREF(result_type); Py_XSETREF(g_result_type, (PyTypeObject *)result_type);
    Py_INCREF(ok); Py_XSETREF(g_status_ok, ok);
    Py_INCREF(scaled); Py_XSETREF(g_status_scaled, scaled);
    Py_INCREF(messages); Py_XSETREF(g_halved_messages, messages);
    Py_INCREF(solve); Py_XSETREF(g_daqp_solve, solve);
    Py_INCREF(kwargs); Py_XSETREF(g_daqp_kwargs, kwargs);
    Py_RETURN_NONE;
}

/* bind_daqp(quadprog_address, default_settings_address, primal_tol) -> the first 16
   settings fields as daqp_default_settings() left them (doubles and the two ints), for the
   caller to compare with daqp's Python API before trusting the layout. */
static PyObject *mod_bind_daqp(PyObject *mod, PyObject *args) {
    unsigned long long qp_addr, def_addr;
    double primal_tol;
    (void)mod;
    if (!PyArg_ParseTuple(args, "KKd", &qp_addr, &def_addr, &primal_tol)) return NULL;
    memset(&g_settings, 0, sizeof g_settings);
    ((daqp_default_settings_fn)(uintptr_t)def_addr)(&g_settings);
    /* DAQPSettings: primal_tol, dual_tol, zero_tol, pivot_tol, progress_tol (doubles),
       cycle_tol, iter_limit (ints), fval_bound, eps_prox, eta_prox, rho_soft, rel_subopt,
       abs_subopt, ... (doubles) */
    const char *b = g_settings.bytes;
    double d5[5];
    int i2[2];
    double d6[6];
    memcpy(d5, b, sizeof d5);
    memcpy(i2, b + sizeof d5, sizeof i2);
    memcpy(d6, b + sizeof d5 + sizeof i2, sizeof d6);
    PyObject *out = Py_BuildValue("(ddddd)(ii)(dddddd)", d5[0], d5[1], d5[2], d5[3], d5[4],
                                  i2[0], i2[1], d6[0], d6[1], d6[2], d6[3], d6[4], d6[5]);
    g_settings.primal_tol = primal_tol;
    g_quadprog = (daqp_quadprog_fn)(uintptr_t)qp_addr;
    return out;
}

static PyObject *mod_unbind_daqp(PyObject *mod, PyObject *unused) {
    (void)mod; (void)unused;
    g_quadprog = NULL;
    Py_RETURN_NONE;
}

/* daqp_c_solve(H, f, A, bupper, blower) -> (x, fval, exitflag) through the bound C API. */
static PyObject *mod_daqp_c_solve(PyObject *mod, PyObject *args) {
    PyObject *Ho, *fo, *Ao, *buo, *blo;
    (void)mod;
    if (g_quadprog == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "DAQP's C API is not bound");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "OOOOO", &Ho, &fo, &Ao, &buo, &blo)) return NULL;
    PyArrayObject *H = (PyArrayObject *)PyArray_FROMANY(Ho, NPY_DOUBLE, 2, 2, NPY_ARRAY_CARRAY);
    PyArrayObject *f = (PyArrayObject *)PyArray_FROMANY(fo, NPY_DOUBLE, 1, 1, NPY_ARRAY_CARRAY);
    PyArrayObject *A = (PyArrayObject *)PyArray_FROMANY(Ao, NPY_DOUBLE, 2, 2, NPY_ARRAY_CARRAY);
    PyArrayObject *bu = (PyArrayObject *)PyArray_FROMANY(buo, NPY_DOUBLE, 1, 1, NPY_ARRAY_CARRAY);
    PyArrayObject *bl = (PyArrayObject *)PyArray_FROMANY(blo, NPY_DOUBLE, 1, 1, NPY_ARRAY_CARRAY);
    PyObject *out = NULL;
    if (H && f && A && bu && bl) {
        int n = (int)PyArray_DIM(H, 0), mA = (int)PyArray_DIM(A, 0), m = (int)PyArray_DIM(bu, 0);
        if (PyArray_DIM(H, 1) != n || PyArray_DIM(f, 0) != n || PyArray_DIM(bl, 0) != m ||
            m < mA || (mA && PyArray_DIM(A, 1) != n)) {
            PyErr_SetString(PyExc_ValueError, "inconsistent shapes");
        } else {
            npy_intp dn = n;
            PyObject *x = PyArray_ZEROS(1, &dn, NPY_DOUBLE, 0);
            double *lam = PyMem_Calloc(m + 1, sizeof(double));
            int *sense = PyMem_Calloc(m + 1, sizeof(int));
            if (x && lam && sense) {
                DaqpProblem qp;
                DaqpResult res;
                memset(&qp, 0, sizeof qp);
                memset(&res, 0, sizeof res);
                qp.n = n; qp.m = m; qp.ms = m - mA;
                qp.H = PyArray_DATA(H); qp.f = PyArray_DATA(f);
                qp.A = mA ? PyArray_DATA(A) : NULL;
                qp.bupper = m ? PyArray_DATA(bu) : NULL;
                qp.blower = m ? PyArray_DATA(bl) : NULL;
                qp.sense = m ? sense : NULL;
                res.x = PyArray_DATA((PyArrayObject *)x);
                res.lam = m ? lam : NULL;
                g_quadprog(&res, &qp, &g_settings);
                out = Py_BuildValue("(Odi)", x, res.fval, res.exitflag);
            } else {
                PyErr_NoMemory();
            }
            Py_XDECREF(x);
            PyMem_Free(lam);
            PyMem_Free(sense);
        }
    }
    Py_XDECREF(H); Py_XDECREF(f); Py_XDECREF(A); Py_XDECREF(bu); Py_XDECREF(bl);
    return out;
}

/* formula_codes(a, b, out) -> per entry, the first formula code that reproduces `out`.
   a, b: float64 (N, E, K) with K = 2 (comb2) or 3 (comb3), out: (N, E); -1 where none does. */
static PyObject *mod_formula_codes(PyObject *mod, PyObject *args) {
    PyObject *ao, *bo, *oo;
    (void)mod;
    if (!PyArg_ParseTuple(args, "OOO", &ao, &bo, &oo)) return NULL;
    PyArrayObject *a = (PyArrayObject *)PyArray_FROMANY(ao, NPY_DOUBLE, 3, 3, NPY_ARRAY_CARRAY);
    PyArrayObject *b = (PyArrayObject *)PyArray_FROMANY(bo, NPY_DOUBLE, 3, 3, NPY_ARRAY_CARRAY);
    PyArrayObject *o = (PyArrayObject *)PyArray_FROMANY(oo, NPY_DOUBLE, 2, 2, NPY_ARRAY_CARRAY);
    PyObject *result = NULL;
    if (a && b && o) {
        npy_intp N = PyArray_DIM(a, 0), E = PyArray_DIM(a, 1), K = PyArray_DIM(a, 2);
        if (PyArray_DIM(b, 0) != N || PyArray_DIM(b, 1) != E || PyArray_DIM(b, 2) != K ||
            PyArray_DIM(o, 0) != N || PyArray_DIM(o, 1) != E || (K != 2 && K != 3)) {
            PyErr_SetString(PyExc_ValueError, "formula_codes: inconsistent shapes");
        } else if ((result = PyTuple_New(E)) != NULL) {
            const double *A = PyArray_DATA(a), *B = PyArray_DATA(b), *O = PyArray_DATA(o);
            int ncodes = K == 2 ? 3 : 36;
            for (npy_intp e = 0; e < E; e++) {
                int found = -1;
                for (int code = 0; code < ncodes && found < 0; code++) {
                    int ok = 1;
                    for (npy_intp n = 0; n < N && ok; n++) {
                        const double *x = A + (n * E + e) * K, *y = B + (n * E + e) * K;
                        double v = K == 2 ? comb2(x[0], y[0], x[1], y[1], code)
                                          : comb3(x[0], y[0], x[1], y[1], x[2], y[2], code);
                        ok = v == O[n * E + e];
                    }
                    if (ok) found = code;
                }
                PyTuple_SET_ITEM(result, e, PyLong_FromLong(found));
            }
        }
    }
    Py_XDECREF(a); Py_XDECREF(b); Py_XDECREF(o);
    return result;
}

static PyMethodDef module_methods[] = {
    {"clip", (PyCFunction)(void (*)(void))mod_clip, METH_FASTCALL,
     "np.minimum(np.maximum(x + add, lo), hi) for small 1-D arrays"},
    {"csv_block", mod_csv_block, METH_O, "format rows of floats and a status as csv.writer does"},
    {"geometry", (PyCFunction)(void (*)(void))mod_geometry, METH_FASTCALL,
     "tip error, RCM distance, insertion depth and shaft angle of a state"},
    {"formula_codes", mod_formula_codes, METH_VARARGS, "the formulas numpy's products use"},
    {"setup", mod_setup, METH_VARARGS, "register the Python types the kernel builds"},
    {"bind_daqp", mod_bind_daqp, METH_VARARGS, "use DAQP's C API at these addresses"},
    {"unbind_daqp", mod_unbind_daqp, METH_NOARGS, "stop using DAQP's C API"},
    {"daqp_c_solve", mod_daqp_c_solve, METH_VARARGS, "solve a QP through the bound C API"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "rcmsnake.control._compiled",
    "The compiled control step (see rcmsnake.control.compiled).", -1, module_methods,
    NULL, NULL, NULL, NULL,
};

#define INTERN(var, text) do { var = PyUnicode_InternFromString(text); if (var == NULL) return NULL; } while (0)

PyMODINIT_FUNC PyInit__compiled(void) {
    import_array();
    if (PyType_Ready(&Kin_Type) < 0 || PyType_Ready(&Kernel_Type) < 0 ||
        PyType_Ready(&Kinematics_Type) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (m == NULL) return NULL;
    Py_INCREF(&Kin_Type);
    Py_INCREF(&Kernel_Type);
    Py_INCREF(&Kinematics_Type);
    if (PyModule_AddObject(m, "Kin", (PyObject *)&Kin_Type) < 0 ||
        PyModule_AddObject(m, "Kernel", (PyObject *)&Kernel_Type) < 0 ||
        PyModule_AddObject(m, "Kinematics", (PyObject *)&Kinematics_Type) < 0)
        return NULL;
    g_empty_tuple = PyTuple_New(0);
    g_empty_str = PyUnicode_FromString("");
    if (g_empty_tuple == NULL || g_empty_str == NULL) return NULL;
    INTERN(s_dq, "dq"); INTERN(s_q, "q"); INTERN(s_status, "status"); INTERN(s_state, "state");
    INTERN(s_tip_error, "tip_error"); INTERN(s_violated, "violated");
    INTERN(s_conflicting, "conflicting"); INTERN(s_backtracks, "backtracks");
    INTERN(s_message, "message"); INTERN(s_build_time, "build_time");
    INTERN(s_solve_time, "solve_time"); INTERN(s_step_time, "step_time");
    INTERN(s_lazy, "_lazy"); INTERN(s_cached_margins, "cached_margins"); INTERN(s_tip, "tip");
    INTERN(s_tip_jacobian, "tip_jacobian"); INTERN(s_axis_point, "axis_point");
    INTERN(s_snake_base, "snake_base"); INTERN(s_rot, "_rot"); INTERN(s_cols, "_cols");
    INTERN(s_target_attr, "_target");
    return m;
}
