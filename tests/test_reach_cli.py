"""``rcmsnake reach``: outputs, options, clean errors; the shipped lesion example."""

from __future__ import annotations

import hashlib
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh  # the [mesh] extra, part of [dev]
from test_cli import assert_clean_error, run_cli, snapshot

from rcmsnake.outputs import REACH_FILES
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.planning.phantoms import lesion_mesh
from rcmsnake.planning.reach import TipWorkspace
from rcmsnake.scenario.schema import load_scenario

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
HOLE_KEYS = {"index", "rcm_mm", "axis", "workspace_volume_ml", "tip_reachable_fraction", "reachable_fraction",
             "rigid_reachable_fraction", "cuttable_fraction", "arm_reachable", "arm_message"}


@pytest.fixture(scope="module")
def small_lesion(tmp_path_factory) -> Path:
    """A 3 mL lobed lesion 50 mm behind hole 0 (hole frame), partly in the dead zone."""
    path = tmp_path_factory.mktemp("lesions") / "small.stl"
    lesion_mesh("lobed", centre_mm=(2.0, 1.0, 48.0), volume_ml=3.0, seed=5, subdivisions=3).export(str(path))
    return path


@pytest.fixture(scope="module")
def two_holes(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scenarios") / "cup.toml"
    path.write_text(
        "[implant]\nholes = [{rcm_mm = [-430.09, -100.0, 97.55], axis = [0.0744, 0.0014, -0.9972]}]\n"
        "[lesion]\ncutter_radius_mm = 1.5\nvoxel_mm = 1.0\n", encoding="utf-8")
    return path


def _reach(argv, capsys):
    return run_cli(["reach", *argv], capsys)


def test_reach_writes_json_and_figures(small_lesion, two_holes, tmp_path, capsys):
    out = tmp_path / "res"
    rc, stdout, err = _reach([str(small_lesion), str(two_holes), "--out", str(out)], capsys)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == sorted(REACH_FILES)
    for name in REACH_FILES[1:]:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    doc = json.loads((out / "reach.json").read_text())
    assert set(doc) == {"lesion_volume_ml", "voxel_mm", "cutter_radius_mm", "overcut_tolerance_mm", "holes",
                        "ranking", "union", "provenance"}
    lesion_input = next(f for f in doc["provenance"]["inputs"] if f["role"] == "lesion")
    assert lesion_input["sha256"] == hashlib.sha256(small_lesion.read_bytes()).hexdigest()
    assert doc["voxel_mm"] == 1.0 and doc["cutter_radius_mm"] == 1.5  # the scenario's [lesion]
    assert doc["lesion_volume_ml"] == pytest.approx(3.0, rel=0.05)
    assert [h["index"] for h in doc["holes"]] == [0, 1]
    for h in doc["holes"]:
        assert set(h) == HOLE_KEYS and h["arm_reachable"] is True and h["arm_message"] is None
        assert 0 <= h["tip_reachable_fraction"] <= h["reachable_fraction"] <= 1
        assert 0 <= h["cuttable_fraction"] <= h["reachable_fraction"]
        assert h["workspace_volume_ml"] == pytest.approx(467.0, rel=0.01)
    assert doc["holes"][0]["rcm_mm"] == [-450.0, -100.0, 100.0]
    assert sorted(doc["ranking"]) == [0, 1]
    assert doc["ranking"][0] == max((0, 1), key=lambda i: doc["holes"][i]["reachable_fraction"])
    union = [u["reachable_fraction"] for u in doc["union"]]
    assert union == sorted(union) and [u["index"] for u in doc["union"]][0] == doc["ranking"][0]
    assert "cutter reaches" in stdout and "Murphy 2014" in stdout
    assert list(tmp_path.glob(".res*")) == []


def test_options_override_the_scenario(small_lesion, two_holes, tmp_path, capsys):
    out = tmp_path / "res"
    argv = [str(small_lesion), str(two_holes), "--out", str(out), "--no-plots", "--quiet",
            "--cutter-radius-mm", "3", "--voxel-mm", "0.8"]
    rc, stdout, err = _reach(argv, capsys)
    assert rc == 0 and stdout == "", err
    assert sorted(p.name for p in out.iterdir()) == ["reach.json"]
    doc = json.loads((out / "reach.json").read_text())
    assert doc["cutter_radius_mm"] == 3.0 and doc["voxel_mm"] == pytest.approx(0.8)
    # A second run replaces its own outputs.
    rc, _, err = _reach([str(small_lesion), "--out", str(out), "--no-plots", "--quiet"], capsys)
    assert rc == 0, err
    assert len(json.loads((out / "reach.json").read_text())["holes"]) == 1


def test_world_frame_lesion_gives_the_same_fractions(small_lesion, tmp_path, capsys):
    hole = load_scenario().hole()
    mesh = trimesh.load(str(small_lesion))
    mesh.vertices = hole.to_world(mesh.vertices * 1e-3) * 1e3
    world = tmp_path / "world.stl"
    mesh.export(str(world))
    docs = []
    for path, frame in ((small_lesion, "hole"), (world, "world")):
        out = tmp_path / frame
        rc, _, err = _reach([str(path), "--frame", frame, "--out", str(out), "--no-plots", "--quiet"], capsys)
        assert rc == 0, err
        docs.append(json.loads((out / "reach.json").read_text()))
    a, b = docs
    assert a["lesion_volume_ml"] == pytest.approx(b["lesion_volume_ml"], rel=1e-3)
    for key in ("tip_reachable_fraction", "reachable_fraction", "rigid_reachable_fraction"):
        assert a["holes"][0][key] == pytest.approx(b["holes"][0][key], abs=2e-3)


def test_voxel_mask_lesion(small_lesion, tmp_path, capsys):
    from rcmsnake.planning.lesion import write_lesion_npz

    lesion = load_lesion(small_lesion, hole=load_scenario().hole(), voxel=1e-3)
    npz = tmp_path / "mask.npz"
    write_lesion_npz(npz, lesion)
    rc, _, err = _reach([str(npz), "--frame", "world", "--out", str(tmp_path / "r"), "--no-plots"], capsys)
    assert rc == 0, err
    doc = json.loads((tmp_path / "r" / "reach.json").read_text())
    assert doc["lesion_volume_ml"] == pytest.approx(lesion.volume * 1e6)


def test_unreachable_hole_is_reported_and_ranked_last(small_lesion, tmp_path, capsys):
    cup = tmp_path / "cup.toml"
    cup.write_text("[implant]\nholes = [{rcm_mm = [2500.0, 0.0, 0.0], axis = [0.0, 0.0, -1.0]}]\n")
    out = tmp_path / "res"
    rc, stdout, err = _reach([str(small_lesion), str(cup), "--out", str(out)], capsys)
    assert rc == 0, err
    doc = json.loads((out / "reach.json").read_text())
    assert doc["ranking"] == [0, 1]
    far = doc["holes"][1]
    assert far["arm_reachable"] is False and "cannot put the shaft through the RCM" in far["arm_message"]
    assert [u["index"] for u in doc["union"]] == [0]
    assert "NO: hole 1" in stdout


def _bad_meshes(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=8.0)
    sphere.apply_translation([0, 0, 55])
    open_mesh = sphere.copy()
    open_mesh.update_faces(np.arange(1, len(open_mesh.faces)))
    open_mesh.export(str(tmp_path / "open.stl"))
    deep = sphere.copy()
    deep.apply_translation([0, 0, 120])
    deep.export(str(tmp_path / "deep.stl"))
    np.savez(tmp_path / "empty.npz", mask=np.zeros((3, 3, 3), bool), affine=np.eye(4))
    sphere.export(str(tmp_path / "ok.stl"))


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["open.stl"], "open.stl: the lesion mesh is not watertight"),
        (["empty.npz"], "empty.npz: the lesion mask is empty"),
        (["deep.stl"], "deep.stl: the lesion is entirely out of reach of every hole"),
        (["missing.stl"], "missing.stl: lesion file not found"),
        (["ok.stl", "--cutter-radius-mm", "nan"], "'lesion.cutter_radius_mm' must be finite"),
        (["ok.stl", "--cutter-radius-mm", "0"], "'lesion.cutter_radius_mm' must be"),
        (["ok.stl", "--voxel-mm", "nan"], "'lesion.voxel_mm' must be finite"),
        (["ok.stl", "--voxel-mm", "0"], "'lesion.voxel_mm' must be"),
        (["ok.stl", "--voxel-mm", "-1"], "'lesion.voxel_mm' must be"),
        (["ok.stl", "--frame", "world"], "entirely out of reach"),
    ],
)
def test_bad_inputs_are_clean_errors_and_write_nothing(argv, fragment, tmp_path, capsys, monkeypatch):
    _bad_meshes(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    assert_clean_error(*_reach([*argv, "--out", "res"], capsys), fragment)
    assert snapshot(tmp_path) == before


def test_foreign_output_directory_is_refused(small_lesion, tmp_path, capsys):
    out = tmp_path / "res"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert_clean_error(*_reach([str(small_lesion), "--out", str(out)], capsys), "did not write")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_missing_plotting_is_a_clean_error_before_any_work(small_lesion, tmp_path, capsys, monkeypatch):
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    assert_clean_error(*_reach([str(small_lesion), "--out", str(tmp_path / "r")], capsys), "--no-plots")
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------ the shipped example
def test_example_lesion_is_what_the_script_makes(tmp_path):
    made = tmp_path / "lesion.stl"
    sys_argv = sys.argv
    try:
        sys.argv = ["make_lesion.py", "--out", str(made)]
        runpy.run_path(str(EXAMPLES / "make_lesion.py"), run_name="__main__")
    finally:
        sys.argv = sys_argv
    shipped = EXAMPLES / "lesion_lobed.stl"
    assert shipped.stat().st_size < 300_000
    a, b = trimesh.load(str(made)), trimesh.load(str(shipped))
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-4)  # STL stores float32
    assert a.is_watertight and a.volume == pytest.approx(10_000.0, rel=1e-3)


def test_example_lesion_lies_partly_in_the_dead_zone_and_the_cup_is_reachable():
    scenario = load_scenario(EXAMPLES / "cup_3holes.toml")
    assert scenario.hole_count == 3
    lesion = load_lesion(EXAMPLES / "lesion_lobed.stl", hole=scenario.hole(), voxel=1e-3)
    ws = TipWorkspace.from_scenario(scenario)
    assert 0.044 < ws.r0 < 0.046  # nothing reachable closer than ~45 mm to the RCM
    r = np.linalg.norm(scenario.hole().to_hole(lesion.points()), axis=1)
    assert 0.05 < np.mean(r < ws.r0) < 0.5
    for i in range(scenario.hole_count):
        scenario.through_hole(i).build()  # the UR5 reaches every hole of the cup


def test_readme_reach_example_runs(monkeypatch):
    import re

    readme = (EXAMPLES.parent / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Lesions, reach and sweeps"):]
    code = re.findall(r"```python\n(.*?)```", section, re.S)[0]
    monkeypatch.chdir(EXAMPLES.parent)  # the example's relative paths
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    report = namespace["report"]
    assert report.ranking[0] == report.best.index
    assert namespace["ws"].volume * 1e6 == pytest.approx(466.9, abs=0.1)
    # The README's measured table is this very run.
    assert [round(h.reachable_fraction * 100, 1) for h in report.holes] == [91.9, 98.7, 100.0]
