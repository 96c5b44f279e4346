"""What a sweep's segments and parts look like in its figure and its viewer (issue 16 item 5,
issue 17 item 4): the coverage figure coloured by segment and by part with a legend of each,
the viewer's data (path and trace per segment, each tick's phase, the removed voxels' segment
and part, the parts listed, the bone of every hole used) and, in Chromium, the readout.

One sweep, run once per module, that of the README's figures
(``examples/make_sweep_figures.py``): a ``deadzone-shell`` (as
``conftest.two_hole_lesion_npz``) plus a 4 mm ball beside it, through
``examples/cup_3holes.toml`` with ``--hole auto`` at 50 mm/s: two segments (holes 2 then 1),
two parts, one transit, in seconds. The figure and
the page are checked on their data (the images' class arrays, the legends' texts, the
page's embedded arrays), against the job's own files, not on pixels.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from shared_helpers import needs_three

from rcmsnake.errors import DataFileError
from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.viz import browser
from rcmsnake.viz.sweep import CAUSE_COLOURS, SEGMENT_COLOURS, coverage_classes, sweep_coverage_figure
from rcmsnake.viz.viewer import load_results, read_viewer_data, write_viewer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import make_sweep_figures  # noqa: E402

needs_chromium = pytest.mark.skipif(browser.find_chromium() is None,
                                    reason="no Chromium on this machine: the in-browser check did not run")


@pytest.fixture(autouse=True)
def _no_fetch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RCMSNAKE_NO_FETCH", "1")


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """(the sweep's result, its output directory), written as ``rcmsnake sweep`` writes it."""
    base = tmp_path_factory.mktemp("vizsweep")
    result = make_sweep_figures.run(base / "run")  # the README figures' sweep
    c = result.coverage
    assert len(c["holes_used"]) == 2 and len(c["components"]) == 2 and len(c["transits"]) >= 1, c
    return result, base / "run"


def test_lesion_npz_labels_every_voxel_with_its_segment_and_part(swept):
    result, out = swept
    c = json.loads((out / "coverage.json").read_text())
    with np.load(out / "lesion.npz") as z:
        mask, seg, part, removed = z["mask"], z["segment"], z["component"], z["removed_at_s"]
        vox_ml = float(abs(np.linalg.det(z["affine"][:3, :3]))) * 1e-3
    assert np.array_equal(seg > 0, np.isfinite(removed))
    # holes_used's mL are the voxels each segment cut first: they add up to what was removed
    for k, h in enumerate(c["holes_used"], start=1):
        assert np.count_nonzero(mask & (seg == k)) * vox_ml == pytest.approx(h["achieved_ml"], rel=1e-9)
    total = sum(h["achieved_ml"] for h in c["holes_used"])
    assert total == pytest.approx(c["achieved_fraction"] * c["lesion_volume_ml"], rel=1e-9)
    for k, p in enumerate(c["components"], start=1):
        assert np.count_nonzero(part == k) * vox_ml == pytest.approx(p["volume_ml"], rel=1e-9)
        assert np.count_nonzero((part == k) & (seg > 0)) * vox_ml == pytest.approx(p["achieved_ml"], rel=1e-9)
    assert not part[~mask].any() and part[mask].min() >= 1


def _all_axes(fig) -> list:
    return [a for ax in fig.axes for a in (ax, *ax.child_axes)]


def _legend_texts(fig) -> list[str]:
    out = []
    for ax in _all_axes(fig):
        leg = ax.get_legend()
        out += [t.get_text() for t in leg.get_texts()] if leg is not None else []
        out += [t.get_text() for a in ax.artists if hasattr(a, "get_texts") for t in a.get_texts()]
    return out


def test_figure_colours_by_segment_and_by_part_and_lists_them(swept):
    result, out = swept
    c = result.coverage
    classes = coverage_classes(result)
    seg, part, mask = classes["segment"], classes["part"], result.lesion.mask
    vox_ml = result.lesion.voxel_volume * 1e6
    for k, h in enumerate(c["holes_used"]):  # removed by segment k: class 5 + k
        assert np.count_nonzero(seg == 5 + k) * vox_ml == pytest.approx(h["achieved_ml"], rel=1e-9)
    for k, p in enumerate(c["components"], start=1):  # part k: removed 2k - 1, left 2k
        assert np.count_nonzero(part == 2 * k - 1) * vox_ml == pytest.approx(p["achieved_ml"], rel=1e-9)
        assert np.count_nonzero(np.isin(part, (2 * k - 1, 2 * k))) * vox_ml == pytest.approx(p["volume_ml"])
    left = mask & ~np.isfinite(result.removed_at)
    assert "collision" not in c and result.left_cause is None  # a tip-only run: no causes
    assert np.array_equal(np.isin(seg, (1, 2, 3)), left)
    assert np.array_equal(seg == 1, left & ~result.reachable)
    fig = sweep_coverage_figure(result)
    drawn = 0
    for ax in fig.axes:  # every slice shows its grid slice of the classes
        name = ax.get_label().split()
        if len(name) == 3 and name[0] in ("segment", "part"):
            (im,) = ax.get_images()
            img = np.ma.getdata(im.get_array())
            k = int(name[2])
            sl = classes[name[0]][:, :, k]
            assert np.count_nonzero(img) == np.count_nonzero(sl), ax.get_label()
            assert sorted(np.unique(img).tolist()) == sorted(np.unique(sl[sl > 0]).tolist() + [0])
            drawn += 1
    assert drawn >= 6
    texts = "\n".join(_legend_texts(fig))
    for k, h in enumerate(c["holes_used"]):
        assert f"segment {k + 1}: hole {h['hole_index']}, {h['achieved_ml']:.3f} mL removed" in texts
    for k, p in enumerate(c["components"]):
        assert f"part {k + 1}: {p['achieved_ml']:.3f} of {p['cuttable_ml']:.3f} mL cuttable" in texts
    assert "transit, cutter off" in texts
    # A part left with its reason, and a collision block's volume left by cause: drawn from the data.
    comps = [dict(c["components"][0], reason="blocked by bone: no transit reaches it"), *c["components"][1:]]
    left_ml = {"out_of_workspace": 0.01, "blocked_by_cup": 0.02, "blocked_by_bone": 0.3, "not_cut": 0.005}
    bone = {"left": {k: {"ml": v, "fraction": v} for k, v in left_ml.items()}}
    fig = sweep_coverage_figure(dataclasses.replace(result, coverage={**c, "components": comps,
                                                                      "collision": bone}))
    texts = "\n".join(_legend_texts(fig))
    assert "LEFT: blocked by bone: no transit reaches it" in texts
    assert "blocked by bone 0.300 mL" in texts and "(tip only: bone below)" in texts
    widths = [p.get_width() for ax in _all_axes(fig) for p in ax.patches
              if ax.get_xlabel().startswith("left, by cause")]
    assert widths == pytest.approx(list(left_ml.values()))
    assert (out / "sweep_coverage.png").stat().st_size > 10_000


def test_with_collisions_the_left_voxels_are_coloured_by_the_jobs_cause(swept):
    """A collision-aware result's upper row colours each voxel left by its bone-aware cause
    (``left_cause``), not by the tip-only sets, and its legend names the causes."""
    result, _ = swept
    c = result.coverage
    mask = result.lesion.mask
    left = mask & ~np.isfinite(result.removed_at)
    assert left.sum() >= 10
    keys = ("out_of_workspace", "blocked_by_cup", "blocked_by_bone", "blocked_by_uncut_lesion", "not_cut")
    cause = np.zeros(mask.shape, dtype=np.int8)
    cause[left] = 1 + np.arange(int(left.sum())) % len(keys)  # every cause on some voxels
    vox_ml = result.lesion.voxel_volume * 1e6
    bone = {"left": {k: {"ml": float(np.count_nonzero(cause == i + 1)) * vox_ml, "fraction": 0.0}
                     for i, k in enumerate(keys)},
            "collision_free_cuttable_fraction": 0.5, "achieved_over_collision_free_cuttable": 0.9}
    res = dataclasses.replace(result, coverage={**c, "collision": bone}, left_cause=cause)
    classes = coverage_classes(res)["segment"]
    assert np.array_equal(classes[left], cause[left])  # 1..5: the job's causes
    plain = coverage_classes(result)["segment"]
    n = len(keys)
    assert np.array_equal(classes == n + 1, plain == 4)  # the over-cut after the causes
    for k in range(len(c["holes_used"])):  # then the segments, in the same voxels
        assert np.array_equal(classes == n + 2 + k, plain == 5 + k)
    fig = sweep_coverage_figure(res)
    texts = "\n".join(_legend_texts(fig))
    assert "tip only" not in texts
    assert "cuttable removed" in texts  # these parts carry no bone-aware volume
    comps = [dict(p, collision_free_cuttable_ml=0.125) for p in c["components"]]
    texts_free = "\n".join(_legend_texts(sweep_coverage_figure(dataclasses.replace(
        res, coverage={**res.coverage, "components": comps}))))
    assert f"part 1: {comps[0]['achieved_ml']:.3f} mL removed, 0.125 mL collision-free cuttable" in texts_free
    # the title's share is the bone-aware one
    assert "collision-free cuttable 50.0 %, achieved/collision-free cuttable 0.900" in fig.texts[0].get_text()
    for label in ("left: out of the workspace", "left: blocked by the cup", "left: blocked by bone",
                  "left: blocked by uncut lesion", "left: collision-free cuttable, not cut"):
        assert label in texts, label
    widths = [p.get_width() for ax in _all_axes(fig) for p in ax.patches
              if ax.get_xlabel().startswith("left, by cause")]
    assert widths == pytest.approx([v["ml"] for v in bone["left"].values()])  # the bar: every cause
    drawn = 0
    for ax in fig.axes:  # the images hold the causes' codes, drawn in the causes' colours
        name = ax.get_label().split()
        if len(name) == 3 and name[0] == "segment":
            (im,) = ax.get_images()
            img = np.ma.getdata(im.get_array())
            sl = classes[:, :, int(name[2])]
            assert np.count_nonzero(img) == np.count_nonzero(sl)
            assert sorted(np.unique(img).tolist()) == sorted(np.unique(sl[sl > 0]).tolist() + [0])
            for i, key in enumerate(keys, start=1):
                assert im.cmap(im.norm(i))[:3] == pytest.approx(to_rgb(CAUSE_COLOURS[key])), key
            drawn += 1
    assert drawn >= 3


@needs_three
def test_viewer_embeds_the_segments_phases_and_parts(swept):
    result, out = swept
    c = result.coverage
    (meta, arrays), _ = read_viewer_data(write_viewer(out))
    segs = meta["segments"]
    assert [s["hole_index"] for s in segs] == [h["hole_index"] for h in c["holes_used"]]
    assert [s["ticks"] for s in segs] == [h["ticks"] for h in c["holes_used"]]
    assert [s["achieved_ml"] for s in segs] == pytest.approx([h["achieved_ml"] for h in c["holes_used"]])
    assert [s["transit_ticks"] for s in segs] == [h["transit_ticks"] for h in c["holes_used"]]
    # every tick is a trace point here: its segment and phase are trajectory.csv's
    rows = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(arrays["trace_seg"]) == len(rows)
    hole_of_seg = np.array([s["hole_index"] for s in segs])
    assert np.array_equal(hole_of_seg[arrays["trace_seg"]], rows["hole"])
    assert np.array_equal(arrays["trace_cut"].astype(bool), rows["phase"] == "cut")
    assert np.count_nonzero(arrays["trace_cut"] == 0) == c["transit_ticks"] > 0
    # the desired path: path.csv's hole of each point
    path = np.genfromtxt(out / "path.csv", delimiter=",", names=True, dtype=None, encoding="utf-8",
                         skip_header=1)  # "# frame = world"
    xyz = np.column_stack([path[f"{a}_mm"] for a in "xyz"])
    keep = np.r_[True, np.any(np.diff(xyz, axis=0) != 0, axis=1)]  # the reader drops repeated points
    assert np.array_equal(hole_of_seg[arrays["path_seg"]], path["hole"][keep])
    # removed voxels: each segment's count is its mL; each part's removed count its achieved mL
    les = meta["lesion"]
    assert np.array(les["removed"]["per_segment"]) * les["voxel_ml"] == pytest.approx(
        [h["achieved_ml"] for h in c["holes_used"]])
    assert np.bincount(arrays["removed_seg"], minlength=2).tolist() == les["removed"]["per_segment"]
    per_part = np.bincount(arrays["removed_part"], minlength=len(c["components"]) + 1)[1:]
    assert per_part * les["voxel_ml"] == pytest.approx([p["achieved_ml"] for p in c["components"]])
    keys = ("volume_ml", "cuttable_ml", "achieved_ml", "hole_index", "reason")
    assert meta["parts"] == [{**{k: p[k] for k in keys}, "collision_free_cuttable_ml": None}
                             for p in c["components"]]  # a tip-only sweep: no bone-aware volume
    with np.load(out / "lesion.npz") as z:
        left = z["mask"] & ~np.isfinite(z["removed_at_s"])
        for entry in les["parts_left"]:
            assert entry["voxels"] == np.count_nonzero(left & (z["component"] == entry["part"]))
    assert sum(e["voxels"] for e in les["parts_left"]) == np.count_nonzero(left)


@needs_three
def test_viewer_draws_the_bone_of_every_hole_used(swept, tmp_path):
    """With collisions on, F of each hole used, their union: every triangle has F (of some
    hole used) half a cell behind it and bone (in none) half a cell ahead."""
    result, out = swept
    d = tmp_path / "bone"
    d.mkdir()
    for name in ("trajectory.csv", "path.csv", "coverage.json", "lesion.npz"):
        shutil.copy(out / name, d / name)
    m = json.loads((out / "metrics.json").read_text())
    m["scenario"].setdefault("collision", {})["enabled"] = True
    (d / "metrics.json").write_text(json.dumps(m))
    (meta, arrays), _ = read_viewer_data(write_viewer(d))
    bone = meta["bone"]
    used = [h["hole_index"] for h in result.coverage["holes_used"]]
    assert bone is not None and [h["hole_index"] for h in bone["holes"]] == used
    scenario = load_results(d).scenario
    lesion = load_lesion(d / "lesion.npz", frame="world", hole=scenario.hole())
    frames = [f for f, _ in scenario.holes()]
    spaces = [FreeSpace(CollisionSettings.from_scenario(scenario), i, frames[i], lesion) for i in used]
    p = arrays[bone["positions"]].astype(np.float64)[arrays[bone["indices"]].astype(np.int64)]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    # each face's centre: the middle of its triangle's longest edge (the square face's diagonal)
    ends = np.array([(0, 1), (1, 2), (2, 0)])
    length = np.stack([np.linalg.norm(p[:, a] - p[:, b], axis=1) for a, b in ends], axis=1)
    a, b = ends[np.argmax(length, axis=1)].T
    rows = np.arange(len(p))
    centre = 0.5 * (p[rows, a] + p[rows, b])
    step = 0.5 * min(float(s.cell.min()) for s in spaces)

    def in_union(q):
        return np.any([s.contains(s.hole.to_hole(q)) for s in spaces], axis=0)

    assert bone["triangles"] > 1000
    assert in_union(centre - step * normal).all() and not in_union(centre + step * normal).any()


@pytest.mark.parametrize("edit, fragment", [
    (lambda z: {**z, "component": np.where(z["mask"], 1, 2).astype(np.int16)}, "'component'"),
    (lambda z: {**z, "segment": np.zeros(z["mask"].shape, np.int8) + 1}, "'segment'"),
])
def test_bad_labels_in_lesion_npz_are_one_clean_error(swept, tmp_path, edit, fragment):
    _, out = swept
    d = tmp_path / "bad"
    d.mkdir()
    for name in ("trajectory.csv", "metrics.json"):
        shutil.copy(out / name, d / name)
    with np.load(out / "lesion.npz") as z:
        np.savez(d / "lesion.npz", **edit({k: z[k] for k in z.files}))
    with pytest.raises(DataFileError, match=fragment):
        load_results(d)


def test_a_bad_phase_column_is_one_clean_error(swept, tmp_path):
    _, out = swept
    d = tmp_path / "badphase"
    d.mkdir()
    shutil.copy(out / "metrics.json", d / "metrics.json")
    text = (out / "trajectory.csv").read_text().replace(",cut,", ",cutting,", 1)
    (d / "trajectory.csv").write_text(text)
    with pytest.raises(DataFileError, match="line 2: column phase must be cut or transit"):
        load_results(d)


@needs_three
@needs_chromium
def test_the_page_shows_the_frame_segment_and_the_removed_volume_per_segment(swept, tmp_path):
    result, out = swept
    page = write_viewer(out, tmp_path / "viewer.html")
    (meta, arrays), _ = read_viewer_data(page)
    frame = int(np.flatnonzero(arrays["frame_seg"] == 1)[len(np.flatnonzero(arrays["frame_seg"] == 1)) // 2])
    dom = browser.headless(f"{page.as_uri()}#view=rcm&frame={frame}", "--dump-dom", window=(1200, 800),
                           budget_ms=5000)
    state, data = browser.self_check(dom)
    assert state == "ok", state
    t = np.float32(arrays["frame_read"][frame, 0])
    upto = int(np.searchsorted(arrays["removed_t"], t, side="right"))
    expected = np.bincount(arrays["removed_seg"][:upto], minlength=2).tolist()
    assert data["removed-by-segment"] == ",".join(map(str, expected)) and expected[1] > 0
    assert data["segments"] == "2" and data["parts"] == "2" and data["trace-parts"] == "2"
    hole = meta["segments"][1]["hole_index"]
    assert re.search(rf'id="r-segment"[^>]*>2 of 2 · hole {hole} · (cutting|transit, cutter off)<', dom)
    for k, h in enumerate(result.coverage["holes_used"]):
        assert f"segment {k + 1}: hole {h['hole_index']}" in dom
    assert "part 2:" in dom
    assert re.search(r"part 1: [0-9.]+ of [0-9.]+ mL cuttable removed", dom)
    # with collisions on, a part's collision-free cuttable volume, as the figure's legend
    d = tmp_path / "bone"
    d.mkdir()
    for name in ("trajectory.csv", "path.csv", "metrics.json", "lesion.npz"):
        shutil.copy(out / name, d / name)
    cov = json.loads((out / "coverage.json").read_text())
    cov["components"] = [dict(p, collision_free_cuttable_ml=0.125) for p in cov["components"]]
    (d / "coverage.json").write_text(json.dumps(cov))
    dom = browser.headless(write_viewer(d).as_uri(), "--dump-dom", window=(1200, 800), budget_ms=5000)
    assert browser.self_check(dom)[0] == "ok"
    assert re.search(r"part 1: [0-9.]+ mL removed, 0\.125 mL collision-free cuttable \(", dom), dom[-3000:]
    # the time line under the slider: one band per run of frames of one segment and phase
    key = arrays["frame_seg"].astype(int) * 2 + arrays["frame_cut"].astype(int)
    bands = 1 + int(np.count_nonzero(np.diff(key)))
    assert re.search(rf'id="segbar"[^>]*data-runs="{bands}"', dom) and bands >= 3  # cut, transit, cut, hole 1
    # the segment rows' swatches carry the figure's segment colours
    rgb = re.findall(r"background: rgb\((\d+), (\d+), (\d+)\)", dom)
    swatches = {"#{:02x}{:02x}{:02x}".format(*map(int, m)) for m in rgb}
    assert {SEGMENT_COLOURS[0], SEGMENT_COLOURS[1]} <= swatches, swatches
