"""Make the README's sweep figures: a sweep through two holes of two parts, its coverage
figure and its viewer.

Run: ``python examples/make_sweep_figures.py`` (the ``[plot]`` and ``[viewer]`` extras, a
cached three.js and Debian's chromium). The lesion (:func:`two_part_lesion`): a
``deadzone-shell`` of ``rcmsnake.planning.lesion_classes`` (seed 4, 1 mm voxels, 42 mm
deep: most of it in hole 0's dead zone) and a 4 mm ball beside it, swept through
``examples/cup_3holes.toml`` with ``--hole auto`` at 50 mm/s: holes 2 then 1, two parts,
a transit between them, in seconds. Writes ``docs/sweep_coverage.png`` and
``docs/viewer_sweep.png`` (the RCM view in the second segment), each reduced to 256 colours
so they stay small in the repository. ``tests/test_viz_sweep.py`` sweeps the same lesion.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import rcmsnake
from rcmsnake.planning.lesion import Lesion, load_lesion, write_lesion_npz
from rcmsnake.planning.lesion_classes import class_lesion
from rcmsnake.scenario.schema import Scenario

CUP_TOML = Path(__file__).resolve().parent / "cup_3holes.toml"
DOCS = Path(__file__).resolve().parent.parent / "docs"
SPEED_MM_S = 50.0
WINDOW = (1280, 800)


def two_part_lesion(cup: Scenario) -> Lesion:
    """The two-hole shell and a ball of 4 mm radius 16 mm beside its centroid (hole 0's
    frame), on the shell's world-aligned 1 mm grid, grown to hold both."""
    shell = class_lesion("deadzone-shell", cup.hole(), seed=4, scale=0.75, voxel_mm=1.0, depth_mm=42.0)
    hole = cup.hole()
    beside = hole.to_hole(shell.points().mean(axis=0)[None])[0] + [0.0, -16e-3, 8e-3]
    centre = hole.to_world(beside[None])[0]
    a, r = shell.affine, 4e-3
    inv = np.linalg.inv(a)
    box = np.array([centre + d for d in np.array(np.meshgrid(*[[-r, r]] * 3)).reshape(3, -1).T])
    bidx = box @ inv[:3, :3].T + inv[:3, 3]
    lo = np.minimum(np.floor(bidx.min(0)) - 3, 0).astype(int)
    hi = np.maximum(np.ceil(bidx.max(0)) + 3, np.array(shell.mask.shape) - 1).astype(int)
    shape = hi - lo + 1
    mask = np.zeros(shape, dtype=bool)
    mask[tuple((shell.indices - lo).T)] = True
    idx = np.indices(shape).reshape(3, -1).T + lo
    mask |= (np.linalg.norm(idx @ a[:3, :3].T + a[:3, 3] - centre, axis=1) <= r).reshape(shape)
    aff = a.copy()
    aff[:3, 3] = a[:3, :3] @ lo + a[:3, 3]
    return Lesion(mask, aff, "two-part")


def run(out_dir: Path, *, plots: bool = True, viewer: bool = False):
    """The sweep, as ``rcmsnake sweep LESION.npz examples/cup_3holes.toml --frame world
    --speed 50`` runs it, into ``out_dir`` (its lesion file beside it)."""
    cup = rcmsnake.load_scenario(CUP_TOML).with_overrides(path={"speed_mm_s": SPEED_MM_S})
    npz = out_dir.parent / f"{out_dir.name}_lesion.npz"
    write_lesion_npz(npz, two_part_lesion(cup))
    opts = cup.data["lesion"]
    margin = (opts["cutter_radius_mm"] + opts["overcut_tolerance_mm"] + 2 * opts["voxel_mm"]) * 1e-3
    lesion = load_lesion(npz, frame="world", hole=cup.hole(), voxel=opts["voxel_mm"] * 1e-3, margin=margin)
    return rcmsnake.sweep(cup, lesion, hole="auto", out_dir=out_dir, plots=plots, viewer=viewer)


def _small_png(src: Path, dest: Path) -> None:
    from PIL import Image

    with Image.open(src) as im:
        im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                   dither=Image.Dither.NONE).save(dest, optimize=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", default=str(DOCS), help="where the PNGs go (default: docs/)")
    args = parser.parse_args()
    from rcmsnake.viz.browser import headless, self_check
    from rcmsnake.viz.viewer import read_viewer_data, write_viewer

    docs = Path(args.docs)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "results"
        result = run(out)
        c = result.coverage
        print(f"holes {[h['hole_index'] for h in c['holes_used']]}, {len(c['components'])} parts, "
              f"{len(c['transits'])} transit(s), achieved {100 * c['achieved_fraction']:.1f} %")
        _small_png(out / "sweep_coverage.png", docs / "sweep_coverage.png")
        page = write_viewer(out)
        (meta, arrays), _ = read_viewer_data(page)
        second = np.flatnonzero(arrays["frame_seg"] == 1)
        frame = int(second[len(second) // 2]) if second.size else meta["frames"] - 1
        fragment = f"view=rcm&frame={frame}"
        text, _ = self_check(headless(f"{page.as_uri()}#{fragment}", "--dump-dom", window=WINDOW))
        if text != "ok":
            print(f"the page's self-check says: {text}", file=sys.stderr)
            return 1
        shot = Path(tmp) / "shot.png"
        headless(f"{page.as_uri()}#{fragment}", f"--screenshot={shot}", window=WINDOW)
        _small_png(shot, docs / "viewer_sweep.png")
    for name in ("sweep_coverage.png", "viewer_sweep.png"):
        print(f"{docs / name} ({(docs / name).stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
