"""The SDM's body model (kinematics/body.py) against its documented error and its geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake.errors import InputError
from rcmsnake.kinematics.body import BodyModel, arc_points
from rcmsnake.kinematics.sdm import SNAKE_LENGTH, SDMModel


@pytest.fixture(scope="module")
def body():
    return BodyModel(SDMModel.default(), 3e-3)


def test_the_arc_ends_on_the_modelled_tip_tangent_to_the_shaft(body):
    sdm = body.sdm
    cables = np.linspace(*sdm.cable_range, 57)
    pts = body.backbone(cables, samples=400)
    tips = sdm.tips(cables)
    assert np.allclose(pts[:, -1], tips, atol=1e-12)
    assert np.allclose(pts[:, 0], 0.0, atol=1e-15)
    start = pts[:, 1] - pts[:, 0]  # leaves the snake base along the shaft (+z): the first
    # chord turns by half the first segment's bending, theta / (2 * 399)
    theta = np.abs(body.bending_angles(cables))
    assert np.all(np.abs(start[:, 0]) <= (theta / 798 + 1e-9) * np.linalg.norm(start, axis=1))
    # Every point bends to the tip's side, and the arc has constant curvature: equal chords.
    assert np.all(pts[..., 0] * np.sign(tips[:, :1]) >= -1e-15)
    chords = np.linalg.norm(np.diff(pts, axis=1), axis=2)
    assert np.allclose(chords, chords[:, :1], rtol=1e-9)


def test_the_length_error_is_the_documented_one(body):
    """The docstring and README: the arc is 34.05-37.15 mm long, -0.95..+2.15 mm off 35 mm."""
    cables = np.linspace(*body.sdm.cable_range, 701)
    err = body.length_error(cables)
    assert body.nominal_length == SNAKE_LENGTH
    assert -0.96e-3 <= err.min() <= -0.94e-3
    assert 2.14e-3 <= err.max() <= 2.16e-3
    # The closed-form length is the backbone polyline's length.
    poly = np.linalg.norm(np.diff(body.backbone(cables[::50], samples=2001), axis=1), axis=2).sum(axis=1)
    assert np.allclose(poly, body.lengths(cables[::50]), rtol=1e-6)


def test_samples_are_balls_inside_the_tube_and_the_end_samples(body):
    cables = np.linspace(*body.sdm.cable_range, 9)
    tips = body.sdm.tips(cables)
    pts, clearance = body.samples_from_tips(tips[:, 0], tips[:, 2])
    k = body.balls
    assert pts.shape == (9, k + body.end_points, 3)
    assert np.all(clearance[: k - 1] == body.radius)
    assert clearance[k - 1] == pytest.approx(body.radius + body.overshoot)
    assert np.all(clearance[k:] > 0.0) and np.all(clearance[k:] <= body.radius + body.overshoot)
    # Balls spaced at most `spacing` apart, the last one a radius (along the arc) before the tip.
    gaps = np.linalg.norm(np.diff(pts[:, :k], axis=1), axis=2)
    assert gaps.max() <= body.spacing + 1e-12
    arc_left = body.lengths(cables) * 1.0
    back = np.linalg.norm(pts[:, k - 1] - tips, axis=1)
    assert np.all(back <= body.radius + 1e-12) and np.all(back >= 0.9 * body.radius)
    assert np.all(arc_left > body.radius)
    # The end samples: the table's offsets in the tip's frame (n1, n2, tangent).
    t = body.bending_angles(cables)
    tangent = np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=1)
    n1 = np.stack([np.cos(t), np.zeros_like(t), -np.sin(t)], axis=1)
    rel = pts[:, k:] - tips[:, None, :]
    assert np.allclose(np.einsum("nkj,nj->nk", rel, n1), body.end_offsets[None, :, 0], atol=1e-15)
    assert np.allclose(rel[..., 1], body.end_offsets[None, :, 1], atol=1e-15)
    assert np.allclose(np.einsum("nkj,nj->nk", rel, tangent), body.end_offsets[None, :, 2], atol=1e-15)
    # local_samples (the control step's scalar form) is the same.
    for i in (0, 4, 8):
        loc, clr = body.local_samples(tips[i, 0], tips[i, 2])
        assert np.allclose(loc, pts[i], atol=1e-15) and np.array_equal(clr, clearance)


def _tube_end_surface(tip_x, tip_z, radius, back, step=1e-4):
    """Dense points of the tube's surface near the end, from its own exact geometry (not the
    body model's formulas): the arc tangent to +z at the origin with signed curvature
    ``k = 2 x / (x^2 + z^2)`` through the tip, centre (1/k, 0, 0); the wall over the last
    ``back`` of arc and the flat end's disc, both every ``step`` or finer. Returns
    (wall (M, 3), arc length from the tip (M,), face (F, 3))."""
    k = 2.0 * tip_x / (tip_x ** 2 + tip_z ** 2)
    theta = 2.0 * math.atan2(abs(tip_x), tip_z)
    length = theta / abs(k) if k != 0.0 else tip_z
    u = np.linspace(0.0, back, int(math.ceil(back / step)) + 1)
    s = length - u
    psi = np.linspace(0.0, 2.0 * math.pi, int(math.ceil(2.0 * math.pi * radius / step)), endpoint=False)

    def frame(s):
        if k == 0.0:
            c = np.column_stack([np.zeros_like(s), np.zeros_like(s), s])
            n = np.tile([1.0, 0.0, 0.0], (len(s), 1))
        else:
            a = k * s
            c = np.column_stack([(1.0 - np.cos(a)) / k, np.zeros_like(s), np.sin(a) / k])
            n = np.column_stack([np.cos(a), np.zeros_like(s), -np.sin(a)])
        return c, n

    c, n = frame(s)
    y = np.array([0.0, 1.0, 0.0])
    wall = (c[:, None, :] + radius * (np.cos(psi)[None, :, None] * n[:, None, :]
                                      + np.sin(psi)[None, :, None] * y))
    g = np.arange(-radius, radius + step / 2, step)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    inside = gx ** 2 + gy ** 2 <= radius ** 2
    rim = radius * np.column_stack([np.cos(psi), np.sin(psi)])
    disc = np.vstack([np.column_stack([gx[inside], gy[inside]]), rim])
    ce, ne = frame(np.array([length]))
    face = ce + disc[:, :1] * ne + disc[:, 1:2] * y
    assert np.allclose(ce[0], [tip_x, 0.0, tip_z], atol=1e-12)
    return wall.reshape(-1, 3), np.repeat(u, len(psi)), face


def _excess(points, samples, clearance):
    """Per point: min over samples of (distance - required clearance) (<= 0: covered)."""
    out = np.full(len(points), np.inf)
    for p, c in zip(samples, clearance):
        out = np.minimum(out, np.linalg.norm(points - p, axis=1) - c)
    return out


@pytest.mark.parametrize("target", [0.2e-3, 0.3e-3, 0.45e-3])
def test_the_samples_cover_the_tube_end_densely(target):
    """The end's cover (module doc), checked on a dense exact surface (0.1 mm) for cables
    over the range and mirrored bending: every point of the last radius of wall and of the
    end face lies within some sample's required clearance, so a bone that keeps every
    sample's clearance touches none of them; the wall behind to within the balls' sagitta.
    And the documented conservatism: no end ball reaches further than ``overshoot`` beyond
    the (straight) tube."""
    body = BodyModel(SDMModel.default(), 3e-3, end_overshoot=target)
    r, k = body.radius, body.balls
    sagitta = r - math.sqrt(r * r - (body.spacing / 2) ** 2)
    cables = np.linspace(*body.sdm.cable_range, 6)
    tips = body.sdm.tips(cables)
    tips = np.vstack([tips, tips[1:] * [-1.0, 1.0, 1.0]])  # the other bending side
    for tx, tz in tips[:, [0, 2]]:
        pts, clr = body.samples_from_tips(np.array([tx]), np.array([tz]))
        wall, u, face = _tube_end_surface(tx, tz, r, back=r + 2e-3)
        ew, ef = _excess(wall, pts[0], clr), _excess(face, pts[0], clr)
        assert ef.max() <= 1e-12, (tx, tz, ef.max())
        assert ew[u <= r].max() <= 1e-12, (tx, tz, ew[u <= r].max())
        assert ew.max() <= sagitta + 1e-12
    # Conservatism: an end ball's reach beyond the straight tube is its clearance less its
    # depth (the ring's centres lie inside the tube; the last ball on the axis).
    off = body.end_offsets
    depth = np.minimum(r - np.hypot(off[:, 0], off[:, 1]), -off[:, 2])
    assert np.all(depth > 0.0)
    assert np.all(body.clearances[k:] - depth <= body.overshoot + 1e-12)
    assert body.clearances[k - 1] - r == pytest.approx(body.overshoot)
    assert body.overshoot == pytest.approx(target, abs=1e-12)
    # The rings' clearances are their patches' needs (EndRing.need: the corners), the
    # offsets the rings' points, and a smaller overshoot takes more samples.
    start = 0
    for ring in body.end_rings:
        assert ring.clearance == pytest.approx(ring.need(r), abs=1e-15)
        pts_ring = off[start:start + ring.points]
        assert np.allclose(np.hypot(pts_ring[:, 0], pts_ring[:, 1]), ring.rho, atol=1e-15)
        assert np.allclose(pts_ring[:, 2], -ring.depth) and np.all(body.clearances[k + start:][:ring.points]
                                                                     == ring.clearance)
        start += ring.points
    assert start == body.end_points
    assert body.end_points > BodyModel(SDMModel.default(), 3e-3, end_overshoot=target + 0.1e-3).end_points


def test_a_random_voxel_bone_that_keeps_the_samples_clear_misses_the_end():
    """Random voxel bones (0.25 mm cubes on a randomly shifted grid about the tube's end, the
    densest such bone the samples admit: every cube that keeps each sample's required
    clearance, by the exact distance to the cube): no dense surface point of the end lies in
    the bone, though the bone comes close to it."""
    rng = np.random.default_rng(17)
    body = BodyModel(SDMModel.default(), 3e-3)
    h, r = 0.25e-3, body.radius
    nearest = np.inf
    for cable in np.linspace(*body.sdm.cable_range, 3):
        tip = body.sdm.tip(float(cable))
        pts, clr = body.samples_from_tips(np.array([tip[0]]), np.array([tip[2]]))
        wall, u, face = _tube_end_surface(tip[0], tip[2], r, back=r, step=2.5e-4)
        surf = np.vstack([wall, face])
        for _ in range(3):
            g = np.arange(-4.5e-3, 4.5e-3, h)
            origin = tip + rng.uniform(0.0, h, 3)
            centres = origin + np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
            lo, hi = centres - h / 2, centres + h / 2
            gap = np.maximum(np.maximum(lo[:, None] - pts[0][None], pts[0][None] - hi[:, None]), 0.0)
            keep = np.all(np.linalg.norm(gap, axis=2) >= clr[None], axis=1)  # cubes that keep all clear
            assert keep.sum() > 100
            # a surface point is in a kept cube iff its grid cell (floor, and the neighbour
            # on a shared face) is one: test the cells of every point +- 1e-12 m
            cells = {tuple(c) for c in np.round((centres[keep] - origin) / h).astype(int)}
            for eps in (-1e-12, 1e-12):
                idx = np.floor((surf - origin + eps) / h + 0.5).astype(int)
                assert not any(tuple(c) in cells for c in idx)
            lo, hi = lo[keep], hi[keep]
            gap = np.maximum(np.maximum(lo[:, None] - face[None, ::50], face[None, ::50] - hi[:, None]), 0.0)
            nearest = min(nearest, float(np.linalg.norm(gap, axis=2).min()))
    assert nearest < body.overshoot + h  # the bone reaches near the end face


def test_straight_arc_and_negative_bending():
    pts = arc_points(np.array([0.0, -0.005]), np.array([0.03, 0.03]), np.linspace(0, 1, 5))
    assert np.allclose(pts[0, :, 0], 0.0) and np.allclose(pts[0, :, 2], np.linspace(0, 0.03, 5))
    assert np.all(pts[1, 1:, 0] < 0.0) and np.allclose(pts[1, -1], [-0.005, 0.0, 0.03])
    alpha = math.atan2(0.005, 0.03)
    assert np.linalg.norm(np.diff(pts[1], axis=0), axis=1).sum() == pytest.approx(
        math.hypot(0.005, 0.03) * alpha / math.sin(alpha), rel=1e-3)


def test_bad_body_inputs():
    sdm = SDMModel.default()
    with pytest.raises(InputError, match="radius"):
        BodyModel(sdm, float("nan"))
    with pytest.raises(InputError, match="longer than its diameter"):
        BodyModel(sdm, 0.02)
    with pytest.raises(InputError, match="end_overshoot"):
        BodyModel(sdm, 3e-3, end_overshoot=0.0)
