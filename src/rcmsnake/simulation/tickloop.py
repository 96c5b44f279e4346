"""The compiled tick loop: :func:`~rcmsnake.simulation.loop.run_loop`'s ticks for the common
set-up, in C, written once.

The per-tick work -- the target, the compiled step, the kinematic plant, the true and the
next planning state, the log's quantities -- is
:meth:`rcmsnake.control.kernel.Step.ticks`, in the same Cython pure-Python file as the step
(one source: it runs as Python where the file is not compiled). It writes a block of
:data:`BLOCK` ticks into arrays, which the recorders take at once
(:class:`~rcmsnake.simulation.recorders.TickBlock`, their ``record_block``). A step the
compiled step does not cover (a hold on an infeasible step, recovery, an interior step, a
solver fallback) runs on the controller's Python path from inside the loop, tick by tick,
exactly as in :func:`run_loop`.

:func:`loop_path` says which loop a run takes: ``"compiled"``, or ``"python: <why>"``. The
compiled loop needs

- the compiled step (:attr:`Controller.fast_path` ``"compiled"``) and the kernel compiled;
- a :class:`~rcmsnake.simulation.plants.KinematicPlant` without lag or noise (backlash is
  fine), whose robot and the controller's have the kernel's kinematics;
- no sensor and no fault injected;
- recorders that all take blocks (every recorder of ``simulate`` and ``sweep`` does);
- no cone fixture of a subclass (the statistics measure its angle in Python).

Anything else -- the MuJoCo plant, lag, joint noise, the tip sensor or the X-ray, faults, a
user's recorder without ``record_block``, ``RCMSNAKE_FAST_LOOP=0`` or
:func:`set_enabled` (False) -- takes the Python loop, with the same results (tests compare
both to tight tolerances).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..control import compiled
from ..control import kernel as _kernel
from ..control.controller import StepStatus
from ..control.fixtures import ShaftConeFixture
from ..kinematics.robot import CoupledRobot
from .faults import FaultInjector
from .plants import KinematicPlant
from .recorders import Recorder, TickBlock
from .run import Run

__all__ = ["BLOCK", "enabled", "loop_path", "run_compiled", "set_enabled"]

BLOCK = 4096  # ticks per block: RunStatistics folds its buffer every 4096 ticks too
_STATUSES = (StepStatus.OK, StepStatus.SCALED, *(s for s in StepStatus
                                                 if s not in (StepStatus.OK, StepStatus.SCALED)))
_CODES = {s: i for i, s in enumerate(_STATUSES)}
_enabled = os.environ.get("RCMSNAKE_FAST_LOOP", "1").strip() != "0"


def enabled() -> bool:
    """False when the compiled tick loop was switched off (``RCMSNAKE_FAST_LOOP=0``, :func:`set_enabled`)."""
    return _enabled


def set_enabled(flag: bool) -> None:
    """Switch the compiled tick loop on or off (for runs that start after the call)."""
    global _enabled
    _enabled = bool(flag)


def _kinematic(robot: object) -> bool:
    return (isinstance(robot, CoupledRobot) and type(robot).state is CoupledRobot.state
            and isinstance(getattr(robot, "_params", None), _kernel.RobotParams))


def _cone(run: Run) -> ShaftConeFixture | None:
    # The cone RunStatistics measures (standard_recorders picks the first).
    return next((f for f in run.controller.fixtures if isinstance(f, ShaftConeFixture)), None)


def loop_path(run: Run, recorders: Sequence[Recorder] = ()) -> str:
    """``"compiled"`` when :func:`~rcmsnake.simulation.loop.run_loop` runs ``run`` with
    ``recorders`` in the compiled tick loop, else ``"python: <why>"``."""
    if not _enabled:
        return "python: switched off (RCMSNAKE_FAST_LOOP=0 or tickloop.set_enabled(False))"
    if not compiled.available():
        return "python: the kernel is not compiled"
    fast = run.controller.fast_path
    if fast != "compiled":
        return f"python: the step is not compiled ({fast})"
    plant = run.plant
    if type(plant) is not KinematicPlant:
        return f"python: plant of type {type(plant).__name__}"
    if plant._queue:
        return "python: the plant lags (plant.lag_ticks > 0)"
    if plant.joint_noise or plant.cable_noise:
        return "python: the plant is noisy (plant.joint_noise / cable_noise)"
    if not _kinematic(plant.robot) or not _kinematic(run.controller.robot):
        return "python: a robot without the kernel's kinematics (e.g. the data-driven SDM)"
    if run.sensors:
        return "python: tip sensors (sensing.tip_sensor / sensing.xray_period_s)"
    f = run.faults
    if type(f) is not FaultInjector or f.solver_fail_ticks or f.sensor_jump_ticks or f.cable_stick_ticks:
        return "python: faults injected"
    cone = _cone(run)
    if cone is not None and type(cone) is not ShaftConeFixture:
        return f"python: a cone fixture of type {type(cone).__name__}"
    point, axis = run.setup.hole.origin, None if cone is None else cone.hole_axis
    for r in recorders:
        if not hasattr(r, "record_block"):
            return f"python: recorder {type(r).__name__} has no record_block"
        accepts = getattr(r, "accepts_block", None)
        if accepts is not None and not accepts(point, axis):
            return f"python: recorder {type(r).__name__} measures against other geometry"
    return "compiled"


def _posture(run: Run, step: Any) -> tuple[Any, Any]:
    """(the reference's posture task, its kernel in the step) when the reference serves
    tick blocks (``tick_targets``) and its task runs as a PostureKernel; else (None, None):
    the loop calls ``reference.at(t)``, which sets the task itself."""
    ref = run.reference
    if not hasattr(ref, "tick_targets"):
        return None, None
    posture = getattr(ref, "posture", None)
    if posture is None:
        return None, None
    for kern in step.task_kernels:
        if isinstance(kern, _kernel.PostureKernel) and kern.__reduce__()[1][0] is posture:
            return posture, kern
    return None, None


def run_compiled(run: Run, recorders: Sequence[Recorder]) -> None:
    """The tracking phase of ``run`` in the compiled loop (:func:`loop_path` must say
    ``"compiled"``); every recorder sees every tick in blocks, and is closed by the caller."""
    controller, reference = run.controller, run.reference
    plant = run.plant
    if not isinstance(plant, KinematicPlant):
        raise TypeError(f"run_compiled: plant of type {type(plant).__name__} (see loop_path)")
    step = controller._kernel
    robot, dt = controller.robot, controller.dt
    planning_state = compiled.state_function(robot, measured=True)
    true_state = compiled.state_function(plant.robot)
    state = planning_state(plant.read())
    cone = _cone(run)
    point = np.array(run.setup.hole.origin, dtype=float)
    axis = None if cone is None else np.array(cone.hole_axis, dtype=float)
    posture, posture_kernel = _posture(run, step)
    # A reference that serves blocks of ticks (tick_targets(first, n, dt): the sweep's, on
    # its own tick; the scenario's polyline): targets by the block, else at(t) a tick.
    use_blocks = (hasattr(reference, "tick_targets") and getattr(reference, "dt", dt) == dt
                  and (getattr(reference, "posture", None) is None or posture_kernel is not None))
    limit = plant.speed * plant.dt  # KinematicPlant.apply's box, as it computes it
    box = np.ascontiguousarray(np.vstack((-limit, limit, plant._lo, plant._hi)), dtype=np.float64)
    qp = np.array(plant.q, dtype=np.float64)
    cable = float(plant.cable_effective)
    same_robot = plant.robot is robot
    targets: np.ndarray | None = None
    postures: np.ndarray | None = None

    def fallback(i: int, st: Any, target: Any) -> Any:
        # the Python path for a step the compiled step leaves (its posture target set first)
        if posture is not None and postures is not None:
            posture.set_target(postures[i])
        return controller._step_python(st, target)

    with run.faults.installed(controller):
        try:
            for k0 in range(0, run.ticks, BLOCK):
                n = min(BLOCK, run.ticks - k0)
                if use_blocks:
                    tips, qs = reference.tick_targets(k0, n, dt)  # type: ignore[attr-defined]
                    targets = np.array(tips, dtype=float, order="C")  # writable copies (memoryviews)
                    postures = (np.array(qs, dtype=float, order="C") if posture is not None and qs is not None
                                else None)
                out_f = np.empty((n, 12))
                out_q = np.empty((n, 7))
                out_enc = np.empty((n, 7))
                codes = np.empty(n, dtype=np.int32)
                state, cable = step.ticks(
                    fallback, state, k0, n, dt, targets if use_blocks else None, reference.at,
                    posture_kernel if use_blocks else None, postures if use_blocks else None,
                    plant.robot._params, qp, box, 0.5 * plant.backlash, cable, same_robot,
                    true_state, planning_state, point, axis, _CODES, out_f, out_q, out_enc, codes)
                # the plant as its own apply() leaves it
                plant.q = qp.copy()
                plant.cable_effective = cable
                block = TickBlock(k0, out_f[:, 0], out_f[:, 1:4], out_f[:, 4:7], out_f[:, 7], out_f[:, 8],
                                  out_f[:, 9], out_f[:, 10], point, axis, out_f[:, 11], out_q, out_enc,
                                  codes, _STATUSES)
                for r in recorders:
                    r.record_block(block)  # type: ignore[attr-defined]
        finally:
            plant.q = qp.copy()
            plant.cable_effective = cable
            if use_blocks and posture is not None and postures is not None and len(postures):
                posture.set_target(postures[-1])  # where the Python loop's last at() leaves it
