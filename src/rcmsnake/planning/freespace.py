"""Where the shaft and the SDM may be: the free space F around a lesion, and its distance field.

This module's one job is the bone model of the collision checks: the scenario's
``[collision]`` geometry (:class:`CollisionSettings`) and, per screw hole, the free space
(:class:`FreeSpace`)::

    F = cavity (inside the cup) ∪ hole bore ∪ drilled channel ∪ lesion ∪ free-space mask

Everything else is bone, or the cup's wall. In the hole frame (origin at the RCM, +z along
the hole axis into the bone):

* the cup is a locally flat shell ``|z| <= t/2`` around the hole (the RCM on its mid-plane,
  the pivot that leaves the shaft the most tilt); its bore is the cylinder ``rho <= R_b``
  (``R_b`` = ``bore_diameter_mm / 2``). ``z < -t/2`` is the cup's inside, free. A shaft of
  radius ``r_s`` through the RCM at tilt ``psi`` has, at height ``z``, an elliptic section
  reaching ``|z| tan(psi) + r_s / cos(psi)`` from the axis, so the bore allows
  ``(t/2) tan(psi) + r_s / cos(psi) <= R_b`` (:meth:`CollisionSettings.cup_tilt_limit`);
* the drilled channel runs along the hole axis from the cup (``z = t/2``) to depth
  ``z_ch``, of radius ``R_ch = r_s + channel_clearance`` (radial clearance). Its depth is
  ``channel_depth_mm`` if given (then it must meet the lesion), else derived: the drill goes
  one channel radius past the first lesion voxel it meets (``min z`` of the lesion's voxel
  centres within ``R_ch`` of the axis), so the channel opens fully into a lesion surface
  curved no tighter than the channel, but not past the last such voxel (at least ``t/2``).
  A hole whose axis meets no lesion voxel gets no channel: the shaft cannot enter the bone
  there (:attr:`FreeSpace.channel_message`);
* the lesion is free (``body_in = "lesion"``: the body may pass through uncut granulation
  tissue, the static bound of reach), or, given a :class:`Cavity` (``body_in = "cleared"``,
  the sweep's growing-cavity rule: the body follows only where the cutter has been), only
  what the cutter has removed is: the cells whose whole cube lies inside a cutter ball
  about a cut tip position (the voxelised F then lies inside the true cavity);
* an optional CT free-space mask (other voids), on the lesion's voxel grid.

The distance field: on a grid aligned with the lesion's (its voxels split to at most
``cell`` [m], 0.5 mm by default), the cells whose centres lie in F (the voxelised F); the
signed distance to its bone (positive in F) is exact at the cells' corners
(:func:`vertex_distance`: the nearest point of a grid-aligned cell to a grid corner is one of
the cell's corners, so a Euclidean distance transform on the corner lattice gives it) and
interpolated trilinearly between them. That interpolant lies at most 0.26 cell above the
exact distance next to the wall and less farther off (:class:`InterpolationExcess`, one
bone cell's excess bounds any union's). The **certified field** (:attr:`FreeSpace.certified`,
the free-space fixture's) takes that excess off per corner (:func:`certified_field`), so
its interpolant never lies above the exact distance to the voxelised bone in F. A third,
**reach's field** (:attr:`FreeSpace.centre_field`, searched through
:meth:`FreeSpace.reach_view`), is the distance transform between cell centres less half a
cell: collision-aware reach, cleared reach and a sweep's family bound search on it, since
it agrees with a dense sampler of the tube's exact surface (the exact field does not, by 3
points: where the channel's wall opens into the lesion, the voxelised channel's bone cells
reach up to ~0.7 cell into the cylinder, and body balls there are held short). Where the exact value matters
most -- the narrow channel, where the shaft has 1 mm of slack -- the channel's analytic
clearance ``min(R_ch - rho, z_ch - z, distance to the cup's wall ring)`` is used when larger (a ball
inside the channel and off the wall is in F; the ring term matters where the bore is
narrower than the channel: the wall then lies under the channel's rim). The
field's box covers the lesion, the channel and the part of the mask near them, padded;
beyond it is bone.

With collisions on, the RCM tolerance epsilon follows from the bore: the shaft may pass
``R_b - r_s`` off the hole centre (1 mm for the published device's 8 mm holes and 6 mm
tube), not the scenario's ``hole.radius_mm`` (:meth:`CollisionSettings.epsilon`; the
controller does not use it yet).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError, ScenarioError
from .lesion import MAX_VOXELS, Lesion
from .paths import HoleFrame

if TYPE_CHECKING:  # pragma: no cover
    from ..scenario.schema import Scenario
    from ..scenario.settings import ScenarioSettings

__all__ = ["BODY_IN", "Cavity", "CollisionSettings", "FreeSpace", "check_same_grid"]

BODY_IN = ("lesion", "cleared")
_TIE = 1e-9
"""[m] Membership of the bore, the channel and the axis's neighbourhood includes their
boundary to this: a lesion voxel centre or a cell centre that lies on it (the channel's
end plane is one by construction, a voxel at exactly the channel's radius another) is
inside whatever rounding its coordinates took, so F and the derived channel depth do not
change with the grid's origin (e.g. a mask's zero padding); float rounding of a grid
coordinate is ~1e-17 m."""
DEFAULT_BORE_MM = 8.0
"""Screw-hole bore diameter of the published cup [mm] (1 mm radial clearance to a 6 mm tube)."""


@dataclass(frozen=True)
class CollisionSettings:
    """The ``[collision]`` geometry of a scenario, SI.

    Attributes:
        enabled: Collision-aware reach (and later sweeps and control) is on.
        sdm_radius: Outer radius of the SDM tube [m].
        sdm_length: Length of the SDM [m] (the body model's reference, see kinematics/body.py).
        shaft_radius: Outer radius of the rigid shaft [m].
        body_in: "lesion" or "cleared" (see the module doc).
        channel_clearance: Radial clearance of the drilled channel to the shaft [m].
        channel_depth: Depth of the channel's end along the hole axis from the RCM [m];
            None: derived from the lesion.
        cup_thickness: Thickness of the cup's wall [m].
        bore_radii: Bore radius of each hole [m] (hole 0 first).
    """

    enabled: bool
    sdm_radius: float
    sdm_length: float
    shaft_radius: float
    body_in: str
    channel_clearance: float
    channel_depth: float | None
    cup_thickness: float
    bore_radii: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.body_in not in BODY_IN:
            raise InputError(f"body_in must be one of {', '.join(BODY_IN)}, got {self.body_in!r}")
        if not self.bore_radii:
            raise InputError("bore_radii needs one radius per hole")
        widest = max(self.sdm_radius, self.shaft_radius)
        for i, rb in enumerate(self.bore_radii):
            if not widest < rb:
                part = "SDM" if self.sdm_radius >= self.shaft_radius else "shaft"
                raise ScenarioError(
                    f"the {part} ({2e3 * widest:g} mm wide) does not pass through hole {i}'s bore "
                    f"({2e3 * rb:g} mm): the body is wider than the hole")
        if self.sdm_radius > self.channel_radius:
            raise ScenarioError(
                f"the SDM ({2e3 * self.sdm_radius:g} mm wide) is wider than the drilled channel "
                f"({2e3 * self.channel_radius:g} mm = shaft + 2 x clearance): it cannot follow the shaft")

    @classmethod
    def from_settings(cls, settings: ScenarioSettings, origin: str) -> CollisionSettings:
        """From a scenario's settings (checked by the schema's ranges), cross-key checks here."""
        c = settings.collision
        sdm_r = 0.5 * c.sdm_diameter
        shaft_r = 0.5 * c.shaft_diameter if c.shaft_diameter is not None else sdm_r
        try:
            return cls(enabled=c.enabled, sdm_radius=sdm_r, sdm_length=c.sdm_length,
                       shaft_radius=shaft_r, body_in=c.body_in, channel_clearance=c.channel_clearance,
                       channel_depth=c.channel_depth, cup_thickness=c.cup_thickness,
                       bore_radii=tuple(0.5 * h.bore_diameter for h in settings.holes))
        except (ScenarioError, InputError) as err:
            raise ScenarioError(f"{origin}: [collision]: {err}") from None

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> CollisionSettings:
        return cls.from_settings(scenario.settings, scenario.origin)

    @property
    def channel_radius(self) -> float:
        """Radius of the drilled channel [m]: the shaft's plus the clearance."""
        return self.shaft_radius + self.channel_clearance

    def epsilon(self, index: int) -> float:
        """RCM tolerance of hole ``index`` [m] with collisions on: bore radius - shaft radius."""
        return self.bore_radii[index] - self.shaft_radius

    def cup_tilt_limit(self, index: int) -> float:
        """Largest shaft tilt [rad] through hole ``index``'s bore: the root of
        ``(t/2) tan(psi) + r_s / cos(psi) = R_b`` (increasing in psi)."""
        rb, rs, half = self.bore_radii[index], self.shaft_radius, 0.5 * self.cup_thickness
        if half == 0.0:
            return math.acos(min(1.0, rs / rb))
        lo, hi = 0.0, 0.5 * math.pi - 1e-9
        for _ in range(80):  # bisection to round-off
            mid = 0.5 * (lo + hi)
            if half * math.tan(mid) + rs / math.cos(mid) <= rb:
                lo = mid
            else:
                hi = mid
        return lo


@dataclass(frozen=True, eq=False)
class Cavity:
    """What the cutter has removed (``body_in = "cleared"``): the balls of ``radius`` [m]
    about the cut tip positions ``tips`` (N, 3) [m], world frame (N may be 0: nothing cut
    yet); with ``within_lesion``, only their part in the lesion (the cutter removes no bone:
    the bound of cleared reach). Immutable: a grown cavity is a new value (:meth:`grown`)."""

    tips: np.ndarray
    radius: float
    within_lesion: bool = False

    def __post_init__(self) -> None:
        tips = np.array(self.tips, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(tips)):
            raise InputError("the cavity's tip positions must be finite")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise InputError(f"the cavity's cutter radius must be positive, got {self.radius!r}")
        tips.setflags(write=False)
        object.__setattr__(self, "tips", tips)

    def grown(self, tips: np.ndarray) -> Cavity:
        """This cavity and the balls about ``tips`` (M, 3) [m] more."""
        return Cavity(np.vstack((self.tips, np.asarray(tips, dtype=float).reshape(-1, 3))), self.radius,
                      self.within_lesion)

    def contains(self, points: np.ndarray, shrink: float = 0.0) -> np.ndarray:
        """Bool per world point (N, 3): within ``radius - shrink`` of a cut tip."""
        from scipy.spatial import cKDTree

        p = np.asarray(points, dtype=float).reshape(-1, 3)
        if self.tips.shape[0] == 0 or self.radius - shrink <= 0.0:
            return np.zeros(p.shape[0], dtype=bool)
        d, _ = cKDTree(self.tips).query(p, distance_upper_bound=self.radius - shrink)
        return np.isfinite(d)


def check_same_grid(lesion: Lesion, mask: Lesion, *, tol: float = 1e-3) -> np.ndarray:
    """The integer offset (3,) of ``mask``'s voxel (0, 0, 0) in ``lesion``'s voxel indices;
    an InputError (one line) when the mask lies on another grid (other axes or voxel
    edges, or an origin off the lesion's lattice)."""
    a, b = lesion.affine[:3, :3], mask.affine[:3, :3]
    if not np.allclose(a, b, rtol=0.0, atol=tol * float(np.min(np.linalg.norm(a, axis=0)))):
        ea, eb = (np.linalg.norm(m, axis=0) * 1e3 for m in (a, b))
        raise InputError(
            f"{mask.source}: the free-space mask lies on another grid than the lesion (voxel edges "
            f"{np.round(eb, 4).tolist()} mm against {np.round(ea, 4).tolist()} mm, or other axes): "
            "give it on the lesion's grid")
    offset = lesion.world_to_index(mask.affine[:3, 3])[0]
    k = np.rint(offset)
    if float(np.max(np.abs(offset - k))) > tol:
        raise InputError(
            f"{mask.source}: the free-space mask lies on another grid than the lesion (its voxel "
            f"centres fall between the lesion's, offset {np.round(offset - k, 3).tolist()} voxel): "
            "give it on the lesion's grid")
    return k.astype(np.int64)


class FreeSpace:
    """The free space F of one hole and its signed distance field (see the module doc).

    Args:
        settings: The collision geometry.
        index: The hole's index (its bore radius).
        hole: The hole's frame.
        lesion: The lesion (world frame); its grid's axes must be orthogonal.
        free_space: An optional CT free-space mask on the lesion's grid.
        cavity: ``body_in = "cleared"``: the lesion is not free, only what the cutter has
            removed (the cells whose cube lies inside the cavity). None: the lesion is free.
        cell: Largest cell edge of the distance field [m].
        cell_budget: If given, the most cells the grid may have: where ``cell`` would give
            more, the cells are the finest coarser ones (fewer splits of the lesion's voxel)
            that fit.
        reach: Farthest distance from the RCM any part of the tool gets [m]: the part of the
            mask beyond it is not needed.
    """

    def __init__(self, settings: CollisionSettings, index: int, hole: HoleFrame, lesion: Lesion, *,
                 free_space: Lesion | None = None, cell: float = 0.5e-3, reach: float = 0.2,
                 cavity: Cavity | None = None, cell_budget: int | None = None) -> None:
        self.settings = settings
        self.index = index
        self.hole = hole
        self.lesion = lesion
        self.cavity = cavity
        self.half_thickness = 0.5 * settings.cup_thickness
        self.bore_radius = settings.bore_radii[index]
        self.channel_radius = settings.channel_radius
        a = lesion.affine[:3, :3]
        edges = np.linalg.norm(a, axis=0)
        gram = (a.T @ a) / np.outer(edges, edges)
        if not np.allclose(gram, np.eye(3), atol=1e-6):
            raise InputError(
                f"{lesion.source}: collision-aware reach needs a lesion grid with orthogonal axes")
        # The lesion in this hole's frame: voxel index -> hole-frame position.
        to_hole = np.linalg.inv(hole.matrix) @ lesion.affine
        pts = hole.to_hole(lesion.points())
        rho = np.hypot(pts[:, 0], pts[:, 1])
        self.channel_message: str | None = None
        self.channel_depth = self._channel_depth(pts, rho, float(edges.max()))
        # Fine cells: each lesion voxel split k times per axis.
        k = np.maximum(1, np.ceil(edges / cell - 1e-9)).astype(np.int64)
        self.cell = edges / k
        # The box, in lesion voxel indices (inclusive): lesion, channel, nearby mask.
        boxes = [np.array([lesion.indices.min(axis=0), lesion.indices.max(axis=0)], dtype=float)]
        inv = np.linalg.inv(to_hole)
        if self.channel_depth is not None:
            ends = np.array([[0, 0, self.half_thickness], [0, 0, self.channel_depth]])
            ring = np.array([[x, y, 0.0] for x in (-1, 1) for y in (-1, 1)]) * self.channel_radius
            cpts = (ends[:, None, :] + ring[None]).reshape(-1, 3)
            cidx = cpts @ inv[:3, :3].T + inv[:3, 3]
            boxes.append(np.array([cidx.min(axis=0), cidx.max(axis=0)]))
        mask_idx = None
        if free_space is not None:
            offset = check_same_grid(lesion, free_space)
            midx = free_space.indices + offset
            mpts = midx @ to_hole[:3, :3].T + to_hole[:3, 3]
            near = (np.linalg.norm(mpts, axis=1) <= reach) & (mpts[:, 2] >= -self.half_thickness)
            mask_idx = midx[near]
            if len(mask_idx):
                boxes.append(np.array([mask_idx.min(axis=0), mask_idx.max(axis=0)], dtype=float))
        lo = np.floor(np.min([b[0] for b in boxes], axis=0)).astype(np.int64)
        hi = np.ceil(np.max([b[1] for b in boxes], axis=0)).astype(np.int64)
        pad = int(np.ceil((max(settings.sdm_radius, settings.shaft_radius) + 2 * edges.max()) / edges.min()))
        lo -= pad
        hi += pad
        shape = (hi - lo + 1) * k
        while cell_budget is not None and int(np.prod(shape)) > cell_budget and int(k.max()) > 1:
            k = np.maximum(1, k - 1)  # one split fewer per axis
            shape = (hi - lo + 1) * k
        self.cell = edges / k
        if int(np.prod(shape)) > MAX_VOXELS:
            raise InputError(
                f"{lesion.source}: the free-space grid of hole {index} would have "
                f"{int(np.prod(shape))} cells "
                f"(at most {MAX_VOXELS}): use coarser cells")
        # Fine cell (i, j, l) centre = lesion voxel (lo + (i + 1/2) / k - 1/2) ...
        fine = np.array(to_hole, dtype=float)
        fine[:3, :3] = to_hole[:3, :3] / k
        fine[:3, 3] = to_hole[:3, 3] + to_hole[:3, :3] @ (lo + (0.5 / k) - 0.5)
        self.affine_hole = fine  # fine cell index -> hole-frame position
        self._to_index = np.linalg.inv(fine)
        self.shape = tuple(int(s) for s in shape)
        free = np.zeros(self.shape, dtype=bool)
        self._paint(free, lesion.indices - lo, k)
        in_lesion = free.copy() if cavity is not None and cavity.within_lesion else None
        if cavity is not None:
            free[:] = False
        if mask_idx is not None and len(mask_idx):
            self._paint(free, mask_idx - lo, k)
        centres = self._cell_centres()
        free |= self._primitive_free(centres).reshape(self.shape)
        if cavity is not None and cavity.tips.shape[0]:
            # A cell is cleared when its whole cube lies inside a cutter ball (its centre
            # within r - half its diagonal of a cut tip): the voxelised F stays inside the cavity.
            half_diag = 0.5 * float(np.linalg.norm(self.cell))
            tips = hole.to_hole(cavity.tips)
            lo_t, hi_t = tips.min(axis=0) - cavity.radius, tips.max(axis=0) + cavity.radius
            near = np.all((centres >= lo_t) & (centres <= hi_t), axis=1)
            if near.any():
                from scipy.spatial import cKDTree

                d, _ = cKDTree(tips).query(centres[near], distance_upper_bound=cavity.radius - half_diag)
                cut = np.zeros(len(centres), dtype=bool)
                cut[np.flatnonzero(near)[np.isfinite(d)]] = True
                cut = cut.reshape(self.shape)
                free |= cut if in_lesion is None else cut & in_lesion
        self.free = free
        # The exact and the certified fields' nodes are the cells' corners (vertex v is the
        # lower corner of cell v). The fields are built when first read: reach reads only
        # its own (reach_view), the controller the certified one.
        self.field_to_index = self._to_index.copy()
        self.field_to_index[:3, 3] += 0.5
        self.certified_to_index = self.field_to_index
        for arr in (self.free, self.field_to_index):
            arr.setflags(write=False)

    @functools.cached_property
    def exact_field(self) -> np.ndarray:
        """F's exact field at the cells' corners (:func:`vertex_distance`)."""
        out = vertex_distance(self.free, self.cell)
        out.setflags(write=False)
        return out

    @functools.cached_property
    def field(self) -> np.ndarray:
        """The field :meth:`clearance` and :class:`~.collision_search.CollisionSearch` read
        (nodes by ``field_to_index``): :attr:`exact_field`, or another in a view
        (:meth:`reach_view`, :meth:`certified_view`)."""
        return self.exact_field

    @functools.cached_property
    def excess(self) -> InterpolationExcess:
        return InterpolationExcess.of(self.cell)

    @functools.cached_property
    def certified(self) -> np.ndarray:
        """The certified field at the cells' corners (:func:`certified_field`)."""
        out = certified_field(self.exact_field, self.cell, self.excess)
        out.setflags(write=False)
        return out

    @functools.cached_property
    def centre_field(self) -> np.ndarray:
        """Reach's field (shape ``self.shape``, nodes at the cells' centres): the Euclidean
        distance transform between cell centres less half a cell (see :meth:`reach_view`)."""
        from scipy import ndimage

        free = self.free
        if free.all():
            out = np.full(self.shape, 1.0)
        else:
            h = 0.5 * float(self.cell.min())
            out = ndimage.distance_transform_edt(free, sampling=self.cell)
            out -= h
            outside = ndimage.distance_transform_edt(~free, sampling=self.cell)
            np.copyto(out, h - outside, where=~free)
            del outside
        out.setflags(write=False)
        return out

    def reach_view(self) -> FreeSpace:
        """This free space with reach's field in place of the exact one: ``field`` is
        :attr:`centre_field` (nodes at the cells' centres, ``field_to_index`` theirs), so
        :meth:`clearance` and :class:`~.collision_search.CollisionSearch` read it (the
        certified field stays the certified one). Collision-aware reach, cleared reach and a
        sweep's family bound search on it; nothing that the controller must hold does. Reach's field lies up to ~0.6 cell
        above the exact distance to the voxelised bone near a wall, which about offsets
        what the voxelised channel's bone cells take from the cylinder where its wall opens
        into the lesion (up to ~0.7 cell; README, collision-aware reach): reach on it agrees with a dense sampler of the tube's
        exact surface within 1 point (benchmarks/bench_collision_reach.py), on the exact
        field it was 3 points short."""
        return self._view(self.centre_field, self._to_index)

    def certified_view(self) -> FreeSpace:
        """This free space with the certified field as :attr:`field` (a sweep's certified
        family bound searches on it)."""
        return self._view(self.certified, self.certified_to_index)

    def _view(self, field: np.ndarray, to_index: np.ndarray) -> FreeSpace:
        import copy

        view = copy.copy(self)  # the fields built so far come along (the instance's dict)
        view.field, view.field_to_index = field, to_index
        return view

    @property
    def allowance(self) -> float:
        """The most the certified field lies below the exact one [m]: the interpolation's
        largest overestimate next to the wall (:class:`InterpolationExcess`, 0.26 cell)."""
        return self.excess.at_wall

    # -- geometry ------------------------------------------------------------------------
    def _channel_depth(self, pts: np.ndarray, rho: np.ndarray, voxel: float) -> float | None:
        s = self.settings
        r = self.channel_radius
        if s.channel_depth is not None:
            met = (rho <= r + 0.5 * voxel) & (pts[:, 2] <= s.channel_depth + 0.5 * voxel)
            if not met.any():
                near_axis = rho <= r + 0.5 * voxel
                nearest = float(pts[near_axis, 2].min()) if near_axis.any() else None
                where = (f"the lesion starts {nearest * 1e3:.1f} mm along its axis" if nearest is not None
                         else "its axis misses the lesion")
                raise InputError(
                    f"the drilled channel of hole {self.index} ({s.channel_depth * 1e3:g} mm deep, "
                    f"{2e3 * r:g} mm wide) misses the lesion: {where}")
            return max(s.channel_depth, self.half_thickness)
        on_axis = rho <= r + _TIE
        if not on_axis.any():
            self.channel_message = (
                f"hole {self.index}'s axis misses the lesion by {float(rho.min() - r) * 1e3:.1f} mm: "
                "no channel can be drilled to it along the axis")
            return None
        z = pts[on_axis, 2]
        # Into the lesion by one channel radius (the channel opens fully into a lesion surface
        # curved no tighter than itself), and at least to the first depth at which the lesion
        # holds the channel's whole disc (a surface oblique to the axis or a fringe in front
        # of the lesion would leave a lip of bone at the channel's end), but not beyond the
        # lesion's last voxel on the axis.
        depth = float(z.min()) + r
        opens = self._disc_opens(np.unique(z), r)
        if opens is not None:
            depth = max(depth, opens)
        return max(min(depth, float(z.max())), self.half_thickness)

    def _disc_opens(self, depths: np.ndarray, r: float) -> float | None:
        """The first of ``depths`` (ascending, hole frame [m]) at which the disc of radius
        ``r`` about the axis lies in lesion voxels (sampled: 81 points on 5 rings, off the
        grid's axes so that none lies on a voxel's face), None if none."""
        rings = ((0.0, 1), (0.25, 8), (0.5, 16), (0.75, 24), (0.999, 32))
        disc = np.array([(f * r * math.cos(a), f * r * math.sin(a)) for f, n in rings
                         for a in 0.1234 + 2 * math.pi * np.arange(n) / n])
        for start in range(0, len(depths), 64):
            d = depths[start:start + 64]
            pts = np.column_stack((np.tile(disc, (len(d), 1)), np.repeat(d, len(disc))))
            inside = self.lesion.contains(self.hole.to_world(pts)).reshape(len(d), len(disc)).all(axis=1)
            if inside.any():
                return float(d[int(np.argmax(inside))])
        return None

    def _cell_centres(self) -> np.ndarray:
        idx = np.indices(self.shape).reshape(3, -1).T
        return idx @ self.affine_hole[:3, :3].T + self.affine_hole[:3, 3]

    @staticmethod
    def _paint(free: np.ndarray, coarse: np.ndarray, k: np.ndarray) -> None:
        """Mark the fine cells of coarse voxels ``coarse`` (N, 3) (box indices) free."""
        for off in np.ndindex(*(int(v) for v in k)):
            f = coarse * k + np.array(off)
            ok = np.all((f >= 0) & (f < np.array(free.shape)), axis=1)
            f = f[ok]
            free[f[:, 0], f[:, 1], f[:, 2]] = True

    def _primitive_free(self, p: np.ndarray) -> np.ndarray:
        """In the cavity, the bore or the channel (hole-frame points (N, 3))."""
        rho = np.hypot(p[:, 0], p[:, 1])
        z = p[:, 2]
        t = self.half_thickness
        out = (z < -t) | ((np.abs(z) <= t + _TIE) & (rho <= self.bore_radius + _TIE))
        if self.channel_depth is not None:
            out |= (z >= t - _TIE) & (z <= self.channel_depth + _TIE) & (rho <= self.channel_radius + _TIE)
        return out

    # -- queries -------------------------------------------------------------------------
    def contains(self, points_hole: np.ndarray) -> np.ndarray:
        """Bool per hole-frame point (N, 3): it lies in F, from the primitives and the voxels
        themselves (no distance field): the cavity, bore, channel, a lesion or mask voxel."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        out = self._primitive_free(p)
        idx = np.rint(p @ self._to_index[:3, :3].T + self._to_index[:3, 3]).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        i = idx[ok]
        out[ok] |= self.free[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def clearance(self, points_hole: np.ndarray, *, certified: bool = False) -> np.ndarray:
        """Signed distance [m] of hole-frame points (..., 3) to bone: > 0 in F. Beyond the
        field's box only the channel is free. By :attr:`field` (F's exact field: its
        interpolant lies at most :attr:`allowance` above the exact distance to the voxelised
        bone; another in a view); with ``certified``, by the certified field (the free-space
        fixture's), which never lies above it."""
        field, to_index = ((self.certified, self.certified_to_index) if certified
                           else (self.field, self.field_to_index))
        from . import collision_kernel  # the compiled path (the same formulas, to rounding)

        # The compiled path has no ring term: it is the same only where the bore is at least
        # the channel (then the ring is never nearer than the channel's rim).
        if self.channel_depth is None or self.bore_radius >= self.channel_radius:
            fast = collision_kernel.clearance(field, to_index, self.channel_depth,
                                              self.channel_radius, points_hole)
            if fast is not None:
                return fast
        p = np.asarray(points_hole, dtype=float)
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        m = to_index
        out = _trilinear(field, p @ m[:3, :3].T + m[:3, 3])
        if self.channel_depth is not None:
            rho = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
            ch = np.minimum(self.channel_radius - rho, self.channel_depth - p[:, 2])
            # The cup's wall ring |z| <= t/2, rho >= R_b (negative inside): under the channel's
            # rim where the bore is narrower than the channel.
            t = self.half_thickness
            ring = np.hypot(np.maximum(self.bore_radius - rho, 0.0), np.maximum(np.abs(p[:, 2]) - t, 0.0))
            ring = np.where((np.abs(p[:, 2]) <= t) & (rho >= self.bore_radius), self.bore_radius - rho, ring)
            out = np.maximum(out, np.minimum(ch, ring))
        return out.reshape(shape)


def _trilinear(field: np.ndarray, idx: np.ndarray, outside: float = -1.0) -> np.ndarray:
    """Trilinear interpolation of ``field`` at fractional indices (N, 3); ``outside`` beyond
    the grid (a point less than a cell outside takes the border cells' values)."""
    n = np.array(field.shape)
    i0 = np.floor(idx).astype(np.intp)
    inside = np.all((i0 >= -1) & (i0 < n), axis=1)
    i0 = np.clip(i0, 0, n - 2)
    fr = np.clip(idx - i0, 0.0, 1.0)
    flat = field.ravel()
    s0, s1 = int(n[1] * n[2]), int(n[2])
    base = i0[:, 0] * s0 + i0[:, 1] * s1 + i0[:, 2]
    fx, fy, fz = fr[:, 0], fr[:, 1], fr[:, 2]
    c00 = flat[base] * (1 - fz) + flat[base + 1] * fz
    c01 = flat[base + s1] * (1 - fz) + flat[base + s1 + 1] * fz
    c10 = flat[base + s0] * (1 - fz) + flat[base + s0 + 1] * fz
    c11 = flat[base + s0 + s1] * (1 - fz) + flat[base + s0 + s1 + 1] * fz
    out = (c00 * (1 - fy) + c01 * fy) * (1 - fx) + (c10 * (1 - fy) + c11 * fy) * fx
    return np.where(inside, out, outside)


# -- the distance field ---------------------------------------------------------------------
def vertex_distance(free: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """The exact signed distance [m] from every cell corner to the voxelised bone: shape
    ``free.shape + 1`` per axis, corner ``v`` the lower corner of cell ``v``; positive in
    F, negative inside bone, 0 on corners that touch both. Cells beyond the grid are bone.

    Exact because the nearest point of an axis-aligned cell to a grid corner is a corner of
    that cell (the clamp of a lattice point into a lattice box lies on the lattice): the
    distance from a corner to the union of bone cells is the Euclidean distance transform on
    the corner lattice to the corners that touch a bone cell (anisotropic cells alike)."""
    from scipy import ndimage

    n = free.shape
    padded = np.pad(free, 1, constant_values=False)
    all_free = np.ones(tuple(s + 1 for s in n), dtype=bool)
    any_free = np.zeros_like(all_free)
    for a, b, c in np.ndindex(2, 2, 2):
        view = padded[a:a + n[0] + 1, b:b + n[1] + 1, c:c + n[2] + 1]
        all_free &= view
        any_free |= view
    del padded
    field = ndimage.distance_transform_edt(all_free, sampling=cell)
    if not any_free.all():
        field -= ndimage.distance_transform_edt(~any_free, sampling=cell)
    return np.asarray(field, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class InterpolationExcess:
    """How far the trilinear interpolation of :func:`vertex_distance` can lie above the exact
    distance to the voxelised bone, as a non-increasing function ``E(D)`` of the exact
    distance ``D`` [m].

    **Why one cell suffices.** The exact distance ``f`` is ``min_b d_b`` over the bone cells
    ``b`` (``d_b`` the distance to cell ``b``), and ``f <= d_b`` at every corner (at bone
    corners ``f <= 0``). Trilinear weights are non-negative, so the interpolant ``I f <= I
    d_b`` for every ``b``; for ``b`` the bone cell nearest to ``p``, ``I f(p) - f(p) <= I d_b(p)
    - d_b(p)``: the excess of one isolated cell, at the distance ``f(p)`` from it. ``E(D)`` is
    that single cell's largest excess over the points at least ``D`` from it.

    **How it is found.** Over the cells of one octant within ``reach`` cells of the bone cell
    (the cell's mirror symmetry gives the others), the excess is smooth inside each cell
    (the trilinear polynomial less the distance, whose pieces change only on cell faces); its
    largest value per cell is searched on 9^3 points and refined by a pattern search, plus
    ``slack`` (0.005 cell) for what the search may miss. Beyond the octant box (distance at
    least ``(reach - 1) h``) the bound of a convex function is used: ``d_b`` is convex with
    every second derivative at most ``1 / d``, so the excess is at most ``sum_a h_a^2 / (8
    (D - |diag|))``. For cubic cells: 0.26 cell at the wall (the cell diagonally off a bone
    corner, at its centre), 0.12 cell 3 cells off, 0.02 cell 18 cells off.

    Attributes:
        reach_d: Per searched cell, the largest distance [m] of its points (sorted descending).
        reach_e: The running largest excess [m] over the cells up to each (non-decreasing).
        cell: The cell edges [m].
    """

    reach_d: np.ndarray
    reach_e: np.ndarray
    cell: tuple[float, float, float]

    REACH = 10
    SAMPLES = 9
    SLACK = 0.005

    @classmethod
    def of(cls, cell: np.ndarray) -> InterpolationExcess:
        return _excess(tuple(float(c) for c in cell))

    @property
    def at_wall(self) -> float:
        """``E(0)``, the largest excess [m]."""
        return float(self(np.zeros(1))[0])

    def tail(self, d: np.ndarray) -> np.ndarray:
        """The convex bound at distance ``d`` (inf where it does not apply)."""
        h = np.asarray(self.cell)
        diag = float(np.linalg.norm(h))
        gap = np.asarray(d, dtype=float) - diag
        with np.errstate(divide="ignore"):
            return np.where(gap > 0.0, float(np.sum(h * h)) / (8.0 * np.where(gap > 0, gap, 1.0)), np.inf)

    def __call__(self, d: np.ndarray) -> np.ndarray:
        """``E(D)`` [m] at exact distances ``d`` [m] (any shape)."""
        d = np.asarray(d, dtype=float)
        h = np.asarray(self.cell)
        box = (self.REACH - 1) * float(h.min())
        # the searched cells whose farthest point lies at least d away
        k = np.searchsorted(-self.reach_d, -d, side="right")
        near = np.where(k > 0, self.reach_e[np.maximum(k - 1, 0)], 0.0)
        return np.maximum(near, self.tail(np.maximum(d, box)))


def _cube_distance(p: np.ndarray, h: np.ndarray) -> np.ndarray:
    q = np.maximum(np.maximum(-p, p - h), 0.0)
    return np.sqrt(np.sum(q * q, axis=-1))


def _excess_at(p: np.ndarray, cell_lo: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The single bone cell [0, h]'s interpolation excess at points p (..., 3) in the
    lattice cells with lower corners cell_lo (..., 3)."""
    f = (p - cell_lo) / h
    out = np.zeros(p.shape[:-1])
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner, dtype=float)
        w = np.prod(np.where(c > 0, f, 1.0 - f), axis=-1)
        out += w * _cube_distance(cell_lo + c * h, h)
    return out - _cube_distance(p, h)


@functools.lru_cache(maxsize=16)
def _excess(cell: tuple[float, float, float]) -> InterpolationExcess:
    h = np.asarray(cell, dtype=float)
    reach, s = InterpolationExcess.REACH, InterpolationExcess.SAMPLES
    lo = np.stack(np.meshgrid(*(np.arange(reach),) * 3, indexing="ij"), -1).reshape(-1, 3) * h
    u = (np.arange(s) + 0.5) / s
    g = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    best_e = np.empty(len(lo))
    best_p = np.empty((len(lo), 3))
    for start in range(0, len(lo), 64):
        c = lo[start:start + 64, None, :]
        p = c + g[None] * h
        e = _excess_at(p, np.broadcast_to(c, p.shape), h)
        i = np.argmax(e, axis=1)
        best_e[start:start + 64] = e[np.arange(len(i)), i]
        best_p[start:start + 64] = p[np.arange(len(i)), i]
    # pattern search from each cell's best sample, inside its cell
    step = 0.5 / s
    dirs = np.vstack((np.eye(3), -np.eye(3)))
    for _ in range(12):
        for dv in dirs:
            trial = np.clip(best_p + dv * step * h, lo, lo + h)
            e = _excess_at(trial, lo, h)
            better = e > best_e
            best_e[better], best_p[better] = e[better], trial[better]
        step *= 0.6
    far = _cube_distance(lo + h, h)  # the cell's corner farthest from the bone cell
    order = np.argsort(-far, kind="stable")
    e = np.maximum.accumulate(np.maximum(best_e[order], 0.0) + InterpolationExcess.SLACK * float(h.max()))
    out = InterpolationExcess(far[order], e, cell)
    for arr in (out.reach_d, out.reach_e):
        arr.setflags(write=False)
    return out


def certified_field(field: np.ndarray, cell: np.ndarray, excess: InterpolationExcess) -> np.ndarray:
    """``field`` (corner values, :func:`vertex_distance`) less, per corner, the largest
    excess over its adjacent cells, so that the trilinear interpolant of the result never
    exceeds the exact distance to the voxelised bone where that distance is >= 0.

    Per cell ``C``: every point lies within ``|diag| / 2`` of a corner, so its exact
    distance is at least ``m_C - |diag| / 2`` (``m_C`` the least corner value; the distance
    is 1-Lipschitz), and its excess at most ``e_C = E(m_C - |diag| / 2)``. A corner takes off
    the largest ``e_C`` of its (up to eight) cells, cells beyond the grid ``E(0)``; the
    interpolant in ``C`` then lies at least ``e_C`` below ``I f``. Inside bone every corner of
    the point's cell is <= 0, so the result stays < 0 there."""
    n = tuple(s - 1 for s in field.shape)
    least = field[:n[0], :n[1], :n[2]].copy()
    for a, b, c in list(np.ndindex(2, 2, 2))[1:]:
        np.minimum(least, field[a:a + n[0], b:b + n[1], c:c + n[2]], out=least)
    least -= 0.5 * float(np.linalg.norm(cell))
    cells = excess(least)
    del least
    padded = np.pad(cells, 1, constant_values=excess.at_wall)
    del cells
    take = padded[:n[0] + 1, :n[1] + 1, :n[2] + 1].copy()
    for a, b, c in list(np.ndindex(2, 2, 2))[1:]:
        np.maximum(take, padded[a:a + n[0] + 1, b:b + n[1] + 1, c:c + n[2] + 1], out=take)
    del padded
    np.subtract(field, take, out=take)
    return take
