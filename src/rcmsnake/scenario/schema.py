"""Scenario files (TOML) -> the objects of a run; the embedded default scenario.

A scenario names the robot, the screw hole (RCM), the fixtures, the controller's
settings, the speed limits, the path and the plant, all with units in the key names.
A user file is read over the embedded default (``rcmsnake scenario --dump`` prints it):
keys left out keep their default, an unknown key, a wrong type or a wrong length is an
error naming the file and the key.

This module reads the file and builds a run's objects; the checks are
:mod:`~rcmsnake.scenario.validate`'s, the SI settings (the one mm -> m conversion)
:mod:`~rcmsnake.scenario.settings`', the initial pose :mod:`~rcmsnake.scenario.pose`'s.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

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
from ..errors import DataFileError, RcmSnakeError, ScenarioError
from ..kinematics.arm import ARM_PRESETS, DHArm
from ..kinematics.robot import CoupledRobot
from ..kinematics.sdm import SDMModel
from ..planning.paths import BUILTIN_PATHS, HoleFrame, read_path_csv_file
from ..validation import did_you_mean, straight_tip_problem
from .pose import initial_configuration
from .settings import HoleSettings, ScenarioSettings, settings_from_data
from .validate import PLAUSIBILITY_CHECKS, _merge, _override, _validate

__all__ = [
    "PLAUSIBILITY_CHECKS",
    "Scenario",
    "Setup",
    "default_scenario_text",
    "initial_configuration",
    "load_scenario",
]

SCHEMA_VERSION = 1
# A run longer than this many control ticks or seconds of path is a slip of a speed or a rate
# (0.005 mm/s: 2.56 million ticks and a 460 MB trajectory.csv), not a plan.
MAX_RUN_TICKS = 1_000_000
MAX_RUN_S = 3600.0
PLAUSIBLE_TIP_SPEED_MM_S = 100.0  # [mm/s] the fastest tip speed a "did you mean" suggests
# Keys naming a file: resolved against the scenario file's folder when read.
_FILE_KEYS = (("robot", "sdm_calibration"), ("path", "file"), ("plant", "calibration_csv"),
              ("collision", "lesion"), ("collision", "free_space"))

def default_scenario_text() -> str:
    """The embedded default scenario, as TOML text."""
    return resources.files("rcmsnake").joinpath("scenario/default.toml").read_text("utf-8")


def _default_data() -> dict[str, Any]:
    return tomllib.loads(default_scenario_text())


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
    """A resolved scenario, checked once when made.

    Attributes:
        settings: Every setting in SI units (:class:`~rcmsnake.scenario.settings.ScenarioSettings`):
            what the rest of rcmsnake computes from.
        data: The scenario document, every key (the default where not given) as in the file
            (mm, deg): for dumping, recording, hashing and :meth:`with_overrides`, not for
            computing.
        path: The scenario file (None: the embedded default).
    """

    def __init__(self, data: dict[str, Any], path: Path | None) -> None:
        self.data = data
        self.path = path
        _validate(data, self.origin)
        self.settings: ScenarioSettings = settings_from_data(data)
        if self.settings.collision.enabled:  # cross-key geometry: the body must pass the bores
            from ..planning.freespace import CollisionSettings

            CollisionSettings.from_settings(self.settings, self.origin)

    # -- helpers -------------------------------------------------------------------
    @property
    def origin(self) -> str:
        """Where the scenario came from, for messages: its file or "default scenario"."""
        return str(self.path) if self.path else "default scenario"

    def allows(self, check: str) -> bool:
        """Whether the plausibility check ``check`` is skipped ([checks] allow, or --force)."""
        if check not in PLAUSIBILITY_CHECKS:
            raise ScenarioError(f"unknown plausibility check {check!r} ({', '.join(PLAUSIBILITY_CHECKS)})")
        return check in self.settings.checks.allow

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
        return [(_frame(h), h.radius) for h in self.settings.holes]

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
        return ARM_PRESETS[self.settings.robot.arm]()

    def sdm(self) -> SDMModel:
        name = self.settings.robot.sdm_calibration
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
        r = self.settings.robot
        return CoupledRobot(self.arm(), self.sdm(), tool_length=r.tool_length, roll=r.roll)

    def _check_plant_calibration(self) -> None:
        """The raw calibration data of the "data" plant has a straight tip on the shaft axis
        (the ``bent_calibration`` check, as for the controller's calibration JSON)."""
        pl = self.settings.plant
        if pl.model != "data" or pl.calibration_csv == "default" or self.allows("bent_calibration"):
            return
        from ..calibration.fit import read_calibration_csv, straight_tip_check

        problem = straight_tip_check(read_calibration_csv(pl.calibration_csv))
        if problem:
            raise ScenarioError(f"{self.origin}: 'plant.calibration_csv' {pl.calibration_csv}: {problem}"
                                + _override("bent_calibration"))

    def hole(self) -> HoleFrame:
        return _frame(self.settings.hole)

    def fixtures(self, robot: CoupledRobot, hole: HoleFrame) -> list[Fixture]:
        st = self.settings
        h, ins, fx, lim = st.hole, st.insertion, st.fixtures, st.limits
        rcm = hole.origin
        out: list[Fixture] = [
            VirtualRCM(rcm, h.radius, sides=h.polygon_sides, safety_margin=h.safety_margin),
            InsertionLimits(rcm, ins.min_depth, ins.max_depth),
            CableLimits(robot, fx.cable_min, fx.cable_max),
            JointPositionLimits(robot),
            JointVelocityLimits(robot, cable_speed=lim.cable_speed,
                                arm_speeds=np.array(lim.joint_speeds) if lim.joint_speeds else None,
                                scale=lim.speed_scale),
            ShaftConeFixture(hole.axis, fx.cone_max),
        ]
        for k, plane in enumerate(fx.planes):
            out.append(PlaneFixture(np.array(plane.point), np.array(plane.normal), body=plane.body,
                                    name=f"plane{k}"))
        return out

    def controller(self, robot: CoupledRobot, hole: HoleFrame) -> Controller:
        c = self.settings.control
        weights = [c.weight_arm] * 6 + [c.weight_cable]
        tasks = [ShaftCenteringTask(hole.origin, c.centering_gain)] if c.centering_gain > 0 else []
        return Controller(robot, self.fixtures(robot, hole), dt=c.dt, weights=weights,
                          max_tip_step=c.max_tip_step, solver=c.solver,
                          max_backtracks=c.max_backtracks, tasks=tasks)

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
        p = self.settings.path
        kind, frame = p.kind, p.frame
        lines = None
        if kind == "csv":
            csv = read_path_csv_file(p.file)
            points, lines = csv.points, csv.lines
            if csv.frame is not None and frame not in ("auto", csv.frame):
                raise ScenarioError(
                    f"{p.file}: the file records frame {csv.frame!r} ('# frame = {csv.frame}') but "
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
        rate = self.settings.control.rate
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
        d, st = self.data, self.settings
        cable0 = st.fixtures.cable_min
        seed = np.array(st.robot.seed_joints)
        arm = robot.arm
        if np.any(seed < arm.q_min) or np.any(seed > arm.q_max):
            raise ScenarioError(
                f"{self.origin}: 'robot.seed_joints_deg' {d['robot']['seed_joints_deg']} lies "
                f"outside the {arm.name}'s joint limits "
                f"[{np.degrees(arm.q_min[0]):.0f}, {np.degrees(arm.q_max[0]):.0f}] deg"
            )
        depth = st.insertion.initial_depth
        try:
            q0 = initial_configuration(robot, hole.origin, hole.axis, depth, seed, cable0,
                                       allow_below_base=self.allows("below_base"))
        except ScenarioError as err:
            raise ScenarioError(f"{self.origin}: {err}") from None
        self._check_plant_calibration()
        speed = st.path.speed
        path, lines, frame = self.path_and_frame(hole)
        length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        self.check_run_length(length / speed, f"the path ({length * 1e3:.0f} mm at path.speed_mm_s)")
        return Setup(robot, controller, hole, q0, path, lines, speed, st.hole.radius, frame)


def _frame(hole: HoleSettings) -> HoleFrame:
    return HoleFrame(np.array(hole.rcm), np.array(hole.axis, dtype=float))
