"""The printed summary of a run: its set-up line, the comparison with the paper, warnings."""

from __future__ import annotations

from typing import Any

from .metrics import comparison_table
from .result import SimulationResult

__all__ = ["run_warnings", "summary"]


def summary(result: SimulationResult) -> str:
    """The printed summary: this run beside the paper."""
    m = result.metrics
    head = (f"{m['arm']} + SDM, path '{m['path_kind']}' ({m['path_length_mm']:.0f} mm, "
            f"{m['duration_s']:.1f} s at {m['control_rate_hz']:.0f} Hz, {m['ticks']} ticks), "
            f"plant: {m['plant']}")
    if "plant_arm" in m:
        arm = m["plant_arm"]
        head += f", arm: {arm['arm']} (physics {arm['physics_time_median_us']:.0f} us/tick)"
    return head + "\n" + comparison_table(m, m["path_kind"]) + run_warnings(m)


def run_warnings(m: dict[str, Any]) -> str:
    """Lines that flag a run whose plant left the RCM tolerance or needed recovery steps
    (empty when neither happened)."""
    lines = []
    if m.get("rcm_exceeded_ticks"):
        lines.append(f"WARNING: the plant's shaft left the RCM tolerance (epsilon {m['rcm_radius_mm']:g} mm) "
                     f"on {m['rcm_exceeded_ticks']} ticks, up to {m['rcm_dist_max_mm']:.3f} mm")
    recovery = m.get("status_counts", {}).get("recovery", 0)
    if recovery:
        lines.append(f"WARNING: {recovery} ticks were recovery steps (the state was outside a fixture)")
    return "".join("\n" + line for line in lines)
