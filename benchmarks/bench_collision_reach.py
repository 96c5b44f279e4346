"""Time collision-aware reach and check its search against an independent dense sampler.

Run: ``python benchmarks/bench_collision_reach.py`` (``--quick``: timing only).

1. Timing: the example lesion (examples/lesion_lobed.stl, 10 mL) at 0.5 mm voxels through
   the 3-hole cup (examples/cup_3holes.toml) with ``[collision] enabled``: the tip-only
   reach, then the collision-aware part (free space and distance field per hole, the
   search for the SDM and the rigid tool). Only hole 0's axis meets this lesion (holes 1
   and 2 get no channel), so a second case adds a free-space mask (a 60 x 60 x 72 mm
   void behind the cup) under which all three holes are searched. Best of two.
2. Accuracy: tips near two overlapping balls (15 and 8 mm), at random: the library's
   verdict (some (cable, gamma) configuration is free) against tests/dense_collision.py,
   whose tube surface points are tested for membership in F (no distance field, the full
   roll circle, cables over the whole range); and on a second lesion (balls of 14 and 9 mm
   elsewhere) and seed, which the body's end cover was not tuned on.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from dense_collision import DenseCollisionCheck, dense_check_tips  # noqa: E402
from shared_helpers import ball_lesion  # noqa: E402
from test_collision_reach import _box_mask  # noqa: E402

from rcmsnake.kinematics.body import BodyModel  # noqa: E402
from rcmsnake.planning.collision_reach import CollisionSearch, collision_reach  # noqa: E402
from rcmsnake.planning.freespace import CollisionSettings  # noqa: E402
from rcmsnake.planning.lesion import load_lesion  # noqa: E402
from rcmsnake.planning.reach import ReachLimits, reach  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402

EXAMPLE = ROOT / "examples" / "lesion_lobed.stl"
CUP = ROOT / "examples" / "cup_3holes.toml"


def best_of(fn, repeats=2):
    """Best wall time, the CPU time of that run (the machine is shared) and the result."""
    times, result = [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    wall, cpu = min(times)
    return wall, cpu, result


def timing() -> None:
    sc = load_scenario(CUP).with_overrides(collision={"enabled": True})
    lesion = load_lesion(EXAMPLE, hole=sc.hole(), voxel=0.5e-3)
    settings = CollisionSettings.from_scenario(sc)
    limits = ReachLimits.from_scenario(sc)
    t_tip, c_tip, rep = best_of(lambda: reach(sc, lesion, collision=False))
    for name, mask in (("example", None),
                       ("example + free-space void", _box_mask(sc.hole(), (-30, -30, 3), (30, 30, 75), 0.5e-3,
                                                               lesion))):
        def run(mask=mask):
            return collision_reach(settings, sc.sdm(), limits, lesion, list(rep.holes), rep.cutter_radius,
                                   free_space=mask)

        t_col, c_col, cr = best_of(run)
        searched = [h.index for h in cr.holes if h.message is None]
        fr = ", ".join(f"hole {h.index}: {h.reachable.mean() * 100:.1f} % "
                       f"(rigid {h.rigid_reachable.mean() * 100:.1f} %)" for h in cr.holes)
        print(f"{name}: {lesion.volume * 1e6:.1f} mL, {lesion.voxel_count} voxels, holes searched {searched}")
        print(f"  tip-only reach {t_tip:.2f} s (CPU {c_tip:.2f} s); collision-aware part {t_col:.2f} s "
              f"(CPU {c_col:.2f} s); whole {t_tip + t_col:.2f} s, CPU {c_tip + c_col:.2f} s (target <= 20 s)")
        print(f"  collision-free: {fr}")


ACCURACY_CASES = (
    ("two balls (15, 8 mm), seed 11", [((0, 0, 62), 15), ((9, 9, 70), 8)], 11),
    ("two other balls (14, 9 mm), seed 23", [((0, 0, 60), 14), ((-8, 6, 72), 9)], 23),
)


def accuracy(n: int) -> None:
    sc = load_scenario().with_overrides(collision={"enabled": True})
    for name, balls, seed in ACCURACY_CASES:
        lesion = ball_lesion(sc.hole(), balls, 0.5e-3)
        fs, sdm, limits, settings, q = dense_check_tips(sc, lesion, n, seed=seed)
        print(f"{name}:")
        for rigid in (False, True):
            t0 = time.perf_counter()
            body = BodyModel(sdm, settings.sdm_radius)
            mine = CollisionSearch(fs, body, limits, rigid=rigid).free_tips(q)
            t1 = time.perf_counter()
            dense = DenseCollisionCheck(sdm, limits, settings, fs, rigid=rigid)
            theirs = np.array([dense.tip_free(p) for p in q])
            t2 = time.perf_counter()
            print(f"  {'rigid' if rigid else 'SDM'}: {len(q)} tips, library {mine.mean() * 100:.1f} % free "
                  f"({t1 - t0:.1f} s), dense {theirs.mean() * 100:.1f} % ({t2 - t1:.1f} s): difference "
                  f"{(mine.mean() - theirs.mean()) * 100:+.1f} pp, {np.count_nonzero(mine != theirs)} tips "
                  f"differ ({np.count_nonzero(theirs & ~mine)} free by the dense sampler only; body: "
                  f"{body.end_points} end samples, overshoot {body.overshoot * 1e3:.2f} mm)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="timing only")
    parser.add_argument("--tips", type=int, default=300, help="tips of the dense check")
    args = parser.parse_args()
    timing()
    if not args.quick:
        accuracy(args.tips)


if __name__ == "__main__":
    main()
