"""The compiled control step: :meth:`Controller.step` fused in C for the built-in set-ups.

The C extension ``rcmsnake.control._compiled`` (built at install; see ``setup.py``) runs a
whole step -- kinematics, the rows and boxes of the built-in fixtures, the objective with
the shaft-centring task, one DAQP solve and the exact check with its halvings -- on buffers
allocated once, with the same formulas as the Python path. A controller packs its robot,
fixtures, tasks and settings into a kernel on its first step (:func:`pack`) and again after
:meth:`Controller.update` or an assigned backend; those parameters are immutable values
(:mod:`rcmsnake._frozen`), so nothing else can change them behind the kernel.

What it covers: a :class:`~rcmsnake.kinematics.robot.CoupledRobot` of a 6-joint
:class:`~rcmsnake.kinematics.arm.DHArm` and an :class:`~rcmsnake.kinematics.sdm.SDMModel`
or :class:`~rcmsnake.kinematics.sdm.ConstantCurvatureSDM`; the fixtures
:class:`VirtualRCM`, :class:`InsertionLimits`, :class:`CableLimits`,
:class:`JointPositionLimits`, :class:`JointVelocityLimits`, :class:`ShaftConeFixture` and
:class:`PlaneFixture`; :class:`TipPositionTask`, :class:`ShaftCenteringTask` and
:class:`PostureTask` (its target read at each step); the
``"daqp"`` backend as the controller made it; ``q``, ``target`` and ``tip`` as native-endian,
aligned, C-contiguous float64 arrays or states. Anything else -- a custom fixture, task or
SDM, another or a replaced backend, another array layout -- runs on the Python path
(:attr:`Controller.fast_path` says why for a set-up).
Within a covered set-up, a step that leaves the common case -- a violated fixture
(recovery), boxes that do not intersect, non-finite rows, a solver failure, halvings
exhausted, invalid input, another thread inside the same kernel -- is handed to the Python
path, which also names conflicts and raises the errors.

Agreement with the Python path: the kinematics (:class:`KernelState`) bit for bit, for both
SDM models (the same scalar formulas and libm calls); rows, objective and margins bit for
bit while :func:`formulas_exact` (numpy's product rounding reproduced), else to rounding;
``dq`` to 1e-12 always (``tests/test_fast_path.py``, ``tests/test_compiled_hardening.py``).
A compiled step returns a :class:`CompiledStepResult` whose ``problem`` is built on first
access from copies of the step's inputs and the controller as it was at the step; it
pickles and copies as a plain :class:`StepResult`.

DAQP is called through its documented C API (``daqp_quadprog`` with the ``DAQPProblem``,
``DAQPResult`` and ``DAQPSettings`` structs), found in the installed ``daqp`` module and
checked at first use against ``daqp.solve`` on probe problems: the same answers, bit for
bit, or the kernel calls ``daqp.solve`` through Python instead (a little slower, the same
results). A daqp release not in :data:`_CHECKED_RELEASES` is probed first in a child
interpreter, once per install (the verdict is cached in the user cache), so a changed
struct layout cannot crash the caller; where no interpreter can be trusted (frozen or
embedded Python) there is no probe and the kernel uses ``daqp.solve``.

``RCMSNAKE_FAST=0`` in the environment (or :func:`set_enabled`) runs every step on the
Python path.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import fields
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np

from ..kinematics.arm import DHArm
from ..kinematics.robot import CABLE_READING_SLACK, CoupledRobot, RobotState
from ..kinematics.sdm import CABLE_TOLERANCE, ConstantCurvatureSDM, SDMModel
from . import controller as _controller
from .controller import EXACT_TOLERANCE, StepResult, StepStatus
from .fixtures import (
    CableLimits,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    PlaneFixture,
    ShaftConeFixture,
    VirtualRCM,
)
from .tasks import PostureTask, ShaftCenteringTask, TipPositionTask

try:
    from . import _compiled  # type: ignore[attr-defined]  # a C extension, no stub: Any
except ImportError:  # built without a C compiler: every step runs on the Python path
    _compiled = None

__all__ = ["CompiledStepResult", "KernelState", "available", "clip", "csv_block", "daqp_mode", "enabled",
           "formulas_exact", "geometry", "pack", "set_enabled", "state_function"]

_enabled = os.environ.get("RCMSNAKE_FAST", "1").strip() != "0"

# The fixtures the kernel implements, by exact type (a subclass may change a margin), and
# the kernel's code for each packed kind (the FX_* enum of _compiled.c).
_FIXTURES = (VirtualRCM, InsertionLimits, CableLimits, JointPositionLimits, JointVelocityLimits,
             ShaftConeFixture, PlaneFixture)
_KINDS = {"rcm": 1, "insertion": 2, "cable": 3, "joint_position": 4, "joint_velocity": 5,
          "cone": 6, "plane_tip": 7, "plane_snake_base": 8}
_PRIMAL_TOL = 1e-10  # solvers._DAQP_PRIMAL_TOL: the Python path's DAQP setting
_MAX_HALVINGS_MESSAGES = 64


def available() -> bool:
    """True when the compiled extension is installed."""
    return _compiled is not None


def enabled() -> bool:
    """True unless the compiled step was switched off (``RCMSNAKE_FAST=0``, :func:`set_enabled`)."""
    return _enabled


def set_enabled(flag: bool) -> None:
    """Switch the compiled step on or off for every controller (from its next step)."""
    global _enabled
    _enabled = bool(flag)
    _controller._SWITCH[0] += 1  # every controller re-packs before its next step


class KernelState(RobotState):
    """A :class:`RobotState` computed by the compiled step.

    Its quantities are the kernel's; each array is built on first access and read-only.
    The exact margins of the step that made it are kept, like the Python path's cache.
    """

    __slots__ = ("_kin",)
    _kin: Any  # the extension's kinematics object (set by the compiled step, not in Python)

    q = property(attrgetter("_kin.q"))
    arm_jacobian = property(attrgetter("_kin.arm_jacobian"))
    axis_point = property(attrgetter("_kin.axis_point"))
    axis = property(attrgetter("_kin.axis"))
    snake_base = property(attrgetter("_kin.snake_base"))
    tip = property(attrgetter("_kin.tip"))
    tip_jacobian = property(attrgetter("_kin.tip_jacobian"))
    _rot = property(attrgetter("_kin.rot"))
    _cols = property(attrgetter("_kin.cols"))

    def __init__(self, *args: object, **kwargs: object) -> None:
        raise TypeError("KernelState is made by the compiled step; use CoupledRobot.state(q)")

    def cached_margins(self, fixtures: tuple) -> tuple[float, ...] | None:
        own = RobotState.cached_margins(self, fixtures)
        if own is not None:
            return own
        kin = self._kin
        return kin.margins if kin.fixtures is fixtures else None

    def __reduce__(self):
        # Pickled (and copied) as a plain RobotState holding the same quantities.
        return (_plain_state, tuple(getattr(self, name).copy() for name in _STATE_ARRAYS)
                + (list(self._rot), [tuple(c) for c in self._cols]))


_STATE_ARRAYS = ("q", "arm_jacobian", "axis_point", "axis", "snake_base", "tip", "tip_jacobian")


def _plain_state(*values) -> RobotState:
    """A RobotState with the given quantities (see KernelState.__reduce__)."""
    state = RobotState.__new__(RobotState)
    for name, value in zip((*_STATE_ARRAYS, "_rot", "_cols"), values):
        setattr(state, name, value)
    for name in ("_rates", "_axis_jacobian", "_closest", "_margins"):
        setattr(state, name, None)
    return state


class CompiledStepResult(StepResult):
    """A :class:`StepResult` of the compiled step; ``problem`` is built on first access by
    the Python path's :meth:`Controller.build` at the step's state, target and tip (with the
    controller as it is then)."""

    @property
    def problem(self):
        d = self.__dict__
        lazy = d.get("_lazy")
        if lazy is not None:
            controller, state, target, tip = lazy
            d["_problem"] = controller.build(state, target, tip=tip)
            del d["_lazy"]
        return d.get("_problem")

    @problem.setter
    def problem(self, value) -> None:  # an explicit problem (dataclasses.replace) wins
        self.__dict__.pop("_lazy", None)
        self.__dict__["_problem"] = value

    def __reduce__(self):
        # Pickled (and copied) as a plain StepResult, its problem built now.
        return (_plain_result, ({f.name: getattr(self, f.name) for f in fields(StepResult)},))


def _plain_result(values: dict) -> StepResult:
    """The StepResult of a CompiledStepResult's fields (see CompiledStepResult.__reduce__)."""
    return StepResult(**values)


# ------------------------------------------------------------------------------ DAQP
_daqp_mode: str | None = None


def daqp_mode() -> str:
    """How the kernel reaches DAQP: ``"c-api"`` (direct) or ``"python"`` (``daqp.solve``)."""
    global _daqp_mode
    if _daqp_mode is None:
        _daqp_mode = _bind_daqp()
    return _daqp_mode


# Releases whose struct layout (the leading fields of DAQPProblem, DAQPResult and
# DAQPSettings) was read from daqp's source, found the same as _compiled.c declares, and run
# against daqp.solve here. Every other release (or a build of unknown version) is probed in
# a child interpreter first, so that a changed layout cannot crash the caller; the verdict
# is kept in the user cache, once per install of daqp and rcmsnake.
_CHECKED_RELEASES = frozenset({"0.11.0"})
_PROBE_TIMEOUT = 120.0  # [s] a child that takes longer counts as failed


def _cache_dir() -> Path:
    """The rcmsnake cache folder, as viz.jsassets.cache_dir chooses it: ``$RCMSNAKE_CACHE``,
    else ``$XDG_CACHE_HOME/rcmsnake``, else ``~/.cache/rcmsnake``."""
    env = os.environ.get("RCMSNAKE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "rcmsnake"


def _install_key(daqp_file: str, release: str) -> str:
    """What the probe's verdict depends on: this daqp and this compiled module, as installed."""
    parts = [release, sys.version]
    for path in (daqp_file, getattr(_compiled, "__file__", "")):
        try:
            st = os.stat(path)
            parts += [os.path.realpath(path), str(st.st_size), str(st.st_mtime_ns)]
        except OSError:
            parts.append(path)
    return "|".join(parts)


def _child_python() -> str | None:
    """A Python interpreter to run the probe in, or None where there is none to trust: a
    frozen application, or one embedding Python (``sys.executable`` is then the host
    program, or empty)."""
    if getattr(sys, "frozen", False):
        return None
    version = f"{sys.version_info[0]}.{sys.version_info[1]}"
    candidates = [sys.executable]
    if os.name == "nt":
        candidates.append(os.path.join(sys.exec_prefix, "python.exe"))
    else:
        candidates += [os.path.join(sys.exec_prefix, "bin", f"python{version}"),
                       os.path.join(sys.exec_prefix, "bin", "python3")]
    for path in candidates:
        name = os.path.basename(path or "").lower().removesuffix(".exe")
        if (name.startswith(("python", "pypy")) and os.path.isfile(path)
                and os.access(path, os.X_OK)):
            return path
    return None


def _probe_in_child() -> bool:
    """True when a child interpreter bound and checked DAQP's C API without failing."""
    python = _child_python()
    if python is None:
        return False
    package_root = str(Path(__file__).resolve().parents[2])  # the folder holding rcmsnake/
    env = {**os.environ, "RCMSNAKE_FAST": "1",
           "PYTHONPATH": os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH"))
                                         if p)}
    try:
        child = subprocess.run(
            [python, "-c", "from rcmsnake.control.compiled import _probe_daqp; "
             "raise SystemExit(0 if _probe_daqp() else 3)"],
            capture_output=True, timeout=_PROBE_TIMEOUT, env=env, check=False)
    except (OSError, subprocess.SubprocessError):
        return False
    return child.returncode == 0  # a failed check, a crash or a missing module: no


def _bind_daqp() -> str:
    if _compiled is None:
        return "python"
    try:
        from importlib.metadata import version

        import daqp

        release, daqp_file = version("daqp"), daqp.__file__ or ""
    except Exception:  # no metadata: an unknown build, probed
        release, daqp_file = "unknown", ""
    if release not in _CHECKED_RELEASES:
        cache = _cache_dir() / "daqp-probe.json"
        key = _install_key(daqp_file, release)
        try:
            verdicts = json.loads(cache.read_text())
            if not isinstance(verdicts, dict):
                verdicts = {}
        except (OSError, ValueError):
            verdicts = {}
        verdict = verdicts.get(key)
        if not isinstance(verdict, bool):
            verdict = _probe_in_child()
            verdicts[key] = verdict
            try:  # best effort: an unwritable cache only means probing again next time
                cache.parent.mkdir(parents=True, exist_ok=True)
                tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
                tmp.write_text(json.dumps(verdicts, indent=1))
                os.replace(tmp, cache)
            except OSError:
                pass
        if not verdict:
            return "python"
    return "c-api" if _probe_daqp() else "python"


def _probe_daqp() -> bool:
    """Bind DAQP's C API and check it against ``daqp.solve``; unbind on any difference."""
    import ctypes

    import daqp

    try:
        lib = ctypes.CDLL(daqp.__file__)
        quadprog = ctypes.cast(lib.daqp_quadprog, ctypes.c_void_p).value
        defaults = ctypes.cast(lib.daqp_default_settings, ctypes.c_void_p).value
    except (OSError, AttributeError, TypeError):
        return False
    if not quadprog or not defaults:
        return False
    doubles5, ints2, doubles6 = _compiled.bind_daqp(quadprog, defaults, _PRIMAL_TOL)
    ok = _settings_match(daqp, doubles5, ints2, doubles6)
    for H, f, A, bu, bl in _probe_problems() if ok else ():
        m = bu.shape[0]
        x_c, fval_c, flag_c = _compiled.daqp_c_solve(H, f, A, bu, bl)
        x_p, fval_p, flag_p, _ = daqp.solve(H, f, A, bu, bl, np.zeros(m, dtype=np.intc),
                                            primal_tol=_PRIMAL_TOL)
        if flag_c != flag_p or (flag_c in (1, 2) and not (np.array_equal(x_c, x_p)
                                                          and fval_c == fval_p)):
            ok = False
    if not ok:
        _compiled.unbind_daqp()
    return ok


def _settings_match(daqp, doubles5, ints2, doubles6) -> bool:
    """The defaults the C API reported, in the documented field order, are daqp's own."""
    model = getattr(daqp, "Model", None)
    if model is None:  # older releases: the probes decide alone
        return all(math.isfinite(v) for v in doubles5) and ints2[1] > 0
    try:
        s = model().settings
        expected5 = (s["primal_tol"], s["dual_tol"], s["zero_tol"], s["pivot_tol"], s["progress_tol"])
        expected2 = (s["cycle_tol"], s["iter_limit"])
        expected6 = (s["fval_bound"], s["eps_prox"], s["eta_prox"], s["rho_soft"], s["rel_subopt"],
                     s["abs_subopt"])
    except Exception:
        return False
    return (tuple(doubles5) == tuple(map(float, expected5)) and tuple(ints2) == tuple(expected2)
            and tuple(doubles6) == tuple(map(float, expected6)))


def _probe_problems():
    """QPs of the controller's shape: optimal ones (rows and boxes active, free bounds at
    DAQP's 1e30) and an infeasible one."""
    rng = np.random.default_rng(7)
    for k in range(6):
        M = rng.normal(size=(3, 7))
        H = M.T @ M + np.diag(np.full(7, 4e-6))
        f = rng.normal(size=7) * 1e-3
        A = rng.normal(size=(19, 7))
        bu = np.concatenate([np.where(rng.random(7) < 0.3, 1e30, 1e-3), rng.random(19) * 1e-4])
        bl = np.concatenate([np.where(rng.random(7) < 0.3, -1e30, -1e-3), np.full(19, -1e30)])
        if k == 5:  # infeasible: x_0 <= -1 and x_0 >= 1
            A[0] = 0.0
            A[0, 0] = 1.0
            bu[7] = -1.0
            bl[0] = 1.0
        yield H, f, A, bu, bl


# ------------------------------------------------------------------- numpy's rounding
# The Python path's small products (``R.T @ R``, ``normals @ jac``, ``v @ J``, ...) go
# through numpy's BLAS, whose kernels fuse multiply-adds in an order that depends on the
# CPU and on the output entry. For each product shape the Python path uses, numpy is run
# on random operands laid out as the Python path lays them out, and each output entry is
# matched to the formula (of ``comb2`` / ``comb3`` in _compiled.c) that reproduces it bit
# for bit; the kernel then evaluates that formula, so its rows, objective and margins are
# numpy's to the last bit. An entry no formula reproduces gets plain arithmetic (agreement
# to rounding); :func:`formulas_exact` tells.
_TRIALS = 40
_formulas: dict[object, tuple[Any, ...]] = {}  # ("rcm", m): codes; "objective": see below
_inexact: set[object] = set()


def formulas_exact() -> bool:
    """True when every product formula the kernels use reproduces numpy's bit for bit."""
    return not _inexact


def _match(key: object, pairs, outs) -> tuple[int, ...]:
    """Per entry, the formula code reproducing ``outs`` (N, E) from ``pairs`` (a, b: N, E, K)."""
    codes = _compiled.formula_codes(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs]),
                                    np.array(outs))
    if -1 in codes:
        _inexact.add(key)
    return tuple(max(c, 0) for c in codes)


def _operands(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return rng.normal(size=shape) * 10.0 ** rng.uniform(-3.0, 1.0)


def _objective_formulas() -> tuple:
    """Codes of the products outside the RCM fixture: (dot, R.T @ R, R.T @ x, v @ J, S @ J6)."""
    if "objective" in _formulas:
        return _formulas["objective"]
    rng = np.random.default_rng(20240611)
    dot: tuple[list[Any], list[Any]] = ([], [])  # (operand pairs, numpy's results) per product
    rtr: tuple[list[Any], list[Any]] = ([], [])
    rtx: tuple[list[Any], list[Any]] = ([], [])
    vj: tuple[list[Any], list[Any]] = ([], [])
    skew: tuple[list[Any], list[Any]] = ([], [])
    for _ in range(_TRIALS):
        a, b = _operands(rng, 3), _operands(rng, 3)
        dot[0].append([(a, b)])
        dot[1].append([float(a @ b)])
        R, x = _operands(rng, 3, 7), _operands(rng, 3)
        rtr[0].append([(R[:, i], R[:, j]) for i in range(7) for j in range(7)])
        rtr[1].append((R.T @ R).ravel())
        rtx[0].append([(R[:, i], x) for i in range(7)])
        rtx[1].append(R.T @ x)
        v, J = _operands(rng, 3), _operands(rng, 3, 7)
        vj[0].append([(v, J[:, j]) for j in range(7)])
        vj[1].append(v @ J)
        S, arm = _operands(rng, 3, 3), _operands(rng, 6, 6)
        J6 = arm[3:]  # RobotState.point_jacobian: skew(offset) @ arm_jacobian[3:]
        skew[0].append([(S[i], J6[:, j]) for i in range(3) for j in range(6)])
        skew[1].append((S @ J6).ravel())
    out: list[int | tuple[int, ...]] = []
    for key, (pairs, outs) in zip(("dot", "rtr", "rtx", "vj", "skew"), (dot, rtr, rtx, vj, skew)):
        codes = _match(key, [list(zip(*entry)) for entry in pairs], outs)
        out.append(codes[0] if key == "dot" else codes)
    _formulas["objective"] = tuple(out)
    return _formulas["objective"]


def _rcm_formulas(m: int) -> tuple[int, ...]:
    """Codes of a VirtualRCM with m sides: cos_sin @ basis (m, 3), normals @ jac (m, 7),
    normals @ u (m,). The operand pairs are laid out with numpy (linear in m)."""
    key = ("rcm", m)
    if key in _formulas:
        return _formulas[key]
    rng = np.random.default_rng(1000 + m)
    parts: dict[str, tuple[list, list, list]] = {p: ([], [], []) for p in ("csb", "nj", "nu")}
    for _ in range(_TRIALS):
        angles = rng.uniform(0.0, 2.0 * math.pi, m)
        cs = np.column_stack((np.cos(angles), np.sin(angles)))
        basis = _operands(rng, 2, 3)
        normals = cs @ basis
        jac, u = _operands(rng, 3, 7), _operands(rng, 3)
        # entry (i, j) of a product A @ B pairs row i of A with column j of B
        for part, a, b, out in (("csb", np.repeat(cs, 3, axis=0), np.tile(basis.T, (m, 1)), normals),
                                ("nj", np.repeat(normals, 7, axis=0), np.tile(jac.T, (m, 1)),
                                 normals @ jac),
                                ("nu", normals, np.tile(u, (m, 1)), normals @ u)):
            parts[part][0].append(a)
            parts[part][1].append(b)
            parts[part][2].append(out.ravel())
    codes: tuple[int, ...] = ()
    for part, (lefts, rights, outs) in parts.items():
        found = _compiled.formula_codes(np.array(lefts), np.array(rights), np.array(outs))
        if -1 in found:
            _inexact.add((key, part))
        codes += tuple(max(c, 0) for c in found)
    _formulas[key] = codes
    return codes


# ---------------------------------------------------------------------------- packing
def _pack_robot(robot: object, *, external_sdm: bool = False) -> tuple | str:
    if type(robot) is not CoupledRobot:
        return f"robot of type {type(robot).__name__}"
    arm, sdm = robot.arm, robot.sdm
    if type(arm) is not DHArm or arm.dof != 6:
        return f"arm {getattr(arm, 'name', type(arm).__name__)} (not a 6-joint DHArm)"
    params: tuple[Any, ...]
    if type(sdm) is SDMModel:
        hot = sdm._hot
        w = [pair[0] for pair in hot.horner]
        dw = [pair[1] for pair in hot.horner]
        if len(w) > 64:
            return "an SDM model of Bernstein degree above 63"
        kind, params = 0, (hot.inv_length, float(hot.n_minus_1), w, dw, list(hot.sines))
    elif type(sdm) is ConstantCurvatureSDM:
        kind, params = 1, (sdm.length, sdm.tendon_offset)
    elif external_sdm:  # evaluated by the caller, through the SDM protocol
        kind, params = 2, ()
    else:
        return f"SDM model of type {type(sdm).__name__}"
    lo, hi = sdm.cable_range
    cr, sr = robot._roll_cs
    return (arm._d, arm._a, arm._ca, arm._sa, robot.tool_length, cr, sr, lo, hi, kind, params)


def pack(controller) -> tuple[object | None, str]:
    """The kernel of ``controller``'s current set-up, or None and why it is not covered."""
    if _compiled is None:
        return None, "python: the compiled extension is not installed"
    if not _enabled:
        return None, "python: switched off (RCMSNAKE_FAST=0 or set_enabled(False))"
    if controller.solver_name != "daqp":
        return None, f"python: solver {controller.solver_name!r} (compiled: 'daqp')"
    if controller.backend is not controller._native_backend:
        return None, "python: the backend was replaced"
    robot = _pack_robot(controller.robot)
    if isinstance(robot, str):
        return None, f"python: {robot}"
    if type(controller.task) is not TipPositionTask:
        return None, f"python: tip task of type {type(controller.task).__name__}"
    tasks: list[tuple[int, object, object, float]] = []  # (kind, task, its arrays, gain)
    for task in controller.tasks:
        if type(task) is ShaftCenteringTask:
            tasks.append((0, task.point.tolist(), None, task.gain))
        elif type(task) is PostureTask:
            diag = np.diag(task._diag)
            if task._diag.shape != (7, 7) or np.count_nonzero(task._diag - np.diag(diag)):
                return None, "python: a PostureTask whose matrix is not diagonal"
            tasks.append((1, task, (diag.tolist(), task.weights.tolist()), 0.0))
        else:
            return None, f"python: task of type {type(task).__name__}"
    if len(tasks) > 8:
        return None, "python: more than 8 tasks"
    fixtures = controller.fixtures
    ctx = controller._ctx
    specs = []
    for f in fixtures:
        if type(f) not in _FIXTURES:
            return None, f"python: fixture {f.name!r} of type {type(f).__name__}"
        kind, rows, params = f._pack(ctx)
        codes = _rcm_formulas(rows) if kind == "rcm" else ()
        specs.append((_KINDS[kind], rows, params, codes))
    mb = controller.max_backtracks
    if not isinstance(mb, int) or not 0 <= mb < 2**31:
        return None, f"python: max_backtracks {mb!r}"
    objective = (np.asarray(controller._w2, dtype=float).ravel().tolist(), controller.task.max_step,
                 tasks, float(controller.pull_back), mb, EXACT_TOLERANCE, CABLE_TOLERANCE,
                 CABLE_READING_SLACK)
    _setup()
    kernel = _compiled.Kernel(robot, specs, objective, _objective_formulas(), fixtures,
                              daqp_mode() == "c-api")
    return kernel, "compiled"


def state_function(robot: CoupledRobot, *, measured: bool = False):
    """``robot.state(q, measured=measured)`` as a function of ``q``, computed by the kernel
    (a :class:`KernelState`) where the compiled step is available and enabled.

    The quantities are the Python path's to the last bit. An SDM the kernel does not
    evaluate itself (e.g. the data plant's splines) is evaluated in Python through its
    ``tip_and_derivative``, as ``RobotState`` does. A ``q`` the model refuses goes to
    ``robot.state``, which raises the error.
    """
    slack = CABLE_READING_SLACK if measured else CABLE_TOLERANCE

    def python(q: object) -> RobotState:
        return robot.state(q, measured=measured)

    if _compiled is None or not _enabled:
        return python
    packed = _pack_robot(robot, external_sdm=True)
    if isinstance(packed, str):
        return python
    _setup()
    kin = _compiled.Kinematics(packed)
    if packed[9] != 2:
        def compiled(q: object) -> RobotState:
            state = kin.state(q, slack)
            return python(q) if state is None else state
        return compiled

    sdm = robot.sdm
    lo, hi = sdm.cable_range

    def external(q: object) -> RobotState:
        if type(q) is not np.ndarray or q.shape != (7,) or q.dtype != np.float64:
            return python(q)
        cable = float(q[6])
        if not lo - slack <= cable <= hi + slack:
            return python(q)
        tip, dtip = sdm.tip_and_derivative(min(max(cable, lo), hi))
        state = kin.state(q, slack, float(tip[0]), float(tip[2]), float(dtip[0]), float(dtip[2]))
        return python(q) if state is None else state

    return external


def geometry(state: RobotState, target: np.ndarray, point: np.ndarray,
             hole_axis: np.ndarray | None) -> tuple[float, float, float, float]:
    """(|tip - target|, the shaft axis's distance from ``point``, the insertion depth past
    ``point``, the shaft's angle to ``hole_axis`` or NaN) [m, rad], as
    ``np.linalg.norm``, :func:`rcm_distance`, :func:`insertion_depth` and
    :meth:`ShaftConeFixture.angle` compute them, in one call for a :class:`KernelState`."""
    if type(state) is KernelState:
        dot = _formulas.get("objective")
        try:
            return _compiled.geometry(state, target, point, hole_axis,
                                      (dot or _objective_formulas())[0])
        except ValueError:  # not finite native float64 (3,) arrays: the formulas below
            pass
    from .fixtures import insertion_depth, rcm_distance

    angle = math.nan
    if hole_axis is not None:
        angle = math.acos(max(-1.0, min(1.0, float(hole_axis @ state.axis))))
    return (float(np.linalg.norm(state.tip - target)), rcm_distance(state, point),
            insertion_depth(state, point), angle)


def clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, add: np.ndarray | None = None) -> np.ndarray:
    """``np.minimum(np.maximum(x + add, lo), hi)`` (``add`` optional) as a new array, in one
    call for the plant's 7-vectors; numpy where the kernel is not built."""
    if _compiled is not None and type(x) is np.ndarray and x.dtype == np.float64:
        try:
            return _compiled.clip(x, lo, hi) if add is None else _compiled.clip(x, lo, hi, add)
        except (TypeError, ValueError):
            pass
    return np.minimum(np.maximum(x if add is None else x + add, lo), hi)


def csv_block(rows: list[tuple]) -> str | None:
    """Rows of floats ending in a status string, as ``csv.writer`` writes them with each float
    formatted ``%.9g`` (the tick log's format), in one call; None when the kernel is not
    built or a row holds anything else (the caller formats those in Python)."""
    return None if _compiled is None else _compiled.csv_block(rows)


_is_setup = False


def _setup() -> None:
    global _is_setup
    if _is_setup:
        return
    import daqp

    messages = tuple(f"step halved {n} time(s) by the exact check"
                     for n in range(_MAX_HALVINGS_MESSAGES))
    _compiled.setup(KernelState, RobotState, CompiledStepResult, StepStatus.OK, StepStatus.SCALED,
                    messages, daqp.solve, {"primal_tol": _PRIMAL_TOL})
    _is_setup = True
