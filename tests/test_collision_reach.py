"""Collision-aware reach (planning/freespace.py, planning/collision_reach.py) against
independent checks: a dense sampler, lesions behind bone walls, tilts the bore forbids."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from dense_collision import DenseCollisionCheck, dense_check_tips
from shared_helpers import ball_lesion

from rcmsnake.cli import main
from rcmsnake.errors import InputError, ScenarioError
from rcmsnake.kinematics.body import BodyModel
from rcmsnake.outputs.feedback import without_feedback
from rcmsnake.planning import collision_kernel
from rcmsnake.planning.collision_reach import CollisionSearch, collision_reach
from rcmsnake.planning.collision_search import ShaftDirections
from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
from rcmsnake.planning.lesion import Lesion, write_lesion_npz
from rcmsnake.planning.reach import ReachLimits, reach
from rcmsnake.scenario.schema import load_scenario

HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0"))  # > 0: more tips in the dense check
KERNEL = collision_kernel.kernel
needs_compiled = pytest.mark.skipif(KERNEL is None, reason="the compiled search is not built (no C compiler) "
                                    "or is switched off (RCMSNAKE_FAST=0)")


@pytest.fixture(scope="module")
def scenario():
    return load_scenario().with_overrides(collision={"enabled": True})


def _box_mask(hole, lo_mm, hi_mm, h, like):
    """A free-space box (hole frame, mm) on the lattice of ``like`` (same axes and voxel)."""
    lo = np.floor(np.array(lo_mm) * 1e-3 / h)
    hi = np.ceil(np.array(hi_mm) * 1e-3 / h)
    shape = (hi - lo + 1).astype(int)
    affine = np.array(like.affine)
    origin_index = np.rint(like.world_to_index(hole.to_world(lo * h)))[0]
    affine[:3, 3] = like.index_to_world(origin_index[None])[0]
    return Lesion(np.ones(shape, dtype=bool), affine, "box")


# ------------------------------------------------------------------ settings and geometry

def test_epsilon_and_the_bore_tilt_follow_from_the_geometry(scenario):
    s = CollisionSettings.from_scenario(scenario)
    assert s.epsilon(0) == pytest.approx(1e-3)  # 8 mm bore, 6 mm tube
    psi = s.cup_tilt_limit(0)
    wall = 0.5 * s.cup_thickness * math.tan(psi) + s.shaft_radius / math.cos(psi)
    assert wall == pytest.approx(4e-3, abs=1e-12)
    assert math.degrees(psi) == pytest.approx(21.3, abs=0.05)
    thick = CollisionSettings.from_scenario(scenario.with_overrides(collision={"cup_thickness_mm": 12.0}))
    assert thick.cup_tilt_limit(0) < psi
    thin = CollisionSettings.from_scenario(scenario.with_overrides(collision={"cup_thickness_mm": 0.0}))
    assert thin.cup_tilt_limit(0) == pytest.approx(math.acos(3 / 4))
    assert s.channel_radius == pytest.approx(4e-3)


@pytest.mark.parametrize("keys, hole, match", [
    ({"sdm_diameter_mm": 9.0}, {}, "SDM .* wider than the hole"),
    ({"shaft_diameter_mm": 8.0}, {}, "shaft .* wider than the hole"),
    ({}, {"bore_diameter_mm": 6.0}, "wider than the hole"),
    ({"sdm_diameter_mm": 7.5, "shaft_diameter_mm": 5.0}, {}, "wider than the drilled channel"),
])
def test_a_body_wider_than_the_hole_is_a_scenario_error(scenario, keys, hole, match):
    with pytest.raises(ScenarioError, match=match):
        scenario.with_overrides(collision=keys, hole=hole)
    off = load_scenario().with_overrides(collision=keys, hole=hole)  # off: today's behaviour
    assert off.data["collision"]["enabled"] is False


def test_free_space_field_and_the_channel(scenario):
    hole = scenario.hole()
    h = 1e-3
    lesion = ball_lesion(hole, [((0, 0, 60), 12)], h)
    s = CollisionSettings.from_scenario(scenario)
    fs = FreeSpace(s, 0, hole, lesion)
    pts = hole.to_hole(lesion.points())
    first = pts[np.hypot(pts[:, 0], pts[:, 1]) <= 4e-3, 2].min()
    assert fs.channel_depth == pytest.approx(first + 4e-3)  # one channel radius into the lesion
    # In the channel the clearance is the analytic one.
    z = np.linspace(0.005, 0.040, 30)
    rho = np.linspace(0.0, 0.0035, 30)
    p = np.column_stack([rho, np.zeros_like(rho), z])
    assert np.allclose(fs.clearance(p), 4e-3 - rho, atol=1e-9)
    # The field's sign agrees with membership away from the boundary.
    rng = np.random.default_rng(3)
    q = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.08], (4000, 3))
    c = fs.clearance(q)
    far = np.abs(c) > 1.0 * h
    assert np.array_equal(c[far] > 0, fs.contains(q[far]))
    # A ball's clearance is its distance to the sphere's wall (to a cell).
    inner = np.array([[0.0, 0.003, 0.060], [0.002, 0.0, 0.066]])
    wall = 0.012 - np.linalg.norm(inner - [0, 0, 0.06], axis=1)
    assert np.allclose(fs.clearance(inner), wall, atol=0.8 * h)


def test_the_channel_and_f_do_not_depend_on_the_grid_origin(scenario):
    """A lesion voxel centre at exactly the channel's radius, and F's cells on the channel's
    end plane (a plane of cell centres by construction), count as inside whatever rounding
    their coordinates took: the same lesion with more zero padding (another grid origin, here
    through the hole frame's rotation) gets the same derived channel depth and the same free
    cells. Here the lowest voxels within the channel's radius lie at exactly 4 mm from the
    axis: counted (depth 58 + 4 mm, capped at the lesion's last on-axis voxel, 62 mm). An
    independent check found the depth 57.5 or 58.0 mm, and collision-aware reach 17.9 or
    9.8 %, with the padding of one file, before the ties were included."""
    settings = CollisionSettings.from_scenario(scenario)
    depths, counts = set(), set()
    for pad in (2, 3, 4, 5, 6, 7):
        lesion = ball_lesion(scenario.hole(), [((8.0, 0.0, 60.0), 4.5)], 0.5e-3, pad=pad)
        space = FreeSpace(settings, 0, scenario.hole(), lesion, cell=0.5e-3, reach=0.12)
        depths.add(round(space.channel_depth, 12))
        p = space._cell_centres()
        # A region whose bounds lie between cell planes (no tie of its own).
        near = ((np.hypot(p[:, 0], p[:, 1]) <= 5.1e-3) & (p[:, 2] >= space.half_thickness + 2.5e-4)
                & (p[:, 2] <= space.channel_depth + 1.1e-3))
        counts.add(int(np.count_nonzero(space.free.reshape(-1) & near)))
    assert depths == {0.062}
    assert len(counts) == 1


def test_a_fringe_in_front_of_the_lesion_does_not_end_the_channel_before_it(scenario):
    """A small part of the lesion in front of the main one, on the axis (a fringe, or a
    surface oblique to the axis), puts the first voxel on the axis 7 mm before the main
    part; one channel radius past it would end the channel in bone, leaving a lip between
    it and the main part that no body passes (an independent check's 10 mL lobed lesion:
    reach 0 %, 42 % with the channel 1.5 mm deeper). The channel runs on to the first depth
    at which the lesion holds its whole disc: just beyond its end, the tube's cross-section
    is in F."""
    settings = CollisionSettings.from_scenario(scenario)
    lesion = ball_lesion(scenario.hole(), [((0.0, 0.0, 70.0), 8.0), ((0.0, 0.0, 57.0), 1.0)], 0.5e-3, pad=4)
    space = FreeSpace(settings, 0, scenario.hole(), lesion, cell=0.5e-3, reach=0.12)
    # The big ball holds the 4 mm disc from z = 70 - sqrt(64 - 16) = 63.07 mm on.
    assert 63.07e-3 <= space.channel_depth <= 63.6e-3
    ang = 0.1 + np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    for z in (space.channel_depth - 0.2e-3, space.channel_depth + 0.2e-3):
        for rr in (0.0, 1.5e-3, 2.9e-3):
            ring = np.column_stack((rr * np.cos(ang), rr * np.sin(ang), np.full(ang.size, z)))
            assert space.contains(ring).all()


def test_a_given_channel_that_misses_the_lesion_is_an_error(scenario):
    hole = scenario.hole()
    lesion = ball_lesion(hole, [((0, 0, 60), 8)], 1e-3)
    s = CollisionSettings.from_scenario(scenario.with_overrides(collision={"channel_depth_mm": 30.0}))
    with pytest.raises(InputError, match="channel of hole 0 .* misses the lesion: the lesion starts 52"):
        FreeSpace(s, 0, hole, lesion)
    off_axis = ball_lesion(hole, [((20, 0, 60), 6)], 1e-3)
    with pytest.raises(InputError, match="its axis misses the lesion"):
        FreeSpace(s, 0, hole, off_axis)
    derived = FreeSpace(CollisionSettings.from_scenario(scenario), 0, hole, off_axis)
    assert derived.channel_depth is None and "misses the lesion by 10.0 mm" in derived.channel_message


def test_a_mask_on_another_grid_is_an_error(scenario):
    hole = scenario.hole()
    lesion = ball_lesion(hole, [((0, 0, 60), 8)], 1e-3)
    s = CollisionSettings.from_scenario(scenario)
    coarse = ball_lesion(hole, [((0, 0, 60), 10)], 2e-3)
    with pytest.raises(InputError, match="another grid than the lesion .*voxel edges"):
        FreeSpace(s, 0, hole, lesion, free_space=coarse)
    shifted = Lesion(lesion.mask, lesion.affine @ np.diag([1, 1, 1, 1.0]) + np.pad(
        np.array([[0.0], [0.0], [0.3e-3]]), ((0, 1), (3, 0))), "shifted")
    with pytest.raises(InputError, match="voxel centres fall between"):
        FreeSpace(s, 0, hole, lesion, free_space=shifted)


# ------------------------------------------------------------------ what collisions change

def _report(scenario, lesion, **kw):
    rep = reach(scenario, lesion, collision=False)
    settings = CollisionSettings.from_scenario(scenario)
    return rep, collision_reach(settings, scenario.sdm(), ReachLimits.from_scenario(scenario), lesion,
                                list(rep.holes), rep.cutter_radius, cell=1e-3, **kw)


def test_a_lesion_behind_a_bone_wall_is_blocked_by_bone(scenario):
    """Ball B lies off the axis, 4 mm of bone from ball A that the channel opens: the tip
    reaches B, but no configuration gets the body there without crossing bone."""
    hole = scenario.hole()
    a, b = ((0, 0, 62), 15), ((0, 24, 64), 5)  # centres 24 mm apart: 4 mm of bone between
    lesion = ball_lesion(hole, [a, b], 1e-3)
    rep, cr = _report(scenario, lesion)
    pts = hole.to_hole(lesion.points())
    in_b = np.linalg.norm(pts - np.array(b[0]) * 1e-3, axis=1) <= b[1] * 1e-3
    tip_only = rep.holes[0].reachable
    assert tip_only[in_b].mean() > 0.9  # the tip-only model says B is reachable
    h = cr.holes[0]
    assert not h.reachable[in_b].any()
    assert h.causes()["blocked_by_bone"][in_b].mean() > 0.9
    assert h.reachable[~in_b].mean() > 0.3  # A is partly reachable
    assert not (h.rigid_reachable & ~h.cup_reachable).any()
    out = h.to_json()
    total = sum(v["fraction"] for v in out["unreachable"].values())
    assert total + out["collision_free_reachable_fraction"] == pytest.approx(1.0)


def test_a_tilt_the_bore_forbids_is_blocked_by_the_cup(scenario):
    """Without bone (a free-space box around everything), a thick cup's bore is the only
    rule: collision-free reach is the tip set cut to the bore's tilt, and the rest is
    blocked by the cup."""
    sc = scenario.with_overrides(collision={"cup_thickness_mm": 12.0})
    hole = sc.hole()
    lesion = ball_lesion(hole, [((0, 0, 60), 6), ((0, 48, 40), 6)], 1e-3)  # B at 50 deg off the axis
    box = _box_mask(hole, (-60, -60, 6), (60, 60, 100), 1e-3, lesion)
    rep, cr = _report(sc, lesion, free_space=box)
    h = cr.holes[0]
    settings = CollisionSettings.from_scenario(sc)
    assert math.degrees(settings.cup_tilt_limit(0)) == pytest.approx(9.1, abs=0.1)
    pts = hole.to_hole(lesion.points())
    in_b = pts[:, 1] > 0.03
    assert rep.holes[0].reachable[in_b].mean() > 0.9
    assert h.causes()["blocked_by_cup"][in_b].mean() > 0.9
    assert h.tilt_limit == pytest.approx(settings.cup_tilt_limit(0))  # the free shaft tilts to the bore
    # No bone: collision-free = within the cutter of the cup's tip set (to the tip cells).
    assert abs(h.reachable.mean() - h.cup_reachable.mean()) <= 0.02
    assert h.causes()["blocked_by_bone"].mean() <= 0.02


def test_collision_free_search_against_a_dense_sampler(scenario):
    """Tip by tip, the library's search over the (cable, gamma) family against an
    independent dense search (surface points of the tube, no distance field, full circle)."""
    lesion = ball_lesion(scenario.hole(), [((0, 0, 62), 15), ((9, 9, 70), 8)], 0.5e-3)
    n = 60 if not HEAVY else 400
    fs, sdm, limits, settings, q = dense_check_tips(scenario, lesion, n, seed=7)
    assert len(q) == n
    for rigid in (False, True):
        mine = CollisionSearch(fs, BodyModel(sdm, settings.sdm_radius), limits, rigid=rigid).free_tips(q)
        dense = DenseCollisionCheck(sdm, limits, settings, fs, rigid=rigid)
        theirs = np.array([dense.tip_free(p) for p in q])
        assert 0.15 < theirs.mean() < 0.85 or rigid  # a test with both verdicts
        # The fraction within 2 percentage points (issue 17; measured with the 0.3 mm end
        # cover: 1.7 points, one tip of 60, and 0.5 points on 400 tips); single tips on the
        # free set's boundary may differ (the dense sampler's surface points in the voxels
        # against the balls in the distance field): 3 of 60 and 12 of 400 measured, so at
        # most 7 %.
        assert abs(mine.mean() - theirs.mean()) <= 0.02, (rigid, mine.mean(), theirs.mean())
        assert np.count_nonzero(mine != theirs) <= 0.07 * n, (rigid, mine.mean(), theirs.mean())


@needs_compiled
def test_the_compiled_search_equals_the_python_path(scenario, monkeypatch):
    """The kernel tests the Python path's configurations with its formulas: the same verdict
    per tip (tips near the free set's boundary included: the dense check's tips, jittered by
    2 mm, and tips out of the window or the cone), and the same clearance to rounding."""
    lesion = ball_lesion(scenario.hole(), [((0, 0, 62), 15), ((9, 9, 70), 8)], 0.5e-3)
    fs, sdm, limits, settings, q = dense_check_tips(scenario, lesion, 80, seed=5)
    rng = np.random.default_rng(8)
    q = np.concatenate([q, q + rng.normal(scale=2e-3, size=q.shape),
                        rng.uniform([-0.03, -0.03, -0.01], [0.03, 0.03, 0.1], (80, 3))])
    body = BodyModel(sdm, settings.sdm_radius)
    shafts = ShaftDirections.of(fs, limits)
    for rigid in (False, True):
        search = CollisionSearch(fs, body, limits, rigid=rigid, shafts=shafts)
        fast = search.free_tips(q)
        slow = search.free_tips_python(q)
        assert 0.1 < slow.mean() < 0.9 or rigid
        # Equal here; a tip whose clearance lies within rounding of its limit may flip elsewhere.
        assert np.count_nonzero(fast != slow) <= 1, (rigid, np.flatnonzero(fast != slow))
    # The clearance, inside and beyond the field's box, in the channel and the cup.
    p = rng.uniform([-0.04, -0.04, -0.01], [0.04, 0.04, 0.11], (5000, 3))
    fast = fs.clearance(p.reshape(50, 100, 3))
    monkeypatch.setattr(collision_kernel, "kernel", None)
    assert fast.shape == (50, 100)
    np.testing.assert_allclose(fast.reshape(-1), fs.clearance(p), rtol=0.0, atol=1e-12)
    assert (fast < 0).any() and (fast > 0).any()  # bone and F
    # Built once per hole and shared; another space's table is refused.
    plain = ShaftDirections.of(fs, limits)
    assert plain.tilt_limit == shafts.tilt_limit
    assert np.count_nonzero(plain.table != shafts.table) <= 2  # rounding at a threshold, at most
    other = FreeSpace(settings, 0, scenario.hole(), ball_lesion(scenario.hole(), [((0, 0, 60), 10)], 1e-3))
    with pytest.raises(InputError, match="shaft directions were built for another"):
        CollisionSearch(other, body, limits, shafts=shafts)


# ------------------------------------------------------------------ the command

def test_reach_command_reports_collisions_and_refuses_bad_masks(tmp_path, capsys):
    sc = load_scenario()
    hole = sc.hole()
    lesion = ball_lesion(hole, [((0, 0, 60), 10)], 1e-3)
    path = tmp_path / "lesion.npz"
    write_lesion_npz(path, lesion)
    out = tmp_path / "out"
    assert main(["reach", str(path), "--frame", "world", "--collision", "--no-plots", "--quiet",
                 "--out", str(out)]) == 0
    data = json.loads((out / "reach.json").read_text())
    h0 = data["holes"][0]
    for key in ("collision_free_reachable_fraction", "collision_free_rigid_reachable_fraction"):
        assert 0.0 <= h0[key] <= h0["reachable_fraction"]
    assert set(h0["unreachable"]) == {"out_of_workspace", "blocked_by_cup", "blocked_by_bone"}
    assert h0["collision"]["epsilon_mm"] == pytest.approx(1.0)
    assert data["collision"]["geometry"]["body_in"] == "lesion"
    # Off by default: reach.json as before.
    plain = tmp_path / "plain"
    assert main(["reach", str(path), "--frame", "world", "--no-plots", "--quiet", "--out", str(plain)]) == 0
    assert "collision" not in json.loads((plain / "reach.json").read_text())
    # A free-space mask on another grid: one line, nothing written.
    other = tmp_path / "other.npz"
    write_lesion_npz(other, ball_lesion(hole, [((0, 0, 60), 12)], 2e-3))
    bad = tmp_path / "bad"
    capsys.readouterr()
    assert main(["reach", str(path), "--frame", "world", "--free-space", str(other), "--no-plots",
                 "--out", str(bad)]) == 2
    err = without_feedback(capsys.readouterr().err).strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rcmsnake: error:") and "another grid" in err[0]
    assert not bad.exists()
    # A body wider than the hole: one line, nothing written.
    toml = tmp_path / "wide.toml"
    toml.write_text("[collision]\nenabled = true\nsdm_diameter_mm = 9.0\n")
    assert main(["reach", str(path), str(toml), "--frame", "world", "--no-plots", "--out", str(bad)]) == 2
    err = without_feedback(capsys.readouterr().err).strip().splitlines()
    assert len(err) == 1 and "wider than the hole" in err[0]
    assert not bad.exists()
