"""The jobs layer (issue 21, item 1): jobs compute, the face draws.

- ``run_simulation``, ``reach`` and ``run_sweep`` return results that pickle, of bounded
  size, and write nothing;
- they run in a worker without matplotlib, and ``planning``/``simulation`` import neither
  ``viz`` nor the writers (``rcmsnake.outputs``);
- the CLI writes the same files with the same keys as before the split (pinned below);
- a result written by the face later (``write_simulation``) is the streamed run's files.
"""

from __future__ import annotations

import ast
import json
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import ellipsoid_npz

from rcmsnake import load_scenario, reach, run_simulation, run_sweep, simulate, write_simulation
from rcmsnake.planning.lesion import load_lesion

SRC = Path(__file__).resolve().parent.parent / "src" / "rcmsnake"
FAST = {"path": {"speed_mm_s": 40.0}}  # the default path at 40 mm/s: ~400 ticks

# ---------------------------------------------------------------------------- the pin
# What the commands wrote before the jobs layer (measured on a01e300 with
# `rcmsnake simulate`, `rcmsnake reach LESION`, `rcmsnake sweep LESION --speed 40`), with
# the later intended changes noted. A change that adds a file or a key on purpose updates it.
RUN_METRIC_KEYS = [
    "tip_error_mean_mm", "tip_error_std_mm", "tip_error_max_mm", "tip_error_max_at_s", "rcm_dist_max_mm",
    "rcm_dist_mean_mm", "rcm_exceeded_ticks", "cable_min_mm", "cable_max_mm", "insertion_min_mm",
    "insertion_max_mm", "shaft_angle_max_deg", "joint_speed_max_fraction", "infeasible_ticks",
    "status_counts", "fault_events", "step_time_median_us", "step_time_p95_us", "rcm_radius_mm", "ticks",
    "settle_ticks", "control_rate_hz", "path_kind", "path_length_mm", "duration_s", "rcm_point_mm",
    "hole_axis", "tool_length_mm", "arm", "sdm_calibration", "plant", "solver", "scenario",
]
PROVENANCE = "provenance"  # every output JSON's last key (issue 18 item 5)
TRAJECTORY_HEADER = ("t_s,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,cable_mm,tip_x_mm,tip_y_mm,tip_z_mm,"
                     "target_x_mm,target_y_mm,target_z_mm,tip_error_mm,rcm_dist_mm,status")
PIN = {
    "simulate": {
        "files": ["fig7_tracking.png", "fig8_configurations.png", "metrics.json", "tip_error.png",
                  "trajectory.csv", "viewer.html"],
        "metrics.json": [*RUN_METRIC_KEYS, PROVENANCE],
        "fault_events": ["solver_fault", "sensor_jump", "sensor_rejected", "cable_stuck"],
        "trajectory.csv": TRAJECTORY_HEADER,
    },
    "reach": {
        "files": ["reach.json", "reach_holes.png", "reach_slices.png"],
        "reach.json": ["lesion_volume_ml", "voxel_mm", "cutter_radius_mm", "holes", "ranking",
                       "overcut_tolerance_mm", "union", PROVENANCE],
        "holes[]": ["index", "rcm_mm", "axis", "workspace_volume_ml", "tip_reachable_fraction",
                    "reachable_fraction", "rigid_reachable_fraction", "cuttable_fraction", "arm_reachable",
                    "arm_message"],
    },
    "sweep": {
        "files": ["coverage.json", "lesion.npz", "metrics.json", "path.csv", "sweep_coverage.png",
                  "sweep_tip_error.png", "trajectory.csv", "viewer.html"],
        "metrics.json": [*RUN_METRIC_KEYS, "segments", "sweep", PROVENANCE],
        "sweep": ["holes", "reach", "skipped_lanes"],  # issue 16: per hole of the sequence
        "coverage.json": [
            "hole_index", "cutter_radius_mm", "spacing_mm", "overcut_tolerance_mm", "min_hole_gain",
            "lesion_volume_ml", "reachable_fraction", "cuttable_fraction", "planned_fraction",
            "achieved_fraction", "achieved_over_reachable", "achieved_over_cuttable", "overcut_ml",
            "missed_reachable_ml", "missed_cuttable_ml", "margin_band_ml", "path_length_mm",
            "transit_length_mm", "duration_s", "ticks", "transit_ticks", "tip_error_p50_mm",
            "tip_error_p95_mm", "tip_error_max_mm",
            "infeasible_ticks", "rcm_dist_max_mm", "holes_used", "components", "transits", "skipped_lanes",
            "warnings", PROVENANCE],
        "lesion.npz": ["affine", "component", "cuttable", "frame", "mask", "reachable", "removed_at_s",
                       "segment"],
        "path.csv": ["# frame = world", "x_mm,y_mm,z_mm,hole"],  # frame record: issue 18 item 4
        "trajectory.csv": TRAJECTORY_HEADER + ",phase,hole",  # issue 16: cutter on or off, the segment
    },
}


def _header(path: Path) -> str:
    return path.read_text(encoding="utf-8").splitlines()[0]


def test_simulate_writes_the_pinned_files_and_keys(default_cli_run):
    out, pin = default_cli_run / "results", PIN["simulate"]
    assert sorted(p.name for p in out.iterdir()) == pin["files"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == pin["metrics.json"]
    assert list(metrics["fault_events"]) == pin["fault_events"]
    assert _header(out / "trajectory.csv") == pin["trajectory.csv"]


def test_reach_writes_the_pinned_files_and_keys(reach_cli_run):
    out, pin = reach_cli_run[0] / "out", PIN["reach"]
    assert sorted(p.name for p in out.iterdir()) == pin["files"]
    doc = json.loads((out / "reach.json").read_text())
    assert list(doc) == pin["reach.json"] and list(doc["holes"][0]) == pin["holes[]"]


def test_sweep_writes_the_pinned_files_and_keys(sweep_cli_run):
    out, pin = sweep_cli_run[0] / "out", PIN["sweep"]
    assert sorted(p.name for p in out.iterdir()) == pin["files"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == pin["metrics.json"] and list(metrics["sweep"]) == pin["sweep"]
    assert list(json.loads((out / "coverage.json").read_text())) == pin["coverage.json"]
    with np.load(out / "lesion.npz") as npz:
        assert sorted(npz.files) == pin["lesion.npz"]
    assert (out / "path.csv").read_text(encoding="utf-8").splitlines()[:2] == pin["path.csv"]
    assert _header(out / "trajectory.csv") == pin["trajectory.csv"]


# ------------------------------------------------------------------- results pickle
@pytest.fixture(scope="module")
def small_lesion(tmp_path_factory):
    """The lesion of ``sweep_cli_run``, read as ``rcmsnake sweep`` reads it (with its margin
    of cutter radius, over-cut tolerance and two voxels)."""
    path = ellipsoid_npz(tmp_path_factory.mktemp("jobs") / "ellipsoid.npz")
    scenario = load_scenario()
    opts = scenario.data["lesion"]
    margin = (opts["cutter_radius_mm"] + opts["overcut_tolerance_mm"] + 2 * opts["voxel_mm"]) * 1e-3
    return load_lesion(path, hole=scenario.hole(), margin=margin)


def _round_trip(result):
    blob = pickle.dumps(result)
    return blob, pickle.loads(blob)


def test_a_simulation_result_pickles_small_and_whole(tmp_path):
    result = run_simulation(load_scenario())
    assert result.out_dir is None and not list(tmp_path.iterdir())
    blob, back = _round_trip(result)
    ticks = result.metrics["ticks"]
    assert result.complete_log and ticks > 2000
    # 24 float64 columns a tick (17 logged + q) plus the set-up: about 200 bytes a tick
    assert len(blob) < 250 * ticks + 100_000, len(blob)
    assert back.metrics == result.metrics
    for key, value in result.samples.items():
        np.testing.assert_array_equal(np.asarray(back.samples[key]), np.asarray(value), err_msg=key)
    np.testing.assert_array_equal(back.setup.path_world, result.setup.path_world)
    assert back.setup.dt == result.setup.dt == pytest.approx(1 / 125)


def test_the_log_of_a_long_run_is_bounded(monkeypatch):
    """The in-memory log is thinned beyond its limit: a result stays small however long the
    run (its every-tick trajectory.csv is streamed by the face, see below)."""
    from rcmsnake.simulation import loop

    monkeypatch.setattr(loop, "_SAMPLE_LIMIT", 64)
    result = run_simulation(load_scenario().with_overrides(**FAST))
    assert not result.complete_log and len(result.samples["t_s"]) < 64
    blob, _ = _round_trip(result)
    assert len(blob) < 64 * 250 + 100_000


@pytest.fixture(scope="module")
def swept(small_lesion):
    """The sweep job on the lesion of ``sweep_cli_run``, as that command runs it."""
    return run_sweep(load_scenario(), small_lesion, hole="auto", speed=0.04)


def test_reach_and_sweep_results_pickle(small_lesion, swept):
    scenario = load_scenario()
    report = reach(scenario, small_lesion)
    blob, back = _round_trip(report)
    assert back.to_json() == report.to_json()
    assert len(blob) < 2_000_000, len(blob)  # the lesion's mask and two tip sets of a few thousand rows
    result = swept
    blob, back = _round_trip(result)
    assert back.coverage == result.coverage and back.metrics == result.metrics
    np.testing.assert_array_equal(back.removed_at, result.removed_at)
    # per voxel of the grid: removed_at (8 bytes), planned_removed_at (8), the mask, reachable
    # and cuttable (1 each), the part (component, 2) and the segment that cut it (1): 22
    voxels = small_lesion.mask.size
    assert len(blob) < 23 * voxels + 250 * result.coverage["ticks"] + 200_000, len(blob)


# --------------------------------------------------------------- no matplotlib needed
JOBS = {
    "simulate": """
        from rcmsnake import load_scenario, run_simulation
        r = run_simulation(load_scenario().with_overrides(path={"speed_mm_s": 40.0}))
        assert r.metrics["infeasible_ticks"] == 0
    """,
    "reach": """
        from rcmsnake import load_scenario, load_lesion, reach
        sc = load_scenario()
        r = reach(sc, load_lesion(LESION, hole=sc.hole()))
        assert r.best.reachable_fraction > 0.9
    """,
    "sweep": """
        from rcmsnake import load_scenario, load_lesion, run_sweep
        sc = load_scenario()
        r = run_sweep(sc, load_lesion(LESION, hole=sc.hole()), hole=0, speed=0.04)
        assert r.coverage["achieved_fraction"] > 0.9
    """,
}


@pytest.mark.parametrize("job", list(JOBS))
def test_a_job_runs_in_a_worker_without_matplotlib(job, tmp_path):
    lesion = ellipsoid_npz(tmp_path / "ellipsoid.npz")
    code = "\n".join([
        "import sys",
        "sys.modules['matplotlib'] = None  # `import matplotlib` raises ImportError",
        f"LESION = {str(lesion)!r}",
        textwrap.dedent(JOBS[job]),
        "bad = sorted(m for m, mod in sys.modules.items() if mod is not None\n"
        "             and m.startswith(('rcmsnake.viz', 'matplotlib')))",
        "assert not bad, bad",
        "print('done')",
    ])
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "done", proc.stderr
    assert list(tmp_path.iterdir()) == [lesion]  # the job wrote nothing


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (also inside functions), relative ones resolved."""
    package = ".".join(("rcmsnake", *path.relative_to(SRC).with_suffix("").parts[:-1]))
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
    return found


@pytest.mark.parametrize("package", ["planning", "simulation"])
def test_jobs_import_neither_the_figures_nor_the_writers(package):
    files = sorted((SRC / package).rglob("*.py"))
    assert len(files) >= 5
    face = ("rcmsnake.viz", "rcmsnake.outputs", "rcmsnake.cli", "matplotlib")
    bad = {f.name: sorted(m for m in _imports(f) if m.startswith(face)) for f in files}
    assert not {k: v for k, v in bad.items() if v}, bad
    # and the resolver sees the imports it is meant to see
    assert "rcmsnake.simulation.loop.run_loop" in _imports(SRC / "simulation" / "sweep.py")
    assert "rcmsnake.viz.figures" in _imports(SRC / "outputs" / "runs.py")


# ------------------------------------------------------------------ the face writes
def test_a_result_written_later_equals_the_streamed_run(tmp_path):
    """``write_simulation`` (a result that came back from a worker) writes the same
    trajectory.csv and metrics.json as the run that streamed its CSV."""
    scenario = load_scenario().with_overrides(**FAST)
    streamed = simulate(scenario, out_dir=tmp_path / "streamed", plots=False, viewer=False)
    result = pickle.loads(pickle.dumps(run_simulation(scenario)))
    write_simulation(result, tmp_path / "later", plots=False, viewer=False)
    for name in ("trajectory.csv", "metrics.json"):
        a = (tmp_path / "streamed" / name).read_text()
        b = (tmp_path / "later" / name).read_text()
        if name == "metrics.json":  # the step times are measured, so they differ (and the dates)
            a, b = (json.loads(t) for t in (a, b))
            for doc in (a, b):
                del doc["step_time_median_us"], doc["step_time_p95_us"], doc[PROVENANCE]
        assert a == b, name
    assert streamed.out_dir == tmp_path / "streamed"


def test_a_sweep_result_written_later_equals_the_commands_output(swept, sweep_cli_run, tmp_path):
    """``write_sweep`` of a result that was pickled (as from a worker) writes what
    ``rcmsnake sweep`` wrote streaming: same trajectory, path, coverage, lesion grids."""
    from rcmsnake import write_sweep

    out = write_sweep(pickle.loads(pickle.dumps(swept)), tmp_path / "later", plots=False, viewer=False)
    streamed = sweep_cli_run[0] / "out"
    assert sorted(p.name for p in out.iterdir()) == ["coverage.json", "lesion.npz", "metrics.json",
                                                    "path.csv", "trajectory.csv"]
    for name in ("trajectory.csv", "path.csv"):
        assert (out / name).read_text() == (streamed / name).read_text(), name
    a, b = (json.loads((d / "coverage.json").read_text()) for d in (out, streamed))
    assert a.pop(PROVENANCE)["date_utc"] and b.pop(PROVENANCE)["date_utc"]  # written at other times
    assert a == b
    with np.load(out / "lesion.npz") as a, np.load(streamed / "lesion.npz") as b:
        for key in b.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_thinned_result_is_refused_by_the_writer(tmp_path, monkeypatch):
    from rcmsnake.errors import InputError
    from rcmsnake.simulation import loop

    monkeypatch.setattr(loop, "_SAMPLE_LIMIT", 64)
    result = run_simulation(load_scenario().with_overrides(**FAST))
    with pytest.raises(InputError, match="thinned"):
        write_simulation(result, tmp_path / "out", plots=False, viewer=False)
    assert not (tmp_path / "out").exists()
