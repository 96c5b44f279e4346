/* Collision-aware reach's inner loop in C: CollisionSearch.free_tips
 * (rcmsnake/planning/collision_search.py), whose Python path stays the reference.
 *
 * free_tips(out, q, tx, tz, body, clearance, order, shaft_frac, table, field, to_index,
 *           params, counts) sets out[n] = 1 when some configuration of tip q[n]'s family
 * (the cables of the table whose depth lies in the window and whose cone meets the tilt
 * limit, at most `cables_per_tip` of them evenly spread, each with its gamma interval
 * sampled) keeps every body sample and every shaft ball at its clearance in the free
 * space's distance field. The formulas, the cable picks, the gamma samples and the frame
 * are those of CollisionSearch._families and _free, term for term, so the two paths agree
 * to rounding; the C loop only stops early: at a tip's first free configuration and at a
 * configuration's first sample short of its clearance (the Python path tests them in
 * vectorised stages). The clearance is FreeSpace.clearance: the field interpolated
 * trilinearly (-1 beyond the grid, a point less than a cell outside takes the border
 * cells' values), raised to the drilled channel's exact clearance inside the channel.
 *
 *   out (N,) uint8; q (N, 3) hole-frame tips; tx, tz (J,) tips of the cable table in the
 *   snake-base frame; body (J, K, 3) clearance samples (mirrored: bending towards +x);
 *   clearance (K,) each sample's required clearance; order (K,) int64 the samples' test
 *   order; shaft_frac (S,) the shaft balls' positions (1: snake base, 0: cup face);
 *   table (P, A) uint8 the free shaft directions at the minimum depth (tilt x azimuth);
 *   field (nx, ny, nz) the signed distance field; to_index (3, 4) hole frame -> field index;
 *   params (min_depth, max_depth, psi_max, gamma_step, face, shaft_radius, channel_depth
 *   (NaN: no channel), channel_radius, psi_step, az_step); counts (cables_per_tip, max_gammas).
 *
 * clearance(out, points, field, to_index, (channel_depth, channel_radius)) is the same
 * FreeSpace.clearance on its own, for many points (the search's shaft directions).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    const double *field;
    Py_ssize_t n[3];
    double m[12];
    int channel;
    double z_ch, r_ch;
} Field;

typedef struct {
    double min_depth, max_depth, psi_max, gamma_step, face, shaft_radius, psi_step, az_step;
    Py_ssize_t cables_per_tip, max_gammas;
} Params;

static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* FreeSpace.clearance of one hole-frame point (freespace.py: _trilinear and the channel). */
static double clearance(const Field *f, const double *p) {
    const double *m = f->m;
    double idx[3];
    for (int a = 0; a < 3; a++) idx[a] = p[0] * m[4 * a] + p[1] * m[4 * a + 1] + p[2] * m[4 * a + 2] + m[4 * a + 3];
    double out = -1.0;
    int inside = 1;
    Py_ssize_t i0[3];
    double fr[3];
    for (int a = 0; a < 3; a++) {
        double fl = floor(idx[a]);
        if (!(fl >= -1.0 && fl < (double)f->n[a])) { inside = 0; break; }
        Py_ssize_t i = (Py_ssize_t)fl;
        if (i < 0) i = 0;
        if (i > f->n[a] - 2) i = f->n[a] - 2;
        i0[a] = i;
        fr[a] = clip(idx[a] - (double)i, 0.0, 1.0);
    }
    if (inside) {
        const Py_ssize_t s0 = f->n[1] * f->n[2], s1 = f->n[2];
        const double *v = f->field + i0[0] * s0 + i0[1] * s1 + i0[2];
        const double fx = fr[0], fy = fr[1], fz = fr[2];
        double c00 = v[0] * (1 - fz) + v[1] * fz;
        double c01 = v[s1] * (1 - fz) + v[s1 + 1] * fz;
        double c10 = v[s0] * (1 - fz) + v[s0 + 1] * fz;
        double c11 = v[s0 + s1] * (1 - fz) + v[s0 + s1 + 1] * fz;
        out = (c00 * (1 - fy) + c01 * fy) * (1 - fx) + (c10 * (1 - fy) + c11 * fy) * fx;
    }
    if (f->channel) {
        double rho = sqrt(p[0] * p[0] + p[1] * p[1]);
        double a = f->r_ch - rho, b = f->z_ch - p[2];
        double ch = a < b ? a : b;
        if (ch > out) out = ch;
    }
    return out;
}

/* CollisionSearch._free of one configuration: cable row j, depth d, shaft u, bending e. */
static int config_free(const Field *f, const Params *pr, const double *body, const double *need,
                       const long long *order, Py_ssize_t k, const double *frac, Py_ssize_t ns,
                       double d, const double *u, const double *e) {
    const double v[3] = {u[1] * e[2] - u[2] * e[1], u[2] * e[0] - u[0] * e[2], u[0] * e[1] - u[1] * e[0]};
    double p[3];
    for (Py_ssize_t t = 0; t < k; t++) {
        const Py_ssize_t g = (Py_ssize_t)order[t];
        const double *b = body + 3 * g;
        const double h = d + b[2];
        for (int a = 0; a < 3; a++) p[a] = h * u[a] + b[0] * e[a] + b[1] * v[a];
        if (!(clearance(f, p) >= need[g])) return 0;
    }
    /* The shaft: every sixth ball first (they fail most), then the others. */
    for (int pass = 0; pass < 2; pass++) {
        for (Py_ssize_t i = 0; i < ns; i++) {
            if ((i % 6 == 0) != (pass == 0)) continue;
            const double s = pr->face + (d - pr->face) * frac[i];
            for (int a = 0; a < 3; a++) p[a] = s * u[a];
            if (!(clearance(f, p) >= pr->shaft_radius)) return 0;
        }
    }
    return 1;
}

/* CollisionSearch._families and _free of one tip: 1 when a configuration is free. */
static int tip_free(const Field *f, const Params *pr, const double *qv, const double *tx, const double *tz,
                    Py_ssize_t nj, const double *body, const double *need, const long long *order, Py_ssize_t k,
                    const double *frac, Py_ssize_t ns, const unsigned char *table, Py_ssize_t np_, Py_ssize_t na,
                    Py_ssize_t *adm) {
    const double r = sqrt(qv[0] * qv[0] + qv[1] * qv[1] + qv[2] * qv[2]);
    const double rr = r > 1e-12 ? r : 1e-12;
    const double q[3] = {qv[0] / rr, qv[1] / rr, qv[2] / rr};
    const double cos_t = clip(q[2], -1.0, 1.0);
    const double s2 = 1.0 - cos_t * cos_t;
    const double sin_t = sqrt(s2 > 0.0 ? s2 : 0.0);
    const double theta_q = acos(cos_t);
    /* The admissible cables, in table order. */
    Py_ssize_t n = 0;
    for (Py_ssize_t j = 0; j < nj; j++) {
        const double ax = fabs(tx[j]);
        const double q2 = r * r - ax * ax;
        if (!(q2 > 0.0)) continue;
        const double d = sqrt(q2) - tz[j];
        if (!(d >= pr->min_depth && d <= pr->max_depth)) continue;
        const double beta_p = asin(clip(ax / r, 0.0, 1.0));
        if (!(fabs(theta_q - beta_p) <= pr->psi_max + 1e-12)) continue;
        adm[n++] = j;
    }
    if (n == 0) return 0;
    /* The frame about q: a towards the axis (any normal on the axis itself), b = q^ x a. */
    double a[3] = {0.0 - q[2] * q[0], 0.0 - q[2] * q[1], 1.0 - q[2] * q[2]};
    double nrm = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    if (nrm > 1e-9) {
        double dn = nrm > 1e-12 ? nrm : 1e-12;
        for (int i = 0; i < 3; i++) a[i] /= dn;
    } else {
        a[0] = -q[2]; a[1] = 0.0; a[2] = q[0];  /* q x (0, 1, 0) */
    }
    nrm = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    for (int i = 0; i < 3; i++) a[i] /= nrm;
    const double b[3] = {q[1] * a[2] - q[2] * a[1], q[2] * a[0] - q[0] * a[2], q[0] * a[1] - q[1] * a[0]};
    const Py_ssize_t take = n < pr->cables_per_tip ? n : pr->cables_per_tip;
    const double cpsi = cos(pr->psi_max);
    for (Py_ssize_t rank = 0; rank < n; rank++) {
        if (rank > 0 && (rank * take) / n == ((rank - 1) * take) / n) continue;  /* evenly spread picks */
        const Py_ssize_t j = adm[rank];
        const double ax = fabs(tx[j]);
        const double d = sqrt(r * r - ax * ax) - tz[j];
        const double sb = ax / r;
        const double bb = asin(clip(sb, 0.0, 1.0));
        const double c2 = 1.0 - sb * sb;
        const double cb = sqrt(c2 > 0.0 ? c2 : 0.0);
        const double den = sb * sin_t;
        const double gm = den > 1e-12 ? acos(clip((cpsi - cb * cos_t) / den, -1.0, 1.0)) : M_PI;
        const double reach_far = d * sin(bb) + fabs(tx[j]) + 1e-3;
        Py_ssize_t ng = (Py_ssize_t)ceil(2 * gm * reach_far / pr->gamma_step) + 1;
        if (ng < 1) ng = 1;
        if (ng > pr->max_gammas) ng = pr->max_gammas;
        if (gm < 1e-12) ng = 1;
        const int full = gm >= M_PI - 1e-12;
        const double sbv = sin(bb), cbv = cos(bb);
        const double *bj = body + 3 * k * j;
        for (Py_ssize_t kk = 0; kk < ng; kk++) {
            const double fr = ng > 1 ? (double)kk / (double)(ng - 1) : 0.5;
            const double gamma = full ? 2 * M_PI * (double)kk / (double)ng : -gm + 2 * gm * fr;
            const double cg = cos(gamma), sg = sin(gamma);
            double u[3], e[3];
            for (int i = 0; i < 3; i++) {
                const double w = cg * a[i] + sg * b[i];
                u[i] = cbv * q[i] + sbv * w;
                e[i] = sbv * q[i] - cbv * w;
            }
            /* Shaft directions not free at the minimum depth are dropped. */
            const double psi = acos(clip(u[2], -1.0, 1.0));
            if (!isfinite(psi)) continue;
            Py_ssize_t ti = (Py_ssize_t)rint(psi / pr->psi_step);
            if (ti > np_ - 1) ti = np_ - 1;
            Py_ssize_t tj = (Py_ssize_t)rint(atan2(u[1], u[0]) / pr->az_step) % na;
            if (tj < 0) tj += na;
            if (!table[ti * na + tj]) continue;
            if (config_free(f, pr, bj, need, order, k, frac, ns, d, u, e)) return 1;
        }
    }
    return 0;
}

static int get(PyObject *obj, Py_buffer *view, const char *fmt, Py_ssize_t itemsize, int writable,
               const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->itemsize != itemsize || view->format == NULL || view->format[0] == '\0'
        || strchr(fmt, view->format[0]) == NULL || view->format[1] != '\0') {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous array of format %s", name, fmt);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *free_tips(PyObject *self, PyObject *args) {
    PyObject *obj[11];
    double par[10];
    Py_ssize_t cpt, mg;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOO(dddddddddd)(nn)", &obj[0], &obj[1], &obj[2], &obj[3], &obj[4],
                          &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &par[0], &par[1], &par[2],
                          &par[3], &par[4], &par[5], &par[6], &par[7], &par[8], &par[9], &cpt, &mg))
        return NULL;
    static const char *names[11] = {"out", "q", "tx", "tz", "body", "clearance", "order", "shaft_frac",
                                    "table", "field", "to_index"};
    static const char *fmts[11] = {"B", "d", "d", "d", "d", "d", "lq", "d", "B", "d", "d"};
    static const Py_ssize_t sizes[11] = {1, 8, 8, 8, 8, 8, 8, 8, 1, 8, 8};
    Py_buffer v[11];
    int got = 0;
    PyObject *result = NULL;
    for (; got < 11; got++)
        if (get(obj[got], &v[got], fmts[got], sizes[got], got == 0, names[got]) < 0) goto done;
    const Py_ssize_t n = v[0].len, nj = v[2].len / 8, k = v[5].len / 8, ns = v[7].len / 8;
    if (v[1].len != 24 * n || v[3].len != 8 * nj || v[4].len != 24 * nj * k || v[6].len != 8 * k
        || v[8].ndim != 2 || v[9].ndim != 3 || v[10].len != 12 * 8) {
        PyErr_SetString(PyExc_ValueError, "free_tips: array shapes do not agree");
        goto done;
    }
    if (v[9].shape[0] < 2 || v[9].shape[1] < 2 || v[9].shape[2] < 2 || v[8].shape[0] < 1 || v[8].shape[1] < 1
        || !(par[8] > 0.0) || !(par[9] > 0.0) || !(par[3] > 0.0) || cpt < 1 || mg < 1) {
        PyErr_SetString(PyExc_ValueError, "free_tips: bad field, table or parameters");
        goto done;
    }
    const long long *order = (const long long *)v[6].buf;
    for (Py_ssize_t t = 0; t < k; t++) {
        if (order[t] < 0 || order[t] >= k) {
            PyErr_SetString(PyExc_ValueError, "free_tips: order out of range");
            goto done;
        }
    }
    Field f;
    f.field = (const double *)v[9].buf;
    for (int a = 0; a < 3; a++) f.n[a] = v[9].shape[a];
    memcpy(f.m, v[10].buf, sizeof(f.m));
    f.channel = !isnan(par[6]);
    f.z_ch = par[6];
    f.r_ch = par[7];
    Params pr = {par[0], par[1], par[2], par[3], par[4], par[5], par[8], par[9], cpt, mg};
    Py_ssize_t *adm = (Py_ssize_t *)malloc(sizeof(Py_ssize_t) * (size_t)(nj > 0 ? nj : 1));
    if (adm == NULL) { PyErr_NoMemory(); goto done; }
    unsigned char *out = (unsigned char *)v[0].buf;
    const double *q = (const double *)v[1].buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++)
        out[i] = (unsigned char)tip_free(&f, &pr, q + 3 * i, (const double *)v[2].buf, (const double *)v[3].buf,
                                         nj, (const double *)v[4].buf, (const double *)v[5].buf, order, k,
                                         (const double *)v[7].buf, ns, (const unsigned char *)v[8].buf,
                                         v[8].shape[0], v[8].shape[1], adm);
    Py_END_ALLOW_THREADS
    free(adm);
    Py_INCREF(Py_None);
    result = Py_None;
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&v[i]);
    return result;
}

/* clearance(out, points, field, to_index, (channel_depth, channel_radius)): FreeSpace.clearance
 * of hole-frame points (N, 3) into out (N,) (channel_depth NaN: no channel). */
static PyObject *field_clearance(PyObject *self, PyObject *args) {
    PyObject *obj[4];
    double z_ch, r_ch;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOO(dd)", &obj[0], &obj[1], &obj[2], &obj[3], &z_ch, &r_ch)) return NULL;
    static const char *names[4] = {"out", "points", "field", "to_index"};
    Py_buffer v[4];
    int got = 0;
    PyObject *result = NULL;
    for (; got < 4; got++)
        if (get(obj[got], &v[got], "d", 8, got == 0, names[got]) < 0) goto done;
    const Py_ssize_t n = v[0].len / 8;
    if (v[1].len != 24 * n || v[2].ndim != 3 || v[3].len != 12 * 8 || v[2].shape[0] < 2 || v[2].shape[1] < 2
        || v[2].shape[2] < 2) {
        PyErr_SetString(PyExc_ValueError, "clearance: out (N,), points (N, 3), a 3-D field (>= 2 per axis), "
                                          "to_index (3, 4)");
        goto done;
    }
    Field f;
    f.field = (const double *)v[2].buf;
    for (int a = 0; a < 3; a++) f.n[a] = v[2].shape[a];
    memcpy(f.m, v[3].buf, sizeof(f.m));
    f.channel = !isnan(z_ch);
    f.z_ch = z_ch;
    f.r_ch = r_ch;
    double *out = (double *)v[0].buf;
    const double *p = (const double *)v[1].buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) out[i] = clearance(&f, p + 3 * i);
    Py_END_ALLOW_THREADS
    Py_INCREF(Py_None);
    result = Py_None;
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&v[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"clearance", field_clearance, METH_VARARGS,
     "clearance(out, points, field, to_index, (channel_depth, channel_radius)): FreeSpace.clearance"},
    {"free_tips", free_tips, METH_VARARGS,
     "free_tips(out, q, tx, tz, body, clearance, order, shaft_frac, table, field, to_index, params, counts)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_collision",
                                    "Collision-aware reach's inner loop (collision_search.py).", -1, methods};

PyMODINIT_FUNC PyInit__collision(void) { return PyModule_Create(&module); }
