"""The shipped examples run as documented and keep every hard guarantee."""

from pathlib import Path

from rcmsnake.outputs import simulate
from rcmsnake.scenario.schema import load_scenario

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_realistic_example_runs_and_keeps_the_guarantees():
    scenario = load_scenario(EXAMPLES / "realistic.toml")
    assert scenario.data["path"]["file"] == str(EXAMPLES / "figure_eight_hole_frame.csv")
    fast = scenario.with_overrides(path={"speed_mm_s": 40.0})
    m = simulate(fast, plots=False).metrics
    assert m["plant"] == "data" and m["scenario"]["sensing"]["tip_sensor"] is True
    assert m["rcm_dist_max_mm"] <= m["rcm_radius_mm"]
    assert 0.0 <= m["cable_min_mm"] and m["cable_max_mm"] <= 7.0
    assert m["infeasible_ticks"] == 0
    assert m["joint_speed_max_fraction"] <= 1.0 + 1e-9
    # the sensor closes the loop around the backlash; 2-3x the measured figures
    assert m["tip_error_mean_mm"] < 0.08  # measured 0.0308
    assert m["tip_error_max_mm"] < 0.6  # measured 0.259
    assert m["rcm_dist_max_mm"] < 0.05  # measured 0.0191
