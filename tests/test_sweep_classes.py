"""Sweeps on the lesion classes that broke them (issue 16): a split admissible set, a small
shallow part first, a layer thinner than the spacing, a ring around the hole axis that
needs more than a turn of the wrist, a thin tilted disc (strips at different depths), a
slab parallel to the layers, thin strips, and a sequence of holes. Small lesions on 1 mm voxels
keep this file to seconds per case; benchmarks/bench_sweep.py runs the full-size cohort.
"""

from __future__ import annotations

import numpy as np
import pytest

from rcmsnake.errors import InputError, ScenarioError
from rcmsnake.planning.lesion_classes import LESION_CLASSES, class_lesion
from rcmsnake.planning.reach import reach
from rcmsnake.planning.sweep import KIND_TRANSIT, LesionField, plan_sweep, swept_volume
from rcmsnake.scenario.schema import load_scenario

SCENARIO = load_scenario()
HOLE = SCENARIO.hole()


def _planned_share(kind, *, scale=1.0, voxel_mm=1.0, seed=1, scenario=SCENARIO):
    """(plan, planned / cuttable, planned cut outside the cuttable set / lesion)."""
    lesion = class_lesion(kind, HOLE, seed=seed, scale=scale, voxel_mm=voxel_mm)
    field = LesionField(lesion.mask, lesion.affine)
    cuttable = reach(scenario, lesion).holes[0].cuttable
    plan = plan_sweep(scenario, field, speed=0.04)
    cut = np.isfinite(swept_volume(field, plan.points, plan.times, plan.cutter_radius, plan.cutting))
    cut = cut[tuple(lesion.indices.T)]
    return plan, np.count_nonzero(cut & cuttable) / np.count_nonzero(cuttable), lesion


def test_a_thin_tilted_disc_split_into_strips_gets_lanes_at_every_depth():
    """A disc about two cutter radii thick, tilted to the hole axis: on the grid its
    admissible set is strips about a voxel thick at different depths, which the planar
    layers missed (0.367 of the cuttable volume; "no lane fits in it")."""
    plan, share, _ = _planned_share("tilted-disc", seed=1, voxel_mm=0.5, scale=0.6)
    assert len(plan.components) >= 2
    assert all(c["lanes"] > 0 and c["reason"] is None for c in plan.components)
    assert share >= 0.97


def test_a_slab_parallel_to_the_layers_has_its_faces_cut():
    """Faces normal to the hole axis lie between layers wherever the grid steps them."""
    plan, share, _ = _planned_share("parallel-slab", seed=2, voxel_mm=0.5, scale=0.6)
    assert plan.skipped_lanes == 0
    assert share >= 0.98


def test_strips_at_several_depths_are_all_swept_largest_cuttable_first():
    """Many small components, some a voxel or two (one-point pieces); numbered by the
    lesion volume each can cut, not by its admissible voxels."""
    plan, share, _ = _planned_share("strips", seed=2, voxel_mm=0.5, scale=0.6)
    assert len(plan.components) >= 5
    assert all(c["lanes"] > 0 for c in plan.components)
    cut = [c["cuttable_voxels"] for c in plan.components]
    adm = [c["admissible_voxels"] for c in plan.components]
    assert cut == sorted(cut, reverse=True) and adm != sorted(adm, reverse=True)
    assert share >= 0.97


def test_a_grid_whose_distances_fall_on_the_over_cut_bound_is_swept():
    """On 1 mm voxels a 3.2-3.8 mm disc has signed distances of exactly r - tolerance: the
    cuttable set's, once refused as "no point at least 1.50 mm inside the lesion"."""
    plan, share, _ = _planned_share("tilted-disc", seed=1, voxel_mm=1.0)
    assert share >= 0.97


def test_the_completion_alone_covers_what_a_component_can_cut():
    """Without the lattice, sweep_cover's lanes come within the cutter radius of every
    cuttable voxel of the component they can reach (checked on the lanes' points)."""
    from scipy.spatial import cKDTree

    from rcmsnake.planning.sweep_components import components
    from rcmsnake.planning.sweep_cover import complete
    from rcmsnake.planning.sweep_lattice import Admissible
    from rcmsnake.planning.throughhole import ThroughHoleModel

    lesion = class_lesion("parallel-slab", HOLE, seed=4, voxel_mm=0.5, scale=0.5)
    field = LesionField(lesion.mask, lesion.affine)
    setup = SCENARIO.build()
    model = ThroughHoleModel.from_scenario(SCENARIO, setup.robot, HOLE)
    r, tol, a = 2e-3, 5e-4, 3.29e-3
    g = Admissible(field, model, HOLE, r - tol + 5e-5, 0.25 * a, bound=r - tol)
    parts = components(field, g.reach, HOLE, r - tol, r)
    assert parts.count >= 1 and parts.removable[1] > 100
    layers = complete([], g, parts, 1, HOLE, radius=r, a=a)
    pts = np.vstack([p.points for layer in layers for p in layer])
    assert np.all(g.reach(pts) >= 0.0) and np.all(g.lesion_margin(pts) >= -5e-5 - 1e-9)
    target = HOLE.to_hole(field.centres(parts.owner == 1))
    covered = np.isfinite(cKDTree(pts).query(target, distance_upper_bound=r)[0])
    assert covered.mean() >= 0.98


def test_every_class_makes_a_nonempty_seeded_lesion():
    for kind in LESION_CLASSES:
        a = class_lesion(kind, HOLE, seed=3, voxel_mm=1.5)
        b = class_lesion(kind, HOLE, seed=3, voxel_mm=1.5)
        assert a.voxel_count > 10, kind
        np.testing.assert_array_equal(a.mask, b.mask)
    with pytest.raises(InputError, match="lesion class"):
        class_lesion("sphere", HOLE)


def test_a_neck_thinner_than_the_cutter_splits_the_set_and_both_parts_are_swept():
    plan, share, _ = _planned_share("dumbbell")
    assert len(plan.components) == 2
    assert all(c["lanes"] > 0 and c["reason"] is None for c in plan.components)
    assert len(plan.transits) >= 1 and {plan.transits[0]["from"], plan.transits[0]["to"]} == {1, 2}
    assert share >= 0.95


def test_a_small_shallow_part_does_not_stop_the_sweep_of_the_large_deep_one():
    """The planner used to start in the shallow part and sweep only it (9.4 %)."""
    plan, share, lesion = _planned_share("two-parts")
    assert len(plan.components) == 2
    assert plan.components[0]["admissible_voxels"] >= plan.components[1]["admissible_voxels"]
    assert all(c["lanes"] > 0 for c in plan.components)
    assert share >= 0.93
    # Transits are with the cutter off: the swept volume without them is the planned one.
    on = swept_volume(
        LesionField(lesion.mask, lesion.affine), plan.points, plan.times, plan.cutter_radius, plan.cutting
    )
    every = swept_volume(LesionField(lesion.mask, lesion.affine), plan.points, plan.times, plan.cutter_radius)
    assert np.count_nonzero(np.isfinite(every)) > np.count_nonzero(np.isfinite(on))
    assert np.any(plan.kinds == KIND_TRANSIT)


def test_a_layer_thinner_than_the_spacing_is_swept():
    """An admissible depth range of 2.5 mm under a 2.85 mm layer spacing: no lane, before."""
    plan, share, _ = _planned_share("thin-layer")
    assert plan.lanes > 0 and plan.skipped_lanes == 0
    assert share >= 0.93


def test_a_ring_around_the_axis_needs_more_than_a_turn_of_wrist_and_drops_nothing():
    plan, share, _ = _planned_share("torus", scale=0.7)
    wrist = np.degrees(plan.q[:, 5])
    assert wrist.max() - wrist.min() > 360.0  # more than a turn of the roll over the sweep
    assert np.all(np.abs(plan.q[:, 5]) <= 2 * np.pi - 0.1 + 1e-9)  # never past its range
    assert plan.skipped_lanes == 0
    assert share >= 0.97


def test_a_transit_keeps_the_reach_and_a_free_space_restricts_it():
    from rcmsnake.planning.sweep_links import TransitPlanner
    from rcmsnake.planning.throughhole import ThroughHoleModel

    setup = SCENARIO.build()
    model = ThroughHoleModel.from_scenario(SCENARIO, setup.robot, HOLE)
    p, q = np.array([0.012, 0.0, 0.062]), np.array([-0.012, 0.001, 0.064])
    free = TransitPlanner(model, 8e-4)
    path = free.plan(p, q)
    assert path is not None and path.shape[0] >= 3
    assert np.all(model.reach_margin(path) >= 0.0)
    assert np.hypot(path[:, 0], path[:, 1]).min() >= 8e-4 - 1e-12  # clear of the axis
    turned = free.plan(p, q, turn=1)  # a whole turn more about the axis: unwinds the wrist
    phi = np.unwrap(np.arctan2(turned[:, 1], turned[:, 0]))
    assert abs(phi[-1] - phi[0]) > 2 * np.pi
    blocked = TransitPlanner(model, 8e-4, free=lambda pts: pts[:, 0] > 0.0)
    assert blocked.plan(p, q) is None


def test_a_transit_goes_around_what_blocks_its_meridian_path():
    """Bone is no solid of revolution: where the straight line, the arc about the axis and
    the meridian's path, turned, all cross a blocked ball, the transit goes round it on the
    3-D grid, every sample inside the reach, clear of the axis and outside the ball."""
    from rcmsnake.planning.sweep_lattice import _SAMPLE
    from rcmsnake.planning.sweep_links import TransitPlanner
    from rcmsnake.planning.throughhole import ThroughHoleModel

    setup = SCENARIO.build()
    model = ThroughHoleModel.from_scenario(SCENARIO, setup.robot, HOLE)
    p, q = np.array([0.012, 0.0, 0.062]), np.array([0.0, 0.012, 0.062])
    centre, radius = np.array([0.012 * np.cos(np.pi / 4), 0.012 * np.sin(np.pi / 4), 0.062]), 0.004

    def outside(pts: np.ndarray) -> np.ndarray:
        return np.linalg.norm(pts - centre, axis=1) > radius

    planner = TransitPlanner(model, 8e-4, free=outside)
    line = p + np.linspace(0, 1, 50)[:, None] * (q - p)
    assert not outside(line).all()  # the straight line is blocked, and so is the arc:
    phi = np.linspace(0, np.pi / 2, 50)
    assert not outside(np.column_stack((0.012 * np.cos(phi), 0.012 * np.sin(phi), np.full(50, 0.062)))).all()
    path = planner.plan(p, q)
    assert path is not None and path.shape[0] >= 3
    assert np.array_equal(path[0], p) and np.array_equal(path[-1], q)
    assert outside(path).all()
    assert np.all(model.reach_margin(path) >= 0.0)
    assert np.hypot(path[:, 0], path[:, 1]).min() >= 8e-4 - 1e-12
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= _SAMPLE * (1 + 1e-9)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    assert length < 2.0 * np.linalg.norm(q - p)  # round the ball, shortened, not a grid walk
    # a whole turn more is still the meridian's (the roll's unwinding), or nothing
    assert planner.plan(p, q, turn=1) is None
    # without a free space the 3-D search adds nothing (the reach is a solid of revolution)
    assert TransitPlanner(model, 8e-4).plan(p, q) is not None


def test_min_hole_gain_is_validated():
    for bad in (-0.1, 1.5, float("nan"), "1%"):
        with pytest.raises(ScenarioError, match="min_hole_gain"):
            SCENARIO.with_overrides(lesion={"min_hole_gain": bad})


CUP = load_scenario(
    __import__("pathlib").Path(__file__).resolve().parents[1] / "examples" / "cup_3holes.toml"
)


@pytest.fixture(scope="module")
def cup_sweep():
    """A lesion straddling hole 0's dead zone, swept through the 3-hole cup, hole auto."""
    from rcmsnake.simulation.sweep import run_sweep

    lesion = class_lesion("deadzone-shell", CUP.hole(), seed=2, scale=0.7, voxel_mm=1.0)
    return run_sweep(CUP, lesion, hole="auto", speed=0.05)


def test_hole_auto_plans_a_sequence_and_reports_every_segment(cup_sweep):
    c = cup_sweep.coverage
    holes = [h["hole_index"] for h in c["holes_used"]]
    assert len(holes) == len(set(holes)) == len(cup_sweep.plans) >= 1
    # Each hole after the first adds at least min_hole_gain of the lesion.
    for h in c["holes_used"][1:]:
        assert h["achieved_ml"] >= 0.5 * c["min_hole_gain"] * c["lesion_volume_ml"]
    assert sum(h["achieved_ml"] for h in c["holes_used"]) == pytest.approx(
        c["achieved_fraction"] * c["lesion_volume_ml"], rel=1e-9
    )
    assert sum(h["ticks"] for h in c["holes_used"]) == c["ticks"] == cup_sweep.tip_errors.shape[0]
    assert c["achieved_over_cuttable"] >= 0.95
    assert c["overcut_ml"] <= 0.01 * c["lesion_volume_ml"] and c["infeasible_ticks"] == 0
    assert c["cuttable_fraction"] <= c["reachable_fraction"] + 1e-12
    assert sum(p["volume_ml"] for p in c["components"]) == pytest.approx(c["lesion_volume_ml"], rel=1e-6)
    # Parts are numbered by the volume they can remove (the parts with no admissible point last).
    swept = [p["cuttable_ml"] for p in c["components"] if not (p["reason"] or "").startswith("no point")]
    assert swept == sorted(swept, reverse=True)
    for h in c["holes_used"]:
        assert h["tip_error_p95_mm"] <= 0.2 and h["rcm_dist_max_mm"] <= 5.0
    for t in c["transits"]:
        assert t["length_mm"] > 0 and t["ticks"] >= 0


def test_hole_n_keeps_one_hole_and_a_gain_of_one_keeps_the_best():
    from rcmsnake.planning.reach import reach as reach_
    from rcmsnake.simulation.sweep import plan_holes

    lesion = class_lesion("small-offaxis", CUP.hole(), seed=1, voxel_mm=1.0)
    field = LesionField(lesion.mask, lesion.affine)
    report = reach_(CUP, lesion)
    one = plan_holes(CUP, lesion, field, 1, report, speed=0.05)
    assert [p.hole_index for p in one] == [1]
    best = plan_holes(
        CUP.with_overrides(lesion={"min_hole_gain": 1.0}), lesion, field, "auto", report, speed=0.05
    )
    assert len(best) == 1


def test_a_sweep_that_leaves_a_part_says_so(cup_sweep):
    """Every part left, every lane left out, is a warning in the summary (never silent)."""
    from dataclasses import replace

    from rcmsnake.simulation.sweep import sweep_summary

    c = cup_sweep.coverage
    left = {
        **c,
        "components": [
            *c["components"],
            {
                "volume_ml": 0.5,
                "cuttable_ml": 0.4,
                "achieved_ml": 0.0,
                "hole_index": None,
                "reason": "not swept",
            },
        ],
    }
    from rcmsnake.simulation.sweep_report import _warnings

    left["warnings"] = _warnings(left, list(cup_sweep.segments))
    text = sweep_summary(replace(cup_sweep, coverage=left))
    assert "WARNING: part" in text and "not swept" in text


def test_the_tabulated_reach_margin_has_the_models_sign():
    from rcmsnake.planning.sweep_lattice import MarginTable
    from rcmsnake.planning.throughhole import ThroughHoleModel

    setup = SCENARIO.build()
    model = ThroughHoleModel.from_scenario(SCENARIO, setup.robot, HOLE)
    table = MarginTable(model, 0.03, 0.035, 0.09)
    rng = np.random.default_rng(5)
    pts = np.column_stack((rng.uniform(-0.035, 0.035, 4000), rng.uniform(-0.035, 0.035, 4000),
                           rng.uniform(0.03, 0.095, 4000)))  # partly outside the table
    exact, fast = model.reach_margin(pts), table(pts)
    np.testing.assert_array_equal(exact >= 0.0, fast >= 0.0)
    assert np.abs(exact - fast).max() < 3e-4


def test_a_todo_mask_of_the_wrong_shape_is_refused():
    lesion = class_lesion("small-offaxis", HOLE, seed=1, voxel_mm=1.0)
    with pytest.raises(InputError, match="todo must have the lesion grid's shape"):
        plan_sweep(SCENARIO, lesion, todo=np.ones((2, 2, 2), dtype=bool))
