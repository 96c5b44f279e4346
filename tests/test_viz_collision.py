"""What collisions add to the figures and the viewer: the reach slices coloured by the
cause of what is left (viz/reach.py), the bone surface and the body's clearance in the
viewer's scene (viz/viewer.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from matplotlib.colors import to_rgba

from rcmsnake.planning.collision_reach import collision_reach
from rcmsnake.planning.freespace import CollisionSettings
from rcmsnake.planning.lesion import Lesion
from rcmsnake.planning.reach import ReachLimits, reach
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.viz.reach import CAUSE_COLOURS, plot_reach_slices, reach_slices_figure


@pytest.fixture(scope="module")
def scenario():
    return load_scenario().with_overrides(collision={"enabled": True})


def _balls(hole, spheres, h=1e-3, pad=2):
    """A lesion of balls [(centre_mm (hole frame), radius_mm)] on a grid aligned with the hole."""
    c = np.array([s[0] for s in spheres], dtype=float) * 1e-3
    r = np.array([s[1] for s in spheres], dtype=float) * 1e-3
    lo = np.floor((c - r[:, None]).min(axis=0) / h) - pad
    hi = np.ceil((c + r[:, None]).max(axis=0) / h) + pad
    shape = (hi - lo + 1).astype(int)
    p = (np.indices(shape).reshape(3, -1).T + lo) * h
    inside = np.zeros(len(p), dtype=bool)
    for ci, ri in zip(c, r):
        inside |= np.linalg.norm(p - ci, axis=1) <= ri
    affine = np.eye(4)
    affine[:3, :3] = hole.rotation * h
    affine[:3, 3] = hole.to_world(lo * h)
    return Lesion(inside.reshape(shape), affine, "balls")


@pytest.fixture(scope="module")
def bone_wall_report(scenario):
    """Ball A opened by the channel, ball B behind 4 mm of bone (the tip reaches both)."""
    hole = scenario.hole()
    lesion = _balls(hole, [((0, 0, 62), 15), ((0, 24, 64), 5)])
    rep = reach(scenario, lesion, collision=False)
    cr = collision_reach(CollisionSettings.from_scenario(scenario), scenario.sdm(),
                         ReachLimits.from_scenario(scenario), lesion, list(rep.holes), rep.cutter_radius,
                         cell=1e-3)
    return rep, dataclasses.replace(rep, collision=cr)


def _rendered_colours(fig):
    """Per axes image: the RGBA colours its pixels are drawn in, with their counts."""
    out = []
    for ax in fig.axes:
        for im in ax.get_images():
            a = np.ma.getdata(im.get_array())
            rgba = im.cmap(im.norm(a))
            keys, counts = np.unique(rgba.reshape(-1, 4).round(4), axis=0, return_counts=True)
            out.append({tuple(k): int(n) for k, n in zip(keys, counts)})
    return out


def _rgba(colour):
    return tuple(np.round(to_rgba(colour), 4))


def test_reach_slices_colour_the_unreached_voxels_by_cause(bone_wall_report, tmp_path):
    plain, with_collision = bone_wall_report
    fig = reach_slices_figure(with_collision)
    seen = {}
    for img in _rendered_colours(fig):
        for k, n in img.items():
            seen[k] = seen.get(k, 0) + n
    # The slices show the bone-blocked voxels of ball B, and those the channel opens.
    assert seen.get(_rgba(CAUSE_COLOURS["blocked_by_bone"]), 0) > 0
    assert seen.get(_rgba(CAUSE_COLOURS["reached"]), 0) > 0
    # Pixel for voxel: each drawn slice's classes are the hole's causes on that slice.
    h = with_collision.collision.hole(0)
    causes = h.causes()
    idx = with_collision.lesion.indices
    checked = 0
    for ax in fig.axes:
        for im in ax.get_images():
            hole_index, k = (int(v) for v in ax.get_label().split()[1::2])
            assert hole_index == 0
            on = idx[:, 2] == k
            checked += 1
            a = np.ma.getdata(im.get_array())
            keys = list(CAUSE_COLOURS)
            for cause, mask in causes.items():
                assert np.count_nonzero(a == keys.index(cause)) == np.count_nonzero(mask & on), cause
            assert np.count_nonzero(a == keys.index("reached")) == np.count_nonzero(h.reachable & on)
    assert checked >= 3
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert any("blocked by bone" in t for t in labels)
    assert any("blocked by the cup" in t for t in labels)
    assert any("out of the workspace" in t for t in labels)
    # Without collisions the tip-only classes, none of the cause colours but red.
    plain_seen = set().union(*_rendered_colours(reach_slices_figure(plain)))
    assert _rgba(CAUSE_COLOURS["blocked_by_bone"]) not in plain_seen
    assert _rgba(CAUSE_COLOURS["blocked_by_cup"]) not in plain_seen
    # The PNG holds the bone colour too (not only the artists).
    import matplotlib.image as mpimg

    png = plot_reach_slices(with_collision, tmp_path / "slices.png")
    pix = mpimg.imread(png)[..., :3].reshape(-1, 3)
    bone = np.array(to_rgba(CAUSE_COLOURS["blocked_by_bone"])[:3])
    assert np.count_nonzero(np.abs(pix - bone).max(axis=1) < 0.02) > 100
