"""Frames and CT (issue 18, finding 4): a frame slip gets a hint, path files record their
frame, and a CT mask in scanner coordinates comes in by a rigid transform and a label."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import assert_clean_error, run_cli

from rcmsnake.errors import DataFileError, InputError, ScenarioError, UnreachableError
from rcmsnake.planning.lesion import load_lesion, read_itk_transform
from rcmsnake.planning.paths import (
    lesion_boundary,
    read_path_csv,
    read_path_csv_file,
    write_path_csv,
)
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.loop import check_reachable

SCENARIO = load_scenario()
HOLE = SCENARIO.hole()
F_RAS_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])  # RAS <-> LPS (its own inverse)



def _rotation(axis: list[float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


# A CT-to-robot registration [mm]: p_world = T p_ct (a scanner far from the robot's origin).
T_CT_TO_WORLD = np.eye(4)
T_CT_TO_WORLD[:3, :3] = _rotation([0.3, -1.0, 0.4], 2.1)
T_CT_TO_WORLD[:3, 3] = [120.0, -340.0, 815.0]


def _box_mask(frame_affine_mm: np.ndarray, labels: dict[int, tuple[slice, slice, slice]] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """A 12 x 12 x 10 voxel mask of 1 mm voxels around 60 mm past the RCM, in hole frame mm
    mapped by ``frame_affine_mm`` (hole-frame mm -> the file's coordinates)."""
    grid = np.eye(4)
    grid[:3, 3] = [-6.0, -6.0, 55.0]  # voxel (0, 0, 0) in the hole frame [mm]
    mask = np.zeros((12, 12, 10), dtype=np.uint8)
    if labels is None:
        mask[2:10, 2:10, 2:8] = 1
    else:
        for value, where in labels.items():
            mask[where] = value
    return mask, frame_affine_mm @ grid


def _hole_mm() -> np.ndarray:
    """Hole frame [mm] -> world [mm]."""
    m = HOLE.matrix.copy()
    m[:3, 3] *= 1e3
    return m


def _world_points(lesion) -> np.ndarray:
    return np.asarray(lesion.points())


# ------------------------------------------------------------------ path files record their frame
def test_a_path_file_records_its_frame_and_old_files_keep_none(tmp_path):
    pts = lesion_boundary()[:30]
    new = write_path_csv(tmp_path / "world.csv", HOLE.to_world(pts), frame="world")
    assert new.read_text(encoding="utf-8").startswith("# frame = world\nx_mm,y_mm,z_mm\n")
    got = read_path_csv_file(new)
    assert got.frame == "world"
    np.testing.assert_allclose(got.points, HOLE.to_world(pts), atol=1e-9)
    colon = tmp_path / "colon.csv"
    colon.write_text("# written by hand\n# Frame: World\nx_mm,y_mm,z_mm\n1,2,60\n# a comment\n3,4,61\n",
                     encoding="utf-8")
    assert read_path_csv_file(colon).frame == "world" and read_path_csv_file(colon).lines == [4, 6]
    old = write_path_csv(tmp_path / "old.csv", pts)
    assert read_path_csv_file(old).frame is None
    np.testing.assert_allclose(read_path_csv(old), pts, atol=1e-9)  # comments change nothing else


@pytest.mark.parametrize("text, fragment", [
    ("# frame = moon\nx_mm,y_mm,z_mm\n1,2,60\n", "unknown frame 'moon'"),
    ("# frame = hole\n# frame = world\nx_mm,y_mm,z_mm\n1,2,60\n", "a second frame record"),
])
def test_a_bad_frame_record_is_refused_naming_the_line(tmp_path, text, fragment):
    f = tmp_path / "p.csv"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(DataFileError, match=rf"p.csv: line \d: {fragment}"):
        read_path_csv_file(f)
    with pytest.raises(InputError, match="path frame"):
        write_path_csv(tmp_path / "q.csv", lesion_boundary(), frame="base")


def test_the_scenario_takes_the_recorded_frame_and_refuses_a_contradiction(tmp_path):
    pts = lesion_boundary()[:30]
    f = write_path_csv(tmp_path / "world.csv", HOLE.to_world(pts), frame="world")
    s = SCENARIO.with_overrides(path={"kind": "csv", "file": str(f)})
    setup = s.build()
    assert setup.path_frame == "world"
    np.testing.assert_allclose(setup.path_world, HOLE.to_world(pts), atol=1e-9)
    check_reachable(s, setup)
    with pytest.raises(ScenarioError, match=r"records frame 'world' .* path.frame = 'hole' was asked"):
        s.with_overrides(path={"frame": "hole"}).build()


def test_simulate_refuses_a_path_frame_that_contradicts_the_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = write_path_csv(tmp_path / "world.csv", HOLE.to_world(lesion_boundary()[:30]), frame="world")
    rc, _, err = run_cli(["simulate", "--path", str(f), "--path-frame", "hole", "--out", "out",
                          "--no-plots", "--no-viewer"], capsys)
    assert_clean_error(rc, err, "records frame 'world'", "--path-frame hole")
    assert not (tmp_path / "out").exists()


def test_simulate_reads_a_world_frame_path_from_its_record(tmp_path, capsys):
    f = write_path_csv(tmp_path / "world.csv", HOLE.to_world(lesion_boundary()[:41]), frame="world")
    rc, out, err = run_cli(["simulate", "--path", str(f), "--out", str(tmp_path / "out"), "--no-plots",
                            "--no-viewer"], capsys)
    assert rc == 0, err
    assert "outputs written to" in out


# ------------------------------------------------------------------ frame slips get a hint
@pytest.mark.parametrize("written, read, other", [("world", "hole", "world"), ("hole", "world", "hole")])
def test_a_path_out_of_reach_in_one_frame_suggests_the_other(tmp_path, written, read, other):
    pts = lesion_boundary()[:60]
    f = write_path_csv(tmp_path / "p.csv", HOLE.to_world(pts) if written == "world" else pts)
    s = SCENARIO.with_overrides(path={"kind": "csv", "file": str(f), "frame": read})
    with pytest.raises(UnreachableError, match=rf"60 of 60 points are out of reach; in the {other} frame it "
                                               rf"would fit: did you mean `--path-frame {other}`\?"):
        check_reachable(s, s.build())


def test_a_path_partly_out_of_reach_gets_no_frame_hint(tmp_path):
    pts = lesion_boundary()[:60].copy()
    pts[10] = [0.0, 0.0, 0.2]  # one point 200 mm deep
    s = SCENARIO.with_overrides(path={"kind": "csv", "file": str(write_path_csv(tmp_path / "p.csv", pts))})
    with pytest.raises(UnreachableError, match=r"1 of 60 points are out of reach$"):
        check_reachable(s, s.build())


def test_a_world_path_behind_the_rcm_suggests_a_flipped_hole_axis(tmp_path):
    f = write_path_csv(tmp_path / "world.csv", HOLE.to_world(lesion_boundary()[:60]), frame="world")
    axis = [-a for a in SCENARIO.data["hole"]["axis"]]
    # The arm folds below its base with this axis: allowed here, to reach the path check.
    s = SCENARIO.with_overrides(path={"kind": "csv", "file": str(f)}, hole={"axis": axis},
                                checks={"allow": ["below_base"]})
    with pytest.raises(UnreachableError, match=r"behind the RCM along the hole axis .*is the axis' sign "
                                               r"flipped\? did you mean axis = "
                                               r"\[-0\.1961, 0\.0, -0\.9806\]\?"):
        check_reachable(s, s.build())


@pytest.mark.parametrize("written, read", [("world", "hole"), ("hole", "world")])
def test_reach_suggests_the_other_frame_for_a_lesion_out_of_reach(tmp_path, capsys, monkeypatch,
                                                                   written, read):
    monkeypatch.chdir(tmp_path)
    mask, affine = _box_mask(_hole_mm() if written == "world" else np.eye(4))
    np.savez(tmp_path / "lesion.npz", mask=mask, affine=affine)
    rc, _, err = run_cli(["reach", "lesion.npz", "--frame", read, "--out", "out", "--no-plots"], capsys)
    assert_clean_error(rc, err, "entirely out of reach", f"did you mean `--frame {written}`?")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lesion.npz"]


# ------------------------------------------------------------------ CT -> robot transforms
def test_to_world_brings_a_ct_mask_onto_the_world_lesion(tmp_path):
    mask, world_affine = _box_mask(_hole_mm())
    np.savez(tmp_path / "world.npz", mask=mask, affine=world_affine)
    np.savez(tmp_path / "ct.npz", mask=mask, affine=np.linalg.inv(T_CT_TO_WORLD) @ world_affine)
    expected = _world_points(load_lesion(tmp_path / "world.npz", frame="world", hole=HOLE))
    got = load_lesion(tmp_path / "ct.npz", hole=HOLE, to_world=T_CT_TO_WORLD.tolist())
    np.testing.assert_allclose(_world_points(got), expected, atol=1e-9)
    assert got.frame is None  # a transformed lesion gets no frame hint
    with pytest.raises(InputError, match="use frame 'world'"):
        load_lesion(tmp_path / "ct.npz", hole=HOLE, frame="hole", to_world=T_CT_TO_WORLD)


def _write_tfm(path: Path, fixed_to_moving: np.ndarray, centre=(0.0, 0.0, 0.0),
               kind="AffineTransform_double_3_3"):
    """An ITK text transform file of ``fixed_to_moving`` [mm], with rotation centre ``centre``."""
    m, offset, c = fixed_to_moving[:3, :3], fixed_to_moving[:3, 3], np.asarray(centre)
    t = offset - c + m @ c  # ITK: p' = M (p - c) + c + t
    numbers = " ".join(f"{v:.17g}" for v in [*m.reshape(-1), *t])
    path.write_text("#Insight Transform File V1.0\n#Transform 0\n"
                    f"Transform: {kind}\nParameters: {numbers}\n"
                    f"FixedParameters: {' '.join(f'{v:g}' for v in c)}\n", encoding="utf-8")
    return path


def test_an_itk_registration_brings_npz_and_nifti_masks_onto_the_world_lesion(tmp_path):
    mask, world_affine = _box_mask(_hole_mm())
    expected = (world_affine @ np.array([[2, 2, 2, 1], [9, 9, 7, 1]], dtype=float).T).T[:, :3] * 1e-3
    # The registration maps the robot (fixed) to the CT (moving), LPS: p_ct = A p_world.
    a = np.linalg.inv(T_CT_TO_WORLD)
    tfm = _write_tfm(tmp_path / "reg.tfm", a, centre=(10.0, -20.0, 30.0))
    np.testing.assert_allclose(read_itk_transform(tfm), a, atol=1e-9)
    np.savez(tmp_path / "ct.npz", mask=mask, affine=a @ world_affine)  # an npz is taken as LPS
    got = load_lesion(tmp_path / "ct.npz", hole=HOLE, transform=tfm)
    idx = np.array([[2, 2, 2], [9, 9, 7]])
    np.testing.assert_allclose(got.index_to_world(idx), expected, atol=1e-9)
    nibabel = pytest.importorskip("nibabel")  # in [dev]
    # A NIfTI file stores RAS; ITK (and rcmsnake) turn it to LPS before the transform.
    img = nibabel.Nifti1Image(mask.astype(np.uint8), F_RAS_LPS @ a @ world_affine)
    nibabel.save(img, tmp_path / "ct.nii.gz")
    got = load_lesion(tmp_path / "ct.nii.gz", hole=HOLE, transform=tfm)
    # NIfTI stores its affine in float32: ~5e-5 mm at coordinates of 800 mm.
    np.testing.assert_allclose(got.index_to_world(idx), expected, atol=1e-7)
    assert got.voxel_count == int(mask.sum())


def test_reach_runs_on_a_ct_mask_with_transform_and_label(tmp_path, capsys):
    labels = {1: (slice(0, 3), slice(0, 3), slice(0, 3)), 4: (slice(2, 10), slice(2, 10), slice(2, 8))}
    mask, world_affine = _box_mask(_hole_mm(), labels)
    a = np.linalg.inv(T_CT_TO_WORLD)
    np.savez(tmp_path / "ct.npz", mask=mask, affine=a @ world_affine)
    tfm = _write_tfm(tmp_path / "reg.tfm", a)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["reach", str(tmp_path / "ct.npz"), "--transform", str(tfm), "--label", "4",
                               "--out", str(out), "--no-plots"], capsys)
    assert rc == 0, err
    assert (out / "reach.json").is_file()
    assert f"{8 * 8 * 6} voxels" in stdout


# Files written by SimpleITK 2.5.8 (ITK 5.4) with sitk.WriteTransform, and the points its
# TransformPoint gave for (100, -50, 20) and (-30, 40, 700): ITK's own conventions.
_SITK_FILES = {
    "euler": ("Transform: Euler3DTransform_double_3_3\nParameters: 0.3 -0.5 1.1 5 7 -9\n"
              "FixedParameters: 10 -20 30 0\n",
              [(87.59553785373028, 44.054770675833126, 44.97167134047405),
               (-47.903224429875934, -380.7996495577423, 582.1297551739051)]),
    "euler_zyx": ("Transform: Euler3DTransform_double_3_3\nParameters: 0.3 -0.5 1.1 5 7 -9\n"
                  "FixedParameters: 10 -20 30 1\n",
                  [(77.74000560025073, 53.599912845685296, 47.98413063686931),
                   (-18.5994386052287, -389.1549273354352, 579.1026324670821)]),
    "versor": ("Transform: VersorRigid3DTransform_double_3_3\nParameters: 0.1 -0.2 0.3 1 2 3\n"
               "FixedParameters: 4 5 6\n",
               [(104.48971467765823, 8.299429355316448, 59.36971467765823),
                (-256.83024827550173, -194.5560064482916, 621.2394117929729)]),
    "composite_affine": ("Transform: CompositeTransform_double_3_3\n#Transform 1\n"
                         "Transform: AffineTransform_double_3_3\nParameters: 0.9241831858532453 "
                         "0.3816559020950483 0.014973689664239037 -0.3692046980194052 0.90270109637546 "
                         "-0.22094936425104827 -0.09784339500725571 0.19866933079506122 0.975170327201816 "
                         "11 -12 13\nFixedParameters: 1 2 3\n",
                         [(83.90258121482083, -97.24786130771285, 12.560594255369374),
                          (8.28990721413584, -118.25371958211159, 706.2762978751031)]),
}


@pytest.mark.parametrize("name", list(_SITK_FILES))
def test_itk_files_map_points_as_itk_does(tmp_path, name):
    text, expected = _SITK_FILES[name]
    f = tmp_path / f"{name}.tfm"
    f.write_text("#Insight Transform File V1.0\n#Transform 0\n" + text, encoding="utf-8")
    m = read_itk_transform(f)
    pts = np.array([(100.0, -50.0, 20.0), (-30.0, 40.0, 700.0)])
    np.testing.assert_allclose(pts @ m[:3, :3].T + m[:3, 3], expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("matrix, fragment", [
    (np.diag([1.01, 1.0, 1.0, 1.0]), "is not rigid"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "is a reflection"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "the bottom row must be [0, 0, 0, 1]"),
    ([[1, 0, 0, math.nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "must be finite"),
    ([[1, 0, 0], [0, 1, 0], [0, 0, 1]], "must be a 4x4 matrix"),
])
def test_a_bad_to_world_is_refused_by_the_scenario_in_one_line(tmp_path, capsys, monkeypatch, matrix,
                                                               fragment):
    monkeypatch.chdir(tmp_path)
    rows = np.asarray(matrix, dtype=float).tolist()
    text = "[lesion]\nframe = \"world\"\nto_world = " + str(rows) + "\n"
    (tmp_path / "s.toml").write_text(text, encoding="utf-8")
    mask, affine = _box_mask(_hole_mm())
    np.savez(tmp_path / "lesion.npz", mask=mask, affine=affine)
    rc, _, err = run_cli(["reach", "lesion.npz", "s.toml", "--out", "out", "--no-plots"], capsys)
    assert_clean_error(rc, err, "'lesion.to_world'", fragment)
    assert not (tmp_path / "out").exists()


def test_to_world_needs_the_world_frame():
    with pytest.raises(ScenarioError, match=r"set lesion.frame = \"world\""):
        SCENARIO.with_overrides(lesion={"to_world": np.eye(4).tolist()})
    SCENARIO.with_overrides(lesion={"to_world": T_CT_TO_WORLD.tolist(), "frame": "world"})


@pytest.mark.parametrize("text, fragment", [
    ("Transform: AffineTransform_double_3_3\nParameters: 1 0 0 0 1 0 0 0 1 0 0\nFixedParameters: 0 0 0\n",
     "Parameters must hold 12 numbers"),
    ("Transform: BSplineTransform_double_3_3\nParameters: 1 2 3\n", "is not a 3-D rigid or affine transform"),
    ("Transform: VersorRigid3DTransform_double_3_3\nParameters: 0.9 0.5 0 0 0 0\n", "longer than 1"),
    ("Transform: AffineTransform_double_3_3\nParameters: 1 0 0 0 1 0 0 0 1 0 0 0\n"
     "Transform: AffineTransform_double_3_3\nParameters: 1 0 0 0 1 0 0 0 1 0 0 0\n", "found 2"),
    ("Transform: AffineTransform_double_3_3\nParameters: 2 0 0 0 2 0 0 0 2 0 0 0\n", "is not rigid"),
    ("Transform: AffineTransform_double_3_3\nParameters: 1 0 0 0 1 0 0 0 1 0 nan 0\n", "NaN or inf"),
    ("Transform: AffineTransform_double_3_3\nParameters: 1 0 0 0 1 x 0 0 1 0 0 0\n", "not a list of numbers"),
])
def test_a_bad_transform_file_is_refused_in_one_line(tmp_path, capsys, monkeypatch, text, fragment):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "t.tfm").write_text(text, encoding="utf-8")
    mask, affine = _box_mask(np.linalg.inv(T_CT_TO_WORLD) @ _hole_mm())
    np.savez(tmp_path / "ct.npz", mask=mask, affine=affine)
    rc, _, err = run_cli(["reach", "ct.npz", "--transform", "t.tfm", "--out", "out", "--no-plots"], capsys)
    assert_clean_error(rc, err, "t.tfm", fragment)
    assert not (tmp_path / "out").exists()


def test_transform_and_the_hole_frame_contradict(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tfm = _write_tfm(tmp_path / "reg.tfm", np.eye(4))
    mask, affine = _box_mask(_hole_mm())
    np.savez(tmp_path / "ct.npz", mask=mask, affine=affine)
    rc, _, err = run_cli(["reach", "ct.npz", "--transform", str(tfm), "--frame", "hole", "--out", "out",
                          "--no-plots"], capsys)
    assert_clean_error(rc, err, "frame 'world'")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ label maps
def test_a_label_is_picked_from_a_label_map(tmp_path):
    labels = {1: (slice(0, 2), slice(0, 2), slice(0, 2)), 2: (slice(3, 9), slice(3, 9), slice(3, 7)),
              5: (slice(10, 12), slice(10, 12), slice(8, 10))}
    mask, affine = _box_mask(np.eye(4), labels)
    np.savez(tmp_path / "labels.npz", mask=mask.astype(np.int16), affine=affine)
    lesion = load_lesion(tmp_path / "labels.npz", hole=HOLE, label=2)
    assert lesion.voxel_count == 6 * 6 * 4
    with pytest.raises(DataFileError, match=r"label 3 is not in 'mask' \(labels present: \[1, 2, 5\]\)"):
        load_lesion(tmp_path / "labels.npz", hole=HOLE, label=3)
    with pytest.raises(DataFileError, match=r"a label map\? pick one label with --label N"):
        load_lesion(tmp_path / "labels.npz", hole=HOLE)
    with pytest.raises(InputError, match="lesion label"):
        load_lesion(tmp_path / "labels.npz", hole=HOLE, label=-1)


def test_a_missing_label_is_refused_on_the_command_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mask, affine = _box_mask(np.eye(4))
    np.savez(tmp_path / "m.npz", mask=mask, affine=affine)
    rc, _, err = run_cli(["sweep", "m.npz", "--label", "7", "--out", "out", "--no-plots", "--no-viewer"],
                         capsys)
    assert_clean_error(rc, err, "label 7 is not in 'mask' (labels present: [1])")
    assert not (tmp_path / "out").exists()


def test_a_mesh_has_no_labels(tmp_path):
    trimesh = pytest.importorskip("trimesh")  # in [dev]
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    sphere.apply_translation([0.0, 0.0, 60.0])
    sphere.export(tmp_path / "s.stl")
    with pytest.raises(DataFileError, match="a mesh has no labels"):
        load_lesion(tmp_path / "s.stl", hole=HOLE, label=1)
    # A mesh in CT coordinates comes in by to_world like a mask.
    ct = sphere.copy()
    ct.apply_transform(np.linalg.inv(T_CT_TO_WORLD) @ _hole_mm())
    ct.export(tmp_path / "ct.stl")
    direct = load_lesion(tmp_path / "s.stl", hole=HOLE)
    moved = load_lesion(tmp_path / "ct.stl", hole=HOLE, to_world=T_CT_TO_WORLD)
    assert moved.voxel_count == pytest.approx(direct.voxel_count, rel=0.02)
    np.testing.assert_allclose(moved.points().mean(axis=0), direct.points().mean(axis=0), atol=5e-5)


def test_simulate_hints_at_the_frame_of_a_world_path_without_a_record(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_path_csv(tmp_path / "world.csv", HOLE.to_world(lesion_boundary()[:30]))  # no record
    rc, _, err = run_cli(["simulate", "--path", "world.csv", "--out", "out", "--no-plots", "--no-viewer"],
                         capsys)
    assert_clean_error(rc, err, "30 of 30 points are out of reach", "did you mean `--path-frame world`?")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world.csv"]


def test_simulate_hints_at_a_hole_axis_pointing_out_of_the_body(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_path_csv(tmp_path / "world.csv", HOLE.to_world(lesion_boundary()[:30]), frame="world")
    (tmp_path / "s.toml").write_text("[hole]\naxis = [0.2, 0.0, 1.0]\n[checks]\nallow = [\"below_base\"]\n",
                                     encoding="utf-8")
    rc, _, err = run_cli(["simulate", "s.toml", "--path", "world.csv", "--out", "out", "--no-plots",
                          "--no-viewer"], capsys)
    assert_clean_error(rc, err, "is the axis' sign flipped? did you mean axis = [-0.1961, 0.0, -0.9806]?")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml", "world.csv"]
