"""Lesions segmented on CT: a closed triangle mesh or a voxel mask -> a voxel grid in the world.

This module's one job is to read a lesion and hold it as a :class:`Lesion`: a boolean voxel
grid with a 4x4 affine (voxel index -> world position [m] of the voxel centre), on which the
volume computations of ``rcmsnake reach`` and ``rcmsnake sweep`` run.

* Meshes (STL, OBJ, PLY) are read with ``trimesh`` (the ``[mesh]`` extra). A mesh that is
  not watertight, or whose faces are not consistently oriented, is refused. It is voxelised
  on a grid aligned with the hole frame: a voxel is inside when its centre is, by the
  winding number of the surface along the grid's z columns (exact for voxel centres, not a
  surface rasterisation).
* Voxel masks are ``.npz`` files with ``mask`` (3-D, bool or 0/1) and ``affine`` (4x4, voxel
  index -> position in mm), or NIfTI images (``.nii``, ``.nii.gz``, read with ``nibabel``, the
  ``[nifti]`` extra; 0/1 values, the image's affine in mm), used on their own grid.

File coordinates are in mm, in the frame of hole 0 (``frame="hole"``, like paths) or in the
world (``frame="world"``). A lesion segmented on a CT in scanner coordinates is brought into the
world by a rigid CT-to-robot registration: ``to_world`` (a 4x4 matrix [mm], file -> world) or
``transform`` (an ITK transform file, see :func:`read_itk_transform`). A label map (integer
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
from .paths import HoleFrame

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
_PAIR_CHUNK = 1 << 22  # triangle x column pairs tested at once while voxelising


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
        return np.asarray(indices, dtype=float) @ a[:3, :3].T + a[:3, 3]

    def world_to_index(self, points_world: object) -> np.ndarray:
        """World points (N, 3) [m] -> fractional voxel indices (N, 3)."""
        pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
        if "inverse" not in self._cache:
            self._cache["inverse"] = np.linalg.inv(self.affine)
        inv = self._cache["inverse"]
        return pts @ inv[:3, :3].T + inv[:3, 3]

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
    if suffix in MESH_SUFFIXES:
        return _load_mesh(read)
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


# ITK's rigid and affine 3-D transform types, and how many parameters each has.
_ITK_TYPES = {"AffineTransform": 12, "MatrixOffsetTransformBase": 12, "Euler3DTransform": 6,
              "VersorRigid3DTransform": 6}


def _itk_rotation(name: str, params: list[float], fixed: list[float]) -> np.ndarray:
    """The 3x3 matrix of an ITK transform's parameters (ITK's own conventions)."""
    if name in ("AffineTransform", "MatrixOffsetTransformBase"):
        return np.array(params[:9]).reshape(3, 3)  # row-major
    if name == "Euler3DTransform":  # angles about x, y, z [rad]; R = Rz Rx Ry (Rz Ry Rx if ZYX)
        cx, cy, cz = (math.cos(a) for a in params[:3])
        sx, sy, sz = (math.sin(a) for a in params[:3])
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        zyx = len(fixed) > 3 and fixed[3] != 0.0
        return rz @ ry @ rx if zyx else rz @ rx @ ry
    # VersorRigid3DTransform: the versor's vector part (x, y, z) of a unit quaternion
    x, y, z = params[:3]
    w2 = 1.0 - (x * x + y * y + z * z)
    if w2 < -1e-9:
        raise ValueError("the versor's vector part is longer than 1")
    w = math.sqrt(max(w2, 0.0))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_itk_transform(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an ITK text transform file (``.tfm``, ``.txt``) as a rigid 4x4 matrix [mm].

    One 3-D transform of the types ITK, SimpleITK, 3D Slicer, ANTs and elastix write for
    a rigid registration: ``AffineTransform_double_3_3`` (or ``MatrixOffsetTransformBase``;
    ``Parameters``: the matrix, row-major, then the translation), ``Euler3DTransform``
    (angles about x, y, z [rad], translation) or ``VersorRigid3DTransform`` (the versor's
    x, y, z, translation), ``_double_`` or ``_float_``, alone or as the one member of a
    ``CompositeTransform``. ``FixedParameters`` is the centre of rotation ``c``.

    ITK's convention: the transform maps points of the *fixed* space to the *moving* space,
    ``p_moving = R (p_fixed - c) + c + t``, both in LPS mm. For a CT-to-robot registration
    (the robot frame fixed, the CT moving) its inverse brings the CT into the robot's frame.

    Raises:
        DataFileError: unreadable or binary file, not exactly one 3-D rigid or affine
            transform, wrong parameter counts, non-finite numbers, a non-rigid matrix.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise DataFileError(f"{p}: cannot read the transform file: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise DataFileError(f"{p}: not a text ITK transform file (.tfm, .txt); convert a binary "
                            "(.h5, .mat) transform to text first") from None
    transforms: list[dict[str, Any]] = []
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or key.startswith("#"):
            continue
        if key == "Transform":
            kind = value.strip()
            if not kind.startswith("CompositeTransform"):  # a container: its members follow
                transforms.append({"kind": kind})
        elif key in ("Parameters", "FixedParameters") and transforms:
            try:
                transforms[-1][key] = [float(v) for v in value.split()]
            except ValueError:
                raise DataFileError(f"{p}: {key}: not a list of numbers: {value.strip()[:60]!r}") from None
    if len(transforms) != 1:
        kinds = ", ".join(t["kind"] for t in transforms)
        raise DataFileError(
            f"{p}: an ITK transform file with exactly one transform is needed, found {len(transforms)}"
            f"{' (' + kinds + ')' if kinds else ''}"
        )
    t = transforms[0]
    name, _, dims = t["kind"].partition("_")
    if name not in _ITK_TYPES or not dims.endswith("_3_3"):
        raise DataFileError(f"{p}: transform type {t['kind']!r} is not a 3-D rigid or affine transform "
                            f"({', '.join(k + '_double_3_3' for k in _ITK_TYPES)})")
    params, fixed = t.get("Parameters"), t.get("FixedParameters", [0.0, 0.0, 0.0])
    need = _ITK_TYPES[name]
    if params is None or len(params) != need:
        raise DataFileError(f"{p}: {name} Parameters must hold {need} numbers, got "
                            f"{0 if params is None else len(params)}")
    if len(fixed) not in (3, 4):
        raise DataFileError(f"{p}: FixedParameters must hold the 3 coordinates of the centre, "
                            f"got {len(fixed)}")
    if not all(map(math.isfinite, params + fixed)):
        raise DataFileError(f"{p}: the transform holds NaN or inf")
    try:
        m = _itk_rotation(name, params, fixed)
    except ValueError as err:
        raise DataFileError(f"{p}: {err}") from None
    shift, c = np.array(params[-3:]), np.array(fixed[:3])
    out = np.eye(4)
    out[:3, :3] = m
    out[:3, 3] = shift + c - m @ c
    try:
        return rigid_transform(out, f"{p}: the transform")
    except InputError as err:
        raise DataFileError(str(err)) from None


def _import_trimesh() -> Any:
    try:
        import trimesh
    except ImportError as err:
        raise RcmSnakeError(
            f"reading lesion meshes needs trimesh ({err}); install it with: pip install 'rcmsnake[mesh]', "
            "or give the lesion as a voxel mask (.npz)"
        ) from err
    return trimesh


def _load_mesh(read: _Read) -> Lesion:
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
