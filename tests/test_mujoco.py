"""The MuJoCo arm plant: the model against the D-H kinematics and the dynamics table, the
servo's response, holding still, the closed loop (deterministic, RCM kept) and bad input."""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")  # CI installs .[dev], which includes it

from rcmsnake import JointCommand, MujocoPlant, MujocoSettings, load_scenario, simulate  # noqa: E402
from rcmsnake.cli import main  # noqa: E402
from rcmsnake.errors import InputError, RcmSnakeError, ScenarioError  # noqa: E402
from rcmsnake.kinematics.arm import ARM_PRESETS  # noqa: E402
from rcmsnake.kinematics.dynamics import ARM_DYNAMICS, cylinder_inertia  # noqa: E402
from rcmsnake.kinematics.robot import CoupledRobot  # noqa: E402
from rcmsnake.kinematics.sdm import SDMModel  # noqa: E402
from rcmsnake.simulation.loop import build_run, run_loop  # noqa: E402
from rcmsnake.simulation.mujoco_plant import build_model, import_mujoco, substeps  # noqa: E402
from rcmsnake.simulation.plants import joint_noise_premise  # noqa: E402

DT = 0.008
FAST = {"path": {"speed_mm_s": 50.0}, "plant": {"arm": "mujoco"}}


def _robot(name: str = "UR5") -> CoupledRobot:
    return CoupledRobot(ARM_PRESETS[name](), SDMModel.default())


def _plant(robot: CoupledRobot, q0: np.ndarray, **settings) -> MujocoPlant:
    return MujocoPlant(robot, q0, speed_limits=np.full(7, 10.0), dt=DT, settings=MujocoSettings(**settings))


@pytest.fixture(scope="module")
def q0() -> np.ndarray:
    return load_scenario().build().q0


# ----------------------------------------------------------------------------- the model
@pytest.mark.parametrize("name", list(ARM_PRESETS))
def test_flange_matches_the_dh_kinematics(name):
    robot = _robot(name)
    model = build_model(robot, DT)
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        fk = robot.arm.fk(q)
        assert np.max(np.abs(data.site_xpos[site] - fk[:3, 3])) < 1e-9
        assert np.max(np.abs(data.site_xmat[site].reshape(3, 3) - fk[:3, :3])) < 1e-9


@pytest.mark.parametrize("name", list(ARM_PRESETS))
def test_gravity_torques_match_the_dynamics_table(name):
    """MuJoCo's gravity torques equal sum_i z_j x (c_i - o_j) . m_i g, with each link's
    centre of mass placed from its D-H frame by the table: the inertials sit right."""
    robot = _robot(name)
    settings = MujocoSettings()
    model = build_model(robot, DT, settings=settings)
    data = mujoco.MjData(model)
    dyn = ARM_DYNAMICS[name]
    sdm_length = float(robot.sdm.tip(0.0)[2])
    tool = [(settings.unit_mass, 0.05), (settings.shaft_mass, 0.5 * robot.tool_length),
            (settings.sdm_mass, robot.tool_length + 0.5 * sdm_length)]
    g = np.array([0.0, 0.0, -9.81])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-math.pi, math.pi, 6)
        frames = robot.arm.frames(q)
        masses = []  # (mass, world centre of mass, index of the link carrying it)
        for i in range(6):
            masses.append((dyn.masses[i], frames[i + 1][:3, :3] @ dyn.coms[i] + frames[i + 1][:3, 3], i))
        for m, z in tool:
            masses.append((m, frames[6][:3, :3] @ [0.0, 0.0, z] + frames[6][:3, 3], 5))
        expected = np.zeros(6)
        for j in range(6):
            axis, origin = frames[j][:3, 2], frames[j][:3, 3]
            expected[j] = sum(np.cross(axis, c - origin) @ (m * g) for m, c, i in masses if i >= j)
        data.qpos[:] = q
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        assert np.allclose(-data.qfrc_bias, expected, rtol=1e-9, atol=1e-9)


def test_dynamics_tables():
    for name, dyn in ARM_DYNAMICS.items():
        assert dyn.name == name and dyn.masses.shape == (6,)
        assert not dyn.masses.flags.writeable
        assert np.all(dyn.torque_limits[:3] >= dyn.torque_limits[3:])  # wrists are the small joints
    assert ARM_DYNAMICS["UR5"].masses.sum() == pytest.approx(17.0, abs=0.1)  # UR5's published
    m = cylinder_inertia(2.0, 0.05, 0.4, "x")
    assert m[0] == pytest.approx(0.5 * 2.0 * 0.05**2)
    assert m[1] == m[2] == pytest.approx(2.0 * (3 * 0.0025 + 0.16) / 12)
    with pytest.raises(InputError):
        cylinder_inertia(1.0, 0.1, 0.1, "y")


def test_physics_step_divides_the_control_period():
    assert substeps(0.008, 0.001) == 8
    assert substeps(0.008, 0.003) == 3  # 2.67 ms steps
    assert substeps(0.001, 0.002) == 1
    model = build_model(_robot(), 0.008, settings=MujocoSettings(physics_dt=0.003))
    assert model.opt.timestep == pytest.approx(0.008 / 3)


# ----------------------------------------------------------------------------- the servo
def _hold(plant: MujocoPlant, ticks: int) -> None:
    q = plant.predicted_q()
    for _ in range(ticks):
        plant.apply(JointCommand(q, np.zeros(7), DT))


def test_holding_still_does_not_drift(q0):
    plant = _plant(_robot(), q0)
    _hold(plant, 125)  # 1 s
    assert np.max(np.abs(plant.read() - q0)) < 1e-8
    sagging = _plant(_robot(), q0, gravity_compensation=False)
    _hold(sagging, 125)
    assert np.max(np.abs(sagging.read() - q0)) > 1e-4  # the check can fail: gravity pulls


def _ramp(plant: MujocoPlant, q0: np.ndarray, joint: int, speed: float, ticks: int) -> np.ndarray:
    """Command ``joint`` to move at ``speed`` from rest; the joint errors (ticks, 6)."""
    q = q0.copy()
    dq = np.zeros(7)
    dq[joint] = speed * DT
    errors = []
    for _ in range(ticks):
        plant.apply(JointCommand(q + dq, dq, DT))
        q = q + dq
        errors.append(plant.read()[:6] - q[:6])
    return np.array(errors)


def test_decoupled_servo_follows_a_second_order_response(q0):
    """With feed-forward a velocity step v leaves the error e(t) = -v t exp(-wn t): peak
    v / (e wn), then none; the other joints stay still (decoupled)."""
    wn = 2 * math.pi * 10.0
    for joint in range(6):
        err = _ramp(_plant(_robot(), q0), q0, joint, 0.5, 60)
        peak = np.max(np.abs(err[:, joint]))
        assert peak == pytest.approx(0.5 / (math.e * wn), rel=0.02)
        assert abs(err[-1, joint]) < 0.01 * peak
        assert np.max(np.abs(np.delete(err, joint, axis=1))) < 0.03 * peak  # Coriolis remains


def test_independent_servos_couple_and_lag_without_feedforward(q0):
    wn = 2 * math.pi * 10.0
    coupled = _ramp(_plant(_robot(), q0, decoupling=False), q0, 0, 0.5, 60)
    assert np.max(np.abs(coupled[:, 1:])) > 0.3 * np.max(np.abs(coupled[:, 0]))
    lagging = _ramp(_plant(_robot(), q0, velocity_feedforward=False), q0, 5, 0.5, 80)
    assert lagging[-1, 5] == pytest.approx(-2 * 0.5 / wn, rel=0.03)  # steady lag 2 zeta v / wn


def test_torques_stay_inside_the_limits(q0):
    plant = _plant(_robot(), q0)
    target = q0.copy()
    target[:6] += 0.3  # a far jump: the servos saturate
    plant.apply(JointCommand(target, target - q0, DT))
    assert plant.metrics()["torque_max_fraction"] == pytest.approx(1.0, abs=1e-9)
    limits = ARM_DYNAMICS["UR5"].torque_limits
    assert np.all(np.abs(plant.data.qfrc_actuator) <= limits + 1e-9)


def test_lag_and_plan_from(q0):
    plant = _plant(_robot(), q0, plan_from="encoder")
    dq = np.zeros(7)
    dq[0] = 1e-3
    plant.apply(JointCommand(q0 + dq, dq, DT))
    assert np.all(plant.predicted_q() == plant.read())  # encoder: what was measured
    lagged = MujocoPlant(_robot(), q0, speed_limits=np.full(7, 10.0), dt=DT, lag_ticks=2)
    lagged.apply(JointCommand(q0 + dq, dq, DT))
    assert np.allclose(lagged.predicted_q(), q0 + dq)  # in flight, predicted
    assert np.allclose(lagged.read(), q0, atol=1e-12)  # not arrived yet


# ----------------------------------------------------------------------------- the closed loop
def test_closed_loop_is_deterministic(tmp_path):
    scenario = load_scenario().with_overrides(path=FAST["path"], plant={"arm": "mujoco", "model": "data"})
    a = simulate(scenario, out_dir=tmp_path / "a", plots=False, viewer=False)
    b = simulate(scenario, out_dir=tmp_path / "b", plots=False, viewer=False)
    log = [(tmp_path / run / "trajectory.csv").read_bytes() for run in ("a", "b")]
    assert log[0] == log[1]
    assert a.metrics["tip_error_mean_mm"] == b.metrics["tip_error_mean_mm"]
    assert a.metrics["plant_arm"]["arm"] == "mujoco"


def test_rcm_holds_on_the_true_state_at_50_mm_s():
    run = simulate(load_scenario().with_overrides(**FAST), plots=False)
    m = run.metrics
    assert m["infeasible_ticks"] == 0
    assert m["rcm_dist_max_mm"] <= m["rcm_radius_mm"]
    assert np.max(run.samples["rcm_dist_mm"]) <= m["rcm_radius_mm"]
    # the dynamics are there: the arm lags the plan, unlike the kinematic plant
    kinematic = simulate(load_scenario().with_overrides(path={"speed_mm_s": 50.0}), plots=False)
    assert m["tip_error_mean_mm"] > 5 * kinematic.metrics["tip_error_mean_mm"]


def test_feedforward_cuts_the_servo_lag():
    on = simulate(load_scenario().with_overrides(**FAST), plots=False).metrics
    lagging = {"arm": "mujoco", "mujoco": {"velocity_feedforward": False}}
    off = simulate(load_scenario().with_overrides(path=FAST["path"], plant=lagging), plots=False).metrics
    assert off["tip_error_mean_mm"] > 5 * on["tip_error_mean_mm"]


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("line, key", [
    ("servo_bandwidth_hz = 0.0", "servo_bandwidth_hz"),
    ("damping_ratio = -1.0", "damping_ratio"),
    ("physics_dt_ms = 0.0", "physics_dt_ms"),
    ("physics_dt_ms = 500.0", "physics_dt_ms"),
    ('plan_from = "sometimes"', "plan_from"),
    ("velocity_feedforward = 1", "velocity_feedforward"),
    ('decoupling = "yes"', "decoupling"),
    ("shaft_mass_kg = -0.1", "shaft_mass_kg"),
    ("unit_mass_kg = nan", "unit_mass_kg"),
    ("servo_gain = 3.0", "servo_gain"),
    ("servo_bandwidth_hz = 200.0", "servo_bandwidth_hz"),  # 2 pi f h = 1.26 > 1
    ("servo_bandwidth_hz = 40.0\nphysics_dt_ms = 8.0", "servo_bandwidth_hz"),
])
def test_bad_mujoco_values_get_one_line_errors(tmp_path, capsys, line, key):
    path = tmp_path / "bad.toml"
    path.write_text(f'[plant]\narm = "mujoco"\n\n[plant.mujoco]\n{line}\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    message = str(err.value)
    assert "\n" not in message and key in message and str(path) in message
    assert main(["scenario", "--check", str(path)]) == 2
    out, errtext = capsys.readouterr()
    assert errtext.startswith("rcmsnake: error: ") and errtext.count("\n") == 1
    assert "Traceback" not in errtext


def test_a_servo_too_fast_for_its_physics_step_is_refused(q0):
    with pytest.raises(InputError, match="unstable"):
        _plant(_robot(), q0, servo_bandwidth=40.0, physics_dt=0.008)
    _plant(_robot(), q0, servo_bandwidth=19.0, physics_dt=0.008)  # 2 pi f h = 0.95


def test_settings_are_checked():
    with pytest.raises(InputError, match="plan_from"):
        MujocoSettings(plan_from="later")
    with pytest.raises(InputError, match="servo_bandwidth"):
        MujocoSettings(servo_bandwidth=0.0)


def test_missing_mujoco_names_the_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # `import mujoco` now fails
    with pytest.raises(RcmSnakeError, match=r"pip install 'rcmsnake\[mujoco\]'"):
        import_mujoco()
    path = tmp_path / "s.toml"
    path.write_text('[plant]\narm = "mujoco"\n')
    argv = ["simulate", str(path), "--out", str(tmp_path / "out"), "--no-plots", "--no-viewer", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("rcmsnake: error: ") and "rcmsnake[mujoco]" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------ lag and noise (issue 19, finding 1)
# The audit's noise (1e-4 rad per tick); the premise under which the RCM holds on the
# plant's true state is plants.joint_noise_premise (README, "Safety and guarantees").
AUDIT_NOISE = 1e-4
HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0") or 0)


class _WorstRcm:
    """A recorder keeping the largest RCM distance of the plant's true shaft."""

    def __init__(self) -> None:
        self.worst = 0.0

    def record(self, rec) -> None:
        self.worst = max(self.worst, rec.rcm_distance)

    def close(self) -> None:
        pass


def _closed_loop_worst(arm: str, lag: int, noise: float, seed: int, ticks: int, speed: float = 5.0,
                       control: dict | None = None, **mujoco_keys) -> float:
    """The largest true RCM distance / epsilon of a closed-loop lesion run (its first
    ``ticks`` ticks; 0: all)."""
    plant = {"arm": arm, "lag_ticks": lag, "joint_noise_rad": noise, "seed": seed}
    if mujoco_keys:
        plant["mujoco"] = mujoco_keys
    scenario = load_scenario().with_overrides(path={"speed_mm_s": speed}, plant=plant,
                                              control=control or {})
    run = build_run(scenario)
    if ticks:
        run = dataclasses.replace(run, ticks=min(ticks, run.ticks))
    rec = _WorstRcm()
    run_loop(run, [rec])
    return rec.worst / run.setup.radius


PLANTS = {
    "kinematic": ("kinematic", {}),
    "mujoco-command": ("mujoco", {"plan_from": "command"}),
    "mujoco-encoder": ("mujoco", {"plan_from": "encoder"}),
}


def _premise(lag: int) -> float:
    """joint_noise_premise at the default start, the default safety margin."""
    setup = load_scenario().build()
    radius, margin = setup.radius, load_scenario().data["hole"]["safety_margin_mm"] * 1e-3
    assert radius > margin
    return joint_noise_premise(setup.robot.state(setup.q0), setup.hole.origin, margin, lag)


def test_the_command_prediction_follows_the_servo_and_does_not_accumulate_noise(q0):
    """Streaming a steady motion planned from ``predicted_q`` through a lagged, noisy
    servo: successive plans differ by the commanded increment plus at most one tick's
    noise. The servo moves its reference to each command's absolute target, so adding the
    commands' increments to the reference (the old prediction) counted each tick's noise
    again in later targets: successive plans jumped back and forth by an alternating
    random walk of the noise (at lag 2, ~20 noise std after 400 ticks)."""
    noise = AUDIT_NOISE
    dq = np.zeros(7)
    dq[[0, 2]] = 2e-5  # a slow, steady motion
    for lag in (1, 2, 3):
        plant = MujocoPlant(_robot(), q0, speed_limits=np.full(7, 10.0), dt=DT, lag_ticks=lag,
                            joint_noise=noise, seed=lag)
        previous, worst = None, 0.0
        for _ in range(400):
            q_plan = plant.predicted_q()
            if previous is not None:
                worst = max(worst, float(np.max(np.abs(q_plan - previous - dq))))
            plant.apply(JointCommand(q_plan + dq, dq, DT))
            previous = q_plan
        assert worst <= 10 * noise, (lag, worst)  # two ticks' noise, at ~5 std


@pytest.mark.usefixtures("step_path")  # on the compiled step and on the Python path
@pytest.mark.parametrize("plant", sorted(PLANTS))
@pytest.mark.parametrize("lag", [0, 1, 2, 3])
def test_true_rcm_stays_inside_epsilon_under_lag_and_noise_up_to_the_premise(plant, lag):
    """Every plant the README offers, lag 0-3, joint noise 0 to the premise, centring task
    off (the shaft rides the polygon's edge, epsilon - delta: the hardest case): the
    plant's true shaft stays inside epsilon on every tick."""
    arm, keys = PLANTS[plant]
    premise = _premise(lag)
    ticks = 0 if HEAVY else 200  # the edge is reached by tick 100; 0: the whole path, 2562 ticks
    seeds = range(8 * HEAVY) if HEAVY else (0,)
    for noise in (0.0, 0.5 * premise, premise):
        for seed in seeds:
            worst = _closed_loop_worst(arm, lag, noise, seed, ticks, control={"centering_gain": 0.0},
                                       **keys)
            assert worst <= 1.0, (plant, lag, noise, seed, worst)


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_the_command_plan_does_not_accumulate_the_audits_noise(lag):
    """The audit's case: MuJoCo, ``plan_from = "command"``, 1e-4 rad per tick (beyond the
    premise), default set-up with its centring task. The deviation stays one tick's noise
    (~0.017 epsilon RMS) plus the servo's lag: <= 0.15 epsilon. With the old prediction
    the targets swung with a growing amplitude: 0.18 epsilon after 400 ticks at lag 2
    (seed 0), and on whole runs 5 of 8 (lag 1) and 7 of 8 (lag 2) left epsilon, by up to
    2.6 epsilon."""
    ticks = 0 if HEAVY else 400
    for seed in (range(8 * HEAVY) if HEAVY else (0,)):
        worst = _closed_loop_worst("mujoco", lag, AUDIT_NOISE, seed, ticks, plan_from="command")
        assert worst <= 0.15, (lag, seed, worst)
