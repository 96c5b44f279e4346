"""Lesion meshes (STL, OBJ, PLY) -> voxel grids: the mesh reader of
:func:`~rcmsnake.planning.lesion.load_lesion` (needs ``trimesh``, the ``[mesh]`` extra).

A mesh that is not watertight, or whose faces are not consistently oriented, is refused. It
is voxelised on a grid aligned with the hole frame: a voxel is inside when its centre is, by
the winding number of the surface along the grid's z columns (exact for voxel centres, not a
surface rasterisation).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError, RcmSnakeError
from .lesion import Lesion, _check_extent, _checked, _grid_count, _Read

__all__ = ["load_mesh"]

_PAIR_CHUNK = 1 << 22  # triangle x column pairs tested at once while voxelising


def _import_trimesh() -> Any:
    try:
        import trimesh
    except ImportError as err:
        raise RcmSnakeError(
            f"reading lesion meshes needs trimesh ({err}); install it with: pip install 'rcmsnake[mesh]', "
            "or give the lesion as a voxel mask (.npz)"
        ) from err
    return trimesh


def load_mesh(read: _Read) -> Lesion:
    """A closed lesion mesh (STL, OBJ, PLY; mm) voxelised on a grid aligned with the hole frame."""
    p, frame, hole, voxel, margin = read.path, read.frame, read.hole, read.voxel, read.margin
    if read.label:
        raise DataFileError(f"{p}: a mesh has no labels: --label (lesion.label) is for voxel label maps")
    trimesh = _import_trimesh()
    try:
        # process=False: check the raw numbers first, then merge the vertices ourselves.
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as err:  # noqa: BLE001  (trimesh raises many types for a bad file)
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DataFileError(f"{p}: cannot read the lesion mesh: {detail}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataFileError(f"{p}: the lesion mesh holds no triangles")
    vertices = np.asarray(mesh.vertices, dtype=float)
    if not np.all(np.isfinite(vertices)):
        raise DataFileError(f"{p}: the lesion mesh has non-finite (NaN or inf) vertex coordinates")
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise DataFileError(f"{p}: the lesion mesh has only degenerate triangles")
    if not mesh.is_watertight:
        raise DataFileError(
            f"{p}: the lesion mesh is not watertight (it has open edges or edges shared by more "
            "than two faces); close the surface before reading it as a volume"
        )
    if not mesh.is_winding_consistent:
        raise DataFileError(f"{p}: the lesion mesh's faces are not consistently oriented; fix the normals")
    v_mm = read.file_to_frame(np.asarray(mesh.vertices, dtype=float))
    _check_extent(p, v_mm.max(axis=0) - v_mm.min(axis=0))
    v_m = v_mm * 1e-3
    v_world = hole.to_world(v_m) if frame == "hole" else v_m
    v_hole = hole.to_hole(v_world)
    faces = np.asarray(mesh.faces, dtype=np.intp)
    mask, lower = _voxelise(v_hole, faces, voxel, margin, p)
    affine = np.eye(4)
    affine[:3, :3] = hole.rotation * voxel
    affine[:3, 3] = hole.to_world(lower)
    world_mesh = trimesh.Trimesh(vertices=v_world, faces=faces, process=False)
    return _checked(Lesion(mask, affine, str(p), world_mesh, read.recorded_frame), p,
                    f"at {voxel * 1e3:g} mm voxels")


def _voxelise(v: np.ndarray, faces: np.ndarray, h: float, margin: float,
              p: Path) -> tuple[np.ndarray, np.ndarray]:
    """Inside voxels of a closed, consistently oriented triangle mesh ``v[faces]`` [m].

    Voxel centres lie at ``(n + 1/2) h`` on each axis, so voxel faces fall on multiples
    of ``h``. A centre is inside when the surface's winding number there is non-zero,
    counted along the z column through it: each triangle whose xy projection contains
    the column adds its orientation (the sign of its normal's z) at the height where the
    column meets it. A column through a shared edge or vertex is counted by exactly one
    triangle: ties in the edge tests are broken as if the column were moved by an
    infinitesimal step along +y (then -x), the same for every triangle.

    Returns:
        (mask (nx, ny, nz) bool, hole-frame position [m] of voxel (0, 0, 0)).
    """
    pad = math.ceil(margin / h - 1e-6)  # a margin of whole voxels, up to round-off
    lo = np.ceil(v.min(axis=0) / h - 0.5).astype(np.int64) - pad
    hi = np.floor(v.max(axis=0) / h - 0.5).astype(np.int64) + pad
    shape = np.maximum(hi - lo + 1, 1)
    _grid_count(int(np.prod(shape)), p, f"at {h * 1e3:g} mm voxels")
    nx, ny, nz = (int(s) for s in shape)
    grid_lo = (lo + 0.5) * h  # centre of voxel (0, 0, 0)
    # Work in voxel units, centres at integers: exact grid coordinates.
    u = v / h - (lo + 0.5)
    tri = u[faces]  # (T, 3 vertices, 3)
    ax, ay = tri[:, 0, 0], tri[:, 0, 1]
    bx, by = tri[:, 1, 0], tri[:, 1, 1]
    cx, cy = tri[:, 2, 0], tri[:, 2, 1]
    area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    keep = area2 != 0.0  # a face seen edge-on contains no column
    tri, area2 = tri[keep], area2[keep]
    xy = tri[:, :, :2]
    i0 = np.clip(np.ceil(xy[:, :, 0].min(axis=1)), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor(xy[:, :, 0].max(axis=1)), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil(xy[:, :, 1].min(axis=1)), 0, ny).astype(np.int64)
    j1 = np.clip(np.floor(xy[:, :, 1].max(axis=1)), -1, ny - 1).astype(np.int64)
    ni = np.maximum(i1 - i0 + 1, 0)
    nj = np.maximum(j1 - j0 + 1, 0)
    counts = ni * nj
    winding = np.zeros((nx, ny, nz + 1), dtype=np.int16)
    # Chunks of triangles with a bounded number of (triangle, column) pairs.
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        base = ends[start - 1] if start else 0
        stop = int(np.searchsorted(ends, base + _PAIR_CHUNK, side="right"))
        stop = max(stop, start + 1)
        sl = slice(start, stop)
        c = counts[sl]
        t = np.repeat(np.arange(start, stop), c)
        if len(t):
            offs = np.arange(len(t)) - np.repeat(np.cumsum(c) - c, c)
            njt = nj[t]
            ci = i0[t] + offs // njt
            cj = j0[t] + offs % njt
            _add_crossings(winding, tri[t], area2[t], ci.astype(float), cj.astype(float),
                           ci, cj, nz)
        start = stop
    inside = np.cumsum(winding, axis=2, dtype=np.int32)[:, :, :nz] != 0
    return inside, grid_lo


def _add_crossings(winding: np.ndarray, tri: np.ndarray, area2: np.ndarray, px: np.ndarray,
                   py: np.ndarray, ci: np.ndarray, cj: np.ndarray, nz: int) -> None:
    """Add the crossings of the columns (px, py) with their triangles to ``winding``."""
    orient = np.sign(area2)
    inside = np.ones(len(px), dtype=bool)
    lam = []
    for a, b in ((1, 2), (2, 0), (0, 1)):  # edge opposite vertex 0, 1, 2
        p_, q_ = tri[:, a, :2], tri[:, b, :2]
        # Canonical direction (lexicographic), so a shared edge is evaluated identically.
        swap = (q_[:, 0] < p_[:, 0]) | ((q_[:, 0] == p_[:, 0]) & (q_[:, 1] < p_[:, 1]))
        s = np.where(swap, -1.0, 1.0)
        P = np.where(swap[:, None], q_, p_)
        Q = np.where(swap[:, None], p_, q_)
        e = (Q[:, 0] - P[:, 0]) * (py - P[:, 1]) - (Q[:, 1] - P[:, 1]) * (px - P[:, 0])
        side = s * orient  # the triangle lies where side * e > 0
        # Tie (e == 0): the column moved by +y then -x lands on the e > 0 side of the
        # canonical edge, P -> Q pointing to +x (or +y when vertical).
        inside &= (side * e > 0) | ((e == 0) & (side > 0))
        lam.append(s * e)
    if not inside.any():
        return
    w = np.stack(lam, axis=1)[inside] / area2[inside, None]  # barycentric weights
    z = np.einsum("nk,nk->n", w, tri[inside, :, 2])
    k = np.clip(np.ceil(z), 0, nz).astype(np.intp)  # first centre at or above the crossing
    # An upward ray enters through a face whose normal points down (orient < 0).
    np.add.at(winding, (ci[inside], cj[inside], k), (-orient[inside]).astype(np.int16))
