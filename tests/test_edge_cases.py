"""Singular and edge configurations, boundary states, degenerate and very long paths.

- UR5 wrist (q5 = 0), elbow (q3 = 0) and shoulder singularities, exactly and nearly: a
  controller built around the configuration (the RCM on its shaft axis) steps finitely,
  within the speed limits and inside every fixture;
- the cable at either end of its range; the shaft exactly through the RCM (u = 0); a
  target exactly on the tip (dq = 0);
- states on a fixture's boundary (the controller must neither leave it nor stop for ever);
- a zero-length path; a path of >= 1e5 ticks (2e4 by default, see ``LONG_TICKS``) streams
  to disk with one row per tick in bounded memory.
"""

from __future__ import annotations

import csv
import math
import os
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from rcmsnake.control.controller import Controller, StepStatus
from rcmsnake.control.fixtures import (
    CableLimits,
    InsertionLimits,
    JointPositionLimits,
    JointVelocityLimits,
    ShaftConeFixture,
    VirtualRCM,
    insertion_depth,
    rcm_distance,
)
from rcmsnake.control.tasks import ShaftCenteringTask
from rcmsnake.outputs import simulate
from rcmsnake.planning.paths import Reference, write_path_csv
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation import loop as simulation
from rcmsnake.simulation.loop import COLUMNS

ROUNDING = 1e-12
DT = 1 / 125
CABLE_SPEED = 0.005  # [m/s]

# The very long run: 2e4 ticks by default (~15 s); RCMSNAKE_LONG_TICKS=100000 for 1e5.
LONG_TICKS = int(os.environ.get("RCMSNAKE_LONG_TICKS", "20000"))


# --------------------------------------------------------------------------- helpers
def controller_around(robot, q, *, radius=0.005, centering=True, depth=0.04, cable=None):
    """A controller whose RCM lies on the shaft axis of ``q``, ``depth`` before the snake
    base (the README's example set-up), with the default fixtures."""
    point, axis = robot.shaft_axis(q)
    rcm = point + (robot.tool_length - depth) * axis
    fixtures = [
        VirtualRCM(rcm, radius, sides=16),
        InsertionLimits(rcm, 0.025, 0.055),
        cable or CableLimits(robot),
        JointPositionLimits(robot),
        JointVelocityLimits(robot, cable_speed=CABLE_SPEED),
        ShaftConeFixture(axis, math.radians(30.0)),
    ]
    tasks = [ShaftCenteringTask(rcm, 0.3)] if centering else []
    return Controller(robot, fixtures, dt=DT, tasks=tasks), rcm


def speed_step(controller) -> np.ndarray:
    f = next(f for f in controller.fixtures if isinstance(f, JointVelocityLimits))
    return np.asarray(f.speeds) * controller.dt


def assert_safe(controller, result, q_before, rcm, radius) -> None:
    """One step's hard guarantees, from a state inside every fixture."""
    dq = result.dq
    assert np.all(np.isfinite(dq)) and np.all(np.isfinite(result.q)), dq
    assert np.all(np.abs(dq) <= speed_step(controller) + 1e-12), dq
    if result.held:
        assert np.array_equal(dq, np.zeros(7))
    assert np.array_equal(result.q, q_before + dq)
    assert rcm_distance(result.state, rcm) <= radius + ROUNDING
    lo, hi = controller.robot.sdm.cable_range
    assert lo - ROUNDING <= result.q[6] <= hi + ROUNDING
    for f in controller.fixtures:
        assert f.margin(result.state) >= -ROUNDING, (f.name, f.margin(result.state))


def drive_around(controller, state, rcm, radius, rng, legs=6, steps=12, reach=(0.001, 0.02)):
    """Targets in random directions around the tip; every step checked. Returns statuses."""
    statuses = []
    for _ in range(legs):
        d = rng.normal(size=3)
        target = state.tip + d / np.linalg.norm(d) * rng.uniform(*reach)
        for _ in range(steps):
            result = controller.step(state, target)
            assert_safe(controller, result, state.q, rcm, radius)
            statuses.append(result.status)
            state = result.state
    return statuses, state


@pytest.fixture(scope="module")
def base():
    return load_scenario().build()


def _shoulder_singular(robot, q):
    """``q`` with q2 moved onto the shoulder singularity (det J = 0 with q3, q5 != 0)."""
    def det(x):
        return np.linalg.det(robot.arm.jacobian(np.r_[q[0], x, q[2:6]]))

    grid = np.linspace(-math.pi, 0.0, 721)
    values = [det(x) for x in grid]
    i = next(i for i in range(len(grid) - 1) if np.sign(values[i]) != np.sign(values[i + 1]))
    out = q.copy()
    out[1] = brentq(det, grid[i], grid[i + 1], xtol=1e-15)
    return out


def _singular(name, robot, q0):
    q = q0.copy()
    if name == "wrist":
        q[4] = 0.0
    elif name == "wrist-near":
        q[4] = 1e-7
    elif name == "elbow":
        q[2] = 0.0
    elif name == "elbow-near":
        q[2] = 1e-7
    elif name == "wrist+elbow":
        q[2] = q[4] = 0.0
    elif name == "shoulder":
        q = _shoulder_singular(robot, q)
    return q


# --------------------------------------------------------------------------- singularities
@pytest.mark.parametrize("name", ["wrist", "wrist-near", "elbow", "elbow-near", "wrist+elbow",
                                  "shoulder"])
@pytest.mark.parametrize("centering", [True, False], ids=["centred", "no-centring"])
def test_steps_at_arm_singularities_are_finite_bounded_and_safe(base, name, centering):
    robot = base.robot
    q = _singular(name, robot, base.q0)
    sigma = np.linalg.svd(robot.arm.jacobian(q[:6]), compute_uv=False)
    if not name.endswith("near"):
        assert sigma[-1] < 1e-9, f"{name}: not singular (sigma_min {sigma[-1]:g})"
    controller, rcm = controller_around(robot, q, centering=centering)
    state = robot.state(q)
    assert all(f.margin(state) >= 0 for f in controller.fixtures)
    rng = np.random.default_rng(sum(map(ord, name)))
    statuses, _ = drive_around(controller, state, rcm, 0.005, rng)
    assert StepStatus.OK in statuses or StepStatus.SCALED in statuses  # it does move


def test_a_path_next_to_the_wrist_singularity_is_followed_safely(base):
    """q5 = 1e-3 rad (0.06 deg from the wrist singularity): the tip follows a 25 mm path,
    every tick finite, within the speed limits and inside every fixture."""
    robot = base.robot
    q = base.q0.copy()
    q[4] = 1e-3
    controller, rcm = controller_around(robot, q)
    state = robot.state(q)
    start = state.tip
    ref = Reference(np.array([start, start + [0.0, 0.01, 0.0], start + [0.01, 0.01, 0.005]]),
                    0.02)
    worst = 0.0
    for k in range(int(ref.duration / DT) + 20):
        target = ref.at((k + 1) * DT)
        result = controller.step(state, target)
        assert_safe(controller, result, state.q, rcm, 0.005)
        state = result.state
        worst = max(worst, float(np.linalg.norm(state.tip - target)))
    assert worst < 1e-3, f"tracking error {worst * 1e3:.3f} mm next to the singularity"


# --------------------------------------------------------------------------- boundaries
@pytest.mark.parametrize("end", ["lo", "hi"])
def test_the_cable_at_either_limit_never_leaves_its_range(base, end):
    robot = base.robot
    lo, hi = robot.sdm.cable_range
    q = base.q0.copy()
    q[6] = lo if end == "lo" else hi
    controller, rcm = controller_around(robot, q)
    state = robot.state(q)
    rng = np.random.default_rng(11 if end == "lo" else 12)
    _, state = drive_around(controller, state, rcm, 0.005, rng, legs=8, steps=10)
    # a target that needs the cable to leave the limit inwards is followed
    inward = robot.state(np.r_[q[:6], 0.5 * (lo + hi)]).tip
    for _ in range(300):
        result = controller.step(state, inward)
        assert_safe(controller, result, state.q, rcm, 0.005)
        state = result.state
    assert lo < state.q[6] < hi


def test_cable_limits_narrower_than_the_calibrated_range_hold(base):
    robot = base.robot
    q = base.q0.copy()
    q[6] = 0.002
    controller, rcm = controller_around(robot, q, cable=CableLimits(robot, 0.001, 0.003))
    state = robot.state(q)
    rng = np.random.default_rng(5)
    drive_around(controller, state, rcm, 0.005, rng, legs=8, steps=25)


@pytest.mark.parametrize("centering", [True, False], ids=["centred", "no-centring"])
def test_target_on_the_tip_with_the_shaft_exactly_on_the_rcm_commands_zero(base, centering):
    robot = base.robot
    controller, rcm = controller_around(robot, base.q0, centering=centering)
    state = robot.state(base.q0)
    closest = state.closest_point(rcm)[0]
    assert np.linalg.norm(closest - rcm) < 1e-15  # u = 0
    result = controller.step(state, state.tip.copy())
    assert result.status is StepStatus.OK
    # The tip error is zero by construction (the target is the tip's own copy). dq is exactly
    # zero only without the centring task: then the QP's linear term is exactly zero and
    # dq = 0 is feasible, so the solver returns 0. The centring task pulls on the shaft's
    # distance u from the RCM, which the set-up leaves at rounding level (< 1e-15 m here,
    # its size depends on the CPU's SIMD kernels), so dq is at rounding level too.
    assert result.tip_error == 0.0
    if centering:
        assert np.max(np.abs(result.dq)) <= 1e-12, result.dq
    else:
        assert np.array_equal(result.dq, np.zeros(7)), result.dq


def test_the_rcm_polygon_rows_are_well_defined_when_u_is_zero(base):
    robot = base.robot
    controller, _ = controller_around(robot, base.q0)
    state = robot.state(base.q0)
    problem = controller.build(state, state.tip + [0.001, 0.0, 0.0])
    block = problem.block("rcm")
    assert np.all(np.isfinite(block.G)) and np.all(np.isfinite(block.h))
    assert np.all(block.h > 0.0)  # strictly inside every face: dq = 0 is feasible
    assert np.linalg.matrix_rank(block.G) == 2  # the faces span the plane normal to the shaft


# --------------------------------------------------------------------------- liveness
def _with_fixture(controller, replacement):
    fixtures = [replacement if f.name == replacement.name else f for f in controller.fixtures]
    return Controller(controller.robot, fixtures, dt=controller.dt, weights=controller.weights,
                      max_tip_step=controller.task.max_step, tasks=controller.tasks)


@pytest.mark.parametrize("excess", [0.0, 5e-13, 1e-9, 1e-6],
                         ids=["on-boundary", "0.5pm-outside", "1nm-outside", "1um-outside"])
def test_a_state_at_the_insertion_limit_does_not_hold_for_ever(base, excess):
    """The snake base ``excess`` short of ``min_depth`` (as after a tiny disturbance); the
    target lies 5 mm deeper and 2 mm aside, inside the limits. It must be reached.

    (Before the controller's rework, a violation <= ~1e-9 m held the robot for ever:
    recovery declared ``infeasible`` when it could remove <= 1e-12 of excess, while the
    exact check let states up to 1e-12 outside through.)
    """
    controller = base.controller
    state = controller.robot.state(base.q0)
    rcm = base.hole.origin
    depth = insertion_depth(state, rcm)
    target = state.tip + 0.005 * state.axis + [0.002, 0.0, 0.0]

    def reach(ctrl, ticks=200):
        s = state
        held = 0
        for _ in range(ticks):
            r = ctrl.step(s, target)
            assert np.all(np.isfinite(r.dq)) and np.all(np.abs(r.dq) <= speed_step(ctrl) + 1e-12)
            held += r.held
            s = r.state
        return float(np.linalg.norm(s.tip - target)), held, r

    control, _, _ = reach(_with_fixture(controller, InsertionLimits(rcm, depth - 1e-3, 0.055)))
    assert control < 1e-6  # reachable under a satisfied limit
    err, held, last = reach(_with_fixture(controller, InsertionLimits(rcm, depth + excess, 0.055)))
    assert err < 1e-4, (f"held {held} of 200 ticks, {err * 1e3:.3f} mm from a reachable target; "
                        f"last: {last.status.value}: {last.message}")


@pytest.mark.parametrize("direction", [(1, 0, 0), (0, 1, 0), (0, -1, 0)])
def test_after_pushing_into_the_cone_the_start_can_be_reached_again(base, direction):
    """Default scenario: ask for a tip 80 mm sideways (unreachable) for 0.5 s, so the shaft
    ends on the 30 deg cone; then ask for the start tip again (reachable: it is where the
    set-up began). It must get there.

    (Regression: before the fixtures had linearisation margins, the controller held for
    ever here -- "the step failed the exact check of cone after 8 halvings": on the
    boundary the linearised row allowed a tangential slide whose exact angle grew at
    second order by more than EXACT_TOLERANCE even after 8 halvings.)
    """
    controller = load_scenario().build().controller  # a fresh one: the test drives it hard
    q0 = base.q0
    state = controller.robot.state(q0)
    home = state.tip.copy()
    far = home + 0.08 * np.asarray(direction, dtype=float)
    for _ in range(62):
        state = controller.step(state, far).state
    held = 0
    for _ in range(300):
        result = controller.step(state, home)
        held += result.held
        state = result.state
    err = float(np.linalg.norm(state.tip - home))
    assert err < 1e-4, (f"held {held} of 300 ticks, {err * 1e3:.2f} mm from the start; last: "
                        f"{result.status.value}: {result.message}")


# --------------------------------------------------------------------------- degenerate paths
def test_a_zero_length_reference_is_held_on_the_point(base):
    controller = base.controller
    point = base.path_world[0]
    ref = Reference(np.array([point, point, point]), 0.005)
    assert ref.length == 0.0 and ref.duration == 0.0
    state = controller.robot.state(base.q0)
    for k in range(400):
        target = ref.at((k + 1) * DT)
        assert np.array_equal(target, point)
        result = controller.step(state, target)
        assert_safe(controller, result, state.q, base.hole.origin, base.radius)
        state = result.state
    assert np.linalg.norm(state.tip - point) < 1e-6


def test_a_zero_length_path_runs_in_the_simulation(tmp_path):
    point = load_scenario().build().path_world[0]
    still = write_path_csv(tmp_path / "still.csv", np.array([point] * 4))
    scenario = load_scenario().with_overrides(path={"kind": "csv", "file": str(still), "frame": "world"})
    result = simulate(scenario, out_dir=tmp_path / "out", plots=False)
    assert result.metrics["ticks"] == 1
    assert result.metrics["path_length_mm"] == 0.0
    assert result.metrics["tip_error_max_mm"] < 1e-3
    with open(tmp_path / "out" / "trajectory.csv", encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    assert len(rows) == 2 and tuple(rows[0]) == COLUMNS


def test_a_zero_length_path_csv_runs(tmp_path):
    """A path file whose points are all equal: the tip goes to the point and the run ends.

    Regression: ``read_path_csv`` used to refuse it ("only 1 distinct point(s); a path needs
    at least 2") although ``Reference`` and ``simulate`` support a zero-length path (above).
    """
    hole_pt = [0.0, 0.0, 65.0]
    path = tmp_path / "still.csv"
    path.write_text("x_mm,y_mm,z_mm\n" + "\n".join(",".join(map(str, hole_pt)) for _ in range(3))
                    + "\n")
    scenario = load_scenario().with_overrides(path={"kind": "csv", "file": str(path)})
    result = simulate(scenario, plots=False)
    assert result.metrics["ticks"] == 1


# --------------------------------------------------------------------------- long runs
def _peak_rss_kib() -> int:
    return int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


def _reset_peak_rss() -> None:
    Path("/proc/self/clear_refs").write_text("5")


def _speed_for(ticks: int) -> float:
    """The path speed [mm/s] that makes the default lesion path last ``ticks`` ticks."""
    setup = load_scenario().build()
    length_mm = Reference(setup.path_world, 1.0).length * 1e3
    return length_mm / ((ticks - 0.5) * setup.controller.dt)


def test_memory_of_a_run_does_not_grow_with_its_length(monkeypatch):
    """tracemalloc peak of a run 4x longer is no higher: the log streams, the in-memory
    samples are thinned (their cap lowered here to 50 rows so a short run exceeds it; the
    shipped cap is 20000) and the statistics are constant-size."""
    monkeypatch.setattr(simulation, "_SAMPLE_LIMIT", 50)
    scenario = load_scenario()
    peaks = {}
    for ticks in (200, 800):
        run = scenario.with_overrides(path={"speed_mm_s": _speed_for(ticks)})
        tracemalloc.start()
        try:
            result = simulate(run, plots=False)
            peaks[ticks] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert result.metrics["ticks"] == ticks
        assert len(result.samples["t_s"]) <= 50
    # a sample row costs ~1 kB: 600 more rows held would add ~600 kB
    assert peaks[800] - peaks[200] < 100_000, peaks


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")
def test_a_very_long_run_writes_one_row_per_tick_in_bounded_memory(tmp_path):
    """LONG_TICKS ticks (2e4 by default, ~15 s; set RCMSNAKE_LONG_TICKS=100000 for the
    1e5-tick run, ~75 s): trajectory.csv has a header and one row per tick, the in-memory
    samples stay within their 20000-row cap, and the peak RSS grows by far less than
    the log's size would need."""
    scenario = load_scenario().with_overrides(path={"speed_mm_s": _speed_for(LONG_TICKS)})
    out = tmp_path / "long"
    _reset_peak_rss()
    before = _peak_rss_kib()
    result = simulate(scenario, out_dir=out, plots=False, viewer=False)  # the loop's memory only
    grown_mib = (_peak_rss_kib() - before) / 1024
    ticks = result.metrics["ticks"]
    assert ticks == LONG_TICKS
    n_rows = 0
    with open(out / "trajectory.csv", encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        assert tuple(next(reader)) == COLUMNS
        last = None
        for row in reader:
            assert len(row) == len(COLUMNS)
            n_rows += 1
            last = row
    assert n_rows == ticks
    assert math.isclose(float(last[0]), ticks * result.setup.dt, rel_tol=1e-9)
    assert len(result.samples["t_s"]) <= 20000
    csv_mib = (out / "trajectory.csv").stat().st_size / 2**20
    assert result.metrics["rcm_dist_max_mm"] <= 5.0
    # the in-memory samples are capped (~1 kB x 20000 rows); the CSV is not held in memory
    assert grown_mib < 40 + 0.1 * csv_mib, f"peak RSS grew {grown_mib:.1f} MiB ({ticks} ticks)"
    print(f"\n[long run] {ticks} ticks, trajectory.csv {csv_mib:.1f} MiB, peak RSS +"
          f"{grown_mib:.1f} MiB, {len(result.samples['t_s'])} samples kept")
