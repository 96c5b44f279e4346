"""Lesions segmented on CT: a closed triangle mesh or a voxel mask -> a voxel grid in the world.

This module's one job is to read a lesion and hold it as a :class:`Lesion`: a boolean voxel
grid with a 4x4 affine (voxel index -> world position [m] of the voxel centre), on which the
volume computations of ``rcmsnake reach`` and ``rcmsnake sweep`` run.

* Meshes (STL, OBJ, PLY) are read with ``trimesh`` (the ``[mesh]`` extra) and voxelised on
  a grid aligned with the hole frame by :mod:`~rcmsnake.planning.lesion_mesh`.
* Voxel masks are ``.npz`` files with ``mask`` (3-D, bool or 0/1) and ``affine`` (4x4, voxel
  index -> position in mm), or NIfTI images (``.nii``, ``.nii.gz``, read with ``nibabel``, the
  ``[nifti]`` extra; 0/1 values, the image's affine in mm), used on their own grid.

File coordinates are in mm, in the frame of hole 0 (``frame="hole"``, like paths) or in the
world (``frame="world"``). A lesion segmented on a CT in scanner coordinates is brought into the
world by a rigid CT-to-robot registration: ``to_world`` (a 4x4 matrix [mm], file -> world) or
``transform`` (an ITK transform file, see :func:`read_itk_transform`,
:mod:`~rcmsnake.planning.itk_transform`). A label map (integer
labels) gives one lesion with ``label=N``. The API is SI: positions [m], volumes [m^3].
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import DataFileError, InputError, RcmSnakeError
from ..fileio import atomic_file
from ..validation import METRES_LOOK_MM, finite_scalar, rigid_transform
from .itk_transform import read_itk_transform
from .paths import HoleFrame, rotate_points

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

__all__ = ["FRAMES", "MAX_VOXELS", "MESH_SUFFIXES", "Lesion", "load_lesion", "read_itk_transform",
           "write_lesion_npz"]

FRAMES = ("hole", "world")
MESH_SUFFIXES = (".stl", ".obj", ".ply")
MAX_VOXELS = 1 << 25
"""A lesion grid with more voxels than this (33.5 million, 0.5 mm voxels over a 16 cm cube)
is refused: its masks and point lists would not fit in memory alongside a run."""
_IMPLAUSIBLE_MM = 2000.0  # [mm]: a lesion wider than the arm's reach is a unit mistake


@dataclass(frozen=True, eq=False)
class Lesion:
    """A lesion segmented on CT, as a voxel grid in the world frame [m].

    Attributes:
        mask: (nx, ny, nz) bool, read-only: voxel inside the lesion.
        affine: (4, 4), read-only: voxel index (i, j, k, 1) -> world position [m] of the
            voxel centre.
        source: The file it came from (for messages).
        mesh: The surface in the world frame [m] when read from a mesh, else None.
        frame: The frame the file's coordinates were read in ("hole" or "world"), or None
            when unknown or brought in by a CT-to-robot transform (used to hint at a frame
            slip when the lesion is out of reach).
    """

    mask: np.ndarray
    affine: np.ndarray
    source: str
    mesh: trimesh.Trimesh | None = None
    frame: str | None = None
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        mask = np.asarray(self.mask)
        if mask.ndim != 3 or mask.dtype != bool:
            raise InputError(f"lesion mask must be a 3-D bool array, got {mask.dtype} {mask.shape}")
        affine = np.array(self.affine, dtype=float)
        _check_affine(affine, f"{self.source}: lesion affine")
        if mask.flags.writeable:
            mask = mask.copy()  # never alias the caller's array
        for arr in (mask, affine):
            arr.setflags(write=False)
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "affine", affine)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nx, ny, nz)."""
        return self.mask.shape

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel [m^3]: |det(affine[:3, :3])|."""
        return abs(float(np.linalg.det(self.affine[:3, :3])))

    @property
    def voxel_count(self) -> int:
        """Number of inside voxels."""
        if "count" not in self._cache:
            self._cache["count"] = int(np.count_nonzero(self.mask))
        return int(self._cache["count"])

    @property
    def volume(self) -> float:
        """Lesion volume [m^3]: inside voxels times the voxel volume."""
        return self.voxel_count * self.voxel_volume

    @property
    def indices(self) -> np.ndarray:
        """(N, 3) int voxel indices of the inside voxels, ``np.argwhere(mask)`` order (read-only)."""
        if "indices" not in self._cache:
            idx = np.argwhere(self.mask)
            idx.setflags(write=False)
            self._cache["indices"] = idx
        return self._cache["indices"]

    def points(self) -> np.ndarray:
        """(N, 3) world centres [m] of the inside voxels, in ``np.argwhere(mask)`` order."""
        if "points" not in self._cache:
            pts = self.index_to_world(self.indices)
            pts.setflags(write=False)
            self._cache["points"] = pts
        return self._cache["points"]

    def grid_points(self) -> np.ndarray:
        """(nx * ny * nz, 3) world centres [m] of every voxel, C order."""
        idx = np.indices(self.shape).reshape(3, -1).T
        return self.index_to_world(idx)

    def index_to_world(self, indices: np.ndarray) -> np.ndarray:
        """Voxel indices (N, 3) -> world centres [m] (N, 3)."""
        a = self.affine
        return rotate_points(np.asarray(indices, dtype=float), a[:3, :3]) + a[:3, 3]

    def world_to_index(self, points_world: object) -> np.ndarray:
        """World points (N, 3) [m] -> fractional voxel indices (N, 3)."""
        pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
        if "inverse" not in self._cache:
            self._cache["inverse"] = np.linalg.inv(self.affine)
        inv = self._cache["inverse"]
        return rotate_points(pts, inv[:3, :3]) + inv[:3, 3]

    def contains(self, points_world: object) -> np.ndarray:
        """Bool per world point [m] (N, 3) or (3,): it lies in an inside voxel (nearest voxel)."""
        arr = np.asarray(points_world, dtype=float)
        if arr.shape[-1:] != (3,) or arr.ndim not in (1, 2):
            raise InputError(f"points must have shape (N, 3) or (3,), got {arr.shape}")
        idx = np.rint(self.world_to_index(arr))
        finite = np.all(np.isfinite(idx), axis=1)
        shape = np.array(self.shape)
        ok = finite & np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        i = idx[ok].astype(np.intp)
        out[ok] = self.mask[i[:, 0], i[:, 1], i[:, 2]]
        return out[0] if arr.ndim == 1 else out


# --------------------------------------------------------------------------- reading
def load_lesion(path: str | os.PathLike[str], *, frame: str | None = None, hole: HoleFrame,
                voxel: float = 0.5e-3, margin: float = 0.0, to_world: object = None,
                transform: str | os.PathLike[str] | None = None, label: int = 0) -> Lesion:
    """Read a lesion mesh (STL, OBJ, PLY) or voxel mask (``.npz``, NIfTI ``.nii``/``.nii.gz``)
    into a :class:`Lesion`.

    Args:
        path: The file. Coordinates in mm.
        frame: "hole": the file's coordinates are in ``hole``'s frame (hole 0's, origin at
            the RCM, +z along the hole axis); "world": in the world frame. Default: "hole",
            or "world" with a transform ("hole" with a transform is an error).
        hole: Hole 0's frame; a mesh's voxel grid is aligned with it.
        voxel: Edge of a voxel of a mesh's grid [m] (a mask keeps its own grid).
        margin: Empty border added on every side of the grid [m] (room for the sweep's
            over-cut accounting).
        to_world: A rigid 4x4 transform [mm] from the file's coordinates (as the file holds
            them: RAS for NIfTI) to the world frame.
        transform: An ITK transform file of a CT-to-robot registration (the robot frame
            fixed, the CT moving, both LPS; see :func:`read_itk_transform`): the lesion is
            mapped by its inverse, a NIfTI mask's RAS coordinates first turned to LPS.
        label: The label to read from a label map (integer labels; 0: the file is a 0/1
            mask).

    Raises:
        DataFileError: unreadable, open or badly oriented mesh, malformed mask, empty
            lesion, a label not in the mask, metres-looking or implausibly large coordinates,
            a bad transform file; the message names the file.
        InputError: a bad argument (frame, a non-rigid ``to_world``, both transforms).
    """
    p = Path(path)
    if to_world is not None and transform is not None:
        raise InputError("give the CT-to-robot transform once: to_world or transform, not both")
    transformed = to_world is not None or transform is not None
    if frame is None:
        frame = "world" if transformed else "hole"
    if frame not in FRAMES:
        raise InputError(f"lesion frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    if transformed and frame != "world":
        raise InputError("a CT-to-robot transform maps the lesion into the world frame: use frame 'world'")
    if not isinstance(hole, HoleFrame):
        raise InputError(f"hole must be a HoleFrame, got {type(hole).__name__}")
    if isinstance(label, bool) or not isinstance(label, (int, np.integer)) or label < 0:
        raise InputError(f"lesion label must be a whole number >= 0 (0: a 0/1 mask), got {label!r}")
    voxel = finite_scalar(voxel, "lesion voxel", lo=0.0, lo_open=True, hi=0.01, unit="m")
    margin = finite_scalar(margin, "lesion margin", lo=0.0, hi=0.1, unit="m")
    matrix = None if to_world is None else rigid_transform(to_world, "lesion to_world")
    if not p.is_file():
        raise DataFileError(f"{p}: lesion file not found" if not p.exists() else f"{p}: not a file")
    suffix = p.suffix.lower()
    nifti = suffix == ".nii" or p.name.lower().endswith(".nii.gz")
    if transform is not None:
        # ITK's physical space is LPS; NIfTI files are RAS (nibabel's affine), which ITK
        # turns to LPS when it reads them, and so do we: x and y negated.
        ras_to_lps = np.diag([-1.0, -1.0, 1.0, 1.0]) if nifti else np.eye(4)
        matrix = np.linalg.inv(read_itk_transform(transform)) @ ras_to_lps
    read = _Read(p, frame, hole, voxel, margin, matrix, int(label))
    if suffix == ".npz":
        return _load_npz(read)
    if nifti:
        return _load_nifti(read)
    if suffix in MESH_SUFFIXES:  # the mesh reader needs the optional trimesh: loaded on use
        from .lesion_mesh import load_mesh

        return load_mesh(read)
    raise DataFileError(
        f"{p}: unknown lesion format {suffix or '(no suffix)'!r}; expected a mesh "
        f"({', '.join(MESH_SUFFIXES)}) or a voxel mask (.npz, .nii, .nii.gz)"
    )


@dataclass(frozen=True)
class _Read:
    """How to read one lesion file (the arguments of :func:`load_lesion`, checked)."""

    path: Path
    frame: str
    hole: HoleFrame
    voxel: float
    margin: float
    to_world: np.ndarray | None  # rigid 4x4 [mm], file -> world
    label: int

    @property
    def recorded_frame(self) -> str | None:
        return None if self.to_world is not None else self.frame

    def file_to_frame(self, points_mm: np.ndarray) -> np.ndarray:
        """File coordinates [mm] (N, 3) -> coordinates in ``frame`` [mm]."""
        if self.to_world is None:
            return points_mm
        return points_mm @ self.to_world[:3, :3].T + self.to_world[:3, 3]


def _check_extent(p: Path, extent_mm: np.ndarray) -> None:
    span = float(np.max(extent_mm))
    if span < METRES_LOOK_MM:
        raise DataFileError(
            f"{p}: the lesion spans only {span:.3g} mm: the coordinates look like metres; "
            "lesion files are in mm"
        )
    if span > _IMPLAUSIBLE_MM:
        raise DataFileError(
            f"{p}: the lesion spans {span:.0f} mm, more than the arm reaches; lesion files are in mm"
        )


def _grid_count(count: int, p: Path, what: str) -> None:
    if count > MAX_VOXELS:
        raise DataFileError(
            f"{p}: the lesion's grid would have {count} voxels (at most {MAX_VOXELS}) {what}: "
            "use coarser voxels (--voxel-mm) or a smaller margin"
        )


def _load_npz(read: _Read) -> Lesion:
    p, frame = read.path, read.frame
    try:
        with np.load(p, allow_pickle=False) as data:
            keys = set(data.files)
            missing = {"mask", "affine"} - keys
            if missing:
                raise DataFileError(
                    f"{p}: a lesion mask file needs arrays 'mask' and 'affine' (mm); missing "
                    f"{', '.join(sorted(missing))}"
                )
            raw_mask = data["mask"]
            raw_affine = data["affine"]
            recorded = str(data["frame"]) if "frame" in keys else None
    except DataFileError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise DataFileError(f"{p}: cannot read the lesion mask (.npz): {err}") from None
    if recorded is not None and read.to_world is not None:
        raise DataFileError(
            f"{p}: the file records frame {recorded!r}: it is already in the robot's frames, so a "
            "CT-to-robot transform does not apply; read it without one"
        )
    if recorded is not None and recorded != frame:
        raise DataFileError(
            f"{p}: the file records frame {recorded!r} but frame {frame!r} was asked: pass --frame {recorded}"
        )
    return _from_mask(read, raw_mask, raw_affine, "'mask'", "'affine'")


def _load_nifti(read: _Read) -> Lesion:
    p = read.path
    try:
        import nibabel
    except ImportError as err:
        raise RcmSnakeError(
            f"reading NIfTI lesion masks needs nibabel ({err}); install it with: "
            "pip install 'rcmsnake[nifti]', or give the lesion as a .npz voxel mask"
        ) from err
    try:
        img = nibabel.load(str(p))
        if not isinstance(img, nibabel.spatialimages.SpatialImage):  # the voxel grid and its affine
            raise TypeError(f"a {type(img).__name__} is not a voxel image")
        raw_mask = np.asanyarray(img.dataobj)
        raw_affine = np.asarray(img.affine)
    except Exception as err:  # noqa: BLE001  (nibabel raises many types for a bad file)
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DataFileError(f"{p}: cannot read the lesion mask (NIfTI): {detail}") from None
    if raw_mask.ndim == 4 and raw_mask.shape[3] == 1:  # a single volume stored as 4-D
        raw_mask = raw_mask[..., 0]
    return _from_mask(read, raw_mask, raw_affine, "the image", "its affine")


def _from_mask(read: _Read, raw_mask: np.ndarray, raw_affine: np.ndarray, mask_name: str,
               affine_name: str) -> Lesion:
    """A lesion from a 0/1 voxel mask (or label ``read.label`` of a label map) and its affine
    (voxel index -> mm in the file's coordinates)."""
    p, frame, hole, margin = read.path, read.frame, read.hole, read.margin
    if raw_mask.ndim != 3:
        raise DataFileError(f"{p}: {mask_name} must be a 3-D array, got shape {raw_mask.shape}")
    if raw_mask.dtype == bool and not read.label:
        mask = raw_mask
    elif raw_mask.dtype.kind in "iufb":
        if raw_mask.dtype.kind == "f" and not np.all(np.isfinite(raw_mask)):
            raise DataFileError(f"{p}: {mask_name} holds NaN or inf values")
        mask = _pick_label(p, raw_mask, read.label, mask_name)
    else:
        raise DataFileError(f"{p}: {mask_name} must be boolean or numeric 0/1, got dtype {raw_mask.dtype}")
    if raw_affine.shape != (4, 4) or raw_affine.dtype.kind not in "iuf":
        raise DataFileError(f"{p}: {affine_name} must be a numeric 4x4 matrix, got shape {raw_affine.shape}")
    affine_mm = raw_affine.astype(float)
    try:
        _check_affine(affine_mm, f"{p}: {affine_name}")
    except InputError as err:
        raise DataFileError(str(err)) from None
    if read.to_world is not None:
        affine_mm = read.to_world @ affine_mm
    if not mask.any():
        raise DataFileError(f"{p}: the lesion mask is empty (no voxel is 1)")
    idx = np.argwhere(mask)
    corners = np.array([idx.min(axis=0) - 0.5, idx.max(axis=0) + 0.5], dtype=float)
    box = np.array([[corners[a, 0], corners[b, 1], corners[c, 2]]
                    for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    box_mm = box @ affine_mm[:3, :3].T + affine_mm[:3, 3]
    _check_extent(p, box_mm.max(axis=0) - box_mm.min(axis=0))
    pad = math.ceil(margin / min(np.linalg.norm(affine_mm[:3, :3], axis=0) * 1e-3) - 1e-6) if margin else 0
    _grid_count(int(np.prod(np.array(mask.shape) + 2 * pad)), p, f"with a {margin * 1e3:g} mm margin")
    if pad:
        mask = np.pad(mask, pad)
    affine = affine_mm.copy()
    affine[:3, :] *= 1e-3
    affine[:3, 3] -= pad * affine[:3, :3].sum(axis=1)
    if frame == "hole":
        affine = hole.matrix @ affine
    return _checked(Lesion(np.ascontiguousarray(mask), affine, str(p), None, read.recorded_frame), p, "")


def _labels_text(values: np.ndarray) -> str:
    shown = [int(v) if float(v).is_integer() else float(v) for v in values[:8]]
    return f"{shown}{' ...' if len(values) > 8 else ''}"


def _pick_label(p: Path, raw: np.ndarray, label: int, mask_name: str) -> np.ndarray:
    """The voxels of ``label`` (0: a 0/1 mask, its 1s) of a numeric mask or label map."""
    if not label:
        if not np.all((raw == 0) | (raw == 1)):
            values = np.unique(raw)
            raise DataFileError(
                f"{p}: {mask_name} must hold only 0 and 1 (or booleans), got values "
                f"{_labels_text(values)}; a label map? pick one label with --label N (lesion.label)"
            )
        return raw == 1
    if raw.dtype.kind == "f" and not np.all(raw == np.round(raw)):
        raise DataFileError(f"{p}: {mask_name} holds non-integer values: not a label map")
    mask = raw == label
    if not mask.any():
        present = np.unique(raw)
        present = present[present != 0]
        raise DataFileError(f"{p}: label {label} is not in {mask_name} (labels present: "
                            f"{_labels_text(present) if present.size else 'none'})")
    return mask


def _check_affine(affine: np.ndarray, what: str) -> None:
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise InputError(f"{what} must be a finite 4x4 matrix")
    if not np.array_equal(affine[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"{what}: the last row must be [0, 0, 0, 1], got {affine[3].tolist()}")
    if abs(float(np.linalg.det(affine[:3, :3]))) == 0.0:
        raise InputError(f"{what} is singular (a zero voxel volume)")


def _checked(lesion: Lesion, p: Path, where: str) -> Lesion:
    if lesion.voxel_count == 0:
        raise DataFileError(
            f"{p}: the lesion holds no voxel{' ' + where if where else ''}: it is smaller than a voxel; "
            "use finer voxels (--voxel-mm)"
        )
    return lesion


# --------------------------------------------------------------------------- writing
def write_lesion_npz(path: str | os.PathLike[str], lesion: Lesion) -> None:
    """Write ``lesion`` as a voxel-mask ``.npz`` (``mask``, ``affine`` in mm, world frame),
    atomically. It reads back with ``load_lesion(path, frame="world", ...)``."""
    affine_mm = np.array(lesion.affine, dtype=float)
    affine_mm[:3, :] *= 1e3
    with atomic_file(path, what="lesion mask", binary=True) as fh:
        np.savez_compressed(fh, mask=np.asarray(lesion.mask, dtype=bool), affine=affine_mm,
                            frame=np.array("world"))
