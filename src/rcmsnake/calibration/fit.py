"""Fitting the SDM model of the paper (eq. 3) to bench calibration data.

This module's one job is calibration: read cable/tip samples from a CSV file
(:func:`read_calibration_csv`), fit the Bernstein/sinusoid model (:func:`fit_sdm`) or, for
comparison, the constant-curvature model (:func:`fit_constant_curvature`), and write the result
as a calibration file (:func:`calibrate_file`). The models themselves and their JSON format live
in :mod:`rcmsnake.sdm`.

The fit works in millimetres internally (the units of the bench data, and well-scaled numbers);
everything it returns uses SI units except the statistics, whose names end in ``_mm``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..errors import CalibrationError, DataFileError, InputError
from ..kinematics.sdm import (
    SNAKE_LENGTH,
    STRING_LENGTH,
    ConstantCurvatureSDM,
    SDMModel,
    bernstein_basis,
)
from ..validation import METRES_LOOK_MM, finite_1d, straight_tip_problem

__all__ = [
    "CSV_COLUMNS",
    "MIN_SAMPLES",
    "CalibrationData",
    "FitResult",
    "calibrate_file",
    "fit_constant_curvature",
    "fit_sdm",
    "read_calibration_csv",
    "straight_tip_check",
]

FloatArray = NDArray[np.float64]
_Fail = Callable[[str], DataFileError]  # builds the error for a message, naming the file

CSV_COLUMNS = ("cable_mm", "tip_x_mm", "tip_z_mm")
"""Columns a calibration CSV must have (header row required, any order, extras ignored)."""

MIN_SAMPLES = 20
"""Fewest samples a calibration fit accepts."""

"""If every |tip| [mm] is below this, the file was almost surely written in metres."""

_IMPLAUSIBLE_MM = 1000.0
"""No value of a 35 mm snake's calibration can reach this many mm."""

_LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

# Multi-start grid for the sinusoids: angular frequencies, in radians across the span of tip x.
_OMEGA_GRID = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
_OMEGA_BOUNDS = (0.05, 20.0)
# A sum of sinusoids fits best in a degenerate limit: two frequencies merge while their
# amplitudes grow without bound and cancel. A ridge on the amplitudes keeps the fit away from
# it: each amplitude a [mm] costs like a residual of _AMPLITUDE_RIDGE * a at every sample, which
# is negligible for amplitudes of a few hundred mm and prohibitive for thousands.
_AMPLITUDE_RIDGE = 1e-5


@dataclass(frozen=True, eq=False)
class CalibrationData:
    """Calibration samples: cable pull against tip position in the snake-base frame.

    Attributes:
        cable: Cable pulled from the straight state, shape (N,) in [m].
        tip_x: Tip position across the shaft, in the bending plane, shape (N,) in [m].
        tip_z: Tip position along the shaft from the snake base, shape (N,) in [m].
        source: Where the samples came from (file path), informational.
        sha256: SHA-256 of the file the samples were read from ("" if not from a file).
    """

    cable: FloatArray
    tip_x: FloatArray
    tip_z: FloatArray
    source: str = ""
    sha256: str = ""

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("cable", "tip_x", "tip_z"):
            arr = finite_1d(getattr(self, name), f"CalibrationData: {name} [m]")
            arr.setflags(write=False)
            arrays[name] = arr
        lengths = {name: len(a) for name, a in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise InputError(f"CalibrationData: arrays must have equal lengths, got {lengths}")
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return len(self.cable)


@dataclass(frozen=True, eq=False)
class FitResult:
    """Outcome of :func:`fit_sdm`: the model and how well it fits.

    Attributes:
        model: The fitted model (SI units); ``model.cable_range`` is the data's cable range.
        order: Bernstein degree chosen by held-out error.
        rms_x_mm, rms_z_mm: RMS of model minus data per axis over all samples [mm].
        max_abs_x_mm, max_abs_z_mm: Largest |model minus data| per axis [mm].
        heldout_rms_x_mm: Cross-validated RMS of tip x per Bernstein degree tried [mm].
        heldout_rms_tip_mm: Cross-validated RMS tip-position error (x and z) per degree [mm];
            the degree is chosen on it.
        n_samples: Number of samples fitted.
        n_folds: Folds of the cross-validation that chose the order.
        residuals_x_mm, residuals_z_mm: Model minus data per sample [mm].
        data: The samples that were fitted.
    """

    model: SDMModel
    order: int
    rms_x_mm: float
    rms_z_mm: float
    max_abs_x_mm: float
    max_abs_z_mm: float
    heldout_rms_x_mm: Mapping[int, float]
    heldout_rms_tip_mm: Mapping[int, float]
    n_samples: int
    n_folds: int
    residuals_x_mm: FloatArray = field(repr=False)
    residuals_z_mm: FloatArray = field(repr=False)
    data: CalibrationData = field(repr=False)

    def summary(self) -> str:
        """One line: order and per-axis RMS / max error."""
        return (
            f"Bernstein degree {self.order}, {self.n_samples} samples: "
            f"x rms {self.rms_x_mm:.4f} mm (max {self.max_abs_x_mm:.4f}), "
            f"z rms {self.rms_z_mm:.4f} mm (max {self.max_abs_z_mm:.4f})"
        )


# --------------------------------------------------------------------------------------------
# Reading bench data
# --------------------------------------------------------------------------------------------


def read_calibration_csv(path: str | os.PathLike[str]) -> CalibrationData:
    """Read calibration samples from a CSV file with columns cable_mm, tip_x_mm, tip_z_mm.

    A header row is required; columns may come in any order and extra columns are ignored.
    Blank lines and lines starting with ``#`` are skipped. Values are in mm in the file and in
    metres in the result.

    Raises:
        DataFileError: naming the file (and line) for a missing, empty, binary or malformed file,
            a missing column, a non-numeric or non-finite cell, a negative cable, fewer than
            :data:`MIN_SAMPLES` rows, or values in implausible units.
    """
    p = Path(path)

    def fail(message: str) -> DataFileError:
        return DataFileError(f"{p}: {message}")

    try:
        raw = p.read_bytes()
    except FileNotFoundError as err:
        raise fail("calibration CSV not found") from err
    except OSError as err:
        raise fail(f"cannot read calibration CSV: {err}") from err
    if not raw.strip():
        raise fail("file is empty; expected a header row " + ",".join(CSV_COLUMNS) + " and data")
    if b"\x00" in raw:
        raise fail("binary data (NUL bytes), not a text CSV file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise fail(f"not a text (UTF-8) CSV file: undecodable byte at offset {err.start}") from err

    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    index: dict[str, int] = {}
    values: list[tuple[float, float, float]] = []
    lines: list[int] = []
    try:
        for row in reader:
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            line = reader.line_num
            if header is None:
                header = [cell.strip() for cell in row]
                index = _header_index(header, line, fail)
                continue
            need = max(index.values()) + 1
            if len(row) < need:
                raise fail(f"line {line}: expected at least {need} cells, got {len(row)}")
            cable, tip_x, tip_z = (_cell(row, index[c], c, line, fail) for c in CSV_COLUMNS)
            values.append((cable, tip_x, tip_z))
            lines.append(line)
    except csv.Error as err:
        raise fail(f"line {reader.line_num}: malformed CSV: {err}") from err
    if header is None:
        raise fail("no header row; expected columns " + ",".join(CSV_COLUMNS))
    if len(values) < MIN_SAMPLES:
        raise fail(f"only {len(values)} data rows; a calibration needs at least {MIN_SAMPLES}")

    table = np.array(values, dtype=float)
    cable_mm, x_mm, z_mm = table.T
    line_of = np.array(lines)
    negative = np.flatnonzero(cable_mm < 0.0)
    if negative.size:
        i = negative[0]
        raise fail(
            f"line {line_of[i]}: cable_mm = {cable_mm[i]:g} is negative; "
            "0 is the straight (relaxed) state and cable is pulled from it"
        )
    big = np.abs(table) > _IMPLAUSIBLE_MM
    if big.any():
        i, j = np.argwhere(big)[0]
        raise fail(
            f"line {line_of[i]}: {CSV_COLUMNS[j]} = {table[i, j]:g} mm is implausible for a "
            f"{SNAKE_LENGTH * 1e3:g} mm snake (> {_IMPLAUSIBLE_MM:g} mm); check the units"
        )
    if np.max(np.abs(table[:, 1:])) < METRES_LOOK_MM:
        raise fail(
            f"every tip value is below {METRES_LOOK_MM} in magnitude: the file looks like "
            "metres, but tip_x_mm and tip_z_mm must be in millimetres"
        )
    if 0.0 < np.ptp(table[:, 0]) < METRES_LOOK_MM:
        raise fail(
            f"the cable_mm column spans only {np.ptp(table[:, 0]):g}: the file looks like metres, "
            "but cable_mm must be in millimetres"
        )
    return CalibrationData(
        cable=cable_mm * 1e-3,
        tip_x=x_mm * 1e-3,
        tip_z=z_mm * 1e-3,
        source=str(p),
        sha256=hashlib.sha256(raw).hexdigest(),
    )


def _header_index(header: list[str], line: int, fail: _Fail) -> dict[str, int]:
    if all(_is_number(cell) for cell in header):
        raise fail(
            f"line {line}: no header row (found numbers {','.join(header)}); "
            "the first line must name the columns " + ",".join(CSV_COLUMNS)
        )
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise fail(
            f"line {line}: missing column(s) {', '.join(missing)}; the header has "
            f"{', '.join(header)} but needs {', '.join(CSV_COLUMNS)}"
        )
    return {c: header.index(c) for c in CSV_COLUMNS}


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _cell(row: list[str], i: int, column: str, line: int, fail: _Fail) -> float:
    text = row[i].strip()
    try:
        value = float(text)
    except ValueError:
        raise fail(f"line {line}, column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise fail(f"line {line}, column {column}: {text!r} is not a finite number")
    return value


# --------------------------------------------------------------------------------------------
# Fitting eq. 3
# --------------------------------------------------------------------------------------------


def fit_sdm(
    data: CalibrationData,
    *,
    orders: Iterable[int] = range(3, 10),
    loss: str = "soft_l1",
    n_starts: int = 8,
    seed: int = 0,
    n_folds: int = 5,
    order_tolerance: float = 1.0,
    string_length: float = STRING_LENGTH,
    source: str = "",
    allow_bent: bool = False,
) -> FitResult:
    """Fit the paper's SDM model (eq. 3) to calibration samples.

    * x(l): a Bernstein polynomial of the normalised string length, fitted by
      ``scipy.optimize.least_squares`` with a robust ``loss`` from a linear least-squares start.
      Its degree is chosen among ``orders`` by ``n_folds``-fold cross-validation (folds drawn
      with ``seed``) of the tip-position error, by the one-standard-error rule: the smallest
      degree whose held-out mean squared tip error exceeds the best degree's by at most
      ``order_tolerance`` standard errors of the paired per-sample difference.
    * z(x): three sinusoids of the *fitted* x (the model evaluates z at its own x), by robust
      nonlinear least squares from a deterministic multi-start over a grid of frequency
      triples (see ``_fit_sinusoids``), with a faint ridge on the amplitudes that keeps the fit
      out of the degenerate limit of merging frequencies with huge, cancelling amplitudes.

    Args:
        data: Calibration samples (SI units).
        orders: Bernstein degrees to try (each >= 1).
        loss: Robust loss for ``least_squares`` (``"linear"`` for plain least squares).
        n_starts: Number of sinusoid starts refined by nonlinear least squares.
        seed: Seed of the cross-validation folds.
        n_folds: Number of cross-validation folds (>= 2).
        order_tolerance: Slack, in standard errors, on the best held-out tip error when choosing
            the degree (0 picks the best degree).
        string_length: Cable length normalising the string length in [m].
        source: Provenance text stored in the model.
        allow_bent: Accept data whose tip at (almost) zero cable is off the shaft axis (a
            pre-bent SDM); by default such data is refused as a probable column swap.

    Raises:
        CalibrationError: too few or degenerate samples, bad options, or a "straight" tip
            more than 15 deg off the shaft axis (swapped x/z columns, a flipped z).
    """
    if not isinstance(data, CalibrationData):
        raise CalibrationError(f"data must be a CalibrationData, got {type(data).__name__}")
    order_list = _check_orders(orders)
    if loss not in _LOSSES:
        raise CalibrationError(f"unknown loss {loss!r}; choose one of {', '.join(_LOSSES)}")
    if isinstance(n_starts, bool) or not isinstance(n_starts, int) or n_starts < 1:
        raise CalibrationError(f"n_starts must be a positive integer, got {n_starts!r}")
    if isinstance(n_folds, bool) or not isinstance(n_folds, int) or n_folds < 2:
        raise CalibrationError(f"n_folds must be an integer >= 2, got {n_folds!r}")
    if not (math.isfinite(order_tolerance) and order_tolerance >= 0.0):
        raise CalibrationError(
            f"order_tolerance must be >= 0 (standard errors), got {order_tolerance!r}"
        )
    if not (math.isfinite(string_length) and string_length > 0.0):
        raise CalibrationError(f"string_length must be > 0 [m], got {string_length!r}")

    n = data.n_samples
    if n < MIN_SAMPLES:
        raise CalibrationError(f"only {n} samples; a calibration fit needs at least {MIN_SAMPLES}")
    cable_mm = data.cable * 1e3
    x_mm = data.tip_x * 1e3
    z_mm = data.tip_z * 1e3
    length_mm = string_length * 1e3
    if np.min(cable_mm) < 0.0 or np.max(cable_mm) >= length_mm:
        raise CalibrationError(
            f"cable must lie in [0, {length_mm:g}) mm (the string length), got "
            f"[{np.min(cable_mm):g}, {np.max(cable_mm):g}] mm"
        )
    n_distinct = len(np.unique(cable_mm))
    if n_distinct < max(order_list) + 2:
        raise CalibrationError(
            f"only {n_distinct} distinct cable values; degree {max(order_list)} needs at least "
            f"{max(order_list) + 2}"
        )
    if n < n_folds * (max(order_list) + 2):
        raise CalibrationError(
            f"{n} samples are too few for {n_folds}-fold cross-validation of degree "
            f"{max(order_list)}"
        )
    problem = "" if allow_bent else straight_tip_check(data)
    if problem:
        raise CalibrationError(f"{problem}; pass --force (allow_bent=True) if the SDM is pre-bent")
    l = 1.0 - cable_mm / length_mm

    folds = np.array_split(np.random.default_rng(seed).permutation(n), n_folds)
    squares_x, squares_tip = _cross_validate(l, x_mm, z_mm, order_list, folds, loss, n_starts)
    heldout_x = {o: math.sqrt(float(np.mean(sq))) for o, sq in squares_x.items()}
    heldout_tip = {o: math.sqrt(float(np.mean(sq))) for o, sq in squares_tip.items()}
    order = _choose_order(squares_tip, order_tolerance)

    beta_mm = _fit_linear_robust(bernstein_basis(l, order), x_mm, loss)
    x_fit = bernstein_basis(l, order) @ beta_mm
    sines_mm = _fit_sinusoids(x_fit, z_mm, loss, n_starts)

    info: dict[str, Any] = {
        "method": "rcmsnake.calibration.fit_sdm",
        "order": order,
        "loss": loss,
        "n_samples": n,
        "n_folds": n_folds,
        "seed": seed,
        "heldout_rms_x_mm": {str(o): e for o, e in heldout_x.items()},
        "heldout_rms_tip_mm": {str(o): e for o, e in heldout_tip.items()},
        "order_tolerance_se": order_tolerance,
    }
    if data.sha256:
        info["data_sha256"] = data.sha256
    model_args: dict[str, Any] = {  # SDMModel's keyword arguments
        "bernstein": tuple(float(b) * 1e-3 for b in beta_mm),
        "sines": tuple((a * 1e-3, b * 1e3, c) for a, b, c in sines_mm.reshape(3, 3)),
        "cable_range": (float(np.min(data.cable)), float(np.max(data.cable))),
        "string_length": string_length,
        "source": source,
    }
    try:
        provisional = SDMModel(**model_args)
    except InputError as err:
        raise CalibrationError(f"the fit produced an invalid model: {err}") from err
    tips = provisional.tips(data.cable)
    res_x = (tips[:, 0] - data.tip_x) * 1e3
    res_z = (tips[:, 2] - data.tip_z) * 1e3
    stats = {
        "rms_x_mm": float(np.sqrt(np.mean(res_x**2))),
        "rms_z_mm": float(np.sqrt(np.mean(res_z**2))),
        "max_abs_x_mm": float(np.max(np.abs(res_x))),
        "max_abs_z_mm": float(np.max(np.abs(res_z))),
    }
    model = replace(provisional, fit_info={**info, **stats})
    res_x.setflags(write=False)
    res_z.setflags(write=False)
    return FitResult(
        model=model,
        order=order,
        heldout_rms_x_mm=MappingProxyType(heldout_x),
        heldout_rms_tip_mm=MappingProxyType(heldout_tip),
        n_samples=n,
        n_folds=n_folds,
        residuals_x_mm=res_x,
        residuals_z_mm=res_z,
        data=data,
        **stats,
    )


def straight_tip_check(data: CalibrationData) -> str:
    """Why the tip of ``data`` at its lowest cable (the straight SDM) cannot be a straight
    SDM's: more than 15 deg off the shaft axis, with the probable slip (swapped x and z
    columns, a flipped z); ``""`` when it can, or when the lowest cable exceeds 1 mm."""
    cable_mm = data.cable * 1e3
    lowest = cable_mm <= np.min(cable_mm) + 0.05  # the samples at the lowest pull (0.05 mm band)
    return straight_tip_problem(float(np.min(cable_mm)), float(np.mean(data.tip_x[lowest]) * 1e3),
                                float(np.mean(data.tip_z[lowest]) * 1e3))


def _cross_validate(
    l: FloatArray,
    x: FloatArray,
    z: FloatArray,
    orders: list[int],
    folds: list[NDArray[np.intp]],
    loss: str,
    n_starts: int,
) -> tuple[dict[int, FloatArray], dict[int, FloatArray]]:
    """Held-out squared errors per sample [mm^2] of tip x and of the tip, per Bernstein degree.

    The z part of the held-out error matters: an x error near the end of the range moves z by
    dz/dx (steep there) times as much. For speed, the sinusoid frequencies are held at a pilot
    fit of z against the measured x; amplitudes and phases are re-fitted on each training fold.
    """
    frequencies = _fit_sinusoids(x, z, "linear", n_starts)[1::3]
    everything = np.arange(len(l))
    squares_x: dict[int, FloatArray] = {}
    squares_tip: dict[int, FloatArray] = {}
    for order in orders:
        ex = np.empty(len(l))
        ez = np.empty(len(l))
        for test in folds:
            train = np.setdiff1d(everything, test)
            design = bernstein_basis(l[train], order)
            beta = _fit_linear_robust(design, x[train], loss)
            sines, _ = _sine_amplitudes(design @ beta, z[train], frequencies)
            x_test = bernstein_basis(l[test], order) @ beta
            ex[test] = x_test - x[test]
            ez[test] = _sines_value(sines, x_test) - z[test]
        squares_x[order] = ex**2
        squares_tip[order] = ex**2 + ez**2
    return squares_x, squares_tip


def _choose_order(squares: dict[int, FloatArray], tolerance_se: float) -> int:
    """Smallest degree whose mean squared error is within ``tolerance_se`` paired standard
    errors of the best degree's (the one-standard-error rule of model selection)."""
    best = min(squares, key=lambda o: float(np.mean(squares[o])))
    for order in sorted(squares):
        difference = squares[order] - squares[best]
        standard_error = float(np.std(difference, ddof=1)) / math.sqrt(len(difference))
        if float(np.mean(difference)) <= tolerance_se * standard_error:
            return order
    return best


def _check_orders(orders: Iterable[int]) -> list[int]:
    try:
        order_list = sorted(set(orders))
    except TypeError as err:
        raise CalibrationError(f"orders must be integers, got {orders!r}") from err
    if not order_list or any(
        isinstance(o, bool) or not isinstance(o, int | np.integer) or o < 1 for o in order_list
    ):
        raise CalibrationError(f"orders must be a non-empty set of integers >= 1, got {orders!r}")
    return [int(o) for o in order_list]


def _robust_scale(residuals: FloatArray) -> float:
    """Soft-loss scale: 2.5 robust sigmas (MAD) of a first, linear fit; floored for exact data."""
    mad = float(np.median(np.abs(residuals - np.median(residuals))))
    return max(2.5 * 1.4826 * mad, 1e-6)


def _fit_linear_robust(design: FloatArray, y: FloatArray, loss: str) -> FloatArray:
    """min sum rho((A b - y)^2) from the linear least-squares solution."""
    beta0, *_ = np.linalg.lstsq(design, y, rcond=None)
    if loss == "linear":
        return np.asarray(beta0, dtype=float)
    result = least_squares(
        lambda b: design @ b - y,
        beta0,
        jac=lambda b: design,
        loss=loss,
        f_scale=_robust_scale(design @ beta0 - y),
        x_scale="jac",
    )
    return np.asarray(result.x, dtype=float)


def _sines_value(p: FloatArray, x: FloatArray) -> FloatArray:
    a, b, c = p.reshape(-1, 3).T
    return np.asarray(np.sin(np.outer(x, b) + c) @ a)


def _sines_jacobian(p: FloatArray, x: FloatArray) -> FloatArray:
    a, b, c = p.reshape(-1, 3).T
    arg = np.outer(x, b) + c
    s, co = np.sin(arg), np.cos(arg)
    jac = np.empty((len(x), p.size))
    jac[:, 0::3] = s
    jac[:, 1::3] = co * a * x[:, None]
    jac[:, 2::3] = co * a
    return jac


def _sine_amplitudes(x: FloatArray, z: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Ridge least squares of z ~ sum p_i sin(b_i x) + q_i cos(b_i x) for fixed frequencies b.

    Returns (a, b, c) per sinusoid as a flat (9,) array and the augmented residual (N + 6,).
    """
    ridge = _AMPLITUDE_RIDGE * math.sqrt(len(x))
    basis = np.column_stack([f(bi * x) for bi in b for f in (np.sin, np.cos)])
    augmented = np.vstack((basis, ridge * np.eye(basis.shape[1])))
    rhs = np.concatenate((z, np.zeros(basis.shape[1])))
    pq, *_ = np.linalg.lstsq(augmented, rhs, rcond=None)
    # p sin(bx) + q cos(bx) = a sin(bx + c) with a = hypot(p, q), c = atan2(q, p)
    params = np.ravel(
        [(math.hypot(p, q), bi, math.atan2(q, p)) for bi, p, q in zip(b, pq[0::2], pq[1::2])]
    )
    return params, augmented @ pq - rhs


def _fit_sinusoids(x: FloatArray, z: FloatArray, loss: str, n_starts: int) -> FloatArray:
    """Three sinusoids z ~ sum a sin(b x + c); flat (a [mm], b [rad/mm], c [rad]) x 3.

    Deterministic multi-start: every triple of the frequency grid (scaled to the span of x) is
    scored by the linear (ridge) fit of amplitudes and phases; the ``n_starts`` best triples are
    refined by variable projection (frequencies only, amplitudes re-solved linearly); the best
    of those is polished with the robust ``loss`` on all nine parameters.
    """
    span = float(np.ptp(x))
    if span < 1e-3:
        raise CalibrationError(
            f"tip x varies by only {span:g} mm over the data; cannot fit z as a function of x"
        )
    lo, hi = _OMEGA_BOUNDS[0] / span, _OMEGA_BOUNDS[1] / span
    grid = [np.array(omegas) / span for omegas in itertools.combinations(_OMEGA_GRID, 3)]
    ranked = sorted(grid, key=lambda b: float(np.sum(_sine_amplitudes(x, z, b)[1] ** 2)))
    best_cost, best_b = math.inf, ranked[0]
    for b0 in ranked[:n_starts]:
        result = least_squares(
            lambda b: _sine_amplitudes(x, z, b)[1], b0, bounds=(lo, hi), x_scale=1.0 / span
        )
        if result.cost < best_cost:
            best_cost, best_b = float(result.cost), result.x
    start, residual = _sine_amplitudes(x, z, best_b)
    if loss == "linear":
        return _canonical_sines(start)

    ridge = _AMPLITUDE_RIDGE * math.sqrt(len(x))

    def residuals(p: FloatArray) -> FloatArray:
        return np.concatenate((_sines_value(p, x) - z, ridge * p[0::3]))

    def jacobian(p: FloatArray) -> FloatArray:
        penalty = np.zeros((3, p.size))
        penalty[np.arange(3), np.arange(0, p.size, 3)] = ridge
        return np.vstack((_sines_jacobian(p, x), penalty))

    result = least_squares(
        residuals,
        start,
        jac=jacobian,
        bounds=(np.tile([-np.inf, lo, -np.inf], 3), np.tile([np.inf, hi, np.inf], 3)),
        loss=loss,
        f_scale=_robust_scale(residual[: len(x)]),
        x_scale="jac",
    )
    return _canonical_sines(result.x)


def _canonical_sines(p: FloatArray) -> FloatArray:
    """The same three sinusoids with a >= 0, c in (-pi, pi], sorted by frequency."""
    return np.ravel(sorted(_canonical_sine(*p[3 * i : 3 * i + 3]) for i in range(3)))


def _canonical_sine(a: float, b: float, c: float) -> tuple[float, float, float]:
    """The same sinusoid with a >= 0 and c in (-pi, pi]."""
    if a < 0.0:
        a, c = -a, c + math.pi
    c = math.remainder(c, 2.0 * math.pi)
    if c == -math.pi:
        c = math.pi
    return float(a), float(b), float(c)


def fit_constant_curvature(
    data: CalibrationData, *, length: float = SNAKE_LENGTH
) -> tuple[ConstantCurvatureSDM, float, float]:
    """Fit the tendon offset of a constant-curvature arc of fixed ``length`` [m] to the samples.

    Plain least squares on both tip coordinates, started from the best of a grid of bending
    angles. Returns (model, rms_x_mm, rms_z_mm); the model's cable range is the data's.
    """
    if not isinstance(data, CalibrationData):
        raise CalibrationError(f"data must be a CalibrationData, got {type(data).__name__}")
    if data.n_samples < MIN_SAMPLES:
        raise CalibrationError(
            f"only {data.n_samples} samples; a calibration fit needs at least {MIN_SAMPLES}"
        )
    cable_range = (float(np.min(data.cable)), float(np.max(data.cable)))
    if cable_range[0] < 0.0 or cable_range[1] <= cable_range[0]:
        raise CalibrationError(f"cable must span a range >= 0 [m], got {cable_range}")
    target = np.concatenate((data.tip_x, data.tip_z)) * 1e3

    def model_for(curvature_per_mm: float) -> ConstantCurvatureSDM:
        return ConstantCurvatureSDM(
            tendon_offset=1e-3 / curvature_per_mm, length=length, cable_range=cable_range
        )

    def residuals(p: FloatArray) -> FloatArray:
        tips = model_for(float(p[0])).tips(data.cable) * 1e3
        return np.concatenate((tips[:, 0], tips[:, 2])) - target

    # theta = cable / offset = curvature * cable; grid over the largest bending angle.
    cable_max_mm = cable_range[1] * 1e3
    grid = np.linspace(0.05, 2.0 * math.pi, 126) / cable_max_mm
    start = min(grid, key=lambda k: float(np.sum(residuals(np.array([k])) ** 2)))
    result = least_squares(residuals, [start], bounds=([1e-9], [np.inf]))
    model = model_for(float(result.x[0]))
    tips = model.tips(data.cable)
    rms_x = float(np.sqrt(np.mean(((tips[:, 0] - data.tip_x) * 1e3) ** 2)))
    rms_z = float(np.sqrt(np.mean(((tips[:, 2] - data.tip_z) * 1e3) ** 2)))
    return model, rms_x, rms_z


def calibrate_file(
    csv_path: str | os.PathLike[str],
    json_path: str | os.PathLike[str] | None,
    *,
    note: str = "",
    **fit_options: Any,
) -> FitResult:
    """Read a calibration CSV, fit it with :func:`fit_sdm` and save the model as JSON.

    The model's ``source`` records the CSV name and SHA-256, the rcmsnake version, the fit
    statistics and ``note`` (free provenance text). Returns the fit result; with
    ``json_path=None`` nothing is written (save ``result.model`` yourself).
    """
    data = read_calibration_csv(csv_path)
    try:
        fit = fit_sdm(data, **fit_options)
    except CalibrationError as err:
        raise CalibrationError(f"{csv_path}: {err}") from None
    parts = [
        (
            f"fit_sdm (Bernstein degree {fit.order}, loss {fit.model.fit_info['loss']}) of "
            f"{Path(csv_path).name} (sha256 {data.sha256}) by rcmsnake {_version()}"
        ),
        (
            f"rms x {fit.rms_x_mm:.4f} mm, z {fit.rms_z_mm:.4f} mm (max {fit.max_abs_x_mm:.4f}, "
            f"{fit.max_abs_z_mm:.4f} mm) over {fit.n_samples} samples"
        ),
    ]
    if note:
        parts.append(note)
    fit = replace(fit, model=replace(fit.model, source="; ".join(parts)))
    if json_path is not None:
        fit.model.save(json_path, inputs=[("calibration data", csv_path)])
    return fit


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rcmsnake")
    except PackageNotFoundError:
        return "(unknown version)"
