"""The ``rcmsnake`` command line: the default run's outputs, ``scenario``, clean errors."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from rcmsnake.cli import main
from rcmsnake.outputs.feedback import without_feedback
from rcmsnake.planning.paths import lesion_boundary, write_path_csv
from rcmsnake.scenario.schema import load_scenario

COLUMNS_LINE = (
    "t_s,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,cable_mm,tip_x_mm,tip_y_mm,tip_z_mm,"
    "target_x_mm,target_y_mm,target_z_mm,tip_error_mm,rcm_dist_mm,status"
)
METRIC_KEYS = {
    "tip_error_mean_mm", "tip_error_std_mm", "tip_error_max_mm", "tip_error_max_at_s",
    "rcm_dist_max_mm", "rcm_radius_mm", "cable_min_mm", "cable_max_mm", "ticks",
    "infeasible_ticks", "step_time_median_us", "rcm_point_mm", "hole_axis", "tool_length_mm",
    "arm", "sdm_calibration", "scenario",
}
FIGURES = ("fig7_tracking.png", "fig8_configurations.png", "tip_error.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def short_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20 mm stretch of the lesion boundary (hole frame)."""
    return write_path_csv(tmp_path_factory.mktemp("paths") / "short.csv", lesion_boundary()[:41])


def run_cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    """Run ``main`` in-process; an exception escaping it is a test failure (a traceback)."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    except BaseException as exc:  # noqa: BLE001 - report what the user would have seen
        pytest.fail(f"rcmsnake {' '.join(argv)} raised {type(exc).__name__}: {exc} "
                    "(the user would see a traceback)")
    out, err = capsys.readouterr()
    return rc, out, without_feedback(err)  # the phase lines (test_feedback.py) aside


def snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() if p.is_file() else b"<dir>"
            for p in sorted(directory.rglob("*"))}


def assert_clean_error(rc: int, out: str, err: str, fragment: str) -> None:
    assert rc == 2, (rc, out, err)
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rcmsnake: error: "), err
    assert fragment.lower() in lines[0].lower(), err


# ----------------------------------------------------------------------------- the default run
def test_simulate_without_arguments_writes_every_output(default_cli_run: Path) -> None:
    out = default_cli_run / "results"
    names = {p.name for p in out.iterdir()}
    expected = {"trajectory.csv", "metrics.json", "viewer.html"} | set(FIGURES)
    assert names == expected
    page = (out / "viewer.html").read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and 'id="payload"' in page
    # Nothing else (no temporary directory) beside it.
    assert {p.name for p in default_cli_run.iterdir()} == {"results", "stdout.txt", "stderr.txt"}
    stdout = (default_cli_run / "stdout.txt").read_text(encoding="utf-8")
    assert "outputs written to results/" in stdout
    assert "tip error mean [mm]" in stdout and "paper" in stdout
    assert "Traceback" not in (default_cli_run / "stderr.txt").read_text(encoding="utf-8")


def test_trajectory_header_is_exact(default_cli_run: Path) -> None:
    with open(default_cli_run / "results" / "trajectory.csv", encoding="utf-8") as fh:
        assert fh.readline().rstrip("\r\n") == COLUMNS_LINE
        first = fh.readline().rstrip("\r\n").split(",")
    assert len(first) == 17 and first[-1] == "ok"
    assert all(np.isfinite(float(v)) for v in first[:-1])


def test_metrics_json_has_the_documented_keys(default_cli_run: Path) -> None:
    m = json.loads((default_cli_run / "results" / "metrics.json").read_text(encoding="utf-8"))
    assert METRIC_KEYS <= set(m)
    assert m["scenario"] == load_scenario().data
    assert m["arm"] == "UR5" and m["sdm_calibration"] == "default"
    assert m["rcm_point_mm"] == [-450.0, -100.0, 100.0] and len(m["hole_axis"]) == 3
    assert isinstance(m["ticks"], int) and isinstance(m["infeasible_ticks"], int)


def test_figures_are_png_files(default_cli_run: Path) -> None:
    for name in FIGURES:
        data = (default_cli_run / "results" / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name


def test_figures_have_the_same_permissions_as_the_other_outputs(default_cli_run: Path) -> None:
    # Regression: figures rendered through tempfile.mkstemp used to be 0600.
    out = default_cli_run / "results"
    mode = stat.S_IMODE((out / "trajectory.csv").stat().st_mode)
    for name in (*FIGURES, "metrics.json"):
        assert oct(stat.S_IMODE((out / name).stat().st_mode)) == oct(mode), name


def test_quiet_no_plots_run_with_options(short_csv: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "res"
    rc, stdout, stderr = run_cli(["simulate", "--path", str(short_csv), "--speed", "20",
                                  "--plant", "data", "--quiet", "--no-plots", "--out", str(out)],
                                 capsys)
    assert rc == 0 and stdout == "" and stderr == ""
    # --no-plots leaves the viewer on
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv", "viewer.html"]
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert m["plant"] == "data" and m["path_kind"] == "csv"
    assert m["scenario"]["path"]["speed_mm_s"] == 20.0
    assert m["scenario"]["path"]["file"] == str(short_csv.resolve())


def test_no_viewer_and_no_plots_write_the_log_and_metrics_only(short_csv: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "res"
    rc, _, stderr = run_cli(["simulate", "--path", str(short_csv), "--speed", "20", "--quiet",
                             "--no-plots", "--no-viewer", "--out", str(out)], capsys)
    assert rc == 0 and stderr == ""
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]


def test_a_run_without_three_js_writes_everything_else_and_says_how_to_get_the_viewer(
        short_csv: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("RCMSNAKE_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("RCMSNAKE_NO_FETCH", "1")
    out = tmp_path / "res"
    rc, stdout, stderr = run_cli(["simulate", "--path", str(short_csv), "--speed", "20",
                                  "--no-plots", "--out", str(out)], capsys)
    assert rc == 0 and "outputs written to" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]
    assert stderr.startswith("rcmsnake: viewer.html not written: three.js")
    assert "python -m rcmsnake.viz.jsassets" in stderr and f"'rcmsnake view {out.resolve()}'" in stderr
    assert len(stderr.strip().splitlines()) == 1


def test_relative_path_option_resolves_against_the_working_directory(
        short_csv: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(short_csv.parent)
    rc, stdout, _ = run_cli(["simulate", "--path", short_csv.name, "--speed", "20", "--no-plots",
                             "--out", str(tmp_path / "res")], capsys)
    assert rc == 0
    assert f"outputs written to {tmp_path / 'res'}/" in stdout


# ----------------------------------------------------------------------------- scenario
def test_scenario_dump_round_trips(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc, text, err = run_cli(["scenario", "--dump"], capsys)
    assert rc == 0 and err == ""
    data = tomllib.loads(text)
    assert data["schema_version"] == 1
    p = tmp_path / "dumped.toml"
    p.write_text(text, encoding="utf-8")
    assert load_scenario(p).data == load_scenario().data
    rc, out, _ = run_cli(["scenario", "--check", str(p)], capsys)
    assert rc == 0 and out.strip() == f"{p}: ok"


def test_scenario_dump_via_the_console(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "scenario", "--dump"], check=False,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    p = tmp_path / "s.toml"
    p.write_text(proc.stdout, encoding="utf-8")
    assert load_scenario(p).data == load_scenario().data


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[path]\nspeeed_mm_s = 3\n", "path.speeed_mm_s"),
        ('[hole]\nradius_mm = "5"\n', "hole.radius_mm"),
        ("schema_version = 7\n", "schema_version 7"),
        ("[hole]\nrcm_mm = [5000.0, 0.0, 0.0]\n", "cannot put the shaft"),
    ],
)
def test_scenario_check_reports_problems(tmp_path: Path, capsys: pytest.CaptureFixture,
                                         text: str, fragment: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    assert_clean_error(*run_cli(["scenario", "--check", str(p)], capsys), fragment)


# ----------------------------------------------------------------------------- bad inputs
BAD_CSVS = {
    "deep": ("x_mm,y_mm,z_mm\n0,0,60\n0,0,200\n", "cannot be reached"),
    "lateral": ("x_mm,y_mm,z_mm\n0,0,60\n100,0,60\n", "cannot be reached"),
    "empty": ("", "empty"),
    "header-only": ("x_mm,y_mm,z_mm\n", "no path points"),
    "missing-column": ("x_mm,y_mm\n0,0\n1,0\n", "missing column"),
    "not-a-number": ("x_mm,y_mm,z_mm\n0,0,60\n1,zero,60\n", "not a number"),
    "short-row": ("x_mm,y_mm,z_mm\n0,0,60\n1,0\n", "missing"),
    "nan": ("x_mm,y_mm,z_mm\n0,0,nan\n1,0,60\n", "non-finite"),
    "metres": ("x_mm,y_mm,z_mm\n0,0,0.060\n0.001,0,0.062\n", "metres"),
    "unitless-header": ("x,y,z\n0,0,60\n1,0,60\n", "mm"),
    "binary": ("x_mm,y_mm,z_mm\n\x00\x01\x02\n", "binary"),
}


@pytest.mark.parametrize("name", sorted(BAD_CSVS))
def test_bad_path_csv_is_a_clean_error_and_writes_nothing(name: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    text, fragment = BAD_CSVS[name]
    f = tmp_path / f"{name}.csv"
    f.write_text(text, encoding="utf-8")
    out = tmp_path / "out" / "res"
    assert_clean_error(*run_cli(["simulate", "--path", str(f), "--out", str(out)], capsys), fragment)
    assert not (tmp_path / "out").exists()


BAD_SCENARIOS = {
    "unknown-key": ("[path]\nspeeed_mm_s = 3\n", "path.speeed_mm_s"),
    "unknown-section": ("[nosuch]\na = 1\n", "nosuch"),
    "wrong-type": ('[path]\nspeed_mm_s = "fast"\n', "path.speed_mm_s"),
    "bool-for-number": ("[hole]\nradius_mm = true\n", "hole.radius_mm"),
    "wrong-length": ("[hole]\nrcm_mm = [1.0, 2.0]\n", "hole.rcm_mm"),
    "newer-schema": ("schema_version = 2\n", "schema_version"),
    "malformed": ("[path\n", "malformed TOML"),
    "bad-path-kind": ('[path]\nkind = "spiral"\n', "path.kind"),
    "bad-plant": ('[plant]\nmodel = "real"\n', "plant.model"),
    "negative-lag": ("[plant]\nlag_ticks = -1\n", "lag_ticks"),
    "cable-beyond-calibration": ("[fixtures]\ncable_max_mm = 9.0\n", "calibrated range"),
    "unreachable-hole": ("[hole]\nrcm_mm = [5000.0, 0.0, 0.0]\n", "cannot put the shaft"),
    # Regressions: each of the three below once escaped as a traceback.
    "seed-outside-joint-limits": ("[robot]\nseed_joints_deg = [400, -100, 115, -105, -90, 0]\n",
                                  "seed_joints_deg"),
    "plane-point-not-numbers": ('[fixtures]\nplanes = [{point_mm = "a", normal = [0, 0, 1]}]\n',
                                "planes[0]"),
    "negative-sensor-noise": ("[sensing]\ntip_sensor = true\ntip_noise_mm = -1.0\n",
                              "tip_noise_mm"),
}


@pytest.mark.parametrize("name", sorted(BAD_SCENARIOS))
def test_bad_scenario_is_a_clean_error_and_writes_nothing(name: str, tmp_path: Path,
                                                          short_csv: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    text, fragment = BAD_SCENARIOS[name]
    p = tmp_path / f"{name}.toml"
    p.write_text(text, encoding="utf-8")
    out = tmp_path / "out" / "res"
    argv = ["simulate", str(p), "--out", str(out)]
    if name not in ("bad-path-kind",):
        argv += ["--path", str(short_csv), "--speed", "20"]  # short runs where one starts
    assert_clean_error(*run_cli(argv, capsys), fragment)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--speed", "nan"], "finite"),
        (["--speed", "0"], "positive"),
        (["--speed", "-5"], "positive"),
        (["--path", "no/such/file.csv"], "cannot read"),
        (["no_such_scenario.toml"], "cannot read"),
    ],
    ids=["speed-nan", "speed-zero", "speed-negative", "missing-path", "missing-scenario"],
)
def test_bad_options_are_clean_errors(argv: list[str], fragment: str, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out" / "res"
    assert_clean_error(*run_cli(["simulate", *argv, "--out", str(out)], capsys), fragment)
    assert sorted(tmp_path.iterdir()) == []


def test_failed_run_leaves_an_existing_output_directory_unchanged(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "res"
    out.mkdir()
    (out / "keep.txt").write_text("earlier results", encoding="utf-8")
    (out / "sub").mkdir()
    (out / "sub" / "trajectory.csv").write_text("x", encoding="utf-8")
    before = snapshot(tmp_path)
    deep = tmp_path / "deep.csv"
    deep.write_text(BAD_CSVS["deep"][0], encoding="utf-8")
    assert_clean_error(*run_cli(["simulate", "--path", str(deep), "--out", str(out)], capsys),
                       "cannot be reached")
    nan = tmp_path / "nan.csv"
    nan.write_text(BAD_CSVS["nan"][0], encoding="utf-8")
    assert_clean_error(*run_cli(["simulate", "--path", str(nan), "--out", str(out)], capsys),
                       "non-finite")
    after = snapshot(tmp_path)
    for name in ("deep.csv", "nan.csv"):
        after.pop(name)
    assert after == before


def test_output_path_that_is_a_file_is_a_clean_error(tmp_path: Path, short_csv: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    f = tmp_path / "res"
    f.write_text("not a directory", encoding="utf-8")
    argv = ["simulate", "--path", str(short_csv), "--speed", "20", "--no-plots", "--out", str(f)]
    assert_clean_error(*run_cli(argv, capsys), "not a directory")
    assert f.read_text(encoding="utf-8") == "not a directory"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]


def _block_matplotlib(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every matplotlib import fail, as on a machine without the [plot] extra."""
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends",
                 "matplotlib.backends.backend_agg", "mpl_toolkits"):
        monkeypatch.setitem(sys.modules, name, None)


def test_missing_plotting_gives_a_clean_error_and_no_output(
        tmp_path: Path, short_csv: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    _block_matplotlib(monkeypatch)
    tmp_path.joinpath("parent").mkdir()
    out = tmp_path / "parent" / "res"
    argv = ["simulate", "--path", str(short_csv), "--speed", "20", "--out", str(out)]
    assert_clean_error(*run_cli(argv, capsys), "--no-plots")
    assert list((tmp_path / "parent").iterdir()) == []  # neither res nor a temporary


def test_failed_run_leaves_no_parent_directories_behind(
        tmp_path: Path, short_csv: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    _block_matplotlib(monkeypatch)
    out = tmp_path / "new" / "deeper" / "res"
    argv = ["simulate", "--path", str(short_csv), "--speed", "20", "--out", str(out)]
    assert_clean_error(*run_cli(argv, capsys), "--no-plots")
    assert not (tmp_path / "new").exists()


def test_console_error_has_no_traceback(tmp_path: Path) -> None:
    deep = tmp_path / "deep.csv"
    deep.write_text(BAD_CSVS["deep"][0], encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "rcmsnake.cli", "simulate", "--path", str(deep), "--out", "res"],
        check=False, cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    err = without_feedback(proc.stderr)
    assert err.startswith("rcmsnake: error: ") and err.count("\n") == 1
    assert "deep.csv: line 3: point [-0.0, 0.0, 200.0] mm (hole frame) cannot be reached" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep.csv"]


def test_usage_errors_exit_non_zero(capsys: pytest.CaptureFixture) -> None:
    rc, _, err = run_cli(["simulate", "--plant", "robot"], capsys)
    assert rc == 2 and "invalid choice" in err and "Traceback" not in err
    rc, _, err = run_cli([], capsys)
    assert rc == 2 and "Traceback" not in err
