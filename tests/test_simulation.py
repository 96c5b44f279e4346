"""Closed-loop runs: accuracy on the paper's paths, hard guarantees, log self-consistency."""

from __future__ import annotations

import csv
import json
import shutil
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rcmsnake.calibration.fit import read_calibration_csv
from rcmsnake.control.fixtures import insertion_depth, rcm_distance
from rcmsnake.errors import ScenarioError, UnreachableError
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.kinematics.sdm import SDMModel
from rcmsnake.outputs import simulate
from rcmsnake.planning.paths import lesion_boundary, write_path_csv
from rcmsnake.scenario.schema import Scenario, load_scenario
from rcmsnake.simulation.loop import COLUMNS, SimulationResult
from rcmsnake.simulation.plants import DataSDM

FAST = 20.0  # [mm/s] reference speed of the short runs
# The CSV keeps 9 significant digits: joints ~2 rad are rounded by <= 5e-9 rad, which moves
# a tip ~0.8 m from the base by up to ~4e-6 mm per joint.
CSV_TIP_TOL_MM = 2e-5


# ----------------------------------------------------------------------------- shared runs
@pytest.fixture(scope="session")
def default_run(default_cli_run: Path) -> Path:
    return default_cli_run / "results"


@pytest.fixture(scope="module")
def log(default_run: Path) -> dict[str, Any]:
    return read_log(default_run / "trajectory.csv")


@pytest.fixture(scope="module")
def metrics(default_run: Path) -> dict[str, Any]:
    return json.loads((default_run / "metrics.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def default() -> Scenario:
    return load_scenario()


@pytest.fixture(scope="module")
def smooth_run(row_run) -> SimulationResult:
    """The README's "smooth loop" row (shared with tests/test_readme_tables.py)."""
    return row_run("smooth")


@pytest.fixture(scope="module")
def data_plant_run(row_run) -> SimulationResult:
    """The README's "lesion, data plant" row, at 5 mm/s."""
    return row_run("data")


@pytest.fixture(scope="module")
def short_path(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 40 mm stretch of the lesion (through its first corner) as hole- and world-frame CSVs."""
    d = tmp_path_factory.mktemp("short")
    pts = lesion_boundary()[:81]
    hole = load_scenario().hole()
    return write_path_csv(d / "hole.csv", pts), write_path_csv(d / "world.csv", hole.to_world(pts))


def short(scenario: Scenario, csv_file: Path, frame: str = "hole", **sections: dict) -> Scenario:
    path = {"kind": "csv", "file": str(csv_file), "frame": frame, "speed_mm_s": FAST}
    path.update(sections.pop("path", {}))
    return scenario.with_overrides(path=path, **sections)


def read_log(path: Path) -> dict[str, Any]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out: dict[str, Any] = {"header": header}
    for j, name in enumerate(header):
        col = [r[j] for r in body]
        out[name] = col if name == "status" else np.array([float(v) for v in col])
    out["q"] = np.column_stack([out[f"q{i}_rad"] for i in range(1, 7)] + [out["cable_mm"] * 1e-3])
    for key in ("tip", "target"):
        out[key] = np.column_stack([out[f"{key}_{a}_mm"] for a in "xyz"])
    return out


def samples_log(result: SimulationResult) -> dict[str, Any]:
    s = dict(result.samples)
    s["tip"] = np.column_stack([s[f"tip_{a}_mm"] for a in "xyz"])
    s["target"] = np.column_stack([s[f"target_{a}_mm"] for a in "xyz"])
    return s


def assert_hard_guarantees(m: dict[str, Any], s: dict[str, Any], scenario: Scenario) -> None:
    """The fixtures' guarantees, from the metrics and from every logged row."""
    d = scenario.data
    cable_lo, cable_hi = d["fixtures"]["cable_min_mm"], d["fixtures"]["cable_max_mm"]
    assert m["infeasible_ticks"] == 0
    assert m["rcm_dist_max_mm"] <= m["rcm_radius_mm"] == d["hole"]["radius_mm"]
    assert np.all(s["rcm_dist_mm"] <= d["hole"]["radius_mm"])
    assert cable_lo <= m["cable_min_mm"] <= m["cable_max_mm"] <= cable_hi
    assert np.all((s["cable_mm"] >= cable_lo) & (s["cable_mm"] <= cable_hi))
    eps = 1e-9
    assert d["insertion"]["min_depth_mm"] - eps <= m["insertion_min_mm"]
    assert m["insertion_max_mm"] <= d["insertion"]["max_depth_mm"] + eps
    assert m["shaft_angle_max_deg"] <= d["fixtures"]["cone_max_deg"] + 1e-9
    assert m["joint_speed_max_fraction"] <= 1.0 + 1e-9
    assert all(st.split("+")[0] in ("ok", "scaled") for st in s["status"])


def print_numbers(name: str, m: dict[str, Any]) -> None:
    print(f"\n{name}: tip error mean {m['tip_error_mean_mm']:.5f} +- {m['tip_error_std_mm']:.5f} mm, "
          f"max {m['tip_error_max_mm']:.5f} mm at {m['tip_error_max_at_s']:.3f} s; "
          f"rcm max {m['rcm_dist_max_mm']:.5f} mm; cable {m['cable_min_mm']:.3f}-"
          f"{m['cable_max_mm']:.3f} mm; {m['ticks']} ticks, {m['infeasible_ticks']} infeasible")


# ----------------------------------------------------------------------------- accuracy
# Bounds are 2-3x the figures these seeded runs measure (the README's results table, which
# tests/test_readme_tables.py pins digit for digit): a controller that tracks markedly worse
# fails here with a readable message even after the README has been regenerated.
def test_default_lesion_run_tracks_within_the_targets(metrics: dict, log: dict,
                                                      default: Scenario) -> None:
    print_numbers("lesion (model plant)", metrics)
    assert metrics["path_kind"] == "lesion" and metrics["plant"] == "controller"
    assert metrics["tip_error_mean_mm"] <= 0.00025  # measured 0.000103
    assert metrics["tip_error_max_mm"] <= 0.008  # measured 0.00375, at the sharp corner
    assert metrics["rcm_dist_max_mm"] <= 0.003  # measured 0.00135
    assert_hard_guarantees(metrics, log, default)
    lo, hi = SDMModel.default().cable_range  # the shipped calibration's range
    assert lo * 1e3 <= metrics["cable_min_mm"] <= metrics["cable_max_mm"] <= hi * 1e3


def test_smooth_path_tracks_at_least_as_well(smooth_run: SimulationResult, metrics: dict,
                                             default: Scenario) -> None:
    m = smooth_run.metrics
    print_numbers("smooth (model plant)", m)
    assert m["path_kind"] == "smooth"
    assert m["tip_error_mean_mm"] <= 0.0002  # measured 0.0000847
    assert m["tip_error_max_mm"] <= 0.002  # measured 0.000804
    assert m["rcm_dist_max_mm"] <= 0.003  # measured 0.00149
    # no sharp corner: a lower mean and a lower worst case than the lesion's
    assert m["tip_error_mean_mm"] < metrics["tip_error_mean_mm"]
    assert m["tip_error_max_mm"] < 0.5 * metrics["tip_error_max_mm"]
    assert_hard_guarantees(m, smooth_run.samples, default)


def test_raster_sweep_tracks_within_the_targets(row_run, default: Scenario) -> None:
    run = row_run("raster")
    m = run.metrics
    print_numbers("raster (model plant)", m)
    assert m["path_kind"] == "raster" and m["ticks"] == 5001
    assert m["tip_error_mean_mm"] <= 0.0003  # measured 0.000115
    assert m["tip_error_max_mm"] <= 0.0005  # measured 0.000193
    assert m["rcm_dist_max_mm"] <= 0.004  # measured 0.00168
    assert_hard_guarantees(m, run.samples, default)


def test_data_plant_run_keeps_every_hard_guarantee(data_plant_run: SimulationResult,
                                                   default: Scenario) -> None:
    m = data_plant_run.metrics
    print_numbers("lesion (data plant)", m)
    assert m["plant"] == "data"
    # the fitted model's own error against the data (fit residual 0.05 mm RMS)
    assert 0.005 <= m["tip_error_mean_mm"] <= 0.035  # measured 0.0147
    assert m["tip_error_max_mm"] <= 0.09  # measured 0.0383
    assert m["rcm_dist_max_mm"] <= 0.003  # measured 0.00135
    assert_hard_guarantees(m, data_plant_run.samples, default)


def test_a_noisy_tip_sensor_leaves_its_noise_in_the_error(row_run, data_plant_run,
                                                          default: Scenario) -> None:
    """``sensing.tip_noise_mm = 0.01`` per axis: the loop closes around the model's error,
    and what remains is the sensor's noise (|noise| ~ 0.016 mm), not less and not more."""
    run = row_run("data_sensor")
    m = run.metrics
    print_numbers("lesion (data plant + tip sensor 0.01 mm)", m)
    assert m["scenario"]["sensing"] == {**default.data["sensing"], "tip_sensor": True,
                                        "tip_noise_mm": 0.01}
    assert 0.008 <= m["tip_error_mean_mm"] <= 0.04  # measured 0.0159; noise-free: 0.0003
    assert m["tip_error_max_mm"] <= 0.1  # measured 0.0418
    assert m["rcm_dist_max_mm"] <= 0.007  # measured 0.00269
    assert_hard_guarantees(m, run.samples, default)
    # the sensor's noise really acts: the same run without it tracks far better
    quiet = simulate(default.with_overrides(plant={"model": "data"},
                                            sensing={"tip_sensor": True}), plots=False)
    assert quiet.metrics["tip_error_mean_mm"] <= 0.1 * m["tip_error_mean_mm"]
    assert quiet.metrics["tip_error_mean_mm"] < data_plant_run.metrics["tip_error_mean_mm"]


def test_cable_backlash_error_and_the_tip_sensor_that_removes_it(row_run,
                                                                 default: Scenario) -> None:
    """0.2 mm of dead band: the SDM lags the motor by up to 0.1 mm of cable (~0.4 mm of tip);
    a tip sensor closes the loop around it."""
    open_loop, closed = row_run("data_backlash"), row_run("data_backlash_sensor")
    m, c = open_loop.metrics, closed.metrics
    print_numbers("lesion (data plant, backlash 0.2 mm)", m)
    print_numbers("lesion (data plant, backlash 0.2 mm + tip sensor)", c)
    assert 0.2 <= m["tip_error_mean_mm"] <= 1.0  # measured 0.425
    assert m["tip_error_max_mm"] <= 1.5  # measured 0.683
    assert c["tip_error_mean_mm"] <= 0.04  # measured 0.0168
    assert c["tip_error_max_mm"] <= 0.35  # measured 0.146
    for run in (open_loop, closed):
        assert run.metrics["rcm_dist_max_mm"] <= 0.007  # measured 0.00135, 0.00269
        assert_hard_guarantees(run.metrics, run.samples, default)


def test_drive_noise_and_lag_stay_far_inside_the_rcm(row_run, default: Scenario) -> None:
    """Joint noise 1e-5 rad and 2 ticks of command lag (the Smith predictor plans from the
    commands in flight): the tip trails the reference by ~2 ticks of motion."""
    run = row_run("noise_lag")
    m = run.metrics
    print_numbers("lesion (joint noise 1e-5 rad + 2 ticks lag)", m)
    trail = 2 * default.data["path"]["speed_mm_s"] / default.data["control"]["rate_hz"]  # 0.08 mm
    assert 0.8 * trail <= m["tip_error_mean_mm"] <= 2.5 * trail  # measured 0.0817
    assert m["tip_error_max_mm"] <= 0.3  # measured 0.127
    assert m["rcm_dist_max_mm"] <= 0.1  # measured 0.0411
    d = default.data
    assert m["infeasible_ticks"] == 0
    assert np.all(run.samples["rcm_dist_mm"] <= d["hole"]["radius_mm"])
    assert d["fixtures"]["cable_min_mm"] <= m["cable_min_mm"] <= m["cable_max_mm"] <= 7.0


def test_data_plant_log_is_the_data_sdm(data_plant_run: SimulationResult) -> None:
    """The logged tip is the truth plant's (DataSDM), not the controller's model."""
    setup = data_plant_run.setup
    with resources.as_file(resources.files("rcmsnake") / "data" / "sdm_calibration.csv") as p:
        truth = CoupledRobot(setup.robot.arm, DataSDM(read_calibration_csv(p)),
                             setup.robot.tool_length, setup.robot.roll)
    s = samples_log(data_plant_run)
    qs = s["q"]
    tips = np.array([truth.tip_position(q) for q in qs]) * 1e3
    np.testing.assert_allclose(tips, s["tip"], rtol=0, atol=1e-9)
    model_tips = np.array([setup.robot.tip_position(q) for q in qs]) * 1e3
    gap = np.linalg.norm(model_tips - tips, axis=1)
    assert gap.max() > 1e-3  # the plant differs from the model ...
    assert gap.max() < 0.1  # ... by the model's fitting error


# ----------------------------------------------------------------------------- the log
def test_trajectory_columns_and_rows(log: dict, metrics: dict, default: Scenario) -> None:
    assert tuple(log["header"]) == COLUMNS
    assert ",".join(log["header"]) == (
        "t_s,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,cable_mm,tip_x_mm,tip_y_mm,tip_z_mm,"
        "target_x_mm,target_y_mm,target_z_mm,tip_error_mm,rcm_dist_mm,status"
    )
    n = len(log["t_s"])
    assert n == metrics["ticks"]
    dt = 1.0 / default.data["control"]["rate_hz"]
    np.testing.assert_allclose(log["t_s"], dt * np.arange(1, n + 1), rtol=0, atol=1e-9)
    assert metrics["duration_s"] == pytest.approx(n * dt)
    # The reference ends at the path's end.
    setup = default.build()
    np.testing.assert_allclose(log["target"][-1], setup.path_world[-1] * 1e3, atol=1e-5)


def test_logged_tip_is_the_kinematics_of_the_logged_q(log: dict, default: Scenario) -> None:
    robot = default.build().robot
    tips = np.array([robot.tip_position(q) for q in log["q"]]) * 1e3
    worst = float(np.abs(tips - log["tip"]).max())
    print(f"\nlogged vs recomputed tip: max {worst:.2e} mm")
    assert worst < CSV_TIP_TOL_MM


def test_logged_error_is_the_tip_target_distance(log: dict) -> None:
    err = np.linalg.norm(log["tip"] - log["target"], axis=1)
    np.testing.assert_allclose(log["tip_error_mm"], err, rtol=0, atol=5e-6)


def test_logged_rcm_distance_is_exact_from_q(log: dict, default: Scenario) -> None:
    setup = default.build()
    dist = np.array([rcm_distance(setup.robot.state(q), setup.hole.origin) for q in log["q"]]) * 1e3
    np.testing.assert_allclose(log["rcm_dist_mm"], dist, rtol=0, atol=CSV_TIP_TOL_MM)


def test_metrics_match_the_log(metrics: dict, log: dict, default: Scenario) -> None:
    err = log["tip_error_mm"]
    assert metrics["ticks"] == len(err)
    assert metrics["tip_error_mean_mm"] == pytest.approx(err.mean(), rel=1e-6, abs=1e-9)
    assert metrics["tip_error_std_mm"] == pytest.approx(err.std(), rel=1e-5, abs=1e-9)
    assert metrics["tip_error_max_mm"] == pytest.approx(err.max(), rel=1e-8)
    assert metrics["tip_error_max_at_s"] == pytest.approx(log["t_s"][int(np.argmax(err))], abs=1e-9)
    assert metrics["rcm_dist_max_mm"] == pytest.approx(log["rcm_dist_mm"].max(), rel=1e-8)
    assert metrics["rcm_dist_mean_mm"] == pytest.approx(log["rcm_dist_mm"].mean(), rel=1e-6)
    assert metrics["cable_min_mm"] == pytest.approx(log["cable_mm"].min(), abs=1e-8)
    assert metrics["cable_max_mm"] == pytest.approx(log["cable_mm"].max(), abs=1e-8)
    held = sum(st.split("+")[0] in ("infeasible", "solver_failed") for st in log["status"])
    assert metrics["infeasible_ticks"] == held
    counts: dict[str, int] = {}
    for st in log["status"]:
        counts[st.split("+")[0]] = counts.get(st.split("+")[0], 0) + 1
    assert metrics["status_counts"] == counts
    setup = default.build()
    depth = np.array([insertion_depth(setup.robot.state(q), setup.hole.origin) for q in log["q"]])
    assert metrics["insertion_min_mm"] == pytest.approx(depth.min() * 1e3, abs=1e-5)
    assert metrics["insertion_max_mm"] == pytest.approx(depth.max() * 1e3, abs=1e-5)


def test_metrics_describe_the_setup(metrics: dict, default: Scenario) -> None:
    setup = default.build()
    np.testing.assert_allclose(metrics["rcm_point_mm"], default.data["hole"]["rcm_mm"])
    np.testing.assert_allclose(metrics["hole_axis"], setup.hole.axis)
    assert metrics["tool_length_mm"] == pytest.approx(300.0)
    assert metrics["arm"] == "UR5" and metrics["sdm_calibration"] == "default"
    assert metrics["scenario"] == default.data
    assert metrics["step_time_median_us"] > 0


def test_in_memory_samples_equal_the_written_log(smooth_run: SimulationResult) -> None:
    s = smooth_run.samples
    m = smooth_run.metrics
    assert smooth_run.out_dir is None
    assert len(s["t_s"]) == m["ticks"] and s["q"].shape == (m["ticks"], 7)
    np.testing.assert_allclose(s["cable_mm"], s["q"][:, 6] * 1e3, rtol=0, atol=1e-12)
    assert m["tip_error_mean_mm"] == pytest.approx(s["tip_error_mm"].mean(), rel=1e-9)
    assert m["tip_error_max_mm"] == s["tip_error_mm"].max()


# ----------------------------------------------------------------------------- short runs
def test_world_and_hole_frame_csv_give_the_same_run(default: Scenario,
                                                    short_path: tuple[Path, Path]) -> None:
    hole_csv, world_csv = short_path
    a = simulate(short(default, hole_csv, "hole"), plots=False)
    b = simulate(short(default, world_csv, "world"), plots=False)
    assert a.metrics["ticks"] == b.metrics["ticks"]
    assert a.metrics["settle_ticks"] == b.metrics["settle_ticks"]
    for key in ("tip_error_mean_mm", "tip_error_max_mm", "rcm_dist_max_mm"):
        assert a.metrics[key] == pytest.approx(b.metrics[key], abs=1e-5), key
    for key in ("tip_x_mm", "tip_y_mm", "tip_z_mm", "target_x_mm", "target_y_mm", "target_z_mm"):
        np.testing.assert_allclose(a.samples[key], b.samples[key], rtol=0, atol=1e-5, err_msg=key)
    np.testing.assert_allclose(a.samples["q"], b.samples["q"], rtol=0, atol=1e-7)


def test_runs_are_deterministic_with_seeded_noise(default: Scenario,
                                                  short_path: tuple[Path, Path]) -> None:
    noisy = short(default, short_path[0], plant={"joint_noise_rad": 1e-5, "cable_noise_mm": 1e-4,
                                                 "seed": 5})
    a = simulate(noisy, plots=False)
    b = simulate(noisy, plots=False)
    for key in ("q", "tip_error_mm", "rcm_dist_mm"):
        np.testing.assert_array_equal(a.samples[key], b.samples[key])
    assert a.samples["status"] == b.samples["status"]
    clean = simulate(short(default, short_path[0]), plots=False)
    assert np.abs(clean.samples["q"] - a.samples["q"]).max() > 1e-7  # the noise did act


def test_stuck_cable_holds_the_cable_and_is_logged(default: Scenario,
                                                   short_path: tuple[Path, Path]) -> None:
    r = simulate(short(default, short_path[0], faults={"cable_stick_ticks": [[40, 60]]}),
                 plots=False)
    s = r.samples
    stuck = np.array(["cable_stuck" in st for st in s["status"]])
    np.testing.assert_array_equal(np.nonzero(stuck)[0], np.arange(40, 60))
    cable = s["cable_mm"]
    assert np.all(cable[40:60] == cable[39])
    assert r.metrics["fault_events"]["cable_stuck"] == 20
    assert r.metrics["rcm_dist_max_mm"] <= r.metrics["rcm_radius_mm"]


def test_injected_solver_failures_hold_the_robot(default: Scenario,
                                                 short_path: tuple[Path, Path]) -> None:
    r = simulate(short(default, short_path[0], faults={"solver_fail_ticks": [10, 11, 50]}),
                 plots=False)
    s = r.samples
    assert [s["status"][k] for k in (10, 11, 50)] == ["solver_failed+solver_fault"] * 3
    assert r.metrics["infeasible_ticks"] == 3
    np.testing.assert_array_equal(s["q"][10], s["q"][9])  # held
    np.testing.assert_array_equal(s["q"][11], s["q"][9])
    assert r.metrics["rcm_dist_max_mm"] <= r.metrics["rcm_radius_mm"]


@pytest.mark.parametrize(
    "faults, key",
    [
        ({"solver_fail_ticks": [1.5]}, "solver_fail_ticks"),
        ({"solver_fail_ticks": [-1]}, "solver_fail_ticks"),
        ({"solver_fail_ticks": [True]}, "solver_fail_ticks"),  # a bool is not a tick number
        ({"cable_stick_ticks": [[5]]}, "cable_stick_ticks"),
        ({"cable_stick_ticks": [[9, 3]]}, "cable_stick_ticks"),
    ],
    ids=["float", "negative", "bool", "pair-length", "reversed"],
)
def test_bad_fault_ticks_are_scenario_errors(default: Scenario, short_path: tuple[Path, Path],
                                             faults: dict, key: str, tmp_path: Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(ScenarioError, match=key):
        simulate(short(default, short_path[0], faults=faults), out_dir=out, plots=False)
    assert not out.exists()


@pytest.mark.parametrize(
    "points_mm",
    [[[0, 0, 60], [0, 0, 200]], [[0, 0, 60], [100, 0, 60]], [[0, 0, 60], [0, 0, -20]]],
    ids=["200mm-deep", "far-lateral", "behind-the-hole"],
)
def test_unreachable_path_raises_before_writing(default: Scenario, tmp_path: Path,
                                                points_mm: list) -> None:
    f = write_path_csv(tmp_path / "p.csv", np.array(points_mm, dtype=float) * 1e-3)
    out = tmp_path / "out" / "res"
    with pytest.raises(UnreachableError, match="cannot be reached"):
        simulate(short(default, f), out_dir=out, plots=False)
    assert not (tmp_path / "out").exists()


def test_outputs_without_plots(default: Scenario, short_path: tuple[Path, Path],
                               tmp_path: Path) -> None:
    out = tmp_path / "res"
    r = simulate(short(default, short_path[0]), out_dir=out, plots=False, viewer=False)
    assert r.out_dir == out
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]  # no temporary left
    log = read_log(out / "trajectory.csv")
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert len(log["t_s"]) == m["ticks"] == r.metrics["ticks"]
    np.testing.assert_allclose(log["tip_error_mm"], r.samples["tip_error_mm"], rtol=1e-8, atol=0)


def test_data_plant_calibration_csv_resolves_against_the_scenario_file(
        tmp_path: Path, short_path: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    case = tmp_path / "case"
    case.mkdir()
    with resources.as_file(resources.files("rcmsnake") / "data" / "sdm_calibration.csv") as p:
        shutil.copy(p, case / "raw.csv")
    shutil.copy(short_path[0], case / "path.csv")
    toml = case / "s.toml"
    toml.write_text('[path]\nkind = "csv"\nfile = "path.csv"\nspeed_mm_s = 20.0\n'
                    '[plant]\nmodel = "data"\ncalibration_csv = "raw.csv"\n', encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    r = simulate(load_scenario(toml), plots=False)
    assert r.metrics["plant"] == "data" and r.metrics["infeasible_ticks"] == 0
    same = simulate(short(load_scenario(), short_path[0], plant={"model": "data"}), plots=False)
    np.testing.assert_array_equal(r.samples["tip_error_mm"], same.samples["tip_error_mm"])
