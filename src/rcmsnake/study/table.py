"""The study's results table: one row per job, written as jobs finish, compacted at the end.

This module's one job is the table on disk. Each finished job's row is one small file
``parts/<job_id>.json``, written atomically (a kill loses no finished row and leaves no
half-written one); :meth:`ResultTable.compact` gathers the rows (those of an earlier
``results.parquet`` and the parts), sorted by job id, into ``results.parquet`` (pyarrow)
and ``results.csv``, then removes the parts it holds. The folder's ``study.json`` names the
study (its hash), so a folder never mixes two studies' rows.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from ..errors import DataFileError, RcmSnakeError, ScenarioError
from ..fileio import atomic_file

__all__ = ["INPUT_COLUMNS", "OUTCOME_COLUMNS", "ResultTable", "import_pyarrow"]

INPUT_COLUMNS = ("job_id", "kind", "lesion", "lesion_sha256", "design", "design_sha256", "scenario_sha256")
OUTCOME_COLUMNS = ("status", "error", "wall_s")
TABLE = "results.parquet"
CSV = "results.csv"
PARTS = "parts"
STUDY = "study.json"


def import_pyarrow() -> Any:
    """pyarrow, or the error that says how to install it (the ``[study]`` extra)."""
    try:
        import pyarrow
        import pyarrow.csv
        import pyarrow.parquet  # noqa: F401
    except ImportError as err:
        raise RcmSnakeError(f"studies need pyarrow ({err}); install it with: pip install 'rcmsnake[study]'") \
            from err
    return pyarrow


class ResultTable:
    """The results of one study in ``folder``.

    Args:
        folder: The output folder (created by :meth:`claim`).
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.parts = self.folder / PARTS

    # -- the folder -------------------------------------------------------------------
    def check(self, study_hash: str, *, resume: bool) -> None:
        """Refuse a folder that holds another study, anything else, or (without ``resume``)
        this study's rows already; nothing is written."""
        f = self.folder
        if f.exists() and not f.is_dir():
            raise ScenarioError(f"--out {f}: exists and is not a folder")
        if not f.exists() or not any(f.iterdir()):
            return
        marker = f / STUDY
        if not marker.is_file():
            raise ScenarioError(f"--out {f}: the folder holds files but no {STUDY}: it is not a study's "
                                "output; choose another --out")
        try:
            held = json.loads(marker.read_text(encoding="utf-8"))["study_hash"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ScenarioError(f"--out {f}: unreadable {STUDY} ({err}); choose another --out") from None
        if held != study_hash:
            raise ScenarioError(f"--out {f}: the folder holds another study (study hash {held}, this one "
                                f"{study_hash}); choose another --out")
        if not resume:
            raise ScenarioError(f"--out {f}: the folder already holds this study ({len(self.rows())} rows); "
                                "pass --resume to run what is missing, or choose another --out")

    def claim(self, description: dict[str, Any]) -> None:
        """Create the folder and its ``study.json`` (``description`` holds ``study_hash``;
        the file also records its :mod:`~rcmsnake.provenance`)."""
        from ..provenance import PROVENANCE_KEY, provenance

        self.parts.mkdir(parents=True, exist_ok=True)
        with atomic_file(self.folder / STUDY, what="the study description") as fh:
            json.dump({PROVENANCE_KEY: provenance(), **description}, fh, indent=2, sort_keys=True)
            fh.write("\n")

    # -- rows -------------------------------------------------------------------------
    def write(self, row: dict[str, Any]) -> None:
        """Record one finished job (atomic: the part is whole or absent)."""
        with atomic_file(self.parts / f"{row['job_id']}.json", what="a result row") as fh:
            json.dump(row, fh, allow_nan=True)

    def rows(self) -> dict[str, dict[str, Any]]:
        """Every recorded row by job id: the table's, then the parts' (newer)."""
        out: dict[str, dict[str, Any]] = {}
        table = self.folder / TABLE
        if table.is_file():
            pa = import_pyarrow()
            try:
                for row in pa.parquet.read_table(table).to_pylist():
                    out[row["job_id"]] = row
            except (OSError, pa.ArrowException) as err:
                raise DataFileError(f"{table}: cannot read the results table: {err}") from None
        if self.parts.is_dir():
            for part in sorted(self.parts.glob("*.json")):
                try:
                    row = json.loads(part.read_text(encoding="utf-8"))
                except (OSError, ValueError) as err:
                    raise DataFileError(f"{part}: unreadable result row: {err}") from None
                out[row["job_id"]] = row
        return out

    def compact(self, rows: dict[str, dict[str, Any]] | None = None, *, final: bool = True) -> int:
        """Write ``results.parquet`` and ``results.csv`` from every row and remove the parts
        they now hold (``final``: the ``parts`` folder too, when empty). Returns the row count."""
        pa = import_pyarrow()
        rows = self.rows() if rows is None else rows
        ordered = [rows[k] for k in sorted(rows)]
        columns = _columns(ordered)
        table = pa.table({c: _array(pa, [r.get(c) for r in ordered]) for c in columns})
        try:
            with atomic_file(self.folder / TABLE, what="the results table", binary=True) as fh:
                pa.parquet.write_table(table, fh)
            with atomic_file(self.folder / CSV, what="the results table (CSV)", binary=True) as fh:
                pa.csv.write_csv(table, fh)
        except pa.ArrowException as err:
            raise DataFileError(f"{self.folder}: cannot write the results table: {err}") from None
        held = set(rows)
        for part in self.parts.glob("*.json") if self.parts.is_dir() else ():
            if part.stem in held:
                part.unlink()
        if final and self.parts.is_dir():
            for stale in self.parts.glob(".*.tmp"):  # a part a killed study was writing
                stale.unlink()
            if not any(self.parts.iterdir()):
                self.parts.rmdir()
        return len(ordered)


def _columns(rows: list[dict[str, Any]]) -> list[str]:
    """Inputs, parameters, outcome, then the metrics: each group in natural order of the
    names (holes.2 before holes.10), so the columns depend on the rows' keys only, never
    on the order the jobs finished or on what an earlier compaction held."""
    seen = {key for row in rows for key in row}
    params = sorted((c for c in seen if c.startswith("param.")), key=_natural)
    first = [*INPUT_COLUMNS, *params, *OUTCOME_COLUMNS]
    return first + sorted(seen - set(first), key=_natural)


def _natural(name: str) -> list[tuple[int, int | str]]:
    return [(0, int(part)) if part.isdigit() else (1, part) for part in name.split(".")]


def _array(pa: Any, values: list[Any]) -> Any:
    """One column; a column of mixed kinds (or all empty) is stored as text."""
    if all(v is None for v in values):
        return pa.array(values, type=pa.string())
    kinds = {type(v) for v in values if v is not None}
    if kinds <= {int, float} and float in kinds:
        return pa.array([None if v is None else float(v) for v in values], type=pa.float64())
    if len(kinds) == 1:
        try:
            return pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
            pass
    return pa.array([None if v is None else (v if isinstance(v, str) else _text(v)) for v in values],
                    type=pa.string())


def _text(value: Any) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return json.dumps(value)
