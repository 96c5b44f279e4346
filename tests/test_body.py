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


def test_samples_are_balls_inside_the_tube_and_the_end_rim(body):
    cables = np.linspace(*body.sdm.cable_range, 9)
    tips = body.sdm.tips(cables)
    pts, clearance = body.samples_from_tips(tips[:, 0], tips[:, 2])
    k = body.balls
    assert pts.shape == (9, k + body.rim_points, 3)
    assert np.all(clearance[:k] == body.radius) and np.all(clearance[k:] == 0.0)
    # Balls spaced at most `spacing` apart, the last one a radius (along the arc) before the tip.
    gaps = np.linalg.norm(np.diff(pts[:, :k], axis=1), axis=2)
    assert gaps.max() <= body.spacing + 1e-12
    arc_left = body.lengths(cables) * 1.0
    back = np.linalg.norm(pts[:, k - 1] - tips, axis=1)
    assert np.all(back <= body.radius + 1e-12) and np.all(back >= 0.9 * body.radius)
    assert np.all(arc_left > body.radius)
    # The rim: a circle of the tube's radius about the tip, normal to the tip's tangent.
    rim = pts[:, k:] - tips[:, None, :]
    assert np.allclose(np.linalg.norm(rim, axis=2), body.radius)
    t = body.bending_angles(cables)
    tangent = np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=1)
    assert np.allclose(np.einsum("nkj,nj->nk", rim, tangent), 0.0, atol=1e-15)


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
