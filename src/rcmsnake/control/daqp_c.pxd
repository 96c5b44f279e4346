# The kernel's view of daqp_c.h (DAQP's C API behind one array-in/array-out call).
cdef extern from "daqp_c.h":
    const char *rcm_daqp_version
    int rcm_daqp_solve(double *H, double *f, double *A, double *bu, double *bl, int *sense,
                       int n, int mA, double primal_tol, double *x, double *lam, int *iter) nogil
