"""The lesion's signed distance and the volume a cutter sphere sweeps along a tip path.

This module's one job is measuring: :class:`LesionField` (the signed distance to the
lesion's skin on its voxel grid) and :func:`swept_volume`, which measures both a plan's
share and, after a run, the plant's true tip's share with the same code.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar
from . import sweep_kernel
from .paths import rotate_points

__all__ = ["LesionField", "cuttable_voxels", "swept_volume"]


class LesionField:
    """The lesion's signed distance [m] (> 0 inside) anywhere in the world.

    Computed on the voxel grid by Euclidean distance transforms, corrected by half a
    voxel (the boundary lies between an inside and an outside voxel centre), and
    interpolated trilinearly; far outside the grid it is negative.

    Args:
        mask: Boolean voxel mask (I, J, K).
        affine: 4x4 index -> world transform [m] (axes orthogonal).
    """

    def __init__(self, mask: np.ndarray, affine: np.ndarray) -> None:
        from scipy.ndimage import distance_transform_edt

        self.mask = np.asarray(mask, dtype=bool)
        if self.mask.ndim != 3:
            raise InputError(f"a lesion mask must be 3-D, got shape {self.mask.shape}")
        if not self.mask.any():
            raise InputError("the lesion mask is empty")
        self.affine = np.asarray(affine, dtype=float)
        if self.affine.shape != (4, 4) or not np.isfinite(self.affine).all():
            raise InputError("a lesion affine must be a finite 4x4 matrix")
        lin = self.affine[:3, :3]
        self.spacing = np.linalg.norm(lin, axis=0)
        if np.any(self.spacing <= 0):
            raise InputError("a lesion affine must not be singular")
        gram = (lin / self.spacing).T @ (lin / self.spacing)
        if not np.allclose(gram, np.eye(3), atol=1e-6):
            raise InputError("a lesion grid's axes must be orthogonal")
        self.inverse = np.linalg.inv(self.affine)
        if np.ptp(self.spacing) <= 1e-9 * float(self.spacing.max()):  # isotropic: half the edge everywhere
            inside = _inside_distance(self.mask, self.spacing)
            outside = distance_transform_edt(~self.mask, sampling=self.spacing)
            half = 0.5 * float(self.spacing.min())
            self.sdf = np.where(self.mask, inside - half, half - outside)
        else:
            self.sdf = self._anisotropic_sdf()
        self.sdf.setflags(write=False)  # a field is a value, shared (reach and the sweep's plans)
        self.voxel_volume = float(abs(np.linalg.det(lin)))

    def _anisotropic_sdf(self) -> np.ndarray:
        """The signed distance on anisotropic voxels. The skin lies half a voxel from the
        nearest centre across it, measured along the direction to that centre: half the
        smallest edge (the isotropic rule) would put it up to half the slice gap too far out
        along the slice axis (CT: slices 1.25 mm apart, 0.6 mm in-plane), and the cutter
        would cut that much beyond the over-cut tolerance."""
        from scipy.ndimage import distance_transform_edt

        inside, near = distance_transform_edt(self.mask, sampling=self.spacing, return_indices=True)
        sdf = inside - self._half(near)
        outside, near = distance_transform_edt(~self.mask, sampling=self.spacing, return_indices=True)
        return np.where(self.mask, sdf, self._half(near) - outside)

    def _half(self, nearest: np.ndarray) -> np.ndarray:
        """Half a voxel's extent along the direction from each voxel centre to the centre
        ``nearest`` (indices, (3, I, J, K)) across the skin: ``|u * spacing| / 2`` for the
        unit direction ``u`` (metres) to it."""
        grid = np.indices(self.mask.shape)
        step = (nearest - grid).astype(float)  # index offsets (3, I, J, K)
        metric = step * self.spacing[:, None, None, None]
        length = np.sqrt(np.sum(metric * metric, axis=0))
        along = np.sqrt(np.sum((metric * self.spacing[:, None, None, None]) ** 2, axis=0))
        with np.errstate(invalid="ignore", divide="ignore"):
            half = 0.5 * along / length
        # No centre across (an all-inside grid) or the voxel itself: half the smallest edge.
        return np.where(length > 0, half, 0.5 * float(self.spacing.min()))

    @classmethod
    def of(cls, lesion) -> LesionField:
        """The field of a lesion (anything with ``mask`` and ``affine``). Each call computes
        it: a job that needs it twice computes it once and passes the value on (``run_sweep``
        hands its field to ``reach`` and the plans), no cache keyed by the lesion object."""
        return cls(lesion.mask, lesion.affine)

    def fits(self, lesion) -> bool:
        """Whether this is the field of ``lesion``'s grid (its mask and affine)."""
        return (self.mask.shape == lesion.mask.shape and np.array_equal(self.affine, lesion.affine)
                and np.array_equal(self.mask, lesion.mask))

    def index(self, points_world: np.ndarray) -> np.ndarray:
        """Fractional voxel indices (N, 3) of world points."""
        p = np.asarray(points_world, dtype=float).reshape(-1, 3)
        return rotate_points(p, self.inverse[:3, :3]) + self.inverse[:3, 3]

    def centres(self, where: np.ndarray | None = None) -> np.ndarray:
        """World coordinates (N, 3) of the voxel centres (all, or where ``where`` is True)."""
        idx = np.argwhere(np.ones(self.mask.shape, dtype=bool) if where is None else where)
        return rotate_points(idx, self.affine[:3, :3]) + self.affine[:3, 3]

    def distance(self, points_world: np.ndarray) -> np.ndarray:
        """Signed distance [m] at world points (N,) (> 0 inside the lesion)."""
        from scipy.ndimage import map_coordinates

        idx = self.index(points_world)
        far = -float(np.linalg.norm(self.spacing * np.array(self.mask.shape)))
        kernel = sweep_kernel.kernel
        if kernel is not None:  # the same interpolation in C (the same arithmetic, in order)
            out = np.empty(idx.shape[0])
            kernel.trilinear(np.ascontiguousarray(self.sdf, dtype=float), np.ascontiguousarray(idx), out, far)
            return out
        return map_coordinates(self.sdf, idx.T, order=1, mode="constant", cval=far)


def _inside_distance(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """``distance_transform_edt(mask, sampling=spacing)`` on the mask's bounding box grown by
    a voxel (0 elsewhere): an inside voxel's nearest outside voxel lies in that box (the
    box's rim is outside, and clamping any outside voxel into the box brings it no farther
    from a voxel inside), so the distances are the whole grid's."""
    from scipy.ndimage import distance_transform_edt

    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - 1, 0)
    hi = np.minimum(idx.max(axis=0) + 2, mask.shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    out = np.zeros(mask.shape)
    out[box] = distance_transform_edt(mask[box], sampling=spacing)
    return out


# ----------------------------------------------------------------------------- swept volume
def swept_volume(field: LesionField, points_world: object, times: object, radius: float,
                 cutting: object = None) -> np.ndarray:
    """When each voxel centre first came within ``radius`` of a tip path [s] (inf: never).

    The path is the polyline through ``points_world`` (N, 3) at ``times`` (N,). It is
    resampled along its length every quarter voxel (samples on the polyline), runs of 8
    vertices within 2 um of their chord are merged (a tick log), and every piece is tested
    as a capsule (exact distance to the segment; the time is that of first contact along
    it), so no voxel between two samples or two ticks is missed. ``cutting`` (N - 1,)
    bool, if given, says which segments have the cutter on (a transit's do not count);
    default: all.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    ts = np.asarray(times, dtype=float).reshape(-1)
    if pts.shape[0] != ts.shape[0] or pts.shape[0] == 0:
        raise InputError(f"a tip path needs as many times as points, got {pts.shape[0]} and {ts.shape[0]}")
    radius = finite_scalar(radius, "cutter radius", lo=0.0, lo_open=True, unit="m")
    out = np.full(field.mask.shape, np.inf)
    flat = out.reshape(-1)
    if cutting is None:
        runs = [(0, pts.shape[0])]
    else:
        on = np.asarray(cutting, dtype=bool).reshape(-1)
        if on.shape[0] != max(pts.shape[0] - 1, 0):
            raise InputError(f"a tip path of {pts.shape[0]} points needs {pts.shape[0] - 1} cutting flags, "
                             f"got {on.shape[0]}")
        # Runs of consecutive cutting segments: [first point, last point + 1).
        edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
        runs = [(int(a), int(b) + 1) for a, b in zip(edges[0::2], edges[1::2])]
        if not runs:
            return out
    pieces = [_thin(pts[i0:i1], ts[i0:i1]) for i0, i1 in runs]
    kernel = sweep_kernel.kernel
    if kernel is not None:
        # The compiled loop: every piece of the polyline against its capsule's voxels (no
        # resampling needed: each piece is tested exactly).
        a, b, ta, tb = (np.ascontiguousarray(np.concatenate(
            [(p, p, t, t)[k] if p.shape[0] == 1 else (p[:-1], p[1:], t[:-1], t[1:])[k] for p, t in pieces]))
            for k in range(4))
        sp = field.spacing
        kernel.first_contact(out, np.ascontiguousarray(field.index(a) * sp), np.ascontiguousarray(field.index(b) * sp),
                             ta, tb, tuple(float(x) for x in sp), radius)
        return out
    step = 0.25 * float(field.spacing.min())
    parts = []
    for p, t in pieces:
        p, t = _resample_timed(p, t, step)
        parts.append((p, p, t, t) if p.shape[0] == 1 else (p[:-1], p[1:], t[:-1], t[1:]))
    a, b, ta, tb = (np.concatenate([part[k] for part in parts]) for k in range(4))
    # Voxel centres near the path only: the box around it, padded by the radius.
    idx_pts = field.index(np.vstack((a, b)))
    pad = radius / field.spacing + 1.0
    lo = np.maximum(np.floor(idx_pts.min(axis=0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(idx_pts.max(axis=0) + pad).astype(int) + 1, field.mask.shape)
    if np.any(hi <= lo):
        return out
    grid = np.stack(np.meshgrid(*(np.arange(l, h) for l, h in zip(lo, hi)), indexing="ij"), axis=-1)
    grid = grid.reshape(-1, 3)
    centres = grid @ field.affine[:3, :3].T + field.affine[:3, 3]
    tree = cKDTree(centres)
    mid = 0.5 * (a + b)
    half = 0.5 * float(np.max(np.linalg.norm(b - a, axis=1))) if a.shape[0] else 0.0
    linear = np.ravel_multi_index(grid.T, field.mask.shape)
    for s0 in range(0, mid.shape[0], 4096):
        s1 = min(s0 + 4096, mid.shape[0])
        # The (piece, voxel) pairs near each other, in C (no Python list per piece).
        pairs = cKDTree(mid[s0:s1]).sparse_distance_matrix(tree, radius + half + 1e-12, output_type="ndarray")
        if not pairs.shape[0]:
            continue
        seg, vox = pairs["i"].astype(np.int64) + s0, pairs["j"].astype(np.int64)
        p, sa, sb = centres[vox], a[seg], b[seg]
        ab = sb - sa
        den = np.einsum("ij,ij->i", ab, ab)
        raw = np.where(den > 0, np.einsum("ij,ij->i", p - sa, ab) / np.where(den > 0, den, 1.0), 0.0)
        u = np.clip(raw, 0.0, 1.0)
        off = sa + u[:, None] * ab - p
        keep = np.einsum("ij,ij->i", off, off) <= radius * radius
        if keep.any():
            # First contact along the piece: where its line first comes within the radius.
            raw, den, seg = raw[keep], den[keep], seg[keep]
            line = sa[keep] + raw[:, None] * ab[keep] - p[keep]
            back = np.sqrt(np.maximum(radius * radius - np.einsum("ij,ij->i", line, line), 0.0)
                           / np.where(den > 0, den, 1.0))
            first = np.clip(np.where(den > 0, raw - back, 0.0), 0.0, 1.0)
            np.minimum.at(flat, linear[vox[keep]], ta[seg] + first * (tb[seg] - ta[seg]))
    return out


def _thin(pts: np.ndarray, ts: np.ndarray, block: int = 8, tol: float = 2e-6
          ) -> tuple[np.ndarray, np.ndarray]:
    """The polyline without the vertices inside each run of ``block`` whose vertices all
    lie within ``tol`` [m] of the run's chord (a tick log: ticks tens of um apart on
    smooth motion; the swept set moves by at most ``tol``)."""
    n = pts.shape[0]
    if n <= 2 * block:
        return pts, ts
    m = (n - 1) // block
    a, b = pts[0:m * block:block], pts[block:m * block + 1:block]  # the chords' ends (m, 3)
    idx = np.arange(1, m * block)
    inner = idx % block != 0
    idx = idx[inner]
    j = (idx - 1) // block  # the chord of each inner vertex
    ab = b[j] - a[j]
    u = np.clip(np.einsum("ij,ij->i", pts[idx] - a[j], ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30),
                0.0, 1.0)
    dev = np.linalg.norm(a[j] + u[:, None] * ab - pts[idx], axis=1)
    bent = np.zeros(m, dtype=bool)
    np.logical_or.at(bent, j, dev > tol)
    keep = np.ones(n, dtype=bool)
    keep[idx[~bent[j]]] = False
    return pts[keep], ts[keep]


def _resample_timed(pts: np.ndarray, ts: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the polyline every ``step`` of arc length (and its vertices where the
    path is already denser), with times interpolated."""
    if pts.shape[0] < 2:
        return pts, ts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    if cum[-1] == 0.0:
        return pts[:1], ts[:1]
    n = max(2, int(math.ceil(cum[-1] / step)) + 1)
    # The vertices too: the resampled polyline is the same polyline, corners included.
    s = np.union1d(np.linspace(0.0, cum[-1], n), cum)
    out = np.column_stack([np.interp(s, cum, pts[:, k]) for k in range(3)])
    return out, np.interp(s, cum, ts)



def cuttable_voxels(field: LesionField, reachable: Callable[[np.ndarray], np.ndarray], radius: float,
                    tolerance: float, where: np.ndarray | None = None) -> np.ndarray:
    """The lesion voxels a cutter sphere of ``radius`` can cut while never cutting more than
    ``tolerance`` outside the lesion: within ``radius`` of a cutter centre at least ``radius -
    tolerance`` inside the lesion that the tip can reach (``reachable``: world points (N, 3)
    -> bool (N,)). Grid shape, bool.

    The centres are the voxel centres, and, where the reach boundary crosses that set,
    points a quarter voxel apart in the voxels beside it: the set reaches up to a voxel past
    its last voxel centre there, and the cutter a full radius beyond it (the voxel centres
    alone count a lesion lying along the reach boundary 3-5 % low, below what a plan cuts).

    ``where`` (grid shape, bool), if given: only those voxels are decided (the others are
    False), on the box of the grid around them, and the reach is asked only about centres
    within ``radius`` + 3 voxels of them: a voxel's verdict depends on the admissible
    centres within ``radius`` + a voxel of it and on their neighbours' (the ``excess``
    below), all inside that zone (the same verdicts as the whole grid's).

    Either way the work is done on a box of the grid: around ``where``, or around the
    centres deep enough in the lesion (no voxel farther than ``radius`` + 3 voxels from
    those can be cut)."""
    out = np.zeros(field.mask.shape, dtype=bool)
    if where is not None:
        where = np.asarray(where, dtype=bool)
        if where.shape != field.mask.shape:
            raise InputError(f"where must have the grid's shape {field.mask.shape}, got {where.shape}")
        where = where & field.mask
        around = where
    else:
        around = field.sdf >= radius - tolerance
    if not around.any():
        return out
    idx = np.argwhere(around)
    pad = int(math.ceil((radius + 3.0 * float(field.spacing.max())) / float(field.spacing.min()))) + 2
    lo = np.maximum(idx.min(axis=0) - pad, 0)
    hi = np.minimum(idx.max(axis=0) + pad + 1, field.mask.shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    out[box] = _cuttable(_Box(field, lo, box), reachable, radius, tolerance,
                         None if where is None else where[box])
    return out


class _Box:
    """A box of a field's grid (voxels ``lo`` on): its mask and signed distance cut to the
    box; voxel centres and distances the field's own (the same values)."""

    def __init__(self, field: LesionField, lo: np.ndarray, box: tuple[slice, ...]) -> None:
        self.field, self.lo = field, lo
        self.mask, self.sdf = field.mask[box], field.sdf[box]
        self.spacing, self.affine = field.spacing, field.affine

    def centres(self, where: np.ndarray) -> np.ndarray:
        idx = np.argwhere(where) + self.lo
        return rotate_points(idx, self.affine[:3, :3]) + self.affine[:3, 3]

    def distance(self, points_world: np.ndarray) -> np.ndarray:
        return self.field.distance(points_world)


def _cuttable(field: LesionField | _Box, reachable: Callable[[np.ndarray], np.ndarray], radius: float,
              tolerance: float, where: np.ndarray | None) -> np.ndarray:
    """:func:`cuttable_voxels` on a grid or a box of it (``where``: bool, the box's shape)."""
    from scipy.ndimage import binary_dilation, distance_transform_edt
    from scipy.spatial import cKDTree

    bound = radius - tolerance
    lesion_ok = field.sdf >= bound
    if where is None:
        adm = lesion_ok.copy()
    else:
        # Centres outside the zone are taken as refused by the reach: no verdict in `where`
        # depends on them (their "beyond" marks reach only voxels too far to matter).
        zone = distance_transform_edt(~where, sampling=field.spacing) <= radius + 3.0 * float(field.spacing.max())
        adm = lesion_ok & zone
    if adm.any():
        idx = np.argwhere(adm)
        ok = np.asarray(reachable(field.centres(adm)), dtype=bool)
        adm[tuple(idx[~ok].T)] = False
    out = np.zeros(field.mask.shape, dtype=bool)
    if adm.any():
        dist, nearest = distance_transform_edt(~adm, sampling=field.spacing, return_indices=True)
        # An admissible centre c with sdf(c) = radius - tolerance + e has every point within e
        # of it admissible too (the signed distance is 1-Lipschitz): the set reaches about e
        # beyond the voxel centres (up to a voxel), which the voxel centres alone would miss.
        # Not next to a centre the reach refuses: there the reach may bound that ball (the
        # sub-grid below stands for it).
        excess = np.clip(field.sdf - bound, 0.0, float(field.spacing.min()))
        beyond = lesion_ok & ~adm
        if beyond.any():
            excess[binary_dilation(beyond, np.ones((3, 3, 3), dtype=bool))] = 0.0
        out = field.mask & (dist <= radius + excess[tuple(nearest)] + 1e-12)
    if where is not None:
        out &= where
    rest = field.mask & ~out if where is None else where & ~out
    if rest.any():
        # Sub-grid centres only where they can add a voxel: near one the centres left out.
        fine = _reach_edge_centres(field, reachable, lesion_ok, adm, bound, near=rest, radius=radius)
        if fine.shape[0]:
            d = cKDTree(fine).query(field.centres(rest), distance_upper_bound=radius + 1e-12)[0]
            out[tuple(np.argwhere(rest)[np.isfinite(d)].T)] = True
    return out


def _reach_edge_centres(field: LesionField | _Box, reachable: Callable[[np.ndarray], np.ndarray],
                        lesion_ok: np.ndarray, adm: np.ndarray, bound: float,
                        near: np.ndarray | None = None, radius: float = 0.0) -> np.ndarray:
    """Admissible cutter centres (world, (N, 3)) on a sub-grid a quarter of the smallest voxel
    edge apart, in the voxels next to both an admissible centre and a centre the lesion
    admits but the reach does not (where the reach boundary crosses the set).

    ``near`` (grid shape, bool), if given: only the voxels with a ``near`` voxel centre
    within ``radius`` of one of their sub-grid points (the others' points cannot cut one of
    those voxels; the reach, the costly test, is not asked about them)."""
    from scipy.ndimage import binary_dilation
    from scipy.spatial import cKDTree

    beyond = lesion_ok & ~adm
    if not beyond.any() or not adm.any():
        return np.zeros((0, 3))
    cube = np.ones((3, 3, 3), dtype=bool)
    h = float(field.spacing.max())
    edge = binary_dilation(adm, cube) & binary_dilation(beyond, cube) & (field.sdf >= bound - h)
    if not edge.any():
        return np.zeros((0, 3))
    step = 0.25 * float(field.spacing.min())
    k = np.maximum(2, np.ceil(field.spacing / step - 1e-9)).astype(int)
    axes = [((np.arange(n) + 0.5) / n - 0.5) for n in k]
    sub = np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T  # in voxel units
    offsets = (sub @ field.affine[:3, :3].T)  # to world offsets
    centres = field.centres(edge)
    if near is not None:
        # A sub-grid point within radius of a near centre puts its voxel's centre within
        # radius + the largest offset of it (the triangle inequality).
        reach_ = radius + float(np.linalg.norm(offsets, axis=1).max()) + 1e-9
        d = cKDTree(field.centres(near)).query(centres, distance_upper_bound=reach_)[0] \
            if near.any() else np.full(centres.shape[0], np.inf)
        centres = centres[np.isfinite(d)]
    pts = (centres[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    pts = pts[field.distance(pts) >= bound]
    if pts.shape[0] == 0:
        return pts
    return pts[np.asarray(reachable(pts), dtype=bool)]
