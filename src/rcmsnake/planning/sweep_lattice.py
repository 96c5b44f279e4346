"""The sweep's pattern: where the cutter centre may go, and the lanes.

This module's one job is the lattice of a sweep (see :mod:`.sweep` for the design): the
admissible set (:class:`Admissible`) and, per connected component of it
(:mod:`.sweep_components`), the layers with their rings and contours
(:func:`component_layers`), including the extra levels that cover the skin and the
layers a component thinner than the spacing needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import RcmSnakeError
from . import sweep_kernel
from .paths import HoleFrame
from .sweep_field import LesionField
from .throughhole import ThroughHoleModel

if TYPE_CHECKING:  # pragma: no cover
    from .sweep_components import Components

_SAMPLE = 2.5e-4  # [m] spacing of the samples that test lanes and links
_LEVEL = 2e-5  # [m] contours are taken this far inside the admissible set's boundary
_REACH_DZ = 1e-5  # [m] outer-face contour levels are refined down to this depth apart
_FACE_DZ = 1e-4  # [m] the step that tells the tip set's outer faces from its near face

KIND_LANE, KIND_CONTOUR, KIND_LINK, KIND_TRANSIT = 0, 1, 2, 3
KIND_NAMES = ("lane", "contour", "link", "transit")


@dataclass
class _Piece:
    points: np.ndarray  # hole frame (M, 3)
    closed: bool
    kind: int
    axial: bool = False  # a dab on the hole axis: placed at the azimuth it is reached from


class MarginTable:
    """``model.reach_margin`` tabulated on the meridian half-plane.

    The reach (with the plan's margins) is a solid of revolution about the hole axis, so
    its margin depends on the distance from the axis and the depth only: it is tabulated
    on a grid ``cell`` apart over the given box and interpolated bilinearly. Where the
    interpolated value lies within ``3 cell`` of 0 (the margin is Lipschitz with a
    constant below 2, so the sign could be wrong there), and outside the box, the exact
    value is computed: the sign, what the planner uses, is the model's own.
    """

    def __init__(self, model: ThroughHoleModel, rho_max: float, z_lo: float, z_hi: float,
                 cell: float = 1.5e-4, where: np.ndarray | None = None) -> None:
        # At most ~2 million nodes (a huge grid gets a coarser table, the same signs).
        cell = max(cell, math.sqrt(max(rho_max, cell) * max(z_hi - z_lo, cell) / 2e6))
        self.model, self.cell, self.band = model, cell, 3.0 * cell
        self.z0 = z_lo
        self.nr = int(math.ceil(rho_max / cell)) + 2
        self.nz = int(math.ceil((z_hi - z_lo) / cell)) + 2
        rr, zz = np.meshgrid(cell * np.arange(self.nr), z_lo + cell * np.arange(self.nz), indexing="ij")
        nodes = np.column_stack((rr.ravel(), np.zeros(rr.size), zz.ravel()))
        self.table = np.full(rr.size, np.nan)  # NaN: not tabulated, computed when asked
        if where is None:
            self.table[:] = model.reach_margin(nodes)
        else:  # only the cells of the (rho, z) footprint given (points, hole frame), grown by 2 mm
            from scipy.ndimage import binary_dilation

            w = np.asarray(where, dtype=float).reshape(-1, 3)
            fi = np.clip((np.hypot(w[:, 0], w[:, 1]) / cell).astype(np.intp), 0, self.nr - 1)
            fj = np.clip(((w[:, 2] - z_lo) / cell).astype(np.intp), 0, self.nz - 1)
            foot = np.zeros((self.nr, self.nz), dtype=bool)
            foot[fi, fj] = True
            grow = int(math.ceil(2e-3 / cell))
            foot = binary_dilation(foot, np.ones((3, 3), dtype=bool), iterations=grow).ravel()
            self.table[foot] = model.reach_margin(nodes[foot])
        self.table = self.table.reshape(self.nr, self.nz)

    def __call__(self, points_hole: np.ndarray) -> np.ndarray:
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        kernel = sweep_kernel.kernel
        if kernel is not None:  # the same interpolation in C
            p = np.ascontiguousarray(p)
            out = np.empty(p.shape[0])
            flags = np.empty(p.shape[0])
            kernel.margin_table(self.table, p, self.cell, self.z0, self.band, out, flags)
            exact = flags != 0.0
            if exact.any():
                out[exact] = self.model.reach_margin(p[exact])
            return out
        fi = np.hypot(p[:, 0], p[:, 1]) / self.cell
        fj = (p[:, 2] - self.z0) / self.cell
        inside = (fi < self.nr - 1) & (fj >= 0) & (fj < self.nz - 1)
        out = np.empty(p.shape[0])
        i = fi[inside].astype(np.intp)
        j = fj[inside].astype(np.intp)
        u, v = fi[inside] - i, fj[inside] - j
        t = self.table
        out[inside] = ((1 - u) * (1 - v) * t[i, j] + u * (1 - v) * t[i + 1, j] + (1 - u) * v * t[i, j + 1]
                       + u * v * t[i + 1, j + 1])
        exact = ~inside
        exact[inside] = ~(np.abs(out[inside]) >= self.band)  # NaN (not tabulated) too
        if exact.any():
            out[exact] = self.model.reach_margin(p[exact])
        return out


class Admissible:
    """Where the cutter centre may go (hole frame): g(p) >= 0."""

    def __init__(self, field: LesionField, model: ThroughHoleModel, hole: HoleFrame, inner: float,
                 axis_clearance: float, bound: float | None = None) -> None:
        self.field, self.model, self.hole = field, model, hole
        self.inner = inner  # required signed distance to the lesion boundary [m]
        # The over-cut bound itself (r - tolerance; inner less the plan's margin): the
        # cuttable set's, which the lanes added by sweep_cover may reach.
        self.bound = inner if bound is None else bound
        self.axis_clearance = axis_clearance
        # The reach margin, tabulated over the lesion's grid (in the hole frame).
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * \
            (np.array(field.mask.shape) - 1)
        box = hole.to_hole(corners @ field.affine[:3, :3].T + field.affine[:3, 3])
        self.reach = MarginTable(model, float(np.max(np.hypot(box[:, 0], box[:, 1]))) + 1e-3,
                                 float(box[:, 2].min()) - 1e-3, float(box[:, 2].max()) + 1e-3,
                                 where=hole.to_hole(field.centres(field.mask)))

    def lesion_margin(self, p: np.ndarray) -> np.ndarray:
        return self.field.distance(self.hole.to_world(p)) - self.inner

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        return np.minimum(self.lesion_margin(p), self.reach(p))

    def clear(self, p: np.ndarray) -> np.ndarray:
        """g, and minus infinity within the axis clearance (links and contours)."""
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        g = self(p)
        return np.where(np.hypot(p[:, 0], p[:, 1]) >= self.axis_clearance, g, -np.inf)



def _extreme(sampler: _ComponentSampler, z_in: float, reach: float) -> float:
    """The depth between ``z_in`` (admissible somewhere) and ``z_in + reach`` where the
    admissible set ends, by bisection (to 1/64 of ``reach``)."""
    inside, outside = z_in, z_in + reach
    if (sampler.values(outside) >= _LEVEL).any():
        return outside
    if not (sampler.values(inside) >= _LEVEL).any():
        return inside
    for _ in range(6):
        mid = 0.5 * (inside + outside)
        if (sampler.values(mid) >= _LEVEL).any():
            inside = mid
        else:
            outside = mid
    return inside


def _layers(z: np.ndarray, spacing: float) -> np.ndarray:
    """Depths of the layers: the admissible set's shallowest and deepest, and evenly
    between at most ``spacing`` apart."""
    lo, hi = float(z.min()), float(z.max())
    if hi - lo < 1e-9:
        return np.array([lo])
    n = int(math.ceil((hi - lo) / spacing - 1e-9)) + 1
    return np.linspace(lo, hi, n)


class _LayerSampler:
    """g on a grid in a layer (a plane normal to the hole axis), computed once per depth.
    The reach margin is evaluated only near the lesion's admissible part; elsewhere the
    lesion margin (negative there) stands for g."""

    def __init__(self, g: Admissible, lo: np.ndarray, hi: np.ndarray, step: float) -> None:
        self.g = g
        self.xs = np.arange(lo[0], hi[0] + step, step)
        self.ys = np.arange(lo[1], hi[1] + step, step)
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="xy")
        self._xy = np.column_stack((gx.ravel(), gy.ravel()))
        self.shape = gx.shape
        self.step = step
        self._cache: dict[float | tuple[str, float], np.ndarray] = {}  # g by z, labels by ("labels", z)

    def values(self, z: float) -> np.ndarray:
        if z not in self._cache:
            pts = np.column_stack((self._xy, np.full(self._xy.shape[0], z)))
            out = self.g.lesion_margin(pts)
            near = out >= -3 * self.step
            if near.any():
                out[near] = np.minimum(out[near], self.g.reach(pts[near]))
            self._cache[z] = out.reshape(self.shape)
        return self._cache[z]

    def at(self, z: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _bilinear(self.values(z), self.xs, self.ys, x, y)

    def labels(self, z: float, parts: Components) -> np.ndarray:
        """The component of the layer's grid points where g > -4 step (0 there when none is
        near, and 0 elsewhere): a component's sampler keeps g where the label is its own
        and caps it at -4 step elsewhere, which changes nothing where g is that low."""
        key = ("labels", z)
        if key not in self._cache:
            near = self.values(z).ravel() > -4 * self.step
            out = np.zeros(self._xy.shape[0], dtype=parts.near.dtype)
            if near.any():
                pts = np.column_stack((self._xy[near], np.full(int(np.count_nonzero(near)), z)))
                out[near] = parts.label_at(self.g.hole.to_world(pts))
            self._cache[key] = out.reshape(self.shape)
        return self._cache[key]


class _ComponentSampler:
    """A :class:`_LayerSampler` restricted to one component: g elsewhere is negative."""

    def __init__(self, base: _LayerSampler, parts: Components, label: int) -> None:
        self.base, self.parts, self.label = base, parts, label
        self.xs, self.ys, self.step, self.shape = base.xs, base.ys, base.step, base.shape
        self._cache: dict[float, np.ndarray] = {}

    def values(self, z: float) -> np.ndarray:
        if z not in self._cache:
            v = self.base.values(z)
            self._cache[z] = np.where(self.base.labels(z, self.parts) == self.label, v,
                                      np.minimum(v, -4 * self.step))
        return self._cache[z]

    def at(self, z: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _bilinear(self.values(z), self.xs, self.ys, x, y)

    def g(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        ok = self.parts.label_at(self.base.g.hole.to_world(p)) == self.label
        return np.where(ok, self.base.g(p), -np.inf)


def component_layers(base: _LayerSampler, parts: Components, label: int, hole: HoleFrame, *, a: float,
                     clearance: float, skin: float, far: float | None = None,
                     reach_gap: float | None = None) -> list[list[_Piece]]:
    """The layers of one component, shallow to deep, each a list of pieces (rings about
    the hole axis and contours). Layers ``a sqrt(3) / 2`` apart from the component's
    shallowest to its deepest depth; between two levels with no contour at all (a
    component thinner than the spacing, or a gap) a full layer is added; where
    neighbouring contours lie farther apart than ``skin`` allows, contour levels; where the
    level between bulges out beyond ``far`` (default half the largest gap) of both, its far
    parts.

    ``reach_gap``: the largest gap along the stretches of contour where the reach, not the
    lesion, bounds the set (default ``skin``). Beyond the lesion's skin the cutter may cut
    only the tolerance, so contours there may lie ``skin`` apart; beyond the reach boundary
    it cuts a full radius, and contours ``s`` apart leave a scallop ``r - sqrt(r^2 - s^2 / 4)``
    deep between them (0.6 mm at the skin's 2.9 mm). So those stretches get contour levels
    of their own, ``reach_gap`` apart (only their far parts are kept): boundary-following
    passes along the reach boundary."""
    sampler = _ComponentSampler(base, parts, label)
    reach_gap = skin if reach_gap is None else min(reach_gap, skin)
    vox = parts.voxels_hole(label, hole)
    h = float(parts.field.spacing.max())
    lateral = float(np.max(np.hypot(vox[:, 0], vox[:, 1]))) + a
    b = a * math.sqrt(3.0) / 2.0
    z_lo = _extreme(sampler, float(vox[:, 2].min()), -1.5 * h)
    z_hi = _extreme(sampler, float(vox[:, 2].max()), 1.5 * h)
    layers = _layers(np.array([z_lo, z_hi]), b)
    pieces: dict[float, list[_Piece]] = {}
    contours: dict[float, list[_Piece]] = {}
    for k, z in enumerate(layers):
        contours[float(z)] = _contours(sampler, float(z), clearance)
        offset = 0.25 if k % 2 == 0 else 0.75
        pieces[float(z)] = _rings(sampler, float(z), a, offset, lateral) + contours[float(z)]
    gap_max = max(1.02 * b, skin)
    bounded: dict[float, list[np.ndarray]] = {}  # per contour piece: its points the reach bounds

    def by_reach(z: float) -> list[np.ndarray]:
        if z not in bounded:
            bounded[z] = [_reach_bounded(base.g, p.points) for p in contours[z]]
        return bounded[z]

    faced: dict[float, list[np.ndarray]] = {}  # ... of those, the points on an outer face

    def by_outer_face(z: float) -> list[np.ndarray]:
        if z not in faced:  # a level is one pair's upper and the next one's lower
            faced[z] = [m & outer_face(base.g, p.points) for m, p in zip(by_reach(z), contours[z])]
        return faced[z]

    todo = list(zip(layers[:-1], layers[1:]))
    while todo:
        z0, z1 = (float(z) for z in todo.pop())
        if z1 - z0 < _REACH_DZ:
            continue
        # Below 0.2 mm apart only the reach-bounded stretches on an outer face (outer_face)
        # are refined: on the far face the insertion limit bounds the reach, the face is
        # nearly normal to the axis, and contours a few um apart in depth lie millimetres
        # apart along it.
        skin_level = z1 - z0 >= 2e-4
        empty = skin_level and not contours[z0] and not contours[z1]
        wide = empty or (skin_level and _gap(contours[z0], contours[z1]) > gap_max)
        wide_reach = not wide and reach_gap < gap_max and (skin_level or bool(contours[z0] and contours[z1])) \
            and _gap(contours[z0], contours[z1], (by_reach(z0), by_reach(z1)) if skin_level
                     else (by_outer_face(z0), by_outer_face(z1))) > reach_gap
        if not skin_level and not wide_reach:
            continue
        zm = 0.5 * (z0 + z1)
        # Also where the contours of the two levels are close but the one between bulges
        # out (a small body between its caps): its far parts are swept.
        if not wide and not wide_reach and z1 - z0 < 2.5e-4:
            continue
        contours[zm] = _contours(sampler, zm, clearance)
        if empty:  # a component thinner than the spacing here: a full layer
            pieces[zm] = _rings(sampler, zm, a, 0.5, lateral) + contours[zm]
        elif contours[z0] and contours[z1]:
            apart = 0.5 * gap_max if far is None else far
            limits = None
            if reach_gap < gap_max:  # the reach-bounded points are far at half reach_gap
                limits = [np.where(m, min(apart, 0.5 * reach_gap), apart) for m in by_reach(zm)]
            pieces[zm] = _far_parts(contours[zm], (contours[z0], contours[z1]), apart, limits)
        else:  # towards a cap: nothing beyond covers its skin
            pieces[zm] = contours[zm]
        if not wide and not wide_reach and not pieces[zm]:
            del pieces[zm]
            continue
        if contours[zm] or not empty:
            todo += [(z0, zm), (zm, z1)]
    return [pieces[z] for z in sorted(pieces) if pieces[z]]


def _rings(sampler: _ComponentSampler, z: float, a: float, offset: float, lateral: float) -> list[_Piece]:
    """Rings about the hole axis at radii (j + offset) a: circles where g holds all round,
    else its arcs."""
    if not (sampler.values(z) >= _LEVEL).any():
        return []
    pieces: list[_Piece] = []
    radius = offset * a
    while radius <= lateral:
        n = max(24, int(math.ceil(2 * math.pi * radius / _SAMPLE)))
        phi = np.arange(n) * (2 * math.pi / n)
        ring = np.column_stack((radius * np.cos(phi), radius * np.sin(phi), np.full(n, z)))
        ok = sampler.at(z, ring[:, 0], ring[:, 1]) >= _LEVEL
        if ok.all():
            pieces.append(_Piece(ring, True, KIND_LANE))
        elif ok.any():
            for run in _circular_runs(ok):
                if len(run) >= 2:
                    pieces.append(_Piece(ring[run], False, KIND_LANE))
        radius += a
    return pieces


def _contours(sampler: _ComponentSampler, z: float, clearance: float) -> list[_Piece]:
    """The boundary of the admissible set in one layer, clear of the hole axis; where the
    set is too small for a contour, one point of it (a dab)."""
    contourpy = _import_contourpy()

    values = sampler.values(z)
    if not (values >= _LEVEL).any():
        return []
    pieces: list[_Piece] = []
    gen = contourpy.contour_generator(sampler.xs, sampler.ys, values, line_type="Separate")
    for line in gen.lines(_LEVEL):
        if line.shape[0] < 2:
            continue
        closed = bool(np.allclose(line[0], line[-1]))
        line = _resample_closed(line, _SAMPLE) if closed else _resample_open(line, _SAMPLE)
        pts3 = np.column_stack((line, np.full(line.shape[0], z)))
        src = pts3[:-1] if closed else pts3
        ok = np.hypot(src[:, 0], src[:, 1]) >= clearance
        if closed and ok.all() and src.shape[0] >= 3:
            pieces.append(_Piece(src, True, KIND_CONTOUR))
            continue
        for run in (_circular_runs(ok) if closed else _runs(ok)):
            if len(run) >= 2:
                pieces.append(_Piece(src[run], False, KIND_CONTOUR))
    if not pieces:
        gx, gy = np.meshgrid(sampler.xs, sampler.ys, indexing="xy")
        ok = (values >= _LEVEL) & (np.hypot(gx, gy) >= clearance)
        if ok.any():
            best = np.unravel_index(np.argmax(np.where(ok, values, -np.inf)), values.shape)
            pieces.append(_Piece(np.array([[gx[best], gy[best], z]]), False, KIND_CONTOUR))
        elif sampler.g(np.array([[0.0, 0.0, z]]))[0] >= _LEVEL:
            # A cap on the axis, smaller than the clearance: one point beside the axis,
            # reached and left along one azimuth (no turn of the roll).
            pieces.append(_Piece(np.array([[0.0, 0.0, z]]), False, KIND_CONTOUR, axial=True))
    return pieces


def _far_parts(pieces: list[_Piece], sides: tuple[list[_Piece], list[_Piece]],
               distance: float, limits: list[np.ndarray] | None = None) -> list[_Piece]:
    """The runs of the pieces' points farther than ``distance`` (or, per point, ``limits``:
    one array per piece) from the contours of at least one side (the points near both
    sides' contours add nothing to the skin)."""
    from scipy.spatial import cKDTree

    trees = [cKDTree(np.vstack([p.points for p in side])) for side in sides if side]
    out = []
    for k, piece in enumerate(pieces):
        far = np.zeros(piece.points.shape[0], dtype=bool)
        limit = distance if limits is None else limits[k]
        for tree in trees:
            far |= tree.query(piece.points)[0] > limit
        if len(trees) < 2 or far.all():
            out.append(piece)
            continue
        for run in (_circular_runs(far) if piece.closed else _runs(far)):
            out.append(_Piece(piece.points[run], False, piece.kind))
    return out


def _import_contourpy():
    try:
        import contourpy
    except ImportError as err:
        raise RcmSnakeError(f"sweep planning needs contourpy ({err}); install it with: "
                            "pip install 'rcmsnake[sweep]'") from err
    return contourpy


def _gap(lower: list[_Piece], upper: list[_Piece],
         only: tuple[list[np.ndarray], list[np.ndarray]] | None = None) -> float:
    """The largest distance from a contour point of one level to the other level's
    contours (both ways) [m]; inf when only one level has any. ``only``: per level, one
    bool array per piece: measure from those points only (to all of the other level's)."""
    from scipy.spatial import cKDTree

    a = [p.points for p in lower if p.kind == KIND_CONTOUR]
    b = [p.points for p in upper if p.kind == KIND_CONTOUR]
    if not a and not b:
        return 0.0
    if not a or not b:
        return math.inf
    pa, pb = np.vstack(a), np.vstack(b)
    if only is None:
        return float(max(cKDTree(pb).query(pa)[0].max(), cKDTree(pa).query(pb)[0].max()))
    sel = [np.concatenate([m for p, m in zip(level, masks) if p.kind == KIND_CONTOUR])
           for level, masks in zip((lower, upper), only)]
    gap = 0.0
    for src, dst, m in ((pa, pb, sel[0]), (pb, pa, sel[1])):
        if m.any():
            gap = max(gap, float(cKDTree(dst).query(src[m])[0].max()))
    return gap


def _reach_bounded(g: Admissible, points: np.ndarray) -> np.ndarray:
    """Bool per point (hole frame) on the admissible set's boundary: the reach, not the
    lesion's over-cut bound, is the nearer limit there (beyond it the cutter may cut a
    full radius of lesion, not the tolerance)."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    return np.asarray(g.reach(points) < g.lesion_margin(points))


def outer_face(g: Admissible, points: np.ndarray) -> np.ndarray:
    """Bool per point (hole frame) where the reach margin falls with depth or with the
    distance from the hole axis (central differences over ``_FACE_DZ``): near the tip set's
    far face (the insertion limit) or its lateral face (the shaft cone, the bending), not
    its near face (the dead zone at the minimum insertion, where it grows both ways)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    dz = np.array([0.0, 0.0, _FACE_DZ])
    rho = np.hypot(p[:, 0], p[:, 1])
    out = np.where(rho[:, None] > 0, p[:, :2] / np.maximum(rho, 1e-12)[:, None], [1.0, 0.0])
    dr = np.column_stack((out * _FACE_DZ, np.zeros(p.shape[0])))
    return np.asarray((g.reach(p + dz) < g.reach(p - dz)) | (g.reach(p + dr) < g.reach(p - dr)))


def _bilinear(values: np.ndarray, xs: np.ndarray, ys: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    fx = (x - xs[0]) / (xs[1] - xs[0])
    fy = (y - ys[0]) / (ys[1] - ys[0])
    return map_coordinates(values, np.vstack((fy, fx)), order=1, mode="constant", cval=-np.inf)


def _runs(ok: np.ndarray) -> list[np.ndarray]:
    """Index runs where ``ok`` holds."""
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1)
    return np.split(idx, breaks + 1)


def _circular_runs(ok: np.ndarray) -> list[np.ndarray]:
    """Index runs where ``ok`` holds, the last run joined to the first across the end."""
    if ok.all():
        return [np.arange(ok.shape[0])]
    start = int(np.flatnonzero(~ok)[0])
    order = np.roll(np.arange(ok.shape[0]), -start)
    return [order[run] for run in _runs(ok[order])]


def _resample_open(line: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    n = max(2, int(math.ceil(cum[-1] / step)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    return np.column_stack([np.interp(s, cum, line[:, k]) for k in range(line.shape[1])])


def _resample_closed(line: np.ndarray, step: float) -> np.ndarray:
    out = _resample_open(line, step)
    out[-1] = out[0]
    return out

