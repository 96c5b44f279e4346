"""Hostile inputs to every file and command-line entry.

Path CSV, calibration CSV, calibration JSON and scenario TOML -- empty, truncated, binary,
not UTF-8, huge, wrong column names, metres where mm are expected, NaN/inf, duplicate
rows, unknown keys, wrong types, malformed syntax, a newer schema -- each through the CLI
(``rcmsnake.cli.main`` in-process; a few in a subprocess). Every one must give:

- exit status 2 and one line ``rcmsnake: error: ...`` on stderr, no traceback;
- a message naming the file and the line or key, and the problem;
- no half-written output: the ``--out`` directory absent afterwards (nor a temporary
  sibling left behind), the ``fit --out`` JSON absent or unchanged.

A partial scenario file is fine: the keys it leaves out keep their defaults.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rcmsnake.cli import main
from rcmsnake.errors import RcmSnakeError
from rcmsnake.outputs import runs as simulation
from rcmsnake.outputs.feedback import without_feedback
from rcmsnake.scenario.schema import default_scenario_text, load_scenario

DATA = Path(__file__).resolve().parents[1] / "src" / "rcmsnake" / "data"
GOOD_JSON = (DATA / "sdm_default.json").read_text(encoding="utf-8")
GOOD_CAL_CSV = (DATA / "sdm_calibration.csv").read_text(encoding="utf-8")
GOOD_PATH = "x_mm,y_mm,z_mm\n0,0,65\n5,0,65\n5,5,66\n"


# --------------------------------------------------------------------------- helpers
def cli(capsys, *argv):
    """Run the CLI in-process: (exit status, stdout, stderr)."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_clean_error(rc, err, *fragments) -> str:
    """Exit 2, one ``rcmsnake: error:`` line, no traceback, every fragment in the message
    (case-insensitive). Returns the message."""
    assert rc == 2, f"exit status {rc}, stderr {err!r}"
    assert "Traceback" not in err, err
    lines = [line for line in without_feedback(err).splitlines() if line.strip()]  # phases aside
    assert len(lines) == 1, f"expected one line, got {len(lines)}: {err!r}"
    msg = lines[0]
    assert msg.startswith("rcmsnake: error: "), msg
    for fragment in fragments:
        assert str(fragment).lower() in msg.lower(), f"{fragment!r} not in {msg!r}"
    return msg


def assert_no_output(out_dir: Path) -> None:
    assert not out_dir.exists(), f"{out_dir} was left behind"
    leftovers = [p.name for p in out_dir.parent.iterdir() if p.name.startswith(f".{out_dir.name}.")]
    assert not leftovers, f"temporary outputs left behind: {leftovers}"


def write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


def simulate_path(capsys, tmp_path, path_file, *extra):
    out = tmp_path / "results"
    rc, _, err = cli(capsys, "simulate", "--path", path_file, "--speed", "40", "--out", out,
                     "--no-plots", "--quiet", *extra)
    return rc, err, out


def fit(capsys, tmp_path, csv_file, existing: str | None = None):
    out = tmp_path / "model.json"
    if existing is not None:
        out.write_text(existing, encoding="utf-8")
    rc, _, err = cli(capsys, "fit", csv_file, "--out", out)
    return rc, err, out


def scenario_with(tmp_path, text: str, name: str = "scenario.toml") -> Path:
    return write(tmp_path / name, text)


# --------------------------------------------------------------------------- path CSV
def _many_rows(n: int, bad_at: int | None = None) -> str:
    rows = [f"{(k % 200) * 0.05:.3f},0,65" for k in range(n)]
    if bad_at is not None:
        rows[bad_at] = "1.0,oops,65"
    return "x_mm,y_mm,z_mm\n" + "\n".join(rows) + "\n"


PATH_CASES = {
    # name: (content, fragments the message must hold besides the file name)
    "empty": ("", ["empty"]),
    "blank-lines-only": ("\n\n  \n", ["empty"]),
    "header-only": ("x_mm,y_mm,z_mm\n", ["point"]),
    "truncated-row": ("x_mm,y_mm,z_mm\n0,0,65\n5,0,65\n5,5", ["line 4", "z_mm"]),
    "truncated-number": ("x_mm,y_mm,z_mm\n0,0,65\n5,0,65\n5,5,6e", ["line 4", "not a number"]),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x01", ["binary"]),
    "not-utf8": (b"x_mm,y_mm,z_mm\n0,0,65\n\xff\xfe5,0,65\n", ["line 3", "utf-8"]),
    "no-header": ("0,0,65\n5,0,65\n", ["line 1", "header"]),
    "wrong-columns": ("a,b,c\n0,0,65\n5,0,65\n", ["line 1", "x_mm"]),
    "unitless-columns": ("x,y,z\n0,0,65\n5,0,65\n", ["line 1", "mm"]),
    "metre-columns": ("x_m,y_m,z_m\n0,0,0.065\n0.005,0,0.065\n", ["line 1", "mm"]),
    "duplicate-column": ("x_mm,x_mm,y_mm,z_mm\n0,0,0,65\n", ["line 1", "x_mm"]),
    "values-in-metres": ("x_mm,y_mm,z_mm\n0,0,0.065\n0.005,0,0.065\n", ["metres"]),
    "nan": ("x_mm,y_mm,z_mm\n0,0,65\nnan,0,65\n", ["line 3", "x_mm"]),
    "inf": ("x_mm,y_mm,z_mm\n0,0,65\n5,-inf,65\n", ["line 3", "y_mm"]),
    "text-cell": ("x_mm,y_mm,z_mm\n0,0,65\n5,zero,65\n", ["line 3", "y_mm"]),
    "empty-cell": ("x_mm,y_mm,z_mm\n0,0,65\n5,,65\n", ["line 3", "y_mm"]),
    "implausible": ("x_mm,y_mm,z_mm\n0,0,65\n5000,0,65\n", ["line 3", "implausible"]),
    "bad-row-deep-in-a-big-file": (_many_rows(100_000, bad_at=99_990), ["line 99992", "y_mm"]),
    "line-longer-than-1MiB": ("x_mm,y_mm,z_mm\n0,0,65\n" + "1" * (1 << 21) + ",0,65\n",
                              ["line 3", "longer"]),
    "unbalanced-quote": ('x_mm,y_mm,z_mm\n0,0,65\n"5,0,65\n', ["line"]),
}


@pytest.mark.parametrize("case", sorted(PATH_CASES))
def test_a_hostile_path_csv_is_one_clean_line_and_writes_nothing(case, tmp_path, capsys):
    content, fragments = PATH_CASES[case]
    path_file = write(tmp_path / f"{case}.csv", content)
    rc, err, out = simulate_path(capsys, tmp_path, path_file)
    assert_clean_error(rc, err, path_file.name, *fragments)
    assert_no_output(out)


def test_a_path_csv_with_more_rows_than_the_cap_is_refused(tmp_path, capsys, monkeypatch):
    """The reader refuses more than ``MAX_CSV_ROWS`` (1e6) rows, naming the line. The cap is
    lowered to 1000 here: parsing a real 1e6-row file takes ~6 s."""
    from rcmsnake.planning import path_csv

    assert path_csv.MAX_CSV_ROWS == 1_000_000
    monkeypatch.setattr(path_csv, "MAX_CSV_ROWS", 1000)
    path_file = write(tmp_path / "huge.csv", "x_mm,y_mm,z_mm\n" + "1,0,65\n2,0,65\n" * 501)
    rc, err, out = simulate_path(capsys, tmp_path, path_file)
    assert_clean_error(rc, err, "huge.csv", "line 1002", "1000")
    assert_no_output(out)


@pytest.mark.parametrize("what", ["missing", "directory"])
def test_a_missing_or_directory_path_file_is_a_clean_error(what, tmp_path, capsys):
    target = tmp_path / "nothere.csv"
    if what == "directory":
        target.mkdir()
    rc, err, out = simulate_path(capsys, tmp_path, target)
    assert_clean_error(rc, err, "nothere.csv")
    assert_no_output(out)


def test_an_unreachable_path_point_names_the_file_and_its_line(tmp_path, capsys):
    """A well-formed file whose 3rd point (line 4) lies 300 mm deep: the message names the
    file and the line (README: "an unreachable path point -- is one line naming the file,
    line or key")."""
    path_file = write(tmp_path / "deep.csv", "x_mm,y_mm,z_mm\n0,0,65\n5,0,65\n0,0,300\n")
    rc, err, out = simulate_path(capsys, tmp_path, path_file)
    assert_clean_error(rc, err, "deep.csv", "line 4")
    assert_no_output(out)


def test_duplicate_rows_and_blank_lines_in_a_path_csv_are_fine(tmp_path, capsys):
    path_file = write(tmp_path / "dups.csv",
                      "x_mm,y_mm,z_mm\n0,0,65\n0,0,65\n\n5,0,65\n5,0,65\n5,5,66\n5,5,66\n")
    rc, _, err = cli(capsys, "simulate", "--path", path_file, "--speed", "40",
                     "--out", tmp_path / "ok", "--no-plots", "--quiet")
    assert rc == 0, err
    assert (tmp_path / "ok" / "trajectory.csv").is_file()
    assert (tmp_path / "ok" / "metrics.json").is_file()


# --------------------------------------------------------------------------- calibration CSV
def _cal_rows(transform=lambda c, x, z: (c, x, z)) -> str:
    lines = GOOD_CAL_CSV.splitlines()
    header = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    out = [lines[header]]
    for line in lines[header + 1:]:
        if not line.strip() or line.startswith("#"):
            continue
        c, x, z = (float(v) for v in line.split(",")[:3])
        out.append(",".join(f"{v:.6g}" for v in transform(c, x, z)))
    return "\n".join(out) + "\n"


CAL_CASES = {
    "empty": ("", ["empty"]),
    "header-only": ("cable_mm,tip_x_mm,tip_z_mm\n", ["0 data rows"]),
    "truncated": (_cal_rows()[:-9], []),
    "binary": (b"\x00\x01\x02\x03cable_mm\x00", ["binary"]),
    "not-utf8": (b"cable_mm,tip_x_mm,tip_z_mm\n\xff,1,2\n", ["utf-8"]),
    "wrong-columns": (_cal_rows().replace("cable_mm", "cable", 1), ["line 1", "cable_mm"]),
    "no-header": ("\n".join(_cal_rows().splitlines()[1:]) + "\n", ["line 1", "header"]),
    "values-in-metres": (_cal_rows(lambda c, x, z: (c, x / 1e3, z / 1e3)), ["metres"]),
    "nan": (_cal_rows().replace("\n", "\nnan,1,30\n", 1), ["line 2", "cable_mm"]),
    "inf": (_cal_rows().replace("\n", "\n1,inf,30\n", 1), ["line 2", "tip_x_mm"]),
    "text-cell": (_cal_rows().replace("\n", "\n1,abc,30\n", 1), ["line 2", "tip_x_mm"]),
    "short-row": (_cal_rows().replace("\n", "\n1,2\n", 1), ["line 2"]),
    "negative-cable": (_cal_rows().replace("\n", "\n-1,0,35\n", 1), ["line 2", "negative"]),
    "implausible": (_cal_rows().replace("\n", "\n1,5000,35\n", 1), ["line 2", "implausible"]),
    "bad-row-deep-in-a-big-file": (
        "cable_mm,tip_x_mm,tip_z_mm\n"
        + "".join(f"{k % 7}.0,{k % 5}.0,30.0\n" for k in range(99_998))
        + "1,2,x\n", ["line 100000", "tip_z_mm"]),
}


@pytest.mark.parametrize("case", sorted(CAL_CASES))
@pytest.mark.parametrize("existing", [False, True], ids=["no-json", "json-exists"])
def test_a_hostile_calibration_csv_is_one_clean_line_and_the_json_is_untouched(
        case, existing, tmp_path, capsys):
    content, fragments = CAL_CASES[case]
    data = write(tmp_path / f"{case}.csv", content)
    before = GOOD_JSON if existing else None
    rc, err, out = fit(capsys, tmp_path, data, existing=before)
    assert_clean_error(rc, err, data.name, *fragments)
    if existing:
        assert out.read_text(encoding="utf-8") == GOOD_JSON
    else:
        assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".model.json")] == []


@pytest.mark.parametrize("case", ["duplicate-rows", "one-cable-value"])
def test_calibration_data_that_cannot_be_fitted_names_the_file(case, tmp_path, capsys):
    """Well-formed rows that cannot determine the model (every row the same / every row at
    one cable value): a clean error that names the file.

    Regression: the CalibrationError from ``fit_sdm`` used not to name the CSV ("rcmsnake:
    error: only 1 distinct cable values; degree 9 needs at least 11").
    """
    if case == "duplicate-rows":
        rows = "3.0,10.0,30.0\n" * 40
    else:
        rows = "".join(f"3.0,{10 + k * 0.1:.2f},{30 - k * 0.1:.2f}\n" for k in range(40))
    data = write(tmp_path / f"{case}.csv", "cable_mm,tip_x_mm,tip_z_mm\n" + rows)
    rc, err, out = fit(capsys, tmp_path, data)
    assert_clean_error(rc, err, data.name)
    assert not out.exists()


def test_fit_into_a_missing_directory_is_a_clean_error(tmp_path, capsys):
    data = write(tmp_path / "cal.csv", GOOD_CAL_CSV)
    out = tmp_path / "no" / "such" / "dir" / "model.json"
    rc, _, err = cli(capsys, "fit", data, "--out", out)
    assert_clean_error(rc, err, "model.json")
    assert not out.exists()


# --------------------------------------------------------------------------- calibration JSON
def _json_with(**changes) -> str:
    doc = json.loads(GOOD_JSON)
    for key, value in changes.items():
        if value is _DELETE:
            del doc[key]
        else:
            doc[key] = value
    return json.dumps(doc, indent=1)


_DELETE = object()

JSON_CASES = {
    "newer-schema": (_json_with(schema_version=2), ["schema_version", "newer"]),
    "schema-version-text": (_json_with(schema_version="1"), ["schema_version"]),
    "other-schema": (_json_with(schema="someone.else"), ["schema"]),
    "truncated": (GOOD_JSON[: len(GOOD_JSON) // 2], ["line"]),
    "empty": ("", []),
    "binary": (b"\x00\xff\x00\xfe", []),
    "top-level-list": ("[1, 2, 3]", ["object"]),
    "missing-key": (_json_with(bernstein_coefficients_mm=_DELETE), ["bernstein_coefficients_mm"]),
    "nan-value": (_json_with(string_length_mm=float("nan")), ["string_length_mm"]),
    "infinite-value": (
        GOOD_JSON.replace('"string_length_mm": ', '"string_length_mm": Infinity, "x": ', 1),
        ["string_length_mm"]),
    "text-for-number": (_json_with(string_length_mm="18"), ["string_length_mm"]),
    "wrong-range-length": (_json_with(cable_range_mm=[0.0]), ["cable_range_mm"]),
    # Regression: once accepted by SDMModel.load; the run then failed on the scenario's cable
    # limits ("leave the SDM's calibrated range [0.000, 0.007] mm"), not naming the JSON
    "range-in-metres": (_json_with(cable_range_mm=[0.0, 0.007]), ["cable_range_mm"]),
}


@pytest.mark.parametrize("case", sorted(JSON_CASES))
def test_a_hostile_calibration_json_is_one_clean_line_naming_it(case, tmp_path, capsys):
    content, fragments = JSON_CASES[case]
    model = write(tmp_path / f"{case}.json", content)
    scenario = scenario_with(tmp_path, f'[robot]\nsdm_calibration = "{model.name}"\n')
    rc, _, err = cli(capsys, "scenario", "--check", scenario)
    assert_clean_error(rc, err, model.name, *fragments)
    out = tmp_path / "results"
    rc, _, err = cli(capsys, "simulate", scenario, "--out", out, "--no-plots", "--quiet")
    assert_clean_error(rc, err, model.name, *fragments)
    assert_no_output(out)


def test_the_shipped_calibration_json_written_by_fit_is_read_back(tmp_path, capsys):
    model = write(tmp_path / "model.json", GOOD_JSON)
    scenario = scenario_with(tmp_path, f'[robot]\nsdm_calibration = "{model.name}"\n')
    rc, out, err = cli(capsys, "scenario", "--check", scenario)
    assert rc == 0, err
    assert "ok" in out


# --------------------------------------------------------------------------- scenario TOML
TOML_CASES = {
    "unknown-top-key": ("colour = 'red'\n", ["colour"]),
    "unknown-section": ("[robott]\narm = 'UR5'\n", ["robott"]),
    "unknown-nested-key": ("[hole]\nradius_m = 0.005\n", ["hole.radius_m"]),
    "string-for-number": ("[hole]\nradius_mm = '5'\n", ["hole.radius_mm"]),
    "bool-for-number": ("[control]\nrate_hz = true\n", ["control.rate_hz"]),
    "number-for-bool": ("[sensing]\ntip_sensor = 1\n", ["sensing.tip_sensor"]),
    "number-for-string": ("[robot]\narm = 5\n", ["robot.arm"]),
    "fraction-for-integer": ("[hole]\npolygon_sides = 16.5\n", ["hole.polygon_sides"]),
    "list-too-short": ("[hole]\nrcm_mm = [1.0, 2.0]\n", ["hole.rcm_mm"]),
    "list-with-text": ("[hole]\naxis = [0, 0, 'down']\n", ["hole.axis"]),
    "value-for-table": ("hole = 5\n", ["hole"]),
    "table-for-value": ("[hole.radius_mm]\nx = 1\n", ["hole.radius_mm"]),
    "nan": ("[hole]\nradius_mm = nan\n", ["hole.radius_mm"]),
    "inf": ("[limits]\ncable_speed_mm_s = inf\n", ["limits.cable_speed_mm_s"]),
    "nan-in-list": ("[hole]\nrcm_mm = [-450.0, nan, 100.0]\n", ["hole.rcm_mm"]),
    "negative-radius": ("[hole]\nradius_mm = -5.0\n", ["hole.radius_mm"]),
    "zero-rate": ("[control]\nrate_hz = 0\n", ["control.rate_hz"]),
    "zero-speed": ("[path]\nspeed_mm_s = 0\n", ["path.speed_mm_s"]),
    "two-sided-polygon": ("[hole]\npolygon_sides = 2\n", ["hole.polygon_sides"]),
    "radius-in-metres": ("[hole]\nradius_mm = 0.005\n", ["radius_mm"]),
    "cable-past-calibration": ("[fixtures]\ncable_max_mm = 9.0\n", ["cable"]),
    "negative-seed": ("[plant]\nseed = -1\n", ["plant.seed"]),
    "negative-lag": ("[plant]\nlag_ticks = -2\n", ["plant.lag_ticks"]),
    "negative-noise": ("[plant]\njoint_noise_rad = -1e-5\n", ["plant.joint_noise_rad"]),
    "bad-fault-ticks": ("[faults]\nsolver_fail_ticks = [-1, 'x']\n", ["faults.solver_fail_ticks"]),
    "bad-stick-range": ("[faults]\ncable_stick_ticks = [[30, 10]]\n", ["faults.cable_stick_ticks"]),
    "bad-plane": ("[fixtures]\nplanes = [{point_mm = [0, 0], normal = [0, 0, 1]}]\n",
                  ["fixtures.planes[0]"]),
    "unknown-arm": ("[robot]\narm = 'UR7'\n", ["robot.arm"]),
    "unknown-path-kind": ("[path]\nkind = 'spiral'\n", ["path.kind"]),
    "csv-without-file": ("[path]\nkind = 'csv'\n", ["path.file"]),
    # a file the scenario names is missing: the message names that file (enough to act on)
    "missing-path-file": ("[path]\nkind = 'csv'\nfile = 'nothere.csv'\n", ["nothere.csv"]),
    "missing-calibration": ("[robot]\nsdm_calibration = 'nothere.json'\n", ["nothere.json"]),
    "newer-schema": ("schema_version = 7\n", ["schema_version"]),
    "schema-version-text": ("schema_version = 'one'\n", ["schema_version"]),
    "malformed": ("[hole]\nradius_mm = 5\n[hole\n", ["line 3"]),
    "malformed-value": ("[hole]\nradius_mm = 5 mm\n", ["line 2"]),
    "duplicate-key": ("[hole]\nradius_mm = 5\nradius_mm = 4\n", ["line 3"]),
    "binary": (b"\x00\x01\x02TOML\xff", []),
    "not-utf8": (b"[hole]\nradius_mm = 5 # \xe9\n", []),
    "unreachable-hole": ("[hole]\nrcm_mm = [-2000.0, 0.0, 100.0]\n", ["rcm"]),
    "seed-beyond-limits": ("[robot]\nseed_joints_deg = [0, -100, 115, -105, -900, 0]\n",
                           ["robot.seed_joints_deg"]),
    "initial-depth-outside": ("[insertion]\ninitial_depth_mm = 80.0\n",
                              ["insertion.initial_depth_mm"]),
    # Regression: without an upper bound, VirtualRCM's np.arange(sides) / the plant's lag
    # queue raised MemoryError (a traceback, exit 1). 1e15 x 8 bytes exceeds any address
    # space, so without the bound the allocation would fail at once on every machine.
    "huge-polygon": ("[hole]\npolygon_sides = 1000000000000000\n", ["hole.polygon_sides"]),
    "huge-lag": ("[plant]\nlag_ticks = 1000000000000000\n", ["plant.lag_ticks"]),
}


@pytest.mark.parametrize("case", sorted(TOML_CASES))
def test_a_hostile_scenario_is_one_clean_line_naming_the_file_and_key(case, tmp_path, capsys):
    content, fragments = TOML_CASES[case]
    scenario = write(tmp_path / f"{case}.toml", content)
    names = [] if case.startswith("missing-") else [scenario.name]
    rc, _, err = cli(capsys, "scenario", "--check", scenario)
    assert_clean_error(rc, err, *names, *fragments)
    out = tmp_path / "results"
    rc, _, err = cli(capsys, "simulate", scenario, "--out", out, "--no-plots", "--quiet")
    assert_clean_error(rc, err, *names, *fragments)
    assert_no_output(out)


@pytest.mark.parametrize("text", [
    "", "# only a comment\n", "schema_version = 1\n", "[hole]\n", "[hole]\nradius_mm = 4.0\n",
    "[plant]\nseed = 3\n[faults]\nsolver_fail_ticks = [5]\n",
], ids=["empty", "comment", "version-only", "empty-section", "one-key", "two-sections"])
def test_a_partial_scenario_is_fine_and_keeps_the_defaults(text, tmp_path, capsys):
    scenario = write(tmp_path / "partial.toml", text)
    rc, out, err = cli(capsys, "scenario", "--check", scenario)
    assert rc == 0, err
    assert out.strip() == f"{scenario}: ok"
    given = tomllib.loads(text)
    loaded = load_scenario(scenario).data
    for section, values in load_scenario().data.items():
        if not isinstance(values, dict):
            continue
        for key, default in values.items():
            if key in given.get(section, {}):
                assert loaded[section][key] == given[section][key]
            else:
                assert loaded[section][key] == default, f"{section}.{key} lost its default"


def test_the_dumped_default_scenario_checks_ok(tmp_path, capsys):
    scenario = write(tmp_path / "dumped.toml", default_scenario_text())
    rc, _, err = cli(capsys, "scenario", "--check", scenario)
    assert rc == 0, err


def test_a_missing_or_directory_scenario_is_a_clean_error(tmp_path, capsys):
    for target in (tmp_path / "nothere.toml", tmp_path):
        rc, _, err = cli(capsys, "scenario", "--check", target)
        assert_clean_error(rc, err, target.name)


# --------------------------------------------------------------------------- CLI options
@pytest.mark.parametrize("speed, fragment", [
    ("nan", "path.speed_mm_s"), ("inf", "path.speed_mm_s"), ("-5", "path.speed_mm_s"),
    ("0", "path.speed_mm_s"), ("1e-320", "speed"),
], ids=["nan", "inf", "negative", "zero", "denormal"])
def test_a_hostile_speed_option_is_a_clean_error(speed, fragment, tmp_path, capsys):
    """Regression: ``--speed 1e-320`` made the run length overflow
    (``int(math.ceil(inf))``) and an OverflowError traceback escaped."""
    out = tmp_path / "results"
    rc, _, err = cli(capsys, "simulate", "--speed", speed, "--out", out, "--no-plots", "--quiet")
    assert_clean_error(rc, err, fragment)
    assert_no_output(out)


@pytest.mark.parametrize("text, key", [
    ("[control]\nrate_hz = 1e300\n", "control.rate_hz"),
    ("[path]\nspeed_mm_s = 1e-300\n", "path.speed_mm_s"),
], ids=["absurd-rate", "absurd-slow-path"])
def test_an_absurd_run_length_is_refused_not_run_for_ever(text, key, tmp_path, capsys):
    """A finite but absurd value that makes the run ~1e300 ticks long must be refused at
    once (a clean error naming the key), not simulated for ever.

    Regression: the CLI used to start the run and never end; a SIGALRM after 5 s stops
    such a run here and fails the test.
    """
    import signal

    class TooLong(BaseException):  # not an Exception: nothing on the way may swallow it
        pass

    def too_long(signum, frame):
        raise TooLong

    scenario = write(tmp_path / "absurd.toml", text)
    out = tmp_path / "results"
    previous = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(5)
    try:
        rc, _, err = cli(capsys, "simulate", scenario, "--out", out, "--no-plots", "--quiet")
    except TooLong:
        pytest.fail(f"{key}: the run was started and still ran after 5 s")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert_clean_error(rc, err, "absurd.toml", key)
    assert_no_output(out)


def test_an_output_path_that_is_a_file_is_a_clean_error_and_left_alone(tmp_path, capsys):
    target = write(tmp_path / "results", "not a directory")
    rc, _, err = cli(capsys, "simulate", "--speed", "40", "--out", target, "--no-plots", "--quiet")
    assert_clean_error(rc, err, "results")
    assert target.read_text(encoding="utf-8") == "not a directory"


def test_a_run_that_fails_while_writing_leaves_no_output_and_a_previous_one_intact(
        tmp_path, capsys, monkeypatch):
    out = tmp_path / "results"
    rc, _, err = cli(capsys, "simulate", "--speed", "40", "--out", out, "--no-plots", "--quiet")
    assert rc == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(*args, **kwargs):
        raise RcmSnakeError("disk full (injected)")

    monkeypatch.setattr(simulation, "write_outputs", broken)
    rc, _, err = cli(capsys, "simulate", "--speed", "40", "--out", out, "--no-plots", "--quiet")
    assert_clean_error(rc, err, "disk full")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    fresh = tmp_path / "fresh"
    rc, _, err = cli(capsys, "simulate", "--speed", "40", "--out", fresh, "--no-plots", "--quiet")
    assert_clean_error(rc, err, "disk full")
    assert_no_output(fresh)


# --------------------------------------------------------------------------- console
@pytest.mark.parametrize("argv, fragment", [
    (["scenario", "--check", "{dir}/bad.toml"], "bad.toml"),
    (["simulate", "--path", "{dir}/bad.csv", "--out", "{dir}/out", "--no-plots"], "bad.csv"),
    (["fit", "{dir}/bad.csv", "--out", "{dir}/model.json"], "bad.csv"),
], ids=["scenario", "simulate", "fit"])
def test_the_console_prints_one_line_and_exits_2_without_traceback(argv, fragment, tmp_path):
    write(tmp_path / "bad.toml", "[hole]\nradius_mm = 'five'\n")
    write(tmp_path / "bad.csv", b"\x00\x00binary")
    args = [a.format(dir=tmp_path) for a in argv]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", *args], capture_output=True,
                          text=True, timeout=120, env=env, cwd=tmp_path, check=False)
    assert_clean_error(proc.returncode, proc.stderr, fragment)
    assert proc.stdout == ""
    assert not (tmp_path / "out").exists() and not (tmp_path / "model.json").exists()
