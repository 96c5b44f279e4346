"""A checked study -> its jobs, each named by the hash of its inputs.

This module's one job is expansion and hashing: lesions x designs x job kinds, each job's
resolved scenario, and the content (bytes) of every file a job reads, so that a worker
needs no shared file system and a job's id names what it computes, not where its files
lie:

* ``lesion_sha256``: SHA-256 of the lesion file's bytes (a phantom: of its STL);
* ``design_sha256``: of the design's overrides, as the scenario resolves them (20 and
  20.0 are one value; a calibration file counts by its content);
* ``scenario_sha256``: of the job's whole resolved scenario (base, fixed overrides, design);
* ``job_id``: of the kind, the lesion (name and content), the scenario and the sweep hole;
* the study hash: of the sorted job ids (one output folder holds one study).
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import DataFileError
from .spec import FILE_KEYS, LesionSource, StudySpec, nested

__all__ = ["Expansion", "Job", "canonical_hash", "expand"]

ID_CHARS = 16  # hex characters of a job id / study hash (64 bits)


def canonical_hash(obj: Any) -> str:
    """SHA-256 (hex) of ``obj``'s canonical JSON (sorted keys, no spaces, no NaN)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Job:
    """One unit of work; pickles small (its files travel separately, by content).

    Attributes:
        job_id: Hash of the inputs (module docstring).
        kind: "reach" or "sweep".
        lesion: The lesion's name; lesion_sha256, lesion_suffix: its content and format.
        design: Index of the design in the study.
        params: The design's values (dotted key -> value, as the study gives them).
        design_sha256, scenario_sha256: Hashes of the design and of the whole scenario.
        scenario: The resolved scenario data (every key); file keys hold the face's paths.
        scenario_path: The base scenario file (for messages), or None.
        files: Scenario file key (dotted) -> SHA-256 of the file its value names.
        sweep_hole: "auto" or a hole index (sweeps).
    """

    job_id: str
    kind: str
    lesion: str
    lesion_sha256: str
    lesion_suffix: str
    design: int
    params: dict[str, Any]
    design_sha256: str
    scenario_sha256: str
    scenario: dict[str, Any] = field(repr=False)
    scenario_path: str | None
    files: dict[str, str]
    sweep_hole: int | str


@dataclass(frozen=True)
class Expansion:
    """A study's jobs (sorted by id), the bytes they read (SHA-256 -> bytes) and its hash."""

    jobs: tuple[Job, ...]
    blobs: dict[str, bytes] = field(repr=False)
    study_hash: str
    duplicates: int  # jobs of identical inputs merged into one


def expand(spec: StudySpec) -> Expansion:
    """Every job of ``spec`` (lesions x designs x kinds); reads the lesion files, generates
    the phantoms and reads every file a scenario names (nothing runs)."""
    from ..scenario.schema import load_scenario

    base = load_scenario(spec.scenario_file)
    blobs: dict[str, bytes] = {}
    lesions = [(src, _store(blobs, _lesion_bytes(src))) for src in spec.lesions]
    designs = []
    for k, design in enumerate(spec.designs):
        scenario = base.with_overrides(**nested({**spec.fixed, **design}))
        files = {}
        for key in FILE_KEYS:
            value = _get(scenario.data, key)
            if value and value != "default":
                files[key] = _store(blobs, _read(Path(value), key))
        hashed = _content_view(scenario.data, files)
        design_view = {key: _get(hashed, key) for key in design}
        designs.append((k, design, scenario.data, files, canonical_hash(design_view), canonical_hash(hashed)))
    jobs: dict[str, Job] = {}
    total = 0
    for kind in spec.jobs:
        hole = spec.sweep_hole if kind == "sweep" else None
        for src, sha in lesions:
            for k, design, data, files, design_sha, scenario_sha in designs:
                total += 1
                job_id = canonical_hash({"kind": kind, "lesion": src.name, "lesion_sha256": sha,
                                         "scenario_sha256": scenario_sha, "sweep_hole": hole})[:ID_CHARS]
                if job_id in jobs:
                    continue
                jobs[job_id] = Job(job_id, kind, src.name, sha, src.suffix, k, dict(design), design_sha,
                                   scenario_sha, copy.deepcopy(data),
                                   str(base.path) if base.path else None, files,
                                   spec.sweep_hole)
    ordered = tuple(jobs[i] for i in sorted(jobs))
    study_hash = canonical_hash(sorted(jobs))[:ID_CHARS]
    return Expansion(ordered, blobs, study_hash, total - len(jobs))


def _store(blobs: dict[str, bytes], data: bytes) -> str:
    sha = hashlib.sha256(data).hexdigest()
    blobs.setdefault(sha, data)
    return sha


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as err:
        raise DataFileError(f"{path}: cannot read the {what} file: {err.strerror or err}") from None


def _lesion_bytes(src: LesionSource) -> bytes:
    if src.path is not None:
        return _read(src.path, "lesion")
    from ..planning.phantoms import lesion_mesh

    mesh = lesion_mesh(**dict(src.phantom or ()))
    return bytes(mesh.export(file_type="stl"))


def _get(data: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        data = data[part]
    return data


def _content_view(data: dict[str, Any], files: dict[str, str]) -> dict[str, Any]:
    """The scenario with each file path replaced by its content's hash: the hashed view."""
    view = copy.deepcopy(data)
    for key, sha in files.items():
        *sections, leaf = key.split(".")
        node = view
        for s in sections:
            node = node[s]
        node[leaf] = f"sha256:{sha}"
    return view
