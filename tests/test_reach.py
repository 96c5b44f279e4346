"""Reachability of lesions through the cup's holes (planning/reach.py) against independent checks."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from dense_reach import DenseCheck

from rcmsnake.errors import InputError, ScenarioError, UnreachableError
from rcmsnake.planning.lesion import Lesion, load_lesion
from rcmsnake.planning.phantoms import SHAPES, lesion_mesh
from rcmsnake.planning.reach import ReachLimits, TipWorkspace, reach, straight_cable
from rcmsnake.scenario.schema import load_scenario

HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0"))  # > 0: finer lesions in the dense checks


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


@pytest.fixture(scope="module")
def workspace(scenario):
    return TipWorkspace.from_scenario(scenario)


@pytest.fixture(scope="module")
def rigid(scenario):
    return TipWorkspace.from_scenario(scenario, rigid=True)


@pytest.fixture(scope="module")
def dense(scenario):
    return DenseCheck(scenario.sdm(), ReachLimits.from_scenario(scenario))


# ------------------------------------------------------------------ the tip set

def _sampled_tips(sdm, limits, n, *, seed):
    """Tips of ``n`` random configurations inside ``limits`` (hole frame, RCM at the origin),
    with their insertion depths and shaft directions."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(limits.cable_lo, limits.cable_hi, n)
    d = rng.uniform(limits.min_depth, limits.max_depth, n)
    psi = np.arccos(rng.uniform(math.cos(limits.cone), 1.0, n))
    th, roll = rng.uniform(0, 2 * np.pi, (2, n))
    u = np.stack([np.sin(psi) * np.cos(th), np.sin(psi) * np.sin(th), np.cos(psi)], axis=1)
    e1 = np.stack([np.cos(psi) * np.cos(th), np.cos(psi) * np.sin(th), -np.sin(psi)], axis=1)
    w = np.cos(roll)[:, None] * e1 + np.sin(roll)[:, None] * np.cross(u, e1)
    tips = sdm.tips(c)
    return (d + tips[:, 2])[:, None] * u + tips[:, 0][:, None] * w, d, u

def test_rigid_workspace_is_the_spherical_shell_sector(scenario, rigid):
    lim = ReachLimits.from_scenario(scenario)
    c = straight_cable(scenario.sdm(), lim.cable_lo, lim.cable_hi)
    tip = scenario.sdm().tip(c)
    assert abs(tip[0]) < 1e-12
    r_lo, r_hi = lim.min_depth + tip[2], lim.max_depth + tip[2]
    exact = 2 * math.pi / 3 * (r_hi**3 - r_lo**3) * (1 - math.cos(lim.cone))
    assert rigid.volume == pytest.approx(exact, rel=1e-3)


def test_workspace_volume_and_the_insertion_window(scenario, workspace, rigid):
    # The prototype measured 469 mL (25-55 mm) and 692 mL (15-65 mm).
    assert workspace.volume * 1e6 == pytest.approx(469.0, rel=0.01)
    wide = scenario.with_overrides(insertion={"min_depth_mm": 15.0, "max_depth_mm": 65.0})
    assert TipWorkspace.from_scenario(wide).volume * 1e6 == pytest.approx(692.0, rel=0.01)
    assert rigid.volume < workspace.volume
    # Nothing lies closer than ~45 mm to the RCM: the bending section is past min insertion.
    assert 0.044 < workspace.r0 < 0.046


def test_a_narrow_insertion_window_keeps_its_volume(scenario):
    """A window far narrower than the tip's motion between cable samples (the paper's fixed
    40 mm) still gives its volume: runs between two samples are not lost."""
    vols = []
    for half in (0.5, 0.05, 0.005):
        s = scenario.with_overrides(insertion={"min_depth_mm": 40 - half, "max_depth_mm": 40 + half,
                                               "initial_depth_mm": 40.0})
        vols.append(TipWorkspace.from_scenario(s).volume)
    assert vols[0] > vols[1] > vols[2] > 0.9 * vols[0]
    assert vols[2] * 1e6 == pytest.approx(144.7, rel=0.01)


def test_every_sampled_configuration_is_inside(scenario, workspace, rigid):
    """Forward kinematics of random configurations within the limits: every tip is in the set
    (up to the raster's resolution), so the set is never an under-approximation."""
    lim = ReachLimits.from_scenario(scenario)
    sdm = scenario.sdm()
    pts, d, u = _sampled_tips(sdm, lim, 3000, seed=7)
    inside = workspace.contains(pts)
    assert inside.mean() > 0.999
    assert np.all(workspace.distance(pts[~inside], limit=1e-3) < 5e-5)
    straight = straight_cable(sdm, lim.cable_lo, lim.cable_hi)
    rig = (d + sdm.tip(straight)[2])[:, None] * u
    assert rigid.contains(rig).mean() > 0.999


@pytest.mark.parametrize(("limits", "model"), [
    (ReachLimits(0.030, 0.035, math.radians(10.0), 0.001, 0.004), "fitted"),
    (ReachLimits(0.010, 0.070, math.radians(45.0), 0.0, 0.007), "fitted"),
    (ReachLimits(0.025, 0.055, math.radians(20.0), 0.0, 0.007), "constant-curvature"),
])
def test_sampled_configurations_are_inside_for_other_limits(limits, model):
    from rcmsnake.kinematics.sdm import ConstantCurvatureSDM, SDMModel

    sdm = SDMModel.default() if model == "fitted" else ConstantCurvatureSDM()
    ws = TipWorkspace(sdm, limits)
    pts, d, u = _sampled_tips(sdm, limits, 2000, seed=11)
    inside = ws.contains(pts)
    assert inside.mean() > 0.995
    assert np.all(ws.distance(pts[~inside], limit=1e-3) < 2e-5)
    # A point beyond every configuration is not: farther than the farthest tip.
    assert not ws.contains(np.array([[0.0, 0.0, ws.r_max + 1e-4]])).any()


def test_points_against_the_dense_check(workspace, rigid, dense, scenario):
    rng = np.random.default_rng(3)
    n = 1200 if HEAVY else 300
    # Random points about the set's boundary: 40-95 mm from the RCM, up to 80 deg off the axis.
    r = rng.uniform(0.040, 0.095, n)
    phi = np.arccos(rng.uniform(math.cos(math.radians(80)), 1.0, n))
    az = rng.uniform(0, 2 * np.pi, n)
    pts = r[:, None] * np.column_stack([np.sin(phi) * np.cos(az), np.sin(phi) * np.sin(az), np.cos(phi)])
    truth = dense.distance(pts)
    assert np.array_equal(workspace.contains(pts), truth < 1e-6)
    near = (truth < 4e-3) & (truth > 1e-6)
    assert near.sum() > 30 and (truth < 1e-6).sum() > 30
    # The cutter's reach: the 3-D distance equals the meridian-plane distance.
    np.testing.assert_allclose(workspace.distance(pts[near], limit=4e-3), truth[near], atol=1.5e-5)
    lim = ReachLimits.from_scenario(scenario)
    rigid_check = DenseCheck(scenario.sdm(), lim, cables=rigid.cables)
    truth_r = rigid_check.distance(pts)
    near_r = (truth_r < 4e-3) & (truth_r > 1e-6)
    np.testing.assert_allclose(rigid.distance(pts[near_r], limit=4e-3), truth_r[near_r], atol=1.5e-5)


def test_distance_near_the_hole_axis(workspace, dense):
    """On and near the axis the 3-D distance is still the meridian one (no mirrored section)."""
    z = np.linspace(0.040, 0.046, 13)
    pts = np.column_stack([np.zeros_like(z), np.full_like(z, 1e-4), z])
    pts[::2, 1] = 0.0
    np.testing.assert_allclose(workspace.distance(pts, limit=8e-3), dense.distance(pts), atol=1.5e-5)


def test_workspace_arguments_are_checked(scenario, workspace):
    lim = ReachLimits.from_scenario(scenario)
    with pytest.raises(InputError, match="cables"):
        TipWorkspace(scenario.sdm(), lim, cables=1)
    with pytest.raises(InputError, match="limits"):
        TipWorkspace(scenario.sdm(), {"cone": 0.5})
    with pytest.raises(InputError, match="min_depth < max_depth"):
        ReachLimits(0.05, 0.02, 0.5, 0.0, 0.007)
    with pytest.raises(InputError, match="finite"):
        workspace.contains(np.array([[np.nan, 0.0, 0.05]]))
    with pytest.raises(InputError, match="shape"):
        workspace.contains(np.zeros((3, 2)))


# ------------------------------------------------------------------ lesions
def _cup(scenario, *extra_holes):
    return scenario.with_overrides(implant={"holes": list(extra_holes)})


HOLE_1 = {"rcm_mm": [-430.09, -100.0, 97.55], "axis": [0.0744, 0.0014, -0.9972], "radius_mm": 5.0}


def _lesion(tmp_path, scenario, *, voxel, shape="lobed", centre=(4.0, -3.0, 50.0), volume=10.0, seed=0):
    mesh = lesion_mesh(shape, centre_mm=centre, volume_ml=volume, seed=seed, subdivisions=3)
    path = tmp_path / f"{shape}-{seed}.stl"
    mesh.export(str(path))
    return load_lesion(path, hole=scenario.hole(), voxel=voxel)


def test_fractions_against_the_dense_check(tmp_path, scenario, dense):
    """Every fraction of reach() within 1 percentage point of an independent dense search
    over the configuration at every voxel (here: equal voxel by voxel but for a handful)."""
    cup = _cup(scenario, HOLE_1)
    voxel = 1.0e-3 if HEAVY else 2.0e-3
    lesion = _lesion(tmp_path, scenario, voxel=voxel, shape="multilobe", centre=(3.0, -2.0, 47.0), seed=4,
                     volume=5.0)
    report = reach(cup, lesion, cutter_radius=2e-3)
    lim = ReachLimits.from_scenario(cup)
    rigid_check = DenseCheck(cup.sdm(), lim, cables=report.rigid_workspace.cables)
    for h in report.holes:
        local = h.hole.to_hole(lesion.points())
        d = dense.distance(local)
        d_rigid = rigid_check.distance(local)
        checks = {"tip": (h.tip_reachable, d < 1e-6), "cutter": (h.reachable, d <= 2e-3),
                  "rigid": (h.rigid_reachable, d_rigid <= 2e-3)}
        for name, (got, want) in checks.items():
            assert abs(got.mean() - want.mean()) <= 0.01, (h.index, name, got.mean(), want.mean())
            assert np.mean(got != want) <= 0.01, (h.index, name)
        assert 0.05 < h.tip_reachable_fraction < 0.95  # the check is not trivially all or nothing


def test_report_ranking_union_and_unreachable_hole(tmp_path, scenario):
    far = {"rcm_mm": [2500.0, 0.0, 0.0], "axis": [0.0, 0.0, -1.0], "radius_mm": 5.0}
    cup = _cup(scenario, far, HOLE_1)
    lesion = _lesion(tmp_path, scenario, voxel=1.5e-3)
    report = reach(cup, lesion)
    assert report.cutter_radius == pytest.approx(2e-3)  # the scenario's [lesion]
    h0, h_far, h1 = report.holes
    assert not h_far.arm_reachable and h_far.arm_message.startswith("hole 1: ")
    assert "\n" not in h_far.arm_message
    assert h0.arm_reachable and h1.arm_reachable
    assert report.ranking[-1] == 1
    assert report.ranking[:2] == tuple(sorted((0, 2), key=lambda i: -report.holes[i].reachable_fraction))
    assert [i for i, _ in report.union] == list(report.ranking[:2])
    fractions = [f for _, f in report.union]
    assert fractions == sorted(fractions)
    assert fractions[-1] == pytest.approx(np.mean(h0.reachable | h1.reachable))
    assert fractions[0] == pytest.approx(max(h0.reachable_fraction, h1.reachable_fraction))
    for h in report.holes:
        assert np.all(h.tip_reachable <= h.reachable)  # a tip position reaches itself
        assert h.workspace_volume == pytest.approx(report.workspace.volume)
    doc = report.to_json()
    assert set(doc) == {"lesion_volume_ml", "voxel_mm", "cutter_radius_mm", "overcut_tolerance_mm", "holes",
                        "ranking", "union"}
    assert set(doc["holes"][0]) == {"index", "rcm_mm", "axis", "workspace_volume_ml",
                                    "tip_reachable_fraction", "reachable_fraction",
                                    "rigid_reachable_fraction", "cuttable_fraction", "arm_reachable",
                                    "arm_message"}
    for h in report.holes:  # cuttable (within the over-cut tolerance) is part of reachable
        assert np.all(h.cuttable <= h.reachable)
    assert all(set(u) == {"index", "reachable_fraction", "cuttable_fraction"} for u in doc["union"])
    assert doc["voxel_mm"] == pytest.approx(1.5)


def test_cutter_radius_grows_the_reach(tmp_path, scenario):
    lesion = _lesion(tmp_path, scenario, voxel=1.5e-3, centre=(0.0, 0.0, 44.0), volume=6.0)
    ws = TipWorkspace.from_scenario(scenario)
    rg = TipWorkspace.from_scenario(scenario, rigid=True)
    prev = None
    for radius in (0.5e-3, 1e-3, 2e-3, 4e-3):
        h = reach(scenario, lesion, cutter_radius=radius, workspace=ws, rigid_workspace=rg).holes[0]
        if prev is not None:
            assert np.all(prev.reachable <= h.reachable) and np.all(prev.rigid_reachable <= h.rigid_reachable)
            assert np.array_equal(prev.tip_reachable, h.tip_reachable)
        prev = h
    with pytest.raises(InputError, match="cutter radius"):
        reach(scenario, lesion, cutter_radius=float("nan"))
    with pytest.raises(InputError, match="cutter radius"):
        reach(scenario, lesion, cutter_radius=0.0)


def test_tip_reachable_in_world_points(tmp_path, scenario, workspace):
    lesion = _lesion(tmp_path, scenario, voxel=1.5e-3)
    hole = scenario.hole()
    h = reach(scenario, lesion, workspace=workspace).holes[0]
    assert np.array_equal(workspace.tip_reachable(lesion.points(), hole), h.tip_reachable)


def test_lesion_out_of_reach_of_every_hole_is_an_error(scenario):
    mask = np.ones((4, 4, 4), dtype=bool)
    affine = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    affine[:3, 3] = scenario.hole().to_world(np.array([0.0, 0.0, 0.15]))  # 150 mm deep
    lesion = Lesion(mask, affine, "deep.npz")
    with pytest.raises(UnreachableError, match=r"deep\.npz: the lesion is entirely out of reach") as info:
        reach(scenario, lesion)
    assert "\n" not in str(info.value)


def test_no_hole_the_arm_can_use_is_an_error(scenario):
    far = scenario.with_overrides(hole={"rcm_mm": [2500.0, 0.0, 0.0]})
    lesion = Lesion(np.ones((2, 2, 2), bool), np.diag([1e-3, 1e-3, 1e-3, 1.0]), "x")
    with pytest.raises(ScenarioError, match="can reach none of the cup's 1 holes"):
        reach(far, lesion)


@pytest.mark.parametrize("shape", SHAPES)
def test_unseen_shapes_run(tmp_path, scenario, workspace, rigid, shape):
    """Other shapes and depths: fractions in [0, 1], ordered tip <= cutter, rigid below the SDM."""
    lesion = _lesion(tmp_path, scenario, voxel=1.5e-3, shape=shape, centre=(-5.0, 6.0, 58.0), seed=11,
                     volume=5.0)
    h = reach(scenario, lesion, workspace=workspace, rigid_workspace=rigid).holes[0]
    assert 0.0 <= h.tip_reachable_fraction <= h.reachable_fraction <= 1.0
    assert h.rigid_reachable_fraction <= h.reachable_fraction
    assert np.all(h.rigid_reachable <= h.reachable) and np.all(h.tip_reachable <= h.reachable)
