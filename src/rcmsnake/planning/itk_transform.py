"""ITK transform files (a CT-to-robot registration): the rigid or affine 3-D transforms
ITK and 3D Slicer write (``#Insight Transform File V1.0``), read into a 4x4 matrix [mm]."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError, InputError
from ..validation import rigid_transform

__all__ = ["read_itk_transform"]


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
