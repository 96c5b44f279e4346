"""The free-space fixture (control/fixtures/freespace.py): the shaft and the SDM body never
enter bone, on the exact model; its body Jacobian; ``simulate --lesion / --free-space`` and
``body.csv``; the bad inputs."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import assert_clean_error, run_cli
from shared_helpers import daqp_bounds, screened_bindings, write_ball, write_path

from rcmsnake.control.controller import EXACT_TOLERANCE, StepStatus
from rcmsnake.control.fixtures.freespace import FreeSpaceFixture
from rcmsnake.control.solvers import get_solver
from rcmsnake.kinematics.body import BodyModel
from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.freespace_run import BODY_COLUMNS
from rcmsnake.simulation.loop import build_run

HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0") or 0)  # > 0: more random states
CENTRE_MM = (0.0, 0.0, 65.0)  # the ball lesion, hole frame: the default path's depth
RADIUS_MM = 20.0


@pytest.fixture(scope="module")
def ball(tmp_path_factory) -> Path:
    return write_ball(tmp_path_factory.mktemp("freespace") / "ball.npz", RADIUS_MM, CENTRE_MM)


def scenario_with(ball: Path, **path):
    return load_scenario(None).with_overrides(
        collision={"enabled": True, "lesion": str(ball)},
        path={"kind": "csv", "frame": "hole", **path})


@pytest.fixture(scope="module")
def run(ball, tmp_path_factory):
    """A settled run of the default set-up in the ball's free space (a short path)."""
    p = write_path(tmp_path_factory.mktemp("path") / "p.csv", [(0, 0, 68), (8, 0, 66)])
    return build_run(scenario_with(ball, file=str(p), speed_mm_s=20.0))


def independent_clearance(fixture: FreeSpaceFixture, q: np.ndarray) -> float:
    """The least clearance of the tool at ``q``, recomputed from scratch: a new state, the
    body model's own samples placed by the snake-base pose, the shaft's balls by the axis."""
    robot = fixture.robot
    state = robot.state(q, measured=True)
    pose = robot.snake_base_pose(np.clip(q, robot.q_min, robot.q_max))
    tip = robot.sdm.tip(float(np.clip(q[6], *robot.sdm.cable_range)))
    local, radii = fixture.body.samples_from_tips(tip[0:1], tip[2:3])
    body = local[0] @ pose[:3, :3].T + pose[:3, 3]
    hole = fixture.field.hole
    a, f, length = state.axis, state.axis_point, robot.tool_length
    s = length - 1e-3 * np.arange(200)
    shaft = f + s[:, None] * a
    shaft = shaft[hole.to_hole(shaft)[:, 2] >= fixture.field.shaft_start - 1e-3]
    d = np.concatenate((fixture.field.distance(shaft) - fixture.shaft_radius,
                        fixture.field.distance(body) - radii))
    return float(d.min())


def test_body_jacobian_matches_finite_differences(run):
    """d(sample)/dq of the body (FD in the tip inside) and of the shaft's rigid points against
    central differences of the world samples in q (1e-6 rad / m)."""
    fixture = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    robot = fixture.robot
    rng = np.random.default_rng(7)
    q0 = run.plant.read()
    for _ in range(4):
        q = q0 + rng.normal(scale=[0.02] * 6 + [0.0])
        q[6] = rng.uniform(0.5e-3, 6.5e-3)
        state = robot.state(q)
        pts, _, jac = fixture.body.world_samples(robot, state)
        fd = np.zeros_like(jac)
        for j in range(7):
            e = np.zeros(7)
            e[j] = 1e-6
            plus = fixture.body.world_samples(robot, robot.state(q + e), jacobians=False)[0]
            minus = fixture.body.world_samples(robot, robot.state(q - e), jacobians=False)[0]
            fd[:, :, j] = (plus - minus) / 2e-6
        assert np.abs(jac - fd).max() <= 1e-6 * max(1.0, np.abs(fd).max())
        assert np.allclose(jac[:, :, 6], fd[:, :, 6], rtol=1e-5, atol=1e-8)  # the cable column
        # The whole tool's Jacobians (shaft too) through the fixture's samples.
        smp = fixture.samples(state, jacobians=True)
        e = np.zeros(7)
        e[2] = 1e-6
        moved = FreeSpaceFixture(fixture.field, robot, fixture.body,
                                 shaft_radius=fixture.shaft_radius).samples(robot.state(q + e))
        n = min(len(moved.points), len(smp.points))
        assert np.allclose((moved.points[-n:] - smp.points[-n:]) / 1e-6, smp.jacobians[-n:, :, 2],
                           atol=1e-5)


class GradientOnly:
    """The fixture's distance field without its cylinders: every row a gradient row."""

    def __init__(self, field) -> None:
        self._field = field
        self.hole, self.shaft_start = field.hole, field.shaft_start
        self.distance, self.gradient = field.distance, field.gradient


def test_rows_are_the_linearised_clearances(run):
    """Each gradient row is clearance + grad d . J dq >= margin: for a small dq its prediction
    matches the exact change of the sample's distance to first order."""
    c = run.controller
    real = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    fixture = FreeSpaceFixture(GradientOnly(real.field), c.robot, real.body, shaft_radius=real.shaft_radius)
    q = run.plant.read()
    q[:6] += np.array([2e-3, -1e-3, 1e-3, 0.0, 2e-3, 0.0])  # the shaft off the hole's axis
    state = c.robot.state(q, measured=True)
    rows = fixture.constraint(state, c._ctx)
    smp = fixture.samples(state)
    near = (smp.distance - smp.radii) <= fixture.influence
    assert rows.G.shape == (int(near.sum()), 7) and rows.G.shape[0] > 0
    assert np.allclose(rows.h, (smp.distance - smp.radii)[near] - fixture.safety_margin)
    dq = np.random.default_rng(3).normal(scale=1e-5, size=7)
    dq[6] = abs(dq[6])  # the run starts at the cable's lower limit
    moved = FreeSpaceFixture(fixture.field, c.robot, fixture.body,
                             shaft_radius=fixture.shaft_radius).samples(c.robot.state(state.q + dq))
    n_shaft = int(np.count_nonzero(smp.parts == 0))
    assert int(np.count_nonzero(moved.parts == 0)) == n_shaft  # the same material points
    predicted = smp.distance[near] - rows.G @ dq
    error = np.abs(predicted - moved.distance[near])
    moved_by = np.linalg.norm(moved.points[near] - smp.points[near], axis=1)
    # The field's gradient is a mean slope over a quarter cell: within half the motion (a
    # wrong sign or Jacobian would be off by twice it); in the bore, exact geometry, exact
    # but where R_b - rho has its cone point (rho = 0: the shaft on the hole's axis).
    local = fixture.field.hole.to_hole(smp.points[near])
    bore = local[:, 2] < real.field.half
    rho = np.hypot(local[:, 0], local[:, 1])
    smooth = rho > 1e-4
    assert np.all(error[smooth] <= 0.5 * moved_by[smooth] + 1e-12)
    k = bore & smooth
    assert k.any()  # second order: the bore's curvature 1 / rho
    assert np.all(error[k] <= moved_by[k] ** 2 / rho[k] + 1e-12)


def test_the_bore_and_channel_rows_are_an_inscribed_polygon(run):
    """Samples held by the bore's or the channel's wall get polygon rows: every small step
    the rows admit keeps the exact clearance to second order (a single tangent row would
    admit steps sliding out by |step|^2 / 2 rho)."""
    c = run.controller
    fixture = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    # A state the controller drove to the bore's limit (a target the shaft must tilt to).
    state = c.robot.state(run.plant.read(), measured=True)
    target = run.setup.hole.to_world(np.array([0.012, 0.0, 0.068]))
    for _ in range(40):
        state = c.step(state, target).state
    assert fixture.margin(state) >= 0.0
    smp = fixture.samples(state)
    near = np.nonzero(smp.distance - smp.radii <= fixture.influence)[0]
    cyl = ~np.isnan(fixture.field.cylinders(smp.points[near], smp.distance[near]))
    assert cyl.sum() >= 4
    rows = fixture.constraint(state, c._ctx)
    assert rows.G.shape[0] > len(near)  # several faces per held sample
    # Random steps projected onto the rows (the QP the controller solves, with a random
    # objective): each keeps the exact clearance to second order in its ~0.1 mm motion.
    solve = get_solver("daqp")
    rng = np.random.default_rng(11)
    inf = np.full(7, np.inf)
    worst = np.inf
    for _ in range(40):
        wish = rng.normal(scale=[3e-4] * 6 + [5e-5])
        sol = solve(np.eye(7), -wish, rows.G, np.maximum(rows.h, 0.0), -inf, inf)
        assert sol.found
        worst = min(worst, fixture.margin(c.robot.state(state.q + sol.x, measured=True)))
    assert worst >= -3e-5


def test_row_keys_name_the_sample_and_the_faces_direction(run):
    """Each row's key (the warm start, README "Each step starts DAQP where the last one
    ended"): its sample's stable id times 64, plus 0 for a sample's one row, 1 + j for the
    face whose normal is 2 pi j / 32 about the hole axis (so a face keeps its key while its
    sample's direction turns), 33 for the channel's end plane. Unique within a step."""
    c = run.controller
    fixture = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    rot = fixture.field.hole.rotation
    state = c.robot.state(run.plant.read(), measured=True)
    faces = 0
    for target_mm in ((0.012, 0.0, 0.068), (-0.006, 0.01, 0.068), (0.0, -0.012, 0.068)):
        target = run.setup.hole.to_world(np.array(target_mm))
        for _ in range(40):
            state = c.step(state, target).state
            rows = fixture.constraint(state, c._ctx)
            keys = rows.keys.tolist()
            assert len(set(keys)) == len(keys)
            smp = fixture.samples(state, jacobians=True)
            nshaft = int((smp.parts == 0).sum())
            cap = fixture._tool.cap_shaft
            for i, key in enumerate(keys):
                sid, kind = divmod(key, 64)
                k = sid if sid < cap else nshaft + (sid - cap)
                assert 0 <= k < len(smp.points) and (sid < cap) == (k < nshaft)
                if not 1 <= kind <= 32:
                    assert kind in (0, 33)
                    continue
                jh = rot.T @ smp.jacobians[k]  # d(sample in the hole frame)/dq
                coef, *_ = np.linalg.lstsq(jh[:2].T, rows.G[i], rcond=None)
                np.testing.assert_allclose(jh[:2].T @ coef, rows.G[i], rtol=0, atol=1e-9)
                gap = np.angle(np.exp(1j * (np.arctan2(coef[1], coef[0]) - 2 * np.pi * (kind - 1) / 32)))
                assert abs(gap) <= np.pi / 32 + 1e-9, (key, gap)
                faces += 1
    assert faces >= 100


def test_random_states_and_targets_keep_the_exact_guarantee(run):
    """Property: from random states in F (perturbed along the run) towards random targets,
    every ok / scaled step ends with every sample's clearance >= -EXACT_TOLERANCE,
    recomputed independently of the fixture."""
    c = run.controller
    fixture = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    rng = np.random.default_rng(20261217)
    hole = run.setup.hole
    state = c.robot.state(run.plant.read(), measured=True)
    checked = statuses = 0
    seen: set[str] = set()
    for _ in range(60 * (1 + 4 * HEAVY)):
        # a random target: near the ball's wall or beyond it, into bone
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        target = hole.to_world(np.array(CENTRE_MM) * 1e-3 + rng.uniform(0.0, 0.03) * direction)
        # a random state in F: a perturbation of the current one, kept only inside F
        trial = state.q + rng.normal(scale=[2e-3] * 6 + [3e-4])
        trial[6] = np.clip(trial[6], *c.robot.sdm.cable_range)
        if independent_clearance(fixture, trial) >= 0.0 and fixture.margin(c.robot.state(trial)) >= 0.0:
            state = c.robot.state(trial, measured=True)
        for _ in range(3):
            result = c.step(state, target)
            seen.add(result.status.value)
            statuses += 1
            if result.status in (StepStatus.OK, StepStatus.SCALED):
                assert independent_clearance(fixture, result.q) >= -EXACT_TOLERANCE
                assert fixture.margin(result.state) >= -EXACT_TOLERANCE
                checked += 1
            state = result.state
    assert checked >= 0.5 * statuses  # most steps moved, the check is not vacuous
    assert "scaled" in seen  # the wall was met: the exact check had to halve some steps


def read_body_csv(path: Path) -> np.ndarray:
    with open(path, encoding="utf-8") as fh:
        assert next(csv.reader(fh)) == list(BODY_COLUMNS)
    return np.loadtxt(path, delimiter=",", skiprows=1)


def test_a_path_into_the_bone_wall_holds_or_slides_and_never_enters(ball, tmp_path, capsys):
    """``simulate --lesion``: a path out of the lesion through its wall (y = -30 mm is 10 mm
    into bone; the SDM bends towards hole -y), then along the wall (x): the tip stops at the
    wall and slides; ``body.csv`` logs every tick's samples, and checked from outside -- each
    logged ball's sphere, shrunk by 0.05 mm, inside the voxelised F -- none enters."""
    path = write_path(tmp_path / "into_bone.csv", [(0, 0, 68), (0, -30, 66), (15, -30, 66)])
    out = tmp_path / "out"
    rc, _, err = run_cli(["simulate", "--lesion", str(ball), "--path", str(path), "--speed", "20",
                          "--out", str(out), "--no-plots", "--no-viewer", "--quiet"], capsys)
    assert rc == 0, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["status_counts"]) <= {"ok", "scaled", "interior", "infeasible"}
    body = read_body_csv(out / "body.csv")
    ticks = np.unique(body[:, 0])
    assert ticks.tolist() == list(range(metrics["ticks"]))  # every tick
    assert body[:, 7].min() >= -1e-6 * 1e3  # logged clearance [mm] >= 0 (the model)
    assert metrics["free_space"]["min_clearance_mm"] == pytest.approx(body[:, 7].min(), abs=1e-6)
    assert metrics["free_space"]["ticks"] == metrics["ticks"]
    # From outside: the voxelised F (lesion voxels, bore, channel) holds every logged ball.
    scenario = load_scenario(None).with_overrides(collision={"enabled": True})
    hole = scenario.hole()
    space = FreeSpace(CollisionSettings.from_scenario(scenario), 0, hole,
                      load_lesion(ball, hole=hole, frame="hole"))
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(48, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    pick = rng.choice(len(body), size=min(len(body), 4000), replace=False)
    centres = hole.to_hole(body[pick, 3:6] * 1e-3)
    shrunk = np.maximum(body[pick, 6] * 1e-3 - 0.05e-3, 0.0)
    surface = centres[:, None, :] + shrunk[:, None, None] * dirs[None]
    assert space.contains(surface.reshape(-1, 3)).all()
    # The tip held at the wall: far from the target in bone, inside the ball; and it slid
    # along the wall in y during the last leg.
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    tip = hole.to_hole(np.column_stack([traj["tip_x_mm"], traj["tip_y_mm"], traj["tip_z_mm"]]) * 1e-3)
    assert np.linalg.norm(tip - np.array(CENTRE_MM) * 1e-3, axis=1).max() < RADIUS_MM * 1e-3
    assert traj["tip_error_mm"][-1] > 5.0  # the target is 10 mm into bone
    target = hole.to_hole(np.column_stack([traj["target_x_mm"], traj["target_y_mm"],
                                           traj["target_z_mm"]]) * 1e-3)
    last = int(np.argmax(target[:, 0] > 1e-4))  # the first tick of the last leg
    assert 0 < last < len(tip) - 20
    assert np.all(tip[last:, 1] < -12e-3)  # at the wall while it slides,
    assert tip[-1, 0] - tip[last, 0] > 1e-3  # along it in x


def test_the_fixture_runs_in_the_compiled_step_natively(run):
    """The compiled step calls the fixture's kernel (a BufferFixture on its arithmetic), not
    its Python methods (where the kernel is compiled and switched on); elsewhere every step
    runs on the Python path. Both paths run that one kernel: the fixture's constraint() and
    margin() are the base Fixture's."""
    from rcmsnake.control import compiled, kernel
    from rcmsnake.control.fixtures.base import Fixture
    from rcmsnake.control.fixtures.freespace import FreeSpaceFixture

    ctl = run.controller
    fx = next(f for f in ctl.fixtures if isinstance(f, FreeSpaceFixture))
    assert type(fx).constraint is Fixture.constraint and type(fx).margin is Fixture.margin
    assert isinstance(fx._kernel, kernel.BufferFixture) and fx._kernel.arith is fx._tool
    if not (compiled.available() and compiled.enabled()):
        assert ctl.fast_path.startswith("python:")
        return
    assert ctl.fast_path == "compiled"
    names = [f.name for f in ctl.fixtures]
    kinds = ctl._kernel.fixture_kernels
    assert kinds[names.index("free_space")] is fx._kernel


def test_bad_free_space_inputs_get_one_line_and_write_nothing(ball, tmp_path, capsys):
    """A mask on another grid, a body wider than the bore, a channel that misses the lesion,
    no free space, a start in bone: one line, exit 2, no output directory."""
    path = write_path(tmp_path / "p.csv", [(0, 0, 68), (5, 0, 66)])
    shifted = write_ball(tmp_path / "shifted.npz", origin_shift=0.2)  # off the lesion's lattice
    far = write_ball(tmp_path / "far.npz", radius=5.0, centre=(30.0, 0.0, 65.0))  # off the axis
    base = ["simulate", "--path", str(path), "--no-plots", "--no-viewer", "--quiet"]

    def scenario_file(name: str, text: str) -> str:
        p = tmp_path / name
        p.write_text(text)
        return str(p)

    cases = [
        (["--lesion", str(ball), "--free-space", str(shifted)], "another grid"),
        ([scenario_file("wide.toml", "[collision]\nenabled = true\nsdm_diameter_mm = 9.0\n"),
          "--lesion", str(ball)], "wider than the hole"),
        ([scenario_file("miss.toml", "[collision]\nenabled = true\nchannel_depth_mm = 20.0\n"),
          "--lesion", str(ball)], "misses the lesion"),
        ([scenario_file("none.toml", "[collision]\nenabled = true\n")], "needs its free space"),
        (["--free-space", str(far)], "into bone"),
    ]
    for k, (extra, fragment) in enumerate(cases):
        out = tmp_path / f"out{k}"
        rc, _, err = run_cli([*base, *extra, "--out", str(out)], capsys)
        assert_clean_error(rc, err, fragment)
        assert not out.exists()


def test_one_body_samples_are_the_vectorised_ones():
    """BodyModel.local_samples (the control step's closed form) against samples_from_tips,
    bent both ways, straight and nearly straight."""
    from rcmsnake.kinematics.sdm import SDMModel

    body = BodyModel(SDMModel.default(), 3e-3)
    tips = body.sdm.tips(np.concatenate([np.linspace(*body.sdm.cable_range, 29), [1e-12]]))
    tips = np.vstack([tips, tips * [-1, 1, 1], [[0.0, 0.0, 0.035]]])
    many, clearance = body.samples_from_tips(tips[:, 0], tips[:, 2])
    for tip, ref in zip(tips, many):
        pts, c = body.local_samples(tip[0], tip[2])
        assert np.abs(pts - ref).max() < 1e-15 and np.array_equal(c, clearance)


def test_a_free_space_mask_alone_is_the_grid(ball):
    """``collision.free_space`` without a lesion: the mask is F's grid and the channel is
    drilled to it; the run's controller keeps the tool in it from a start inside."""
    scenario = load_scenario(None).with_overrides(collision={"enabled": True, "free_space": str(ball)})
    run = build_run(scenario)
    fixture = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    assert fixture.field.space.channel_depth is not None
    assert fixture.margin(run.controller.robot.state(run.plant.read(), measured=True)) >= 0.0


def _pure_python_module():
    """control/fixtures/freespace.py imported from its source as plain Python (the fallback
    of an install without a C compiler), beside the compiled module where there is one."""
    import importlib.util

    from rcmsnake.control.fixtures import freespace

    source = Path(freespace.__file__).with_name("freespace.py")
    spec = importlib.util.spec_from_file_location("rcmsnake.control.fixtures._freespace_source", source)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert not module.COMPILED
    return module


def test_the_python_fallback_gives_the_compiled_results(run):
    """The same file as plain Python: the same samples, distances, Jacobians, rows and
    margins as the module in use (compiled where it is), at random states near the run's."""
    real = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    mod = _pure_python_module()
    field = mod.FreeSpaceDistance(real.field.space, real.shaft_radius)
    pure = mod.FreeSpaceFixture(field, real.robot, real.body, shaft_radius=real.shaft_radius)
    robot, ctx = real.robot, run.controller._ctx
    rng = np.random.default_rng(5)
    q0 = run.plant.read()
    for _ in range(4):
        q = q0 + rng.normal(scale=[2e-3] * 6 + [0.0])
        q[6] = rng.uniform(*robot.sdm.cable_range)
        state = robot.state(q, measured=True)
        a, b = real.samples(state, jacobians=True), pure.samples(state, jacobians=True)
        assert np.array_equal(a.parts, b.parts) and np.array_equal(a.radii, b.radii)
        assert np.allclose(a.points, b.points, rtol=0.0, atol=1e-15)
        assert np.allclose(a.distance, b.distance, rtol=0.0, atol=1e-15)
        assert np.allclose(a.jacobians, b.jacobians, rtol=0.0, atol=1e-12)
        ra, rb = real.constraint(state, ctx), pure.constraint(state, ctx)
        assert ra.G.shape == rb.G.shape and ra.G.shape[0] > 0
        assert np.allclose(ra.G, rb.G, rtol=0.0, atol=1e-12) and np.allclose(ra.h, rb.h, rtol=0.0, atol=1e-15)
        assert ra.keys.tolist() == rb.keys.tolist()
        assert real.margin(state) == pytest.approx(pure.margin(state), abs=1e-15)
        # and the field's public distance against the reference formula of the module doc
        pts = a.points
        assert np.allclose(real.field.distance(pts), reference_distance(real.field, pts), rtol=0.0, atol=1e-15)


def reference_distance(field, points: np.ndarray) -> np.ndarray:
    """The module doc's distance, vectorised in numpy (FreeSpace.clearance for the field):
    an independent writing of FreeSpaceDistance's scalar arithmetic."""
    p = field.to_hole(points)
    rho = np.hypot(p[:, 0], p[:, 1])
    z = p[:, 2]
    t = field.half
    ring = np.hypot(np.maximum(field.bore - rho, 0.0), np.maximum(np.abs(z) - t, 0.0))
    ring = np.where((np.abs(z) <= t) & (rho >= field.bore), field.bore - rho, ring)
    out = ring.copy()
    below = z < t
    if field.channel is None:
        beyond = t - z
    else:
        beyond = np.hypot(np.maximum(field.channel - rho, 0.0), t - z)
    out[below] = np.minimum(ring, beyond)[below]
    above = ~below
    if above.any():
        f = field.space.clearance(p[above], certified=True) - field.allowance
        if field.channel is not None:
            f = np.maximum(f, np.minimum(field.channel - rho[above], field.channel_depth - z[above]))
        out[above] = np.minimum(ring[above], f)
    return out


def test_halved_steps_stay_compiled_and_see_their_own_state(run):
    """The compiled step refills one state object for each halving: the fixture's samples
    must follow q, not the object. Along the wall every step, halved ones too, keeps the
    exact clearance and (where the step is compiled) finishes compiled."""
    from rcmsnake.control import compiled

    c = run.controller
    fixture = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    # 10 mm into bone, sideways: some steps are halved (a target along -y drives the body
    # into a wall whose rows hold it without one)
    target = run.setup.hole.to_world(np.array([0.03, 0.0, 0.066]))
    state = c.robot.state(run.plant.read(), measured=True)
    on = compiled.available() and compiled.enabled()
    before = c._kernel.compiled_steps if on else 0
    scaled = 0
    for n in range(1, 121):
        result = c.step(state, target)
        assert result.status in (StepStatus.OK, StepStatus.SCALED)
        scaled += result.status is StepStatus.SCALED
        assert independent_clearance(fixture, result.q) >= -EXACT_TOLERANCE
        state = result.state
    assert scaled > 0
    if on:
        assert c._kernel.compiled_steps - before == n


def test_the_body_balls_between_polygon_rows_stay_near_the_chord(run):
    """The body's balls between two with polygon rows (``stride`` apart) leave the chord
    between those by at most half the safety margin, at every cable (the bound kappa_max
    D^2 / 8 the fixture derives its stride from)."""
    fixture = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    body, s = fixture.body, fixture._tool.stride
    assert s >= 2  # the shipped SDM: every second ball
    tips = body.sdm.tips(np.linspace(*body.sdm.cable_range, 41))
    pts, _ = body.samples_from_tips(tips[:, 0], tips[:, 2])
    balls = pts[:, : body.balls]
    worst = 0.0
    for i in range(body.balls - s):
        a, b = balls[:, i], balls[:, i + s]
        u = (b - a) / np.linalg.norm(b - a, axis=1)[:, None]
        for k in range(i + 1, i + s):
            off = balls[:, k] - a
            worst = max(worst, float(np.max(np.linalg.norm(off - (off * u).sum(1)[:, None] * u, axis=1))))
    assert 0.0 < worst <= 0.5 * fixture.safety_margin


def test_a_states_export_is_its_quantities(run):
    """RobotState.export (the free-space fixture's one-call view of a state) writes the
    state's q, flange, snake base and arm Jacobian bit for bit; the fixture's fallback for a
    state without it (its pickled form) reads the same."""
    from rcmsnake.control.fixtures.freespace import _ToolKernel

    robot = run.controller.robot
    q = run.plant.read() + np.random.default_rng(2).normal(scale=[1e-2] * 6 + [0.0])
    st = robot.state(q, measured=True)
    out = np.full(58, np.nan)
    st.export(out)
    flange = st.flange
    assert np.array_equal(out[:7], st.q) and np.array_equal(out[7:16], flange[:3, :3].ravel())
    assert np.array_equal(out[16:19], flange[:3, 3]) and np.array_equal(out[19:22], st.snake_base)
    assert np.array_equal(out[22:].reshape(6, 6).T, st.arm_jacobian)
    fixture = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    tool = _ToolKernel(*fixture._tool.__reduce__()[1])
    tool._reduce(st)
    assert np.array_equal(tool.S, out)


def test_bounded_far_samples_keep_the_margin_and_the_rows_exact(run):
    """Samples far from the wall are bounded from their last exact distance (module doc,
    "Samples far from the wall"): along a random walk of states near the run's, the margin
    is the exact least clearance of every sample, the rows are those of a fixture that
    evaluates every distance, and the bound was used; the Lipschitz constant holds on
    random pairs of points beyond the cup's face."""
    from rcmsnake.control.fixtures.freespace import field_lipschitz

    real = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    robot, ctx = real.robot, run.controller._ctx
    fixture = FreeSpaceFixture(real.field, robot, real.body, shaft_radius=real.shaft_radius)
    exact = FreeSpaceFixture(real.field, robot, real.body, shaft_radius=real.shaft_radius)
    exact._tool.exact_all = 1
    rng = np.random.default_rng(11)
    q = run.plant.read()
    for _ in range(40):
        q = q + rng.normal(scale=[3e-4] * 6 + [0.0])
        q[6] = float(np.clip(q[6] + rng.normal(scale=2e-4), *robot.sdm.cable_range))
        state = robot.state(q, measured=True)
        m = fixture.margin(state)
        assert m == pytest.approx(float(fixture.samples(state).clearance.min()), abs=1e-15)
        assert m == pytest.approx(independent_clearance(fixture, q), abs=1e-12)
        a, b = fixture.constraint(state, ctx), exact.constraint(robot.state(q, measured=True), ctx)
        assert a.G.shape == b.G.shape
        assert np.allclose(a.G, b.G, rtol=0.0, atol=1e-12) and np.allclose(a.h, b.h, rtol=0.0, atol=1e-15)
    assert fixture._tool.bounded > 0 and exact._tool.bounded == 0
    assert fixture._tool.unplaced > 0 and exact._tool.unplaced == 0  # some bounded with no point
    # The constant: |d(p) - d(p')| <= lip |p - p'| for points beyond the face, in the grid.
    field = real.field
    lip = field_lipschitz(field.space.certified, field.space.cell)
    assert lip == pytest.approx(field._kernel.lip) and lip >= 1.0
    p = field.hole.to_world(rng.uniform([-0.012, -0.012, 0.01], [0.012, 0.012, 0.09], (4000, 3)))
    p2 = p + rng.normal(scale=3e-4, size=p.shape)
    m, shape = field.space.certified_to_index, np.array(field.space.certified.shape)

    def region(points):  # beyond the cup's face and in the field's grid (index in [-1, n))
        h = field.to_hole(points)
        idx = h @ m[:3, :3].T + m[:3, 3]
        return (h[:, 2] > field.half) & np.all((idx >= -1.0) & (idx < shape), axis=1)

    inside = region(p) & region(p2)
    assert inside.mean() > 0.5
    ratio = np.abs(field.distance(p) - field.distance(p2))[inside] / np.linalg.norm(p - p2, axis=1)[inside]
    assert ratio.max() <= lip


def test_the_wall_qps_screened_solve_the_whole_problem(run):
    """The QPs of steps that drive the body into the lesion's wall (near-parallel polygon
    faces of several samples, many rows far from their limits): the screened solve the step
    runs (kernel.daqp_solve_rows) gives the whole problem's exit flag and solution (to 1e-9,
    below any change of the active set), with rows left out of its first solve."""
    import daqp

    from rcmsnake.control import kernel

    c = run.controller
    target = run.setup.hole.to_world(np.array([0.0, -0.03, 0.066]))  # 10 mm into bone
    state = c.robot.state(run.plant.read(), measured=True)
    left_out = 0
    for _ in range(120):
        p = c.build(state, target)
        m = p.G.shape[0]
        bu, bl = daqp_bounds(p.G, p.h, p.lb, p.ub)
        x_w, _, flag_w, _ = daqp.solve(p.P, p.c, p.G, bu.copy(), bl.copy(), np.zeros(7 + m, np.intc),
                                       primal_tol=1e-10)
        for binding in screened_bindings():  # DAQP's C API where compiled in, and the binding
            x_s, flag_s, _, _ = kernel.daqp_solve_rows(p.P, p.c, p.G, bu.copy(), bl.copy(), 1e-10, binding)
            assert flag_s == flag_w == 1
            np.testing.assert_allclose(x_s, x_w, rtol=0, atol=1e-9)
        box = np.maximum(np.abs(bu[:7]), np.abs(bl[:7]))
        left_out += int((p.h > kernel.SCREEN * (np.abs(p.G) @ box)).sum())
        state = c.step(state, target).state
    assert left_out > 120 * 20  # most of the fixture's rows are far from their limits


@pytest.fixture(scope="module")
def shallow_run(tmp_path_factory):
    """A run whose lesion reaches back past the snake base (from 22 mm behind the cup), so that shaft
    balls lie in it, far from the wall."""
    d = tmp_path_factory.mktemp("shallow")
    lesion = write_ball(d / "ball.npz", 28.0, (0.0, 0.0, 50.0))
    return build_run(scenario_with(lesion, file=str(write_path(d / "p.csv", [(0, 0, 68), (6, 0, 66)])),
                                   speed_mm_s=20.0))


@pytest.mark.parametrize("which", ["run", "shallow_run"])
def test_the_motion_bound_covers_every_samples_motion_since_its_reference(which, request):
    """A far sample is bounded without its point from the motion bound ``acc`` (module doc,
    "Samples far from the wall"): after every load along random walks -- small steps, large
    ones, wrist turns about the tool's axis, cable sweeps, a jump back -- each reference's
    ``acc`` is at least its sample's distance from it, and a reference inside the Lipschitz
    region is deeper than ``acc`` only where the point lies in the region too; the margins
    stay exact. In the shallow lesion the shaft's balls are bounded too."""
    run = request.getfixturevalue(which)
    real = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    robot = real.robot
    lo, hi = robot.sdm.cable_range
    rng = np.random.default_rng(5)
    field = real.field
    m_idx, shape = field.space.certified_to_index, np.array(field.space.certified.shape)

    def in_region(points):  # beyond the cup's face and in the field's grid (index in [-1, n))
        h = field.to_hole(points)
        idx = h @ m_idx[:3, :3].T + m_idx[:3, 3]
        return (h[:, 2] > field.half) & np.all((idx >= -1.0) & (idx < shape), axis=1)

    checked = skipped = deep = shaft_left = 0
    for scale, cable, wrist in ((3e-4, 2e-4, 0.0), (3e-3, 2e-3, 0.0), (1e-4, 0.0, 2e-2), (1e-3, 0.3, 5e-3)):
        fixture = FreeSpaceFixture(real.field, robot, real.body, shaft_radius=real.shaft_radius)
        tool, cap = fixture._tool, fixture._tool.cap_shaft
        q0 = q = run.plant.read()
        for step in range(60 * (1 + HEAVY)):
            q = q + rng.normal(scale=[scale] * 6 + [0.0])
            q[5] += rng.normal(scale=wrist)
            q[6] = float(np.clip(q[6] + rng.normal(scale=cable * (hi - lo)), lo, hi))
            if step == 45:
                q = q0.copy()  # back to the start: the references are far behind
            state = robot.state(q, measured=True)
            before = tool.unplaced
            m = fixture.margin(state)
            skipped += tool.unplaced - before
            smp = fixture.samples(state)  # every point, exactly
            shaft_left += int(((np.asarray(tool.Placed)[: len(smp.parts)] == 0) & (smp.parts == 0)).sum())
            assert m == pytest.approx(float(smp.clearance.min()), abs=1e-15)
            k = len(smp.parts)
            nshaft = int((smp.parts == 0).sum())
            sid = np.where(np.arange(k) < nshaft, np.arange(k), cap + np.arange(k) - nshaft)
            ref = np.asarray(tool.Hasref)[sid]
            has = ref >= 1  # a reference (in the grid; 2: and beyond the face)
            moved = np.linalg.norm(smp.points - np.asarray(tool.Ref)[sid], axis=1)
            acc = np.asarray(tool.Acc)[sid]
            assert np.all(acc[has] >= moved[has]), (scale, step, float(np.max((moved - acc)[has])))
            inside = (ref == 2) & (acc < np.asarray(tool.Regd)[sid])
            assert np.all(in_region(smp.points[inside]))
            # a sample left without its point: in the region, its bound below its distance
            left = np.asarray(tool.Placed)[:k] == 0
            assert np.all(in_region(smp.points[left]))
            assert np.all(np.asarray(tool.D)[:k][left] <= smp.distance[left])
            checked += int(has.sum())
            deep += int(inside.sum())
    assert checked > 5000 and deep > 2000 and skipped > 500
    if which == "shallow_run":
        assert shaft_left > 500
    # The region's depth: a ball of that radius about a point stays in the region.
    pts = field.hole.to_world(rng.uniform([-0.03, -0.03, -0.005], [0.03, 0.03, 0.1], (3000, 3)))
    depth = field._kernel.region_margins(pts)
    assert (depth > 1e-3).sum() > 300 and (depth <= 0.0).sum() > 300
    assert not np.any(in_region(pts[depth < -1e-6]))  # outside (beyond rounding): not in the region
    u = rng.normal(size=pts.shape)
    u /= np.linalg.norm(u, axis=1)[:, None]
    for frac in (0.5, 0.999):
        ok = depth > 0.0
        assert np.all(in_region(pts[ok] + frac * depth[ok, None] * u[ok]))
    # ... and no deeper than the nearest plane: one step past it, towards the face, leaves
    axis = field.hole.rotation[:, 2]
    near_face = (depth > 0.0) & (np.abs(field.to_hole(pts)[:, 2] - field.half - depth) < 1e-9)
    assert near_face.sum() > 10
    assert not np.any(in_region(pts[near_face] - (depth[near_face, None] + 1e-6) * axis))


def test_a_pickled_or_copied_fixture_keeps_its_exact_probe_and_its_kernel(run):
    """A pickled (or deep-copied) fixture: its samples() still evaluate every distance
    exactly (body.csv's clearances), the same as the original's, and its step kernel runs
    its own arithmetic."""
    import copy
    import pickle

    fx = next(f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture))
    state = run.controller.robot.state(run.plant.read(), measured=True)
    want = fx.samples(state)
    for clone in (pickle.loads(pickle.dumps(fx)), copy.deepcopy(fx)):
        assert clone._probe.exact_all == 1 and clone._tool.exact_all == 0
        assert clone._kernel.arith is clone._tool
        got = clone.samples(state)
        np.testing.assert_allclose(got.distance, want.distance, rtol=0, atol=1e-15)
        assert clone.margin(state) == pytest.approx(fx.margin(state), abs=1e-15)
