"""rcmsnake: constrained control of a UR5 + snake-like manipulator through a remote center of motion.

Implements Alambeigi et al., "Control of the Coupled Motion of a 6 DoF Robotic Arm and a
Continuum Manipulator for the Treatment of Pelvis Osteolysis", and extends it. The API is
SI (m, rad, s); the world frame is the arm's base frame.
"""

from .control.controller import Controller, QPProblem, StepResult, StepStatus
from .control.fixtures import (
    Bounds,
    CableLimits,
    Constraint,
    Fixture,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    PlaneFixture,
    ShaftConeFixture,
    VirtualRCM,
    rcm_distance,
)
from .control.fixtures.freespace import FreeSpaceDistance, FreeSpaceFixture
from .control.tasks import PostureTask, ShaftCenteringTask, TipPositionTask
from .errors import (
    CableRangeError,
    CalibrationError,
    DataFileError,
    InputError,
    RcmSnakeError,
    ScenarioError,
    SolverError,
    UnreachableError,
)
from .kinematics.arm import UR3, UR5, UR10, DHArm, UR5e
from .kinematics.body import BodyModel
from .kinematics.robot import CoupledRobot, RobotState
from .kinematics.sdm import ConstantCurvatureSDM, SDMModel
from .outputs import (
    OutputDirectory,
    StderrReporter,
    simulate,
    sweep,
    write_reach,
    write_simulation,
    write_sweep,
)
from .planning.collision_reach import CollisionReach, collision_reach
from .planning.freespace import CollisionSettings, FreeSpace
from .planning.lesion import Lesion, load_lesion, write_lesion_npz
from .planning.reach import HoleReach, ReachLimits, ReachReport, TipWorkspace, reach
from .reporting import SILENT, Reporter
from .scenario.schema import Scenario, Setup, load_scenario
from .scenario.settings import ScenarioSettings
from .simulation import (
    FaultInjector,
    JointCommand,
    KinematicPlant,
    MujocoPlant,
    MujocoSettings,
    Plant,
    Recorder,
    Run,
    RunSetup,
    RunStatistics,
    Sensor,
    SimulationResult,
    TickRecord,
    TipSensor,
    TrajectoryCsv,
    XraySensor,
    build_run,
    run_loop,
    run_simulation,
)
from .simulation.freespace_run import free_space_fixture
from .simulation.sweep import SweepResult, run_sweep

__version__ = "0.1.0"

__all__ = [
    "Bounds", "CableLimits", "CableRangeError", "CalibrationError", "ConstantCurvatureSDM",
    "Constraint", "Controller", "CoupledRobot", "DHArm", "DataFileError", "Fixture",
    "InputError", "InsertionLimits", "JointPositionLimits", "JointVelocityLimits",
    "PlaneFixture", "PostureTask", "QPProblem", "RcmSnakeError", "RobotState", "SDMModel",
    "Scenario", "ScenarioError", "ScenarioSettings", "Setup", "ShaftCenteringTask", "ShaftConeFixture",
    "SimulationResult", "SolverError", "StepResult", "StepStatus", "TipPositionTask", "UR3",
    "UR5", "UR10", "UR5e", "UnreachableError", "VirtualRCM", "__version__", "load_scenario",
    "rcm_distance", "simulate",
    # the run loop and its parts
    "FaultInjector", "JointCommand", "KinematicPlant", "OutputDirectory", "Plant", "Recorder", "Run",
    "RunStatistics", "Sensor", "TickRecord", "TipSensor", "TrajectoryCsv", "build_run", "run_loop",
    "MujocoPlant", "MujocoSettings", "XraySensor",
    # lesions and reach
    "HoleReach", "Lesion", "ReachLimits", "ReachReport", "TipWorkspace", "load_lesion", "reach",
    "write_lesion_npz",
    # jobs (results, no files) and the face's writers
    "RunSetup", "SILENT", "Reporter", "StderrReporter", "SweepResult", "run_simulation", "run_sweep",
    "sweep", "write_reach", "write_simulation", "write_sweep",
    # collision-aware reach (the body in free space)
    "BodyModel", "CollisionReach", "CollisionSettings", "FreeSpace", "collision_reach",
    # the free-space fixture (the body kept in F by the controller)
    "FreeSpaceDistance", "FreeSpaceFixture", "free_space_fixture",
]
