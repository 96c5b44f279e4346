"""The scenario schema's checks, run once when a scenario is made: a user's tables read over
the default's (the default's keys and types are the schema: an unknown key, a wrong type or
length is an error), then the ranges, the choices, the cross-key consistency and the
plausibility checks. Each error is one line naming the file and the key.
"""

from __future__ import annotations

import copy
import math
from typing import Any, TypeGuard

import numpy as np

from ..errors import InputError, ScenarioError
from ..kinematics.arm import ARM_PRESETS
from ..planning.paths import BUILTIN_PATHS
from ..validation import did_you_mean, rigid_transform
from .settings import MS

__all__ = ["MAX_PATH_SPEED_MM_S", "MAX_RATE_HZ", "MIN_RATE_HZ", "PLAUSIBILITY_CHECKS", "TOOL_LENGTH_MM"]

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
    h = dt / max(1, math.ceil(dt / (mj["physics_dt_ms"] * MS) - 1e-9))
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
