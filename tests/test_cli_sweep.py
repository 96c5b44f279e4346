"""``rcmsnake sweep`` on the command line: its outputs, and one-line refusals (exit 2, no output)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ellipsoid_npz as _ellipsoid_npz

from rcmsnake.cli import main
from rcmsnake.outputs import SWEEP_FILES
from rcmsnake.outputs.feedback import without_feedback
from rcmsnake.planning.paths import read_path_csv, read_path_csv_file
from rcmsnake.simulation.sweep import COVERAGE_KEYS, SWEEP_COLUMNS


@pytest.fixture(scope="module")
def sweep_run(sweep_cli_run):
    base, proc = sweep_cli_run  # rcmsnake sweep LESION --speed 40 --out out (conftest)
    return proc.returncode, base / "out"


def test_simulate_follows_the_sweeps_path_in_the_frame_it_records(sweep_run, tmp_path, capsys):
    """Regression (issue 18): simulate --path read the sweep's world-frame path.csv in the hole
    frame and refused it as out of reach."""
    code, out = sweep_run
    assert code == 0
    sim = tmp_path / "sim"
    rc = main(["simulate", "--path", str(out / "path.csv"), "--speed", "40", "--out", str(sim),
               "--no-plots", "--no-viewer", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    metrics = json.loads((sim / "metrics.json").read_text())
    assert metrics["scenario"]["path"]["frame"] == "auto" and metrics["infeasible_ticks"] == 0


def test_sweep_writes_every_output(sweep_run):
    code, out = sweep_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted((*SWEEP_FILES, "viewer.html"))
    from rcmsnake.viz.viewer import read_viewer_data

    meta, arrays = read_viewer_data(out / "viewer.html")[0]
    assert "lesion" in meta and "coverage" in meta and "lesion_c" in arrays  # the sweep's viewer
    coverage = json.loads((out / "coverage.json").read_text())
    assert list(coverage) == [*COVERAGE_KEYS, "provenance"]
    assert "lesion" in [f["role"] for f in coverage["provenance"]["inputs"]]
    assert coverage["hole_index"] == 0
    assert coverage["cutter_radius_mm"] == 2.0 and coverage["overcut_tolerance_mm"] == 0.5
    assert coverage["achieved_fraction"] >= 0.97 * coverage["reachable_fraction"]
    assert coverage["infeasible_ticks"] == 0
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == SWEEP_COLUMNS
    rows = (out / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rows) == coverage["ticks"]
    phases = [row.split(",")[-2] for row in rows]
    assert set(phases) <= {"cut", "transit"} and phases.count("transit") == coverage["transit_ticks"]
    assert [h["hole_index"] for h in coverage["holes_used"]] == [0]
    assert coverage["achieved_over_cuttable"] >= 0.97
    assert all(set(p) == {"volume_ml", "cuttable_ml", "achieved_ml", "hole_index", "reason"}
               for p in coverage["components"])
    path = read_path_csv(out / "path.csv")  # world frame, mm columns
    assert path.shape[0] > 10
    assert read_path_csv_file(out / "path.csv").frame == "world"  # recorded: # frame = world
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["path_kind"] == "sweep" and metrics["infeasible_ticks"] == 0
    with np.load(out / "lesion.npz") as npz:
        assert set(npz.files) == {"mask", "affine", "frame", "removed_at_s", "reachable", "cuttable", "component",
                                  "segment"}
        # every lesion voxel has its part, numbered as coverage.json's components; none outside
        part = npz["component"]
        assert part.shape == npz["mask"].shape and not part[~npz["mask"]].any()
        assert 1 <= part[npz["mask"]].min() and part.max() == len(coverage["components"])
        for k, comp in enumerate(coverage["components"], start=1):
            vox = float(np.prod(np.linalg.norm(npz["affine"][:3, :3], axis=0))) * 1e-3  # mL
            assert np.count_nonzero(part == k) * vox == pytest.approx(comp["volume_ml"], rel=1e-9)
        assert str(npz["frame"]) == "world"
        mask, removed = npz["mask"], npz["removed_at_s"]
        assert removed.shape == mask.shape and npz["reachable"].dtype == bool
        assert np.count_nonzero(np.isfinite(removed) & mask) / np.count_nonzero(mask) == pytest.approx(
            coverage["achieved_fraction"])
        assert np.nanmax(np.where(np.isfinite(removed), removed, np.nan)) <= coverage["duration_s"] + 1e-9
        np.testing.assert_allclose(np.linalg.norm(npz["affine"][:3, :3], axis=0), 0.5, rtol=1e-9)  # mm


def _refused(capsys, argv, match, out):
    code = main(argv)
    err = without_feedback(capsys.readouterr().err)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rcmsnake: error: "), err
    assert match in lines[0], lines[0]
    assert "Traceback" not in err
    assert not out.exists()


def test_bad_inputs_exit_2_without_output(tmp_path, capsys):
    lesion = _ellipsoid_npz(tmp_path / "lesion.npz")
    out = tmp_path / "out"
    base = ["sweep", str(lesion), "--out", str(out), "--no-plots", "--speed", "40"]
    _refused(capsys, base + ["--hole", "7"], "there is no hole 7", out)
    _refused(capsys, base + ["--hole", "one"], "--hole must be", out)
    _refused(capsys, base + ["--cutter-radius-mm", "nan"], "cutter_radius_mm", out)
    _refused(capsys, base + ["--spacing-mm", "-1"], "spacing_mm", out)
    empty = tmp_path / "empty.npz"
    np.savez(empty, mask=np.zeros((4, 4, 4), dtype=bool), affine=np.eye(4))
    _refused(capsys, ["sweep", str(empty), "--out", str(out), "--no-plots"], "empty", out)
    far = _ellipsoid_npz(tmp_path / "far.npz", centre_mm=(80.0, 0.0, 10.0), semi_mm=(4.0, 4.0, 4.0))
    _refused(capsys, ["sweep", str(far), "--out", str(out), "--no-plots"], "reach", out)
    thin = _ellipsoid_npz(tmp_path / "thin.npz", semi_mm=(6.0, 6.0, 1.0))
    _refused(capsys, ["sweep", str(thin), "--out", str(out), "--no-plots"], "inside the lesion", out)


def test_a_bad_min_hole_gain_is_refused(tmp_path, capsys):
    lesion = _ellipsoid_npz(tmp_path / "lesion.npz")
    out = tmp_path / "out"
    for bad in ("-0.5", "2.0", "nan"):
        scenario = tmp_path / "s.toml"
        scenario.write_text(f"[lesion]\nmin_hole_gain = {bad}\n")
        _refused(capsys, ["sweep", str(lesion), str(scenario), "--out", str(out), "--no-plots"],
                 "min_hole_gain", out)


def test_an_open_mesh_is_refused(tmp_path, capsys):
    trimesh = pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    sphere.apply_translation([0.0, 0.0, 66.0])
    sphere.update_faces(np.arange(1, len(sphere.faces)))
    path = tmp_path / "open.stl"
    path.write_bytes(sphere.export(file_type="stl"))
    out = tmp_path / "out"
    _refused(capsys, ["sweep", str(path), "--out", str(out), "--no-plots"], "not watertight", out)


def test_a_foreign_output_directory_is_refused_before_any_work(tmp_path, capsys):
    lesion = _ellipsoid_npz(tmp_path / "lesion.npz")
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code = main(["sweep", str(lesion), "--out", str(out), "--no-plots"])
    assert code == 2
    assert "did not write" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
