"""``rcmsnake study``: read a study, check everything, run its jobs, write the table, the
figures and the report.

This module's one job is the order of things. Everything that can be wrong with the input
is found before anything runs or is written: the study file (every key against the
scenario schema), the lesion files, the output folder (it must be new, or hold this same
study with ``resume``), the optional parts (pyarrow, matplotlib) and the scheduler. Then
each finished job's row goes to disk at once (:mod:`rcmsnake.study.table`); the final
table, the figures and ``report.md`` are written at the end.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from .. import __version__
from ..errors import RcmSnakeError
from .jobs import Expansion, Job, expand
from .runner import CONNECT_TIMEOUT_S, Engine, Progress, connect, cores, run_jobs
from .spec import FILE_KEYS, StudySpec, load_study
from .table import INPUT_COLUMNS, ResultTable, import_pyarrow
from .work import Outcome

__all__ = ["REFERENCE_COST_S", "StudyResult", "job_row", "plan_text", "run_study"]

DEFAULT_OUT = "results-study"
# [s per job] A job's cost on one core of this project's 2-core test machine (the issue's
# figures: a reach about 1.4 s, a sweep 4-64 s), used by --dry-run until the folder holds
# measured rows.
REFERENCE_COST_S = {"reach": 1.5, "sweep": 30.0}
COMPACT_EVERY_S = 30.0  # the table is rebuilt this often while jobs finish (and at the end)


@dataclass(frozen=True)
class StudyResult:
    """What ``run_study`` did: the folder, the rows by status, the jobs it ran now."""

    out_dir: Path
    study_hash: str
    total: int
    ran: int
    ok: int
    failed: int
    lost: int
    elapsed_s: float


def run_study(study: str | os.PathLike[str] | StudySpec, *, out: str | os.PathLike[str] | None = None,
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              dry_run: bool = False, plots: bool = True, progress: bool = True,
              engine: Engine | None = None, stream: TextIO | None = None,
              connect_timeout: float = CONNECT_TIMEOUT_S,
              function: Callable[..., Outcome] | None = None) -> StudyResult:
    """Run a study (a file or a parsed :class:`StudySpec`); see the module docstring.

    Args:
        out: The output folder (default ``results-study``).
        scheduler: A Dask scheduler address; else a ``LocalCluster`` of ``workers``
            processes (default: one per core). ``engine``: an already connected one (kept open).
        resume: Run only the jobs the folder has no row for (and those "lost").
        dry_run: Print the plan (job count, estimated time) and stop.
        plots: Write the summary figures (needs matplotlib, the ``[plot]`` extra).
        progress: The progress bar on ``stream`` (default stderr).
        connect_timeout: How long to wait for the scheduler [s].
        function: The worker function (default :func:`rcmsnake.study.work.run_job`).

    Raises:
        RcmSnakeError: a bad study, lesion, folder or scheduler, before anything runs.
    """
    stream = stream if stream is not None else sys.stderr
    spec = study if isinstance(study, StudySpec) else load_study(study)
    if scheduler is not None and workers is not None:
        raise RcmSnakeError("give --scheduler or --workers, not both")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise RcmSnakeError(f"--workers must be a whole number >= 1, got {workers!r}")
    import_pyarrow()
    if plots and not dry_run:
        from .figures import require_matplotlib

        require_matplotlib()
    expansion = expand(spec)
    folder = Path(out if out is not None else DEFAULT_OUT)
    table = ResultTable(folder)
    table.check(expansion.study_hash, resume=resume or dry_run)
    done = table.rows()
    todo = [j for j in expansion.jobs if done.get(j.job_id, {}).get("status") not in ("ok", "failed")]
    if dry_run:
        count = workers or (None if scheduler else cores())
        if count is None:
            probe = connect(scheduler, timeout=connect_timeout)
            try:
                count = probe.workers
            finally:
                probe.close()
        stream.write(plan_text(spec, expansion, folder, done, todo, count) + "\n")
        return StudyResult(folder, expansion.study_hash, len(expansion.jobs), 0, *_counts(done, expansion),
                           0.0)
    own = engine is None
    engine = engine or connect(scheduler, workers, timeout=connect_timeout)
    start = time.monotonic()
    try:
        table.claim(_description(spec, expansion))
        runs = folder / "runs"
        last = [time.monotonic()]

        def record(job: Job, outcome: Outcome) -> None:
            if outcome.result is not None:  # before the row: a row on disk means its job is complete
                _write_run(runs / job.job_id, job, outcome.result, plots=plots)
            table.write(job_row(job, outcome, spec))
            if time.monotonic() - last[0] > COMPACT_EVERY_S:
                last[0] = time.monotonic()
                table.compact(final=False)

        bar = Progress(len(todo), stream, enabled=progress)
        run_jobs(engine, todo, expansion.blobs, record, keep_runs=spec.keep == "runs", progress=bar,
                 **({"function": function} if function is not None else {}))
    finally:
        if own:
            engine.close()
    rows = table.rows()
    table.compact(rows)
    ordered = [rows[j.job_id] for j in expansion.jobs if j.job_id in rows]
    from .report import write_report

    figures: list[str] = []
    if plots:
        from .figures import write_figures

        figures = [p.name for p in write_figures(ordered, spec, folder)]
    write_report(ordered, spec, expansion, folder, figures=figures)
    return StudyResult(folder, expansion.study_hash, len(expansion.jobs), len(todo),
                       *_counts(rows, expansion), time.monotonic() - start)


def _counts(rows: dict[str, dict[str, Any]], expansion: Expansion) -> tuple[int, int, int]:
    statuses = [rows[j.job_id].get("status") for j in expansion.jobs if j.job_id in rows]
    return statuses.count("ok"), statuses.count("failed"), statuses.count("lost")


def job_row(job: Job, outcome: Outcome, spec: StudySpec) -> dict[str, Any]:
    """The table row of a finished job: inputs, their hashes, the outcome, every metric."""
    row: dict[str, Any] = {c: getattr(job, c) for c in INPUT_COLUMNS}
    for key, value in job.params.items():
        row[f"param.{key}"] = _param_cell(key, value, spec)
    row.update(status=outcome.status, error=outcome.error, wall_s=outcome.wall_s)
    row.update(outcome.metrics)
    return row


def _param_cell(key: str, value: Any, spec: StudySpec) -> Any:
    if key in FILE_KEYS and isinstance(value, str) and value not in ("", "default") and spec.path:
        try:
            return str(Path(value).relative_to(spec.path.parent))
        except ValueError:
            return value
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return value


def _write_run(folder: Path, job: Job, result: Any, *, plots: bool) -> None:
    """A kept job's folder, by the CLI's own writers: what ``rcmsnake reach`` / ``sweep``
    write (the sweep without its viewer page: ``rcmsnake view`` builds it)."""
    if job.kind == "reach":
        from ..outputs.reach import write_reach

        write_reach(result, folder, plots=plots)
    else:
        from ..outputs.sweeps import write_sweep

        write_sweep(result, folder, plots=plots, viewer=False)


def _description(spec: StudySpec, expansion: Expansion) -> dict[str, Any]:
    return {
        "study_hash": expansion.study_hash,
        "name": spec.name,
        "study_file": str(spec.path) if spec.path else None,
        "jobs": len(expansion.jobs),
        "lesions": [s.name for s in spec.lesions],
        "parameters": list(spec.parameters),
        "designs": len(spec.designs),
        "kinds": list(spec.jobs),
        "rcmsnake_version": __version__,
    }


def plan_text(spec: StudySpec, expansion: Expansion, folder: Path, done: dict[str, dict[str, Any]],
              todo: list[Job], workers: int) -> str:
    """The --dry-run summary: the job count, what is done, the estimated time."""
    costs, basis = {}, []
    for kind in spec.jobs:
        measured = [r["wall_s"] for r in done.values() if r.get("kind") == kind and r.get("status") == "ok"]
        if measured:
            costs[kind] = sum(measured) / len(measured)
            basis.append(f"{kind} {costs[kind]:.2f} s/job measured over {len(measured)} rows")
        else:
            costs[kind] = REFERENCE_COST_S[kind]
            basis.append(f"{kind} ~{costs[kind]:g} s/job (reference)")
    total = sum(costs[j.kind] for j in todo)
    from .runner import _duration

    dup = f", {expansion.duplicates} duplicates merged" if expansion.duplicates else ""
    return (f"study {spec.name} (hash {expansion.study_hash}): {len(expansion.jobs)} jobs = "
            f"{len(spec.lesions)} lesions x {len(spec.designs)} designs x {len(spec.jobs)} kinds "
            f"({', '.join(spec.jobs)}){dup}\n"
            f"  {len(expansion.jobs) - len(todo)} already in {folder}, {len(todo)} to run\n"
            f"  estimated {_duration(total / max(1, workers))} on {workers} workers "
            f"({'; '.join(basis)})")
