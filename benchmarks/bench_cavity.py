"""The growing-cavity sweep where the cavity can grow: a tube thinner than the cutter.

    .venv/bin/python benchmarks/bench_cavity.py                       # 12 mm ball, 2 mm tube
    .venv/bin/python benchmarks/bench_cavity.py --radius-mm 4.5 --depth-mm 67.5 --channel-mm 66

The published 6 mm tube cannot follow a 4 mm burr (README, "The growing cavity"), so the
mechanism is measured with a 2 mm tube and shaft (``sdm_diameter_mm = 2``), a channel of
3 mm radial clearance drilled ``--channel-mm`` deep (3 mm into the ball), the default
2 mm cutter, 1 mm voxels, 20 mm/s, through hole 0 of the default scenario: the waves, what
they removed, cleared reach (the fixpoint, planning/cleared_reach.py) against the static
collision-aware reach, and the check of every executed tick against its wave's F.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

from shared_helpers import ball_lesion  # noqa: E402

from rcmsnake.planning.cleared_reach import cleared_reach  # noqa: E402
from rcmsnake.planning.freespace import CollisionSettings  # noqa: E402
from rcmsnake.planning.tip_workspace import ReachLimits  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius-mm", type=float, default=6.0)
    parser.add_argument("--depth-mm", type=float, default=69.0, help="the ball's centre on hole 0's axis")
    parser.add_argument("--channel-mm", type=float, default=67.0, help="channel_depth_mm")
    parser.add_argument("--speed", type=float, default=20.0, help="[mm/s]")
    args = parser.parse_args()
    sc = load_scenario().with_overrides(
        collision={"enabled": True, "body_in": "cleared", "sdm_diameter_mm": 2.0, "channel_clearance_mm": 3.0,
                   "channel_depth_mm": args.channel_mm},
        path={"speed_mm_s": args.speed}, lesion={"voxel_mm": 1.0})
    lesion = ball_lesion(sc.hole(), [((0, 0, args.depth_mm), args.radius_mm)], 1e-3, pad=5)
    t0 = time.perf_counter()
    res = run_sweep(sc, lesion, hole=0)
    t_sweep = time.perf_counter() - t0
    c, b = res.coverage, res.coverage["collision"]
    t0 = time.perf_counter()
    cr = cleared_reach(CollisionSettings.from_scenario(sc), sc.sdm(), ReachLimits.from_scenario(sc), lesion,
                       sc.hole(), 0, sc.settings.lesion.cutter_radius)
    t_reach = time.perf_counter() - t0
    left = {k: round(100 * v["fraction"], 1) for k, v in b["left"].items()}
    print(f"lesion {c['lesion_volume_ml']:.3f} mL; tip-only reach {100 * c['reachable_fraction']:.1f} %, "
          f"collision-aware reach (lesion) {100 * b['collision_free_reachable_fraction']:.1f} %, "
          f"cleared reach {100 * cr.fraction:.1f} % (rounds {list(cr.rounds)}, "
          f"{'converged' if cr.converged else 'NOT converged'}, {t_reach:.0f} s)")
    ratio = b["achieved_over_collision_free_cuttable"]
    print(f"waves {b['waves']['count']} (stopped: {b['waves']['stopped']}); collision-free cuttable "
          f"{100 * b['collision_free_cuttable_fraction']:.1f} %, "
          f"achieved {100 * c['achieved_fraction']:.1f} %, "
          f"ratio {'—' if ratio is None else f'{ratio:.3f}'}; left {left}")
    print(f"bone cut {b['bone_cut_mm3']:.1f} mm^3; "
          f"body beyond its wave's F {b['body_penetration_max_mm']:.3f} mm "
          f"max over {b['ticks_checked']} ticks ({b['ticks_beyond_0.05mm']} beyond 0.05 mm); least clearance "
          f"body {b['body_clearance_min_mm']['body']:.3f} mm, "
          f"shaft {b['body_clearance_min_mm']['shaft']:.3f} mm; "
          f"infeasible ticks {res.metrics['infeasible_ticks']}; sweep {t_sweep:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
