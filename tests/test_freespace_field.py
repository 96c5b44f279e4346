"""F's distance field (planning/freespace.py): exact at the cells' corners, and the
certified field's interpolant never above the exact distance to the voxelised bone."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy import ndimage

from rcmsnake.planning.freespace import InterpolationExcess, _trilinear, certified_field, vertex_distance

HEAVY = int(os.environ.get("RCMSNAKE_HEAVY", "0") or 0)  # > 0: more random bones


def exact_distance(free: np.ndarray, cell: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Brute force: the distance of points (N, 3) (grid frame, corner 0 at the origin) to the
    union of the bone cells as boxes (cells beyond the grid are not counted: the points lie
    well inside)."""
    lo = np.argwhere(~free) * cell
    out = np.full(len(points), np.inf)
    for s in range(0, len(lo), 400):
        q = points[:, None, :] - lo[None, s:s + 400]
        q = np.maximum(np.maximum(-q, q - cell), 0.0)
        out = np.minimum(out, np.sqrt((q * q).sum(-1)).min(1))
    return out


def random_bone(rng: np.random.Generator, shape=(16, 18, 20)) -> np.ndarray:
    smooth = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5 + rng.uniform())
    free = smooth / smooth.std() > rng.uniform(-0.3, 0.3)
    free[:3], free[-3:], free[:, :3], free[:, -3:], free[:, :, :3], free[:, :, -3:] = (False,) * 6
    return free


@pytest.mark.parametrize("cell", [(1.0, 1.0, 1.0), (0.5, 0.7, 1.0)])
def test_the_field_is_exact_at_the_corners_and_the_certified_field_below_the_exact_distance(cell):
    cell = np.asarray(cell)
    rng = np.random.default_rng(5)
    excess = InterpolationExcess.of(cell)
    worst_excess = worst_certified = -np.inf
    for _ in range(3 if not HEAVY else 12):
        free = random_bone(rng)
        assert 0.1 < free.mean() < 0.6  # bone and F both
        f = vertex_distance(free, cell)
        g = certified_field(f, cell, excess)
        # Exact at the corners of free cells (corner v is the lower corner of cell v).
        v = np.argwhere(np.ones(tuple(s - 3 for s in f.shape), dtype=bool)) + 2
        v = v[f[tuple(v.T)] > 0.0][:: 7]
        assert np.allclose(f[tuple(v.T)], exact_distance(free, cell, v * cell), rtol=0.0, atol=1e-12)
        # Anywhere in F: the field's interpolant at most E(d) above the exact distance d, the
        # certified field's never above it; inside bone the certified field is < 0.
        p = rng.uniform(2, np.array(free.shape) - 2, (4000, 3)) * cell
        d = exact_distance(free, cell, p)
        idx = p / cell
        in_f = free[tuple(np.floor(idx).astype(int).T)]
        fi, gi = _trilinear(f, idx), _trilinear(g, idx)
        assert np.all(fi[in_f] - d[in_f] <= excess(d[in_f]) + 1e-12)
        assert np.all(gi[in_f] <= d[in_f] + 1e-12)
        assert np.all(gi[~in_f] < 0.0)
        worst_excess = max(worst_excess, float(np.max((fi - d)[in_f])))
        worst_certified = max(worst_certified, float(np.max((gi - d)[in_f])))
    # Not vacuous: the interpolant does overestimate, by up to ~a quarter cell, and the
    # certified field comes within 0.05 cell of the exact distance somewhere.
    assert 0.1 * cell.max() < worst_excess <= excess(np.zeros(1))[0]
    assert worst_certified > -0.05 * cell.max()


def test_the_excess_is_one_cells_and_shrinks_with_the_distance():
    """E(D) for cubic cells: 0.26 cell at the wall (a point diagonally off a bone corner at
    its cell's centre: 1.122 cell interpolated against 0.866 exact), decreasing, the convex
    bound far off; and a single bone cell's excess sampled densely never exceeds it."""
    e = InterpolationExcess.of(np.ones(3))
    d = np.array([0.0, 1.0, 2.0, 3.0, 6.0, 18.0, 60.0])
    v = e(d)
    assert v[0] == pytest.approx((3 + 3 * np.sqrt(2) + np.sqrt(3)) / 8 - np.sqrt(3) / 2, abs=0.01)
    assert np.all(np.diff(v) <= 0.0) and v[-1] < 0.01
    free = np.ones((24, 24, 24), dtype=bool)
    free[11, 11, 11] = False  # one bone cell
    f = vertex_distance(free, np.ones(3))
    rng = np.random.default_rng(2)
    p = rng.uniform(4, 20, (20000, 3))
    exact = exact_distance(free, np.ones(3), p)
    assert np.all(_trilinear(f, p) - exact <= e(exact) + 1e-12)
