"""Scenario files (TOML) -> the objects of a run; the embedded default scenario.

A scenario names the robot, the screw hole (RCM), the fixtures, the controller's
settings, the speed limits, the path and the plant, all with units in the key names.
A user file is read over the embedded default (``rcmsnake scenario --dump`` prints it):
keys left out keep their default, an unknown key, a wrong type or a wrong length is an
error naming the file and the key.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
from scipy.optimize import least_squares

from ..control.controller import Controller
from ..control.fixtures import (
    CableLimits,
    Fixture,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    PlaneFixture,
    ShaftConeFixture,
    VirtualRCM,
)
from ..control.tasks import ShaftCenteringTask
from ..errors import DataFileError, InputError, RcmSnakeError, ScenarioError
from ..kinematics.arm import ARM_PRESETS, DHArm
from ..kinematics.robot import CoupledRobot
from ..kinematics.sdm import SDMModel
from ..planning.paths import BUILTIN_PATHS, HoleFrame, read_path_csv_file
from ..validation import did_you_mean, rigid_transform, straight_tip_problem

__all__ = [
    "PLAUSIBILITY_CHECKS",
    "Scenario",
    "Setup",
    "default_scenario_text",
    "initial_configuration",
    "load_scenario",
]

SCHEMA_VERSION = 1
MAX_RATE_HZ = 10_000.0  # a control rate above this is a unit mistake, not a servo loop
# [mm/s] The UR5's rated tool speed (1 m/s); the tip of a 35 mm SDM cannot be asked for more.
MAX_PATH_SPEED_MM_S = 1000.0
# Plausibility checks: a value inside the hard ranges below, but so unusual that it is almost
# surely a slip (a unit, a sign). Each refuses the scenario naming the probable slip; the ids
# listed in [checks] allow (or all of them, with --force / load_scenario(force=True)) are
# skipped for a set-up that is unusual on purpose. The flange inside the body is never allowed.
PLAUSIBILITY_CHECKS = ("tool_length", "slow_rate", "long_run", "below_base", "bent_calibration")
# [mm] robot.tool_length_mm, flange -> snake base, of an actuation unit on a UR-series arm.
# Below 50 mm there is no room between the flange and the shaft for the unit that pulls the
# cable (motor, spool, load cell: the paper's is 30 cm long; the UR5's flange alone is 63 mm
# across); above 1000 mm the tool is longer than the UR5's whole 850 mm reach and its payload
# moment (5 kg at the flange) no longer holds a tool of even 0.5 kg at its end. A mm key given
# in metres (0.3) or in cm (30) falls far outside.
TOOL_LENGTH_MM = (50.0, 1000.0)
# [Hz] control.rate_hz: the UR5's servo loop runs at 125 Hz (500 Hz on the e-series); below
# 10 Hz one period lets a 180 deg/s joint turn 18 deg, no longer a servo loop. A period given
# in seconds (0.008 for 125 Hz) falls far below.
MIN_RATE_HZ = 10.0
# A run longer than this many control ticks or seconds of path is a slip of a speed or a rate
# (0.005 mm/s: 2.56 million ticks and a 460 MB trajectory.csv), not a plan.
MAX_RUN_TICKS = 1_000_000
MAX_RUN_S = 3600.0
PLAUSIBLE_TIP_SPEED_MM_S = 100.0  # [mm/s] the fastest tip speed a "did you mean" suggests
# Keys naming a file: resolved against the scenario file's folder when read.
_FILE_KEYS = (("robot", "sdm_calibration"), ("path", "file"), ("plant", "calibration_csv"))
# (section, key) -> (lowest, highest, lowest excluded); None = unbounded.
_RANGES: dict[tuple[str, str], tuple[float | None, float | None, bool]] = {
    ("robot", "tool_length_mm"): (0.0, None, True),
    ("hole", "radius_mm"): (0.0, None, True),
    ("hole", "polygon_sides"): (3, 1024, False),
    ("hole", "safety_margin_mm"): (0.0, None, False),
    ("fixtures", "cone_max_deg"): (0.0, 90.0, True),
    ("fixtures", "cable_min_mm"): (0.0, None, False),
    ("fixtures", "cable_max_mm"): (0.0, None, True),
    ("control", "rate_hz"): (0.0, MAX_RATE_HZ, True),
    ("control", "max_tip_step_mm"): (0.0, None, True),
    ("control", "weight_arm_mm_per_rad"): (0.0, 1e4, True),
    ("control", "weight_cable"): (0.0, 1e4, True),
    ("control", "centering_gain"): (0.0, None, False),
    ("control", "max_backtracks"): (0, None, False),
    ("limits", "joint_speed_deg_s"): (0.0, None, True),
    ("limits", "cable_speed_mm_s"): (0.0, None, True),
    ("limits", "speed_scale"): (0.0, 1.0, True),
    ("path", "speed_mm_s"): (0.0, MAX_PATH_SPEED_MM_S, True),
    ("path", "settle_max_s"): (0.0, None, True),
    ("plant", "backlash_mm"): (0.0, None, False),
    ("plant", "joint_noise_rad"): (0.0, None, False),
    ("plant", "cable_noise_mm"): (0.0, None, False),
    ("plant", "lag_ticks"): (0, 1000, False),
    ("plant", "seed"): (0, None, False),
    ("sensing", "tip_noise_mm"): (0.0, None, False),
    ("sensing", "gate_mm"): (0.0, None, True),
    ("faults", "sensor_jump_mm"): (0.0, None, False),
    ("sensing", "xray_period_s"): (0.0, None, False),
    ("sensing", "xray_latency_s"): (0.0, None, False),
    ("sensing", "xray_error_mm"): (0.0, None, False),
    ("sensing", "xray_bias_prior_mm"): (0.0, None, True),
    ("sensing", "xray_backlash_prior_mm"): (0.0, None, False),
    ("plant.mujoco", "servo_bandwidth_hz"): (1.0, 1000.0, False),
    ("plant.mujoco", "damping_ratio"): (0.0, 10.0, True),
    ("plant.mujoco", "physics_dt_ms"): (0.0, 100.0, True),
    ("plant.mujoco", "shaft_mass_kg"): (0.0, 10.0, False),
    ("plant.mujoco", "unit_mass_kg"): (0.0, 10.0, False),
    ("plant.mujoco", "sdm_mass_kg"): (0.0, 1.0, False),
    ("lesion", "voxel_mm"): (0.05, 10.0, False),
    ("lesion", "cutter_radius_mm"): (0.0, 20.0, True),
    ("lesion", "spacing_mm"): (0.0, 40.0, False),
    ("lesion", "overcut_tolerance_mm"): (0.0, 10.0, False),
    ("lesion", "min_hole_gain"): (0.0, 1.0, False),
    ("lesion", "label"): (0, None, False),
    # [collision] (and the holes' bores): bone-aware reach, planning/freespace.py
    ("hole", "bore_diameter_mm"): (0.0, 50.0, True),
    ("collision", "sdm_diameter_mm"): (0.0, 50.0, True),
    ("collision", "sdm_length_mm"): (0.0, 500.0, True),
    ("collision", "shaft_diameter_mm"): (0.0, 50.0, False),
    ("collision", "channel_clearance_mm"): (0.0, 20.0, False),
    ("collision", "channel_depth_mm"): (0.0, 500.0, False),
    ("collision", "cup_thickness_mm"): (0.0, 30.0, False),
}
_CHOICES = {
    ("path", "kind"): (*BUILTIN_PATHS, "csv"),
    ("path", "frame"): ("auto", "hole", "world"),
    ("plant", "model"): ("controller", "data"),
    ("plant", "arm"): ("kinematic", "mujoco"),
    ("plant.mujoco", "plan_from"): ("command", "encoder"),
    ("lesion", "frame"): ("hole", "world"),
    ("collision", "body_in"): ("lesion", "cleared"),
}


def default_scenario_text() -> str:
    """The embedded default scenario, as TOML text."""
    return resources.files("rcmsnake").joinpath("scenario/default.toml").read_text("utf-8")


def _default_data() -> dict[str, Any]:
    return tomllib.loads(default_scenario_text())


def _merge(default: dict[str, Any], user: dict[str, Any], where: str, origin: str) -> dict[str, Any]:
    """``user`` over ``default``, with the default's keys and types as the schema."""
    out = copy.deepcopy(default)
    for key, value in user.items():
        name = f"{where}.{key}" if where else key
        if key not in default:
            known = ", ".join(sorted(default))
            raise ScenarioError(f"{origin}: unknown key '{name}' (known here: {known})")
        ref = default[key]
        if isinstance(ref, dict):
            if not isinstance(value, dict):
                raise ScenarioError(f"{origin}: '{name}' must be a table [{name}]")
            out[key] = _merge(ref, value, name, origin)
        else:
            out[key] = _check_value(ref, value, name, origin)
    return out


def _is_number(x: object) -> TypeGuard[int | float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_value(ref: object, value: object, name: str, origin: str) -> object:
    if isinstance(ref, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{origin}: '{name}' must be true or false, got {value!r}")
        return value
    if isinstance(ref, (int, float)):
        if not _is_number(value):
            raise ScenarioError(f"{origin}: '{name}' must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ScenarioError(f"{origin}: '{name}' must be finite, got {value!r}")
        if isinstance(ref, int) and not isinstance(ref, bool) and not float(value).is_integer():
            raise ScenarioError(f"{origin}: '{name}' must be a whole number, got {value!r}")
        return type(ref)(value)
    if isinstance(ref, str):
        if not isinstance(value, str):
            raise ScenarioError(f"{origin}: '{name}' must be a string, got {value!r}")
        return value
    if isinstance(ref, list):
        if not isinstance(value, list):
            raise ScenarioError(f"{origin}: '{name}' must be a list, got {value!r}")
        if ref and all(_is_number(x) for x in ref):
            if len(value) != len(ref) or not all(_is_number(x) and math.isfinite(x) for x in value):
                raise ScenarioError(
                    f"{origin}: '{name}' must be a list of {len(ref)} finite numbers, got {value!r}"
                )
            return [float(x) for x in value]
        return copy.deepcopy(value)  # open lists (planes, tick lists) are checked on use
    raise ScenarioError(f"{origin}: '{name}' has an unsupported type")  # pragma: no cover


def _validate(data: dict[str, Any], origin: str) -> None:
    """Value checks beyond types: ranges, choices, fault tick lists, planes."""
    if data["robot"]["arm"] not in ARM_PRESETS:
        raise ScenarioError(
            f"{origin}: 'robot.arm' {data['robot']['arm']!r} is not a preset ({', '.join(ARM_PRESETS)})"
        )
    speeds = data["limits"]["joint_speed_deg_s"]
    if speeds:
        arm = ARM_PRESETS[data["robot"]["arm"]]()
        published = np.degrees(arm.qd_max)
        if len(speeds) != 6 or not all(_is_number(v) and math.isfinite(v) for v in speeds):
            raise ScenarioError(
                f"{origin}: 'limits.joint_speed_deg_s' must be empty (the arm's limits) or a list of six "
                f"numbers, got {speeds!r}"
            )
        over = [i for i, v in enumerate(speeds) if v > published[i] + 1e-9]
        if over:
            i = over[0]
            raise ScenarioError(
                f"{origin}: 'limits.joint_speed_deg_s'[{i}] = {speeds[i]} deg/s exceeds the "
                f"{arm.name}'s published {published[i]:.0f} deg/s"
            )
    for (section, key), (lo, hi, lo_open) in _RANGES.items():
        value = _section(data, section)[key]
        for v in value if isinstance(value, list) else [value]:
            if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
                raise ScenarioError(
                    f"{origin}: '{section}.{key}' must be {_bound_text(lo, hi, lo_open)}, got {value!r}"
                )
    for (section, key), options in _CHOICES.items():
        if _section(data, section)[key] not in options:
            raise ScenarioError(
                f"{origin}: '{section}.{key}' must be one of {', '.join(options)}, "
                f"got {_section(data, section)[key]!r}"
            )
    _validate_holes(data["implant"]["holes"], origin)
    if data["collision"]["enabled"]:  # cross-key geometry: the body must pass the bores
        from ..planning.freespace import CollisionSettings

        CollisionSettings.from_data(data, origin)
    if data["plant"]["arm"] == "mujoco":
        _validate_servo(data, origin)
    fx, ins = data["fixtures"], data["insertion"]
    if fx["cable_min_mm"] >= fx["cable_max_mm"]:
        raise ScenarioError(f"{origin}: 'fixtures.cable_min_mm' must be below 'fixtures.cable_max_mm'")
    if not ins["min_depth_mm"] < ins["max_depth_mm"]:
        raise ScenarioError(f"{origin}: 'insertion.min_depth_mm' must be below 'insertion.max_depth_mm'")
    if not ins["min_depth_mm"] <= ins["initial_depth_mm"] <= ins["max_depth_mm"]:
        raise ScenarioError(
            f"{origin}: 'insertion.initial_depth_mm' must lie in [min_depth_mm, max_depth_mm], "
            f"got {ins['initial_depth_mm']}"
        )
    if data["hole"]["safety_margin_mm"] >= data["hole"]["radius_mm"]:
        raise ScenarioError(f"{origin}: 'hole.safety_margin_mm' must be below 'hole.radius_mm'")
    if data["path"]["kind"] == "csv" and not data["path"]["file"]:
        raise ScenarioError(f"{origin}: 'path.kind' = 'csv' needs 'path.file'")
    faults = data["faults"]
    for key in ("solver_fail_ticks", "sensor_jump_ticks"):
        ticks = faults[key]
        if not all(_is_tick(v) for v in ticks):
            raise ScenarioError(
                f"{origin}: 'faults.{key}' must be a list of tick numbers >= 0, got {ticks!r}"
            )
    ranges = faults["cable_stick_ticks"]
    if not all(isinstance(v, list) and len(v) == 2 and all(map(_is_tick, v)) and v[0] < v[1]
               for v in ranges):
        raise ScenarioError(
            f"{origin}: 'faults.cable_stick_ticks' must be a list of [start, stop) tick pairs, "
            f"got {ranges!r}"
        )
    for k, plane in enumerate(fx["planes"]):
        where = f"fixtures.planes[{k}]"
        _check_table(plane, where, origin, required=("point_mm", "normal"), optional=("body",))
        if plane.get("body", "tip") not in ("tip", "snake_base"):
            raise ScenarioError(
                f"{origin}: '{where}.body' must be 'tip' or 'snake_base', got {plane['body']!r}"
            )
    lesion = data["lesion"]
    if lesion["to_world"]:
        try:
            rigid_transform(lesion["to_world"], f"{origin}: 'lesion.to_world'")
        except InputError as err:
            raise ScenarioError(str(err)) from None
        if lesion["frame"] != "world":
            raise ScenarioError(
                f"{origin}: 'lesion.to_world' maps the lesion file into the world frame: set "
                f"lesion.frame = \"world\" (--frame world), got {lesion['frame']!r}"
            )
    allow = data["checks"]["allow"]
    unknown = [a for a in allow if a not in PLAUSIBILITY_CHECKS]
    if unknown or not all(isinstance(a, str) for a in allow):
        raise ScenarioError(
            f"{origin}: 'checks.allow' must list check names among {', '.join(PLAUSIBILITY_CHECKS)}, "
            f"got {allow!r}"
        )
    _plausible(data, origin)


def _override(check: str) -> str:
    return f" (if this is intended: [checks] allow = [\"{check}\"], or --force)"


def _plausible(data: dict[str, Any], origin: str) -> None:
    """The plausibility checks of the scenario's values alone (see PLAUSIBILITY_CHECKS)."""
    allow = data["checks"]["allow"]
    length = data["robot"]["tool_length_mm"]
    lo, hi = TOOL_LENGTH_MM
    if "tool_length" not in allow and not lo <= length <= hi:
        hint = did_you_mean(length, lo, hi, "mm") or "the key is in mm"
        raise ScenarioError(
            f"{origin}: 'robot.tool_length_mm' = {length:g} mm is implausible for an actuation unit "
            f"on a {data['robot']['arm']} (flange to snake base {lo:g}-{hi:g} mm): {hint}"
            + _override("tool_length")
        )
    depth = data["insertion"]["max_depth_mm"]
    if length <= depth:
        hint = f"did you mean {length * 1e3:g} mm?" if depth < length * 1e3 <= hi else ""
        raise ScenarioError(
            f"{origin}: the flange would lie {depth - length:g} mm inside the body at the "
            f"deepest insertion: 'robot.tool_length_mm' = {length:g} mm must exceed "
            f"'insertion.max_depth_mm' = {depth:g} mm, so that the flange stays on the arm's side "
            f"of the RCM{': ' + hint if hint else ''}"
        )
    rate = data["control"]["rate_hz"]
    if "slow_rate" not in allow and rate < MIN_RATE_HZ:
        if MIN_RATE_HZ <= 1.0 / rate <= MAX_RATE_HZ:
            hint = f"a period in seconds? did you mean {1.0 / rate:.6g} Hz?"
        else:
            hint = did_you_mean(rate, MIN_RATE_HZ, MAX_RATE_HZ, "Hz") or "the key is in Hz"
        raise ScenarioError(
            f"{origin}: 'control.rate_hz' = {rate:g} Hz is too slow for a servo loop (at least "
            f"{MIN_RATE_HZ:g} Hz; the UR5's runs at 125 Hz): {hint}" + _override("slow_rate")
        )


def _check_table(table: object, where: str, origin: str, *, required: tuple[str, ...],
                 optional: tuple[str, ...]) -> None:
    """A table with the ``required`` keys (each a list of 3 finite numbers) and ``optional`` ones."""
    keys = set(table) if isinstance(table, dict) else set()
    if not isinstance(table, dict) or keys - {*required, *optional} or not set(required) <= keys:
        raise ScenarioError(
            f"{origin}: '{where}' must be a table with {', '.join(required)}"
            f"{' and optionally ' + ', '.join(optional) if optional else ''}, got {table!r}"
        )
    for key in required:
        v = table[key]
        if not (isinstance(v, list) and len(v) == 3 and all(_is_number(x) and math.isfinite(x) for x in v)):
            raise ScenarioError(f"{origin}: '{where}.{key}' must be a list of 3 finite numbers, got {v!r}")


MAX_SERVO_STEP = 1.0  # wn h: a faster servo than this for its physics step h goes unstable


def _validate_servo(data: dict[str, Any], origin: str) -> None:
    """The MuJoCo servo must be slow against its physics step (the step that divides the
    control period, simulation/mujoco_plant.py): ``2 pi f h <= 1``."""
    mj = data["plant"]["mujoco"]
    dt = 1.0 / data["control"]["rate_hz"]
    h = dt / max(1, math.ceil(dt / (mj["physics_dt_ms"] * 1e-3) - 1e-9))
    wn_h = 2.0 * math.pi * mj["servo_bandwidth_hz"] * h
    if wn_h > MAX_SERVO_STEP:
        raise ScenarioError(
            f"{origin}: 'plant.mujoco.servo_bandwidth_hz' = {mj['servo_bandwidth_hz']} Hz is too fast "
            f"for the physics step of {h * 1e3:.3g} ms (2 pi f h = {wn_h:.2f} > {MAX_SERVO_STEP:g}, the "
            "servo would go unstable): lower it or 'plant.mujoco.physics_dt_ms'"
        )


def _section(data: dict[str, Any], dotted: str) -> dict[str, Any]:
    for part in dotted.split("."):
        data = data[part]
    return data


def _validate_holes(holes: object, origin: str) -> None:
    """``implant.holes``: tables of rcm_mm (3), axis (3, non-zero) and optionally radius_mm (> 0)."""
    for k, hole in enumerate(holes if isinstance(holes, list) else []):
        where = f"implant.holes[{k}]"
        _check_table(hole, where, origin, required=("rcm_mm", "axis"),
                     optional=("radius_mm", "bore_diameter_mm"))
        if math.hypot(*hole["axis"]) < 1e-9:
            raise ScenarioError(f"{origin}: '{where}.axis' must not be zero")
        for key, default in (("radius_mm", 5.0), ("bore_diameter_mm", 8.0)):
            r = hole.get(key, default)
            if not (_is_number(r) and math.isfinite(r) and r > 0):
                raise ScenarioError(f"{origin}: '{where}.{key}' must be positive, got {r!r}")


def _bound_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo == 0 and hi is None:
        return "positive (> 0)" if lo_open else "non-negative (>= 0)"
    if lo == 0:
        parts = ["positive (> 0)" if lo_open else "non-negative (>= 0)"]
    else:
        parts = [f"{'>' if lo_open else '>='} {lo}"] if lo is not None else []
    if hi is not None:
        parts.append(f"<= {hi}")
    return " and ".join(parts)


def _is_tick(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file's tables, or a one-line :class:`DataFileError` naming the file and the
    problem (unreadable, not UTF-8, malformed); ``what`` names the kind of file."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataFileError(f"{path}: cannot read {what}: {err.strerror or err}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise DataFileError(f"{path}: not a text (UTF-8) TOML file") from None
    except tomllib.TOMLDecodeError as err:
        raise DataFileError(f"{path}: malformed TOML: {err}") from None


def load_scenario(path: str | Path | None = None, *, force: bool = False) -> Scenario:
    """Read a scenario TOML file over the embedded default (``None``: the default).

    ``force``: skip every plausibility check that can be skipped (``[checks] allow`` set to
    all of :data:`PLAUSIBILITY_CHECKS`; the CLI's ``--force``).
    """
    default = _default_data()
    if path is None:
        if force:
            default["checks"]["allow"] = list(PLAUSIBILITY_CHECKS)
        return Scenario(default, None)
    p = Path(path)
    user = read_toml(p, "scenario file")
    version = user.get("schema_version", SCHEMA_VERSION)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ScenarioError(f"{p}: 'schema_version' must be an integer, got {version!r}")
    if version < 1:
        raise ScenarioError(f"{p}: 'schema_version' must be 1 or more, got {version}")
    if version > SCHEMA_VERSION:
        raise ScenarioError(
            f"{p}: scenario schema_version {version} is newer than this rcmsnake supports "
            f"({SCHEMA_VERSION}); upgrade rcmsnake"
        )
    data = _merge(default, user, "", str(p))
    if force:
        data["checks"]["allow"] = list(PLAUSIBILITY_CHECKS)
    for section, key in _FILE_KEYS:  # relative to the scenario file, recorded absolute
        name = data[section][key]
        if name and name != "default" and not Path(name).is_absolute():
            data[section][key] = str((p.parent / name).resolve())
    return Scenario(data, p)


def initial_configuration(robot: CoupledRobot, rcm: np.ndarray, axis: np.ndarray, depth: float,
                          seed: np.ndarray, cable: float, *, allow_below_base: bool = False) -> np.ndarray:
    """Arm joints that put the shaft through ``rcm`` along ``axis`` at insertion ``depth``.

    Solved by nonlinear least squares from ``seed`` (the joint vector's redundancy, a
    roll about the shaft, is settled near the seed). Raises ScenarioError if the arm
    cannot reach the pose within its joint limits, or (unless ``allow_below_base``) if the
    pose puts a joint or the flange below the arm's base plane (z < 0 of the base frame).
    """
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
    return np.append(sol.x, cable)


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


@dataclass(frozen=True, eq=False)
class Setup:
    """Everything a run needs, built from a scenario.

    Attributes:
        robot: The controller's coupled robot model.
        controller: The per-step controller with its fixtures.
        hole: The screw-hole frame (origin = RCM).
        q0: Initial configuration: shaft through the RCM at the initial depth, SDM straight.
        path_world: The path to follow, world frame [m] (N, 3).
        path_lines: The path file's line of each point (None for a built-in path).
        speed: Tip reference speed [m/s].
        radius: RCM radius epsilon [m].
        path_frame: The frame the path's points were given in ("hole" or "world").
    """

    robot: CoupledRobot
    controller: Controller
    hole: HoleFrame
    q0: np.ndarray
    path_world: np.ndarray
    path_lines: list[int] | None
    speed: float
    radius: float
    path_frame: str = "hole"


class Scenario:
    """A resolved scenario: ``data`` holds every key (the default where not given)."""

    def __init__(self, data: dict[str, Any], path: Path | None) -> None:
        self.data = data
        self.path = path
        _validate(data, self.origin)

    # -- helpers -------------------------------------------------------------------
    @property
    def origin(self) -> str:
        """Where the scenario came from, for messages: its file or "default scenario"."""
        return str(self.path) if self.path else "default scenario"

    def allows(self, check: str) -> bool:
        """Whether the plausibility check ``check`` is skipped ([checks] allow, or --force)."""
        if check not in PLAUSIBILITY_CHECKS:
            raise ScenarioError(f"unknown plausibility check {check!r} ({', '.join(PLAUSIBILITY_CHECKS)})")
        return check in self.data["checks"]["allow"]

    def with_overrides(self, **sections: dict[str, Any]) -> Scenario:
        """A copy with some keys replaced, checked like a file's (e.g. path={"speed_mm_s": 8})."""
        return Scenario(_merge(self.data, sections, "", self.origin), self.path)

    # -- the cup's holes -----------------------------------------------------------
    @property
    def hole_count(self) -> int:
        """Number of screw holes: [hole] (hole 0) and ``implant.holes`` (1, 2, ...)."""
        return 1 + len(self.data["implant"]["holes"])

    def hole_table(self, index: object) -> dict[str, Any]:
        """Hole ``index`` as a table {rcm_mm, axis, radius_mm} (world frame); any other index
        (not a whole number of an existing hole) raises ScenarioError."""
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < self.hole_count:
            raise ScenarioError(
                f"{self.origin}: there is no hole {index!r}: the cup has holes 0-{self.hole_count - 1} "
                "([hole] and implant.holes)"
            )
        h = self.data["hole"]
        if index == 0:
            return {"rcm_mm": list(h["rcm_mm"]), "axis": list(h["axis"]), "radius_mm": h["radius_mm"],
                    "bore_diameter_mm": h["bore_diameter_mm"]}
        extra = self.data["implant"]["holes"][index - 1]
        return {"rcm_mm": [float(x) for x in extra["rcm_mm"]], "axis": [float(x) for x in extra["axis"]],
                "radius_mm": float(extra.get("radius_mm", 5.0)),
                "bore_diameter_mm": float(extra.get("bore_diameter_mm", 8.0))}

    def holes(self) -> list[tuple[HoleFrame, float]]:
        """Every hole's frame and radius epsilon [m], hole 0 first."""
        out = []
        for i in range(self.hole_count):
            t = self.hole_table(i)
            out.append((HoleFrame(np.array(t["rcm_mm"]) * 1e-3, np.array(t["axis"], dtype=float)),
                        t["radius_mm"] * 1e-3))
        return out

    def through_hole(self, index: int) -> Scenario:
        """A copy whose run goes through hole ``index``: it becomes [hole] and the old [hole]
        takes its place in ``implant.holes`` (a swap; every hole stays in the scenario)."""
        target = self.hole_table(index)
        if index == 0:
            return self
        data = copy.deepcopy(self.data)
        data["implant"]["holes"][index - 1] = self.hole_table(0)
        data["hole"].update(target)
        if data["hole"]["safety_margin_mm"] >= data["hole"]["radius_mm"]:
            raise ScenarioError(
                f"{self.origin}: hole {index}'s radius_mm {target['radius_mm']} must exceed "
                f"hole.safety_margin_mm {data['hole']['safety_margin_mm']}"
            )
        return Scenario(data, self.path)

    # -- building ------------------------------------------------------------------
    def arm(self) -> DHArm:
        return ARM_PRESETS[self.data["robot"]["arm"]]()

    def sdm(self) -> SDMModel:
        name = self.data["robot"]["sdm_calibration"]
        if name == "default":
            return SDMModel.default()
        model = SDMModel.load(name)
        if not self.allows("bent_calibration"):
            lo = model.cable_range[0]
            tip = model.tip(lo) * 1e3
            problem = straight_tip_problem(lo * 1e3, float(tip[0]), float(tip[2]))
            if problem:
                raise ScenarioError(f"{self.origin}: 'robot.sdm_calibration' {name}: {problem}"
                                    + _override("bent_calibration"))
        return model

    def robot(self) -> CoupledRobot:
        r = self.data["robot"]
        return CoupledRobot(self.arm(), self.sdm(), tool_length=r["tool_length_mm"] * 1e-3,
                            roll=math.radians(r["roll_deg"]))

    def _check_plant_calibration(self) -> None:
        """The raw calibration data of the "data" plant has a straight tip on the shaft axis
        (the ``bent_calibration`` check, as for the controller's calibration JSON)."""
        pl = self.data["plant"]
        if pl["model"] != "data" or pl["calibration_csv"] == "default" or self.allows("bent_calibration"):
            return
        from ..calibration.fit import read_calibration_csv, straight_tip_check

        problem = straight_tip_check(read_calibration_csv(pl["calibration_csv"]))
        if problem:
            raise ScenarioError(f"{self.origin}: 'plant.calibration_csv' {pl['calibration_csv']}: {problem}"
                                + _override("bent_calibration"))

    def hole(self) -> HoleFrame:
        h = self.data["hole"]
        return HoleFrame(np.array(h["rcm_mm"]) * 1e-3, np.array(h["axis"], dtype=float))

    def fixtures(self, robot: CoupledRobot, hole: HoleFrame) -> list[Fixture]:
        d = self.data
        h, ins, fx, lim = d["hole"], d["insertion"], d["fixtures"], d["limits"]
        rcm = hole.origin
        out: list[Fixture] = [
            VirtualRCM(rcm, h["radius_mm"] * 1e-3, sides=h["polygon_sides"],
                       safety_margin=h["safety_margin_mm"] * 1e-3),
            InsertionLimits(rcm, ins["min_depth_mm"] * 1e-3, ins["max_depth_mm"] * 1e-3),
            CableLimits(robot, fx["cable_min_mm"] * 1e-3, fx["cable_max_mm"] * 1e-3),
            JointPositionLimits(robot),
            JointVelocityLimits(robot, cable_speed=lim["cable_speed_mm_s"] * 1e-3,
                                arm_speeds=np.radians(lim["joint_speed_deg_s"])
                                if lim["joint_speed_deg_s"] else None,
                                scale=lim["speed_scale"]),
            ShaftConeFixture(hole.axis, math.radians(fx["cone_max_deg"])),
        ]
        for k, plane in enumerate(fx["planes"]):  # checked by _validate
            out.append(PlaneFixture(np.array(plane["point_mm"], dtype=float) * 1e-3,
                                    np.array(plane["normal"], dtype=float),
                                    body=plane.get("body", "tip"), name=f"plane{k}"))
        return out

    def controller(self, robot: CoupledRobot, hole: HoleFrame) -> Controller:
        c = self.data["control"]
        weights = [c["weight_arm_mm_per_rad"] * 1e-3] * 6 + [c["weight_cable"]]
        tasks = [ShaftCenteringTask(hole.origin, c["centering_gain"])] if c["centering_gain"] > 0 else []
        return Controller(robot, self.fixtures(robot, hole), dt=1.0 / c["rate_hz"], weights=weights,
                          max_tip_step=c["max_tip_step_mm"] * 1e-3, solver=c["solver"],
                          max_backtracks=c["max_backtracks"], tasks=tasks)

    def path_points(self, hole: HoleFrame) -> tuple[np.ndarray, list[int] | None]:
        """The path in the world frame [m], (N, 3), and each point's line in the path file
        (None for a built-in path)."""
        points, lines, _ = self.path_and_frame(hole)
        return points, lines

    def path_and_frame(self, hole: HoleFrame) -> tuple[np.ndarray, list[int] | None, str]:
        """The path in the world frame [m] (N, 3), each point's line in the path file (None
        for a built-in path) and the frame its points were given in.

        ``path.frame = "auto"`` takes the frame a path CSV records (``# frame = world``), else
        the hole frame; an explicit frame that contradicts the file's record is an error.
        """
        p = self.data["path"]
        kind, frame = p["kind"], p["frame"]
        lines = None
        if kind == "csv":
            csv = read_path_csv_file(p["file"])
            points, lines = csv.points, csv.lines
            if csv.frame is not None and frame not in ("auto", csv.frame):
                raise ScenarioError(
                    f"{p['file']}: the file records frame {csv.frame!r} ('# frame = {csv.frame}') but "
                    f"path.frame = {frame!r} was asked (--path-frame {frame}): drop the option, or "
                    "fix the file's frame line"
                )
            if frame == "auto":
                frame = csv.frame or "hole"
        else:
            points = BUILTIN_PATHS[kind]()
            if frame == "auto":
                frame = "hole"
        return (hole.to_world(points) if frame == "hole" else points), lines, frame

    def check_run_length(self, duration: float, what: str) -> None:
        """Refuse a run of more than an hour of path or 10^6 control ticks (the ``long_run``
        check): ``duration`` [s] of ``what`` at ``control.rate_hz``."""
        if self.allows("long_run"):
            return
        rate = self.data["control"]["rate_hz"]
        ticks = duration * rate
        if ticks <= MAX_RUN_TICKS and duration <= MAX_RUN_S:
            return
        speed = self.data["path"]["speed_mm_s"]
        fit = max(ticks / MAX_RUN_TICKS, duration / MAX_RUN_S)  # how much faster would fit
        hint = did_you_mean(speed, speed * fit, PLAUSIBLE_TIP_SPEED_MM_S, "mm/s", (1e3,))  # m/s?
        hint = (f"'path.speed_mm_s' = {speed:g} mm/s: {hint}" if hint
                else "check path.speed_mm_s (mm/s), control.rate_hz and the path's length (mm)")
        raise ScenarioError(
            f"{self.origin}: {what} takes {duration:.4g} s ({duration / 3600:.3g} h), "
            f"{ticks:.3g} control ticks at {rate:g} Hz (at most {MAX_RUN_TICKS:.0e} ticks and "
            f"{MAX_RUN_S / 3600:g} h): {hint}" + _override("long_run")
        )

    def build(self) -> Setup:
        """Build robot, fixtures, controller, initial configuration and path."""
        try:
            robot = self.robot()
            hole = self.hole()
            controller = self.controller(robot, hole)
        except ScenarioError:
            raise
        except RcmSnakeError as err:
            raise ScenarioError(f"{self.origin}: {err}") from None
        d = self.data
        cable0 = d["fixtures"]["cable_min_mm"] * 1e-3
        seed = np.radians(d["robot"]["seed_joints_deg"])
        arm = robot.arm
        if np.any(seed < arm.q_min) or np.any(seed > arm.q_max):
            raise ScenarioError(
                f"{self.origin}: 'robot.seed_joints_deg' {d['robot']['seed_joints_deg']} lies "
                f"outside the {arm.name}'s joint limits "
                f"[{np.degrees(arm.q_min[0]):.0f}, {np.degrees(arm.q_max[0]):.0f}] deg"
            )
        depth = d["insertion"]["initial_depth_mm"] * 1e-3
        try:
            q0 = initial_configuration(robot, hole.origin, hole.axis, depth, seed, cable0,
                                       allow_below_base=self.allows("below_base"))
        except ScenarioError as err:
            raise ScenarioError(f"{self.origin}: {err}") from None
        self._check_plant_calibration()
        speed = d["path"]["speed_mm_s"] * 1e-3
        path, lines, frame = self.path_and_frame(hole)
        length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        self.check_run_length(length / speed, f"the path ({length * 1e3:.0f} mm at path.speed_mm_s)")
        return Setup(robot, controller, hole, q0, path, lines, speed, d["hole"]["radius_mm"] * 1e-3,
                     frame)
