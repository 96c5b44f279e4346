"""Helpers that several test files (and benchmarks) share: a lesion of balls on a hole's grid,
a ball lesion and a path written as files, and the three.js skip mark of the viewer tests."""

from __future__ import annotations

import math
from pathlib import Path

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


def write_ball(path: Path, radius: float = 20.0, centre=(0.0, 0.0, 65.0), h: float = 0.5,
               origin_shift: float = 0.0) -> Path:
    """A ball lesion (0/1 mask, hole frame, ``h`` mm voxels) as an .npz."""
    n = int(np.ceil(2 * radius / h)) + 3
    o = np.array(centre) - h * (n - 1) / 2 + origin_shift
    idx = np.indices((n, n, n)).reshape(3, -1).T
    mask = (np.linalg.norm(o + idx * h - np.array(centre), axis=1) <= radius).reshape(n, n, n)
    aff = np.eye(4)
    aff[:3, :3] *= h
    aff[:3, 3] = o
    np.savez(path, mask=mask, affine=aff, frame="hole")
    return path


def write_path(path: Path, points_mm) -> Path:
    """A path CSV of points [mm] in the hole frame."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("# frame = hole\nx_mm,y_mm,z_mm\n")
        for p in points_mm:
            fh.write(",".join(f"{v:g}" for v in p) + "\n")
    return path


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


def tube_points(axis_pts: np.ndarray, tangents: np.ndarray, radius: float, around: int = 16) -> np.ndarray:
    """Points on circles of ``radius`` about each axis point, normal to its tangent (an
    independent tube surface for the tests' own collision checks: no project geometry)."""
    t = tangents / np.linalg.norm(tangents, axis=-1, keepdims=True)
    helper = np.where(np.abs(t[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    n1 = np.cross(t, helper)
    n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = np.cross(t, n1)
    a = 2 * math.pi * np.arange(around) / around
    ring = np.cos(a)[:, None] * n1[..., None, :] + np.sin(a)[:, None] * n2[..., None, :]
    return axis_pts[..., None, :] + radius * ring


def check_left_cause(res, tmp_path) -> None:
    """The result's and lesion.npz's ``left_cause``: every lesion voxel left has the cause
    whose volume ``collision.left`` gives (k: its k-th key), the rest 0."""
    left = res.coverage["collision"]["left"]
    mask = res.lesion.mask
    cause = res.left_cause
    assert cause is not None and cause.shape == mask.shape and cause.dtype == np.int8
    assert np.array_equal(cause > 0, mask & ~np.isfinite(res.removed_at))
    vox_ml = res.lesion.voxel_volume * 1e6
    for k, (key, v) in enumerate(left.items(), start=1):
        assert np.count_nonzero(cause == k) * vox_ml == pytest.approx(v["ml"], rel=1e-12, abs=1e-15), key
    from rcmsnake.outputs.sweeps import write_sweep_lesion_npz

    write_sweep_lesion_npz(tmp_path / "lesion.npz", res)
    with np.load(tmp_path / "lesion.npz") as z:
        assert np.array_equal(z["left_cause"], cause)


def daqp_bounds(G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray):
    """DAQP's bupper, blower for ``G x <= h``, ``lb <= x <= ub`` (its "no bound": 1e30), as
    the "daqp" backend and the compiled step hand them to it."""
    bu = np.concatenate([np.where(np.isfinite(ub), ub, 1e30), h])
    bl = np.concatenate([np.where(np.isfinite(lb), lb, -1e30), np.full(h.shape[0], -1e30)])
    return bu, bl


def screened_bindings() -> list:
    """What :func:`rcmsnake.control.kernel.daqp_solve_rows` can call in this install: DAQP's
    C API (``None``) where it is compiled into the kernel, and daqp's Python binding
    everywhere (an install without a C compiler has only the binding)."""
    import daqp

    from rcmsnake.control import kernel

    return ([None] if kernel.daqp_c_version() else []) + [daqp.solve]
