"""A scenario's settings as frozen values in SI units (m, rad, s), converted in one place.

The scenario file names its units in its keys (``max_depth_mm``, ``cone_max_deg``); the
rest of rcmsnake computes in SI. :func:`settings_from_data` is the one conversion between
the two: it reads a scenario's checked tables (:mod:`rcmsnake.scenario.schema` validates
them first, naming the file and the key) into the frozen dataclasses below, and every
module reads ``scenario.settings``, never the TOML tables. A field drops the key's unit
suffix and holds the value in SI (``insertion.max_depth_mm = 55`` is
``settings.insertion.max_depth == 0.055`` [m]). Sequences are tuples, so a value cannot
be changed behind the controller's back; a new value is ``dataclasses.replace`` or a
scenario with overrides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from ..validation import finite_scalar

__all__ = [
    "ChecksSettings", "CollisionGeometry", "ControlSettings", "FaultSettings", "FixtureSettings",
    "HoleSettings", "InsertionSettings", "LesionSettings", "LimitSettings", "MujocoSettings",
    "PathSettings", "PlaneSettings", "PlantSettings", "RobotSettings", "ScenarioSettings",
    "SensingSettings", "settings_from_data",
]

MM = 1e-3  # [m] per mm: the scenario file's lengths
MS = 1e-3  # [s] per ms
DEFAULT_HOLE_RADIUS_MM = 5.0  # an implant.holes entry without radius_mm
DEFAULT_BORE_MM = 8.0  # ... without bore_diameter_mm (the published cup's 8 mm bores)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class RobotSettings:
    """``[robot]``: arm preset, tool length [m], SDM roll [rad], calibration, seed joints [rad]."""

    arm: str
    tool_length: float
    roll: float
    sdm_calibration: str
    seed_joints: tuple[float, ...]


@dataclass(frozen=True)
class HoleSettings:
    """One screw hole (the RCM): point [m] and axis in the world, radius epsilon [m], bore
    diameter [m]; the RCM polygon's sides and safety margin [m] are ``[hole]``'s for every hole."""

    rcm: Vec3
    axis: Vec3
    radius: float
    bore_diameter: float
    polygon_sides: int
    safety_margin: float


@dataclass(frozen=True)
class InsertionSettings:
    """``[insertion]``: snake-base depths past the RCM along the shaft [m]."""

    initial_depth: float
    min_depth: float
    max_depth: float


@dataclass(frozen=True)
class PlaneSettings:
    """A ``fixtures.planes`` half-space: a point on it [m], its normal, the body it holds."""

    point: Vec3
    normal: Vec3
    body: str = "tip"


@dataclass(frozen=True)
class FixtureSettings:
    """``[fixtures]``: shaft cone half-angle [rad], cable range [m], extra planes."""

    cone_max: float
    cable_min: float
    cable_max: float
    planes: tuple[PlaneSettings, ...] = ()


@dataclass(frozen=True)
class ControlSettings:
    """``[control]``: rate [Hz], QP backend, largest tip step [m], arm weight [m/rad], cable
    weight (m of tip per m of cable), centering gain, line-search backtracks."""

    rate: float
    solver: str
    max_tip_step: float
    weight_arm: float
    weight_cable: float
    centering_gain: float
    max_backtracks: int

    @property
    def dt(self) -> float:
        """The control period [s]."""
        return 1.0 / self.rate


@dataclass(frozen=True)
class LimitSettings:
    """``[limits]``: arm joint speeds [rad/s] (None: the arm's published ones), cable speed
    [m/s], the scale applied to all of them."""

    joint_speeds: tuple[float, ...] | None
    cable_speed: float
    speed_scale: float


@dataclass(frozen=True)
class PathSettings:
    """``[path]``: kind, CSV file, frame, tip speed [m/s], settling time allowed [s]."""

    kind: str
    file: str
    frame: str
    speed: float
    settle_max: float


@dataclass(frozen=True)
class MujocoSettings:
    """Servo and tool of the MuJoCo arm (the scenario's ``[plant.mujoco]``, in SI units).

    Attributes:
        servo_bandwidth: Natural frequency of each joint's position servo [Hz].
        damping_ratio: The servo's damping ratio.
        velocity_feedforward: Feed the command's joint velocity to the servo.
        physics_dt: Physics step [s] (rounded so that it divides the control period).
        gravity_compensation: Compensate gravity through the actuators.
        decoupling: Cancel the joints' inertial coupling (a computed-torque servo,
            ``tau = M(q) (wn^2 e + 2 zeta wn e')``); off: independent joint servos, each
            disturbed by the others' accelerations.
        plan_from: What :meth:`~rcmsnake.simulation.mujoco_plant.MujocoPlant.predicted_q`
            returns: ``"command"`` (the servo reference the arm is driven to, as RTDE's
            target q) or ``"encoder"`` (the measured joints); both plus the commands still
            in flight.
        shaft_mass, unit_mass, sdm_mass: The tool's masses [kg].
    """

    servo_bandwidth: float = 10.0
    damping_ratio: float = 1.0
    velocity_feedforward: bool = True
    physics_dt: float = 1e-3
    gravity_compensation: bool = True
    decoupling: bool = True
    plan_from: str = "command"
    shaft_mass: float = 0.15
    unit_mass: float = 0.5
    sdm_mass: float = 0.005

    def __post_init__(self) -> None:
        finite_scalar(self.servo_bandwidth, "servo_bandwidth", lo=0.0, lo_open=True, unit="Hz")
        finite_scalar(self.damping_ratio, "damping_ratio", lo=0.0, lo_open=True)
        finite_scalar(self.physics_dt, "physics_dt", lo=0.0, lo_open=True, unit="s")
        for name in ("shaft_mass", "unit_mass", "sdm_mass"):
            finite_scalar(getattr(self, name), name, lo=0.0, unit="kg")
        for name in ("velocity_feedforward", "gravity_compensation", "decoupling"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.plan_from not in PLAN_FROM:
            raise InputError(f"plan_from must be one of {', '.join(PLAN_FROM)}, got {self.plan_from!r}")


PLAN_FROM = ("command", "encoder")


@dataclass(frozen=True)
class PlantSettings:
    """``[plant]``: the SDM model, its raw data, cable dead band [m], joint noise [rad],
    cable noise [m], command lag [ticks], seed, the arm plant and its MuJoCo settings."""

    model: str
    calibration_csv: str
    backlash: float
    joint_noise: float
    cable_noise: float
    lag_ticks: int
    seed: int
    arm: str
    mujoco: MujocoSettings


@dataclass(frozen=True)
class SensingSettings:
    """``[sensing]``: the tip sensor (noise, gate [m]) and x-ray registration (period,
    latency [s], error, bias and backlash priors [m])."""

    tip_sensor: bool
    tip_noise: float
    gate: float
    xray_period: float
    xray_latency: float
    xray_error: float
    xray_bias_prior: float
    xray_backlash_prior: float


@dataclass(frozen=True)
class FaultSettings:
    """``[faults]``: solver outage ticks, tip-measurement jump ticks and size [m], cable
    stick ``[start, stop)`` tick ranges."""

    solver_fail_ticks: tuple[int, ...] = ()
    sensor_jump_ticks: tuple[int, ...] = ()
    sensor_jump: float = 0.0
    cable_stick_ticks: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True)
class LesionSettings:
    """``[lesion]``: the lesion file's frame, the voxel edge, cutter radius, lane spacing
    (0: derived), over-cut tolerance [m], a sweep's least hole gain, the CT -> world
    transform (a 4x4 in the file's mm, applied by the lesion reader; None: none), the label.
    """

    frame: str
    voxel: float
    cutter_radius: float
    spacing: float
    overcut_tolerance: float
    min_hole_gain: float
    to_world_mm: tuple[tuple[float, ...], ...] | None
    label: int

    @property
    def sweep_margin(self) -> float:
        """[m] Room a sweep's lesion grid needs around the lesion: the cutter may reach
        ``cutter_radius + overcut_tolerance`` past it, plus two voxels for the over-cut
        accounting."""
        return self.cutter_radius + self.overcut_tolerance + 2 * self.voxel


@dataclass(frozen=True)
class ChecksSettings:
    """``[checks]``: the plausibility checks skipped."""

    allow: tuple[str, ...] = ()


@dataclass(frozen=True)
class CollisionGeometry:
    """``[collision]`` as given, SI: diameters, lengths and clearances [m] (the bores are the
    holes'); :class:`~rcmsnake.planning.freespace.CollisionSettings` derives the radii and
    checks that the body passes the bores. ``channel_depth`` None: derived from the lesion;
    ``shaft_diameter`` None: the SDM's. ``lesion``, ``free_space``: the files of a
    ``simulate`` run's free space (None: not given)."""

    enabled: bool
    sdm_diameter: float
    sdm_length: float
    shaft_diameter: float | None
    body_in: str
    channel_clearance: float
    channel_depth: float | None
    cup_thickness: float
    lesion: str | None = None
    free_space: str | None = None
    allow_bone_cut: bool = False  # sweeps: the cutter may touch bone (planning/sweep_collision.py)


@dataclass(frozen=True)
class ScenarioSettings:
    """Every setting of a scenario, SI. ``holes``: every screw hole, hole 0 (= ``hole``,
    ``[hole]``) first, then ``implant.holes``."""

    schema_version: int
    robot: RobotSettings
    hole: HoleSettings
    holes: tuple[HoleSettings, ...]
    insertion: InsertionSettings
    fixtures: FixtureSettings
    control: ControlSettings
    limits: LimitSettings
    path: PathSettings
    plant: PlantSettings
    sensing: SensingSettings
    faults: FaultSettings
    lesion: LesionSettings
    checks: ChecksSettings
    collision: CollisionGeometry


def _vec(values: Any, scale: float = 1.0) -> Vec3:
    x, y, z = (float(v) * scale for v in values)
    return (x, y, z)


def _hole(table: dict[str, Any], polygon_sides: int, safety_margin: float) -> HoleSettings:
    return HoleSettings(
        rcm=_vec(table["rcm_mm"], MM), axis=_vec(table["axis"]),
        radius=float(table.get("radius_mm", DEFAULT_HOLE_RADIUS_MM)) * MM,
        bore_diameter=float(table.get("bore_diameter_mm", DEFAULT_BORE_MM)) * MM,
        polygon_sides=polygon_sides, safety_margin=safety_margin)


def settings_from_data(data: dict[str, Any]) -> ScenarioSettings:
    """The settings of a scenario's tables, checked by the schema (every key present)."""
    r, h, ins, fx = data["robot"], data["hole"], data["insertion"], data["fixtures"]
    c, lim, p, pl = data["control"], data["limits"], data["path"], data["plant"]
    s, f, les, col = data["sensing"], data["faults"], data["lesion"], data["collision"]
    mj = pl["mujoco"]
    sides, margin = int(h["polygon_sides"]), h["safety_margin_mm"] * MM
    hole0 = _hole(h, sides, margin)
    return ScenarioSettings(
        schema_version=int(data.get("schema_version", 1)),
        robot=RobotSettings(
            arm=r["arm"], tool_length=r["tool_length_mm"] * MM, roll=math.radians(r["roll_deg"]),
            sdm_calibration=r["sdm_calibration"],
            seed_joints=tuple(math.radians(v) for v in r["seed_joints_deg"])),
        hole=hole0,
        holes=(hole0, *(_hole(t, sides, margin) for t in data["implant"]["holes"])),
        insertion=InsertionSettings(ins["initial_depth_mm"] * MM, ins["min_depth_mm"] * MM,
                                    ins["max_depth_mm"] * MM),
        fixtures=FixtureSettings(
            cone_max=math.radians(fx["cone_max_deg"]), cable_min=fx["cable_min_mm"] * MM,
            cable_max=fx["cable_max_mm"] * MM,
            planes=tuple(PlaneSettings(_vec(q["point_mm"], MM), _vec(q["normal"]), q.get("body", "tip"))
                         for q in fx["planes"])),
        control=ControlSettings(
            rate=c["rate_hz"], solver=c["solver"], max_tip_step=c["max_tip_step_mm"] * MM,
            weight_arm=c["weight_arm_mm_per_rad"] * MM, weight_cable=c["weight_cable"],
            centering_gain=c["centering_gain"], max_backtracks=c["max_backtracks"]),
        limits=LimitSettings(
            joint_speeds=tuple(math.radians(v) for v in lim["joint_speed_deg_s"])
            if lim["joint_speed_deg_s"] else None,
            cable_speed=lim["cable_speed_mm_s"] * MM, speed_scale=lim["speed_scale"]),
        path=PathSettings(kind=p["kind"], file=p["file"], frame=p["frame"], speed=p["speed_mm_s"] * MM,
                          settle_max=p["settle_max_s"]),
        plant=PlantSettings(
            model=pl["model"], calibration_csv=pl["calibration_csv"], backlash=pl["backlash_mm"] * MM,
            joint_noise=pl["joint_noise_rad"], cable_noise=pl["cable_noise_mm"] * MM,
            lag_ticks=pl["lag_ticks"], seed=pl["seed"], arm=pl["arm"],
            mujoco=MujocoSettings(
                servo_bandwidth=float(mj["servo_bandwidth_hz"]), damping_ratio=float(mj["damping_ratio"]),
                velocity_feedforward=bool(mj["velocity_feedforward"]),
                physics_dt=float(mj["physics_dt_ms"]) * MS,
                gravity_compensation=bool(mj["gravity_compensation"]), decoupling=bool(mj["decoupling"]),
                plan_from=str(mj["plan_from"]), shaft_mass=float(mj["shaft_mass_kg"]),
                unit_mass=float(mj["unit_mass_kg"]), sdm_mass=float(mj["sdm_mass_kg"]))),
        sensing=SensingSettings(
            tip_sensor=s["tip_sensor"], tip_noise=s["tip_noise_mm"] * MM, gate=s["gate_mm"] * MM,
            xray_period=s["xray_period_s"], xray_latency=s["xray_latency_s"],
            xray_error=s["xray_error_mm"] * MM, xray_bias_prior=s["xray_bias_prior_mm"] * MM,
            xray_backlash_prior=s["xray_backlash_prior_mm"] * MM),
        faults=FaultSettings(
            solver_fail_ticks=tuple(f["solver_fail_ticks"]), sensor_jump_ticks=tuple(f["sensor_jump_ticks"]),
            sensor_jump=f["sensor_jump_mm"] * MM,
            cable_stick_ticks=tuple((int(a), int(b)) for a, b in f["cable_stick_ticks"])),
        lesion=LesionSettings(
            frame=les["frame"], voxel=les["voxel_mm"] * MM, cutter_radius=les["cutter_radius_mm"] * MM,
            spacing=les["spacing_mm"] * MM, overcut_tolerance=les["overcut_tolerance_mm"] * MM,
            min_hole_gain=les["min_hole_gain"],
            to_world_mm=tuple(tuple(float(v) for v in row) for row in les["to_world"]) or None,
            label=les["label"]),
        checks=ChecksSettings(tuple(data["checks"]["allow"])),
        collision=CollisionGeometry(
            enabled=bool(col["enabled"]), sdm_diameter=col["sdm_diameter_mm"] * MM,
            sdm_length=col["sdm_length_mm"] * MM,
            shaft_diameter=col["shaft_diameter_mm"] * MM if col["shaft_diameter_mm"] > 0 else None,
            body_in=col["body_in"], channel_clearance=col["channel_clearance_mm"] * MM,
            channel_depth=col["channel_depth_mm"] * MM if col["channel_depth_mm"] > 0 else None,
            cup_thickness=col["cup_thickness_mm"] * MM,
            lesion=col["lesion"] or None, free_space=col["free_space"] or None,
            allow_bone_cut=bool(col["allow_bone_cut"])),
    )
