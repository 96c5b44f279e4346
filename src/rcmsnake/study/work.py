"""The worker side of a study: run one job, return its outcome (a small, picklable value).

This module's one job is to turn a :class:`~rcmsnake.study.jobs.Job` and the bytes of the
files it reads into an :class:`Outcome`: the status, the error message, the wall time and
every metric, flattened to ``dotted.keys`` (and, when the study keeps runs, the job's own
result object for the face's writers). It calls the pure jobs (:func:`~rcmsnake.planning.reach.reach`,
:func:`~rcmsnake.simulation.sweep.run_sweep`) and imports the engine only, never
matplotlib or a writer: a worker of a cluster runs it with the core dependencies. A job
that raises records its error; it never stops the study.

The files arrive as bytes and are written into a private temporary folder (a worker needs
no shared file system); the scenario's file keys are pointed at them.

A worker keeps the last tip workspaces it built (:class:`~rcmsnake.planning.reach.TipWorkspace`,
about half of a small reach's time): they depend on the SDM and the limits only, not on the
lesion or the cutter, so the jobs of one design over a cohort share them. A workspace is a
deterministic function of its key: a reused one gives the very numbers of a new one.
"""

from __future__ import annotations

import copy
import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .jobs import Job

__all__ = ["Outcome", "flatten", "run_job"]

_WORKSPACES: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
_KEEP_WORKSPACES = 16  # a few MB each


@dataclass(frozen=True)
class Outcome:
    """What a job gave.

    Attributes:
        status: "ok", "failed" (the job raised: ``error`` says why) or "lost" (its
            workers kept dying; set by the runner).
        error: One line, or None.
        wall_s: The job's wall time on its worker [s].
        metrics: Flattened metrics (dotted key -> number, string, bool or None).
        result: The job's result (a ReachReport or a SweepResult) when the study keeps runs,
            for the face to write; else None.
    """

    status: str
    error: str | None
    wall_s: float
    metrics: dict[str, Any] = field(default_factory=dict)
    result: Any = field(default=None, repr=False)


def flatten(value: Any, prefix: str) -> dict[str, Any]:
    """Nested dicts and lists -> {"prefix.key.0": scalar}; numpy scalars -> Python ones."""
    out: dict[str, Any] = {}
    if isinstance(value, dict):
        for key, item in value.items():
            out.update(flatten(item, f"{prefix}.{key}"))
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            out.update(flatten(item, f"{prefix}.{i}"))
    else:
        if hasattr(value, "item") and callable(value.item):  # numpy scalar
            value = value.item()
        out[prefix] = value
    return out


def run_job(job: Job, lesion_bytes: bytes, files: dict[str, bytes], keep_runs: bool = False) -> Outcome:
    """Run ``job`` (``files``: SHA-256 -> bytes of every file its scenario names)."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rcmsnake-job-") as tmp:
        folder = Path(tmp)
        try:
            metrics, result = _run(job, folder, lesion_bytes, files, keep_runs)
        except Exception as err:  # noqa: BLE001  (any failure is this job's row, not the study's end)
            text = (str(err).replace(str(folder / f"lesion{job.lesion_suffix}"), job.lesion)
                    .replace(str(folder), "<job>"))
            detail = text.splitlines()[0] if text else ""
            message = detail if _is_ours(err) else f"{type(err).__name__}: {detail}"
            return Outcome("failed", message, time.perf_counter() - start)
    return Outcome("ok", None, time.perf_counter() - start, metrics, result)


def _is_ours(err: Exception) -> bool:
    from ..errors import RcmSnakeError

    return isinstance(err, RcmSnakeError)


def _run(job: Job, folder: Path, lesion_bytes: bytes, files: dict[str, bytes],
         keep_runs: bool) -> tuple[dict[str, Any], Any]:
    from ..planning.lesion import load_lesion
    from ..scenario.schema import Scenario

    data = copy.deepcopy(job.scenario)
    for key, sha in job.files.items():
        *sections, leaf = key.split(".")
        node = data
        for s in sections:
            node = node[s]
        local = folder / sha[:16] / Path(node[leaf]).name  # the original name, for messages
        local.parent.mkdir(exist_ok=True)
        local.write_bytes(files[sha])
        node[leaf] = str(local)
    scenario = Scenario(data, Path(job.scenario_path) if job.scenario_path else None)
    lesion_path = folder / f"lesion{job.lesion_suffix}"
    lesion_path.write_bytes(lesion_bytes)
    opts = scenario.settings.lesion
    # room for the over-cut accounting, as `rcmsnake sweep` gives it
    margin = opts.sweep_margin if job.kind == "sweep" else 0.0
    lesion = load_lesion(lesion_path, frame=opts.frame, hole=scenario.hole(), voxel=opts.voxel,
                         margin=margin)
    if job.kind == "reach":
        sdm = job.files.get("robot.sdm_calibration", scenario.settings.robot.sdm_calibration)
        return _reach(scenario, lesion, sdm, keep_runs)
    return _sweep(scenario, lesion, job.sweep_hole, keep_runs)


def _workspace(scenario: Any, sdm_key: str, rigid: bool) -> Any:
    """The scenario's tip workspace, from this worker's cache when it built it already."""
    from ..planning.reach import ReachLimits, TipWorkspace

    key = (sdm_key, ReachLimits.from_scenario(scenario), rigid)
    if key in _WORKSPACES:
        _WORKSPACES.move_to_end(key)
        return _WORKSPACES[key]
    ws = TipWorkspace.from_scenario(scenario, rigid=rigid)
    _WORKSPACES[key] = ws
    while len(_WORKSPACES) > _KEEP_WORKSPACES:
        _WORKSPACES.popitem(last=False)
    return ws


def _reach(scenario: Any, lesion: Any, sdm_key: str, keep_runs: bool) -> tuple[dict[str, Any], Any]:
    from ..planning.reach import reach

    report = reach(scenario, lesion, workspace=_workspace(scenario, sdm_key, False),
                   rigid_workspace=_workspace(scenario, sdm_key, True))
    best = report.best
    metrics = {
        "reach.best_hole": best.index,
        "reach.best_reachable_fraction": best.reachable_fraction,
        "reach.best_rigid_reachable_fraction": best.rigid_reachable_fraction,
        "reach.best_tip_reachable_fraction": best.tip_reachable_fraction,
        "reach.union_reachable_fraction": report.union[-1][1],
        **flatten(report.to_json(), "reach"),
    }
    return _clean(metrics), (report if keep_runs else None)


def _sweep(scenario: Any, lesion: Any, hole: int | str, keep_runs: bool) -> tuple[dict[str, Any], Any]:
    from ..simulation.sweep import run_sweep

    result = run_sweep(scenario, lesion, hole=hole)
    metrics = {**flatten(result.coverage, "sweep"), **flatten(result.metrics, "sweep.run")}
    return _clean(metrics), (result if keep_runs else None)


def _clean(metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics as table cells: numbers, strings, bools or None; anything else as its text."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if isinstance(value, (bool, int, float, str)) or value is None:
            out[key] = value
        else:
            out[key] = str(value)
    return out
