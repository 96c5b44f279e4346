"""Plausibility checks (issue 18, findings 3 and 8): a newcomer's unit and sign slips are
refused, each naming the probable slip, and an unusual set-up on purpose gets an override."""

from __future__ import annotations

import csv
import json
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import assert_clean_error, run_cli

from rcmsnake.calibration.fit import fit_sdm, read_calibration_csv
from rcmsnake.errors import CalibrationError, InputError, ScenarioError
from rcmsnake.kinematics.arm import UR5
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.kinematics.sdm import SDMModel
from rcmsnake.planning.paths import HoleFrame
from rcmsnake.scenario.schema import MAX_RUN_TICKS, PLAUSIBILITY_CHECKS, load_scenario
from rcmsnake.validation import did_you_mean, straight_tip_problem


def scenario_file(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# ------------------------------------------------------------------ the scenario's values
@pytest.mark.parametrize("value, slip", [(0.3, "300 mm"), (30.0, "300 mm"), (3000.0, "300 mm")])
def test_a_tool_length_in_another_unit_is_refused_with_the_value_in_mm(value, slip):
    with pytest.raises(ScenarioError, match=rf"'robot.tool_length_mm' = {value:g} mm is implausible.*"
                                            rf"did you mean {slip}\?"):
        load_scenario().with_overrides(robot={"tool_length_mm": value})


def test_the_plausible_tool_lengths_are_accepted():
    for value in (56.0, 120.0, 1000.0):  # (the flange must stay behind the 55 mm deepest insertion)
        s = load_scenario().with_overrides(robot={"tool_length_mm": value})
        assert s.data["robot"]["tool_length_mm"] == value


def test_a_flange_inside_the_body_is_refused_even_when_forced():
    # 52 mm is a plausible length, but shorter than the 55 mm deepest insertion.
    with pytest.raises(ScenarioError, match=r"flange would lie 3 mm inside the body.*must exceed "
                                            r"'insertion.max_depth_mm' = 55"):
        load_scenario().with_overrides(robot={"tool_length_mm": 52.0})
    forced = load_scenario(force=True)
    with pytest.raises(ScenarioError, match=r"inside the body.*did you mean 300 mm\?"):
        forced.with_overrides(robot={"tool_length_mm": 0.3})


def test_a_rate_given_as_a_period_is_refused_with_the_rate():
    with pytest.raises(ScenarioError, match=r"'control.rate_hz' = 0.008 Hz is too slow.*a period in "
                                            r"seconds\? did you mean 125 Hz\?"):
        load_scenario().with_overrides(control={"rate_hz": 0.008})
    with pytest.raises(ScenarioError, match=r"at least 10 Hz"):
        load_scenario().with_overrides(control={"rate_hz": 9.99})
    assert load_scenario().with_overrides(control={"rate_hz": 10.0}).data["control"]["rate_hz"] == 10.0


def test_a_slow_rate_on_purpose_is_allowed_by_the_checks_key():
    s = load_scenario().with_overrides(checks={"allow": ["slow_rate"]}, control={"rate_hz": 2.0})
    assert s.allows("slow_rate") and not s.allows("long_run")


def test_unknown_check_names_are_refused():
    with pytest.raises(ScenarioError, match=r"'checks.allow' must list check names among tool_length"):
        load_scenario().with_overrides(checks={"allow": ["everything"]})


def test_a_speed_in_metres_per_second_makes_a_run_too_long_to_be_meant():
    s = load_scenario().with_overrides(path={"speed_mm_s": 0.005})
    with pytest.raises(ScenarioError, match=r"2\.56e\+06 control ticks at 125 Hz.*'path.speed_mm_s' = "
                                            r"0\.005 mm/s: did you mean 5 mm/s\?.*\"long_run\""):
        s.build()


def test_too_many_ticks_at_a_high_rate_are_refused_though_the_path_takes_minutes():
    # 102 mm at 0.5 mm/s: 205 s of path, but 2.05 million ticks at 10 kHz (no speed to suggest).
    s = load_scenario().with_overrides(path={"speed_mm_s": 0.5}, control={"rate_hz": 10_000.0})
    with pytest.raises(ScenarioError, match=r"204\.\d s \(0\.0569 h\), 2\.05e\+06 control "
                                            r"ticks.*check path.speed_mm_s \(mm/s\), control.rate_hz"):
        s.build()
    s.check_run_length(MAX_RUN_TICKS / 10_000.0, "exactly the limit")  # at the limit: fine


def test_a_long_run_on_purpose_builds_with_the_override():
    s = load_scenario(force=True).with_overrides(path={"speed_mm_s": 0.02})
    assert s.allows("long_run")
    s.build()  # 5120 s of path: refused without the override
    with pytest.raises(ScenarioError, match="long_run"):
        load_scenario().with_overrides(path={"speed_mm_s": 0.02}).build()


def test_a_flipped_hole_axis_folds_the_arm_below_its_base_and_is_refused():
    s = load_scenario().with_overrides(hole={"axis": [0.2, 0.0, 1.0]})
    with pytest.raises(ScenarioError, match=r"below the UR5's base plane \(z = 0\): is the hole axis' "
                                            r"sign flipped\?.*did you mean axis = "
                                            r"\[-0\.1961, 0\.0, -0\.9806\]"):
        s.build()
    allowed = s.with_overrides(checks={"allow": ["below_base"]})
    setup = allowed.build()
    assert np.min(setup.robot.arm.frames(setup.q0[:6])[2:, 2, 3]) < 0.0  # it is below, on purpose


def test_the_shipped_scenarios_pass_every_check():
    import tomllib

    examples = Path(__file__).resolve().parent.parent / "examples"
    # A [study] file (rcmsnake study) is not a scenario: tests/test_study.py checks it.
    scenarios = [p for p in sorted(examples.glob("*.toml")) if "study" not in tomllib.loads(p.read_text())]
    for path in [None, *scenarios]:
        load_scenario(path).build()


# ------------------------------------------------------------------ the command line
def test_scenario_check_reports_a_slip_and_force_accepts_the_unusual_value(tmp_path, capsys):
    slow = scenario_file(tmp_path, "[control]\nrate_hz = 5.0\n")
    rc, _, err = run_cli(["scenario", "--check", str(slow)], capsys)
    assert_clean_error(rc, err, "'control.rate_hz' = 5 Hz is too slow", "--force")
    rc, out, _ = run_cli(["scenario", "--check", str(slow), "--force"], capsys)
    assert rc == 0 and out.strip() == f"{slow}: ok"


@pytest.mark.parametrize("text, fragment", [
    ("[robot]\ntool_length_mm = 0.3\n", "did you mean 300 mm?"),
    ("[control]\nrate_hz = 0.008\n", "did you mean 125 Hz?"),
    ("[path]\nspeed_mm_s = 0.005\n", "did you mean 5 mm/s?"),
    ("[hole]\naxis = [0.2, 0.0, 1.0]\n", "is the hole axis' sign flipped?"),
    ("[robot]\ntool_length_mm = 52.0\n", "the flange would lie 3 mm inside the body"),
])
@pytest.mark.parametrize("command", ["scenario", "simulate"])
def test_the_slips_are_refused_by_scenario_check_and_simulate_writing_nothing(
        tmp_path, capsys, monkeypatch, text, fragment, command):
    monkeypatch.chdir(tmp_path)
    path = scenario_file(tmp_path, text)
    argv = (["scenario", "--check", str(path)] if command == "scenario"
            else ["simulate", str(path), "--out", "out", "--no-plots", "--no-viewer"])
    rc, _, err = run_cli(argv, capsys)
    assert_clean_error(rc, err, fragment)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_reach_refuses_a_slip_of_the_scenario(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mask = np.zeros((4, 4, 4), dtype=bool)
    mask[1:3, 1:3, 1:3] = True
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = [-2.0, -2.0, 60.0]
    np.savez(tmp_path / "lesion.npz", mask=mask, affine=affine)
    path = scenario_file(tmp_path, "[robot]\ntool_length_mm = 0.3\n")
    rc, _, err = run_cli(["reach", "lesion.npz", str(path), "--out", "out", "--no-plots"], capsys)
    assert_clean_error(rc, err, "did you mean 300 mm?")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ calibrations
def _shipped_rows() -> list[list[str]]:
    with resources.as_file(resources.files("rcmsnake") / "data/sdm_calibration.csv") as p:
        return list(csv.reader(p.read_text(encoding="utf-8").splitlines()))


def test_fit_refuses_a_calibration_with_swapped_x_and_z_columns(tmp_path, capsys):
    rows = _shipped_rows()
    swapped = tmp_path / "swapped.csv"
    # The header stays: the columns' data are swapped under their names.
    body = [rows[0]] + [[r[0], r[2], r[1]] for r in rows[1:]]
    swapped.write_text("\n".join(",".join(r) for r in body) + "\n", encoding="utf-8")
    out = tmp_path / "cal.json"
    rc, _, err = run_cli(["fit", str(swapped), "--out", str(out)], capsys)
    assert_clean_error(rc, err, "off the shaft axis", "are the x and z columns swapped?")
    assert not out.exists()


def test_a_pre_bent_sdm_is_fitted_on_purpose_only():
    data = read_calibration_csv(resources.files("rcmsnake") / "data/sdm_calibration.csv")
    turn = math.radians(25.0)  # the whole SDM turned 25 deg about y: a pre-bent prototype
    c, s = math.cos(turn), math.sin(turn)
    bent = type(data)(cable=data.cable, tip_x=c * data.tip_x + s * data.tip_z,
                      tip_z=-s * data.tip_x + c * data.tip_z)
    with pytest.raises(CalibrationError,
                       match=r"24 deg off the shaft axis \(at most 15 deg\): is the SDM bent"):
        fit_sdm(bent, orders=(6,), n_starts=2)
    fit = fit_sdm(bent, orders=(6,), n_starts=2, allow_bent=True)
    tip = fit.model.tip(0.0)
    assert math.degrees(math.atan2(tip[0], tip[2])) == pytest.approx(24.0, abs=2.0)


def test_a_scenario_refuses_a_calibration_whose_straight_tip_is_off_the_axis(tmp_path):
    doc = json.loads((resources.files("rcmsnake") / "data/sdm_default.json").read_text(encoding="utf-8"))
    # Bernstein polynomials sum to one: adding 30 mm to every coefficient moves x by 30 mm.
    doc["bernstein_coefficients_mm"] = [b + 30.0 for b in doc["bernstein_coefficients_mm"]]
    cal = tmp_path / "shifted.json"
    cal.write_text(json.dumps(doc), encoding="utf-8")
    tip = SDMModel.load(cal).tip(0.0) * 1e3
    assert abs(tip[0]) > 25.0  # the file itself is a valid model
    s = load_scenario().with_overrides(robot={"sdm_calibration": str(cal)})
    with pytest.raises(ScenarioError, match=r"'robot.sdm_calibration' .*shifted.json: the tip at 0 mm of "
                                            r"cable \(the straight SDM\).*off the shaft axis.*"
                                            r"bent_calibration"):
        s.build()
    s.with_overrides(checks={"allow": ["bent_calibration"]}).sdm()


def test_the_straight_tip_rule():
    assert straight_tip_problem(0.0, -0.81, 34.15) == ""  # the shipped calibration: 1.4 deg
    assert "swapped" in straight_tip_problem(0.0, 34.1, -0.8)
    assert "sign of z flipped" in straight_tip_problem(0.0, 0.8, -34.1)
    assert straight_tip_problem(2.0, 34.1, -0.8) == ""  # no straight sample: not judged


# ------------------------------------------------------------------ the Python API
def test_the_api_refuses_lengths_given_in_mm():
    with pytest.raises(InputError, match=r"tool_length = 300 m is implausibly long.*did you mean 0\.3 m\?"):
        CoupledRobot(UR5(), SDMModel.default(), tool_length=300.0)
    CoupledRobot(UR5(), SDMModel.default(), tool_length=0.3)
    with pytest.raises(InputError, match=r"hole origin .* did you mean \[-0\.45, -0\.1, 0\.1\] m\?"):
        HoleFrame([-450.0, -100.0, 100.0], [0.0, 0.0, 1.0])


def test_did_you_mean_tries_metres_then_centimetres():
    assert did_you_mean(0.3, 50.0, 1000.0, "mm") == "did you mean 300 mm?"
    assert did_you_mean(30.0, 50.0, 1000.0, "mm") == "did you mean 300 mm?"
    assert did_you_mean(1e-9, 50.0, 1000.0, "mm") == ""


def test_every_check_is_named_in_the_default_scenario():
    text = (resources.files("rcmsnake") / "scenario/default.toml").read_text(encoding="utf-8")
    for check in PLAUSIBILITY_CHECKS:
        assert check in text


def test_a_given_reference_too_long_to_be_meant_is_refused_before_the_run():
    """A sweep passes its own reference to build_run: it is checked like the scenario's path."""
    from rcmsnake.planning.paths import Reference
    from rcmsnake.simulation.loop import build_run

    s = load_scenario()
    setup = s.build()
    slow = Reference(setup.path_world, 0.005e-3)  # 0.005 mm/s
    with pytest.raises(ScenarioError, match=r"the tip reference takes 2\.049e\+04 s.*\"long_run\""):
        build_run(s, reference=slow, setup=setup)


def test_the_data_plant_refuses_raw_calibration_data_with_swapped_columns(tmp_path):
    rows = _shipped_rows()
    swapped = tmp_path / "swapped.csv"
    body = [rows[0]] + [[r[0], r[2], r[1]] for r in rows[1:]]
    swapped.write_text("\n".join(",".join(r) for r in body) + "\n", encoding="utf-8")
    s = load_scenario().with_overrides(plant={"model": "data", "calibration_csv": str(swapped)})
    with pytest.raises(ScenarioError, match=r"'plant.calibration_csv' .*swapped.csv: .*are the x and z "
                                            r"columns swapped\?"):
        s.build()


def test_scenario_check_refuses_a_calibration_json_off_the_axis(tmp_path, capsys):
    doc = json.loads((resources.files("rcmsnake") / "data/sdm_default.json").read_text(encoding="utf-8"))
    doc["bernstein_coefficients_mm"] = [b + 30.0 for b in doc["bernstein_coefficients_mm"]]
    (tmp_path / "shifted.json").write_text(json.dumps(doc), encoding="utf-8")
    path = scenario_file(tmp_path, '[robot]\nsdm_calibration = "shifted.json"\n')
    rc, _, err = run_cli(["scenario", "--check", str(path)], capsys)
    assert_clean_error(rc, err, "off the shaft axis", "bent_calibration")
