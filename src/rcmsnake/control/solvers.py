"""QP backends for the per-step problem ``min 1/2 x'Px + c'x  s.t.  Gx <= h, lb <= x <= ub``.

``"daqp"`` (the default) calls the DAQP dual active-set solver directly: its C API compiled
into :mod:`rcmsnake.control.kernel` where the build put it there (the code the compiled
step calls, so both paths run one DAQP build), else daqp's own Python binding;
every other name (``"quadprog"``, ``"osqp"``, ..., or ``"qpsolvers:daqp"`` to route DAQP
through qpsolvers too) goes through :func:`qpsolvers.solve_qp`. The direct call solves the
same problem with the same solver and skips qpsolvers' per-call conversions and checks,
about half of the solve time at this problem size (see ``benchmarks/``).
"""

from __future__ import annotations

import functools
import importlib.metadata
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SolverError

__all__ = ["QPSolution", "available_solvers", "get_solver"]

_INF = 1e30  # DAQP's "no bound"
_FAR = 1e6  # a bound no step comes near (dq is in rad and m)
# DAQP's default primal tolerance (1e-6) is a micrometre here: rows are in metres, and a
# pull-back row asks for micrometres. 1e-10 keeps constraint violations below 0.1 nm.
_DAQP_PRIMAL_TOL = 1e-10


@dataclass(frozen=True, eq=False)
class QPSolution:
    """What a backend returned.

    Attributes:
        x: The minimiser, or None when no solution was found.
        found: True when the backend reports an optimal solution.
        status: Short backend status text ("optimal", "infeasible", ...).
        solve_time: Wall time of the backend call [s].
        working: The final working set as DAQP's sense bits (7 + m: the step bounds, then
            the rows; 1 upper, 3 lower, 0 inactive), where the backend tells it (the
            controller's own "daqp"); None otherwise. The next step's warm start.
    """

    x: np.ndarray | None
    found: bool
    status: str
    solve_time: float
    working: np.ndarray | None = None


Backend = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], QPSolution]

_DAQP_STATUS = {
    1: "optimal", 2: "optimal (soft)", -1: "infeasible", -2: "cycling", -3: "unbounded",
    -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial working set",
}


@functools.cache
def daqp_c() -> tuple[Callable[..., tuple] | None, str]:
    """(the kernel's DAQP C call, ``"C <version>"``), or (None, ``"python (<why>)"``): the
    daqp release compiled into the kernel must be the installed one (the Python binding's),
    else the binding is called."""
    from . import kernel

    built = kernel.daqp_c_version()
    if not built:
        return None, ("python (the kernel is not compiled)" if not kernel.COMPILED
                      else "python (built without DAQP's C sources)")
    try:
        installed = importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        installed = "(none)"
    if installed != built:
        return None, f"python (DAQP {built} compiled in, daqp {installed} installed)"
    return kernel.daqp_solve, f"C {built}"


def _daqp_direct() -> Backend:
    try:
        import daqp
    except ImportError as err:  # pragma: no cover - daqp is a core dependency
        raise SolverError("the daqp backend is not installed: run `pip install daqp`") from err
    from . import kernel

    c_solve = daqp_c()[0]

    def solve(P, c, G, h, lb, ub, start=None) -> QPSolution:
        # DAQP takes simple bounds as the first n entries of bupper/blower.
        bu = np.concatenate([np.where(np.isfinite(ub), ub, _INF), h])
        bl = np.concatenate([np.where(np.isfinite(lb), lb, -_INF), np.full(h.shape[0], -_INF)])
        t0 = time.perf_counter()
        try:  # its rows screened and warm started, as the compiled step solves
            x, flag, working, _ = kernel.daqp_solve_rows(P, c, G, bu, bl, _DAQP_PRIMAL_TOL,
                                                         None if c_solve is not None else daqp.solve,
                                                         start)
        except Exception as err:  # both raise on malformed input
            raise SolverError(f"daqp failed: {err}") from err
        dt = time.perf_counter() - t0
        found = flag in (1, 2)
        return QPSolution(np.asarray(x, dtype=float) if found else None, found,
                          _DAQP_STATUS.get(flag, f"exitflag {flag}"), dt,
                          working if found else None)

    return solve


def _via_qpsolvers(name: str) -> Backend:
    import qpsolvers

    settings: dict[str, Any] = {"primal_tol": _DAQP_PRIMAL_TOL} if name == "daqp" else {}
    if name not in qpsolvers.available_solvers:
        raise SolverError(
            f"QP backend {name!r} is not installed (available: "
            f"{', '.join(qpsolvers.available_solvers) or 'none'}); install it with "
            f"`pip install qpsolvers[{name}]`"
        )

    def solve(P, c, G, h, lb, ub) -> QPSolution:
        # Infinite bounds become far finite ones: some backends turn bounds into rows.
        lb = np.where(np.isfinite(lb), lb, -_FAR)
        ub = np.where(np.isfinite(ub), ub, _FAR)
        t0 = time.perf_counter()
        try:
            x = qpsolvers.solve_qp(P, c, G if G.shape[0] else None, h if h.shape[0] else None,
                                   lb=lb, ub=ub, solver=name, **settings)
        except Exception as err:  # qpsolvers wraps backend errors in its own types
            raise SolverError(f"{name} failed: {err}") from err
        dt = time.perf_counter() - t0
        if x is None:
            return QPSolution(None, False, "no solution (infeasible or failed)", dt)
        return QPSolution(np.asarray(x, dtype=float), True, "optimal", dt)

    return solve


def available_solvers() -> list[str]:
    """Names :func:`get_solver` accepts on this machine."""
    import qpsolvers

    names = [f"qpsolvers:{s}" if s == "daqp" else s for s in qpsolvers.available_solvers]
    try:
        import daqp  # noqa: F401
    except ImportError:  # pragma: no cover - daqp is a core dependency
        return names
    return ["daqp"] + names


def get_solver(name: str) -> Backend:
    """The backend called ``name`` ("daqp", "qpsolvers:daqp", "quadprog", ...)."""
    if not isinstance(name, str):
        raise SolverError(f"solver name must be a string, got {name!r}")
    if name == "daqp":
        return _daqp_direct()
    return _via_qpsolvers(name.removeprefix("qpsolvers:"))
