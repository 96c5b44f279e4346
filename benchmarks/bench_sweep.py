"""Sweeps on a cohort of generated lesion classes, through one hole and through the 3-hole cup.

    .venv/bin/python benchmarks/bench_sweep.py                      # every class, both scenarios
    .venv/bin/python benchmarks/bench_sweep.py --classes dumbbell,torus --scenarios cup
    .venv/bin/python benchmarks/bench_sweep.py --scale 0.7 --voxel-mm 1 --speed 20   # a quick look
    .venv/bin/python benchmarks/bench_sweep.py --draw 6 --seed 2027 --scenarios default  # unseen lesions
    .venv/bin/python benchmarks/bench_sweep.py --voxel-mm 0.6,0.6,1.25 --scenarios default  # CT-like voxels

Every class of :mod:`rcmsnake.planning.lesion_classes` (the failure causes of issue 16:
split admissible sets, a small shallow part, a layer thinner than the spacing, rings
around the axis, a large blob, the dead zone, a pocket, a finger, a tilted pancake, a
small off-axis sphere, a thin tilted disc, a slab parallel to the layers, thin strips at
several depths), seeded, through the default scenario's hole (``--hole 0``) and
through ``examples/cup_3holes.toml`` with ``--hole auto``. For each: reach, plan, execute
closed loop, and the issue's targets: achieved / cuttable >= 0.97 (median >= 0.99),
achieved / reachable median >= 0.97, over-cut <= 1 % of the lesion, tip error p95 <=
0.2 mm, 0 infeasible ticks, and no run below 90 % of its cuttable volume without a
warning. Times are wall times of ``run_sweep`` (reach, plan, run, coverage) on this machine.
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from rcmsnake.errors import RcmSnakeError  # noqa: E402
from rcmsnake.planning.lesion_classes import LESION_CLASSES, class_lesion  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402

CUP = ROOT / "examples" / "cup_3holes.toml"
# Sizes of the cohort (scale of each class's body; its absolute features -- the neck, the
# thin layer, the finger's radius -- stay): volumes of about 0.5-20 mL, the 20 mL
# blob, its 0.5 mL shallow part beside a 4.9 mL body, a 2.5 mm admissible layer.
SCALES = {"ellipsoid": 2.06, "dumbbell": 1.8, "two-parts": 1.65, "thin-layer": 1.67, "torus": 1.19,
          "crescent": 1.17, "blob": 1.05, "deadzone-shell": 1.52, "pocket": 1.47, "finger": 1.5,
          "tilted-pancake": 1.55, "small-offaxis": 1.23, "tilted-disc": 1.4, "parallel-slab": 1.5,
          "strips": 1.5}

# The classes' default depths [mm] (lesion_classes), around which --draw varies them.
DEPTHS = {"torus": 64.0, "blob": 64.0, "deadzone-shell": 47.0, "pocket": 63.0, "small-offaxis": 60.0,
          "partly-out": 35.0, "partly-far": 89.0}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--classes", help=f"comma-separated, of {', '.join(LESION_CLASSES)}")
    parser.add_argument("--scenarios", default="default,cup", help="default (hole 0) and/or cup (hole auto)")
    parser.add_argument("--scale", type=float, default=1.0, help="scales every lesion (1: full size)")
    parser.add_argument("--voxel-mm", type=lambda t: tuple(float(x) for x in t.split(",")), default=(0.5,),
                        help="voxel edge [mm], or three edges x,y,z (CT-like: 0.6,0.6,1.25)")
    parser.add_argument("--speed", type=float, help="sweep speed [mm/s] (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument(
        "--draw",
        type=int,
        default=0,
        help="instead of one lesion per class: N lesions of random classes (of --classes), each "
        "with a random seed, size (0.7-1.3 x the cohort's) and depth (+-5 mm), drawn from --seed",
    )
    args = parser.parse_args()
    names = args.classes.split(",") if args.classes else list(LESION_CLASSES)
    # (row label, class, seed, scale, depth [mm] or None: the class's)
    cases = [(name, name, args.seed, args.scale * SCALES.get(name, 1.0), None) for name in names]
    if args.draw:
        rng = random.Random(args.seed)
        cases = []
        for _ in range(args.draw):
            name = rng.choice(names)
            seed, factor = rng.randrange(1000, 1_000_000), rng.uniform(0.7, 1.3)
            depth = DEPTHS.get(name, 62.0) + rng.uniform(-5.0, 5.0)
            label = f"{name} (seed {seed}, x{factor:.2f}, {depth:.1f} mm)"
            cases.append((label, name, seed, args.scale * factor * SCALES.get(name, 1.0), depth))
    scenarios = {"default": (load_scenario(), 0), "cup": (load_scenario(CUP), "auto")}
    head = (
        "| lesion | scenario | mL | holes | reachable | cuttable | achieved | achieved / reachable | "
        "achieved / cuttable | over-cut % | skipped lanes | parts / transits | tip p95 [mm] | infeasible | "
        "RCM max [mm] | warnings | time [s] |"
    )
    print(head)
    print("|" + "---|" * (head.count("|") - 1), flush=True)
    eff, ratio, bad, refused = [], [], [], []
    voxel = args.voxel_mm if len(args.voxel_mm) == 3 else args.voxel_mm[0]
    for label, name, seed, scale, depth in cases:
        for which in args.scenarios.split(","):
            scenario, hole = scenarios[which]
            lesion = class_lesion(
                name, scenario.hole(), seed=seed, voxel_mm=voxel, scale=scale, depth_mm=depth
            )
            t0 = time.perf_counter()
            try:
                result = run_sweep(
                    scenario, lesion, hole=hole, speed=None if args.speed is None else args.speed * 1e-3
                )
            except RcmSnakeError as err:  # the CLI's exit 2 (e.g. nothing cuttable): a row of its own
                refused.append(f"{label}/{which}")
                print(f"| {label} | {which} | refused: {err} |", flush=True)
                continue
            wall = time.perf_counter() - t0
            c = result.coverage
            e, q = c["achieved_over_cuttable"], c["achieved_over_reachable"]
            eff.append(e)
            ratio.append(q)
            over = 100 * c["overcut_ml"] / c["lesion_volume_ml"]
            if (
                e < 0.97
                or over > 1.0
                or c["tip_error_p95_mm"] > 0.2
                or c["infeasible_ticks"]
                or (e < 0.9 and not c["warnings"])
            ):
                bad.append(f"{label}/{which}")
            holes = "+".join(str(h["hole_index"]) for h in c["holes_used"])
            print(
                f"| {label} | {which} | {c['lesion_volume_ml']:.2f} | {holes} | "
                f"{100 * c['reachable_fraction']:.1f} % | {100 * c['cuttable_fraction']:.1f} % | "
                f"{100 * c['achieved_fraction']:.1f} % | {q:.3f} | {e:.3f} | "
                f"{over:.3f} | {len(c['skipped_lanes'])} | {len(c['components'])} / {len(c['transits'])} | "
                f"{c['tip_error_p95_mm']:.4f} | {c['infeasible_ticks']} | {c['rcm_dist_max_mm']:.3f} | "
                f"{len(c['warnings'])} | {wall:.1f} |",
                flush=True,
            )
    if eff:
        print(
            f"achieved / cuttable: median {statistics.median(eff):.3f}, worst {min(eff):.3f}; "
            f"achieved / reachable: median {statistics.median(ratio):.3f}, worst {min(ratio):.3f}; "
            f"{len(eff)} runs"
        )
    else:
        print("no run completed")
    print("all targets met" if not bad else f"targets missed: {', '.join(bad)}")
    if refused:  # the sweep's one-line error, as the CLI gives it: no ratio to measure
        print(f"refused (exit 2 in the CLI): {', '.join(refused)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
