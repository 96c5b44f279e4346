"""Motions between the lanes of a sweep: links with the cutter on, transits with it off.

This module's one job is connecting two tip positions (hole frame):

* :class:`Linker`: a **link** that stays in the admissible set (the cutter may stay on):
  straight where that holds and stays clear of the axis, else A* on a grid of admissible
  points, shortened, else **about the axis** (:func:`about_axis`: distance from the axis,
  azimuth and depth linear, so it never crosses the axis and the roll turns steadily; it
  joins pieces inside the axis clearance, where the set about the axis is narrower than
  the clearance and the grid, kept out of it, has no path);
* :class:`TransitPlanner`: a **transit** with the cutter off, inside the tip's reach with
  the plan's margins and inside a free space (a parameter; default: everywhere, as the
  model has no bone): straight, else about the axis, else as follows. The reachable set
  is a solid of revolution about the hole axis, so a transit is planned in its meridian
  half-plane (distance from the axis, depth: straight where it stays reachable, else the
  shortest grid path) and turned about the axis by the azimuth between its ends, the
  short way or a whole turn more either way: that is how a transit unwinds the wrist
  (the roll follows the azimuth).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

import numpy as np

from . import sweep_kernel
from .sweep_lattice import _SAMPLE, Admissible
from .throughhole import ThroughHoleModel

_AXIS_MIN = 1e-4  # [m] a link about the axis keeps this far from it (the roll stays defined)
ASTAR_BUDGET = 2_000_000  # expansions before a link search gives up (reported; a transit then)
_AROUND_PAD = 3e-3  # [m] the box of a transit's 3-D search about its ends (TransitPlanner._around)
_AROUND_NODES = 400_000  # at most this many grid points in it: a coarser step beyond
# the 13 of the 26 neighbour offsets with a positive first non-zero component (each edge once)
_HALF_NEIGHBOURS = ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1),
                    (0, 1, 1), (0, 1, -1), (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1))
_MERIDIAN_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (1, -1))  # the same in the (rho, z) half-plane

def _samples(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The straight piece from a to b sampled at most ``_SAMPLE`` apart (2 points at least,
    a and b included): what a piece is checked on."""
    n = max(2, int(math.ceil(float(np.linalg.norm(b - a)) / _SAMPLE)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def _grid_path(nodes: np.ndarray, ok: np.ndarray, shape: tuple[int, ...],
               offsets: tuple[tuple[int, ...], ...], h: float, a: np.ndarray,
               b: np.ndarray) -> np.ndarray | None:
    """The shortest path ``(a, nodes..., b)`` on a regular grid of step ``h`` (``nodes``:
    its points, C order over ``shape``) through the nodes where ``ok``, an edge to each
    neighbour at one of ``offsets`` (each direction once: the edges are undirected), from
    the ok node nearest ``a`` to the one nearest ``b`` (each within two steps); None if
    there is none."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    n = nodes.shape[0]
    ids = np.arange(n).reshape(shape)
    flat = ok.ravel()
    rows, cols, w = [], [], []
    for d in offsets:
        src = ids[tuple(slice(max(0, -d[k]), shape[k] - max(0, d[k])) for k in range(len(shape)))]
        dst = ids[tuple(slice(max(0, d[k]), shape[k] - max(0, -d[k])) for k in range(len(shape)))]
        both = flat[src.ravel()] & flat[dst.ravel()]
        rows.append(src.ravel()[both])
        cols.append(dst.ravel()[both])
        w.append(np.full(int(both.sum()), h * math.hypot(*d)))
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(n, n)).tocsr()

    def cell(x: np.ndarray) -> int | None:  # the nearest ok node, within two steps
        dist = np.linalg.norm(nodes - x, axis=1)
        dist[~flat] = np.inf
        k = int(np.argmin(dist))
        return k if dist[k] <= 2 * h else None

    ia, ib = cell(a), cell(b)
    if ia is None or ib is None:
        return None
    dist, pred = dijkstra(graph, directed=False, indices=ia, return_predecessors=True)
    if not np.isfinite(dist[ib]):
        return None
    chain = [ib]
    while chain[-1] != ia:
        chain.append(int(pred[chain[-1]]))
    return np.vstack((a, nodes[chain[::-1]], b))


FreeSpace = Callable[[np.ndarray], np.ndarray]
"""Points (N, 3), hole frame [m] -> bool (N,): the tool may be there with the cutter off."""


def about_axis(p: np.ndarray, q: np.ndarray, turn: int = 0) -> np.ndarray | None:
    """Points from p to q (hole frame) with the distance from the axis, the azimuth (the
    short way, plus ``turn`` whole turns) and the depth linear in one parameter, dense
    (``_SAMPLE`` apart, <= 2 deg of azimuth); None if an end lies within ``_AXIS_MIN`` of
    the axis (no azimuth there)."""
    rp, rq = math.hypot(p[0], p[1]), math.hypot(q[0], q[1])
    if min(rp, rq) < _AXIS_MIN:
        return None
    phi0 = math.atan2(p[1], p[0])
    dphi = math.remainder(math.atan2(q[1], q[0]) - phi0, 2 * math.pi) + 2 * math.pi * turn
    arc = max(rp, rq) * abs(dphi) + abs(rq - rp) + abs(float(q[2] - p[2]))
    n = max(3, int(math.ceil(max(arc / _SAMPLE, abs(dphi) / math.radians(2.0)))) + 1)
    u = np.linspace(0.0, 1.0, n)
    rho, phi, z = rp + u * (rq - rp), phi0 + u * dphi, p[2] + u * (q[2] - p[2])
    pts = np.column_stack((rho * np.cos(phi), rho * np.sin(phi), z))
    pts[0], pts[-1] = p, q
    return pts


class Linker:
    """Links between lanes: straight where admissible and clear of the axis, else A* on
    a grid of admissible points, shortened; None if there is no admissible link."""

    def __init__(self, g: Admissible, a: float, budget: int = ASTAR_BUDGET,
                 turn_reach: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.g = g
        # The reach term of a link about the axis (default g's): with bone, the reach and
        # the cutter's distance to bone only; each waypoint's configuration is then
        # checked by the path builder, exactly, instead of by the table of the set.
        self.turn_reach = g.reach if turn_reach is None else turn_reach
        self.step = max(2.5e-4, min(5e-4, 0.2 * a))
        self.budget = budget
        self.budget_hits = 0  # searches that gave up (the caller then uses a transit)
        self._grid: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def clear(self, p: np.ndarray, q: np.ndarray, axis: bool = True) -> bool:
        pts = _samples(p, q)
        return bool(np.all((self.g.clear(pts) if axis else self.g(pts)) >= 0.0))

    def link(self, p: np.ndarray, q: np.ndarray, axis: bool = True) -> np.ndarray | None:
        """A link from p to q: straight, else the grid search, else about the axis
        (:meth:`turn`, which the grid, kept out of the axis clearance, cannot find);
        ``axis=False`` (to or from an axial dab): straight, even near the axis, or about
        it; None if there is none."""
        if self.clear(p, q, axis):
            return np.vstack((p, q))
        path = self._astar(p, q) if axis else None
        if path is not None:
            return self._shorten(path)
        return self.turn(p, q)

    def turn(self, p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """A link about the hole axis: distance from the axis, azimuth (the short way) and
        depth linear from p to q, where that stays admissible; None if it does not.

        It never crosses the axis and turns the azimuth (the roll) steadily, so it joins
        pieces the straight link and the grid search cannot: those inside the axis
        clearance (where the set is only near the axis, e.g. where the body must stay
        nearly straight in the channel: the straight link and the grid keep out of the
        clearance) and pieces on either side of a bend of the set about the axis."""
        pts = about_axis(p, q)
        if pts is None:
            return None
        # Admissible, the lesion term to the over-cut bound itself (the cuttable set's, which
        # sweep_cover's pieces may reach): the reach and bone terms keep their margins.
        g = self.g
        lesion = g.lesion_margin(pts) + (g.inner - g.bound)
        if not np.all(np.minimum(lesion, self.turn_reach(pts)) >= 0.0):
            return None
        return pts

    def _build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._grid is None:
            c = self.g.field.centres(self.g.field.sdf >= self.g.bound)
            c = self.g.hole.to_hole(c)
            lo = c.min(axis=0) - 2 * self.step
            hi = c.max(axis=0) + 2 * self.step
            axes = [np.arange(lo[k], hi[k] + self.step, self.step) for k in range(3)]
            mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            ok = np.zeros(mesh.shape[0], dtype=bool)
            near = self.g.lesion_margin(mesh) >= 0.0
            ok[near] = self.g.clear(mesh[near]) >= 0.0
            self._grid = (lo, np.array([len(x) for x in axes]), ok.reshape([len(x) for x in axes]))
        return self._grid

    def _astar(self, p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        lo, shape, ok = self._build()
        h = self.step

        def cell(x: np.ndarray) -> tuple[int, int, int] | None:
            idx = np.round((x - lo) / h).astype(int)
            best: tuple[float, tuple[int, int, int]] | None = None
            for off in np.ndindex(3, 3, 3):  # the admissible cell nearest x, around it
                c = idx + np.array(off) - 1
                if np.any(c < 0) or np.any(c >= shape) or not ok[tuple(c)]:
                    continue
                dist = float(np.linalg.norm(lo + c * h - x))
                if best is None or dist < best[0]:
                    best = (dist, (int(c[0]), int(c[1]), int(c[2])))
            return None if best is None else best[1]

        start, goal = cell(p), cell(q)
        if start is None or goal is None:
            return None
        kernel = sweep_kernel.kernel
        if kernel is not None:  # the same search in C (the same expansions, the same path)
            status, found = kernel.grid_astar(ok.view(np.uint8), start, goal, self.budget)
            if status == 2:
                self.budget_hits += 1
            if status != 0:
                return None
            inner = lo + np.column_stack(np.unravel_index(np.asarray(found, dtype=np.intp), ok.shape)) * h
            return np.vstack((p, inner, q))
        offsets = [o for o in np.ndindex(3, 3, 3) if o != (1, 1, 1)]
        steps = [(o[0] - 1, o[1] - 1, o[2] - 1,
                  math.sqrt((o[0] - 1) ** 2 + (o[1] - 1) ** 2 + (o[2] - 1) ** 2)) for o in offsets]
        gx, gy, gz = goal

        def heuristic(c: tuple[int, int, int]) -> float:
            return math.sqrt((c[0] - gx) ** 2 + (c[1] - gy) ** 2 + (c[2] - gz) ** 2)

        best = {start: 0.0}
        parent: dict[tuple[int, int, int], tuple[int, int, int]] = {}
        heap = [(heuristic(start), 0.0, start)]
        sx, sy, sz = shape
        expanded = 0
        while heap:
            _, cost, c = heapq.heappop(heap)
            if c == goal:
                cells = [c]
                while c in parent:
                    c = parent[c]
                    cells.append(c)
                inner = lo + np.array(cells[::-1], dtype=float) * h
                return np.vstack((p, inner, q))
            if cost > best.get(c, math.inf):
                continue
            expanded += 1
            if expanded > self.budget:
                self.budget_hits += 1
                return None
            for dx, dy, dz, w in steps:
                n = (c[0] + dx, c[1] + dy, c[2] + dz)
                if not (0 <= n[0] < sx and 0 <= n[1] < sy and 0 <= n[2] < sz) or not ok[n]:
                    continue
                new = cost + w
                if new < best.get(n, math.inf):
                    best[n] = new
                    parent[n] = c
                    heapq.heappush(heap, (new + heuristic(n), new, n))
        return None

    def _shorten(self, path: np.ndarray) -> np.ndarray:
        out = [path[0]]
        i = 0
        while i < path.shape[0] - 1:
            j = path.shape[0] - 1
            while j > i + 1 and not self.clear(path[i], path[j]):
                j -= 1
            out.append(path[j])
            i = j
        return np.array(out)



class TransitPlanner:
    """Transits with the cutter off (see the module docstring).

    Args:
        model: The through-hole model (reach with margins).
        reach: Its reach margin (hole frame points -> [m]), e.g. tabulated; default the model's.
        clearance: Smallest distance from the hole axis [m].
        free: The free space (default: everywhere).
        step: Grid step of the meridian search [m].
    """

    def __init__(self, model: ThroughHoleModel, clearance: float, free: FreeSpace | None = None,
                 step: float = 5e-4, reach: Callable[[np.ndarray], np.ndarray] | None = None,
                 turn: tuple[Callable[[np.ndarray], np.ndarray], FreeSpace | None] | None = None) -> None:
        self.model, self.clearance, self.free, self.step = model, clearance, free, step
        self.reach = model.reach_margin if reach is None else reach  # hole frame points -> margin
        # A transit about the axis: its reach term and free space (default: the above).
        # With bone (as for Linker.turn_reach): the reach, the cutter off bone and the
        # user's free space, each waypoint's configuration checked by the path builder.
        self.turn_reach, self.turn_free = (self.reach, free) if turn is None else turn

    def _ok(self, pts: np.ndarray) -> bool:
        ok = (self.reach(pts) >= 0.0) & (np.hypot(pts[:, 0], pts[:, 1]) >= self.clearance)
        if self.free is not None and ok.all():
            ok &= np.asarray(self.free(pts), dtype=bool)
        return bool(ok.all())

    def _section_ok(self, rz: np.ndarray) -> np.ndarray:
        pts = np.column_stack((rz[:, 0], np.zeros(rz.shape[0]), rz[:, 1]))
        return (self.reach(pts) >= 0.0) & (rz[:, 0] >= self.clearance)

    def plan(self, p: np.ndarray, q: np.ndarray, turn: int = 0) -> np.ndarray | None:
        """A transit from p to q (M, 3), hole frame, its interior vertices at least one;
        ``turn``: whole turns about the hole axis added to the short way; None if none."""
        if turn == 0:
            n = max(3, int(math.ceil(float(np.linalg.norm(q - p)) / _SAMPLE)) + 1)
            line = p + np.linspace(0.0, 1.0, n)[:, None] * (q - p)
            if self._ok(line):
                return np.vstack((p, 0.5 * (p + q), q))
        # About the axis (never across it, the roll turning steadily): where the free
        # configurations lie near the axis (the channel's end), or inside the clearance.
        swept = about_axis(p, q, turn)
        if swept is not None and np.all(self.turn_reach(swept) >= 0.0) and (
                self.turn_free is None or np.all(np.asarray(self.turn_free(swept), dtype=bool))):
            return swept
        rp, rq = math.hypot(p[0], p[1]), math.hypot(q[0], q[1])
        if min(rp, rq) < 0.5 * self.clearance:
            return None
        a, b = np.array([rp, p[2]]), np.array([rq, q[2]])
        section = self._meridian(a, b)
        if section is None:
            return self._around(p, q) if turn == 0 else None
        seg = np.linalg.norm(np.diff(section, axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(seg)))
        # Dense along the section, and <= 2 deg of azimuth apart: the turn is part of it.
        phi0 = math.atan2(p[1], p[0])
        dphi = math.remainder(math.atan2(q[1], q[0]) - phi0, 2 * math.pi) + 2 * math.pi * turn
        n = max(3, int(math.ceil(max(s[-1] / _SAMPLE, abs(dphi) / math.radians(2.0)))) + 1)
        u = np.linspace(0.0, 1.0, n)
        t = u * s[-1] if s[-1] > 0 else u
        rho = np.interp(t, s, section[:, 0]) if s[-1] > 0 else np.full(n, rp)
        z = np.interp(t, s, section[:, 1]) if s[-1] > 0 else np.full(n, p[2])
        phi = phi0 + u * dphi
        pts = np.column_stack((rho * np.cos(phi), rho * np.sin(phi), z))
        pts[0], pts[-1] = p, q
        if self.free is not None and not np.all(self.free(pts)):
            # the meridian's path, turned, leaves the free space: around what blocks it
            return self._around(p, q) if turn == 0 else None
        return pts

    def _around(self, p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """A transit from p to q (M, 3) inside the free space where the meridian's is not
        (the free space is no solid of revolution: bone): the shortest path on a 3-D grid
        (``step``, 26 neighbours) of points inside the reach, clear of the axis and free, in
        the box about p and q padded by :data:`_AROUND_PAD`, shortened, sampled every
        ``_SAMPLE`` and checked whole (reach, axis, free); None without a free space (the
        meridian's search is then the whole answer) or if there is no such path."""
        if self.free is None:
            return None
        lo = np.minimum(p, q) - _AROUND_PAD
        hi = np.maximum(p, q) + _AROUND_PAD
        h = max(self.step, float(np.prod(hi - lo) / _AROUND_NODES) ** (1.0 / 3.0))
        shape = tuple(int(k) for k in np.ceil((hi - lo) / h).astype(int) + 1)
        axes = [lo[k] + h * np.arange(shape[k]) for k in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        ok = (self.reach(nodes) >= 0.0) & (np.hypot(nodes[:, 0], nodes[:, 1]) >= self.clearance)
        if ok.any():
            ok[ok] = np.asarray(self.free(nodes[ok]), dtype=bool)
        path = _grid_path(nodes, ok, shape, _HALF_NEIGHBOURS, h, p, q)
        if path is None:
            return None
        # Shortened: from each vertex, the farthest of 1, 2, 4, ... vertices ahead that a
        # straight piece reaches inside the reach, clear of the axis and free.
        out, i = [path[0]], 0
        last = path.shape[0] - 1
        while i < last:
            j, step = i + 1, 1
            while i + 2 * step <= last and self._ok(_samples(path[i], path[i + 2 * step])):
                step *= 2
                j = i + step
            if j < last and i + 2 * step > last and self._ok(_samples(path[i], path[last])):
                j = last
            out.append(path[j])
            i = j
        pts = np.vstack([_samples(a, b)[:-1] for a, b in zip(out[:-1], out[1:])] + [out[-1][None]])
        if pts.shape[0] < 3:  # an interior vertex at least
            pts = np.vstack((p, 0.5 * (p + q), q))
        if not self._ok(pts):
            return None
        return pts

    def _meridian(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """A path (K, 2) from a to b in the meridian half-plane (rho, z) inside the reach."""
        if self._section_ok(_samples(a, b)).all():
            return np.vstack((a, b))
        h = self.step
        pad = 0.015
        lo = np.array([self.clearance, min(a[1], b[1]) - pad])
        hi = np.array([max(a[0], b[0]) + pad, max(a[1], b[1]) + pad])
        nr, nz = (int(k) for k in np.ceil((hi - lo) / h).astype(int) + 1)
        rr, zz = np.meshgrid(lo[0] + h * np.arange(nr), lo[1] + h * np.arange(nz), indexing="ij")
        nodes = np.column_stack((rr.ravel(), zz.ravel()))
        path = _grid_path(nodes, self._section_ok(nodes), (nr, nz), _MERIDIAN_NEIGHBOURS, h, a, b)
        if path is None:
            return None
        # Shortened: the farthest vertex a straight piece reaches, repeatedly.
        out, i = [path[0]], 0
        while i < path.shape[0] - 1:
            j = path.shape[0] - 1
            while j > i + 1:
                if self._section_ok(_samples(path[i], path[j])).all():
                    break
                j -= 1
            out.append(path[j])
            i = j
        return np.array(out)
