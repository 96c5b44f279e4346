"""The initial set-up pose: the arm joints that put the shaft through the RCM along the hole
axis at the initial insertion depth, refused below the arm's base plane."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ..errors import ScenarioError
from ..kinematics.robot import CoupledRobot
from .validate import _override

__all__ = ["initial_configuration"]

# Solved poses by their inputs' values (a sweep asks the same one of reach, the plan and
# the run; the solve, by finite differences, is the same each time): a few, oldest out.
_SOLVED: dict[tuple, np.ndarray] = {}
_SOLVED_MAX = 32


def initial_configuration(robot: CoupledRobot, rcm: np.ndarray, axis: np.ndarray, depth: float,
                          seed: np.ndarray, cable: float, *, allow_below_base: bool = False) -> np.ndarray:
    """Arm joints that put the shaft through ``rcm`` along ``axis`` at insertion ``depth``.

    Solved by nonlinear least squares from ``seed`` (the joint vector's redundancy, a
    roll about the shaft, is settled near the seed). Raises ScenarioError if the arm
    cannot reach the pose within its joint limits, or (unless ``allow_below_base``) if the
    pose puts a joint or the flange below the arm's base plane (z < 0 of the base frame).
    """
    arm = robot.arm
    key = (arm.name, arm._d, arm._a, arm._ca, arm._sa, arm.q_min.tobytes(), arm.q_max.tobytes(),
           float(robot.tool_length), np.asarray(rcm, dtype=float).tobytes(), np.asarray(axis, dtype=float).tobytes(),
           float(depth), np.asarray(seed, dtype=float).tobytes(), float(cable), bool(allow_below_base))
    if key in _SOLVED:
        return _SOLVED[key].copy()
    flange_target = rcm - (robot.tool_length - depth) * axis

    def residual(x: np.ndarray) -> np.ndarray:
        pose = robot.arm.fk(x)
        return np.concatenate([pose[:3, 3] - flange_target, 0.3 * (pose[:3, 2] - axis)])

    sol = least_squares(residual, seed, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000,
                        bounds=(robot.arm.q_min, robot.arm.q_max))
    err = float(np.max(np.abs(residual(sol.x))))
    if err > 1e-9:
        raise ScenarioError(
            f"the {robot.arm.name} cannot put the shaft through the RCM at "
            f"{np.round(rcm * 1e3, 1).tolist()} mm along the hole axis at {depth * 1e3:.1f} mm "
            f"insertion (closest pose misses by {err * 1e3:.2f} mm): move the hole or the seed joints"
        )
    if not allow_below_base:
        _check_above_base(robot, sol.x, rcm, axis, depth)
    q0 = np.append(sol.x, cable)
    if len(_SOLVED) >= _SOLVED_MAX:
        _SOLVED.pop(next(iter(_SOLVED)))
    _SOLVED[key] = q0.copy()
    return q0


def _check_above_base(robot: CoupledRobot, q_arm: np.ndarray, rcm: np.ndarray, axis: np.ndarray,
                      depth: float) -> None:
    """Refuse a start pose with a joint origin (shoulder on) or the flange below the base plane.

    The arm stands on its base plane (a floor, a table, a cart): links below it pass through
    the mount. The usual cause is a hole axis with its sign flipped, which makes the tool come
    from beneath the patient; an arm at a table's edge reaching down is allowed with the
    ``below_base`` check (the caller's ``allow_below_base``).
    """
    heights = robot.arm.frames(q_arm)[2:, 2, 3]  # joint 2 ... flange (joint 1 sits on the base)
    k = int(np.argmin(heights))
    if heights[k] >= 0.0:
        return
    part = "the flange" if k == len(heights) - 1 else f"joint {k + 2}"
    lever = robot.tool_length - depth
    flange_z, flipped_z = (rcm - lever * axis)[2], (rcm + lever * axis)[2]
    if flange_z < 0.0 <= flipped_z:
        a = (np.round(axis, 4) + 0.0).tolist()  # + 0.0: no -0.0 in the message
        b = (np.round(-axis, 4) + 0.0).tolist()
        hint = (f"is the hole axis' sign flipped? (it points into the body; this one brings the tool "
                f"from below the patient) did you mean axis = {b} instead of {a}?")
    else:
        hint = "move the hole, the arm's base or the seed joints"
    raise ScenarioError(
        f"the start pose puts {part} at z = {heights[k] * 1e3:.0f} mm, below the {robot.arm.name}'s "
        f"base plane (z = 0): {hint}" + _override("below_base")
    )
