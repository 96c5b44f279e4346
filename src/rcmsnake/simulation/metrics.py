"""Streaming run statistics, a run's ``metrics.json`` figures and the comparison with the
paper's figures.

Everything here keeps constant memory, so a run of any length can be summarised while
its log streams to disk.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover (the run's types; this module stays import-light)
    from ..scenario import Scenario
    from .recorders import RunStatistics
    from .run import Run

__all__ = ["PAPER", "RunningStats", "TimeHistogram", "comparison_table", "run_metrics"]

# The paper's reported tracking errors [mm] (section IV and V).
PAPER: dict[str, dict[str, float | None]] = {
    "lesion": {"mean": 4.2, "std": 2.1, "max": 10.0},
    "smooth": {"mean": 1.5, "std": 1.03, "max": None},
}


class RunningStats:
    """Mean, standard deviation, min and max of a stream (Welford), with the time of the max."""

    def __init__(self) -> None:
        self.n = 0
        self._mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf
        self.max_at = math.nan

    def add(self, x: float, at: float = math.nan) -> None:
        n = self.n = self.n + 1
        delta = x - self._mean
        mean = self._mean = self._mean + delta / n
        self._m2 += delta * (x - mean)
        if x < self.min:  # min(self.min, x)
            self.min = x
        if x > self.max:
            self.max = x
            self.max_at = at

    def add_many(self, xs: np.ndarray, at: np.ndarray | None = None) -> None:
        """Add a block of values (and their times), as many :meth:`add` calls would, to
        rounding (Chan et al.'s pairwise update of the mean and the squared deviations)."""
        xs = np.asarray(xs, dtype=float)
        m = xs.shape[0]
        if not m:
            return
        if not np.isfinite(xs).all():  # NaN or inf: the scalar path's exact semantics
            for k, x in enumerate(xs.tolist()):
                self.add(x, math.nan if at is None else float(at[k]))
            return
        mean_b = float(xs.mean())
        m2_b = float(np.square(xs - mean_b).sum())
        n = self.n + m
        delta = mean_b - self._mean
        self._m2 += m2_b + delta * delta * self.n * m / n
        self._mean += delta * m / n
        self.n = n
        lo, k = float(xs.min()), int(np.argmax(xs))
        if lo < self.min:
            self.min = lo
        if xs[k] > self.max:  # the first of equal maxima, as add keeps it
            self.max = float(xs[k])
            self.max_at = math.nan if at is None else float(at[k])

    @property
    def mean(self) -> float:
        return self._mean if self.n else math.nan

    @property
    def std(self) -> float:
        """Population standard deviation."""
        return math.sqrt(self._m2 / self.n) if self.n else math.nan


class TimeHistogram:
    """Quantiles of durations from a fixed log-spaced histogram (1 ns .. 10 s, 0.5 % bins)."""

    _LO, _HI, _RATIO = 1e-9, 10.0, 1.005
    _LOG_RATIO = math.log(_RATIO)

    def __init__(self) -> None:
        nbins = int(math.log(self._HI / self._LO) / self._LOG_RATIO) + 1
        self.counts = np.zeros(nbins, dtype=np.int64)
        self.n = 0

    def add(self, seconds: float) -> None:
        s = min(max(seconds, self._LO), self._HI)
        self.counts[int(math.log(s / self._LO) / self._LOG_RATIO)] += 1
        self.n += 1

    def add_many(self, seconds: np.ndarray) -> None:
        """Add a block of durations (as many :meth:`add` calls)."""
        s = np.clip(np.asarray(seconds, dtype=float), self._LO, self._HI)
        if s.shape[0]:
            np.add.at(self.counts, (np.log(s / self._LO) / self._LOG_RATIO).astype(np.int64), 1)
            self.n += int(s.shape[0])

    def quantile(self, q: float) -> float:
        """The q-quantile [s] (bin centre), NaN when empty."""
        if not self.n:
            return math.nan
        k = int(np.searchsorted(np.cumsum(self.counts), q * self.n, side="left"))
        return self._LO * self._RATIO ** (k + 0.5)


def comparison_table(metrics: dict, path_kind: str) -> str:
    """A text table of this run's figures beside the paper's."""
    paper = PAPER.get(path_kind)

    def fmt(x: float | None, nd: int = 3) -> str:
        if x is None or (isinstance(x, float) and math.isnan(x)):
            return "-"
        return f"{x:.{nd}g}" if 0 < abs(x) < 0.01 else f"{x:.{nd}f}"

    rows = [
        ("tip error mean [mm]", metrics["tip_error_mean_mm"], paper["mean"] if paper else None),
        ("tip error std [mm]", metrics["tip_error_std_mm"], paper["std"] if paper else None),
        ("tip error max [mm]", metrics["tip_error_max_mm"], paper["max"] if paper else None),
        ("RCM distance max [mm]", metrics["rcm_dist_max_mm"], None),
        ("RCM radius eps [mm]", metrics["rcm_radius_mm"], 5.0),
        ("cable range [mm]", None, None),
        ("infeasible ticks", float(metrics["infeasible_ticks"]), None),
        ("step time median [us]", metrics["step_time_median_us"], None),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [f"{'':<{width}}  {'rcmsnake':>12}  {'paper':>8}", "-" * (width + 24)]
    for name, ours, theirs in rows:
        if name.startswith("cable"):
            ours_s = f"{metrics['cable_min_mm']:.2f}-{metrics['cable_max_mm']:.2f}"
            lines.append(f"{name:<{width}}  {ours_s:>12}  {'0-9':>8}")
            continue
        nd = 0 if name.startswith("infeasible") else (1 if "us" in name else 4)
        lines.append(f"{name:<{width}}  {fmt(ours, nd):>12}  {fmt(theirs, 2):>8}")
    if paper is None:
        lines.append(f"(the paper reports no figures for a '{path_kind}' path)")
    return "\n".join(lines)


def run_metrics(scenario: Scenario, run: Run, stats: RunStatistics) -> dict[str, Any]:
    """``metrics.json``: the run's statistics and its set-up."""
    setup, st = run.setup, scenario.settings
    rcm = setup.hole.origin
    m = stats.metrics()
    m["rcm_radius_mm"] = setup.radius * 1e3
    m.update(
        ticks=run.ticks, settle_ticks=run.settle_ticks, control_rate_hz=1.0 / run.controller.dt,
        path_kind=st.path.kind, path_length_mm=run.reference.length * 1e3,
        duration_s=run.ticks * run.controller.dt, rcm_point_mm=(rcm * 1e3).tolist(),
        hole_axis=setup.hole.axis.tolist(), tool_length_mm=setup.robot.tool_length * 1e3,
        arm=setup.robot.arm.name, sdm_calibration=st.robot.sdm_calibration,
        plant=st.plant.model, solver=run.controller.solver_name, scenario=scenario.data,
    )
    plant_metrics = getattr(run.plant, "metrics", None)
    if callable(plant_metrics):  # a plant's own figures, e.g. the MuJoCo arm's physics time
        m["plant_arm"] = plant_metrics()
    return m
