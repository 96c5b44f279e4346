/* The sweep planner's inner loops in C (each has a Python path that stays the reference):
 *
 * - first_contact: the swept volume (rcmsnake/planning/sweep_field.py, swept_volume);
 * - cable_path, cable_scores: the cable of every waypoint (ThroughHoleModel.choose_cables' row
 *   loop and its scores);
 * - arm_path: the arm joints of every waypoint by continuation (ThroughHoleModel.configurations);
 * - reach_margin: the largest margin over the cables (ThroughHoleModel.reach_margin);
 * - grid_astar: the shortest 26-connected path on a grid of admissible cells (Linker._astar);
 * - row_intervals: the tip workspace's phi intervals per row (tip_workspace._row_intervals);
 * - trilinear: the lesion's signed distance at points (LesionField.distance's map_coordinates);
 * - waypoint_keep: the waypoints kept along a path (sweep_path._waypoints' loop);
 * - margin_table: the tabulated reach margin's interpolation (sweep_lattice.MarginTable).
 *
 * first_contact(out, a, b, ta, tb, spacing, radius) lowers out[i, j, k] to the time at which
 * the piece a[m] -> b[m] (times ta[m] -> tb[m], linear along it) first comes within
 * `radius` of the voxel centre (i, j, k), for every piece and every voxel centre of the
 * piece's capsule. Coordinates are the grid's scaled index coordinates: x_d = index_d *
 * spacing_d [m], so Euclidean distances are world distances (the grid's axes are
 * orthogonal). The formulas are those of the numpy path of swept_volume (exact distance to
 * the segment; first contact where the piece's line enters the sphere), so the two agree
 * to rounding. Each piece visits only the voxels of its bounding box whose (i, j) column
 * is within the radius of the piece's shadow on the (i, j) plane.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

static int get(PyObject *obj, Py_buffer *view, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 array", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void release_all(Py_buffer *v, int n) {
    for (int i = 0; i < n; i++) PyBuffer_Release(&v[i]);
}

/* The buffers of objs[0..n) into v (bit i of writable: objs[i] is written): n if every one
 * was got, else 0, with those got released and the error set. */
static int get_all(PyObject *const *objs, const char *const *names, int n, unsigned writable, Py_buffer *v) {
    for (int i = 0; i < n; i++)
        if (get(objs[i], &v[i], (int)((writable >> i) & 1u), names[i]) < 0) {
            release_all(v, i);
            return 0;
        }
    return n;
}

static double clamp01(double x) { return x < 0.0 ? 0.0 : (x > 1.0 ? 1.0 : x); }

static void sweep(double *out, const Py_ssize_t *shape, const double *a, const double *b,
                  const double *ta, const double *tb, Py_ssize_t m, const double *sp, double r) {
    const double r2 = r * r;
    const Py_ssize_t nj = shape[1], nk = shape[2];
    for (Py_ssize_t s = 0; s < m; s++) {
        const double *pa = a + 3 * s, *pb = b + 3 * s;
        const double ab0 = pb[0] - pa[0], ab1 = pb[1] - pa[1], ab2 = pb[2] - pa[2];
        const double den = ab0 * ab0 + ab1 * ab1 + ab2 * ab2;
        const double den2 = ab0 * ab0 + ab1 * ab1;
        Py_ssize_t lo[3], hi[3];
        int empty = 0;
        for (int d = 0; d < 3; d++) {
            double mn = pa[d] < pb[d] ? pa[d] : pb[d], mx = pa[d] < pb[d] ? pb[d] : pa[d];
            double l = ceil((mn - r) / sp[d]), h = floor((mx + r) / sp[d]);
            if (l < 0.0) l = 0.0;
            if (h > (double)(shape[d] - 1)) h = (double)(shape[d] - 1);
            if (h < l) { empty = 1; break; }
            lo[d] = (Py_ssize_t)l;
            hi[d] = (Py_ssize_t)h;
        }
        if (empty) continue;
        const double t0 = ta[s], dt = tb[s] - ta[s];
        for (Py_ssize_t i = lo[0]; i <= hi[0]; i++) {
            const double w0 = (double)i * sp[0] - pa[0];
            for (Py_ssize_t j = lo[1]; j <= hi[1]; j++) {
                const double w1 = (double)j * sp[1] - pa[1];
                /* The column's distance to the piece's shadow bounds its voxels' distance. */
                double u2 = den2 > 0.0 ? clamp01((w0 * ab0 + w1 * ab1) / den2) : 0.0;
                double e0 = u2 * ab0 - w0, e1 = u2 * ab1 - w1;
                if (e0 * e0 + e1 * e1 > r2) continue;
                double *row = out + (i * nj + j) * nk;
                for (Py_ssize_t k = lo[2]; k <= hi[2]; k++) {
                    const double w2 = (double)k * sp[2] - pa[2];
                    const double dot = w0 * ab0 + w1 * ab1 + w2 * ab2;
                    const double raw = den > 0.0 ? dot / den : 0.0;
                    const double u = clamp01(raw);
                    const double o0 = u * ab0 - w0, o1 = u * ab1 - w1, o2 = u * ab2 - w2;
                    if (o0 * o0 + o1 * o1 + o2 * o2 > r2) continue;
                    double first = 0.0;
                    if (den > 0.0) {
                        const double l0 = raw * ab0 - w0, l1 = raw * ab1 - w1, l2 = raw * ab2 - w2;
                        double q = r2 - (l0 * l0 + l1 * l1 + l2 * l2);
                        double back = sqrt((q > 0.0 ? q : 0.0) / den);
                        first = clamp01(raw - back);
                    }
                    const double t = t0 + first * dt;
                    if (t < row[k]) row[k] = t;
                }
            }
        }
    }
}

static PyObject *first_contact(PyObject *self, PyObject *args) {
    PyObject *oout, *oa, *ob, *ota, *otb;
    double s0, s1, s2, r;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOO(ddd)d", &oout, &oa, &ob, &ota, &otb, &s0, &s1, &s2, &r)) return NULL;
    if (!(s0 > 0.0 && s1 > 0.0 && s2 > 0.0 && r > 0.0 && isfinite(r))) {
        PyErr_SetString(PyExc_ValueError, "spacing and radius must be positive");
        return NULL;
    }
    Py_buffer vout, va, vb, vta, vtb;
    if (get(oout, &vout, 1, "out") < 0) return NULL;
    if (get(oa, &va, 0, "a") < 0) { PyBuffer_Release(&vout); return NULL; }
    if (get(ob, &vb, 0, "b") < 0) { PyBuffer_Release(&vout); PyBuffer_Release(&va); return NULL; }
    if (get(ota, &vta, 0, "ta") < 0) {
        PyBuffer_Release(&vout); PyBuffer_Release(&va); PyBuffer_Release(&vb); return NULL;
    }
    if (get(otb, &vtb, 0, "tb") < 0) {
        PyBuffer_Release(&vout); PyBuffer_Release(&va); PyBuffer_Release(&vb); PyBuffer_Release(&vta);
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = vta.len / 8;
    if (vout.ndim != 3) {
        PyErr_SetString(PyExc_ValueError, "out must be 3-D");
    } else if (va.len != 24 * m || vb.len != 24 * m || vtb.len != 8 * m) {
        PyErr_SetString(PyExc_ValueError, "a, b (M, 3), ta, tb (M,) must agree");
    } else {
        double sp[3] = {s0, s1, s2};
        Py_BEGIN_ALLOW_THREADS
        sweep((double *)vout.buf, vout.shape, (const double *)va.buf, (const double *)vb.buf,
              (const double *)vta.buf, (const double *)vtb.buf, m, sp, r);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    PyBuffer_Release(&vout); PyBuffer_Release(&va); PyBuffer_Release(&vb);
    PyBuffer_Release(&vta); PyBuffer_Release(&vtb);
    return result;
}

/* ------------------------------------------------------------------ cable_path
 * cable_path(score, cables, out, start, smooth): for each row j of score (N, K), skipping
 * rows with no finite maximum (out[j] stays as it is), out[j] = cables[k] with k the first
 * argmax of score[j, k] - ((cables[k] - prev) / smooth)^2 * 1e-2 (no penalty while prev is
 * NaN), prev = out[j]: the operations of ThroughHoleModel.choose_cables, in its order. */
static PyObject *cable_path(PyObject *self, PyObject *args) {
    PyObject *oscore, *ocables, *oout;
    double prev, smooth;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOdd", &oscore, &ocables, &oout, &prev, &smooth)) return NULL;
    Py_buffer vs, vc, vo;
    if (get(oscore, &vs, 0, "score") < 0) return NULL;
    if (get(ocables, &vc, 0, "cables") < 0) { PyBuffer_Release(&vs); return NULL; }
    if (get(oout, &vo, 1, "out") < 0) { PyBuffer_Release(&vs); PyBuffer_Release(&vc); return NULL; }
    PyObject *result = NULL;
    Py_ssize_t k = vc.len / 8, n = vo.len / 8;
    if (vs.len != 8 * n * k || k == 0) {
        PyErr_SetString(PyExc_ValueError, "score must be (N, K) for N outputs and K cables");
    } else {
        const double *score = (const double *)vs.buf, *c = (const double *)vc.buf;
        double *out = (double *)vo.buf;
        for (Py_ssize_t j = 0; j < n; j++) {
            const double *row = score + j * k;
            double mx = -INFINITY;
            int any_nan = 0;
            for (Py_ssize_t i = 0; i < k; i++) {
                if (isnan(row[i])) { any_nan = 1; break; }
                if (row[i] > mx) mx = row[i];
            }
            if (any_nan || !isfinite(mx)) continue;  /* numpy's max is NaN or -inf: skipped */
            Py_ssize_t best = 0;
            double bv = 0.0;
            for (Py_ssize_t i = 0; i < k; i++) {
                double v = row[i];
                if (!isnan(prev)) {
                    double d = (c[i] - prev) / smooth;
                    v = v - d * d * 1e-2;
                }
                if (i == 0 || v > bv) { bv = v; best = i; }
            }
            out[j] = c[best];
            prev = c[best];
        }
        result = PyFloat_FromDouble(prev);
    }
    PyBuffer_Release(&vs); PyBuffer_Release(&vc); PyBuffer_Release(&vo);
    return result;
}

/* ------------------------------------------------------------------ arm_path
 * The arm's D-H chain and Jacobian (DHArm.chain / fk_jacobian, the same operations), Newton's
 * method on a flange pose (ThroughHoleModel.arm_ik) and the continuation along a path
 * (ThroughHoleModel.configurations with continuing=True). */
typedef struct { double d[6], a[6], ca[6], sa[6]; } Dh;

static void fk_jac(const Dh *dh, const double *q, double *rot, double *pos, double jac[6][6]) {
    double r[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, px = 0, py = 0, pz = 0;
    double zs[6][3], ps[6][3];
    for (int k = 0; k < 6; k++) {
        zs[k][0] = r[2]; zs[k][1] = r[5]; zs[k][2] = r[8];
        ps[k][0] = px; ps[k][1] = py; ps[k][2] = pz;
        double ct = cos(q[k]), st = sin(q[k]);
        double r00 = r[0], r01 = r[1], r02 = r[2], r10 = r[3], r11 = r[4], r12 = r[5];
        double r20 = r[6], r21 = r[7], r22 = r[8];
        double x0 = r00 * ct + r01 * st, x1 = r10 * ct + r11 * st, x2 = r20 * ct + r21 * st;
        double y0 = r01 * ct - r00 * st, y1 = r11 * ct - r10 * st, y2 = r21 * ct - r20 * st;
        double ca = dh->ca[k], sa = dh->sa[k], di = dh->d[k], ai = dh->a[k];
        double ny0 = y0 * ca + r02 * sa, ny1 = y1 * ca + r12 * sa, ny2 = y2 * ca + r22 * sa;
        double nz0 = r02 * ca - y0 * sa, nz1 = r12 * ca - y1 * sa, nz2 = r22 * ca - y2 * sa;
        px += r02 * di + x0 * ai;
        py += r12 * di + x1 * ai;
        pz += r22 * di + x2 * ai;
        r[0] = x0; r[1] = ny0; r[2] = nz0; r[3] = x1; r[4] = ny1; r[5] = nz1;
        r[6] = x2; r[7] = ny2; r[8] = nz2;
    }
    for (int i = 0; i < 9; i++) rot[i] = r[i];
    pos[0] = px; pos[1] = py; pos[2] = pz;
    for (int k = 0; k < 6; k++) {
        double zx = zs[k][0], zy = zs[k][1], zz = zs[k][2];
        double dx = px - ps[k][0], dy = py - ps[k][1], dz = pz - ps[k][2];
        jac[0][k] = zy * dz - zz * dy;
        jac[1][k] = zz * dx - zx * dz;
        jac[2][k] = zx * dy - zy * dx;
        jac[3][k] = zx; jac[4][k] = zy; jac[5][k] = zz;
    }
}

/* Solve a x = b (6x6) by Gaussian elimination with partial pivoting; 0 if singular. */
static int solve6(double a[6][6], double *b, double *x) {
    for (int c = 0; c < 6; c++) {
        int p = c;
        for (int r = c + 1; r < 6; r++) if (fabs(a[r][c]) > fabs(a[p][c])) p = r;
        if (a[p][c] == 0.0 || !isfinite(a[p][c])) return 0;
        if (p != c) {
            for (int k = 0; k < 6; k++) { double t = a[c][k]; a[c][k] = a[p][k]; a[p][k] = t; }
            double t = b[c]; b[c] = b[p]; b[p] = t;
        }
        for (int r = c + 1; r < 6; r++) {
            double f = a[r][c] / a[c][c];
            for (int k = c; k < 6; k++) a[r][k] -= f * a[c][k];
            b[r] -= f * b[c];
        }
    }
    for (int r = 5; r >= 0; r--) {
        double s = b[r];
        for (int k = r + 1; k < 6; k++) s -= a[r][k] * x[k];
        x[r] = s / a[r][r];
    }
    return 1;
}

/* Newton on one flange pose (row-major 4x4) from seed: 1 converged (q set), 0 not, -1 singular. */
static int newton(const Dh *dh, const double *pose, const double *seed, double *q, int iterations, double tol) {
    double rot[9], pos[3], jac[6][6], err[6], dq[6];
    for (int k = 0; k < 6; k++) q[k] = seed[k];
    for (int it = 0; it < iterations; it++) {
        fk_jac(dh, q, rot, pos, jac);
        err[0] = pose[3] - pos[0];
        err[1] = pose[7] - pos[1];
        err[2] = pose[11] - pos[2];
        /* m = r t^T: m[i][j] = sum_k r[i][k] t[j][k] */
        double m[3][3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                m[i][j] = rot[3 * i] * pose[4 * j] + rot[3 * i + 1] * pose[4 * j + 1] + rot[3 * i + 2] * pose[4 * j + 2];
        err[3] = 0.5 * (m[1][2] - m[2][1]);
        err[4] = 0.5 * (m[2][0] - m[0][2]);
        err[5] = 0.5 * (m[0][1] - m[1][0]);
        double e = 0.0;
        for (int k = 0; k < 6; k++) { double v = fabs(err[k]); if (!(v <= e)) e = v; }
        if (e < tol) return 1;
        if (!solve6(jac, err, dq)) return -1;
        double norm = 0.0;
        for (int k = 0; k < 6; k++) { double v = fabs(dq[k]); if (!(v <= norm)) norm = v; }
        if (norm > 0.3) for (int k = 0; k < 6; k++) dq[k] *= 0.3 / norm;
        for (int k = 0; k < 6; k++) q[k] += dq[k];
    }
    return 0;
}

/* arm_path(poses (N,4,4), seed (6,), out (N,6), d, a, ca, sa, q_min, q_max (6,), max_step)
 * -> (status, index, joint): status 0 all solved; 1 no convergence at index; 2 joint
 * outside its limits at index; 3 a jump larger than max_step at index; 4 a singular
 * Jacobian at index (the caller's Python path decides). out holds the rows solved, and for
 * status 2 and 3 the refused solution at index too. */
static PyObject *arm_path(PyObject *self, PyObject *args) {
    PyObject *op, *os, *oo, *od, *oa, *oca, *osa, *olo, *ohi;
    double max_step;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOd", &op, &os, &oo, &od, &oa, &oca, &osa, &olo, &ohi, &max_step))
        return NULL;
    PyObject *objs[9] = {op, os, oo, od, oa, oca, osa, olo, ohi};
    const char *names[9] = {"poses", "seed", "out", "d", "a", "ca", "sa", "q_min", "q_max"};
    Py_buffer v[9];
    int got = get_all(objs, names, 9, 1u << 2, v);
    PyObject *result = NULL;
    if (got == 9) {
        Py_ssize_t n = v[0].len / 128;
        int ok = v[0].len == 128 * n && v[2].len == 48 * n;
        for (int i = 3; i < 9; i++) ok = ok && v[i].len == 48;
        ok = ok && v[1].len >= 48;
        if (!ok) {
            PyErr_SetString(PyExc_ValueError, "arm_path: poses (N, 4, 4), out (N, 6), seed and D-H (6,)");
        } else {
            Dh dh;
            const double *lo = (const double *)v[7].buf, *hi = (const double *)v[8].buf;
            for (int k = 0; k < 6; k++) {
                dh.d[k] = ((const double *)v[3].buf)[k]; dh.a[k] = ((const double *)v[4].buf)[k];
                dh.ca[k] = ((const double *)v[5].buf)[k]; dh.sa[k] = ((const double *)v[6].buf)[k];
            }
            const double *poses = (const double *)v[0].buf;
            double *out = (double *)v[2].buf;
            double q[6], qprev[6], guess[6], qn[6];
            for (int k = 0; k < 6; k++) q[k] = qprev[k] = ((const double *)v[1].buf)[k];
            long status = 0, index = -1, joint = -1;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t i = 0; i < n && status == 0; i++) {
                const double *pose = poses + 16 * i;
                int r;
                if (i > 1) {
                    for (int k = 0; k < 6; k++) guess[k] = 2 * q[k] - qprev[k];
                    r = newton(&dh, pose, guess, qn, 30, 1e-10);
                    if (r == 0) r = newton(&dh, pose, q, qn, 30, 1e-10);
                } else {
                    r = newton(&dh, pose, q, qn, 30, 1e-10);
                }
                if (r < 0) { status = 4; index = (long)i; break; }
                if (r == 0) { status = 1; index = (long)i; break; }
                for (int k = 0; k < 6; k++) {
                    if (qn[k] < lo[k] || qn[k] > hi[k]) { status = 2; index = (long)i; joint = k; break; }
                }
                double jump = 0.0;
                for (int k = 0; k < 6; k++) { double d = fabs(qn[k] - q[k]); if (!(d <= jump)) jump = d; }
                if (!status && jump > max_step) { status = 3; index = (long)i; }
                if (status) {  /* the refused solution, for the caller's message */
                    for (int k = 0; k < 6; k++) out[6 * i + k] = qn[k];
                    break;
                }
                for (int k = 0; k < 6; k++) { out[6 * i + k] = qn[k]; qprev[k] = q[k]; q[k] = qn[k]; }
            }
            Py_END_ALLOW_THREADS
            result = Py_BuildValue("(lll)", status, index, joint);
        }
    }
    release_all(v, got);
    return result;
}


/* ------------------------------------------------------------------ reach_margin
 * reach_margin(rho, theta, xb, zb, out, min_depth, max_depth, cone_left, m_insertion):
 * out[i] = max over k of ThroughHoleModel._table's margin at (rho[i], theta[i]) and cable
 * (xb[k], zb[k]), the same operations in the same order (cone_left = cone - cone margin):
 *   q2 = rho^2 - xb^2, L = sqrt(max(q2, 0)), s = L - zb, psi = theta - atan2(xb, L),
 *   margin = min(min(s - min_depth, max_depth - s) - m_insertion, rho (cone_left - |psi|)),
 *   -inf where q2 <= 0.
 * A cable whose insertion term alone is no better than the best so far cannot raise the
 * maximum: its atan2 is skipped (the result is the same maximum). The scan starts at the
 * previous point's best cable (neighbouring points share it) and stops at rho cone_left,
 * which no cable exceeds (rho >= 0). Non-finite inputs take the
 * full scan with numpy's NaN propagation (np.minimum, max). */
static double nmin(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b); }

static double margin_at(double r, double th, double x, double z, double dmin, double dmax,
                        double cone_left, double mins) {
    double q2 = r * r - x * x;
    double length = sqrt(q2 > 0.0 ? q2 : 0.0);
    double s = length - z;
    double psi = th - atan2(x, length);
    double m = nmin(nmin(s - dmin, dmax - s) - mins, r * (cone_left - fabs(psi)));
    return q2 > 0.0 ? m : -INFINITY;
}

static PyObject *reach_margin(PyObject *self, PyObject *args) {
    PyObject *orho, *oth, *oxb, *ozb, *oout;
    double dmin, dmax, cone_left, mins;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOdddd", &orho, &oth, &oxb, &ozb, &oout, &dmin, &dmax, &cone_left, &mins))
        return NULL;
    PyObject *objs[5] = {orho, oth, oxb, ozb, oout};
    const char *names[5] = {"rho", "theta", "xb", "zb", "out"};
    Py_buffer v[5];
    int got = get_all(objs, names, 5, 1u << 4, v);
    PyObject *result = NULL;
    if (got == 5) {
        Py_ssize_t n = v[0].len / 8, k = v[2].len / 8;
        if (v[1].len != 8 * n || v[4].len != 8 * n || v[3].len != 8 * k || k == 0) {
            PyErr_SetString(PyExc_ValueError, "reach_margin: rho, theta, out (N,) and xb, zb (K,) must agree");
        } else {
            const double *rho = (const double *)v[0].buf, *th = (const double *)v[1].buf;
            const double *xb = (const double *)v[2].buf, *zb = (const double *)v[3].buf;
            double *out = (double *)v[4].buf;
            Py_BEGIN_ALLOW_THREADS
            Py_ssize_t hint = 0;
            for (Py_ssize_t i = 0; i < n; i++) {
                const double r = rho[i], t = th[i];
                double best = -INFINITY;
                if (!(isfinite(r) && isfinite(t))) {
                    int nan = 0;
                    for (Py_ssize_t c = 0; c < k; c++) {
                        double m = margin_at(r, t, xb[c], zb[c], dmin, dmax, cone_left, mins);
                        if (isnan(m)) nan = 1;
                        else if (m > best) best = m;
                    }
                    out[i] = nan ? NAN : best;
                    continue;
                }
                Py_ssize_t arg = hint;
                const double cap = r * cone_left;
                for (Py_ssize_t j = 0; j < k; j++) {
                    Py_ssize_t c = hint + j < k ? hint + j : hint + j - k;
                    double x = xb[c];
                    double q2 = r * r - x * x;
                    if (!(q2 > 0.0)) continue;  /* -inf: never above best */
                    double length = sqrt(q2);
                    double s = length - zb[c];
                    double ins = nmin(s - dmin, dmax - s) - mins;
                    if (!(ins > best)) continue;  /* the margin is at most ins */
                    double psi = t - atan2(x, length);
                    double m = nmin(ins, r * (cone_left - fabs(psi)));
                    if (m > best) {
                        best = m;
                        arg = c;
                        if (best >= cap) break;  /* no cable does better than rho cone_left */
                    }
                }
                out[i] = best;
                hint = arg;
            }
            Py_END_ALLOW_THREADS
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(v, got);
    return result;
}

/* ------------------------------------------------------------------ grid_astar
 * grid_astar(ok, start, goal, budget) -> (status, cells): Linker._astar's search on the
 * grid ok (I, J, K, one byte per cell, nonzero = admissible), 26-connected, step costs
 * sqrt(di^2 + dj^2 + dk^2), the Euclidean heuristic in cells. The open set is ordered by
 * (f, g, cell index), which is heapq's order of the Python search's (f, g, (i, j, k))
 * entries (the C-order index orders cells as their tuples do, and no two entries are
 * equal), so the same cells are expanded in the same order and the same path is found.
 * status 0: found, cells the path's C-order indices from start to goal; 1: no path; 2: more
 * than budget expansions (cells empty). */
typedef struct { double f, g; Py_ssize_t cell; } Entry;

static int entry_less(const Entry *a, const Entry *b) {
    if (a->f != b->f) return a->f < b->f;
    if (a->g != b->g) return a->g < b->g;
    return a->cell < b->cell;
}

static int heap_push(Entry **heap, Py_ssize_t *size, Py_ssize_t *cap, Entry e) {
    if (*size == *cap) {
        Py_ssize_t nc = *cap ? 2 * *cap : 1024;
        Entry *nh = (Entry *)realloc(*heap, (size_t)nc * sizeof(Entry));
        if (nh == NULL) return -1;
        *heap = nh;
        *cap = nc;
    }
    Entry *h = *heap;
    Py_ssize_t i = (*size)++;
    while (i > 0) {
        Py_ssize_t p = (i - 1) / 2;
        if (!entry_less(&e, &h[p])) break;
        h[i] = h[p];
        i = p;
    }
    h[i] = e;
    return 0;
}

static Entry heap_pop(Entry *h, Py_ssize_t *size) {
    Entry top = h[0], last = h[--(*size)];
    Py_ssize_t i = 0, n = *size;
    for (;;) {
        Py_ssize_t c = 2 * i + 1;
        if (c >= n) break;
        if (c + 1 < n && entry_less(&h[c + 1], &h[c])) c++;
        if (!entry_less(&h[c], &last)) break;
        h[i] = h[c];
        i = c;
    }
    if (n > 0) h[i] = last;
    return top;
}

static PyObject *grid_astar(PyObject *self, PyObject *args) {
    PyObject *ook;
    Py_ssize_t s0, s1, s2, g0, g1, g2;
    long long budget;
    (void)self;
    if (!PyArg_ParseTuple(args, "O(nnn)(nnn)L", &ook, &s0, &s1, &s2, &g0, &g1, &g2, &budget)) return NULL;
    Py_buffer v;
    if (PyObject_GetBuffer(ook, &v, PyBUF_C_CONTIGUOUS | PyBUF_ND) < 0) return NULL;
    if (v.ndim != 3 || v.itemsize != 1) {
        PyBuffer_Release(&v);
        PyErr_SetString(PyExc_TypeError, "grid_astar: ok must be a C-contiguous 3-D array of one-byte cells");
        return NULL;
    }
    const Py_ssize_t ni = v.shape[0], nj = v.shape[1], nk = v.shape[2], n = ni * nj * nk;
    const unsigned char *ok = (const unsigned char *)v.buf;
    if (s0 < 0 || s0 >= ni || s1 < 0 || s1 >= nj || s2 < 0 || s2 >= nk ||
        g0 < 0 || g0 >= ni || g1 < 0 || g1 >= nj || g2 < 0 || g2 >= nk) {
        PyBuffer_Release(&v);
        PyErr_SetString(PyExc_ValueError, "grid_astar: start and goal must be cells of the grid");
        return NULL;
    }
    double *best = (double *)malloc((size_t)n * sizeof(double));
    Py_ssize_t *parent = (Py_ssize_t *)malloc((size_t)n * sizeof(Py_ssize_t));
    Entry *heap = NULL;
    Py_ssize_t size = 0, cap = 0;
    int status = 1, oom = best == NULL || parent == NULL;
    Py_ssize_t found = -1;
    if (!oom) {
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) { best[i] = INFINITY; parent[i] = -1; }
        int di[26], dj[26], dk[26];
        double w[26];
        int m = 0;
        for (int a = 0; a < 3; a++)  /* np.ndindex(3, 3, 3)'s order, the centre left out */
            for (int b = 0; b < 3; b++)
                for (int c = 0; c < 3; c++) {
                    if (a == 1 && b == 1 && c == 1) continue;
                    di[m] = a - 1; dj[m] = b - 1; dk[m] = c - 1;
                    w[m] = sqrt((double)(di[m] * di[m] + dj[m] * dj[m] + dk[m] * dk[m]));
                    m++;
                }
        const Py_ssize_t start = (s0 * nj + s1) * nk + s2, goal = (g0 * nj + g1) * nk + g2;
        best[start] = 0.0;
        double h0 = sqrt((double)((s0 - g0) * (s0 - g0) + (s1 - g1) * (s1 - g1) + (s2 - g2) * (s2 - g2)));
        Entry e0 = {h0, 0.0, start};
        long long expanded = 0;
        if (heap_push(&heap, &size, &cap, e0) < 0) oom = 1;
        while (!oom && size > 0) {
            Entry e = heap_pop(heap, &size);
            if (e.cell == goal) { status = 0; found = goal; break; }
            if (e.g > best[e.cell]) continue;
            if (++expanded > budget) { status = 2; break; }
            Py_ssize_t ci = e.cell / (nj * nk), cj = (e.cell / nk) % nj, ck = e.cell % nk;
            for (int t = 0; t < 26; t++) {
                Py_ssize_t a = ci + di[t], b = cj + dj[t], c = ck + dk[t];
                if (a < 0 || a >= ni || b < 0 || b >= nj || c < 0 || c >= nk) continue;
                Py_ssize_t nb = (a * nj + b) * nk + c;
                if (!ok[nb]) continue;
                double g = e.g + w[t];
                if (g < best[nb]) {
                    best[nb] = g;
                    parent[nb] = e.cell;
                    double h = sqrt((double)((a - g0) * (a - g0) + (b - g1) * (b - g1) + (c - g2) * (c - g2)));
                    Entry en = {g + h, g, nb};
                    if (heap_push(&heap, &size, &cap, en) < 0) { oom = 1; break; }
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    PyObject *result = NULL;
    if (oom) {
        PyErr_NoMemory();
    } else {
        PyObject *cells = PyList_New(0);
        if (cells != NULL && status == 0) {
            /* goal back to start through the parents (the start has none) */
            for (Py_ssize_t c = found; c >= 0; c = parent[c]) {
                PyObject *x = PyLong_FromSsize_t(c);
                if (x == NULL || PyList_Append(cells, x) < 0) { Py_XDECREF(x); Py_CLEAR(cells); break; }
                Py_DECREF(x);
            }
            if (cells != NULL && PyList_Reverse(cells) < 0) Py_CLEAR(cells);
        }
        if (cells != NULL) result = Py_BuildValue("(iN)", status, cells);
    }
    free(best); free(parent); free(heap);
    PyBuffer_Release(&v);
    return result;
}

/* ------------------------------------------------------------------ cable_scores
 * cable_scores(rho, theta, xb, zb, bias, score, min_depth, max_depth, cone_left, m_insertion,
 * cone, scale_s): score[i, k] (N, K) as ThroughHoleModel.choose_cables computes it, the same
 * operations in the same order: with s, psi and the margin of reach_margin above,
 *   log(max(ms, 1e-12) / scale_s) + log(max(cone_left - |psi|, 1e-12) / cone) + bias[k]
 * (ms the insertion term, bias the cable-range term), and -inf where the margin is not
 * >= 0 (which also covers every NaN). */
static PyObject *cable_scores(PyObject *self, PyObject *args) {
    PyObject *orho, *oth, *oxb, *ozb, *obias, *oscore;
    double dmin, dmax, cone_left, mins, cone, scale_s;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOdddddd", &orho, &oth, &oxb, &ozb, &obias, &oscore, &dmin, &dmax,
                          &cone_left, &mins, &cone, &scale_s))
        return NULL;
    PyObject *objs[6] = {orho, oth, oxb, ozb, obias, oscore};
    const char *names[6] = {"rho", "theta", "xb", "zb", "bias", "score"};
    Py_buffer v[6];
    int got = get_all(objs, names, 6, 1u << 5, v);
    PyObject *result = NULL;
    if (got == 6) {
        Py_ssize_t n = v[0].len / 8, k = v[2].len / 8;
        if (v[1].len != 8 * n || v[3].len != 8 * k || v[4].len != 8 * k || v[5].len != 8 * n * k) {
            PyErr_SetString(PyExc_ValueError, "cable_scores: rho, theta (N,), xb, zb, bias (K,), score (N, K)");
        } else {
            const double *rho = (const double *)v[0].buf, *th = (const double *)v[1].buf;
            const double *xb = (const double *)v[2].buf, *zb = (const double *)v[3].buf;
            const double *bias = (const double *)v[4].buf;
            double *score = (double *)v[5].buf;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t i = 0; i < n; i++) {
                const double r = rho[i], t = th[i];
                double *row = score + i * k;
                for (Py_ssize_t c = 0; c < k; c++) {
                    const double x = xb[c];
                    const double q2 = r * r - x * x;
                    const double length = sqrt(q2 > 0.0 ? q2 : 0.0);
                    const double sd = length - zb[c];
                    const double ms = nmin(sd - dmin, dmax - sd) - mins;
                    /* the margin is at most ms: below 0 (or NaN) it is -inf without the atan2 */
                    if (!(q2 > 0.0) || !(ms >= 0.0)) { row[c] = -INFINITY; continue; }
                    const double psi = t - atan2(x, length);
                    const double mp = cone_left - fabs(psi);
                    const double margin = nmin(ms, r * mp);
                    if (!(margin >= 0.0)) { row[c] = -INFINITY; continue; }
                    /* margin >= 0: ms, mp >= 0 and finite */
                    row[c] = log((ms > 1e-12 ? ms : 1e-12) / scale_s) + log((mp > 1e-12 ? mp : 1e-12) / cone) + bias[c];
                }
            }
            Py_END_ALLOW_THREADS
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(v, got);
    return result;
}

/* ------------------------------------------------------------------ row_intervals
 * row_intervals(r, x, r_lo, r_hi, cone, lo, hi, row) -> count: the phi intervals of the tip
 * workspace's rows (rcmsnake/planning/tip_workspace.py, _row_intervals, which stays the
 * reference), before merging: for every row radius r[b] and every segment k of the cable
 * samples (x, r_lo, r_hi, K >= 2), the t-interval [t_a, t_b] where r_lo(t) <= r[b] <= r_hi(t)
 * (both linear in t), the shaft angles beta = asin(x(t) / r[b]) at its ends, and one interval
 * [max(min beta - cone, 0), min(max beta + cone, pi)] per run of joining segments (t_b = 1
 * then t_a = 0), written to lo, hi, row (row index as a float) in the reference's order
 * (row-major). The same operations as the numpy path, but asin is taken once per run, of
 * the least and the largest clipped x(t) / r (asin is increasing: the same extremes). At most cap =
 * len(lo) intervals are written; the count is returned (a caller with count > cap gives
 * larger arrays and calls again). */
static double nmax(double a, double b) { return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b); }

static PyObject *row_intervals(PyObject *self, PyObject *args) {
    PyObject *orr, *ox, *orlo, *orhi, *olo, *ohi, *orow;
    double cone;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOdOOO", &orr, &ox, &orlo, &orhi, &cone, &olo, &ohi, &orow))
        return NULL;
    PyObject *objs[7] = {orr, ox, orlo, orhi, olo, ohi, orow};
    const char *names[7] = {"r", "x", "r_lo", "r_hi", "lo", "hi", "row"};
    Py_buffer v[7];
    int got = get_all(objs, names, 7, 1u << 4 | 1u << 5 | 1u << 6, v);
    PyObject *result = NULL;
    if (got == 7) {
        Py_ssize_t nb = v[0].len / 8, k = v[1].len / 8, cap = v[4].len / 8;
        if (k < 2 || v[2].len != 8 * k || v[3].len != 8 * k || v[5].len != 8 * cap || v[6].len != 8 * cap) {
            PyErr_SetString(PyExc_ValueError, "row_intervals: x, r_lo, r_hi (K >= 2,) and lo, hi, row (cap,)");
        } else {
            const double *r = (const double *)v[0].buf, *x = (const double *)v[1].buf;
            const double *rlo = (const double *)v[2].buf, *rhi = (const double *)v[3].buf;
            double *lo = (double *)v[4].buf, *hi = (double *)v[5].buf, *row = (double *)v[6].buf;
            const Py_ssize_t n = k - 1;
            double *ta = malloc(sizeof(double) * 2 * (size_t)n);
            char *feas = malloc((size_t)n);
            if (ta == NULL || feas == NULL) {
                free(ta);
                free(feas);
                PyErr_NoMemory();
            } else {
                double *tb = ta + n;
                Py_ssize_t count = 0;
                Py_BEGIN_ALLOW_THREADS
                for (Py_ssize_t b = 0; b < nb; b++) {
                    const double rb = r[b];
                    for (Py_ssize_t s = 0; s < n; s++) {
                        double t0 = 0.0, t1 = 1.0;
                        double a = rlo[s], d = rlo[s + 1] - rlo[s];  /* need r_lo(t) <= r */
                        if (d > 0.0) t1 = nmin(t1, (rb - a) / d);
                        else if (d < 0.0) t0 = nmax(t0, (rb - a) / d);
                        else if (a > rb) t1 = -1.0;
                        a = rhi[s];
                        d = rhi[s + 1] - rhi[s];  /* need r_hi(t) >= r */
                        if (d < 0.0) t1 = nmin(t1, (rb - a) / d);
                        else if (d > 0.0) t0 = nmax(t0, (rb - a) / d);
                        else if (a < rb) t1 = -1.0;
                        ta[s] = t0;
                        tb[s] = t1;
                        feas[s] = t0 <= t1;
                    }
                    int open = 0;
                    double bmin = 0.0, bmax = 0.0;
                    for (Py_ssize_t s = 0; s < n; s++) {
                        if (!feas[s]) continue;
                        const double dx = x[s + 1] - x[s];
                        const double ba = clamp01((x[s] + ta[s] * dx) / rb);
                        const double bb = clamp01((x[s] + tb[s] * dx) / rb);
                        const double smin = nmin(ba, bb), smax = nmax(ba, bb);  /* sin beta */
                        if (open) {
                            bmin = nmin(bmin, smin);
                            bmax = nmax(bmax, smax);
                        } else {
                            open = 1;
                            bmin = smin;
                            bmax = smax;
                        }
                        int join = s + 1 < n && feas[s + 1] && tb[s] >= 1.0 && ta[s + 1] <= 0.0;
                        if (!join) {
                            if (count < cap) {
                                lo[count] = nmax(asin(bmin) - cone, 0.0);
                                hi[count] = nmin(asin(bmax) + cone, Py_MATH_PI);
                                row[count] = (double)b;
                            }
                            count++;
                            open = 0;
                        }
                    }
                }
                Py_END_ALLOW_THREADS
                free(ta);
                free(feas);
                result = PyLong_FromSsize_t(count);
            }
        }
    }
    release_all(v, got);
    return result;
}

/* ------------------------------------------------------------------ trilinear
 * trilinear(values, idx, out, cval): out[n] = values (I, J, K) interpolated linearly at the
 * fractional indices idx[n] (N, 3), cval where an index lies outside [0, len - 1] of its
 * axis (or is NaN): what scipy.ndimage.map_coordinates(values, idx.T, order=1,
 * mode="constant", cval=cval) gives (LesionField.distance, whose call stays the reference),
 * the same arithmetic in the same order: per axis the weights 1 - f and 1 - (1 - f) of the
 * fraction f, the eight corners summed from 0.0 with the last axis fastest, each value
 * multiplied by its three weights in axis order; at index len - 1 exactly the second corner
 * is the mirrored len - 2 (its weight 0). */
static PyObject *trilinear(PyObject *self, PyObject *args) {
    PyObject *oval, *oidx, *oout;
    double cval;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOd", &oval, &oidx, &oout, &cval)) return NULL;
    PyObject *objs[3] = {oval, oidx, oout};
    const char *names[3] = {"values", "idx", "out"};
    Py_buffer v[3];
    int got = get_all(objs, names, 3, 1u << 2, v);
    PyObject *result = NULL;
    if (got == 3) {
        Py_ssize_t n = v[2].len / 8;
        if (v[0].ndim != 3 || v[1].len != 24 * n) {
            PyErr_SetString(PyExc_ValueError, "trilinear: values must be 3-D, idx (N, 3) and out (N,)");
        } else {
            const double *val = (const double *)v[0].buf, *idx = (const double *)v[1].buf;
            double *out = (double *)v[2].buf;
            const Py_ssize_t len[3] = {v[0].shape[0], v[0].shape[1], v[0].shape[2]};
            const Py_ssize_t stride[3] = {len[1] * len[2], len[2], 1};
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t i = 0; i < n; i++) {
                double w[3][2];
                Py_ssize_t off[3][2];
                int inside = 1;
                for (int d = 0; d < 3; d++) {
                    const double c = idx[3 * i + d];
                    if (!(c >= 0.0 && c <= (double)(len[d] - 1))) { inside = 0; break; }
                    const double fl = floor(c);
                    const Py_ssize_t start = (Py_ssize_t)fl;
                    Py_ssize_t next = start + 1;
                    if (next >= len[d]) next = len[d] > 1 ? len[d] - 2 : 0;  /* mirrored */
                    const double f = c - fl;
                    w[d][0] = 1.0 - f;
                    w[d][1] = 1.0 - w[d][0];
                    off[d][0] = start * stride[d];
                    off[d][1] = next * stride[d];
                }
                if (!inside) { out[i] = cval; continue; }
                double t = 0.0;
                for (int a = 0; a < 2; a++)
                    for (int b = 0; b < 2; b++)
                        for (int c = 0; c < 2; c++) {
                            double coeff = val[off[0][a] + off[1][b] + off[2][c]];
                            coeff *= w[0][a];
                            coeff *= w[1][b];
                            coeff *= w[2][c];
                            t += coeff;
                        }
                out[i] = t;
            }
            Py_END_ALLOW_THREADS
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(v, got);
    return result;
}

/* ------------------------------------------------------------------ waypoint_keep
 * waypoint_keep(s, phi, vertex, step, azimuth, keep) -> count: sweep_path._waypoints' choice
 * of the fine samples to keep (its Python loop stays the reference): the first, every
 * sample i (0 < i < n - 1) that is a path vertex more than 1e-9 m of arc past the last kept
 * one, or whose next sample lies more than `step` of arc or `azimuth` of unwrapped azimuth
 * from the last kept one, and the last; their indices (as floats) in keep (n + 1,). */
static PyObject *waypoint_keep(PyObject *self, PyObject *args) {
    PyObject *os_, *ophi, *over, *okeep;
    double step, azimuth;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOddO", &os_, &ophi, &over, &step, &azimuth, &okeep)) return NULL;
    PyObject *objs[4] = {os_, ophi, over, okeep};
    const char *names[4] = {"s", "phi", "vertex", "keep"};
    Py_buffer v[4];
    int got = get_all(objs, names, 4, 1u << 3, v);
    PyObject *result = NULL;
    if (got == 4) {
        Py_ssize_t n = v[0].len / 8;
        if (n < 1 || v[1].len != 8 * n || v[2].len != 8 * n || v[3].len != 8 * (n + 1)) {
            PyErr_SetString(PyExc_ValueError, "waypoint_keep: s, phi, vertex (N >= 1,) and keep (N + 1,)");
        } else {
            const double *sv = (const double *)v[0].buf, *phi = (const double *)v[1].buf;
            const double *vert = (const double *)v[2].buf;
            double *keep = (double *)v[3].buf;
            Py_ssize_t count = 0;
            keep[count++] = 0.0;
            double last_s = sv[0], last_phi = phi[0];
            for (Py_ssize_t i = 1; i < n - 1; i++) {
                if ((vert[i] != 0.0 && sv[i] - last_s > 1e-9) || sv[i + 1] - last_s > step ||
                    fabs(phi[i + 1] - last_phi) > azimuth) {
                    keep[count++] = (double)i;
                    last_s = sv[i];
                    last_phi = phi[i];
                }
            }
            keep[count++] = (double)(n - 1);
            result = PyLong_FromSsize_t(count);
        }
    }
    release_all(v, got);
    return result;
}

/* ------------------------------------------------------------------ margin_table
 * margin_table(table, points, cell, z0, band, out, exact): sweep_lattice.MarginTable's
 * bilinear interpolation (its numpy expression stays the reference, the same arithmetic in
 * the same order): per hole-frame point (x, y, z), fi = hypot(x, y) / cell and fj = (z - z0)
 * / cell; inside the table (fi < nr - 1, 0 <= fj < nz - 1) out is the bilinear value of
 * table (nr, nz) at (fi, fj), and exact[n] = 1 where it is not inside or the value is not
 * at least band from 0 (NaN included): the caller computes those exactly. */
static PyObject *margin_table(PyObject *self, PyObject *args) {
    PyObject *otab, *opts, *oout, *oexact;
    double cell, z0, band;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOdddOO", &otab, &opts, &cell, &z0, &band, &oout, &oexact)) return NULL;
    PyObject *objs[4] = {otab, opts, oout, oexact};
    const char *names[4] = {"table", "points", "out", "exact"};
    Py_buffer v[4];
    int got = get_all(objs, names, 4, 1u << 2 | 1u << 3, v);
    PyObject *result = NULL;
    if (got == 4) {
        Py_ssize_t n = v[2].len / 8;
        if (v[0].ndim != 2 || v[1].len != 24 * n || v[3].len != 8 * n) {
            PyErr_SetString(PyExc_ValueError, "margin_table: table (NR, NZ), points (N, 3), out and exact (N,)");
        } else {
            const double *tab = (const double *)v[0].buf, *p = (const double *)v[1].buf;
            double *out = (double *)v[2].buf, *exact = (double *)v[3].buf;
            const Py_ssize_t nr = v[0].shape[0], nz = v[0].shape[1];
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t k = 0; k < n; k++) {
                const double fi = hypot(p[3 * k], p[3 * k + 1]) / cell;
                const double fj = (p[3 * k + 2] - z0) / cell;
                if (!(fi < (double)(nr - 1) && fj >= 0.0 && fj < (double)(nz - 1))) {
                    exact[k] = 1.0;
                    continue;
                }
                const Py_ssize_t i = (Py_ssize_t)fi, j = (Py_ssize_t)fj;
                const double u = fi - (double)i, w = fj - (double)j;
                const double *t0 = tab + i * nz + j, *t1 = t0 + nz;
                const double val = (1 - u) * (1 - w) * t0[0] + u * (1 - w) * t1[0] + (1 - u) * w * t0[1]
                                   + u * w * t1[1];
                out[k] = val;
                exact[k] = fabs(val) >= band ? 0.0 : 1.0;
            }
            Py_END_ALLOW_THREADS
            result = Py_None;
            Py_INCREF(result);
        }
    }
    release_all(v, got);
    return result;
}

static PyMethodDef methods[] = {
    {"first_contact", first_contact, METH_VARARGS,
     "first_contact(out, a, b, ta, tb, spacing, radius): lower out to each voxel centre's first "
     "contact time with the pieces a -> b (scaled index coordinates)."},
    {"cable_path", cable_path, METH_VARARGS,
     "cable_path(score, cables, out, start, smooth) -> last cable: choose_cables' row loop."},
    {"arm_path", arm_path, METH_VARARGS,
     "arm_path(poses, seed, out, d, a, ca, sa, q_min, q_max, max_step) -> (status, index, joint)."},
    {"reach_margin", reach_margin, METH_VARARGS,
     "reach_margin(rho, theta, xb, zb, out, min_depth, max_depth, cone_left, m_insertion): the largest "
     "margin over the cables of every point."},
    {"cable_scores", cable_scores, METH_VARARGS,
     "cable_scores(rho, theta, xb, zb, bias, score, min_depth, max_depth, cone_left, m_insertion, cone, "
     "scale_s): choose_cables' score of every point and cable."},
    {"grid_astar", grid_astar, METH_VARARGS,
     "grid_astar(ok, start, goal, budget) -> (status, cells): Linker._astar's search (0 found, 1 none, "
     "2 budget)."},
    {"row_intervals", row_intervals, METH_VARARGS,
     "row_intervals(r, x, r_lo, r_hi, cone, lo, hi, row) -> count: the tip workspace's phi intervals "
     "of every row (before merging)."},
    {"trilinear", trilinear, METH_VARARGS,
     "trilinear(values, idx, out, cval): map_coordinates(values, idx.T, order=1, mode='constant', cval=cval)."},
    {"waypoint_keep", waypoint_keep, METH_VARARGS,
     "waypoint_keep(s, phi, vertex, step, azimuth, keep) -> count: sweep_path._waypoints' kept samples."},
    {"margin_table", margin_table, METH_VARARGS,
     "margin_table(table, points, cell, z0, band, out, exact): MarginTable's bilinear values and where "
     "they must be computed exactly."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "rcmsnake.planning._sweep",
    "The sweep planner's inner loops (see rcmsnake.planning.sweep_field, throughhole, sweep_ik).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__sweep(void) { return PyModule_Create(&module_def); }
