"""The arm on MuJoCo: link dynamics and joint position servos; the SDM kinematic on the flange.

:func:`build_spec` builds the arm with :class:`mujoco.MjSpec` from the preset's D-H table
and its dynamics table (:mod:`rcmsnake.kinematics.dynamics`), the tool's masses fixed to
the flange; :class:`MujocoPlant` drives it as a run loop's plant.

The model. Body ``link{i}`` turns about its own z axis (joint ``i``, at the body origin)
and carries the fixed part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` of the D-H transform as the pose
of the next body, so the site ``flange`` is the arm's D-H flange frame exactly. Each link's
inertial is placed from its D-H-frame centre of mass and principal moments. The tool is
three bodies welded to the flange: the actuation unit (a 10 cm, 4 cm-radius cylinder at
the flange), the shaft (a 4 mm-radius tube from the flange to the snake base) and the SDM
(a 3 mm-radius rod past the snake base, straight). No contacts; visual capsules only.

The servo. One position actuator per joint, ``tau = kp (ctrl - q) - kv qdot`` with
``kp = M_ii wn^2`` and ``kv = 2 zeta wn M_ii`` (``M_ii`` the joint's diagonal of the
mass matrix, armature included, at the initial configuration), integrated implicitly
(``implicitfast``) at the physics step. Gravity is compensated through the actuators
(``actuatorgravcomp``), so each joint's torque limit bounds the sum. Each control tick's
target is ramped linearly across the tick's physics steps; the velocity feed-forward
``dq / dt`` enters the same actuator as ``ctrl = ref + (kv/kp) v``, so
``tau = kp (ref - q) + kv (v - qdot)`` stays inside the same torque limit (a separate,
unlimited feed-forward motor runs away). The feed-forward is the command's own increment:
differences of successive targets diverge when the controller plans from the measured
joints.

Decoupling (on by default). Independent joint servos see each other's accelerations
through the off-diagonal mass matrix (and their own ``M_ii`` drift with the pose): joints
lag by different amounts, and a shaft whose joints lag differently leaves the RCM. With
``decoupling`` each physics step adds to ``ctrl`` the offset that makes the torque
``M(q) a``, ``a = wn^2 e + 2 zeta wn e'`` being what the diagonal servo asks of its joint:
a computed-torque servo, as model-based robot controllers are. Every joint's error then
follows the same second-order response, so the arm's lag is (to first order) the same
filter applied to the whole joint trajectory, and a trajectory that keeps the shaft
through the RCM still does after it.

The cable motor stays kinematic, as in the kinematic plant: speed-limited increments,
optional noise, a stuck-cable fault and a backlash dead band between motor and SDM.

``mujoco`` is an optional dependency (``pip install 'rcmsnake[mujoco]'``), imported only
when a model is built.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from ..errors import InputError, RcmSnakeError
from ..kinematics.dynamics import ArmDynamics, arm_dynamics
from ..kinematics.robot import CoupledRobot, RobotState
from ..scenario.settings import MujocoSettings  # [plant.mujoco], SI: the loader builds it
from ..validation import as_vector, finite_scalar
from .metrics import TimeHistogram
from .plants import JointCommand

__all__ = ["MujocoPlant", "MujocoSettings", "build_model", "build_spec", "import_mujoco"]

MAX_SERVO_STEP = 1.0  # wn h above this and the servo goes unstable (scenario/schema.py checks it too)
# The tool's geometry (see the module docstring) [m].
UNIT_RADIUS, UNIT_LENGTH = 0.04, 0.10
SHAFT_RADIUS = 0.004
SDM_RADIUS = 0.003


def import_mujoco() -> Any:
    """The ``mujoco`` module, or an RcmSnakeError naming the extra to install."""
    try:
        import mujoco
    except ImportError as err:
        raise RcmSnakeError(
            f"plant.arm = \"mujoco\" needs the mujoco package ({err}); install it with: "
            "pip install 'rcmsnake[mujoco]'"
        ) from err
    return mujoco


def _quat_rx(angle: float) -> list[float]:
    return [math.cos(0.5 * angle), math.sin(0.5 * angle), 0.0, 0.0]


def _rx(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rod(mass: float, radius: float, length: float) -> list[float]:
    """Principal moments of a solid cylinder along z [kg m^2]."""
    t = mass * (3.0 * radius**2 + length**2) / 12.0
    return [t, t, 0.5 * mass * radius**2]


def build_spec(robot: CoupledRobot, dynamics: ArmDynamics | None = None,
               settings: MujocoSettings = MujocoSettings()) -> Any:
    """The arm + tool as a :class:`mujoco.MjSpec` (not compiled; gains set by the plant).

    Args:
        robot: The coupled robot: its arm's D-H table, tool length and SDM length.
        dynamics: The arm's dynamics table (default: the preset of ``robot.arm.name``).
        settings: Tool masses and gravity compensation.
    """
    mujoco = import_mujoco()
    arm = robot.arm
    dyn = arm_dynamics(arm.name) if dynamics is None else dynamics
    spec = mujoco.MjSpec()
    spec.modelname = f"rcmsnake_{arm.name}"
    spec.compiler.degree = False  # joint ranges below are in radians
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    gravcomp = 1.0 if settings.gravity_compensation else 0.0

    parent = spec.worldbody
    pos, quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    for i in range(arm.dof):
        d, a, alpha = float(arm.d[i]), float(arm.a[i]), float(arm.alpha[i])
        body = parent.add_body(name=f"link{i + 1}", pos=pos, quat=quat)
        body.gravcomp = gravcomp
        # Centre of mass and principal axes: the link's D-H frame seen from the body frame.
        body.mass = float(dyn.masses[i])
        body.ipos = (np.array([a, 0.0, d]) + _rx(alpha) @ dyn.coms[i]).tolist()
        body.iquat = _quat_rx(alpha)
        body.inertia = dyn.inertias[i].tolist()
        body.explicitinertial = True
        joint = body.add_joint(name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.range = [float(arm.q_min[i]), float(arm.q_max[i])]
        joint.armature = float(dyn.armature[i])
        joint.actgravcomp = True  # gravity compensation counts against the torque limit
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.actfrcrange = [-float(dyn.torque_limits[i]), float(dyn.torque_limits[i])]
        # A visual capsule along the link's D-H offset (no mass, no contacts).
        if math.hypot(a, d) > 1e-9:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0, 0],
                          fromto=[0.0, 0.0, 0.0, a, 0.0, d], contype=0, conaffinity=0, group=1)
        act = spec.add_actuator(name=f"servo{i + 1}", target=f"joint{i + 1}")
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        parent = body
        pos, quat = [a, 0.0, d], _quat_rx(alpha)

    flange = parent.add_body(name="flange", pos=pos, quat=quat)
    flange.add_site(name="flange", pos=[0.0, 0.0, 0.0])
    length = robot.tool_length
    sdm_length = float(robot.sdm.tip(robot.sdm.cable_range[0])[2])
    parts = (
        ("unit", settings.unit_mass, 0.5 * UNIT_LENGTH, _rod(settings.unit_mass, UNIT_RADIUS, UNIT_LENGTH)),
        ("shaft", settings.shaft_mass, 0.5 * length, _rod(settings.shaft_mass, SHAFT_RADIUS, length)),
        ("sdm", settings.sdm_mass, length + 0.5 * sdm_length,
         _rod(settings.sdm_mass, SDM_RADIUS, sdm_length)),
    )
    for name, mass, z, inertia in parts:
        if mass <= 0.0:
            continue
        part = flange.add_body(name=name)
        part.gravcomp = gravcomp
        part.mass = mass
        part.ipos = [0.0, 0.0, z]
        part.inertia = inertia
        part.explicitinertial = True
    flange.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[SHAFT_RADIUS, 0, 0],
                    fromto=[0.0, 0.0, 0.0, 0.0, 0.0, length], contype=0, conaffinity=0, group=1)
    return spec


def substeps(dt: float, physics_dt: float) -> int:
    """Physics steps per control tick: the physics step is the largest that divides the
    control period and is at most ``physics_dt`` (to within rounding)."""
    return max(1, math.ceil(dt / physics_dt - 1e-9))


def build_model(robot: CoupledRobot, dt: float, dynamics: ArmDynamics | None = None,
                settings: MujocoSettings = MujocoSettings()) -> Any:
    """The compiled :class:`mujoco.MjModel` of :func:`build_spec`, its physics step a
    divisor of the control period ``dt`` [s]; servo gains are left to the plant."""
    spec = build_spec(robot, dynamics, settings)
    spec.option.timestep = dt / substeps(dt, settings.physics_dt)
    return spec.compile()


class MujocoPlant:
    """A coupled robot whose arm is simulated by MuJoCo (see the module docstring).

    Args:
        robot: The plant's kinematics (its SDM may differ from the controller's).
        q0: Initial configuration (7,), at rest.
        speed_limits: Speed limits ([rad/s] x6, [m/s]) the drives enforce on commands.
        dt: Control period [s].
        settings: Servo, physics step and tool.
        dynamics: The arm's dynamics table (default: the preset of ``robot.arm.name``).
        backlash: Cable dead band [m] between motor and SDM (0: none).
        joint_noise: Std of Gaussian noise on each tick's arm reference increment [rad].
        cable_noise: Std of Gaussian noise on each applied cable increment [m].
        lag_ticks: Commands reach the servos this many ticks late.
        seed: Seed of the noise generator.

    Attributes:
        model, data: The MuJoCo model and state.
        kp, kv: The servos' gains (6,) [N m/rad], [N m s/rad].
        physics_time: Wall time spent in the physics so far [s].
    """

    def __init__(self, robot: CoupledRobot, q0: object, *, speed_limits: object, dt: float,
                 settings: MujocoSettings = MujocoSettings(), dynamics: ArmDynamics | None = None,
                 backlash: float = 0.0, joint_noise: float = 0.0, cable_noise: float = 0.0,
                 lag_ticks: int = 0, seed: int = 0) -> None:
        mujoco = import_mujoco()
        self._mj = mujoco
        self.robot = robot
        self.settings = settings
        q = as_vector(q0, 7, "plant q0").copy()
        self.speed = as_vector(speed_limits, 7, "plant speed limits").copy()
        self.dt = finite_scalar(dt, "dt", lo=0.0, lo_open=True, unit="s")
        self.backlash = finite_scalar(backlash, "backlash", lo=0.0, unit="m")
        self.joint_noise = finite_scalar(joint_noise, "joint_noise", lo=0.0, unit="rad")
        self.cable_noise = finite_scalar(cable_noise, "cable_noise", lo=0.0, unit="m")
        if not isinstance(lag_ticks, int) or isinstance(lag_ticks, bool) or lag_ticks < 0:
            raise InputError(f"lag_ticks must be a non-negative integer, got {lag_ticks!r}")
        self._queue: deque[tuple[np.ndarray, np.ndarray, float]] = deque()
        self._lag = lag_ticks
        self._rng = np.random.default_rng(seed)
        self._lo = robot.q_min
        self._hi = robot.q_max
        if not (np.all(q >= self._lo) and np.all(q <= self._hi)):
            raise InputError("plant q0 lies outside the joint or cable limits")

        self.model = build_model(robot, self.dt, dynamics, settings)
        wn_h = 2.0 * math.pi * settings.servo_bandwidth * self.model.opt.timestep
        if wn_h > MAX_SERVO_STEP:
            raise InputError(f"servo bandwidth {settings.servo_bandwidth} Hz is too fast for the physics "
                             f"step {self.model.opt.timestep * 1e3:.3g} ms (2 pi f h = {wn_h:.2f} > "
                             f"{MAX_SERVO_STEP:g}): the servo would go unstable")
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = q[:6]
        mujoco.mj_forward(self.model, self.data)
        mass = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, mass)
        wn = 2.0 * math.pi * settings.servo_bandwidth
        inertia = np.diag(mass).copy()
        self._m0 = inertia
        self._mass = mass
        self.kp = inertia * wn**2
        self.kv = 2.0 * settings.damping_ratio * wn * inertia
        self.model.actuator_gainprm[:, 0] = self.kp
        self.model.actuator_biasprm[:, :3] = np.column_stack((np.zeros(6), -self.kp, -self.kv))
        self._m0_implicit = inertia + self.model.opt.timestep * self.kv
        self._lead = self.kv / self.kp  # ctrl = ref + lead * v puts kv * v into the torque
        self._n = substeps(self.dt, settings.physics_dt)
        # Each physics step's control is the ramp's value at the step's start: the
        # arm then tracks the ramp without lead or lag at constant velocity.
        self._ramp = np.arange(self._n) / self._n
        self.reference = q[:6].copy()  # the servos' reference (RTDE's target q)
        self.data.ctrl[:] = self.reference
        self.cable_motor = float(q[6])  # the cable encoder
        self.cable_effective = float(q[6])  # what the SDM bends with
        self.physics_time = 0.0
        self._times = TimeHistogram()
        self._torque_peak = np.zeros(6)  # largest |joint torque| so far, gravity included [N m]
        self._torque_limits = self.model.jnt_actfrcrange[:, 1].copy()

    @property
    def physics_dt(self) -> float:
        """The physics step in use [s]."""
        return float(self.model.opt.timestep)

    def read(self) -> np.ndarray:
        """Encoder readings (7,): the arm's joints and the cable motor."""
        return np.append(self.data.qpos[:6], self.cable_motor)

    def apply(self, command: JointCommand, *, cable_stuck: bool = False) -> None:
        """One control tick: the servos follow ``command.q_target`` (ramped across the
        tick, with the feed-forward ``command.dq / command.dt``); the cable motor moves by
        ``command.dq[6]``."""
        self._queue.append((np.asarray(command.q_target, dtype=float),
                            np.asarray(command.dq, dtype=float), float(command.dt)))
        if len(self._queue) <= self._lag:  # nothing has arrived yet: hold
            target, dq, period = np.append(self.reference, self.cable_motor), np.zeros(7), self.dt
        else:
            target, dq, period = self._queue.popleft()
        velocity = dq / period
        limit = self.speed * self.dt
        step = np.clip(target[:6] - self.reference, -limit[:6], limit[:6])
        if self.joint_noise:
            step += self._rng.normal(0.0, self.joint_noise, 6)
        start = self.reference
        self.reference = np.clip(start + step, self._lo[:6], self._hi[:6])
        self._move_cable(float(np.clip(dq[6], -limit[6], limit[6])), cable_stuck)

        feed = np.zeros(6)
        if self.settings.velocity_feedforward:
            feed = self._lead * np.clip(velocity[:6], -self.speed[:6], self.speed[:6])
        delta = self.reference - start
        model, data, mj_step = self.model, self.data, self._mj.mj_step
        decouple = self.settings.decoupling
        peak = self._torque_peak
        t0 = time.perf_counter()
        for r in self._ramp:
            ctrl = start + r * delta + feed
            if decouple:
                ctrl += self._coupling(ctrl)
            data.ctrl[:] = ctrl
            mj_step(model, data)
            np.maximum(peak, np.abs(data.qfrc_actuator), out=peak)
        elapsed = time.perf_counter() - t0
        self.physics_time += elapsed
        self._times.add(elapsed)

    def _coupling(self, ctrl: np.ndarray) -> np.ndarray:
        """The control offset that turns the independent joint servos into a computed-torque
        servo: each joint's torque ``kp e + kv e'`` (= ``M_ii(q0) a``) becomes ``(M(q) a)_i``,
        so every joint's error follows the same second-order response, whatever the others
        do. ``M(q)`` is MuJoCo's mass matrix at the last physics step's start; ``a`` is the
        step's acceleration under implicit damping, ``tau / (M_ii + h kv)``."""
        data = self.data
        # The implicit integrator damps within the step: a = tau / (M_ii + h kv).
        accel = (self.kp * (ctrl - data.qpos) - self.kv * data.qvel) / self._m0_implicit
        self._mj.mj_fullM(self.model, data, self._mass)
        return (self._mass @ accel - self._m0 * accel) / self.kp

    def _move_cable(self, step: float, stuck: bool) -> None:
        if self.cable_noise:
            step += float(self._rng.normal(0.0, self.cable_noise))
        if stuck:
            step = 0.0
        self.cable_motor = min(max(self.cable_motor + step, float(self._lo[6])), float(self._hi[6]))
        half = 0.5 * self.backlash  # dead band: the SDM follows once the slack is taken up
        if self.cable_motor - self.cable_effective > half:
            self.cable_effective = self.cable_motor - half
        elif self.cable_effective - self.cable_motor > half:
            self.cable_effective = self.cable_motor + half

    def metrics(self) -> dict[str, Any]:
        """The arm's figures for ``metrics.json``: physics step, time per tick, torques."""
        st = self.settings
        return {
            "arm": "mujoco",
            "physics_dt_ms": self.physics_dt * 1e3,
            "physics_steps_per_tick": self._n,
            "physics_time_median_us": self._times.quantile(0.5) * 1e6,
            "physics_time_p95_us": self._times.quantile(0.95) * 1e6,
            "torque_max_fraction": float(np.max(self._torque_peak / self._torque_limits)),
            "servo_bandwidth_hz": st.servo_bandwidth,
            "damping_ratio": st.damping_ratio,
            "velocity_feedforward": st.velocity_feedforward,
            "decoupling": st.decoupling,
            "gravity_compensation": st.gravity_compensation,
            "plan_from": st.plan_from,
        }

    def predicted_q(self) -> np.ndarray:
        """What the controller plans from: the servo reference (``plan_from = "command"``)
        or the encoders (``"encoder"``), plus the commands still in flight."""
        if self.settings.plan_from == "command":
            # The servo's own model: each command in flight moves the reference towards
            # its absolute target (speed- and position-limited, as apply does), the cable
            # motor by its increment. Adding the increments to the reference instead
            # counted the reference's noise again in every later target; with lag the
            # targets then alternated about the path with a growing amplitude and the
            # shaft left the RCM (issue 19, finding 1).
            reference, cable = self.reference, self.cable_motor
            if self._queue:
                limit = self.speed * self.dt
                lo, hi = self._lo, self._hi
                for target, dq, _ in self._queue:
                    step = np.clip(target[:6] - reference, -limit[:6], limit[:6])
                    reference = np.clip(reference + step, lo[:6], hi[:6])
                    cable = min(max(cable + float(np.clip(dq[6], -limit[6], limit[6])),
                                    float(lo[6])), float(hi[6]))
            return np.clip(np.append(reference, cable), self._lo, self._hi)
        q = self.read()
        for _, dq, _ in self._queue:
            q = q + dq
        return np.clip(q, self._lo, self._hi)

    def true_q(self) -> np.ndarray:
        """The arm's simulated joints and the effective cable (what the SDM bends with)."""
        lo, hi = self.robot.sdm.cable_range
        return np.append(self.data.qpos[:6], min(max(self.cable_effective, lo), hi))

    def true_state(self) -> RobotState:
        """The plant's true kinematic state."""
        return self.robot.state(self.true_q())

    def flange_pose(self) -> np.ndarray:
        """The simulated flange pose (4, 4) in the world (MuJoCo's site)."""
        mujoco = self._mj
        mujoco.mj_kinematics(self.model, self.data)  # mj_step leaves the frames of the step's start
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "flange")
        out = np.eye(4)
        out[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        out[:3, 3] = self.data.site_xpos[sid]
        return out
