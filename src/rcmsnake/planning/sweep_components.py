"""The connected components of a sweep's admissible set.

This module's one job: the admissible voxel centres (deep enough inside the lesion and
reachable) split into connected components (:func:`components`, ``scipy.ndimage.label``,
26-neighbours), with a lookup from any point to its component (:class:`Components`) and
the lesion voxels each can cut. The set splits at a neck thinner than the cutter or across
separate parts of a lesion; every component is planned. Components are numbered by the
lesion volume they can remove, largest first (not by their admissible voxels: a thin
component that removes much has few admissible voxels).
"""

from __future__ import annotations

import math

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .paths import HoleFrame
from .sweep_field import LesionField


@dataclass(frozen=True, eq=False)
class Components:
    """The connected components of the admissible set, on the lesion's voxel grid.

    Attributes:
        labels: Per voxel, its component (1 = the one that can remove most, ...; 0: not
            admissible).
        near: Per voxel, the component of the nearest admissible voxel within two voxels
            (0: none), so points between voxel centres find their component.
        sizes: Admissible voxels per component (index 0 unused).
        field: The lesion field the grid belongs to.
        owner: Per voxel, the component that can cut it (0: none): the lesion voxels within
            the cutter radius of the continuous admissible set, given to the component of
            the nearest admissible voxel centre.
        removable: Lesion voxels each component can cut (``owner`` counts; index 0 unused).
        margin: The plan's reach margin without bone (hole frame points -> margin [m], the
            model's own sign), if the planner gave it: the coverage's plannable band uses
            it instead of evaluating the model again (None: not given).
    """

    labels: np.ndarray
    near: np.ndarray
    sizes: np.ndarray
    field: LesionField
    owner: np.ndarray
    removable: np.ndarray
    margin: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def count(self) -> int:
        return int(self.sizes.shape[0] - 1)

    def label_at(self, points_world: np.ndarray) -> np.ndarray:
        idx = np.rint(self.field.index(points_world)).astype(np.int64)
        shape = np.array(self.near.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(idx.shape[0], dtype=self.near.dtype)
        out[ok] = self.near[tuple(idx[ok].T)]
        return out

    def voxels_hole(self, label: int, hole: HoleFrame) -> np.ndarray:
        """The component's admissible voxel centres, hole frame (N, 3)."""
        return hole.to_hole(self.field.centres(self.labels == label))


def components(field: LesionField, reach, hole: HoleFrame, inner: float, radius: float, *,
               margin: Callable[[np.ndarray], np.ndarray] | None = None) -> Components:
    """The admissible voxel centres (at least ``inner`` inside the lesion, ``reach`` (hole
    frame points -> margin) >= 0) and their connected components (26-neighbours), the one
    that can cut most of the lesion (a cutter of ``radius``) first (``margin``: kept as
    :attr:`Components.margin`)."""
    from scipy import ndimage

    adm = field.sdf >= inner
    if adm.any():
        idx = np.argwhere(adm)
        centres = hole.to_hole(field.centres(adm))
        ok = reach(centres) >= 0.0
        adm[tuple(idx[~ok].T)] = False
    lab, n = ndimage.label(adm, structure=np.ones((3, 3, 3), dtype=bool))
    if not n:
        zero = np.zeros(1, dtype=np.int64)
        return Components(lab, lab, zero, field, np.zeros_like(lab), zero, margin)
    # The distances to the admissible centres on the box around them that holds every voxel
    # within radius + 2 voxels of one (farther voxels get neither an owner nor a near label).
    h = float(field.spacing.max())
    pad = int(math.ceil((radius + 2.0 * h) / float(field.spacing.min()))) + 1
    idx = np.argwhere(lab > 0)
    lo = np.maximum(idx.min(axis=0) - pad, 0)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, np.minimum(idx.max(axis=0) + pad + 1, lab.shape)))
    dist, nearest = ndimage.distance_transform_edt(lab[box] == 0, sampling=field.spacing, return_indices=True)
    nearest = tuple(nearest[k] + lo[k] for k in range(3))  # the grid's indices
    # An admissible centre with signed distance inner + e has all points within e of it
    # admissible (the signed distance is 1-Lipschitz): the cutter reaches up to e farther.
    excess = np.clip(field.sdf - inner, 0.0, float(field.spacing.min()))
    owner = np.zeros_like(lab)
    owner[box] = np.where(field.mask[box] & (dist <= radius + excess[nearest] + 1e-12), lab[nearest], 0)
    removable = np.bincount(owner.ravel(), minlength=n + 1)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    # Old labels by the volume they can remove, then by admissible voxels, largest first.
    order = np.lexsort((-sizes[1:], -removable[1:])) + 1
    relabel = np.zeros(n + 1, dtype=np.int32)
    relabel[order] = np.arange(1, n + 1, dtype=np.int32)
    lab, owner = relabel[lab], relabel[owner]
    near = np.zeros_like(lab)
    near_box = lab[nearest]
    near_box[dist > 2.0 * h] = 0
    near[box] = near_box
    return Components(lab, near, np.concatenate(([0], sizes[order])), field, owner,
                      np.concatenate(([0], removable[order])), margin)


