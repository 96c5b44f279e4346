"""Collision-aware sweeps (issue 17): shaft and SDM body stay in the free space F on every
executed tick, the cutter never touches bone, the volume left is split by cause, bad
settings get one line.

One sweep (a 10 mm ball on hole 0's axis, 1 mm voxels, 20 mm/s) is run once per module; its
logged configurations are checked from outside with an independent test: points on the
tube's surface around the body model's backbone, and on the shaft's, tested for membership
in F by the voxels and the primitives (no distance field).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cli_helpers import assert_clean_error, run_cli  # noqa: E402
from shared_helpers import ball_lesion, check_left_cause, tube_points  # noqa: E402

from rcmsnake.kinematics.body import BodyModel  # noqa: E402
from rcmsnake.planning.sweep_collision import WAYPOINT_MARGIN, bone_of  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402

TOL = 5e-5  # [m] the bound on a body sample outside F


def _scenario(**collision):
    return load_scenario().with_overrides(collision={"enabled": True, **collision},
                                          path={"speed_mm_s": 20.0}, lesion={"voxel_mm": 1.0})


@pytest.fixture(scope="module")
def swept():
    sc = _scenario()
    lesion = ball_lesion(sc.hole(), [((0, 0, 62), 10)], 1e-3, pad=5)
    return sc, lesion, run_sweep(sc, lesion, hole=0)




def test_executed_body_and_shaft_stay_in_free_space(swept):
    sc, _, res = swept
    c = res.coverage["collision"]
    assert res.coverage["achieved_fraction"] > 0.1
    assert c["ticks_checked"] == res.coverage["ticks"]
    assert c["ticks_beyond_0.05mm"] == 0
    assert c["body_penetration_max_mm"] <= TOL * 1e3
    bone = bone_of(res.plans[0])
    assert res.samples["q"].shape[0] == res.coverage["ticks"]  # every tick logged
    assert _outside_free_space(sc, bone.space, res.samples["q"]) == (0, 0)


def _outside_free_space(sc, space, qs):
    """Independent check from logged configurations (M, 7): points on the tube's surface
    (shrunk by the tolerance) around the body's arc and along the shaft, tested for
    membership in F (``space``: voxels and primitives, no distance field); returns the
    counts (body, shaft) outside F over up to ~1500 of the configurations."""
    from rcmsnake.planning.freespace import CollisionSettings

    settings = CollisionSettings.from_scenario(sc)
    robot = sc.build().robot
    hole = sc.hole()
    body = BodyModel(sc.sdm(), settings.sdm_radius)
    qs = qs[:: max(1, qs.shape[0] // 1500)]
    outside_body = outside_shaft = 0
    r = settings.sdm_radius - TOL
    for q in qs:
        pose = robot.snake_base_pose(q)
        back = body.backbone([q[6]], samples=37)[0]  # snake-base frame
        tang = np.gradient(back, axis=0)
        length = float(body.lengths([q[6]])[0])
        keep = np.linalg.norm(np.cumsum(np.r_[[0.0], np.linalg.norm(np.diff(back, axis=0), axis=1)])[:, None],
                              axis=1) <= length - settings.sdm_radius
        surf = tube_points(back[keep], tang[keep], r).reshape(-1, 3)
        world = surf @ pose[:3, :3].T + pose[:3, 3]
        outside_body += int(np.count_nonzero(~space.contains(hole.to_hole(world))))
        # The shaft from the cup's outer face to the snake base.
        base_h = hole.to_hole(pose[:3, 3]).reshape(3)
        d = hole.rotation.T @ pose[:3, 2]
        span = (base_h[2] - space.half_thickness) / d[2]
        axis = base_h - np.linspace(0.0, span, 40)[:, None] * d
        shaft = tube_points(axis, np.broadcast_to(d, axis.shape), settings.shaft_radius - TOL).reshape(-1, 3)
        outside_shaft += int(np.count_nonzero(~space.contains(shaft)))
    return outside_body, outside_shaft


def test_cutter_never_touches_bone_and_the_left_volume_is_split_by_cause(swept, tmp_path):
    _, _, res = swept
    cov = res.coverage
    c = cov["collision"]
    assert c["allow_bone_cut"] is False and c["body_in"] == "lesion"
    assert c["bone_cut_mm3"] == 0.0
    assert c["bone_contact_max_mm"] < 0.0  # the cutter sphere kept clear of bone on every cutting tick
    left = c["left"]
    assert set(left) == {"out_of_workspace", "blocked_by_cup", "blocked_by_bone", "not_cut"}
    total = cov["achieved_fraction"] + sum(v["fraction"] for v in left.values())
    assert total == pytest.approx(1.0, abs=1e-9)
    check_left_cause(res, tmp_path)
    # Bone is the main cause here: the tip alone reaches all of the ball.
    assert cov["cuttable_fraction"] > 0.95
    assert left["blocked_by_bone"]["fraction"] > 0.5
    assert c["collision_free_cuttable_fraction"] < cov["cuttable_fraction"]
    assert c["collision_free_cuttable_fraction"] <= c["collision_free_reachable_fraction"] + 0.02
    assert c["achieved_over_collision_free_cuttable"] > 0.9
    # The whole 2-D family's bound holds the branch's and lies within collision-aware reach
    # (the same search; its tips on the voxel centres the lesion rule admits).
    assert c["collision_free_cuttable_fraction"] <= c["family_cuttable_fraction"]
    assert c["family_cuttable_fraction"] <= c["collision_free_reachable_fraction"] + 0.02
    assert 0.0 < c["achieved_over_family_cuttable"] <= 1.0
    # What the family can cut within the controller's distance (the field less the fixture's
    # allowance) lies between the branch's and the family's.
    assert (c["collision_free_cuttable_fraction"] <= c["certified_family_cuttable_fraction"]
            <= c["family_cuttable_fraction"])
    # (The certified set lies inside the family's, but what the sweep removed of each need not
    # be ordered: on another CPU's kernels 0.9893 of the family against 0.9887 of the set.)
    assert 0.9 < c["achieved_over_certified_family_cuttable"] <= 1.0
    assert c["epsilon_mm"] == pytest.approx(1.0)


def test_planned_configurations_are_the_collision_free_ones(swept):
    """Every waypoint's configuration (its cable) keeps the shaft and body clear by the
    planner's check, and the check is not vacuous: other cables at the same tips are not."""
    _, _, res = swept
    plan = res.plans[0]
    bone = bone_of(plan)
    assert bone is not None
    pts = bone.hole.to_hole(plan.points)
    rows = np.searchsorted(bone.model.cables, plan.q[:, 6] - 1e-12)
    rows = np.clip(rows, 0, len(bone.model.cables) - 1)
    chosen = bone.clearance(pts, rows)
    assert np.all(chosen >= WAYPOINT_MARGIN - 1e-9)
    others = bone.clearance(pts, np.zeros(len(pts), dtype=np.intp))  # the straight-most cable
    assert np.nanmin(others) < 0.0
    # The shaft tilt stays inside the bore's limit.
    assert bone.model.cone <= bone.cup_limit + 1e-12


@pytest.fixture(scope="module")
def pancake_bone():
    """The bone model of the tilted pancake's plan (seed 7, 0.5 mm voxels, hole 0)."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep import plan_sweep

    sc = load_scenario().with_overrides(collision={"enabled": True})
    return bone_of(plan_sweep(sc, class_lesion("tilted-pancake", sc.hole(), seed=7, voxel_mm=0.5), hole_index=0))


def test_the_admissible_table_finds_the_best_cable_of_the_whole_table(pancake_bone):
    """The table of the admissible set searches every 16th cable and then refines about each
    point's best (8, 4, 2, 1 rows to either side): its value is one some cable attains (never
    above the search over every cable) and, where the clearance is unimodal between the tried
    cables, that search's maximum. Checked on the lesion's voxel centres near the cutter-centre
    region whose best lies within 1 mm of the admissible set, against the search over every
    cable: equal at 95 % of them (measured at F's third-of-a-voxel cells: 136 of 140; the 4
    others, 0.2-0.7 mm in bone, fall short by 0.006-0.049 mm), short by under 0.1 mm at
    every one, and the set's decision (>= ``bone_margin``) the same at every one; without the
    refinement (every 16th only) the values fall short of it on a good share of them (the
    check is not vacuous)."""
    bone = pancake_bone
    f = bone.field
    near = f.sdf >= bone.inner
    pts = bone.hole.to_hole(f.centres(near))[::3]
    refined = bone.best_clearance(pts)
    every = bone.best_clearance(pts, stride=1)
    coarse = bone.best_clearance(pts, refine=False)
    cap = 1e-3  # the search stops at a cable this clear (both are exact below it)
    # The band that decides the admissible set (its threshold is BONE_MARGIN_VOXELS); deeper in
    # bone, near the table's floor of -2 mm, the searches prune differently.
    live = np.isfinite(every) & (every > -1e-3) & (every < cap)
    assert live.sum() > 50
    assert np.all(refined[live] <= every[live] + 1e-12)
    assert np.mean(refined[live] >= every[live] - 1e-6) >= 0.95
    assert np.all(refined[live] >= every[live] - 1e-4)
    np.testing.assert_array_equal(refined[live] >= bone.bone_margin, every[live] >= bone.bone_margin)
    coarse_short = np.mean(coarse[live] < every[live] - 1e-5)
    assert coarse_short > 0.2


def test_the_admissible_set_has_the_exact_boundary(pancake_bone):
    """Where the table's interpolant (less ``bone_margin``) lies near 0, the set's clearance
    term is the best clearance searched at the point less ``WAYPOINT_MARGIN``
    (``EXACT_BAND_VOXELS``), so the set's boundary is the exact one: at points drawn about
    the cutter-centre region (between the voxel centres), every point whose searched best
    clearance lies within 0.05 voxel of ``WAYPOINT_MARGIN`` is on its exact side, in the
    band the term is the searched one, and beyond it the interpolant's. The interpolant
    alone puts some of them on the wrong side (the check is not vacuous: measured 24 of 346
    admissible points of 20 000 draws kept out)."""
    from rcmsnake.planning.sweep_collision import _FLOOR, EXACT_BAND_VOXELS

    bone = pancake_bone
    f = bone.field
    voxel = float(f.spacing.max())
    rng = np.random.default_rng(11)
    centres = bone.hole.to_hole(f.centres(f.sdf >= bone.inner))
    p = centres[rng.integers(0, len(centres), 20000)] + rng.uniform(-0.5, 0.5, (20000, 3)) * voxel
    interp = bone.tabulated(p) - bone.bone_margin
    keep = np.abs(interp) < 0.6 * voxel  # the candidates: the exact search only on these
    p, interp = p[keep], interp[keep]
    exact = np.maximum(bone.best_clearance(p), _FLOOR) - WAYPOINT_MARGIN
    got = bone.clear_term(p)
    near = np.abs(exact) < 0.05 * voxel
    assert near.sum() > 30
    np.testing.assert_array_equal(got[near] >= 0.0, exact[near] >= 0.0)
    band = np.abs(interp) < EXACT_BAND_VOXELS * voxel
    np.testing.assert_allclose(got[band], exact[band], rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(got[~band], interp[~band])
    np.testing.assert_array_equal(bone.free(p), got >= 0.0)
    assert np.any((interp[near] >= 0.0) != (exact[near] >= 0.0))


def test_the_configuration_loop_is_the_numpy_path(pancake_bone, monkeypatch):
    """``SweepBone.clearance`` runs its configurations through the free-space distance's loop
    (``FreeSpaceDistance.configurations``, compiled with the fixture) where that is built;
    its numpy path is the reference. On configurations about the cutter-centre region at
    random cables and floors (some beyond the cable's reach: NaN), both give the exact least
    clearance wherever it reaches the floor, and below it a value between the exact one and
    the floor (the loop stops at the first sample below it, numpy after its first stage):
    the contract the search relies on. The search's result (``best_clearance``, which clamps
    what lies 2 mm deep in bone) is the same on both paths. The loop is called as it is
    (compiled or, without a C compiler, as Python)."""
    bone = pancake_bone
    assert bone._fast == bone.distance.compiled
    f = bone.field
    rng = np.random.default_rng(5)
    centres = bone.hole.to_hole(f.centres(f.sdf >= bone.inner - 1e-3))
    n = 3000
    p = centres[rng.integers(0, len(centres), n)] + rng.normal(0.0, 1e-3, (n, 3))
    p[:50] *= 0.2  # closer to the hole than some cables reach
    k = rng.integers(0, len(bone.model.cables), n)
    floor = np.where(rng.random(n) < 0.3, -np.inf, rng.uniform(-2e-3, 2e-3, n))
    monkeypatch.setattr(bone, "_fast", True)
    loop = bone.clearance(p, k, floor)
    exact = bone.clearance(p, k)
    monkeypatch.setattr(bone, "_fast", False)
    ref = bone.clearance(p, k, floor)
    np.testing.assert_allclose(bone.clearance(p, k), exact, rtol=0.0, atol=1e-12)  # NaN alike
    live = ~np.isnan(exact)
    assert (~live).sum() > 0
    np.testing.assert_array_equal(np.isnan(loop), ~live)
    np.testing.assert_array_equal(np.isnan(ref), ~live)
    above = live & (exact >= floor)
    below = live & ~above
    assert above.sum() > 300 and below.sum() > 300  # both sides exercised
    np.testing.assert_allclose(loop[above], exact[above], rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(ref[above], exact[above], rtol=0.0, atol=1e-12)
    for got in (loop, ref):
        assert np.all(got[below] < floor[below])
        assert np.all(got[below] >= exact[below] - 1e-12)
    q = p[live][:200]
    monkeypatch.setattr(bone, "_fast", True)
    a = bone.best_clearance(q)
    monkeypatch.setattr(bone, "_fast", False)
    np.testing.assert_allclose(a, bone.best_clearance(q), rtol=0.0, atol=1e-12)


def test_bad_collision_keys_get_one_line(tmp_path, capsys):
    mesh = Path(__file__).resolve().parents[1] / "examples" / "lesion_lobed.stl"
    bad = tmp_path / "bad.toml"
    bad.write_text("[collision]\nallow_bone_cut = 1\n")
    out = tmp_path / "out"
    rc, _, err = run_cli(["sweep", str(mesh), str(bad), "--collision", "--out", str(out), "--quiet"], capsys)
    assert_clean_error(rc, err, "allow_bone_cut")
    assert not out.exists()
    cleared = tmp_path / "cleared.toml"
    cleared.write_text('[collision]\nbody_in = "through"\n')
    rc, _, err = run_cli(["sweep", str(mesh), str(cleared), "--collision", "--out", str(out), "--quiet",
                          "--no-plots", "--no-viewer"], capsys)
    assert_clean_error(rc, err, "body_in")
    assert not out.exists()


def test_allow_bone_cut_lifts_only_the_cutter_term(swept):
    """Without allow_bone_cut the admissible bone term keeps the cutter sphere r + 0.05 mm
    from bone; with it, only the configuration's clearance bounds it."""
    from rcmsnake.planning.sweep import PLAN_MARGIN

    _, lesion, res = swept
    bone = bone_of(res.plans[0])
    rng = np.random.default_rng(3)
    pts = bone.hole.to_hole(lesion.points())
    pts = pts[rng.choice(len(pts), 2000, replace=False)]
    strict = bone.margin(pts)
    try:
        bone.allow_bone_cut = True
        lax = bone.margin(pts)
    finally:
        bone.allow_bone_cut = False
    assert np.all(strict <= lax + 1e-15)
    assert np.all(strict <= bone.space.clearance(pts) - bone.cutter_radius - PLAN_MARGIN + 1e-15)
    near_wall = bone.space.clearance(pts) < bone.cutter_radius
    assert near_wall.any() and np.all(strict[near_wall] < 0.0)


def test_a_deep_convex_lesion_the_channel_opens_into_is_planned_from_its_entry():
    """A 7 mm ball 78 mm deep on hole 0's axis (0.5 mm voxels): the channel opens into its
    shallow pole, where the admissible set is a column about the axis narrower than the
    links' axis clearance. The entry-outward order's first piece (an out-and-back inside
    the clearance) is one the path cannot go on from; the plan starts on the first piece
    it can go on from, and links about the axis join the pieces inside the clearance.
    Measured: 22 lanes, over 0.95 of the collision-free cuttable volume planned (F's field
    exact at the cells' corners; with the former field between cell centres, 38 lanes and
    0.833; before the plan started where it could go on, 2 lanes and 0.177). Every
    waypoint's configuration is clear of bone."""
    from rcmsnake.planning.sweep import estimate_sweep

    sc = load_scenario().with_overrides(collision={"enabled": True}, path={"speed_mm_s": 20.0},
                                        lesion={"voxel_mm": 0.5})
    lesion = ball_lesion(sc.hole(), [((0, 0, 78), 7)], 0.5e-3, pad=5)
    est = estimate_sweep(sc, lesion, hole_index=0)
    g = est._stage["g"]
    first = est._stage["layered"][0][1][0][0]  # the entry-outward order's first piece
    assert first.axial or np.any(g.clear(first.points[[0, -1]]) < 0.0)  # inside the axis clearance
    plan = est.plan()
    bone = bone_of(plan)
    assert plan.lanes >= 15
    pts = _assert_planned_and_clear(plan, bone, lesion, min_cuttable=1000, min_fraction=0.85)
    assert np.min(np.hypot(pts[:, 0], pts[:, 1])) >= 1e-4 - 1e-9  # never through the axis


def test_a_thin_layer_the_channel_runs_into_is_planned_about_the_axis():
    """The thin-layer class (3.0 mL, 0.5 mm voxels): the channel ends in the layer, the body
    must stay nearly straight, and the admissible set is a few islands about the axis,
    inside the links' axis clearance, that the table of the set splits. Links and transits
    about the axis join them, each waypoint's configuration checked exactly. Measured: 10
    lanes, 0.999 of the collision-free cuttable volume (829 voxels) planned; with the
    former 0.3 mm end cover 15 lanes over a smaller set (747 voxels), all of it (before the
    links: 2 ticks executed, achieved / collision-free cuttable 0.500)."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep import estimate_sweep

    sc = load_scenario().with_overrides(collision={"enabled": True}, lesion={"voxel_mm": 0.5})
    lesion = class_lesion("thin-layer", sc.hole(), seed=7, scale=1.67, voxel_mm=0.5)
    plan = estimate_sweep(sc, lesion, hole_index=0).plan()
    bone = bone_of(plan)
    assert plan.lanes >= 8
    _assert_planned_and_clear(plan, bone, lesion, min_cuttable=600, min_fraction=0.95)


def test_a_transit_goes_round_the_bone_its_meridian_path_would_cross():
    """A partly-far lesion (seed 23, 1.7 mL across the far end of the reach, 0.5 mm voxels),
    found by the cohort at an unseen seed: past the part next to the channel's end, its
    lanes are reached only by transits that bend round bone. Planned as the reach's
    meridian path turned about the axis (bone is no solid of revolution), 14 lanes were
    left out "blocked by bone: no transit reaches it" and the sweep removed 0.369 of the
    collision-free cuttable volume; with the 3-D search round the bone the plan leaves one
    piece of 3 points (21 lanes, 4 transits) and the sweep removes 0.999 of it."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep import estimate_sweep

    sc = load_scenario().with_overrides(collision={"enabled": True}, lesion={"voxel_mm": 0.5})
    lesion = class_lesion("partly-far", sc.hole(), seed=23, voxel_mm=0.5)
    plan = estimate_sweep(sc, lesion, hole_index=0).plan()
    bone = bone_of(plan)
    left = [sk for sk in plan.skipped if "transit" in sk["reason"]]
    assert len(left) <= 2, [sk["points"].shape[0] for sk in left]  # 14 before; measured: one, of 3 points
    assert len(plan.transits) >= 3
    _assert_planned_and_clear(plan, bone, lesion, min_cuttable=1000, min_fraction=0.95)


def _assert_planned_and_clear(plan, bone, lesion, *, min_cuttable, min_fraction):
    """The plan's swept volume covers ``min_fraction`` of the voxels within the cutter radius
    of an admissible centre (more than ``min_cuttable`` of them), and every waypoint's
    configuration keeps the body clear; returns the waypoints in the hole frame."""
    from scipy.spatial import cKDTree

    from rcmsnake.planning.sweep import swept_volume
    from rcmsnake.planning.sweep_field import LesionField

    field = LesionField.of(lesion)
    swept = swept_volume(field, plan.points, plan.times, plan.cutter_radius, plan.cutting)
    cut = np.isfinite(swept)[field.mask]
    near = cKDTree(bone.admissible_points()).query(field.centres(field.mask),
                                                    distance_upper_bound=plan.cutter_radius)[0]
    cuttable = np.isfinite(near)
    assert cuttable.sum() > min_cuttable
    assert np.count_nonzero(cut & cuttable) / np.count_nonzero(cuttable) >= min_fraction
    pts = bone.hole.to_hole(plan.points)
    rows = np.clip(np.searchsorted(bone.model.cables, plan.q[:, 6] - 1e-12), 0, len(bone.model.cables) - 1)
    assert np.all(bone.clearance(pts, rows) >= WAYPOINT_MARGIN - 1e-9)
    return pts


def test_a_pocket_open_to_the_hole_is_swept_with_plan_and_check_agreeing():
    """The open-pocket class (seed 4, scale 1.3: 4.3 mL, 0.5 mm voxels): the channel runs
    through the pocket's mouth to its floor, and where it opens into the lesion the body
    must stay nearly straight, so links and transits cross a narrow column about the axis.
    They were admitted on the reach and the cutter alone and the path builder's exact check
    of each waypoint then refused them (here 2 lanes 'blocked by bone: a waypoint has no
    cable ...'; an independent cohort's lesion of this kind, not rerun, lost 19 lanes so,
    0.236 of its collision-free cuttable volume achieved). Now they are planned with the builder's own
    check, and where the clearest checked cable (every 4th) misses its margin by a little the
    cables beside it are tried. At the set's fringe the bone term is the best clearance
    searched over every cable (EXACT_BAND_VOXELS), the builder checks every 4th, so it may
    refuse a few waypoints there: their pieces are cut there, and only those waypoints are
    left out (listed). Measured: 47 lanes, 28 waypoints refused, 13 pieces (1.1 mm^3) left
    out, achieved / collision-free cuttable 0.999, achieved / family cuttable 0.994 (with
    the interpolated fringe: 34 lanes, none refused, 2.5 mm^3 left, 0.948; 0.83 with the
    0.1 mm margin and whole pieces refused), the body 0.000 mm in bone."""
    from rcmsnake.planning.lesion_classes import class_lesion

    sc = load_scenario().with_overrides(collision={"enabled": True}, path={"speed_mm_s": 20.0})
    lesion = class_lesion("open-pocket", sc.hole(), seed=4, scale=1.3, voxel_mm=0.5)
    res = run_sweep(sc, lesion, hole=0)
    plan = res.plans[0]
    refused = [s for s in plan.skipped if "a waypoint has no cable" in s["reason"]]
    # waypoints, not lanes: the set's fringe is searched over every cable, the builder checks
    # every 4th (sweep_collision.EXACT_BAND_VOXELS), so it refuses a few there
    assert sum(len(s["points"]) for s in refused) <= 40
    assert plan.lanes >= 30  # the cables beside the checked ones
    left = res.coverage["skipped_lanes"]
    # blocked by bone, or (a piece or two at the set's fringe) at the wrist's joint limit
    assert all(s["reason"].startswith("blocked by bone: ") or "outside its limits" in s["reason"] for s in left)
    assert sum("outside its limits" in s["reason"] for s in left) <= 2
    assert sum(s["volume_ml"] for s in left) <= 2e-3 * lesion.volume * 1e6  # listed, and small
    c = res.coverage["collision"]
    assert c["collision_free_cuttable_fraction"] > 0.03
    assert c["achieved_over_collision_free_cuttable"] >= 0.95
    assert c["achieved_over_family_cuttable"] >= 0.95
    assert c["ticks_checked"] == res.coverage["ticks"] and c["ticks_beyond_0.05mm"] == 0
    assert c["body_penetration_max_mm"] <= TOL * 1e3
    assert c["bone_cut_mm3"] == 0.0
    assert _outside_free_space(sc, bone_of(plan).space, res.samples["q"]) == (0, 0)


def test_a_link_about_the_axis_admits_only_points_the_path_builder_executes():
    """The reach term of links and transits about the axis (``SweepBone.link_reach``) holds
    the path builder's own check of each point's configuration: at points about the axis
    where the open pocket's channel opens into the lesion, every point it admits has a
    clear checked cable, and it refuses points that the reach and the cutter's distance to
    bone alone would admit (the builder refused those after: the regression)."""
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.planning.sweep import PLAN_MARGIN, estimate_sweep

    sc = load_scenario().with_overrides(collision={"enabled": True})
    lesion = class_lesion("open-pocket", sc.hole(), seed=4, scale=1.3, voxel_mm=0.5)
    stage = estimate_sweep(sc, lesion, hole_index=0)._stage
    bone, reach = stage["bone"], stage["reach"]
    link = bone.link_reach(reach)
    end = bone.space.channel_depth
    rho, phi, dz = np.meshgrid([4e-4, 7e-4, 1.0e-3, 1.3e-3, 1.6e-3], np.linspace(0, 2 * np.pi, 8, endpoint=False),
                               [-1.5e-3, -1e-3, -5e-4, 0.0, 5e-4], indexing="ij")
    pts = np.column_stack((rho.ravel() * np.cos(phi.ravel()), rho.ravel() * np.sin(phi.ravel()),
                           end + dz.ravel()))
    admitted = np.array([link(p[None])[0] >= 0.0 for p in pts])  # one point at a time
    clear = bone.configuration_clear(pts)
    assert np.all(clear[admitted])
    before = (reach(pts) >= 0.0) & (bone.bone_space.clearance(pts) - bone.cutter_radius - PLAN_MARGIN >= 0.0)
    assert np.count_nonzero(before & ~clear) > 0  # not vacuous: the old terms admitted these
    assert np.count_nonzero(admitted) > 0
