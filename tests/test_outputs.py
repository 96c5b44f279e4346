"""Outputs say where they came from and never destroy what they should not (issue 18, item 5).

Provenance in every output JSON, ``--version``, an input file inside ``--out`` refused, the
replaced run announced, SIGTERM cleaned up like Ctrl-C, ``make_lesion.py --out`` required,
every missing extra named in one message, and the licence and citation files.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import runpy
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_cli import assert_clean_error, run_cli, snapshot

from rcmsnake import extras, provenance
from rcmsnake.planning.paths import lesion_boundary, write_path_csv

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["--speed", "20", "--no-plots", "--no-viewer"]


@pytest.fixture(scope="module")
def short_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20 mm stretch of the lesion boundary (hole frame)."""
    return write_path_csv(tmp_path_factory.mktemp("paths") / "short.csv", lesion_boundary()[:41])


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------- provenance
def test_provenance_records_versions_date_platform_and_input_hashes(tmp_path):
    data = tmp_path / "input.csv"
    data.write_text("x_mm,y_mm,z_mm\n0,0,0\n")
    p = provenance.provenance([("path.file", data), ("missing", tmp_path / "nope.csv")])
    import rcmsnake

    assert p["rcmsnake"] == rcmsnake.__version__
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", p["date_utc"])
    assert p["python"] == ".".join(map(str, sys.version_info[:3]))
    assert p["machine"] and p["platform"]
    assert {"numpy", "scipy", "qpsolvers", "daqp"} <= set(p["dependencies"])
    assert p["dependencies"]["numpy"] == np.__version__
    assert p["inputs"] == [
        {"role": "path.file", "path": str(data.resolve()), "sha256": sha256(data)},
        {"role": "missing", "path": str((tmp_path / "nope.csv").resolve()), "sha256": None},
    ]
    assert p["commit"] is None or re.fullmatch(r"[0-9a-f]{40}", p["commit"])


def test_the_commit_is_read_from_this_checkout_and_its_absence_never_fails(monkeypatch):
    provenance.git_commit.cache_clear()
    try:
        found = provenance.git_commit()
        if (ROOT / ".git").exists() and (ROOT / "src" / "rcmsnake").is_dir():
            head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                                  text=True, check=True).stdout.strip()
            assert found is not None and found[0] == head
        provenance.git_commit.cache_clear()
        monkeypatch.setenv("PATH", "")  # no git to run: no commit, no error
        assert provenance.git_commit() is None
        assert provenance.provenance()["commit"] is None
        assert provenance.version_line() == f"rcmsnake {provenance._version()}"
    finally:
        provenance.git_commit.cache_clear()


def test_version_option_prints_the_version_and_commit(capsys):
    rc, out, err = run_cli(["--version"], capsys)
    assert rc == 0 and err == ""
    assert out.strip() == provenance.version_line()
    assert re.fullmatch(r"rcmsnake \d+\.\d+\.\d+( \(commit [0-9a-f]{12}(, modified)?\))?", out.strip())


def test_metrics_json_records_the_scenario_files_with_their_hashes(short_path, tmp_path, capsys):
    scenario = tmp_path / "sc.toml"
    scenario.write_text(f'schema_version = 1\n[path]\nkind = "csv"\nfile = "{short_path}"\n'
                        "speed_mm_s = 20.0\n")
    out = tmp_path / "res"
    rc, _, err = run_cli(["simulate", str(scenario), "--no-plots", "--no-viewer", "--out", str(out)], capsys)
    assert rc == 0, err
    doc = json.loads((out / "metrics.json").read_text())
    prov = doc["provenance"]
    roles = {f["role"]: f for f in prov["inputs"]}
    assert roles["scenario"]["sha256"] == sha256(scenario)
    assert roles["path.file"] == {"role": "path.file", "path": str(short_path.resolve()),
                                  "sha256": sha256(short_path)}
    shipped = Path(roles["robot.sdm_calibration"]["path"])  # "default": the shipped fit
    assert shipped.name == "sdm_default.json" and roles["robot.sdm_calibration"]["sha256"] == sha256(shipped)
    assert "plant.calibration_csv" not in roles  # the controller's plant reads no raw data
    assert prov["compiled_step"] in (True, False)


def test_the_calibration_json_records_its_data_and_still_loads(tmp_path, capsys):
    from importlib import resources

    from rcmsnake.kinematics.sdm import SDMModel

    data = Path(str(resources.files("rcmsnake") / "data" / "sdm_calibration.csv"))
    out = tmp_path / "sdm.json"
    rc, _, err = run_cli(["fit", str(data), "--out", str(out)], capsys)
    assert rc == 0, err
    prov = json.loads(out.read_text())["provenance"]
    assert prov["inputs"] == [{"role": "calibration data", "path": str(data.resolve()),
                               "sha256": sha256(data)}]
    SDMModel.load(out)  # the reader ignores the provenance


# ----------------------------------------------------------------------------- replacing outputs
def test_an_input_inside_the_output_directory_is_refused(short_path, tmp_path, capsys):
    out = tmp_path / "results"
    rc, _, err = run_cli(["simulate", "--path", str(short_path), *SHORT, "--out", str(out)], capsys)
    assert rc == 0, err
    inside = write_path_csv(out / "trajectory_copy.csv", lesion_boundary()[:41])
    before = snapshot(out)
    # the path file lies in the folder the run would replace (and is not one of its files)
    assert_clean_error(*run_cli(["simulate", "--path", str(inside), *SHORT, "--out", str(out)], capsys),
                       "lies inside the output directory")
    assert snapshot(out) == before


def test_sweep_refuses_a_lesion_inside_its_output_directory(tmp_path, capsys):
    out = tmp_path / "results-sweep"
    out.mkdir()
    lesion = out / "lesion.npz"  # the README's slip: the sweep's own lesion.npz as its input
    np.savez(lesion, mask=np.ones((2, 2, 2), dtype=bool), affine=np.eye(4))
    before = snapshot(out)
    argv = ["sweep", str(lesion), "--no-plots", "--no-viewer", "--out", str(out)]
    assert_clean_error(*run_cli(argv, capsys), f"input file {lesion} lies inside the output directory")
    assert snapshot(out) == before


def test_replacing_an_earlier_run_is_announced(short_path, tmp_path, capsys):
    out = tmp_path / "res"
    rc, _, err = run_cli(["simulate", "--path", str(short_path), *SHORT, "--out", str(out)], capsys)
    assert rc == 0 and "replacing" not in err
    written = max(p.stat().st_mtime for p in out.iterdir())
    rc, _, err = run_cli(["simulate", "--path", str(short_path), *SHORT, "--out", str(out)], capsys)
    assert rc == 0
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(written))
    assert err == f"rcmsnake: replacing {out}/ from a run at {stamp}\n"


def test_sigterm_during_a_run_leaves_nothing_behind(tmp_path):
    """A terminated run is cleaned up like an interrupted one: no .tmp-PID folder, no output."""
    out = tmp_path / "res"
    env = {k: v for k, v in os.environ.items() if k != "RCMSNAKE_FAST"}
    # 0.02 mm/s (--force: below the plausible speeds): ~640 000 ticks, many seconds even on
    # the compiled tick loop (0.5 mm/s ran whole in 0.5 s there: the signal came too late)
    argv = ["simulate", "--speed", "0.02", "--force", "--no-plots", "--no-viewer", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "rcmsnake.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".res.tmp-*")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never started writing"
            time.sleep(0.05)
        time.sleep(0.5)  # well inside the run
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "rcmsnake: terminated"
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no output, no temporary folder


def test_make_lesion_requires_out(capsys):
    example = ROOT / "examples" / "lesion_lobed.stl"
    before = example.read_bytes()
    argv = sys.argv
    try:
        sys.argv = ["make_lesion.py"]
        with pytest.raises(SystemExit) as stop:
            runpy.run_path(str(ROOT / "examples" / "make_lesion.py"), run_name="__main__")
    finally:
        sys.argv = argv
    assert stop.value.code == 2
    assert "the following arguments are required: --out" in capsys.readouterr().err
    assert example.read_bytes() == before


# ----------------------------------------------------------------------------- missing extras
def test_every_missing_extra_is_named_in_one_message(short_path, tmp_path, monkeypatch, capsys):
    absent = {"matplotlib", "trimesh", "collada", "example-robot-data"}
    real = extras._installed
    monkeypatch.setattr(extras, "_installed", lambda dist, module: (module or dist) not in absent
                        and real(dist, module))
    out = tmp_path / "res"
    rc, stdout, err = run_cli(["simulate", "--path", str(short_path), "--speed", "20", "--out", str(out)],
                              capsys)
    assert_clean_error(rc, stdout, err, "missing optional packages")
    for name in ("matplotlib", "trimesh", "pycollada", "example-robot-data", "[plot]", "[viewer]",
                 'pip install "rcmsnake[all]"', "--no-plots", "--no-viewer"):
        assert name in err, name
    assert not out.exists()
    scenario = tmp_path / "mj.toml"
    scenario.write_text('[plant]\narm = "mujoco"\n')
    absent.add("mujoco")
    rc, stdout, err = run_cli(["simulate", str(scenario), "--out", str(out)], capsys)
    assert_clean_error(rc, stdout, err, "matplotlib (figures, extra [plot]); trimesh, pycollada, "
                       "example-robot-data (viewer, extra [viewer]); mujoco (mujoco, extra [mujoco])")
    # fit --plot and reach name theirs the same way
    assert_clean_error(*run_cli(["fit", str(short_path), "--out", str(tmp_path / "c.json"), "--plot",
                                 str(tmp_path / "f.png")], capsys), 'matplotlib (figures, extra [plot]); ')
    argv = ["reach", str(tmp_path / "lesion.stl"), "--out", str(tmp_path / "r")]
    assert_clean_error(*run_cli(argv, capsys),
                       "matplotlib (figures, extra [plot]); trimesh (mesh, extra [mesh])")


def test_the_all_extra_holds_every_optional_part_and_dev_holds_all():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    opt = project["optional-dependencies"]

    def names(reqs):
        return {re.split(r"[<>=\[ ;]", r, maxsplit=1)[0].lower() for r in reqs}

    parts = set().union(*(names(opt[k]) for k in ("plot", "mesh", "sweep", "nifti", "mujoco", "viewer")))
    assert names(opt["all"]) == parts
    assert names(opt["all"]) <= names(opt["dev"])
    assert not names(opt["all"]) & {"pytest", "hypothesis", "pillow"}
    assert {d for part in extras.PARTS.values() for d, _ in part.packages} <= names(opt["all"])


def test_licence_and_citation_files():
    licence = (ROOT / "LICENSE").read_text()
    assert licence.startswith("MIT License") and "the rcmsnake developers" in licence
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
    cff = (ROOT / "CITATION.cff").read_text()
    assert "cff-version: 1.2.0" in cff and f"version: {project['version']}" in cff
    assert "Alambeigi" in cff and "Continuum Manipulator for the Treatment of Pelvis Osteolysis" in cff
