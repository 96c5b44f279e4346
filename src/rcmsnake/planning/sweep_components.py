"""The connected components of a sweep's admissible set.

This module's one job: the admissible voxel centres (deep enough inside the lesion and
reachable) split into connected components (:func:`components`, ``scipy.ndimage.label``,
26-neighbours), largest first, with a lookup from any point to its component
(:class:`Components`). The set splits at a neck thinner than the cutter or across
separate parts of a lesion; every component is planned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .paths import HoleFrame
from .sweep_field import LesionField


@dataclass(frozen=True, eq=False)
class Components:
    """The connected components of the admissible set, on the lesion's voxel grid.

    Attributes:
        labels: Per voxel, its component (1 = the largest, ...; 0: not admissible).
        near: Per voxel, the component of the nearest admissible voxel within two voxels
            (0: none), so points between voxel centres find their component.
        sizes: Admissible voxels per component (index 0 unused).
        field: The lesion field the grid belongs to.
    """

    labels: np.ndarray
    near: np.ndarray
    sizes: np.ndarray
    field: LesionField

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


def components(field: LesionField, reach, hole: HoleFrame, inner: float) -> Components:
    """The admissible voxel centres (at least ``inner`` inside the lesion, ``reach`` (hole
    frame points -> margin) >= 0) and their connected components (26-neighbours), largest first."""
    from scipy import ndimage

    adm = field.sdf >= inner
    if adm.any():
        idx = np.argwhere(adm)
        centres = hole.to_hole(field.centres(adm))
        ok = reach(centres) >= 0.0
        adm[tuple(idx[~ok].T)] = False
    lab, n = ndimage.label(adm, structure=np.ones((3, 3, 3), dtype=bool))
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    order = np.argsort(-sizes[1:], kind="stable") + 1  # old labels, largest first
    relabel = np.zeros(n + 1, dtype=np.int32)
    relabel[order] = np.arange(1, n + 1, dtype=np.int32)
    lab = relabel[lab]
    sizes = np.concatenate(([0], sizes[order]))
    if n:
        dist, nearest = ndimage.distance_transform_edt(lab == 0, sampling=field.spacing, return_indices=True)
        near = lab[tuple(nearest)]
        near[dist > 2.0 * float(field.spacing.max())] = 0
    else:
        near = lab
    return Components(lab, near, sizes, field)


