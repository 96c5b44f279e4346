"""The growing-cavity sweep (``[collision] body_in = "cleared"``, issue 17): the body only
where the cutter has been.

One small sweep is run once per module, with a tube thinner than the cutter (2 mm tube,
2 mm cutter radius, a wide channel 3 mm into a 9 mm ball), so that the cavity grows over
several waves. Its logged configurations are checked from outside, independently of the
distance field: points on the tube's surface, its end disk and the shaft's surface, each
in F0 (bore, channel, cup inside: primitives and voxels) or within the cutter radius of the
true tip of an earlier cutting tick.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cli_helpers import assert_clean_error, run_cli  # noqa: E402
from shared_helpers import ball_lesion, check_left_cause, tube_points  # noqa: E402

from rcmsnake.kinematics.body import BodyModel  # noqa: E402
from rcmsnake.planning.cleared_reach import cleared_reach  # noqa: E402
from rcmsnake.planning.freespace import Cavity, CollisionSettings, FreeSpace  # noqa: E402
from rcmsnake.planning.reach import reach  # noqa: E402
from rcmsnake.planning.sweep_collision import bone_of  # noqa: E402
from rcmsnake.planning.tip_workspace import ReachLimits  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.freespace_run import free_space_fixture_of  # noqa: E402
from rcmsnake.simulation.sweep import _segment_run, run_sweep  # noqa: E402

TOL = 5e-5  # [m] the bound on a body sample outside F
THIN = {"enabled": True, "body_in": "cleared", "sdm_diameter_mm": 2.0, "channel_clearance_mm": 3.0,
        "channel_depth_mm": 66.0}


def _thin(**extra):
    return load_scenario().with_overrides(collision={**THIN, **extra}, path={"speed_mm_s": 40.0},
                                          lesion={"voxel_mm": 1.0})


def _ball(sc, radius=4.5, depth=67.5):
    return ball_lesion(sc.hole(), [((0, 0, depth), radius)], 1e-3, pad=5)


@pytest.fixture(scope="module")
def grown():
    sc = _thin()
    lesion = _ball(sc)
    return sc, lesion, run_sweep(sc, lesion, hole=0)




def _tool_surface(sc, robot, body, settings, face, q):
    """World points on the tube's surface and end disk (shrunk by TOL) and the shaft's
    surface from the cup's outer face to the snake base."""
    pose = robot.snake_base_pose(q)
    back = body.backbone([q[6]], samples=37)[0]
    tang = np.gradient(back, axis=0)
    length = float(body.lengths([q[6]])[0])
    along = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(back, axis=0), axis=1))))
    keep = along <= length - settings.sdm_radius
    pts = [tube_points(back[keep], tang[keep], settings.sdm_radius - TOL, around=12).reshape(-1, 3)]
    tip_t = tang[-1][None]
    for rad in (0.5, 1.0):  # the flat end: rings on the disk about the tip
        pts.append(tube_points(back[-1:], tip_t, rad * (settings.sdm_radius - TOL), around=12).reshape(-1, 3))
    world = np.vstack(pts) @ pose[:3, :3].T + pose[:3, 3]
    hole = sc.hole()
    base_h = hole.to_hole(pose[:3, 3]).reshape(3)
    d = hole.rotation.T @ pose[:3, 2]
    span = (base_h[2] - face) / d[2]
    axis = base_h - np.linspace(0.0, span, 30)[:, None] * d
    shaft = tube_points(axis, np.broadcast_to(d, axis.shape), settings.shaft_radius - TOL,
                        around=12).reshape(-1, 3)
    return np.vstack((hole.to_hole(world), shaft))


def test_every_tick_keeps_the_body_in_what_the_cutter_removed_before(grown):
    """The issue's test: a growing-cavity sweep whose body samples stay in the cleared
    cavity, checked from the logged configurations against the true tip's earlier cuts."""
    from scipy.spatial import cKDTree

    sc, lesion, res = grown
    c = res.coverage["collision"]
    assert c["body_in"] == "cleared"
    assert c["waves"]["count"] >= 2  # the cavity grew: later waves reached what the first could not
    assert c["ticks_checked"] == res.coverage["ticks"] and c["ticks_beyond_0.05mm"] == 0
    assert c["bone_cut_mm3"] == 0.0
    qs, cut = res.samples["q"], res.samples["cut"]
    assert qs.shape[0] == res.coverage["ticks"]  # every tick logged
    settings = CollisionSettings.from_scenario(sc)
    robot = sc.build().robot
    body = BodyModel(sc.sdm(), settings.sdm_radius)
    f0 = FreeSpace(settings, 0, sc.hole(), lesion, cavity=Cavity(np.zeros((0, 3)), 2e-3))
    tips = sc.hole().to_hole(np.array([robot.state(q).tip for q in qs]))
    r = float(sc.settings.lesion.cutter_radius)
    # Ticks of every wave, evenly thinned: the first of every segment and ~400 in all.
    starts = np.cumsum([0, *[s.ticks for s in res.segments]])[:-1]
    ticks = np.unique(np.concatenate((starts, np.linspace(0, len(qs) - 1, 400).astype(int))))
    outside, deep_ticks = 0, 0
    for t in ticks:
        pts = _tool_surface(sc, robot, body, settings, f0.half_thickness, qs[t])
        free = f0.contains(pts)
        earlier = tips[:t][cut[:t]]
        if earlier.shape[0] and not free.all():
            d, _ = cKDTree(earlier).query(pts[~free], distance_upper_bound=r)
            free[~free] = np.isfinite(d)
        outside += int(np.count_nonzero(~free))
        deep_ticks += bool(np.any(pts[:, 2] > f0.channel_depth + 1e-3))
    assert outside == 0
    assert deep_ticks > 0  # not vacuous: the body went beyond the drilled channel


def test_the_cavity_grows_wave_by_wave_and_the_rest_is_reported_by_cause(grown, tmp_path):
    sc, lesion, res = grown
    cov, c = res.coverage, res.coverage["collision"]
    bones = [bone_of(p) for p in res.plans]
    assert all(b is not None and b.cavity is not None for b in bones)
    sizes = [b.cavity.tips.shape[0] for b in bones]
    assert sizes[0] == 0 and all(a < b for a, b in zip(sizes, sizes[1:]))  # each wave's F holds more
    assert c["waves"]["stopped"]
    left = c["left"]
    assert set(left) == {"out_of_workspace", "blocked_by_cup", "blocked_by_bone", "blocked_by_uncut_lesion",
                         "not_cut"}
    total = cov["achieved_fraction"] + sum(v["fraction"] for v in left.values())
    assert total == pytest.approx(1.0, abs=1e-9)
    check_left_cause(res, tmp_path)  # five causes, the uncut lesion's fourth
    assert cov["achieved_fraction"] > 0.3
    assert c["achieved_over_collision_free_cuttable"] > 0.9
    # Each wave's F lies inside the cavity its cuts leave: a grown cell is inside a cutter ball.
    b = bones[-1]
    before = FreeSpace(b.settings, 0, b.hole, b.space.lesion, cell=float(b.space.cell.max()),
                       cavity=Cavity(np.zeros((0, 3)), 2e-3))
    grown_cells = b.space.free & ~before.free
    centres = np.argwhere(grown_cells) @ b.space.affine_hole[:3, :3].T + b.space.affine_hole[:3, 3]
    half = 0.5 * float(np.linalg.norm(b.space.cell))
    assert np.all(b.cavity.contains(b.hole.to_world(centres), shrink=half - 1e-12))


def test_the_sweep_controller_holds_the_plans_free_space(grown):
    """With collisions on, every segment's controller runs the free-space fixture on its
    plan's F (the guarantee is the controller's), on the bone model's distance."""
    sc, _, res = grown
    plan = res.plans[-1]
    bone = bone_of(plan)
    _, run = _segment_run(sc, plan)
    fixture = free_space_fixture_of(run.controller)
    assert fixture is not None and fixture.field is bone.distance
    assert fixture.margin(run.controller.robot.state(plan.q[0])) >= 0.0  # the wave starts in its F


def test_a_tube_wider_than_the_cutter_cuts_only_from_the_channel(tmp_path, capsys):
    """The published tube (6 mm) with a 4 mm burr cannot follow its cutter; with the SDM's
    minimum insertion the channel's end holds no cutter centre either: one line, exit 2,
    nothing written."""
    sc = load_scenario().with_overrides(collision={"enabled": True, "body_in": "cleared"},
                                        lesion={"voxel_mm": 1.0})
    lesion = _ball(sc, 6.0, 62.0)
    path = tmp_path / "ball.npz"
    np.savez(path, mask=lesion.mask, affine=np.diag([1e3, 1e3, 1e3, 1.0]) @ lesion.affine)
    toml = tmp_path / "cleared.toml"
    toml.write_text('[collision]\nenabled = true\nbody_in = "cleared"\n[lesion]\nframe = "world"\n')
    out = tmp_path / "out"
    rc, _, err = run_cli(["sweep", str(path), str(toml), "--out", str(out), "--quiet", "--no-plots",
                          "--no-viewer"], capsys)
    assert_clean_error(rc, err, "what the cutter has removed")
    assert not out.exists()


def test_a_free_space_mask_on_another_grid_is_refused_before_any_work(tmp_path, capsys):
    sc = load_scenario()
    lesion = _ball(sc, 4.0, 62.0)
    les = tmp_path / "ball.npz"
    np.savez(les, mask=lesion.mask, affine=np.diag([1e3, 1e3, 1e3, 1.0]) @ lesion.affine)
    shifted = np.diag([1e3, 1e3, 1e3, 1.0]) @ lesion.affine
    shifted[:3, 3] += 0.37  # [mm] off the lesion's lattice
    mask = tmp_path / "voids.npz"
    np.savez(mask, mask=lesion.mask, affine=shifted)
    toml = tmp_path / "s.toml"
    toml.write_text('[lesion]\nframe = "world"\nvoxel_mm = 1.0\n')
    out = tmp_path / "out"
    rc, _, err = run_cli(["sweep", str(les), str(toml), "--free-space", str(mask), "--out", str(out),
                          "--quiet", "--no-plots", "--no-viewer"], capsys)
    assert_clean_error(rc, err, "another grid")
    assert not out.exists()


def test_clearance_sees_the_cup_wall_under_a_channel_wider_than_the_bore():
    """planning/freespace.clearance(): with a 7.5 mm bore under an 8 mm channel the wall
    ring lies under the channel's rim; its exact distance bounds the channel's term."""
    sc = load_scenario().with_overrides(collision={"enabled": True}, hole={"bore_diameter_mm": 7.5},
                                        lesion={"voxel_mm": 1.0})
    settings = CollisionSettings.from_scenario(sc)
    lesion = _ball(sc, 6.0, 62.0)
    space = FreeSpace(settings, 0, sc.hole(), lesion)
    t, rb, rc = space.half_thickness, space.bore_radius, space.channel_radius
    assert rb < rc
    above = np.array([[0.5 * (rb + rc), 0.0, t + 1e-4]])  # just above the wall, under the channel's rim
    inside = np.array([[0.5 * (rb + rc), 0.0, 0.0]])  # in the wall
    assert space.clearance(above)[0] <= 1e-4 + 1e-12
    assert space.clearance(inside)[0] < 0.0
    axis = np.array([[0.0, 0.0, t + 1e-3]])  # on the axis: the ring's corner is nearest
    assert space.clearance(axis)[0] == pytest.approx(math.hypot(rb, 1e-3), abs=1e-9)


def test_cleared_reach_grows_by_rounds_to_a_fixpoint_inside_the_static_reach():
    """Cleared reach (planning/cleared_reach.py): with the thin tube the rounds grow (round
    2 frees tips that round 1, the body in the channel only, could not reach) and the set
    stays inside the static (body through the lesion) collision-aware reach; with the
    published tube it converges at once (its last round adds nothing: the fixpoint)."""
    sc = _thin()
    lesion = _ball(sc, 3.5, 66.5)
    settings = CollisionSettings.from_scenario(sc)
    limits = ReachLimits.from_scenario(sc)
    part = cleared_reach(settings, sc.sdm(), limits, lesion, sc.hole(), 0, 2e-3, cables=101, max_rounds=2)
    assert part.rounds[0] > 0 and part.rounds[1] > 0 and not part.converged
    static = reach(sc, lesion).collision.hole(0).reachable
    assert part.reachable.any() and np.all(~part.reachable | static)
    wide = load_scenario().with_overrides(collision={"enabled": True, "body_in": "cleared",
                                                     "channel_depth_mm": 66.0}, lesion={"voxel_mm": 1.0})
    ball = _ball(wide, 4.0, 65.0)
    full = cleared_reach(CollisionSettings.from_scenario(wide), wide.sdm(), ReachLimits.from_scenario(wide),
                         ball, wide.hole(), 0, 2e-3, cables=101)
    assert full.converged and full.rounds[-1] == 0 and len(full.rounds) >= 2
    static_wide = reach(wide, ball).collision.hole(0)
    assert np.all(~full.reachable | static_wide.reachable)
    # The rigid tool (the SDM held straight) under the same rules: a fixpoint too, and inside
    # its static reach.
    rigid = cleared_reach(CollisionSettings.from_scenario(wide), wide.sdm(), ReachLimits.from_scenario(wide),
                          ball, wide.hole(), 0, 2e-3, cables=101, rigid=True)
    assert rigid.converged and rigid.rounds[-1] == 0
    assert np.all(~rigid.reachable | static_wide.rigid_reachable)


def test_component_reasons_are_measured_against_the_collision_free_cuttable(grown):
    """A component's reason is given when it removed less than 90 % of its collision-free
    cuttable volume (or the planner gave one): not against the tip-only cuttable, which
    bone makes unreachable."""
    _, _, res = grown
    comps = [c for c in res.coverage["components"] if "collision_free_cuttable_ml" in c]
    assert comps
    for c in comps:
        if c["reason"] is None:
            assert c["achieved_ml"] >= 0.9 * c["collision_free_cuttable_ml"] - 1e-12
        else:  # the planner's reasons ("hole N: ..."), or "not swept" only below 90 % of the free
            assert c["reason"].startswith("hole ") or (
                c["achieved_ml"] < 0.9 * c["collision_free_cuttable_ml"])
        assert c["collision_free_cuttable_ml"] <= c["cuttable_ml"] + 1e-12
