"""Sweeps (issue 9, part 4): the plan is executable, the swept volume is exact, the run
removes what the plan covers, and the posture task does what it says.

Small lesions and high speeds keep this file to seconds; the example lesion and the
unseen shapes are measured by benchmarks/bench_sweep.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake import PostureTask
from rcmsnake.control.controller import Controller
from rcmsnake.control.fixtures import insertion_depth, rcm_distance
from rcmsnake.errors import InputError, UnreachableError
from rcmsnake.planning.lesion import Lesion
from rcmsnake.planning.sweep import (
    KIND_LINK,
    SPEED_HEADROOM,
    LesionField,
    derived_spacing,
    plan_sweep,
    swept_volume,
)
from rcmsnake.planning.throughhole import ThroughHoleModel
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.sweep import COVERAGE_KEYS, run_sweep

SCENARIO = load_scenario()
HOLE = SCENARIO.hole()


def ellipsoid_lesion(centre_mm, semi_mm, voxel_mm=0.5, pad_mm=3.5, rotation=None) -> Lesion:
    """An ellipsoid (hole frame, mm) as a voxel mask on a world-aligned grid."""
    centre = HOLE.to_world(np.asarray(centre_mm, dtype=float) * 1e-3)
    extent = max(semi_mm) * 1e-3 + pad_mm * 1e-3
    h = voxel_mm * 1e-3
    n = int(math.ceil(2 * extent / h)) + 1
    lo = centre - extent
    idx = np.indices((n, n, n)).reshape(3, -1).T
    local = HOLE.to_hole(lo + idx * h) - np.asarray(centre_mm) * 1e-3
    if rotation is not None:
        local = local @ rotation
    inside = np.sum((local / (np.asarray(semi_mm) * 1e-3)) ** 2, axis=1) <= 1.0
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = lo
    return Lesion(inside.reshape(n, n, n), affine, "ellipsoid")


@pytest.fixture(scope="module")
def small():
    """A 0.5 mL ellipsoid well inside the reach of hole 0, and its plan at 40 mm/s."""
    lesion = ellipsoid_lesion((2.0, -1.0, 66.0), (6.0, 5.0, 4.0))
    field = LesionField(lesion.mask, lesion.affine)
    return lesion, field, plan_sweep(SCENARIO, field, speed=0.04)


# ----------------------------------------------------------------------------- the plan
def test_every_waypoint_has_a_configuration_that_reaches_it_through_the_hole_centre(small):
    _, _, plan = small
    robot = SCENARIO.robot()
    for q, p in zip(plan.q[::7], plan.points[::7]):
        st = robot.state(q)
        assert np.linalg.norm(st.tip - p) < 1e-9
        assert rcm_distance(st, HOLE.origin) < 1e-9


def test_the_plan_keeps_every_limit_with_margin(small):
    _, _, plan = small
    setup = SCENARIO.build()
    robot = setup.robot
    for q in plan.q[::5]:
        st = robot.state(q)
        for f in setup.controller.fixtures:
            assert f.margin(st) > 0.0, f.name
        depth = insertion_depth(st, HOLE.origin)
        assert 0.025 + 1e-4 < depth < 0.055 - 1e-4
    arm = robot.arm
    assert np.all(plan.q[:, :6] > arm.q_min + 0.09) and np.all(plan.q[:, :6] < arm.q_max - 0.09)


def test_the_plan_is_one_continuous_branch_within_the_speed_limits(small):
    _, _, plan = small
    setup = SCENARIO.build()
    limits = next(f for f in setup.controller.fixtures if f.name == "joint_velocity").speeds
    dq = np.abs(np.diff(plan.q, axis=0))
    dt = np.diff(plan.times)
    assert np.all(dt > 0)
    assert np.all(dq / dt[:, None] <= SPEED_HEADROOM * limits * (1 + 1e-9))
    # continuity: no waypoint needs a reconfiguration (a big joint jump)
    assert dq[:, :6].max() < 0.2  # the planner's own continuity bound between waypoints
    speed = np.linalg.norm(np.diff(plan.points, axis=0), axis=1) / dt
    assert speed.max() <= plan.speed * (1 + 1e-9)


def test_waypoints_keep_the_cutter_inside_the_lesion_up_to_the_tolerance(small):
    """Every waypoint of a segment with the cutter on (transits may leave the lesion)."""
    _, field, plan = small
    on = np.flatnonzero(plan.cutting)
    sdf = field.distance(plan.points[np.union1d(on, on + 1)])
    assert sdf.min() >= plan.cutter_radius - plan.overcut_tolerance - 0.05e-3


def test_lanes_never_cross_the_hole_axis(small):
    _, _, plan = small
    local = HOLE.to_hole(plan.points)
    lateral = np.hypot(local[:, 0], local[:, 1])
    assert lateral.min() > 0.2 * plan.spacing


def test_the_planned_sweep_covers_a_reachable_lesion_without_overcut(small):
    lesion, field, plan = small
    removed = swept_volume(field, plan.points, plan.times, plan.cutter_radius)
    cut = np.isfinite(removed)
    assert np.count_nonzero(cut & lesion.mask) / lesion.voxel_count >= 0.97
    assert not np.any(cut & (field.sdf < -plan.overcut_tolerance))


def test_spacing_is_derived_from_the_cutter_radius():
    assert derived_spacing(2e-3) == pytest.approx(0.95 * math.sqrt(3) * 2e-3)
    lesion = ellipsoid_lesion((0.0, 3.0, 66.0), (4.0, 3.5, 3.0))
    plan = plan_sweep(SCENARIO.with_overrides(lesion={"cutter_radius_mm": 1.5}), lesion, speed=0.05)
    assert plan.spacing == pytest.approx(derived_spacing(1.5e-3))
    given = plan_sweep(SCENARIO.with_overrides(lesion={"spacing_mm": 2.0}), lesion, speed=0.05)
    assert given.spacing == pytest.approx(2e-3)


def test_a_lesion_out_of_reach_or_too_thin_is_refused():
    far = ellipsoid_lesion((60.0, 0.0, 20.0), (4.0, 4.0, 4.0))
    with pytest.raises(UnreachableError, match="no part of the lesion can be swept"):
        plan_sweep(SCENARIO, far)
    thin = ellipsoid_lesion((0.0, 3.0, 66.0), (6.0, 6.0, 1.0))  # thinner than 2 (r - tol)
    with pytest.raises(UnreachableError, match="inside the lesion"):
        plan_sweep(SCENARIO, thin)


@pytest.mark.parametrize("kwargs, match", [
    ({"cutter_radius": float("nan")}, "cutter radius"),
    ({"cutter_radius": -1e-3}, "cutter radius"),
    ({"spacing": 0.0}, "spacing"),
    ({"spacing": 2.4e-6}, "at least the lesion's voxel edge"),  # 2.4 mm typed in metres: hung
    ({"overcut_tolerance": 3e-3}, "below the cutter radius"),
    ({"speed": float("inf")}, "speed"),
])
def test_bad_plan_arguments_are_refused(small, kwargs, match):
    _, field, _ = small
    with pytest.raises(InputError, match=match):
        plan_sweep(SCENARIO, field, **kwargs)


def test_an_empty_mask_is_refused():
    with pytest.raises(InputError, match="empty"):
        LesionField(np.zeros((4, 4, 4), dtype=bool), np.eye(4) * 1e-3)


# ----------------------------------------------------------------------------- swept volume
def _brute_force(field, pts, radius):
    centres = field.centres()
    best = np.full(centres.shape[0], np.inf)
    for a, b in zip(pts[:-1], pts[1:]):
        ab = b - a
        u = np.clip((centres - a) @ ab / max(ab @ ab, 1e-30), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a + u[:, None] * ab - centres, axis=1))
    return (best <= radius).reshape(field.mask.shape)


def test_swept_volume_is_the_exact_capsule_union():
    rng = np.random.default_rng(3)
    mask = np.zeros((30, 30, 30), dtype=bool)
    mask[10:20, 10:20, 10:20] = True
    field = LesionField(mask, np.diag([5e-4, 5e-4, 5e-4, 1.0]))
    for _ in range(3):
        pts = 7.5e-3 + rng.uniform(-4e-3, 4e-3, size=(6, 3))  # long segments: 2-6 mm
        times = np.arange(6, dtype=float)
        removed = swept_volume(field, pts, times, 1.3e-3)
        np.testing.assert_array_equal(np.isfinite(removed), _brute_force(field, pts, 1.3e-3))
        assert removed[np.isfinite(removed)].max() <= times[-1]


def test_swept_volume_times_are_first_contact():
    mask = np.ones((3, 3, 40), dtype=bool)
    field = LesionField(mask, np.diag([1e-3, 1e-3, 1e-3, 1.0]))
    pts = np.array([[1e-3, 1e-3, 0.0], [1e-3, 1e-3, 0.039]])
    removed = swept_volume(field, pts, np.array([0.0, 39.0]), 0.5e-3)
    along = removed[1, 1, :]
    assert np.all(np.isfinite(along))
    # 1 mm/s along k: voxel k is first within 0.5 mm at t = k - 0.5 (to a quarter voxel)
    expected = np.maximum(np.arange(40.0) - 0.5, 0.0)
    assert np.all(along >= expected - 1e-9) and np.all(along <= expected + 0.25 + 1e-9)


def test_swept_volume_refuses_mismatched_times():
    field = LesionField(np.ones((2, 2, 2), dtype=bool), np.eye(4) * 1e-3)
    with pytest.raises(InputError, match="as many times"):
        swept_volume(field, np.zeros((3, 3)), np.zeros(2), 1e-3)


# ----------------------------------------------------------------------------- execution
@pytest.fixture(scope="module")
def executed():
    lesion = ellipsoid_lesion((2.0, -1.0, 66.0), (6.0, 5.0, 4.0))
    return run_sweep(SCENARIO, lesion, hole=0, speed=0.04)


def test_the_executed_sweep_removes_what_is_reachable(executed):
    c = executed.coverage
    assert tuple(c) == COVERAGE_KEYS
    assert c["reachable_fraction"] == pytest.approx(1.0)
    assert c["achieved_fraction"] >= 0.97 * c["reachable_fraction"]
    assert c["achieved_fraction"] >= c["planned_fraction"] - 0.01
    assert c["overcut_ml"] <= 0.01 * c["lesion_volume_ml"]
    assert c["tip_error_p95_mm"] <= 0.2
    assert c["infeasible_ticks"] == 0
    assert c["rcm_dist_max_mm"] <= 5.0
    assert c["ticks"] == executed.tip_errors.shape[0]


def test_the_written_lesion_npz_reads_back_in_the_world_frame(executed, tmp_path):
    """lesion.npz records its frame: read back with the default frame="hole" it was taken
    for hole coordinates and reported 470 mm out of reach."""
    from rcmsnake.errors import DataFileError
    from rcmsnake.outputs import write_sweep_lesion_npz
    from rcmsnake.planning.lesion import load_lesion

    path = tmp_path / "lesion.npz"
    write_sweep_lesion_npz(path, executed)
    with pytest.raises(DataFileError, match="records frame 'world'"):
        load_lesion(path, hole=HOLE)
    back = load_lesion(path, frame="world", hole=HOLE)
    np.testing.assert_array_equal(back.mask, executed.lesion.mask)
    np.testing.assert_allclose(back.affine, executed.lesion.affine, atol=1e-15)


def test_the_summary_warns_when_the_plant_left_the_rcm_tolerance(executed):
    from dataclasses import replace

    from rcmsnake.simulation.sweep import sweep_summary

    assert "WARNING" not in sweep_summary(executed)
    left = replace(executed, coverage={**executed.coverage, "rcm_dist_max_mm": 7.1},
                   metrics={**executed.metrics, "status_counts": {"ok": 43, "recovery": 2104}})
    last = sweep_summary(left).splitlines()[-1]
    assert "WARNING" in last and "7.100 mm" in last and "2104 ticks in recovery" in last


def test_achieved_coverage_is_recomputed_from_the_true_tip(executed):
    """The achieved share is the swept volume of the logged true tip path, not the plan's."""
    lesion = executed.lesion
    field = LesionField(lesion.mask, lesion.affine)
    tips = np.column_stack([executed.samples[k] for k in ("tip_x_mm", "tip_y_mm", "tip_z_mm")]) * 1e-3
    assert tips.shape[0] == executed.coverage["ticks"]  # short run: every row kept
    start = executed.plan.points[:1]
    removed = swept_volume(field, np.vstack((start, tips)),
                           np.concatenate(([0.0], executed.samples["t_s"])), executed.plan.cutter_radius,
                           executed.segments[0].cut)
    np.testing.assert_array_equal(np.isfinite(removed), np.isfinite(executed.removed_at))


def test_the_sweep_crosses_no_lane_through_the_axis_and_links_are_short(executed):
    plan = executed.plan
    seg = np.linalg.norm(np.diff(plan.points, axis=0), axis=1)
    link = plan.kinds[1:] == KIND_LINK
    assert seg[link].sum() < 0.2 * plan.length


# ----------------------------------------------------------------------------- posture task
def test_posture_task_without_target_adds_nothing(setup):
    task = PostureTask()
    R, s = task.residual(setup.robot.state(setup.q0))
    assert R.shape == (0, 7) and s.shape == (0,)


def test_a_fulfilled_posture_task_gives_zero_motion(setup):
    base = setup.controller
    task = PostureTask(target=setup.q0)
    ctl = Controller(setup.robot, base.fixtures, dt=base.dt, weights=base.weights, tasks=(task,))
    st = setup.robot.state(setup.q0)
    res = ctl.step(st, st.tip)
    np.testing.assert_allclose(res.dq, 0.0, atol=1e-12)


def test_posture_task_moves_the_redundancy_towards_its_target_and_keeps_the_tip(setup):
    """With the tip held, a posture target with another wrist roll is approached through
    the redundancy; the tip stays put (to the tip task's precision)."""
    base = setup.controller
    robot = setup.robot
    st = robot.state(setup.q0)
    target = setup.q0.copy()
    target[5] += 0.2  # roll about the shaft: the SDM is straight, the tip does not move
    task = PostureTask(target=target)
    ctl = Controller(robot, base.fixtures, dt=base.dt, weights=base.weights, tasks=(*base.tasks, task))
    state = st
    for _ in range(40):
        state = ctl.step(state, st.tip).state
    assert abs(state.q[5] - target[5]) < 0.02
    assert np.linalg.norm(state.tip - st.tip) < 2e-5


def test_posture_task_validates(setup):
    with pytest.raises(InputError):
        PostureTask(weights=[1.0] * 6)
    with pytest.raises(InputError):
        PostureTask(weights=[-1.0] + [1.0] * 6)
    with pytest.raises(InputError):
        PostureTask(target=[0.0] * 7 + [1.0])
    task = PostureTask(target=setup.q0)
    R, s = task.residual(setup.robot.state(setup.q0))
    np.testing.assert_allclose(R, np.diag(task.weights))
    np.testing.assert_allclose(s, 0.0)
    task.set_target(None)
    assert task.target is None


def test_the_sweep_reference_sets_the_posture_target(small):
    _, _, plan = small
    task = PostureTask()
    ref = plan.reference(task)
    np.testing.assert_array_equal(task.target, plan.q[0])
    t = 0.5 * (plan.times[10] + plan.times[11])
    tip = ref.at(t)
    np.testing.assert_allclose(tip, 0.5 * (plan.points[10] + plan.points[11]), atol=1e-12)
    np.testing.assert_allclose(task.target, 0.5 * (plan.q[10] + plan.q[11]), atol=1e-12)
    np.testing.assert_array_equal(ref.at(1e9), plan.points[-1])
    np.testing.assert_array_equal(task.target, plan.q[-1])
    assert ref.duration == plan.duration and ref.length == pytest.approx(plan.length)


def test_the_through_hole_model_agrees_with_the_robot():
    """The outward-branch configuration of random reachable points reaches them exactly."""
    setup = SCENARIO.build()
    model = ThroughHoleModel.from_scenario(SCENARIO, setup.robot, HOLE)
    rng = np.random.default_rng(7)
    pts = np.column_stack((rng.uniform(-0.02, 0.02, 40), rng.uniform(-0.02, 0.02, 40),
                           rng.uniform(0.05, 0.08, 40)))
    pts = pts[model.reach_margin(pts) > 0][:8]
    assert pts.shape[0] >= 4
    for p in pts:
        cable = model.choose_cables(p[None])
        pose = model.flange_poses(p[None], cable)[0][0]
        q = model.arm_ik_far(pose, setup.q0)
        assert q is not None
        st = setup.robot.state(np.append(q, cable[0]))
        np.testing.assert_allclose(st.tip, HOLE.to_world(p), atol=1e-9)


def test_a_piece_is_cut_where_its_own_waypoints_have_no_cable(small, monkeypatch):
    """The builder's exact check refusing what the admissible set admits (with bone: a
    configuration the interpolated table called clear) costs the waypoints it refuses, not
    the whole lane: a ball of 0.5 mm at the admissible set's edge in the middle layer (where
    the table's error lies) that no cable may reach, unknown to the planner's sets, cuts the
    lanes and contours through it, the parts are executed, and only waypoints near the ball
    are left out, each listed with the builder's reason."""
    from rcmsnake.planning.sweep_path import OUT_OF_REACH

    lesion, field, plain = small
    ball = np.array([6.25e-3, -1.0e-3, 66e-3])  # hole frame: on the middle layer's contour
    radius = 0.5e-3
    choose = ThroughHoleModel.choose_cables

    def blocked(self, points_hole, **kwargs):
        out = choose(self, points_hole, **kwargs)
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out[np.linalg.norm(p - ball, axis=1) < radius] = np.nan
        return out

    monkeypatch.setattr(ThroughHoleModel, "choose_cables", blocked)
    plan = plan_sweep(SCENARIO, field, speed=0.04)
    path = HOLE.to_hole(plan.points)
    assert np.linalg.norm(path - ball, axis=1).min() >= radius  # the builder refused it
    assert plan.skipped and all(s["reason"] == OUT_OF_REACH for s in plan.skipped)
    left = np.vstack([HOLE.to_hole(s["points"]) for s in plan.skipped])
    # Only the refused waypoints (and runs of one waypoint between them) are left out.
    assert np.linalg.norm(left - ball, axis=1).max() < radius + 1.0e-3
    # What the plan sweeps shrinks by about the ball and the cutter around it, not by lanes.
    def cut(p):
        return np.isfinite(swept_volume(field, p.points, p.times, p.cutter_radius, p.cutting)) & lesion.mask

    lost = np.count_nonzero(cut(plain) & ~cut(plan)) * float(np.prod(field.spacing))
    assert lost < 4.0 / 3.0 * math.pi * (radius + plan.cutter_radius) ** 3


def test_the_order_takes_the_nearest_piece_that_keeps_the_wrist_within_its_window():
    """With the wrist near +pi (turning with the azimuth), the nearest piece, which lies the
    short way on past the seam and turns on further, would leave the wrist beyond pi + 20 deg:
    a farther piece the wrist reaches inside the window goes first. Without a known wrist
    (or turning sense) the nearest goes first, as before; a loop (it starts at the seam) is
    never held back."""
    from rcmsnake.planning.sweep_lattice import KIND_LANE, _Piece
    from rcmsnake.planning.sweep_order import _nearest

    def arc(a0, a1, r=5e-3, z=0.06):
        a = np.radians(np.linspace(a0, a1, 30))
        return np.column_stack((r * np.cos(a), r * np.sin(a), np.full(a.size, z)))

    current = arc(170, 170)[0]
    beyond = _Piece(arc(175, 260), False, KIND_LANE)  # nearest: the wrist would end at ~ +260 deg
    back = _Piece(arc(150, 60), False, KIND_LANE)  # farther, but the wrist stays inside
    wrist = math.radians(170.0)
    assert _nearest([beyond, back], current) == 0
    assert _nearest([beyond, back], current, wrist, 0.0) == 0
    assert _nearest([beyond, back], current, wrist, 1.0) == 1
    assert _nearest([beyond, back], current, -wrist, -1.0) == 1  # the same wrist, the other sense
    loop = _Piece(arc(0, 354, r=8e-3), True, KIND_LANE)  # 3 mm away, `beyond` 0.4 mm
    assert _nearest([beyond, loop], current, wrist, 1.0) == 1
