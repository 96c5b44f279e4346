"""The order of a sweep: every component, layer by layer, the nearest lane next.

This module's one job is putting the pieces of every component into one executable path
(:func:`order_and_link`): components largest first, in each its layers shallow to deep, in
a layer the nearest piece next. A piece is reached by a link with the cutter on where one
stays admissible (never between components), else by a transit with the cutter off; a
piece whose configurations would wind the wrist past its range is reached by a transit
that turns the other way about the hole axis (unwinding it by a turn). A piece refused
because some of its own waypoints have no cable (the builder's exact check, e.g. with bone:
no configuration there keeps the shaft and the body in free space, where the admissible
set's interpolated table said one did) is cut there: its runs of waypoints that have one
go back into the layer as pieces, and only the waypoints without are left out. Every piece
(or part of one) that still cannot be executed is returned with its reason, never dropped
silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .sweep_lattice import _SAMPLE, KIND_LINK, KIND_TRANSIT, Admissible, _circular_runs, _Piece, _runs
from .sweep_links import Linker, TransitPlanner
from .sweep_path import OUT_OF_REACH, PathBuilder, _waypoints

_WINDS = 0.25  # an open piece turning this far about the axis [turns] is oriented by the wrist
_WRIST_WINDOW = math.pi + math.radians(20.0)  # [rad] the wrist's range the order keeps to first
_MAX_SPLITS = 4  # a piece's parts are cut again at most this often (each cut drops waypoints)


@dataclass
class Skipped:
    """A piece left out: its points (hole frame) and why."""

    component: int
    points: np.ndarray
    reason: str


@dataclass
class Transit:
    """A transit: between components ``source`` and ``target`` (the same when it replaces
    a link), its length [m] and its waypoints [first, last] in the plan."""

    source: int
    target: int
    length: float
    first: int
    last: int


@dataclass
class Order:
    lanes: int = 0
    skipped: list[Skipped] = field(default_factory=list)
    transits: list[Transit] = field(default_factory=list)
    lanes_by_component: dict[int, int] = field(default_factory=dict)


@dataclass
class _Split:
    """A piece cut where its own waypoints have no cable: the parts that have one, and the
    waypoints left out."""

    parts: list[_Piece]
    dropped: np.ndarray


def order_and_link(parts: list[tuple[int, list[list[_Piece]]]], g: Admissible, a: float,
                   builder: PathBuilder, linker: Linker, transit: TransitPlanner) -> Order:
    """Every piece of every component (``parts``: (label, layers), largest first) into
    ``builder`` (see the module docstring)."""
    out = Order()
    previous = 0  # the component the path is in (0: none yet)
    for label, layers in parts:
        out.lanes_by_component[label] = 0
        for pieces in layers:
            todo = [(p, 0) for p in pieces]
            while todo:
                current = builder.end
                at = 0 if current is None else _nearest([p for p, _ in todo], current, builder.wrist,
                                                        builder.roll_sense())
                piece, cuts = todo.pop(at)
                reason = _append(piece, builder, g, a, linker, transit, previous, label, out,
                                 split=cuts < _MAX_SPLITS)
                if reason is None:
                    out.lanes += 1
                    out.lanes_by_component[label] += 1
                    previous = label
                elif isinstance(reason, _Split):
                    out.skipped.append(Skipped(label, reason.dropped, OUT_OF_REACH))
                    todo[:0] = [(p, cuts + 1) for p in reason.parts]
                else:
                    out.skipped.append(Skipped(label, piece.points, reason))
    return out


def _split(piece: _Piece, builder: PathBuilder) -> _Split | None:
    """``piece`` cut where its own waypoints have no cable (the builder's check,
    ``model.choose_cables``); None if every waypoint has one, or none has."""
    if piece.axial or piece.points.shape[0] < 2:
        return None
    pts = np.vstack((piece.points, piece.points[:1])) if piece.closed else piece.points
    wp, _ = _waypoints(pts, np.full(pts.shape[0], piece.kind, dtype=np.uint8))
    if piece.closed:
        wp = wp[:-1]  # the loop's first waypoint again
    ok = np.isfinite(builder.model.choose_cables(wp))
    if ok.all() or not ok.any():
        return None
    runs = _circular_runs(ok) if piece.closed else _runs(ok)
    if piece.closed:  # the parts of a loop end at the seam, as a loop starts there
        seam = builder.seam()
        runs = [part for run in runs for part in _at_seam(wp, run, seam)]
    parts = [_Piece(wp[run], False, piece.kind) for run in runs if len(run) >= 2]
    lone = [run for run in runs if len(run) < 2]
    dropped = np.vstack([wp[~ok], *(wp[run] for run in lone)])
    return _Split(parts, dropped)


def _at_seam(wp: np.ndarray, run: np.ndarray, seam: float | None) -> list[np.ndarray]:
    """``run`` (indices into ``wp``, a part of a loop) cut where it crosses the ``seam``
    azimuth, the parts sharing the waypoint there: a loop starts at the seam, where the
    wrist is at +-pi, so that it winds a turn inside its range; a part that crossed it,
    started wherever the loop was cut, would leave the wrist near its limit for the rest of
    the sweep."""
    if seam is None or len(run) < 3:
        return [run]
    rel = np.angle(np.exp(1j * (np.arctan2(wp[run, 1], wp[run, 0]) - seam - math.pi)))
    cross = np.flatnonzero(np.abs(np.diff(rel)) > math.pi)  # rel jumps by 2 pi at the seam
    if cross.size == 0:
        return [run]
    cuts = np.concatenate(([0], cross + 1, [len(run)]))
    return [run[max(a - 1, 0):b] for a, b in zip(cuts[:-1], cuts[1:])]


def _append(piece: _Piece, builder: PathBuilder, g: Admissible, a: float, linker: Linker,
            transit: TransitPlanner, previous: int, label: int, out: Order, *,
            split: bool = True) -> str | _Split | None:
    """Append one piece (its orientations, each by a link, else by transits); None if it
    was appended, a :class:`_Split` if it was refused for its own waypoints without a cable
    (and ``split``), else the reason it could not be."""
    checked = not split

    def refused() -> _Split | None:
        """The piece cut where its own waypoints have no cable, the first time an attempt
        fails for a waypoint without one (None: not that, or already checked)."""
        nonlocal checked
        if checked or builder.last_error != OUT_OF_REACH:
            return None
        checked = True
        return _split(piece, builder)

    current = builder.end
    reason = "no orientation of it is admissible"
    if piece.axial:
        options = _axial_dab(piece, current, g)
    elif piece.points.shape[0] == 1:
        options = [_dab(piece.points[0], g)]
    else:
        options = _orientations(piece, current, builder.wrist, builder.seam(), builder.roll_sense())
    for pts in options:
        if current is None:
            solved = builder.solve(pts, np.full(pts.shape[0], piece.kind, dtype=np.uint8))
            if solved is not None:
                builder.commit(solved)
                return None
            reason = builder.last_error
            cut = refused()
            if cut is not None:
                return cut
            continue
        if previous == label:  # a link with the cutter on stays inside one component
            link = linker.link(current, pts[0], axis=not piece.axial)
            if link is not None:
                body = np.vstack((link[1:-1], pts))
                kinds = np.concatenate((np.full(link.shape[0] - 2, KIND_LINK, dtype=np.uint8),
                                        np.full(pts.shape[0], piece.kind, dtype=np.uint8)))
                body, kinds = _fillet(current, body, kinds, link.shape[0] - 1, 0.25 * a, g)
                solved = builder.solve(body, kinds)
                if solved is not None:
                    builder.commit(solved)
                    return None
                reason = builder.last_error
                cut = refused()
                if cut is not None:
                    return cut
        # A transit, the short way round, then a turn more each way (the one that brings
        # the wrist back towards 0 first): the roll follows the azimuth.
        target = pts if not piece.axial else pts[::-1]
        wrist = builder.wrist or 0.0
        turns = (0, -1, 1) if wrist * builder.roll_sense() > 0 else (0, 1, -1)
        for turn in turns:
            path = transit.plan(current, target[0], turn)
            if path is None:
                reason = "no transit reaches it inside the reach"
                continue
            body = np.vstack((path[1:-1], target))
            kinds = np.concatenate((np.full(path.shape[0] - 2, KIND_TRANSIT, dtype=np.uint8),
                                    np.full(target.shape[0], piece.kind, dtype=np.uint8)))
            first = builder.size
            solved = builder.solve(body, kinds)
            if solved is not None:
                builder.commit(solved)
                wk = solved[1]
                n_transit = int(np.count_nonzero(wk == KIND_TRANSIT))
                length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
                out.transits.append(Transit(previous, label, length, first - 1, first + n_transit))
                return None
            reason = builder.last_error
            cut = refused()
            if cut is not None:
                return cut
    return reason


def _fillet(start: np.ndarray, body: np.ndarray, kinds: np.ndarray, corners: int, size: float,
            g: Admissible) -> tuple[np.ndarray, np.ndarray]:
    """Round the first ``corners`` vertices of the polyline ``start, *body`` (the link's
    vertices and the lane's first point: the lead-in) by quadratic Bezier fillets of up to
    ``size`` along each side, where the fillet stays admissible and clear of the axis."""
    pts = [p for p in body]
    kk = list(kinds)
    prev = start
    i = 0
    done = 0
    while done < corners and i + 1 < len(pts):
        p, nxt = pts[i], pts[i + 1]
        u, v = p - prev, nxt - p
        lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        done += 1
        if lu < 1e-9 or lv < 1e-9 or float(u @ v) / (lu * lv) > math.cos(math.radians(20.0)):
            prev, i = p, i + 1
            continue
        d = min(size, 0.45 * lu, 0.45 * lv)
        a, c = p - d * u / lu, p + d * v / lv
        n = max(3, int(math.ceil(2 * d / _SAMPLE)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        curve = (1 - t) ** 2 * a + 2 * (1 - t) * t * p + t**2 * c
        if np.all(g.clear(curve) >= 0.0):
            pts[i:i + 1] = list(curve)
            kk[i:i + 1] = [kk[i]] * n
            prev, i = curve[-1], i + n
        else:
            prev, i = p, i + 1
    return np.array(pts), np.array(kk, dtype=np.uint8)


def _winding(pts: np.ndarray) -> float:
    phi = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
    return float(phi[-1] - phi[0]) / (2 * math.pi)


def _orientations(piece: _Piece, near: np.ndarray | None, wrist: float | None,
                  seam: float | None, sense: float = 0.0) -> list[np.ndarray]:
    """The piece's points in travel order, best first: an open piece from its end nearer
    ``near`` (then the other end), or, if it turns a quarter turn or more about the hole
    axis (a part of a loop) and the wrist's turning ``sense`` is known, first in the
    direction that turns the wrist towards 0; a closed one closed, from its point nearest the
    ``seam`` azimuth (else nearest ``near``), first in the direction that turns the wrist
    towards 0 (turns about the hole axis move the wrist, the roll, in step; if the sign is
    wrong, the other direction is tried next)."""
    pts = piece.points
    if not piece.closed:
        if pts.shape[0] == 1:
            return [pts]
        forward, backward = pts, pts[::-1]
        turns = _winding(forward)
        if wrist is not None and sense != 0.0 and abs(turns) >= _WINDS:  # towards 0 first
            return [backward, forward] if wrist * sense * turns > 0 else [forward, backward]
        if near is not None and np.linalg.norm(pts[-1] - near) < np.linalg.norm(pts[0] - near):
            return [backward, forward]
        return [forward, backward]
    if seam is not None:
        phi = np.arctan2(pts[:, 1], pts[:, 0])
        start = int(np.argmin(np.abs(np.angle(np.exp(1j * (phi - seam))))))
    else:
        start = 0 if near is None else int(np.argmin(np.linalg.norm(pts - near, axis=1)))
    pts = np.roll(pts, -start, axis=0)
    forward = np.vstack((pts, pts[:1]))
    backward = forward[::-1]
    turns = _winding(forward)
    if wrist is not None and wrist * turns > 0:
        return [backward, forward]
    return [forward, backward]


def _axial_dab(piece: _Piece, near: np.ndarray | None, g: Admissible) -> list[np.ndarray]:
    """An axial dab at the azimuth of ``near``: 0.1 mm beside the axis, then out along the
    same azimuth to the axis clearance, so the links to it and from it keep one azimuth
    (no turn of the roll); none if that is not admissible."""
    z = float(piece.points[0, 2])
    phi = 0.0 if near is None else math.atan2(near[1], near[0])
    u = np.array([math.cos(phi), math.sin(phi), 0.0])
    radii = np.linspace(1e-4, 1.05 * g.axis_clearance, 12)
    pts = radii[:, None] * u + np.array([0.0, 0.0, z])
    ok = g(pts) >= 0.0
    if ok.all():
        return [pts[[0, -1]]]
    # Where the set is narrower than the axis clearance about the axis (the channel's end,
    # where the body must stay nearly straight): out along the azimuth as far as it stays
    # admissible; the links to it and from it turn about the axis (Linker.turn).
    if not ok[0]:
        return []
    k = int(np.argmin(ok)) - 1
    return [pts[[0, k]] if k > 0 else np.vstack((pts[0], pts[0] + 3e-5 * u))]


def _dab(p: np.ndarray, g: Admissible, step: float = 3e-5) -> np.ndarray:
    """A one-point piece as a short out-and-back (``step`` [m] towards where the set is
    deepest): a waypoint's kind is that of the segment leaving it, so a lone point reached
    and left by transits would never have the cutter on."""
    dirs = np.vstack((np.eye(3), -np.eye(3)))
    best = dirs[int(np.argmax(g.clear(p + step * dirs)))]
    return np.vstack((p, p + step * best, p))


def _nearest(todo: list[_Piece], current: np.ndarray, wrist: float | None = None,
             sense: float = 0.0) -> int:
    """The piece nearest ``current``; with the wrist and its turning sense known, the
    nearest of those that an open piece reached the short way about the axis, and run from
    that end, keeps inside ``_WRIST_WINDOW`` first (a layer's pieces all round the axis,
    taken nearest first, would wind the wrist a turn a layer; a wrist near its limit then
    needs transits that turn about the axis, which bone blocks)."""
    best, best_key = 0, (True, math.inf)
    phi0 = math.atan2(current[1], current[0])
    for i, piece in enumerate(todo):
        pts = piece.points
        cand = pts if piece.closed else pts[[0, -1]]
        d = np.linalg.norm(cand - current, axis=1)
        k = int(np.argmin(d))
        out = False
        if wrist is not None and sense != 0.0 and not piece.closed:  # a loop starts at the seam
            w0 = wrist + sense * math.remainder(math.atan2(cand[k, 1], cand[k, 0]) - phi0, 2 * math.pi)
            w1 = w0 + sense * 2 * math.pi * _winding(pts if k == 0 else pts[::-1])
            out = max(abs(w0), abs(w1)) > _WRIST_WINDOW
        key = (out, float(d[k]))
        if key < best_key:
            best, best_key = i, key
    return best

