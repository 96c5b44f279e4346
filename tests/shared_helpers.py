"""Helpers that several test files share: a lesion of balls on a hole's grid, and the
three.js skip mark of the viewer tests."""

from __future__ import annotations

import numpy as np
import pytest

from rcmsnake.planning.lesion import Lesion
from rcmsnake.viz.jsassets import AssetError, three_sources


def ball_lesion(hole, spheres, h=1e-3, pad=2, name="balls") -> Lesion:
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
    return Lesion(inside.reshape(shape), affine, name)


def _three_missing() -> str | None:
    try:
        three_sources(fetch=False)
    except AssetError as err:
        return str(err)
    return None


THREE_MISSING = _three_missing()
needs_three = pytest.mark.skipif(
    THREE_MISSING is not None,
    reason=f"three.js is not cached, run 'python -m rcmsnake.viz.jsassets' once: {THREE_MISSING}")
