"""Study files (TOML) -> a checked :class:`StudySpec`: the lesions, the base scenario, the
designs (scenario overrides by dotted key) and the jobs to run.

This module's one job is to read and check a study file, completely, before anything runs:
every override key is checked against the scenario schema (a key the scenario does not
have, or a value it refuses, is an error naming the study file, the key and the design),
every lesion file or glob must match a file of a known format, every file a design names
must exist. Paths are relative to the study file. The layout (README "Studies")::

    [study]
    name = "cutter-and-cone"        # a label for the report
    jobs = ["reach"]                # any of "reach", "sweep"
    keep = "metrics"                # "metrics" (the table) or "runs" (also each job's folder)
    sweep_hole = "auto"             # sweeps: "auto" (best-ranked by reach) or a hole number

    [scenario]
    file = "cup_3holes.toml"        # the base scenario (default: the embedded one)
    set = {"lesion.voxel_mm" = 1.0} # fixed overrides of every job

    [lesions]
    files = ["lesion_lobed.stl", "cohort/*.stl"]
    phantoms = [{shape = "lobed", seeds = [1, 2], volume_ml = 2.0}]

    [grid]                          # every combination ...
    "fixtures.cone_max_deg" = [20.0, 30.0]
    # ... or [sample]: count = 20, seed = 0, [sample.uniform] "key" = [low, high],
    # [sample.choice] "key" = [values]
"""

from __future__ import annotations

import glob
import itertools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError, RcmSnakeError, ScenarioError
from ..planning.lesion import MESH_SUFFIXES
from ..scenario.schema import read_toml

__all__ = ["JOB_KINDS", "KEEP", "LesionSource", "StudySpec", "load_study", "parse_study"]

JOB_KINDS = ("reach", "sweep")
KEEP = ("metrics", "runs")
# Scenario keys naming a file (scenario/schema.py's _FILE_KEYS): a study value is a path
# relative to the study file, shipped to the workers by content.
FILE_KEYS = ("robot.sdm_calibration", "path.file", "plant.calibration_csv")
_NO_FILE = ("", "default")
_MASK_SUFFIXES = (".npz", ".nii", ".nii.gz")
MAX_DESIGNS = 100_000  # a grid beyond this is a typo (a list where a range was meant)
_PHANTOM_KEYS = {"shape", "seeds", "volume_ml", "centre_mm", "tilt_deg", "subdivisions"}


@dataclass(frozen=True)
class LesionSource:
    """One lesion of the cohort: a file, or a generated phantom (planning/phantoms.py).

    Attributes:
        name: Its label in the table (the file's path as the study names it, or
            ``phantom-<shape>-s<seed>-<volume>ml``).
        path: The file (absolute), or None for a phantom.
        phantom: The phantom's :func:`~rcmsnake.planning.phantoms.lesion_mesh` arguments.
    """

    name: str
    path: Path | None = None
    phantom: tuple[tuple[str, Any], ...] | None = None

    @property
    def suffix(self) -> str:
        """The file suffix the worker gives the lesion's bytes (".stl" for a phantom)."""
        if self.path is None:
            return ".stl"
        return ".nii.gz" if self.path.name.lower().endswith(".nii.gz") else self.path.suffix.lower()


@dataclass(frozen=True)
class StudySpec:
    """A checked study.

    Attributes:
        path: The study file (None when parsed from a dict).
        name: Its label.
        jobs: The job kinds, in the file's order.
        keep: "metrics" or "runs".
        sweep_hole: "auto" or a hole index.
        scenario_file: The base scenario (absolute) or None for the embedded default.
        fixed: The overrides of every job (dotted key -> value).
        lesions: The cohort.
        parameters: The dotted keys the designs vary, in the file's order.
        designs: One dict (dotted key -> value) per design; [{}] when nothing varies.
    """

    path: Path | None
    name: str
    jobs: tuple[str, ...]
    keep: str
    sweep_hole: int | str
    scenario_file: Path | None
    fixed: dict[str, Any]
    lesions: tuple[LesionSource, ...]
    parameters: tuple[str, ...]
    designs: tuple[dict[str, Any], ...]


def load_study(path: str | os.PathLike[str]) -> StudySpec:
    """Read and check a study file (see the module docstring)."""
    p = Path(path)
    data = read_toml(p, "study file")
    return parse_study(data, base_dir=p.resolve().parent, origin=str(p), path=p.resolve())


def parse_study(data: dict[str, Any], *, base_dir: Path, origin: str = "study",
                path: Path | None = None) -> StudySpec:
    """Check a study's TOML table; relative paths are taken from ``base_dir``."""
    _only(data, {"study", "scenario", "lesions", "grid", "sample"}, "", origin)
    study = _table(data, "study", origin)
    _only(study, {"name", "jobs", "keep", "sweep_hole"}, "study", origin)
    name = study.get("name", path.stem if path else "study")
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{origin}: 'study.name' must be a non-empty string, got {name!r}")
    jobs = study.get("jobs", ["reach"])
    if (not isinstance(jobs, list) or not jobs or any(j not in JOB_KINDS for j in jobs)
            or len(set(jobs)) != len(jobs)):
        raise ScenarioError(f"{origin}: 'study.jobs' must be a list of distinct {' / '.join(JOB_KINDS)}, "
                            f"got {jobs!r}")
    keep = study.get("keep", "metrics")
    if keep not in KEEP:
        raise ScenarioError(f"{origin}: 'study.keep' must be one of {', '.join(KEEP)}, got {keep!r}")
    hole = study.get("sweep_hole", "auto")
    if hole != "auto" and (isinstance(hole, bool) or not isinstance(hole, int) or hole < 0):
        raise ScenarioError(f"{origin}: 'study.sweep_hole' must be \"auto\" or a hole number >= 0, "
                            f"got {hole!r}")

    scen = _table(data, "scenario", origin)
    _only(scen, {"file", "set"}, "scenario", origin)
    scenario_file = None
    if "file" in scen:
        if not isinstance(scen["file"], str) or not scen["file"]:
            raise ScenarioError(f"{origin}: 'scenario.file' must be a file name, got {scen['file']!r}")
        scenario_file = _existing(base_dir / scen["file"], "scenario.file", origin)
    fixed = _dotted(_table(scen, "set", origin, where="scenario.set"), "scenario.set", origin)
    base = _base_scenario(scenario_file)
    for key in fixed:
        _check_key(key, base.data, "scenario.set", origin)
        fixed[key] = _file_value(key, fixed[key], base_dir, "scenario.set", origin)

    lesions = _lesions(_table(data, "lesions", origin), base_dir, origin)
    if "grid" in data and "sample" in data:
        raise ScenarioError(f"{origin}: give a [grid] or a [sample] of designs, not both")
    if "grid" in data:
        parameters, designs = _grid(_table(data, "grid", origin), base.data, base_dir, origin)
    elif "sample" in data:
        parameters, designs = _sample(_table(data, "sample", origin), base.data, base_dir, origin)
    else:
        parameters, designs = [], [{}]
    overlap = sorted(set(parameters) & set(fixed))
    if overlap:
        raise ScenarioError(f"{origin}: '{overlap[0]}' is both fixed (scenario.set) and varied")
    _check_designs(base, fixed, designs, origin)
    return StudySpec(path, name.strip(), tuple(jobs), keep, hole, scenario_file, fixed, lesions,
                     tuple(parameters), tuple(designs))


# ------------------------------------------------------------------------------ tables
def _table(data: dict[str, Any], key: str, origin: str, *, where: str | None = None) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ScenarioError(f"{origin}: '{where or key}' must be a table [{where or key}]")
    return value


def _only(table: dict[str, Any], known: set[str], where: str, origin: str) -> None:
    for key in table:
        if key not in known:
            name = f"{where}.{key}" if where else key
            raise ScenarioError(f"{origin}: unknown key '{name}' (known here: {', '.join(sorted(known))})")


def _dotted(table: dict[str, Any], where: str, origin: str) -> dict[str, Any]:
    """Nested tables and quoted dotted keys alike -> {"section.key": value}."""
    out: dict[str, Any] = {}

    def walk(prefix: str, node: dict[str, Any]) -> None:
        for key, value in node.items():
            name = f"{prefix}.{key}" if prefix else key
            if isinstance(value, dict):
                walk(name, value)
            elif name in out:
                raise ScenarioError(f"{origin}: '{where}' gives '{name}' twice")
            else:
                out[name] = value

    walk("", table)
    return out


def _check_key(key: str, default: dict[str, Any], where: str, origin: str) -> None:
    """``key`` names a value (not a table) of the scenario schema."""
    node: Any = default
    parts = key.split(".")
    for depth, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            here = ".".join(parts[:depth])
            known = ", ".join(sorted(node)) if isinstance(node, dict) else "(a value, not a table)"
            raise ScenarioError(f"{origin}: '{where}' key '{key}' is not a scenario key "
                                f"(known in {'[' + here + ']' if here else 'the scenario'}: {known})")
        node = node[part]
    if isinstance(node, dict):
        raise ScenarioError(f"{origin}: '{where}' key '{key}' is a table of the scenario; name one of its "
                            f"keys ({', '.join(sorted(node))})")
    if key == "schema_version":
        raise ScenarioError(f"{origin}: '{where}' cannot vary 'schema_version'")


def _file_value(key: str, value: Any, base_dir: Path, where: str, origin: str) -> Any:
    """A file key's value, made absolute against the study file (it must exist)."""
    if key not in FILE_KEYS or not isinstance(value, str) or value in _NO_FILE:
        return value
    return str(_existing(base_dir / value, f"{where} {key}", origin))


def _existing(path: Path, what: str, origin: str) -> Path:
    p = path.resolve()
    if not p.is_file():
        raise DataFileError(f"{origin}: '{what}' file {path} not found")
    return p


def _base_scenario(scenario_file: Path | None):
    from ..scenario.schema import load_scenario

    return load_scenario(scenario_file)


# ------------------------------------------------------------------------------ lesions
def _lesions(table: dict[str, Any], base_dir: Path, origin: str) -> tuple[LesionSource, ...]:
    _only(table, {"files", "phantoms"}, "lesions", origin)
    files = table.get("files", [])
    if not isinstance(files, list) or not all(isinstance(f, str) and f for f in files):
        raise ScenarioError(f"{origin}: 'lesions.files' must be a list of file names or globs, got {files!r}")
    out: list[LesionSource] = []
    for pattern in files:
        full = pattern if Path(pattern).is_absolute() else str(base_dir / pattern)
        if glob.has_magic(pattern):
            matches = sorted(glob.glob(full, recursive=True))
            matches = [m for m in matches if Path(m).is_file()]
            if not matches:
                raise DataFileError(f"{origin}: 'lesions.files' glob {pattern!r} matches no file "
                                    f"(looked in {base_dir})")
        else:
            matches = [full]
        for m in matches:
            p = Path(m)
            if not p.is_file():
                raise DataFileError(f"{origin}: 'lesions.files' lesion file {pattern} not found "
                                    f"(looked in {base_dir})")
            lower = p.name.lower()
            if not (p.suffix.lower() in MESH_SUFFIXES or any(lower.endswith(s) for s in _MASK_SUFFIXES)):
                raise DataFileError(f"{origin}: lesion {m}: unknown format; expected a mesh "
                                    f"({', '.join(MESH_SUFFIXES)}) or a voxel mask (.npz, .nii, .nii.gz)")
            label = _label(p, base_dir)
            out.append(LesionSource(label, p.resolve()))
    phantoms = table.get("phantoms", [])
    if not isinstance(phantoms, list) or not all(isinstance(t, dict) for t in phantoms):
        raise ScenarioError(f"{origin}: 'lesions.phantoms' must be a list of tables, got {phantoms!r}")
    for k, spec in enumerate(phantoms):
        out.extend(_phantoms(spec, f"lesions.phantoms[{k}]", origin))
    if not out:
        raise ScenarioError(f"{origin}: the study names no lesion ('lesions.files' or 'lesions.phantoms')")
    names = [s.name for s in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ScenarioError(f"{origin}: lesion {dup} is named twice")
    return tuple(out)


def _label(p: Path, base_dir: Path) -> str:
    try:
        return str(p.resolve().relative_to(base_dir))
    except ValueError:
        return str(p.resolve())


def _phantoms(spec: dict[str, Any], where: str, origin: str) -> list[LesionSource]:
    from ..planning.phantoms import SHAPES

    _only(spec, _PHANTOM_KEYS, where, origin)
    shape = spec.get("shape", "lobed")
    if shape not in SHAPES:
        raise ScenarioError(f"{origin}: '{where}.shape' must be one of {', '.join(SHAPES)}, got {shape!r}")
    seeds = spec.get("seeds", [0])
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise ScenarioError(f"{origin}: '{where}.seeds' must be a list of integers >= 0, got {seeds!r}")
    args: dict[str, Any] = {"shape": shape}
    for key, default in (("volume_ml", 10.0), ("tilt_deg", 0.0)):
        value = spec.get(key, default)
        if not _finite(value) or (key == "volume_ml" and not 0 < value <= 1000):
            raise ScenarioError(f"{origin}: '{where}.{key}' must be a finite number"
                                f"{' in (0, 1000] mL' if key == 'volume_ml' else ''}, got {value!r}")
        args[key] = float(value)
    centre = spec.get("centre_mm", [4.0, -3.0, 50.0])
    if not (isinstance(centre, list) and len(centre) == 3 and all(map(_finite, centre))):
        raise ScenarioError(f"{origin}: '{where}.centre_mm' must be a list of 3 finite numbers, "
                            f"got {centre!r}")
    args["centre_mm"] = tuple(float(c) for c in centre)
    sub = spec.get("subdivisions", 3)
    if isinstance(sub, bool) or not isinstance(sub, int) or not 1 <= sub <= 6:
        raise ScenarioError(f"{origin}: '{where}.subdivisions' must be an integer in 1-6, got {sub!r}")
    args["subdivisions"] = sub
    out = []
    for seed in seeds:
        items = tuple(sorted({**args, "seed": seed}.items()))
        out.append(LesionSource(f"phantom-{shape}-s{seed}-{args['volume_ml']:g}ml", None, items))
    return out


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# ------------------------------------------------------------------------------ designs
def _grid(table: dict[str, Any], default: dict[str, Any], base_dir: Path,
          origin: str) -> tuple[list[str], list[dict[str, Any]]]:
    axes = _dotted(table, "grid", origin)
    if not axes:
        raise ScenarioError(f"{origin}: '[grid]' is empty: name a scenario key and its values")
    values = []
    for key, options in axes.items():
        _check_key(key, default, "grid", origin)
        if not isinstance(options, list) or not options:
            raise ScenarioError(f"{origin}: 'grid' key '{key}' must be a non-empty list of values, "
                                f"got {options!r}")
        values.append([_file_value(key, v, base_dir, "grid", origin) for v in options])
    count = math.prod(len(v) for v in values)
    if count > MAX_DESIGNS:
        raise ScenarioError(f"{origin}: the grid has {count} designs (more than {MAX_DESIGNS})")
    keys = list(axes)
    return keys, [dict(zip(keys, combo)) for combo in itertools.product(*values)]


def _sample(table: dict[str, Any], default: dict[str, Any], base_dir: Path,
            origin: str) -> tuple[list[str], list[dict[str, Any]]]:
    _only(table, {"count", "seed", "uniform", "choice"}, "sample", origin)
    count, seed = table.get("count"), table.get("seed", 0)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_DESIGNS:
        raise ScenarioError(f"{origin}: 'sample.count' must be an integer in 1-{MAX_DESIGNS}, got {count!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"{origin}: 'sample.seed' must be an integer >= 0, got {seed!r}")
    uniform = _dotted(_table(table, "uniform", origin, where="sample.uniform"), "sample.uniform", origin)
    choice = _dotted(_table(table, "choice", origin, where="sample.choice"), "sample.choice", origin)
    if not uniform and not choice:
        raise ScenarioError(f"{origin}: '[sample]' needs [sample.uniform] or [sample.choice] keys")
    both = sorted(set(uniform) & set(choice))
    if both:
        raise ScenarioError(f"{origin}: '{both[0]}' is in both sample.uniform and sample.choice")
    for key, bounds in uniform.items():
        _check_key(key, default, "sample.uniform", origin)
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(map(_finite, bounds))
                and bounds[0] <= bounds[1]):
            raise ScenarioError(f"{origin}: 'sample.uniform' key '{key}' must be [low, high], got {bounds!r}")
    for key, options in choice.items():
        _check_key(key, default, "sample.choice", origin)
        if not isinstance(options, list) or not options:
            raise ScenarioError(f"{origin}: 'sample.choice' key '{key}' must be a non-empty list, "
                                f"got {options!r}")
        choice[key] = [_file_value(key, v, base_dir, "sample.choice", origin) for v in options]
    # One generator, keys drawn in the file's order per design: the same file, the same designs.
    rng = np.random.default_rng(seed)
    keys = [*uniform, *choice]
    designs = []
    for _ in range(count):
        design: dict[str, Any] = {}
        for key, (lo, hi) in uniform.items():
            design[key] = float(rng.uniform(lo, hi))
        for key, options in choice.items():
            design[key] = options[int(rng.integers(len(options)))]
        designs.append(design)
    return keys, designs


def nested(dotted: dict[str, Any]) -> dict[str, Any]:
    """{"a.b": 1} -> {"a": {"b": 1}} (the shape of ``Scenario.with_overrides``)."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        node = out
        *sections, leaf = key.split(".")
        for s in sections:
            node = node.setdefault(s, {})
        node[leaf] = value
    return out


def _check_designs(base, fixed: dict[str, Any], designs: list[dict[str, Any]], origin: str) -> None:
    """Build every design's scenario (the schema's type, range and consistency checks) and
    load every SDM calibration it names, before anything runs."""
    from ..kinematics.sdm import SDMModel

    calibrations: set[str] = set()
    for k, design in enumerate(designs):
        try:
            scenario = base.with_overrides(**nested({**fixed, **design}))
        except RcmSnakeError as err:
            text = str(err).removeprefix(f"{base.origin}: ")
            shown = ", ".join(f"{key}={value!r}" for key, value in design.items()) or "the base scenario"
            raise ScenarioError(f"{origin}: design {k} ({shown}): {text}") from None
        calibrations.add(scenario.settings.robot.sdm_calibration)
    for name in sorted(calibrations - {"default"}):
        try:
            SDMModel.load(name)
        except RcmSnakeError as err:
            raise ScenarioError(f"{origin}: robot.sdm_calibration {name}: {err}") from None
