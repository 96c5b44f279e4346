"""What collisions add to the figures and the viewer: the reach slices coloured by the
cause of what is left (viz/reach.py), the bone surface and the body's clearance in the
viewer's scene (viz/viewer.py)."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from shared_helpers import ball_lesion, needs_three

from rcmsnake.cli import main
from rcmsnake.errors import DataFileError
from rcmsnake.planning.collision_reach import collision_reach
from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.planning.reach import ReachLimits, reach
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.viz import browser
from rcmsnake.viz.reach import CAUSE_COLOURS, plot_reach_slices, reach_slices_figure
from rcmsnake.viz.viewer import load_results, read_viewer_data, write_viewer


@pytest.fixture(scope="module")
def scenario():
    return load_scenario().with_overrides(collision={"enabled": True})


@pytest.fixture(scope="module")
def bone_wall_report(scenario):
    """Ball A opened by the channel, ball B behind 4 mm of bone (the tip reaches both)."""
    hole = scenario.hole()
    lesion = ball_lesion(hole, [((0, 0, 62), 15), ((0, 24, 64), 5)])
    rep = reach(scenario, lesion, collision=False)
    cr = collision_reach(CollisionSettings.from_scenario(scenario), scenario.sdm(),
                         ReachLimits.from_scenario(scenario), lesion, list(rep.holes), rep.cutter_radius,
                         cell=1e-3)
    return rep, dataclasses.replace(rep, collision=cr)


def _rendered_colours(fig):
    """Per axes image: the RGBA colours its pixels are drawn in, with their counts."""
    out = []
    for ax in fig.axes:
        for im in ax.get_images():
            a = np.ma.getdata(im.get_array())
            rgba = im.cmap(im.norm(a))
            keys, counts = np.unique(rgba.reshape(-1, 4).round(4), axis=0, return_counts=True)
            out.append({tuple(k): int(n) for k, n in zip(keys, counts)})
    return out


def _rgba(colour):
    return tuple(np.round(to_rgba(colour), 4))


def test_reach_slices_colour_the_unreached_voxels_by_cause(bone_wall_report, tmp_path):
    plain, with_collision = bone_wall_report
    fig = reach_slices_figure(with_collision)
    seen = {}
    for img in _rendered_colours(fig):
        for k, n in img.items():
            seen[k] = seen.get(k, 0) + n
    # The slices show the bone-blocked voxels of ball B, and those the channel opens.
    assert seen.get(_rgba(CAUSE_COLOURS["blocked_by_bone"]), 0) > 0
    assert seen.get(_rgba(CAUSE_COLOURS["reached"]), 0) > 0
    # Pixel for voxel: each drawn slice's classes are the hole's causes on that slice.
    h = with_collision.collision.hole(0)
    causes = h.causes()
    idx = with_collision.lesion.indices
    checked = 0
    for ax in fig.axes:
        for im in ax.get_images():
            hole_index, k = (int(v) for v in ax.get_label().split()[1::2])
            assert hole_index == 0
            on = idx[:, 2] == k
            checked += 1
            a = np.ma.getdata(im.get_array())
            keys = list(CAUSE_COLOURS)
            for cause, mask in causes.items():
                assert np.count_nonzero(a == keys.index(cause)) == np.count_nonzero(mask & on), cause
            assert np.count_nonzero(a == keys.index("reached")) == np.count_nonzero(h.reachable & on)
    assert checked >= 3
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert any("blocked by bone" in t for t in labels)
    assert any("blocked by the cup" in t for t in labels)
    assert any("out of the workspace" in t for t in labels)
    # Without collisions the tip-only classes, none of the cause colours but red.
    plain_seen = set().union(*_rendered_colours(reach_slices_figure(plain)))
    assert _rgba(CAUSE_COLOURS["blocked_by_bone"]) not in plain_seen
    assert _rgba(CAUSE_COLOURS["blocked_by_cup"]) not in plain_seen
    # The PNG holds the bone colour too (not only the artists).
    import matplotlib.image as mpimg

    png = plot_reach_slices(with_collision, tmp_path / "slices.png")
    pix = mpimg.imread(png)[..., :3].reshape(-1, 3)
    bone = np.array(to_rgba(CAUSE_COLOURS["blocked_by_bone"])[:3])
    assert np.count_nonzero(np.abs(pix - bone).max(axis=1) < 0.02) > 100


# ----------------------------------------------------------------------------- the viewer
@pytest.fixture(autouse=True)
def _no_fetch(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tests never run npm: three.js must already be cached."""
    monkeypatch.setenv("RCMSNAKE_NO_FETCH", "1")


needs_chromium = pytest.mark.skipif(browser.find_chromium() is None,
                                    reason="no Chromium on this machine: the in-browser check did not run")
BALL_CENTRE_MM, BALL_RADIUS_MM = (0.0, 0.0, 65.0), 12.0


@pytest.fixture(scope="module")
def collision_run(tmp_path_factory) -> Path:
    """``simulate --lesion``: a ball lesion (1 mm voxels), a path from its middle into its
    wall and along it; writes body.csv."""
    d = tmp_path_factory.mktemp("bonefig")
    n, h = 27, 1.0
    o = np.array(BALL_CENTRE_MM) - h * (n - 1) / 2
    idx = np.indices((n, n, n)).reshape(3, -1).T
    mask = (np.linalg.norm(o + idx * h - BALL_CENTRE_MM, axis=1) <= BALL_RADIUS_MM).reshape(n, n, n)
    aff = np.eye(4)
    aff[:3, :3] *= h
    aff[:3, 3] = o
    np.savez(d / "ball.npz", mask=mask.astype(np.uint8), affine=aff)
    (d / "path.csv").write_text("# frame = hole\nx_mm,y_mm,z_mm\n0,0,68\n0,-20,66\n8,-20,66\n")
    out = d / "run"
    assert main(["simulate", "--lesion", str(d / "ball.npz"), "--path", str(d / "path.csv"), "--speed", "20",
                 "--out", str(out), "--no-plots", "--no-viewer", "--quiet"]) == 0
    assert (out / "body.csv").is_file()
    return out


def _copy(run: Path, dest: Path, *, scenario_edit=None, body: bool = True) -> Path:
    dest.mkdir()
    names = ["trajectory.csv", "metrics.json"] + (["body.csv"] if body else [])
    for name in names:
        shutil.copy(run / name, dest / name)
    if scenario_edit is not None:
        m = json.loads((dest / "metrics.json").read_text())
        scenario_edit(m["scenario"])
        (dest / "metrics.json").write_text(json.dumps(m))
    return dest


@needs_three
def test_viewer_shows_the_bone_surface_and_the_body_clearance(collision_run):
    (meta, arrays), _ = read_viewer_data(write_viewer(collision_run))
    bone, body = meta["bone"], meta["body"]
    assert bone is not None and meta["bone_note"] is None and bone["triangles"] > 1000
    # Every triangle separates a cell of F from one of bone: half a cell against its normal
    # (the centre of the cell behind it) lies in F, half a cell along it not (F rebuilt from
    # the scenario, tested with the analytic bore, channel and cavity and the lesion voxels).
    scenario = load_scenario().with_overrides(collision={"enabled": True})
    hole = scenario.hole()
    lesion = load_lesion(collision_run.parent / "ball.npz", hole=hole, frame="hole")
    space = FreeSpace(CollisionSettings.from_scenario(scenario), 0, hole, lesion)
    p = arrays[bone["positions"]].astype(np.float64)[arrays[bone["indices"]].astype(np.int64)]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    centre = p.mean(axis=1)
    step = 0.5 * float(space.cell.min())
    inside = space.contains(hole.to_hole(centre - step * normal))
    outside = space.contains(hole.to_hole(centre + step * normal))
    assert inside.all() and not outside.any()
    # The channel's wall and the ball's surface are both there (hole frame).
    q = hole.to_hole(centre)
    rho = np.hypot(q[:, 0], q[:, 1])
    assert np.any((np.abs(rho - space.channel_radius) < 0.3e-3) & (q[:, 2] < 50e-3))
    assert np.any(np.abs(np.linalg.norm(q - np.array(BALL_CENTRE_MM) * 1e-3, axis=1) - BALL_RADIUS_MM * 1e-3)
                  < 1e-3)
    # Each frame's samples are body.csv's rows of that frame's tick, clearance in mm.
    log = np.loadtxt(collision_run / "body.csv", delimiter=",", skiprows=1)
    offsets = arrays[body["offsets"]]
    assert len(offsets) == meta["frames"] + 1 and offsets[-1] == len(arrays[body["points"]])
    ticks = meta["ticks"]
    assert meta["frames"] == ticks  # a short run: every tick is a frame
    for f in (0, ticks // 2, ticks - 1):
        rows = log[log[:, 0] == f]
        rows = rows[np.lexsort((rows[:, 1], rows[:, 2]))]
        got = slice(offsets[f], offsets[f + 1])
        np.testing.assert_allclose(arrays[body["points"]][got], rows[:, 3:6] * 1e-3, atol=1e-7)
        np.testing.assert_allclose(arrays[body["clearance_mm"]][got], rows[:, 7], atol=1e-4)
        assert arrays[body["parts"]][got].tolist() == rows[:, 2].astype(int).tolist()
    assert body["min_clearance_mm"] == pytest.approx(log[:, 7].min(), abs=1e-9)


@needs_three
def test_viewer_without_collisions_has_no_bone_and_no_body(collision_run, tmp_path):
    def off(sc):
        sc["collision"]["enabled"] = False

    plain = _copy(collision_run, tmp_path / "plain", scenario_edit=off, body=False)
    (meta, arrays), _ = read_viewer_data(write_viewer(plain))
    assert meta["bone"] is None and meta["body"] is None and meta["bone_note"] is None
    assert not any(k.startswith(("bone_", "body_")) for k in arrays)


@needs_three
def test_a_lesion_gone_since_the_run_leaves_the_bone_out_and_says_why(collision_run, tmp_path):
    def gone(sc):
        sc["collision"]["lesion"] = str(tmp_path / "moved.npz")

    d = _copy(collision_run, tmp_path / "moved", scenario_edit=gone)
    (meta, _), _ = read_viewer_data(write_viewer(d))
    assert meta["bone"] is None and "bone surface not shown" in meta["bone_note"]
    assert "moved.npz" in meta["bone_note"]
    assert meta["body"] is not None  # the logged samples still show


@pytest.mark.parametrize("edit, fragment", [
    (lambda lines: [lines[0].replace("clearance_mm", "gap_mm")] + lines[1:], "expected the columns"),
    (lambda lines: lines[:1] + ["99999" + lines[1][lines[1].index(","):]] + lines[2:], "row numbers"),
    (lambda lines: lines[:1] + [lines[1].replace(",", ",nan,", 1)] + lines[2:], "body.csv"),
])
def test_a_bad_body_csv_is_one_clean_error(collision_run, tmp_path, edit, fragment):
    d = _copy(collision_run, tmp_path / "bad")
    lines = (d / "body.csv").read_text().splitlines()
    (d / "body.csv").write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(DataFileError, match=fragment):
        load_results(d)


@needs_three
@needs_chromium
def test_the_page_draws_the_clearance_of_the_frame(collision_run, tmp_path):
    page = write_viewer(collision_run)
    (meta, arrays), _ = read_viewer_data(page)
    frame = meta["frames"] // 2
    dom = browser.headless(f"{page.as_uri()}#view=rcm&frame={frame}", "--dump-dom", window=(1000, 700))
    state, _ = browser.self_check(dom)
    assert state == "ok", state
    assert 'id="clearance-bar"' in dom and "clearance to bone [mm]" in dom
    shown = re.search(r'id="r-clearance">min ([0-9.e+-]+) mm<', dom)
    assert shown is not None
    o = arrays[meta["body"]["offsets"]]
    least = float(arrays[meta["body"]["clearance_mm"]][o[frame]:o[frame + 1]].min())
    assert float(shown.group(1)) == pytest.approx(least, rel=1e-3, abs=1e-4)


@needs_three
def test_a_sweep_gets_its_bone_from_its_lesion_npz(collision_run, tmp_path):
    """A sweep names no collision.lesion: F is rebuilt from the results' lesion.npz (the
    removed volume's timeline is the viewer's own), the same surface as from the file."""
    def sweep(sc):
        sc["collision"].pop("lesion", None)

    d = _copy(collision_run, tmp_path / "sweep", scenario_edit=sweep)
    ball = np.load(collision_run.parent / "ball.npz")
    scenario = load_scenario()
    hole = scenario.hole()
    mask = ball["mask"].astype(bool)
    affine = hole.matrix @ ball["affine"]  # the ball is in the hole frame [mm]; lesion.npz is world
    affine[:3, 3] = hole.to_world(ball["affine"][:3, 3] * 1e-3) * 1e3
    removed = np.full(mask.shape, np.inf)
    removed[mask] = 0.5
    np.savez(d / "lesion.npz", mask=mask, affine=affine, removed_at_s=removed, reachable=mask)
    (meta, arrays), _ = read_viewer_data(write_viewer(d))
    (ref, ref_arrays), _ = read_viewer_data(write_viewer(collision_run, collision_run.parent / "ref.html"))
    assert meta["bone"] is not None, meta["bone_note"]
    assert meta["bone"]["triangles"] == ref["bone"]["triangles"]
    np.testing.assert_allclose(np.sort(arrays["bone_p"], axis=0), np.sort(ref_arrays["bone_p"], axis=0),
                               atol=1e-6)
    assert meta["lesion"]["removed"]["count"] == int(mask.sum())
