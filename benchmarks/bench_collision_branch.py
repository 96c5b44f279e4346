"""Where a collision-aware sweep's admissible set loses what collision-aware reach allows.

    .venv/bin/python benchmarks/bench_collision_branch.py                        # the example lesion
    .venv/bin/python benchmarks/bench_collision_branch.py --lesion ellipsoid:7:2.06 --tips 300

Plans the sweep's bone model through hole 0 of the default scenario with ``[collision]
enabled`` (0.5 mm voxels, 2 mm cutter), takes the cutter centres the plan's lesion rule
admits with the cutter off bone, keeps those at which some configuration of reach's whole
2-D family (cable, gamma) has shaft and body in F (collision-aware reach's search,
:class:`~rcmsnake.planning.collision_search.CollisionSearch`, reach's field), draws ``--tips`` of
them (seeded), and says for what share of them, rule after rule:

1. the family, searched again densely (64 cables, up to 64 gammas each), finds a clear
   configuration within 3 degrees of gamma = 0 (the sweep's branch; a sanity check of the
   search: it must be all of them);
2. the branch (gamma = 0, every cable of the model's table) has a configuration clear by F's
   exact field (``FreeSpace.clearance``; the family's bound uses reach's);
3. ... clear by the controller's distance (the free-space fixture's certified field, which
   never lies above the exact distance to the voxelised bone), the one the guarantee holds;
4. ... clear by the waypoint margin (``WAYPOINT_MARGIN``, the path builder's check);
5. ... clear by the admissible set's margin (``SweepBone.bone_margin``), at the tip itself;
6. the plan's admissible bone term (the table, interpolated) admits it.

The gap between 1 and 2 is what planning on the branch alone costs and the balls'
over-cover of a tube tilted in the channel (which reach's field offsets, F's exact field
does not); 2 -> 3 the distance's certification; 3 -> 6 the plan's margins and its table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from rcmsnake.planning.lesion import load_lesion  # noqa: E402
from rcmsnake.planning.lesion_classes import class_lesion  # noqa: E402
from rcmsnake.planning.sweep import plan_sweep  # noqa: E402
from rcmsnake.planning.sweep_collision import WAYPOINT_MARGIN, bone_of  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402

EXAMPLE = ROOT / "examples" / "lesion_lobed.stl"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lesion", metavar="CLASS:SEED:SCALE", help="a class lesion (default: the example)")
    parser.add_argument("--tips", type=int, default=400, help="collision-free tips drawn")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sc = load_scenario().with_overrides(collision={"enabled": True})
    if args.lesion:
        name, seed, scale = args.lesion.split(":")
        lesion = class_lesion(name, sc.hole(), seed=int(seed), scale=float(scale), voxel_mm=0.5)
    else:
        opts = sc.data["lesion"]
        margin = (opts["cutter_radius_mm"] + opts["overcut_tolerance_mm"]) * 1e-3 + 2 * opts["voxel_mm"] * 1e-3
        lesion = load_lesion(EXAMPLE, hole=sc.hole(), voxel=0.5e-3, margin=margin)
    t0 = time.perf_counter()
    b = bone_of(plan_sweep(sc, lesion, hole_index=0))
    m = b.model
    p = b.hole.to_hole(b.cutter_centres())
    search = b.family_search()
    family = search.free_tips(p)
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(np.flatnonzero(family), size=min(args.tips, int(family.sum())), replace=False)
    q = p[pick]
    # 1. The family, densely, near gamma = 0.
    search.cables_per_tip, search.max_gammas = 64, 64
    ti, cj, d, u, e = search._families(q)
    ok = np.zeros(len(ti), dtype=bool)
    for s in range(0, len(ti), 20000):
        ok[s:s + 20000] = search._free(cj[s:s + 20000], d[s:s + 20000], u[s:s + 20000], e[s:s + 20000])
    qh = q / np.linalg.norm(q, axis=1)[:, None]
    a = np.array([0.0, 0.0, 1.0])[None] - qh[:, 2:3] * qh
    a /= np.linalg.norm(a, axis=1)[:, None]
    bb = np.cross(qh, a)
    w = u - np.sum(u * qh[ti], axis=1)[:, None] * qh[ti]
    gamma = np.arctan2(np.sum(w * bb[ti], axis=1), np.sum(w * a[ti], axis=1))
    near0 = np.zeros(len(q), dtype=bool)
    near0[np.unique(ti[ok & (np.abs(gamma) <= np.radians(3.0))])] = True
    found = np.zeros(len(q), dtype=bool)
    found[np.unique(ti[ok])] = True

    # 2-5. The branch over every cable, by F's field and by the controller's distance.
    def best(distance) -> np.ndarray:
        keep = b._distance
        b._distance = distance
        try:
            out = np.full(len(q), -np.inf)
            for k in range(len(m.cables)):
                c = b.clearance(q, np.full(len(q), k))
                out = np.fmax(out, c)
            return out
        finally:
            b._distance = keep

    def field(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=float)
        return b.space.clearance(pts.reshape(-1, 3)).reshape(pts.shape[:-1])

    by_field = best(field)
    by_ctrl = best(b._distance)
    plan_ok = b.margin(q) >= 0.0
    n = len(q)
    print(f"{n} collision-free tips of {int(family.sum())} (of {len(p)} cutter centres), "
          f"F's cells {1e3 * float(b.space.cell.max()):.2f} mm, certified up to {1e3 * b.space.allowance:.3f} mm below; "
          f"{time.perf_counter() - t0:.0f} s")
    print("| rule | share of the family's collision-free tips |")
    print("|---|---|")
    rows = [("the dense family search finds a clear configuration (sanity)", found.mean()),
            ("... within 3 deg of gamma = 0 (the branch)", near0.mean()),
            ("the branch, every cable: clear by F's field", np.mean(by_field >= 0.0)),
            ("... clear by the controller's distance", np.mean(by_ctrl >= 0.0)),
            (f"... by the waypoint margin ({1e3 * WAYPOINT_MARGIN:.3g} mm)",
             np.mean(by_ctrl >= WAYPOINT_MARGIN)),
            (f"... by the admissible set's margin ({1e3 * b.bone_margin:.3g} mm)",
             np.mean(by_ctrl >= b.bone_margin)),
            ("the plan's admissible bone term (its table) admits it", plan_ok.mean())]
    for what, v in rows:
        print(f"| {what} | {100 * float(v):.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
