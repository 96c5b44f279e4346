"""The study's ``report.md``: the jobs by status, the best design per objective, the best
hole per lesion, the SDM against a rigid tool and the coverage by parameter value.

This module's one job is that text. Designs are compared over one cohort: the lesions on
which some design succeeded. A design whose job failed on one of them is left out (a mean
over fewer lesions would not compare with the others'); a lesion on which every design
failed (out of reach, unreadable) is left out of every mean and named.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..fileio import atomic_file
from .figures import COVERAGE
from .jobs import Expansion
from .spec import StudySpec

__all__ = ["OBJECTIVES", "best_designs", "report_text", "write_report"]

# (kind, metric, aggregate over the cohort, higher is better, label)
OBJECTIVES = (
    ("reach", "reach.best_reachable_fraction", "mean", True, "mean coverage, best hole (reach)"),
    ("reach", "reach.best_reachable_fraction", "min", True, "worst-lesion coverage, best hole (reach)"),
    ("reach", "reach.union_reachable_fraction", "mean", True, "mean coverage, all holes (reach)"),
    ("sweep", "sweep.achieved_fraction", "mean", True, "mean removed share (sweep)"),
    ("sweep", "sweep.achieved_fraction", "min", True, "worst-lesion removed share (sweep)"),
    ("sweep", "sweep.overcut_ml", "mean", False, "least mean over-cut (sweep)"),
)


def _design_label(spec: StudySpec, k: int, rows: list[dict[str, Any]]) -> str:
    if not spec.parameters:
        return "the base scenario"
    sample = next((r for r in rows if r.get("design") == k), {})
    parts = [f"{p} = {_cell(sample.get(f'param.{p}', spec.designs[k][p]))}" for p in spec.parameters]
    return f"design {k} ({', '.join(parts)})"


def _cell(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def best_designs(rows: list[dict[str, Any]], spec: StudySpec) -> list[dict[str, Any]]:
    """Per objective (of the kinds the study ran): the best design, its value, the runner-up,
    the designs left out (a job failed where another design's succeeded) and the lesions
    left out (no design succeeded on them: a property of the lesion, not of a design)."""
    out = []
    for kind, metric, agg, higher, label in OBJECTIVES:
        if kind not in spec.jobs:
            continue
        values: dict[int, dict[str, float]] = defaultdict(dict)
        for r in rows:
            if r.get("kind") == kind and r.get("status") == "ok" and isinstance(r.get(metric), (int, float)):
                values[r["design"]][r["lesion"]] = float(r[metric])
        cohort = [s.name for s in spec.lesions if any(s.name in v for v in values.values())]
        scores = {k: (min if agg == "min" else _mean)([v[n] for n in cohort])
                  for k, v in values.items() if cohort and all(n in v for n in cohort)}
        incomplete = sorted(k for k in range(len(spec.designs)) if k not in scores)
        ranked = sorted(scores, key=lambda k: ((-scores[k] if higher else scores[k]), k))
        out.append({"objective": label, "metric": metric, "aggregate": agg, "kind": kind,
                    "best": ranked[0] if ranked else None, "value": scores[ranked[0]] if ranked else math.nan,
                    "runner_up": ranked[1] if len(ranked) > 1 else None,
                    "runner_up_value": scores[ranked[1]] if len(ranked) > 1 else math.nan,
                    "incomplete": incomplete,
                    "lesions_left_out": [s.name for s in spec.lesions if s.name not in cohort]})
    return out


def _mean(v: list[float]) -> float:
    return sum(v) / len(v)


def report_text(rows: list[dict[str, Any]], spec: StudySpec, expansion: Expansion, *,
                figures: Sequence[str] = ()) -> str:
    statuses = Counter(r.get("status") for r in rows)
    missing = len(expansion.jobs) - len(rows)
    lines = [
        f"# Study {spec.name}",
        "",
        f"Study hash `{expansion.study_hash}`: {len(expansion.jobs)} jobs over {len(spec.lesions)} lesions, "
        f"{len(spec.designs)} designs, {', '.join(spec.jobs)}. "
        f"{statuses.get('ok', 0)} ok, {statuses.get('failed', 0)} failed, {statuses.get('lost', 0)} lost"
        f"{f', {missing} not run' if missing else ''}; "
        f"{sum(float(r.get('wall_s') or 0) for r in rows):.1f} s of job time. "
        "Rows: `results.parquet` (and `results.csv`).",
        "",
        "## Best design per objective",
        "",
        "| objective | best | value | runner-up | designs left out | lesions left out |",
        "|---|---|---|---|---|---|",
    ]
    for b in best_designs(rows, spec):
        pct = b["metric"].endswith("fraction")
        fmt = (lambda v: f"{100 * v:.1f} %") if pct else (lambda v: f"{v:.4g} mL")
        best = _design_label(spec, b["best"], rows) if b["best"] is not None else "none complete"
        runner = (f"{_design_label(spec, b['runner_up'], rows)}: {fmt(b['runner_up_value'])}"
                  if b["runner_up"] is not None else "-")
        value = fmt(b["value"]) if b["best"] is not None else "-"
        lines.append(f"| {b['objective']} | {best} | {value} | {runner} | {len(b['incomplete'])} | "
                     f"{', '.join(b['lesions_left_out']) or '-'} |")
    reach = [r for r in rows
             if r.get("kind") == "reach" and r.get("status") == "ok" and "reach.best_hole" in r]
    if reach:
        lines += ["", "## Best hole per lesion (reach, over the designs)", "",
                  "| lesion | most often best | designs | SDM coverage (mean) | rigid tool (mean) |",
                  "|---|---|---|---|---|"]
        for src in spec.lesions:
            sel = [r for r in reach if r["lesion"] == src.name]
            if not sel:
                lines.append(f"| {src.name} | - | 0 | - | - |")
                continue
            hole, count = Counter(r["reach.best_hole"] for r in sel).most_common(1)[0]
            sdm = sum(r["reach.best_reachable_fraction"] for r in sel) / len(sel)
            rigid = sum(r["reach.best_rigid_reachable_fraction"] for r in sel) / len(sel)
            lines.append(f"| {src.name} | hole {hole} | {count} of {len(sel)} | {100 * sdm:.1f} % | "
                         f"{100 * rigid:.1f} % |")
    for kind in spec.jobs:
        ok = [r for r in rows if r.get("kind") == kind and r.get("status") == "ok" and COVERAGE[kind] in r]
        for param in spec.parameters if ok else ():
            groups: dict[Any, list[float]] = defaultdict(list)
            for r in ok:
                groups[r.get(f"param.{param}")].append(r[COVERAGE[kind]])
            if len(groups) > 8:
                continue  # a sampled parameter: see the figure
            lines += ["", f"## {kind}: coverage by `{param}`", "", "| value | jobs | mean | min |",
                      "|---|---|---|---|"]
            for value in sorted(groups, key=lambda v: (isinstance(v, str), v)):
                g = groups[value]
                lines.append(f"| {_cell(value)} | {len(g)} | {100 * sum(g) / len(g):.1f} % | "
                             f"{100 * min(g):.1f} % |")
    failures = [r for r in rows if r.get("status") != "ok"]
    if failures:
        lines += ["", "## Failed jobs", ""]
        for r in failures[:20]:
            lines.append(f"- `{r['job_id']}` {r['kind']} {r['lesion']} design {r['design']}: "
                         f"{r.get('status')}: {r.get('error')}")
        if len(failures) > 20:
            lines.append(f"- ... and {len(failures) - 20} more (the table's `error` column)")
    if figures:
        lines += ["", "## Figures", ""] + [f"- `{name}`" for name in figures]
    return "\n".join(lines) + "\n"


def write_report(rows: list[dict[str, Any]], spec: StudySpec, expansion: Expansion, folder: Path, *,
                 figures: Sequence[str] = ()) -> Path:
    path = Path(folder) / "report.md"
    with atomic_file(path, what="the study report") as fh:
        fh.write(report_text(rows, spec, expansion, figures=figures))
    return path
