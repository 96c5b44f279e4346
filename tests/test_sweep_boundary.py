"""Sweeps of lesions along the reach boundary and on anisotropic (CT-like) voxels: the
plan covers what it may cut there, reports what only the limits' margins keep it from,
and holds the over-cut tolerance on slices thicker than the in-plane edge."""

from __future__ import annotations

import numpy as np
import pytest

from rcmsnake.planning.lesion_classes import class_lesion
from rcmsnake.planning.reach import reach
from rcmsnake.planning.sweep import LesionField, plan_sweep, swept_volume
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.sweep import run_sweep

SCENARIO = load_scenario()
HOLE = SCENARIO.hole()
CT = (0.6, 0.6, 1.25)  # [mm] CT-like voxel edges


def test_anisotropic_signed_distance_puts_the_skin_half_a_voxel_along_each_axis():
    mask = np.zeros((12, 12, 8), dtype=bool)
    mask[2:10, 2:10, 2:6] = True
    affine = np.diag([6e-4, 6e-4, 1.25e-3, 1.0])
    f = LesionField(mask, affine)
    assert f.sdf[5, 5, 2] == pytest.approx(0.625e-3, abs=1e-9)  # next to a z face: half a slice
    assert f.sdf[2, 5, 3] == pytest.approx(0.3e-3, abs=1e-9)  # next to an x face: half the edge
    assert f.sdf[5, 5, 1] == pytest.approx(-0.625e-3, abs=1e-9)
    assert f.sdf[1, 5, 3] == pytest.approx(-0.3e-3, abs=1e-9)


def test_ct_voxels_keep_the_overcut_tolerance():
    """The plan's cutter never goes farther outside the union of the voxel boxes than the
    tolerance (checked on a 0.2 mm grid of those boxes; the isotropic rule on 1.25 mm
    slices cut up to 0.8 mm out)."""
    lesion = class_lesion("ellipsoid", HOLE, seed=3, scale=0.6, voxel_mm=CT)
    plan = plan_sweep(SCENARIO, lesion, speed=0.04)
    k = (3, 3, 6)  # 0.2 x 0.2 x 0.208 mm sub-voxels, near-isotropic
    fine = np.repeat(np.repeat(np.repeat(lesion.mask, k[0], 0), k[1], 1), k[2], 2)
    edge = np.array(CT) * 1e-3 / k
    affine = np.diag([*edge, 1.0])
    affine[:3, 3] = lesion.affine[:3, 3] - 0.5 * np.array(CT) * 1e-3 + 0.5 * edge
    ff = LesionField(fine, affine)
    cut = np.isfinite(swept_volume(ff, plan.points, plan.times, plan.cutter_radius, plan.cutting))
    outside = -ff.sdf[cut & ~fine]
    tol = plan.overcut_tolerance
    assert outside.max() <= tol + 0.15e-3
    assert np.count_nonzero(cut & ~fine & (ff.sdf < -tol)) * ff.voxel_volume <= 0.01 * lesion.volume


@pytest.mark.parametrize("seed", [1, 4])
def test_a_lesion_straddling_the_reach_boundary_is_cut_up_to_the_controllers_margins(seed):
    """Issue 16's target (achieved / cuttable >= 0.97) on a sphere across the tip set's
    lateral boundary: the boundary-following contour levels cut the band beyond the reach
    boundary, and the cuttable set (the controller's margins, a sub-voxel grid where the
    reach boundary crosses the admissible set) holds what the plan cuts."""
    lesion = class_lesion("partly-out", HOLE, seed=seed, scale=0.7, voxel_mm=0.5)
    rep = reach(SCENARIO, lesion).holes[0]
    assert 0.1 < rep.cuttable_fraction < 0.9  # it straddles the boundary
    assert np.all(rep.cuttable <= rep.reachable)
    res = run_sweep(SCENARIO, lesion, hole=0, speed=0.04)
    c = res.coverage
    # Measured 0.984 (seed 1); below 0.97 would be the miss.
    assert c["achieved_over_cuttable"] >= 0.97
    # What the plan cuts lies in the cuttable set (before the sub-grid, 17 mm^3 of seed 7's
    # 483 mm^3 removed lay outside it: a ratio above 1 on a lesion it cut 96 % of).
    cut = np.isfinite(res.removed_at) & lesion.mask
    assert np.count_nonzero(cut & ~res.cuttable) <= 0.005 * np.count_nonzero(res.cuttable)


def test_a_lesion_across_the_far_face_is_cut_up_to_the_controllers_margins():
    """Issue 16's target on a sphere across the tip set's far end, where the insertion limit
    (not the cone) bounds the reach: the face is nearly normal to the hole axis, so the
    boundary-following contour levels lie micrometres apart in depth and millimetres apart
    along it, and the cover takes the voxels beyond it one at a time (before, 0.969 of the
    cuttable set was planned on this lesion, a rim one voxel thick left on the far face)."""
    lesion = class_lesion("partly-far", HOLE, seed=2, scale=0.8, voxel_mm=0.5)
    rep = reach(SCENARIO, lesion).holes[0]
    assert 0.1 < rep.cuttable_fraction < 0.9  # it straddles the far end
    res = run_sweep(SCENARIO, lesion, hole=0, speed=0.04)
    c = res.coverage
    assert c["achieved_over_cuttable"] >= 0.97
    assert c["overcut_ml"] <= 0.01 * lesion.volume * 1e6
    cut = np.isfinite(res.removed_at) & lesion.mask
    assert np.count_nonzero(cut & ~res.cuttable) <= 0.005 * np.count_nonzero(res.cuttable)
    # Most of what is left is the margin band (the plan's insertion margin over the
    # controller's: 0.05 mm along the face), which no plan may enter.
    assert c["margin_band_ml"] >= 0.5 * c["missed_cuttable_ml"]
