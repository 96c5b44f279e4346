"""What a component's lattice leaves uncut, and the lanes that cut it.

This module's one job is completing a component's pattern (:func:`complete`). The
lattice (:mod:`.sweep_lattice`) puts lanes on planes normal to the hole axis; where the
admissible set is thin and not parallel to them (a tilted sheet about a voxel thick, which
the voxel grid splits into strips at different depths), or where its faces are parallel
to them but not flat on the grid (a slab's faces between two layers), no plane holds the
set and the lattice misses what the cutter could cut. Rather than more planes, the
pattern is measured: the lesion voxels the component can cut (within the cutter radius
of its continuous admissible set) that no lattice point comes within the cutter radius
of are covered by cutter centres chosen greedily among the component's admissible voxel
centres (and points moved towards an uncovered voxel as far as the set allows), and the
centres are chained into open lanes along straight admissible segments. Those lanes
follow the set wherever it goes, at its own depths.
"""

from __future__ import annotations

import math

import numpy as np

from .paths import HoleFrame
from .sweep_components import Components
from .sweep_lattice import _SAMPLE, KIND_LANE, Admissible, _Piece, outer_face

COVER_MARGIN = 2e-5  # [m] a lattice point covers a voxel centre within radius - this
_AXIS_MIN = 1e-4  # [m] added lanes keep this far from the hole axis (an axial dab's)
MIN_GAIN_M3 = 0.3e-9  # [m^3] a lane is added for at least this much uncut volume (0.3 mm^3)


def complete(layers: list[list[_Piece]], g: Admissible, parts: Components, label: int, hole: HoleFrame, *,
             radius: float, a: float, todo: np.ndarray | None = None,
             to_boundary: bool = True) -> list[list[_Piece]]:
    """``layers`` (the component's lattice, shallow to deep) with lanes added where it leaves
    cuttable voxels (of ``todo`` if given) uncut; each added lane goes to the layer nearest
    its depth (a new layer if there is none). See the module docstring.

    ``to_boundary``: also try centres moved onto the admissible set's boundary (20-100 um
    inside the plan's margins). Off for a collision-aware sweep: there the margin holds the
    body's clearance too, whose controller fixture keeps a larger safety margin (0.1 mm), so
    such a centre is one the controller cannot reach (found: a path start held 0.013 mm away)."""
    from scipy.spatial import cKDTree

    field = parts.field
    want = (parts.owner == label) | _band(parts, label, hole, radius)
    if todo is not None:
        want &= todo
    if not want.any():
        return layers
    target = hole.to_hole(field.centres(want))
    rc = radius - COVER_MARGIN
    pieces = [p for layer in layers for p in layer]
    if pieces:
        lattice = cKDTree(np.vstack([p.points for p in pieces]))
        left = ~np.isfinite(lattice.query(target, distance_upper_bound=rc)[0])
        target = target[left]
    min_gain = max(1, int(math.ceil(MIN_GAIN_M3 / field.voxel_volume)))
    # A voxel beyond one of the tip set's outer faces (sweep_lattice.outer_face: the far face,
    # the insertion limit, or the lateral face; the reach margin falls with depth or away
    # from the axis there) is worth a lane on its own: what the lattice leaves along such a
    # face is a rim one voxel thick (the far face is nearly parallel to the layers), never a
    # 0.3 mm^3 lump. Beyond the near (dead-zone) face a lone voxel is not worth a lane.
    weight = np.ones(target.shape[0])
    if to_boundary:
        beyond = g.reach(target) < 0.0
        beyond[beyond] = outer_face(g, target[beyond])
        weight[beyond] = float(min_gain)
    if weight.sum() < min_gain:
        return layers
    centres = _candidates(g, parts, label, hole, target, rc, to_boundary)
    if centres.shape[0] == 0:
        return layers
    chosen = centres[_greedy_cover(centres, target, rc, min_gain, weight)]
    if not chosen.shape[0]:
        return layers
    axial = np.hypot(chosen[:, 0], chosen[:, 1]) < g.axis_clearance
    lanes = _chain(chosen[~axial], g, parts, label, hole, a) + _radial(chosen[axial], g)
    return _place(layers, lanes)


def _band(parts: Components, label: int, hole: HoleFrame, radius: float) -> np.ndarray:
    """Lesion voxels no component owns within a voxel of the cutter's reach from this
    component's admissible voxel centres (grid shape, bool). The owners are measured from
    those centres; but the admissible set reaches past its last voxel centre by up to a
    voxel wherever the tip set (not the lesion's skin) bounds it, so a lesion lying along
    the reach boundary has a band there that only a centre between the grid's can cut
    (whether one can is for the cover to find)."""
    from scipy.spatial import cKDTree

    field = parts.field
    free = field.mask & (parts.owner == 0)
    out = np.zeros(field.mask.shape, dtype=bool)
    if not free.any():
        return out
    own = field.centres(parts.labels == label)
    if own.shape[0] == 0:
        return out
    d = cKDTree(own).query(field.centres(free), distance_upper_bound=radius + float(field.spacing.max()))[0]
    out[free] = np.isfinite(d)
    return out


def _candidates(g: Admissible, parts: Components, label: int, hole: HoleFrame, target: np.ndarray,
                rc: float, to_boundary: bool = True) -> np.ndarray:
    """Cutter centres that may cover the ``target`` voxels: the component's admissible voxel
    centres clear of the axis, and for each target voxel beyond ``rc`` of them, its nearest
    centre moved towards it as far as needed where that stays admissible in the component."""
    from scipy.spatial import cKDTree

    own = hole.to_hole(parts.field.centres(parts.labels == label))
    own = own[_admissible(g, own, axis=False)]
    if own.shape[0] == 0:
        return own
    dist, idx = cKDTree(own).query(target)
    far = dist > rc
    if not far.any():
        return own
    base, d = own[idx[far]], dist[far][:, None]
    moved = base + (target[far] - base) / d * np.minimum(d - rc + 1e-5, float(parts.field.spacing.min()))
    # Also points on spheres about each far target, inside the cutter's reach of it: where
    # the tip set bounds the admissible set, the straight move towards the target leaves
    # it, and a centre to one side (along the reach boundary) still covers the target.
    around = (target[far][:, None, :] + _DIRECTIONS[None, :, :] * (0.97 * rc)).reshape(-1, 3)
    if to_boundary:
        moved = np.vstack((moved, around, _onto_reach(g, target[far], rc)))
    ok = _admissible(g, moved, axis=False) & (parts.label_at(hole.to_world(moved)) == label)
    return np.vstack((own, moved[ok]))


def _onto_reach(g: Admissible, target: np.ndarray, rc: float, steps: int = 5) -> np.ndarray:
    """Each target moved into the admissible set 20 and 100 um deep: Newton steps on its two
    margins (the reach with the plan's margins, and the lesion's signed distance less the
    over-cut bound), each the shortest move that satisfies both linearised margins. Near
    the edge where the reach boundary meets the lesion's bound these are the set's points
    nearest the targets, which its voxel centres and straight moves miss (those within
    ``rc`` of their target are returned; the caller tests them)."""
    h = 2e-5
    eye = np.eye(3)
    fns = (g.reach, lambda p: g.lesion_margin(p) - (g.bound - g.inner))
    out = []
    for depth in (2e-5, 1e-4):
        q = target.copy()
        for _ in range(steps):
            m = [fn(q) - depth for fn in fns]
            a = [np.column_stack([(fn(q + h * e) - fn(q - h * e)) / (2 * h) for e in eye]) for fn in fns]
            q = q + _least_step(m, a)
        out.append(q)
    pts = np.vstack(out)
    near = np.linalg.norm(pts - np.tile(target, (len(out), 1)), axis=1) <= rc
    return pts[near & np.isfinite(pts).all(axis=1)]


def _least_step(m: list[np.ndarray], a: list[np.ndarray]) -> np.ndarray:
    """Per point, the shortest step d with ``m_i + a_i . d >= 0`` for both i (rows (N, 3))."""
    (m1, m2), (a1, a2) = m, a
    n11, n22, n12 = (np.einsum("ij,ij->i", x, y) for x, y in ((a1, a1), (a2, a2), (a1, a2)))
    n11, n22 = np.maximum(n11, 1e-12), np.maximum(n22, 1e-12)
    one = np.maximum(-m1, 0.0)[:, None] / n11[:, None] * a1  # the first alone
    two = np.maximum(-m2, 0.0)[:, None] / n22[:, None] * a2
    ok_one = m2 + np.einsum("ij,ij->i", a2, one) >= -1e-12
    ok_two = m1 + np.einsum("ij,ij->i", a1, two) >= -1e-12
    # Both active: d = l1 a1 + l2 a2 with a_i . d = -m_i.
    det = n11 * n22 - n12 * n12
    det = np.where(np.abs(det) > 1e-18, det, np.nan)
    l1 = (-m1 * n22 + m2 * n12) / det
    l2 = (-m2 * n11 + m1 * n12) / det
    both = l1[:, None] * a1 + l2[:, None] * a2
    step = np.where(np.isfinite(both), both, one + two)
    nrm = lambda d: np.einsum("ij,ij->i", d, d)  # noqa: E731
    # The shorter feasible single step where one is feasible.
    single = np.where((ok_one & (~ok_two | (nrm(one) <= nrm(two))))[:, None], one, two)
    use_single = ok_one | ok_two
    return np.where(use_single[:, None], single, step)


def _directions() -> np.ndarray:
    """26 unit vectors (the cube's faces, edges and corners) and their halves."""
    steps = (-1, 0, 1)
    v = np.array([[i, j, k] for i in steps for j in steps for k in steps if (i, j, k) != (0, 0, 0)],
                 dtype=float)
    v /= np.linalg.norm(v, axis=1)[:, None]
    return np.vstack((v, 0.5 * v))


_DIRECTIONS = _directions()


def _greedy_cover(centres: np.ndarray, target: np.ndarray, rc: float, min_gain: int,
                  weight: np.ndarray | None = None) -> np.ndarray:
    """Indices of centres, picked greedily (most uncovered target voxels within ``rc``
    first, each counted ``weight``, default 1) until none adds ``min_gain``."""
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    pairs = cKDTree(centres).sparse_distance_matrix(cKDTree(target), rc, output_type="ndarray")
    if not pairs.shape[0]:
        return np.zeros(0, dtype=np.intp)
    m = csr_matrix((np.ones(pairs.shape[0], dtype=np.float64), (pairs["i"], pairs["j"])),
                   shape=(centres.shape[0], target.shape[0]))
    mt = m.T.tocsr()
    left = np.ones(target.shape[0], dtype=np.float64) if weight is None else np.asarray(weight, dtype=np.float64)
    gains = m @ left
    chosen = []
    while True:
        best = int(np.argmax(gains))
        if gains[best] < min_gain:
            break
        chosen.append(best)
        newly = m.indices[m.indptr[best]:m.indptr[best + 1]]
        newly = newly[left[newly] > 0]
        # The centres that covered the newly covered voxels lose them.
        sub = mt[newly]
        gains -= np.bincount(sub.indices, weights=np.repeat(left[newly], np.diff(sub.indptr)),
                             minlength=centres.shape[0])
        left[newly] = 0.0
    return np.array(chosen, dtype=np.intp)


def _chain(points: np.ndarray, g: Admissible, parts: Components, label: int, hole: HoleFrame,
           a: float) -> list[_Piece]:
    """Open lanes through ``points``: from the shallowest point left, on to the nearest
    point left within ``a`` that a straight admissible segment (clear of the axis, in the
    component) reaches, until none does; then a new lane."""
    left = np.ones(points.shape[0], dtype=bool)
    lanes = []
    while left.any():
        idx = np.flatnonzero(left)
        cur = int(idx[np.argmin(points[idx, 2])])
        left[cur] = False
        chain = [points[cur]]
        while left.any():
            idx = np.flatnonzero(left)
            d = np.linalg.norm(points[idx] - points[cur], axis=1)
            near = idx[d <= a][np.argsort(d[d <= a])]
            nxt = next((int(j) for j in near[:8]
                        if _segment_ok(points[cur], points[j], g, parts, label, hole)), None)
            if nxt is None:
                break
            left[nxt] = False
            chain.append(points[nxt])
            cur = nxt
        lanes.append(_Piece(_densify(np.array(chain)), False, KIND_LANE))
    return lanes


def _segment_ok(p: np.ndarray, q: np.ndarray, g: Admissible, parts: Components, label: int,
                hole: HoleFrame) -> bool:
    n = max(2, int(math.ceil(np.linalg.norm(q - p) / _SAMPLE)) + 1)
    pts = p + np.linspace(0.0, 1.0, n)[:, None] * (q - p)
    if not np.all(_admissible(g, pts)):
        return False
    return bool(np.all(parts.label_at(hole.to_world(pts)) == label))


def _admissible(g: Admissible, pts: np.ndarray, axis: bool = True) -> np.ndarray:
    """Admissible for an added lane: the reach (with the plan's margins), the axis clearance
    (``axis``; else only 0.1 mm from the axis, where the roll is still defined) and the
    lesion's signed distance at least the over-cut bound itself (``g.bound``, the cuttable
    set's; the lattice keeps the plan's 50 um margin more)."""
    lesion = g.lesion_margin(pts) >= g.bound - g.inner - 1e-9  # a centre on the bound, rounding
    clear = np.hypot(pts[:, 0], pts[:, 1]) >= (g.axis_clearance if axis else _AXIS_MIN)
    return lesion & clear & (g.reach(pts) >= 0.0)


def _radial(points: np.ndarray, g: Admissible) -> list[_Piece]:
    """Centres inside the axis clearance, each as an out-and-back along its own azimuth
    from as far out as the set allows (up to the clearance): the roll follows the azimuth,
    which stays constant, and the links to it and from it stay clear of the axis."""
    lanes = []
    for p in points:
        rho = math.hypot(p[0], p[1])
        u = np.array([p[0] / rho, p[1] / rho, 0.0])
        radii = np.arange(rho, 1.05 * g.axis_clearance + _SAMPLE, _SAMPLE)
        ray = p + (radii - rho)[:, None] * u
        ok = _admissible(g, ray, axis=False)
        n = int(np.argmin(ok)) if not ok.all() else ok.shape[0]
        ray = ray[:max(n, 2)] if n >= 2 else np.vstack((p, p + 3e-5 * u))
        lanes.append(_Piece(np.vstack((ray[::-1], ray[1:])), False, KIND_LANE))
    return lanes


def _densify(chain: np.ndarray) -> np.ndarray:
    if chain.shape[0] < 2:
        return chain
    out = [chain[:1]]
    for p, q in zip(chain[:-1], chain[1:]):
        n = max(2, int(math.ceil(np.linalg.norm(q - p) / _SAMPLE)) + 1)
        out.append(p + np.linspace(0.0, 1.0, n)[1:, None] * (q - p))
    return np.vstack(out)


def _place(layers: list[list[_Piece]], lanes: list[_Piece]) -> list[list[_Piece]]:
    """The lanes added to the layer nearest their mean depth (new layers if there are none)."""
    if not layers:
        lanes = sorted(lanes, key=lambda p: float(p.points[:, 2].mean()))
        return [lanes]
    depth = np.array([np.mean(np.concatenate([p.points[:, 2] for p in layer])) for layer in layers])
    out = [list(layer) for layer in layers]
    for lane in lanes:
        out[int(np.argmin(np.abs(depth - float(lane.points[:, 2].mean()))))].append(lane)
    return out
