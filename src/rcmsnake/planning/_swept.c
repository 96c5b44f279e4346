/* The swept volume's inner loop in C: when each voxel centre first comes within a radius
 * of a timed polyline (rcmsnake/planning/sweep_field.py, swept_volume).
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

static PyMethodDef methods[] = {
    {"first_contact", first_contact, METH_VARARGS,
     "first_contact(out, a, b, ta, tb, spacing, radius): lower out to each voxel centre's first "
     "contact time with the pieces a -> b (scaled index coordinates)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "rcmsnake.planning._swept",
    "The swept volume's inner loop (see rcmsnake.planning.sweep_field.swept_volume).", -1, methods,
};

PyMODINIT_FUNC PyInit__swept(void) { return PyModule_Create(&module_def); }
