"""The interactive viewer: page data rebuilt with rcmsnake's kinematics, and the page in a real browser.

The browser tests load the page in headless Chromium (SwiftShader) with every network request
blocked (host resolver maps every name to nothing, the proxy points at a closed loopback
port) and read the page's own self-check from the DOM. That no request was made is shown
three ways: the page's Content-Security-Policy (``default-src 'none'``) reports zero
violations, and Chromium's net log holds no request started by the page; two negative
controls show each detector does fire on a page that does make a request.

Without Chromium the browser tests are skipped, saying so (CI installs Debian's chromium).
three.js comes from the user cache (``python -m rcmsnake.viz.jsassets`` fills it; CI does);
the tests never fetch it.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from shared_helpers import needs_three

import rcmsnake
from rcmsnake.cli import main
from rcmsnake.errors import DataFileError, RcmSnakeError
from rcmsnake.kinematics.arm import UR3, UR5, UR10
from rcmsnake.viz import browser, meshes
from rcmsnake.viz.jsassets import three_sources
from rcmsnake.viz.viewer import MAX_FRAMES, _voxel_surface, read_viewer_data, write_viewer

needs_chromium = pytest.mark.skipif(
    browser.find_chromium() is None, reason="no Chromium on this machine (CI installs Debian's chromium): "
                             "the in-browser viewer checks did not run")
SCREEN = (1000, 700)


@pytest.fixture(autouse=True)
def _no_fetch(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tests never run npm: three.js must already be cached."""
    monkeypatch.setenv("RCMSNAKE_NO_FETCH", "1")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short default-scenario run (lesion path at 40 mm/s)."""
    out = tmp_path_factory.mktemp("viewer") / "run"
    scenario = rcmsnake.load_scenario().with_overrides(path={"speed_mm_s": 40.0})
    rcmsnake.simulate(scenario, out_dir=out, plots=False)
    return out


@pytest.fixture(scope="module")
def page(run_dir: Path) -> Path:
    return write_viewer(run_dir)


def _trajectory(run_dir: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(run_dir / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    return {name: data[name] for name in data.dtype.names}


def _copy_run(run_dir: Path, dest: Path) -> Path:
    dest.mkdir(parents=True)
    for name in ("trajectory.csv", "metrics.json"):
        shutil.copy(run_dir / name, dest / name)
    return dest


# ----------------------------------------------------------------------------- page data
@needs_three
def test_page_is_one_offline_file(page: Path) -> None:
    html = page.read_text(encoding="utf-8")
    assert page.stat().st_size < 10e6
    csp = re.search(r'<meta http-equiv="Content-Security-Policy" content="([^"]+)"', html)
    assert csp is not None and "default-src 'none'" in csp.group(1)
    outside = re.sub(r'<script type="application/octet-stream" id="payload">.*?</script>', "", html,
                     flags=re.S)
    # Nothing outside the embedded data refers to another file or address.
    assert not re.search(r"\b(src|href)\s*=", outside)
    assert not re.search(r"https?://|//cdn|\bimport\s*\(\s*['\"]http", outside)
    assert "three.js " + three_sources().version in outside and "MIT License" in outside
    assert "BSD" in outside  # the mesh licence is stated


@needs_three
def test_frames_rebuilt_with_rcmsnake_kinematics(run_dir: Path, page: Path) -> None:
    (meta, arrays), (_, js) = read_viewer_data(page)
    traj = _trajectory(run_dir)
    n = traj["t_s"].shape[0]
    assert meta["ticks"] == n and meta["frames"] == min(n, MAX_FRAMES)
    assert meta["arm"] == "UR5" and "example-robot-data" in meta["mesh_source"]
    robot = rcmsnake.load_scenario().robot()
    t = arrays["frame_read"][:, 0]
    rng = np.random.default_rng(3)
    for f in rng.choice(meta["frames"], 5, replace=False):
        k = int(np.argmin(np.abs(traj["t_s"] - t[f])))
        q = [traj[f"q{i}_rad"][k] for i in range(1, 7)]
        expect = robot.arm.frames(q)[:, :3, :].reshape(7, 12)
        np.testing.assert_allclose(arrays["frame_dh"][f], expect, atol=2e-6)
        tip = np.array([traj[f"tip_{a}_mm"][k] for a in "xyz"]) * 1e-3
        body = arrays["frame_sdm"][f]
        np.testing.assert_allclose(body[-1], tip, atol=1e-6)  # the SDM ends at the logged tip
        state = robot.state(np.append(q, traj["cable_mm"][k] * 1e-3))
        np.testing.assert_allclose(body[0], state.snake_base, atol=1e-6)  # and starts at the base
    # The rebuilt model tip matches the logged tip (controller plant, CSV rounding only).
    assert meta["model_tip_gap_mm"] < 1e-3
    assert set(js) == {"core", "module", "orbit"}


@pytest.mark.parametrize("make_arm", [UR5, UR3, UR10])
def test_urdf_meshes_sit_on_the_dh_frames(make_arm) -> None:
    """URDF base_link = D-H base turned by pi about z, joint angles equal: the URDF tool0
    frame (flange) lands on rcmsnake's flange at random configurations."""
    arm = make_arm()
    root, _ = meshes.ur_description()
    urdf = meshes._read_urdf(root / "urdf" / meshes._URDF[arm.name], root.parent)
    offsets = meshes.link_offsets(arm, urdf)
    rz_pi = np.diag([-1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(offsets[0], rz_pi, atol=1e-12)
    # URDF wrist_3_link -> tool0: xyz (0, d6, 0), rpy (-pi/2, 0, 0)
    tool0 = np.array([[1.0, 0, 0, 0], [0, 0, 1, arm.d[5]], [0, -1, 0, 0], [0, 0, 0, 1]])
    rng = np.random.default_rng(7)
    for _ in range(4):
        q = rng.uniform(-np.pi, np.pi, 6)
        urdf_flange = meshes._urdf_link_poses(urdf, q)[6] @ tool0
        np.testing.assert_allclose(urdf_flange, arm.fk(q), atol=1e-9)


def test_urdf_that_does_not_fit_is_refused() -> None:
    root, _ = meshes.ur_description()
    urdf = meshes._read_urdf(root / "urdf" / "ur5_robot.urdf", root.parent)
    with pytest.raises(meshes.MeshSetError, match="does not fit"):
        meshes.link_offsets(UR10(), urdf)


@needs_three
def test_ur5e_gets_labelled_schematic_links(run_dir: Path, tmp_path: Path) -> None:
    d = _copy_run(run_dir, tmp_path / "ur5e")
    metrics = json.loads((d / "metrics.json").read_text())
    metrics["scenario"]["robot"]["arm"] = "UR5e"
    (d / "metrics.json").write_text(json.dumps(metrics))
    (meta, _), _ = read_viewer_data(write_viewer(d))
    assert meta["arm"] == "UR5e" and meta["links"] == []
    assert "schematic" in meta["mesh_source"] and "UR5e" in meta["mesh_source"]


@needs_three
def test_every_hole_of_the_cup(run_dir: Path, tmp_path: Path) -> None:
    d = _copy_run(run_dir, tmp_path / "cup")
    metrics = json.loads((d / "metrics.json").read_text())
    extra = [{"rcm_mm": [-430.0, -120.0, 104.0], "axis": [0.0, 0.0, -2.0], "radius_mm": 3.25},
             {"rcm_mm": [-470.0, -80.0, 104.0], "axis": [-0.3, 0.2, -1.0]}]  # radius: default 5 mm
    metrics["scenario"]["implant"] = {"holes": extra}
    (d / "metrics.json").write_text(json.dumps(metrics))
    (meta, _), _ = read_viewer_data(write_viewer(d))
    holes = meta["holes"]
    assert len(holes) == 3
    np.testing.assert_allclose(holes[1]["rcm"], np.array(extra[0]["rcm_mm"]) * 1e-3)
    np.testing.assert_allclose(holes[1]["axis"], [0.0, 0.0, -1.0])
    assert holes[1]["radius"] == pytest.approx(3.25e-3) and holes[2]["radius"] == pytest.approx(5e-3)


def _single_voxel_faces(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners, tris = _voxel_surface(mask)
    return corners.astype(float), tris


def test_voxel_surface_is_closed_and_faces_outward() -> None:
    mask = np.zeros((3, 4, 2), bool)
    mask[1, 1, 0] = mask[1, 2, 0] = mask[2, 2, 1] = True  # two touching voxels and one by an edge
    corners, tris = _single_voxel_faces(mask)
    # Faces: 2 touching voxels share one face (10 outer faces) + 6 for the third voxel.
    assert tris.shape[0] == 2 * 16
    tri = corners[tris]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(axis=1)
    # The voxel each face belongs to: the one whose centre (index + 0.5 in corner units)
    # lies half a voxel behind the face.
    unit = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    inside = np.floor(centre - 0.5 * unit).astype(int)
    outside = np.floor(centre + 0.5 * unit).astype(int)
    padded = np.pad(mask, 1)
    assert np.all(padded[tuple((inside + 1).T)])  # behind the face: a lesion voxel
    assert not np.any(padded[tuple((outside + 1).T)])  # in front: not


def _lesion_dir(run_dir: Path, tmp_path: Path) -> tuple[Path, np.ndarray]:
    d = _copy_run(run_dir, tmp_path / "sweep")
    traj = _trajectory(run_dir)
    tip = np.column_stack([traj[f"tip_{a}_mm"] for a in "xyz"])
    n, h = 24, 1.0
    affine = np.eye(4)
    affine[:3, :3] *= h
    affine[:3, 3] = tip.mean(axis=0) - h * (n - 1) / 2
    idx = np.indices((n, n, n)).reshape(3, -1).T
    world = idx * h + affine[:3, 3]
    mask = np.linalg.norm((world - tip.mean(axis=0)) / [12.0, 10.0, 8.0], axis=1) <= 1.0
    nearest = np.argmin(np.linalg.norm(world[:, None, :] - tip[None, ::10, :], axis=2), axis=1) * 10
    close = np.linalg.norm(world - tip[nearest], axis=1) < 2.5
    removed = np.where(mask & close, traj["t_s"][nearest], np.inf)
    reachable = world[:, 0] < tip.mean(axis=0)[0] + 6.0
    np.savez(d / "lesion.npz", mask=mask.reshape(n, n, n), affine=affine,
             removed_at_s=removed.reshape(n, n, n), reachable=reachable.reshape(n, n, n))
    (d / "coverage.json").write_text(json.dumps({"removed_fraction": 0.25, "note": "synthetic"}))
    return d, removed[mask]


@needs_three
def test_lesion_removed_in_time_order(run_dir: Path, tmp_path: Path) -> None:
    d, removed = _lesion_dir(run_dir, tmp_path)
    (meta, arrays), _ = read_viewer_data(write_viewer(d))
    les = meta["lesion"]
    finite = np.sort(removed[np.isfinite(removed)])
    assert les["removed"]["count"] == finite.shape[0] > 0
    np.testing.assert_allclose(arrays["removed_t"], finite.astype(np.float32))
    assert les["voxels"] == removed.shape[0] and les["unreachable"]["voxels"] > 0
    assert dict(meta["coverage"]) == {"removed_fraction": 0.25, "note": "synthetic"}


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("breakage, fragment", [
    ("no_dir", "no such directory"),
    ("no_trajectory", "no trajectory.csv"),
    ("no_scenario", "has no 'scenario'"),
    ("bad_row", "line 5"),
    ("missing_column", "missing column(s) cable_mm"),
    ("bad_lesion", "'reachable' must be a bool array"),
    ("bad_hole", "implant.holes[0].radius_mm"),
])
@needs_three
def test_bad_results_directory_is_one_clean_error(run_dir: Path, tmp_path: Path, breakage: str,
                                                  fragment: str) -> None:
    d = tmp_path / "r"
    if breakage != "no_dir":
        _copy_run(run_dir, d)
    if breakage == "no_trajectory":
        (d / "trajectory.csv").unlink()
    elif breakage == "no_scenario":
        m = json.loads((d / "metrics.json").read_text())
        del m["scenario"]
        (d / "metrics.json").write_text(json.dumps(m))
    elif breakage == "bad_row":
        lines = (d / "trajectory.csv").read_text().splitlines()
        lines[4] = lines[4].replace(",", ",x", 1)
        (d / "trajectory.csv").write_text("\n".join(lines) + "\n")
    elif breakage == "missing_column":
        text = (d / "trajectory.csv").read_text()
        (d / "trajectory.csv").write_text(text.replace("cable_mm", "cable_m", 1))
    elif breakage == "bad_lesion":
        m = np.zeros((2, 2, 2), bool)
        np.savez(d / "lesion.npz", mask=m, affine=np.eye(4), removed_at_s=np.full(m.shape, np.inf),
                 reachable=np.zeros(m.shape))
    elif breakage == "bad_hole":
        m = json.loads((d / "metrics.json").read_text())
        m["scenario"]["implant"] = {"holes": [{"rcm_mm": [0, 0, 0], "axis": [0, 0, 1], "radius_mm": -1}]}
        (d / "metrics.json").write_text(json.dumps(m))
    before = sorted(p.name for p in d.iterdir()) if d.exists() else []
    with pytest.raises(DataFileError) as info:
        write_viewer(d)
    message = str(info.value)
    assert fragment in message and "\n" not in message
    after = sorted(p.name for p in d.iterdir()) if d.exists() else []
    assert after == before  # nothing written, no temporary file left


@needs_three
def test_cli_view(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "page.html"
    assert main(["view", str(run_dir), "--out", str(out)]) == 0
    assert out.is_file() and f"viewer written to {out}" in capsys.readouterr().out
    assert main(["view", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rcmsnake: error: ") and err.count("\n") == 1 and "Traceback" not in err


def test_cli_view_refuses_an_out_that_is_not_html(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    run.mkdir()
    csv = run / "trajectory.csv"
    csv.write_text("t_s\n")  # the run's own data: --out must not replace it with a page
    assert main(["view", str(run), "--out", str(csv)]) == 2
    err = capsys.readouterr().err
    assert "must end in .html" in err and err.count("\n") == 1
    assert csv.read_text() == "t_s\n"


def test_offline_without_cache_says_how(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RCMSNAKE_CACHE", str(tmp_path / "empty-cache"))
    with pytest.raises(RcmSnakeError, match="python -m rcmsnake.viz.jsassets"):
        three_sources()


# ----------------------------------------------------------------------------- browser
def _chromium(tmp_path: Path, url: str, *extra: str, netlog: Path | None = None) -> str:
    """Headless Chromium on ``url``, network blocked; its stdout."""
    return browser.headless(url, *extra, window=SCREEN, netlog=netlog)


_selfcheck = browser.self_check
_page_requests = browser.page_requests


@needs_three
@needs_chromium
def test_self_check_ok_and_no_request(page: Path, tmp_path: Path) -> None:
    netlog = tmp_path / "net.json"
    (meta, arrays), _ = read_viewer_data(page)
    frame = meta["frames"] // 2
    dom = _chromium(tmp_path, f"{page.as_uri()}#view=rcm&frame={frame}", "--dump-dom", netlog=netlog)
    text, data = _selfcheck(dom)
    assert text == "ok", text
    assert int(data["arm-px"]) > 1000 and int(data["sdm-px"]) > 100 and int(data["unit-px"]) > 100
    assert data["violations"] == "0"
    # The fragment opened the page at that view and frame: the readout shows that frame's time.
    assert data["view"] == "rcm" and data["frame"] == str(frame)
    assert data["readout-t"] == f"{arrays['frame_read'][frame, 0]:.3f} s"
    assert _page_requests(netlog) == []


@needs_three
@needs_chromium
def test_request_detectors_fire_on_a_page_that_asks(page: Path, tmp_path: Path) -> None:
    """Negative controls: the same checks catch a request when there is one."""
    canary = '<img src="http://canary.invalid/x.png">'
    asking = tmp_path / "asking.html"
    html = page.read_text(encoding="utf-8")
    asking.write_text(html.replace("<body>", "<body>" + canary, 1), encoding="utf-8")
    text, data = _selfcheck(_chromium(tmp_path, asking.as_uri(), "--dump-dom"))
    assert text.startswith("fail: ") and "blocked request" in text and data["violations"] != "0"
    plain = tmp_path / "plain.html"
    plain.write_text(f"<!DOCTYPE html><html><body>{canary}</body></html>", encoding="utf-8")
    netlog = tmp_path / "net-plain.json"
    _chromium(tmp_path, plain.as_uri(), "--dump-dom", netlog=netlog)
    assert any("canary.invalid" in url for url, _ in _page_requests(netlog))


@needs_three
@needs_chromium
def test_self_check_fails_without_webgl(page: Path, tmp_path: Path) -> None:
    text, _ = _selfcheck(_chromium(tmp_path, page.as_uri(), "--dump-dom", "--disable-3d-apis"))
    assert text.startswith("fail: ") and "WebGL" in text


def _pixels(png: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(png) as im:
        return np.asarray(im.convert("RGB")).astype(int)


@needs_three
@needs_chromium
def test_screenshot_shows_arm_and_sdm(page: Path, tmp_path: Path) -> None:
    (meta, arrays), _ = read_viewer_data(page)
    frame = int(np.argmax(arrays["frame_read"][:, 1]))  # the most bent SDM
    fragment = f"view=arm&frame={frame}"
    shot, ids = tmp_path / "shot.png", tmp_path / "ids.png"
    _chromium(tmp_path, f"{page.as_uri()}#{fragment}", f"--screenshot={shot}")
    _chromium(tmp_path, f"{page.as_uri()}#{fragment}&ids=1", f"--screenshot={ids}")
    px = _pixels(shot)
    total = px.shape[0] * px.shape[1]
    assert px.shape[:2] == (SCREEN[1], SCREEN[0])
    background = np.all(np.abs(px - [0xEE, 0xF1, 0xF4]) <= 10, axis=2)
    assert background.mean() < 0.9  # not blank, not only background
    assert len(np.unique(px.reshape(-1, 3) // 8, axis=0)) > 200  # shaded geometry, not flat fills
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    orange = (r > 170) & (g > 50) & (g < 170) & (b < 90) & (r - g > 60)  # the SDM's colour, lit
    assert orange.sum() > 200
    # The ID pass of the same view and frame: arm red, SDM green, actuation unit blue.
    idp = _pixels(ids)
    r, g, b = idp[..., 0], idp[..., 1], idp[..., 2]
    arm = (r > 200) & (g < 40) & (b < 40)
    sdm = (g > 200) & (r < 40) & (b < 40)
    unit = (b > 200) & (r < 40) & (g < 40)
    assert arm.sum() > 0.03 * total and sdm.sum() > 200 and unit.sum() > 200
    # The SDM is drawn where the lit render has its orange: the two passes agree.
    assert (orange & sdm).sum() > 0.5 * orange.sum()


@needs_three
@needs_chromium
def test_lesion_page_grows_the_removed_volume(run_dir: Path, tmp_path: Path) -> None:
    d, removed = _lesion_dir(run_dir, tmp_path)
    page = write_viewer(d)
    (meta, arrays), _ = read_viewer_data(page)
    frame = meta["frames"] * 2 // 3
    t = float(arrays["frame_read"][frame, 0])
    text, data = _selfcheck(_chromium(tmp_path, f"{page.as_uri()}#view=rcm&frame={frame}", "--dump-dom"))
    assert text == "ok", text
    expected = int(np.searchsorted(arrays["removed_t"], np.float32(t), side="right"))
    assert 0 < int(data["removed-shown"]) == expected < meta["lesion"]["removed"]["count"]
    assert math.isfinite(t)
