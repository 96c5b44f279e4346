"""Kinematic models of the snake-like dexterous manipulator (SDM): cable pull -> tip position.

This module's one job is to evaluate the SDM tip position and its derivative with respect to the
cable, in the snake-base frame (bending plane x-z, y = 0 by construction), for two models:

* :class:`SDMModel`, the data-driven model of the paper (section II.B, eq. 3-4): tip x is a
  Bernstein polynomial of the normalised string length ``l = 1 - cable / string_length``, tip z is
  a sum of three sinusoids of tip x.
* :class:`ConstantCurvatureSDM`, the classic constant-curvature arc (Webster & Jones), kept for
  comparison: the SDM is *not* well described by it.

Both satisfy the tiny :class:`SDM` protocol, which is all the coupled robot uses. Units are SI
everywhere in the API: cable in [m], positions in [m], derivatives in [m/m]. Both models refuse
to extrapolate beyond their calibrated cable range (:class:`~rcmsnake.exceptions.CableRangeError`).

Versioned JSON files (units in mm, named in the keys) store a fitted :class:`SDMModel`; fitting
itself lives in :mod:`rcmsnake.calibration`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from functools import cache
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import CableRangeError, DataFileError, InputError
from ..fileio import atomic_file
from ..validation import METRES_LOOK_MM, finite_1d

__all__ = [
    "CABLE_TOLERANCE",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SDM",
    "SNAKE_LENGTH",
    "STRING_LENGTH",
    "ConstantCurvatureSDM",
    "SDMModel",
    "bernstein_basis",
    "normalised_length",
]

STRING_LENGTH = 0.018
"""Cable length that normalises the string length: ``l = 1 - cable / STRING_LENGTH`` [m]."""

SNAKE_LENGTH = 0.035
"""Length of the flexible portion of the SDM (paper, section IV) [m]."""

CABLE_TOLERANCE = 1e-9
"""A cable this far outside the calibrated range is still accepted (round-off slack) [m]."""

SCHEMA = "rcmsnake.sdm_calibration"
SCHEMA_VERSION = 1
"""Newest calibration-file schema version this rcmsnake reads and the one it writes."""

_MODEL_KIND = "bernstein_sinusoid"
_N_SINES = 3
_DEFAULT_RESOURCE = "sdm_default.json"

FloatArray = NDArray[np.float64]


@runtime_checkable
class SDM(Protocol):
    """What the coupled robot needs from an SDM model (cable [m] -> tip in the snake-base frame)."""

    @property
    def cable_range(self) -> tuple[float, float]:
        """Calibrated cable range (lo, hi) [m]; other cables are refused."""
        ...

    def tip(self, cable: float) -> FloatArray:
        """Tip position (x, y, z) [m] for a cable pull [m]."""
        ...

    def tip_derivative(self, cable: float) -> FloatArray:
        """d tip / d cable (3,) [m/m]."""
        ...

    def tip_and_derivative(self, cable: float) -> tuple[FloatArray, FloatArray]:
        """(tip [m], d tip / d cable [m/m]) in one evaluation."""
        ...


def normalised_length(cable: ArrayLike, string_length: float = STRING_LENGTH) -> Any:
    """Normalised string length ``l = 1 - cable / string_length`` [-] for cable [m] (any shape)."""
    return 1.0 - np.asarray(cable, dtype=float) / string_length


def bernstein_basis(l: ArrayLike, degree: int) -> FloatArray:
    """Bernstein basis of ``degree`` n on [0, 1], shape (N, n + 1).

    Column k is ``C(n, k) l^k (1 - l)^(n - k)``.
    """
    if not isinstance(degree, int | np.integer) or isinstance(degree, bool) or degree < 0:
        raise InputError(f"degree must be a non-negative integer, got {degree!r}")
    lv = np.asarray(l, dtype=float).reshape(-1, 1)
    k = np.arange(degree + 1)
    binom = np.array([math.comb(int(degree), int(i)) for i in k], dtype=float)
    return np.asarray(binom * lv**k * (1.0 - lv) ** (degree - k), dtype=float)


# --------------------------------------------------------------------------------------------
# Input checks shared by both models
# --------------------------------------------------------------------------------------------


def _cable_scalar(cable: object) -> float:
    """A real scalar cable [m] as a Python float; anything else is an InputError."""
    if isinstance(cable, float):  # includes np.float64
        return float(cable)
    if isinstance(cable, bool | np.bool_):
        raise InputError(f"cable must be a real number [m], got the bool {cable!r}")
    if isinstance(cable, int | np.integer | np.floating):
        return float(cable)
    if isinstance(cable, np.ndarray):
        if cable.ndim == 0 and cable.dtype.kind in "fiu":
            return float(cable)
        raise InputError(
            f"cable must be a scalar [m], got an array of shape {cable.shape} (dtype {cable.dtype})"
        )
    raise InputError(f"cable must be a real scalar [m], got {type(cable).__name__}: {cable!r}")


def _refuse_cable(cable: float, lo: float, hi: float, what: str) -> None:
    """Raise the error that explains why ``cable`` [m] was refused (non-finite or out of range)."""
    if not math.isfinite(cable):
        raise InputError(f"cable must be finite [m], got {cable!r}")
    raise CableRangeError(
        f"cable {cable * 1e3:.6g} mm is outside the calibrated range "
        f"[{lo * 1e3:.6g}, {hi * 1e3:.6g}] mm of the {what}; the model must not be extrapolated"
    )


def _cable_array(cables: ArrayLike, lo: float, hi: float, what: str) -> FloatArray:
    """A 1-D float array of cables [m], each finite and within [lo, hi] (with tolerance)."""
    try:
        c = np.asarray(cables, dtype=float)
    except (TypeError, ValueError) as err:
        raise InputError(f"cables must be an array of real numbers [m]: {err}") from err
    if c.ndim > 1:
        raise InputError(f"cables must be a scalar or 1-D array [m], got shape {c.shape}")
    c = np.atleast_1d(c)
    bad = ~((c >= lo - CABLE_TOLERANCE) & (c <= hi + CABLE_TOLERANCE))
    if bad.any():
        _refuse_cable(float(c[np.argmax(bad)]), lo, hi, what)
    return c


def _check_range(cable_range: object, upper_bound: float, what: str) -> tuple[float, float]:
    """Validate a cable range (lo, hi) [m] with 0 <= lo < hi < upper_bound; return it as floats."""
    try:
        lo, hi = (float(v) for v in cable_range)  # type: ignore[attr-defined]
    except (TypeError, ValueError) as err:
        raise InputError(
            f"{what}: cable_range must be two numbers (lo, hi) [m], got {cable_range!r}"
        ) from err
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi < upper_bound):
        raise InputError(
            f"{what}: cable_range must satisfy 0 <= lo < hi < {upper_bound!r} [m], "
            f"got ({lo!r}, {hi!r})"
        )
    return lo, hi


def _positive(value: object, name: str, what: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise InputError(f"{what}: {name} must be a number, got {value!r}") from err
    if not (math.isfinite(v) and v > 0.0):
        raise InputError(f"{what}: {name} must be finite and > 0, got {value!r}")
    return v


def _finite_tuple(values: object, name: str, what: str) -> tuple[float, ...]:
    return tuple(finite_1d(values, f"{what}: {name}").tolist())


class _CableModel:
    """Shared front end of both models: cable checks, and tip / derivative from ``_eval``.

    A subclass sets ``_bounds`` (its cable range widened by :data:`CABLE_TOLERANCE`) and
    implements ``_eval(cable) -> (x, z, dx/dcable, dz/dcable)`` on plain floats.
    """

    _what: ClassVar[str]
    cable_range: tuple[float, float]
    _bounds: tuple[float, float]

    def _set_bounds(self, lo: float, hi: float) -> None:
        object.__setattr__(self, "_bounds", (lo - CABLE_TOLERANCE, hi + CABLE_TOLERANCE))

    def _eval(self, c: float) -> tuple[float, float, float, float]:
        raise NotImplementedError

    def _checked(self, cable: object) -> float:
        c = cable if type(cable) is float else _cable_scalar(cable)
        lo, hi = self._bounds
        if not (lo <= c <= hi):  # also False for NaN
            _refuse_cable(c, *self.cable_range, self._what)
        return c

    def tip(self, cable: float) -> FloatArray:
        """Tip position (x, 0, z) [m] in the snake-base frame for a cable pull [m]."""
        x, z, _, _ = self._eval(self._checked(cable))
        return np.array((x, 0.0, z))

    def tip_derivative(self, cable: float) -> FloatArray:
        """d tip / d cable (3,) [m/m] at a cable pull [m]."""
        _, _, dx, dz = self._eval(self._checked(cable))
        return np.array((dx, 0.0, dz))

    def tip_and_derivative(self, cable: float) -> tuple[FloatArray, FloatArray]:
        """(tip [m], d tip / d cable [m/m]) in one pass; the controller's hot path."""
        x, z, dx, dz = self._eval(self._checked(cable))
        return np.array((x, 0.0, z)), np.array((dx, 0.0, dz))

    def tips(self, cables: ArrayLike) -> FloatArray:
        """Tip positions (N, 3) [m] for N cables [m] (for fits, plots and metrics)."""
        return self._eval_many(cables)[:, [0, 4, 1]]

    def tip_derivatives(self, cables: ArrayLike) -> FloatArray:
        """d tip / d cable (N, 3) [m/m] for N cables [m]."""
        return self._eval_many(cables)[:, [2, 4, 3]]

    def _eval_many(self, cables: ArrayLike) -> FloatArray:
        """Rows (x, z, dx, dz, 0) per cable, after checking them all."""
        c = _cable_array(cables, *self.cable_range, self._what)
        rows = np.zeros((len(c), 5))
        for i, ci in enumerate(c.tolist()):
            rows[i, :4] = self._eval(ci)
        return rows


# --------------------------------------------------------------------------------------------
# The fitted model of the paper (eq. 3-4)
# --------------------------------------------------------------------------------------------


class _HotPath(NamedTuple):
    """Coefficients of :meth:`SDMModel._eval`, precomputed from the fields."""

    inv_length: float  # 1 / string_length [1/m]
    n_minus_1: int  # Bernstein degree - 1
    horner: tuple[tuple[float, float], ...]  # (w_k [m], dw_k [m/m]) in Horner order
    sines: tuple[float, ...]  # a, b, c, a*b for each sinusoid


@dataclass(frozen=True)
class SDMModel(_CableModel):
    """Data-driven SDM model of the paper (eq. 3): Bernstein x(l), three sinusoids z(x).

    With ``l = 1 - cable / string_length`` and degree ``n = len(bernstein) - 1``::

        x = sum_k  bernstein[k] * C(n, k) * l^k * (1 - l)^(n - k)
        y = 0
        z = sum_i  a_i * sin(b_i * x + c_i)

    Attributes:
        bernstein: Bernstein coefficients of x(l), n + 1 >= 2 values in [m].
        sines: Three sinusoids (a [m], b [rad/m], c [rad]) of z(x).
        cable_range: Calibrated cable range (lo, hi) in [m]; other cables are refused.
        string_length: Cable length that normalises the string length in [m].
        fit_info: Read-only fit statistics (rms per axis etc.); not part of equality.
        source: Free-text provenance of the calibration; not part of equality.
    """

    bernstein: tuple[float, ...]
    sines: tuple[tuple[float, float, float], ...]
    cable_range: tuple[float, float]
    string_length: float = STRING_LENGTH
    fit_info: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)
    source: str = field(default="", compare=False, repr=False)
    _hot: _HotPath = field(init=False, repr=False, compare=False)

    _what: ClassVar[str] = "SDM model"

    def __post_init__(self) -> None:
        what = "SDMModel"
        beta = _finite_tuple(self.bernstein, "bernstein", what)
        if len(beta) < 2:
            raise InputError(
                f"{what}: bernstein needs at least 2 coefficients (degree >= 1), got {len(beta)}"
            )
        try:
            sines_arr = np.asarray(self.sines, dtype=float)
        except (TypeError, ValueError) as err:
            raise InputError(
                f"{what}: sines must be {_N_SINES} triples (a [m], b [rad/m], c [rad]), "
                f"got {self.sines!r}"
            ) from err
        if sines_arr.shape != (_N_SINES, 3):
            raise InputError(
                f"{what}: sines must have shape ({_N_SINES}, 3) as (a [m], b [rad/m], c [rad]) "
                f"per sinusoid, got shape {sines_arr.shape}"
            )
        if not np.all(np.isfinite(sines_arr)):
            raise InputError(f"{what}: sines must be finite, got {sines_arr.tolist()}")
        sines = tuple((float(a), float(b), float(c)) for a, b, c in sines_arr)
        string_length = _positive(self.string_length, "string_length", what)
        lo, hi = _check_range(self.cable_range, string_length, what)
        if not isinstance(self.source, str):
            raise InputError(f"{what}: source must be a str, got {type(self.source).__name__}")
        if not isinstance(self.fit_info, Mapping):
            raise InputError(f"{what}: fit_info must be a mapping, got {self.fit_info!r}")

        setattr_ = object.__setattr__
        setattr_(self, "bernstein", beta)
        setattr_(self, "sines", sines)
        setattr_(self, "string_length", string_length)
        setattr_(self, "cable_range", (lo, hi))
        setattr_(self, "fit_info", MappingProxyType(dict(self.fit_info)))

        # The scalar hot path evaluates, with s = (1 - l) / l (in [0, 1] for l >= 0.5),
        #   x         = l^n     * sum_k w_k s^(n-k),    w_k = beta_k C(n, k),
        #   dx/dcable = l^(n-1) * sum_k dw_k s^(n-1-k), dw_k = n (beta_{k+1} - beta_k) C(n-1, k)
        #                                                       * dl/dcable,
        # both by Horner in s, in one loop (dw padded with a leading 0 to run in step with w).
        n = len(beta) - 1
        dl_dc = -1.0 / string_length
        w = [beta[k] * math.comb(n, k) for k in range(n + 1)]
        dw = [0.0] + [n * (beta[k + 1] - beta[k]) * math.comb(n - 1, k) * dl_dc for k in range(n)]
        hot = _HotPath(
            inv_length=1.0 / string_length,
            n_minus_1=n - 1,
            horner=tuple(zip(w, dw, strict=True)),
            sines=tuple(v for a, b, c in sines for v in (a, b, c, a * b)),
        )
        setattr_(self, "_hot", hot)
        self._set_bounds(lo, hi)

    def __reduce__(self) -> tuple[Any, ...]:
        # fit_info is a mappingproxy, which pickle cannot store: rebuild through __init__.
        return (
            type(self),
            (
                self.bernstein,
                self.sines,
                self.cable_range,
                self.string_length,
                dict(self.fit_info),
                self.source,
            ),
        )

    @property
    def degree(self) -> int:
        """Degree n of the Bernstein polynomial x(l)."""
        return len(self.bernstein) - 1

    # -- evaluation ------------------------------------------------------------------------

    def _eval(self, c: float) -> tuple[float, float, float, float]:
        """(x, z, dx/dc, dz/dc) for an already-checked cable c [m], plain floats."""
        hot = self._hot
        t = c * hot.inv_length
        l = 1.0 - t
        s = t / l
        acc = 0.0
        dacc = 0.0
        for w, dw in hot.horner:
            acc = acc * s + w
            dacc = dacc * s + dw
        ln1 = l**hot.n_minus_1
        x = acc * ln1 * l
        dx = dacc * ln1
        a1, b1, c1, ab1, a2, b2, c2, ab2, a3, b3, c3, ab3 = hot.sines
        p1 = b1 * x + c1
        p2 = b2 * x + c2
        p3 = b3 * x + c3
        z = a1 * math.sin(p1) + a2 * math.sin(p2) + a3 * math.sin(p3)
        dz = (ab1 * math.cos(p1) + ab2 * math.cos(p2) + ab3 * math.cos(p3)) * dx
        return x, z, dx, dz

    # -- files -----------------------------------------------------------------------------

    @classmethod
    def default(cls) -> SDMModel:
        """The shipped calibration (``rcmsnake/data/sdm_default.json``), loaded once and cached."""
        return _default_model()

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SDMModel:
        """Read a calibration JSON file; any problem is a DataFileError naming the file and key."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError as err:
            raise DataFileError(f"{p}: calibration file not found") from err
        except UnicodeDecodeError as err:
            raise DataFileError(f"{p}: not a text (UTF-8) file: {err}") from err
        except OSError as err:
            raise DataFileError(f"{p}: cannot read calibration file: {err}") from err
        return _model_from_json(text, str(p))

    def save(self, path: str | os.PathLike[str], *,
             inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> Path:
        """Write this model as versioned JSON (units mm) atomically; return the path.

        Numbers are written as the decimal shift of each float's ``repr``, so :meth:`load`
        gives back exactly this model (``==``) despite the m <-> mm conversion. The file
        records its :mod:`~rcmsnake.provenance` (the ``inputs``, e.g. the calibration data,
        with their SHA-256); :meth:`load` ignores it.
        """
        from ..provenance import provenance

        p = Path(path)
        document = {**self._to_document(), "provenance": _jsonable(provenance(inputs))}
        _atomic_write_text(p, _json_text(document) + "\n")
        return p

    def _to_document(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "model": _MODEL_KIND,
            "string_length_mm": _shift(self.string_length, 3),
            "cable_range_mm": [_shift(v, 3) for v in self.cable_range],
            "bernstein_coefficients_mm": [_shift(v, 3) for v in self.bernstein],
            "sinusoids": [
                {"a_mm": _shift(a, 3), "b_rad_per_mm": _shift(b, -3), "c_rad": _shift(c, 0)}
                for a, b, c in self.sines
            ],
            "fit": _jsonable(dict(self.fit_info)),
            "source": self.source,
        }


@cache
def _default_model() -> SDMModel:
    resource = resources.files("rcmsnake") / "data" / _DEFAULT_RESOURCE
    try:
        text = resource.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataFileError(f"{resource}: cannot read the shipped SDM calibration: {err}") from err
    return _model_from_json(text, str(resource))


# --------------------------------------------------------------------------------------------
# The constant-curvature comparison model
# --------------------------------------------------------------------------------------------

_DEFAULT_TENDON_OFFSET = 0.002987
"""Tendon offset fitted to the shipped calibration data (calibration.fit_constant_curvature) [m]."""

_SERIES_THETA = 1e-2
"""Below this bending angle [rad] the arc formulas use their Taylor series (no 0/0)."""


@dataclass(frozen=True)
class ConstantCurvatureSDM(_CableModel):
    """Constant-curvature arc (Webster & Jones) bending in the x-z plane, for comparison.

    The bending angle is ``theta = cable / tendon_offset``; the tip of an arc of ``length`` L is
    ``x = L (1 - cos theta) / theta``, ``y = 0``, ``z = L sin theta / theta``.

    Attributes:
        tendon_offset: Distance of the pulled cable from the neutral axis in [m].
        length: Arc length of the flexible portion in [m].
        cable_range: Cable range (lo, hi) in [m] the model is used on; other cables are refused.
    """

    tendon_offset: float = _DEFAULT_TENDON_OFFSET
    length: float = SNAKE_LENGTH
    cable_range: tuple[float, float] = (0.0, 0.007)

    _what: ClassVar[str] = "constant-curvature SDM model"

    def __post_init__(self) -> None:
        what = "ConstantCurvatureSDM"
        offset = _positive(self.tendon_offset, "tendon_offset", what)
        length = _positive(self.length, "length", what)
        lo, hi = _check_range(self.cable_range, math.inf, what)
        setattr_ = object.__setattr__
        setattr_(self, "tendon_offset", offset)
        setattr_(self, "length", length)
        setattr_(self, "cable_range", (lo, hi))
        self._set_bounds(lo, hi)

    def _eval(self, c: float) -> tuple[float, float, float, float]:
        """(x, z, dx/dc, dz/dc) for an already-checked cable c [m]."""
        big_l = self.length
        k = 1.0 / self.tendon_offset
        th = c * k
        if abs(th) < _SERIES_THETA:
            t2 = th * th
            x = big_l * th * (0.5 - t2 * (1.0 / 24.0 - t2 / 720.0))
            z = big_l * (1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 / 5040.0)))
            dx_dth = big_l * (0.5 - t2 * (1.0 / 8.0 - t2 / 144.0))
            dz_dth = big_l * th * (-1.0 / 3.0 + t2 * (1.0 / 30.0 - t2 / 840.0))
        else:
            s = math.sin(th)
            co = math.cos(th)
            versine = 2.0 * math.sin(0.5 * th) ** 2  # 1 - cos(theta) without cancellation
            x = big_l * versine / th
            z = big_l * s / th
            dx_dth = big_l * (th * s - versine) / (th * th)
            dz_dth = big_l * (th * co - s) / (th * th)
        return x, z, dx_dth * k, dz_dth * k


# --------------------------------------------------------------------------------------------
# Calibration JSON: exact decimal unit shifts, validation, atomic write
# --------------------------------------------------------------------------------------------


def _shift(value: float, places: int) -> Decimal:
    """``value`` times 10**places, exactly, from the digits of ``repr(value)``.

    Shifting the decimal text (rather than multiplying the float by 1000) makes
    float(_shift(_shift(v, 3), -3)) == v for every finite float v, so files round-trip exactly.
    """
    return Decimal(repr(float(value))).scaleb(places)


def _jsonable(obj: Any) -> Any:
    """Fit statistics as JSON-ready values: str keys, plain numbers, non-finite floats -> None."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Decimal):
        return float(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def _json_text(obj: Any, indent: int = 0) -> str:
    """Pretty JSON in which Decimal numbers are written digit for digit (json cannot do that)."""
    pad = "  " * (indent + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{pad}{json.dumps(str(k))}: {_json_text(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(obj, list):
        if all(not isinstance(v, dict | list) for v in obj):
            return "[" + ", ".join(_json_text(v, indent + 1) for v in obj) + "]"
        items = [pad + _json_text(v, indent + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    if isinstance(obj, Decimal):
        return _decimal_text(obj)
    return json.dumps(obj, allow_nan=False, ensure_ascii=False)


def _decimal_text(d: Decimal) -> str:
    """A JSON number for ``d``, plain when of moderate size, always with a '.' or exponent
    so that it reads back as a float (and -0.0 keeps its sign)."""
    text = format(d, "f") if -12 <= d.adjusted() <= 15 else str(d)
    return text if any(ch in text for ch in ".eE") else text + ".0"


def _atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory + os.replace."""
    with atomic_file(path, what="calibration file") as fh:
        fh.write(text)


class _Constant(float):
    """Marks NaN / Infinity found in a JSON file, so the error can name the key."""


def _model_from_json(text: str, origin: str) -> SDMModel:
    """Parse and validate a calibration document; errors are DataFileError naming ``origin``."""

    def fail(message: str) -> DataFileError:
        return DataFileError(f"{origin}: {message}")

    try:
        doc = json.loads(text, parse_float=Decimal, parse_constant=_Constant)
    except json.JSONDecodeError as err:
        raise fail(f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from err
    if not isinstance(doc, dict):
        raise fail(f"expected a JSON object at the top level, got {type(doc).__name__}")

    def get(obj: Mapping[str, Any], key: str, where: str = "") -> Any:
        if key not in obj:
            raise fail(f"missing key '{where}{key}'")
        return obj[key]

    def number(value: Any, key: str, places: int) -> float:
        if isinstance(value, _Constant):
            raise fail(f"key '{key}' is {float(value)!r}; values must be finite numbers")
        if isinstance(value, bool) or not isinstance(value, Decimal | int):
            raise fail(f"key '{key}' must be a number, got {type(value).__name__} {value!r}")
        try:
            result = float(Decimal(value).scaleb(places))
        except (InvalidOperation, OverflowError) as err:
            raise fail(f"key '{key}' = {value} is not a usable number") from err
        if not math.isfinite(result):
            raise fail(f"key '{key}' = {value} is not finite")
        return result

    def numbers(value: Any, key: str, places: int, count: int | None = None) -> list[float]:
        if not isinstance(value, list):
            raise fail(f"key '{key}' must be a list of numbers, got {type(value).__name__}")
        if count is not None and len(value) != count:
            raise fail(f"key '{key}' must hold {count} numbers, got {len(value)}")
        return [number(v, f"{key}[{i}]", places) for i, v in enumerate(value)]

    schema = get(doc, "schema")
    if schema != SCHEMA:
        raise fail(f"not an rcmsnake SDM calibration: schema is {schema!r}, expected {SCHEMA!r}")
    version = get(doc, "schema_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise fail(f"key 'schema_version' must be a positive integer, got {version!r}")
    if version > SCHEMA_VERSION:
        raise fail(
            f"schema_version {version} is newer than this rcmsnake supports "
            f"(it reads schema_version {SCHEMA_VERSION}); upgrade rcmsnake to read this file"
        )
    kind = get(doc, "model")
    if kind != _MODEL_KIND:
        raise fail(f"unknown model kind {kind!r}; supported: {_MODEL_KIND!r}")

    string_length = number(get(doc, "string_length_mm"), "string_length_mm", -3)
    cable_range = numbers(get(doc, "cable_range_mm"), "cable_range_mm", -3, count=2)
    if 0.0 <= cable_range[0] < cable_range[1] and cable_range[1] * 1e3 < METRES_LOOK_MM:  # file mm
        raise fail(
            f"key 'cable_range_mm' = {[c * 1e3 for c in cable_range]} spans under "
            f"{METRES_LOOK_MM} mm: the values look like metres; this key is in mm"
        )
    bernstein = numbers(get(doc, "bernstein_coefficients_mm"), "bernstein_coefficients_mm", -3)
    raw_sines = get(doc, "sinusoids")
    if not isinstance(raw_sines, list) or len(raw_sines) != _N_SINES:
        raise fail(
            f"key 'sinusoids' must be a list of {_N_SINES} objects {{a_mm, b_rad_per_mm, c_rad}}"
        )
    sines = []
    for i, s in enumerate(raw_sines):
        where = f"sinusoids[{i}]."
        if not isinstance(s, dict):
            raise fail(f"key 'sinusoids[{i}]' must be an object, got {type(s).__name__}")
        sines.append(
            (
                number(get(s, "a_mm", where), where + "a_mm", -3),
                number(get(s, "b_rad_per_mm", where), where + "b_rad_per_mm", 3),
                number(get(s, "c_rad", where), where + "c_rad", 0),
            )
        )
    fit = doc.get("fit", {})
    if not isinstance(fit, dict):
        raise fail(f"key 'fit' must be an object, got {type(fit).__name__}")
    source = doc.get("source", "")
    if not isinstance(source, str):
        raise fail(f"key 'source' must be a string, got {type(source).__name__}")
    try:
        return SDMModel(
            bernstein=tuple(bernstein),
            sines=tuple(sines),
            cable_range=(cable_range[0], cable_range[1]),
            string_length=string_length,
            fit_info=_jsonable(fit),
            source=source,
        )
    except InputError as err:
        raise fail(f"inconsistent calibration: {err}") from err
