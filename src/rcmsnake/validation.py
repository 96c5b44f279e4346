"""Input checks shared by every module: shapes, finiteness, ranges, with clear messages."""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = [
    "METRES_LOOK_MM",
    "STRAIGHT_TIP_MAX_DEG",
    "as_vector",
    "did_you_mean",
    "finite_1d",
    "finite_scalar",
    "not_millimetres",
    "points_array",
    "polyline_array",
    "rigid_transform",
    "straight_tip_problem",
    "unit_vector",
]

METRES_LOOK_MM = 0.5
"""A file whose values (in a column named ``*_mm``) all lie below this [mm] in magnitude,
or span less than it, was almost surely written in metres: it is refused, saying so."""


def as_vector(value: object, size: int, name: str) -> np.ndarray:
    """Return ``value`` as a finite float vector of length ``size`` or raise InputError."""
    if type(value) is np.ndarray and value.shape == (size,) and value.dtype == np.float64:
        # Fast path for the control loop: one list conversion, scalar finiteness checks.
        if all(map(math.isfinite, value.tolist())):
            return value
        raise InputError(f"{name} must be finite, got {value.tolist()}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a numeric vector of length {size}: {err}") from None
    if arr.shape != (size,):
        raise InputError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def finite_1d(values: object, name: str) -> np.ndarray:
    """Return ``values`` as a new finite 1-D float array of any length, or raise InputError."""
    try:
        arr = np.array(values, dtype=float)  # a private copy
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a sequence of numbers, got {values!r}: {err}") from None
    if arr.ndim != 1:
        raise InputError(f"{name} must be 1-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite (no NaN or inf)")
    return arr


def finite_scalar(value: object, name: str, *, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, unit: str = "") -> float:
    """Return ``value`` as a finite float inside [lo, hi] (``lo`` open if ``lo_open``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InputError(f"{name} must be a number{f' [{unit}]' if unit else ''}, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise InputError(f"{name} must be finite, got {x}")
    if lo is not None and (x <= lo if lo_open else x < lo):
        bound = f"{'>' if lo_open else '>='} {lo}{f' {unit}' if unit else ''}"
        raise InputError(f"{name} must be {bound}, got {x}")
    if hi is not None and x > hi:
        raise InputError(f"{name} must be <= {hi}{f' {unit}' if unit else ''}, got {x}")
    return x


def unit_vector(value: object, name: str) -> np.ndarray:
    """``value`` as a finite 3-vector scaled to unit length (read-only), or raise InputError."""
    v = as_vector(value, 3, name)
    norm = math.sqrt(float(v @ v))
    if norm < 1e-12:
        raise InputError(f"{name} must be a non-zero vector")
    unit = v / norm
    unit.setflags(write=False)
    return unit


# Unit slips: a value off by 1000 (metres in a mm key, mm in a metres argument) or by 10 (cm).
_SLIP_FACTORS = (1e3, 1e-3, 10.0, 0.1)


def points_array(points: object, name: str) -> np.ndarray:
    """``points`` as a finite float array of shape (N, 3) or (3,), else InputError naming ``name``."""
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"{name} must be a numeric (N, 3) array: {err}") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != 3:
        raise InputError(f"{name} must have shape (N, 3) or (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


def polyline_array(points: object, name: str, min_points: int = 2) -> np.ndarray:
    """``points`` as a finite (N, 3) float array with N >= ``min_points``."""
    arr = points_array(points, name)
    if arr.ndim != 2 or arr.shape[0] < min_points:
        raise InputError(f"{name} must have shape (N, 3) with N >= {min_points}, got {arr.shape}")
    return arr


def did_you_mean(value: float, lo: float, hi: float, unit: str,
                 factors: tuple[float, ...] = _SLIP_FACTORS) -> str:
    """``"did you mean 300 mm?"`` for the first unit slip (by default x1000, /1000, x10, /10)
    that brings ``value`` into the plausible range [lo, hi], else ``""``."""
    for factor in factors:
        guess = value * factor
        if lo <= guess <= hi:
            return f"did you mean {guess:.6g} {unit}?"
    return ""


def not_millimetres(value: float, name: str, hi: float) -> float:
    """``value`` [m], refused when it exceeds ``hi`` [m]: a length that large in an SI argument
    is almost surely millimetres (the message suggests the value in metres)."""
    if value > hi:
        raise InputError(
            f"{name} = {value:g} m is implausibly long (at most {hi:g} m): did you mean "
            f"{value * 1e-3:.6g} m? (the API takes metres)"
        )
    return value


STRAIGHT_TIP_MAX_DEG = 15.0
"""Largest angle [deg] between the shaft axis (+z of the snake base) and the tip of an SDM
at (almost) zero cable. The SDM is straight at zero cable: the shipped calibration's tip lies
1.4 deg off the axis at 0 mm (residual bend and fit noise) and 6.3 deg at 1 mm of cable, so
15 deg leaves room for a pre-bent prototype while a swap of the x and z columns (tip along
x, about 90 deg off) or a flipped z (180 deg) is caught."""
STRAIGHT_CABLE_MM = 1.0
"""The straight-tip check judges the tip at the lowest calibrated cable only when it is at
most this [mm]: a calibration that starts at a larger pull does not show the straight SDM."""


def straight_tip_problem(cable_mm: float, x_mm: float, z_mm: float) -> str:
    """Why the tip ``(x_mm, z_mm)`` at the lowest cable ``cable_mm`` cannot be a straight SDM's
    (``""`` when it can, or when ``cable_mm`` exceeds :data:`STRAIGHT_CABLE_MM`)."""
    if cable_mm > STRAIGHT_CABLE_MM:
        return ""
    angle = math.degrees(math.atan2(abs(x_mm), z_mm))
    if angle <= STRAIGHT_TIP_MAX_DEG:
        return ""
    if abs(x_mm) > abs(z_mm):
        hint = "are the x and z columns swapped? (tip_z_mm runs along the shaft)"
    elif z_mm < 0.0:
        hint = "is the sign of z flipped? (+z runs along the shaft, away from the snake base)"
    else:
        hint = "is the SDM bent at zero cable (a pre-loaded cable, a turned snake base)?"
    return (
        f"the tip at {cable_mm:g} mm of cable (the straight SDM) lies at x = {x_mm:.2f} mm, "
        f"z = {z_mm:.2f} mm, {angle:.0f} deg off the shaft axis (at most {STRAIGHT_TIP_MAX_DEG:g} deg): "
        f"{hint}"
    )


RIGID_TOLERANCE = 1e-4
"""Largest |R^T R - I| of a rigid transform's 3x3 part: a registration printed to 6 digits is
orthonormal to ~1e-6, a scaled or sheared one is off by 1e-2 or more."""


def rigid_transform(matrix: object, what: str) -> np.ndarray:
    """``matrix`` as a rigid 4x4 homogeneous transform (a rotation, det +1, and a translation),
    a new float array, or raise InputError naming what is wrong."""
    try:
        m = np.array(matrix, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a 4x4 matrix of numbers (rows of 4), got {matrix!r}") from None
    if m.shape != (4, 4):
        raise InputError(f"{what} must be a 4x4 matrix (4 rows of 4 numbers), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InputError(f"{what} must be finite (no NaN or inf)")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"{what}: the bottom row must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    off = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if off > RIGID_TOLERANCE:
        raise InputError(
            f"{what} is not rigid: its 3x3 part is not a rotation (max |R^T R - I| = {off:.3g} > "
            f"{RIGID_TOLERANCE:g}: a scaling or a shear); give a rigid registration in mm"
        )
    if float(np.linalg.det(r)) < 0.0:
        raise InputError(f"{what} is a reflection (det -1), not a rotation: it would mirror the lesion; "
                         "check the LPS/RAS axes")
    return m
