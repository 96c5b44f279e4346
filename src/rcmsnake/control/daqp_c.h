/* The compiled step's DAQP call through DAQP's own C API (its api.h and types.h).
 *
 * setup.py compiles DAQP's C sources (from the sdist of the daqp release the package runs
 * with, never kept in this repository) into the kernel extension and defines
 * RCMSNAKE_DAQP_VERSION to that release; rcm_daqp_solve then runs daqp_quadprog exactly as
 * daqp's Python binding (daqp.solve) runs it for the Python path: the same problem, the
 * default settings but primal_tol, the same start (the working set marked in sense: the
 * step's warm start). Without DAQP's sources the kernel is built with the stub below,
 * rcm_daqp_version is "" and the step calls daqp.solve instead.
 */
#ifndef RCMSNAKE_DAQP_C_H
#define RCMSNAKE_DAQP_C_H

#ifdef RCMSNAKE_DAQP_VERSION
#include <string.h>

#include "api.h"

static const char *rcm_daqp_version = RCMSNAKE_DAQP_VERSION;

/* min 1/2 x'Hx + f'x  s.t.  bl[:n] <= x <= bu[:n],  bl[n:] <= A x <= bu[n:]  (A: mA x n,
 * row-major; n + mA bounds; sense: n + mA of DAQP's sense bits, 0 for a plain inequality,
 * DAQP_ACTIVE (1, + DAQP_LOWER: 3) for one DAQP's working set starts with). Writes x (n)
 * and, unless lam is NULL, the multipliers (n + mA: DAQP's lam, 0 off its final working
 * set), adds DAQP's iterations to *iter unless it is NULL, and returns DAQP's exit flag
 * (1, 2: solved). */
static int rcm_daqp_solve(double *H, double *f, double *A, double *bu, double *bl,
                          int *sense, int n, int mA, double primal_tol, double *x,
                          double *lam, int *iter)
{
    DAQPProblem qp;
    DAQPSettings settings;
    DAQPResult res;
    /* fields a later DAQP release may add start zeroed (NULL, 0), as its own binding leaves them */
    memset(&qp, 0, sizeof qp);
    memset(&res, 0, sizeof res);
    qp.n = n;
    qp.m = n + mA;
    qp.ms = n;
    qp.H = H;
    qp.f = f;
    qp.A = mA ? A : NULL;
    qp.bupper = bu;
    qp.blower = bl;
    qp.sense = sense;
    qp.break_points = NULL;
    qp.nh = 0;
    qp.problem_type = 0;
    daqp_default_settings(&settings);
    settings.primal_tol = primal_tol;
    res.x = x;
    res.lam = lam; /* their signs: the working set the next step starts from */
    res.fval = 0;
    res.soft_slack = 0;
    res.exitflag = 0;
    res.iter = 0;
    res.nodes = 0;
    res.solve_time = 0;
    res.setup_time = 0;
    daqp_quadprog(&res, &qp, &settings);
    if (iter != NULL)
        *iter += res.iter;
    return res.exitflag;
}
#else
static const char *rcm_daqp_version = "";

static int rcm_daqp_solve(double *H, double *f, double *A, double *bu, double *bl,
                          int *sense, int n, int mA, double primal_tol, double *x,
                          double *lam, int *iter)
{
    (void)H; (void)f; (void)A; (void)bu; (void)bl; (void)sense; (void)n; (void)mA;
    (void)primal_tol; (void)x; (void)lam; (void)iter;
    return -1000; /* never called: the step calls daqp.solve where rcm_daqp_version is "" */
}
#endif

#endif /* RCMSNAKE_DAQP_C_H */
