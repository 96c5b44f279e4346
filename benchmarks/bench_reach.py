"""Time `rcmsnake reach` and check its fractions against an independent dense search.

Run: ``python benchmarks/bench_reach.py`` (``--quick``: timing only, no dense check).

1. Timing: the example lesion (examples/lesion_lobed.stl, 10 mL) at 0.5 mm voxels through
   the 3-hole cup (examples/cup_3holes.toml): reading + voxelising the mesh, building the
   tip sets (SDM and rigid), the per-hole masks, and the whole (what the command computes
   before writing). Each figure is the best of three repetitions (the machine is shared).
2. Accuracy: per hole, the tip / cutter / rigid fractions of `reach` against a dense search
   over the configuration (tests/dense_reach.py) at every voxel, for the example lesion and
   lesions of other shapes and depths it was not tuned on (1.5 mm voxels: the dense search
   costs ~4 ms per voxel and hole).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from dense_reach import DenseCheck  # noqa: E402

from rcmsnake.planning.lesion import load_lesion  # noqa: E402
from rcmsnake.planning.phantoms import lesion_mesh  # noqa: E402
from rcmsnake.planning.reach import ReachLimits, TipWorkspace, reach  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402

EXAMPLE = ROOT / "examples" / "lesion_lobed.stl"
CUP = ROOT / "examples" / "cup_3holes.toml"
UNSEEN = [  # (shape, centre in hole 0's frame [mm], volume [mL], seed, tilt [deg])
    ("ellipsoid", (0.0, 0.0, 60.0), 8.0, 1, 30.0),
    ("multilobe", (-6.0, 4.0, 52.0), 6.0, 2, 0.0),
    ("tilted", (8.0, -5.0, 56.0), 5.0, 3, 50.0),
    ("lobed", (10.0, 8.0, 42.0), 12.0, 4, 0.0),
    ("multilobe", (-12.0, -10.0, 66.0), 9.0, 5, 20.0),
]


def best_of(fn, repeats=3):
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def timing(scenario) -> None:
    hole = scenario.hole()
    t_load, lesion = best_of(lambda: load_lesion(EXAMPLE, hole=hole, voxel=0.5e-3))
    t_ws, (ws, rg) = best_of(lambda: (TipWorkspace.from_scenario(scenario),
                                      TipWorkspace.from_scenario(scenario, rigid=True)))
    t_masks, _ = best_of(lambda: reach(scenario, lesion, workspace=ws, rigid_workspace=rg))
    t_all, report = best_of(lambda: reach(scenario, load_lesion(EXAMPLE, hole=hole, voxel=0.5e-3)))
    print(f"example lesion: {lesion.volume * 1e6:.2f} mL, {lesion.voxel_count} voxels of 0.5 mm, "
          f"grid {lesion.shape}; {scenario.hole_count} holes")
    print(f"  read + voxelise the mesh      {t_load:7.3f} s")
    print(f"  tip sets (SDM + rigid)        {t_ws:7.3f} s")
    print(f"  per-hole masks + arm checks   {t_masks:7.3f} s")
    print(f"  total (load + reach)          {t_all:7.3f} s   (target <= 5 s)")
    for i in report.ranking:
        h = report.holes[i]
        print(f"  hole {i}: tip {h.tip_reachable_fraction * 100:5.1f} %  "
              f"cutter {h.reachable_fraction * 100:5.1f} %  rigid {h.rigid_reachable_fraction * 100:5.1f} %  "
              f"workspace {h.workspace_volume * 1e6:.0f} mL")


def accuracy(scenario, tmp: Path) -> None:
    lim = ReachLimits.from_scenario(scenario)
    ws = TipWorkspace.from_scenario(scenario)
    rg = TipWorkspace.from_scenario(scenario, rigid=True)
    dense = DenseCheck(scenario.sdm(), lim)
    dense_rigid = DenseCheck(scenario.sdm(), lim, cables=rg.cables)
    radius = scenario.settings.lesion.cutter_radius
    cases = [("example lobed", EXAMPLE)]
    for n, (shape, centre, volume, seed, tilt) in enumerate(UNSEEN):
        path = tmp / f"unseen{n}.stl"
        lesion_mesh(shape, centre_mm=centre, volume_ml=volume, seed=seed, tilt_deg=tilt).export(str(path))
        cases.append((f"{shape} {volume:g} mL at {centre} mm", path))
    print("\nfractions [%] of reach vs the dense search (1.5 mm voxels); cutter radius "
          f"{radius * 1e3:g} mm")
    print(f"{'lesion':<38} hole  {'tip':>13}  {'cutter':>13}  {'rigid':>13}   max |diff| [pp]")
    worst = 0.0
    for name, path in cases:
        lesion = load_lesion(path, hole=scenario.hole(), voxel=1.5e-3)
        report = reach(scenario, lesion, workspace=ws, rigid_workspace=rg)
        for h in report.holes:
            local = h.hole.to_hole(lesion.points())
            d = dense.distance(local)
            dr = dense_rigid.distance(local)
            pairs = [(h.tip_reachable_fraction, np.mean(d < 1e-6)),
                     (h.reachable_fraction, np.mean(d <= radius)),
                     (h.rigid_reachable_fraction, np.mean(dr <= radius))]
            diff = max(abs(a - b) for a, b in pairs) * 100
            worst = max(worst, diff)
            cells = "  ".join(f"{a * 100:5.1f} / {b * 100:5.1f}" for a, b in pairs)
            print(f"{name:<38} {h.index:>4}  {cells}   {diff:.2f}")
    print(f"largest difference: {worst:.2f} percentage points (target <= 1)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="timing only")
    args = parser.parse_args()
    scenario = load_scenario(CUP)
    timing(scenario)
    if not args.quick:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            accuracy(scenario, Path(tmp))


if __name__ == "__main__":
    main()
