"""Collision-aware sweeps on the example lesion and the lesion-class cohort: the published
baselines table of the README.

    .venv/bin/python benchmarks/bench_collision_sweep.py                  # example + every class
    .venv/bin/python benchmarks/bench_collision_sweep.py --classes ellipsoid,blob --no-example
    .venv/bin/python benchmarks/bench_collision_sweep.py --body-in cleared   # the growing cavity
    .venv/bin/python benchmarks/bench_collision_sweep.py --reach-only    # the reach columns alone
    .venv/bin/python benchmarks/bench_collision_sweep.py --classes ellipsoid,tilted-pancake,thin-layer,blob,pocket \
        --lesion open-pocket:4:1.3                                        # the README's table

Every lesion goes through hole 0 of the default scenario with ``[collision] enabled``
(``body_in = "lesion"``, the bone not to be cut): the channel is drilled along hole 0's
axis, so a lesion the axis misses is reached by nothing (a row says so). The classes are
those of ``benchmarks/bench_sweep.py`` at its sizes (seed 7, 0.5 mm voxels); the example
is ``examples/lesion_lobed.stl`` (10 mL). Per lesion: the tip-only reach (cutter), the
collision-aware reach of the SDM and of the rigid tool (the 2-D family of
configurations, planning/collision_reach.py), what the sweep's branch can cut with shaft
and body in F (collision-free cuttable), what the whole family could (family cuttable:
collision-aware reach's field; certified: the controller's distance, F's certified field),
what the true tip removed, its share of each, the bone
cut and the body's largest penetration into bone over every executed tick. Targets (issue
17): achieved / collision-free cuttable >= 0.95 median; bone_cut_mm3 = 0; no body sample
beyond 0.05 mm into bone. Times are wall times of ``run_sweep`` on this shared machine.

``--body-in cleared``: the growing-cavity sweep (simulation/sweep_cavity.py) and cleared
reach (planning/cleared_reach.py, the fixpoint of the growing cavity on the 2-D family),
with the waves executed and the volume left because the body would have to pass through
uncut lesion. Every executed tick's body is checked against the F of its wave, which lies
inside what the true tip cut before it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_sweep import SCALES  # noqa: E402

from rcmsnake.errors import UnreachableError  # noqa: E402
from rcmsnake.planning.lesion import load_lesion  # noqa: E402
from rcmsnake.planning.lesion_classes import LESION_CLASSES, class_lesion  # noqa: E402
from rcmsnake.planning.reach import reach  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402

EXAMPLE = ROOT / "examples" / "lesion_lobed.stl"


def pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--classes", help=f"comma-separated, of {', '.join(LESION_CLASSES)}")
    parser.add_argument("--no-example", action="store_true", help="skip the example lesion")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--lesion", action="append", metavar="CLASS:SEED:SCALE",
                        help="a further class lesion at its own seed and scale (repeatable), e.g. open-pocket:4:1.3")
    parser.add_argument("--body-in", choices=["lesion", "cleared"], default="lesion")
    parser.add_argument("--reach-only", action="store_true",
                        help="only the reach columns (tip-only, collision-aware SDM and rigid), no sweep")
    args = parser.parse_args()
    names = args.classes.split(",") if args.classes else ([] if args.lesion else list(LESION_CLASSES))
    sc = load_scenario().with_overrides(collision={"enabled": True, "body_in": args.body_in})
    cleared = args.body_in == "cleared"
    opts = sc.data["lesion"]
    margin = (opts["cutter_radius_mm"] + opts["overcut_tolerance_mm"]) * 1e-3 + 2 * opts["voxel_mm"] * 1e-3
    lesions = []
    if not args.no_example:
        lesions.append(("example", lambda: load_lesion(EXAMPLE, hole=sc.hole(), voxel=0.5e-3, margin=margin)))
    for name in names:
        lesions.append((name, lambda n=name: class_lesion(n, sc.hole(), seed=args.seed, scale=SCALES.get(n, 1.0),
                                                          voxel_mm=0.5)))
    for spec in args.lesion or ():
        try:
            name, seed, scale = spec.split(":")
            seed_i, scale_f = int(seed), float(scale)
        except ValueError:
            parser.error(f"--lesion {spec!r}: expected CLASS:SEED:SCALE")
        lesions.append((f"{name} (seed {seed_i}, scale {scale_f:g})",
                        lambda n=name, a=seed_i, b=scale_f: class_lesion(n, sc.hole(), seed=a, scale=b, voxel_mm=0.5)))
    if args.reach_only:
        print("| lesion | mL | tip-only reach | collision-free reach SDM | collision-free reach rigid | "
              "time [s] |")
        print("|---|---|---|---|---|---|", flush=True)
        for name, make in lesions:
            lesion = make()
            t0 = time.perf_counter()
            rep = reach(sc, lesion)
            h, ch = rep.holes[0], rep.collision.hole(0)
            print(f"| {name} | {lesion.volume * 1e6:.2f} | {pct(float(h.reachable.mean()))} | "
                  f"{pct(float(ch.reachable.mean()))} | {pct(float(ch.rigid_reachable.mean()))} | "
                  f"{time.perf_counter() - t0:.1f} |", flush=True)
        return 0
    head = ("| lesion | mL | tip-only reach | collision-free reach SDM | collision-free reach rigid | "
            "collision-free cuttable (branch) | family cuttable | achieved | achieved / collision-free cuttable | "
            "achieved / family cuttable | certified family cuttable | achieved / certified family cuttable | "
            "bone cut [mm³] | "
            "body penetration max [mm] | tip error p95 [mm] | infeasible ticks | ticks | time [s] |"
            + (" cleared reach | waves | left: uncut lesion |" if cleared else ""))
    print(head)
    print("|" + "---|" * (head.count("|") - 1), flush=True)
    ratios, fam_ratios, cert_ratios, bone, pen = [], [], [], [], []
    for name, make in lesions:
        lesion = make()
        t0 = time.perf_counter()
        extra = ""
        if cleared:
            from rcmsnake.planning.cleared_reach import cleared_reach
            from rcmsnake.planning.freespace import CollisionSettings
            from rcmsnake.planning.tip_workspace import ReachLimits

            t1 = time.perf_counter()
            cr = cleared_reach(CollisionSettings.from_scenario(sc), sc.sdm(), ReachLimits.from_scenario(sc),
                               lesion, sc.hole(), 0, sc.settings.lesion.cutter_radius)
            state = "converged" if cr.converged else "NOT converged"
            extra = (f" {pct(cr.fraction)} (rounds {list(cr.rounds)}, {state}, "
                     f"{time.perf_counter() - t1:.0f} s) |")
            t0 = time.perf_counter()
        try:
            res = run_sweep(sc, lesion, hole=0)
        except UnreachableError as err:
            # Nothing to sweep with the body in F: the reach alone (tip-only and collision-aware).
            rep = reach(sc, lesion)
            h, ch = rep.holes[0], rep.collision.hole(0)
            why = ch.message or str(err).split(": ", 1)[-1]
            print(f"| {name} | {lesion.volume * 1e6:.2f} | {pct(float(h.reachable.mean()))} | "
                  f"{pct(float(ch.reachable.mean()))} | {pct(float(ch.rigid_reachable.mean()))} | "
                  f"0 % | — | 0 % | — | — | — | — | 0 | — | — | — | 0 | {time.perf_counter() - t0:.1f} |{extra}  ({why[:150]})",
                  flush=True)
            continue
        dt = time.perf_counter() - t0
        c = res.coverage
        b = c["collision"]
        r = b["achieved_over_collision_free_cuttable"]
        rf = b["achieved_over_family_cuttable"]
        rc = b["achieved_over_certified_family_cuttable"]
        if r is not None:
            ratios.append(r)
        if rf is not None:
            fam_ratios.append(rf)
        if rc is not None:
            cert_ratios.append(rc)
        bone.append(b["bone_cut_mm3"])
        pen.append(b["body_penetration_max_mm"] or 0.0)
        print(f"| {name} | {c['lesion_volume_ml']:.2f} | {pct(c['reachable_fraction'])} | "
              f"{pct(b['collision_free_reachable_fraction'])} | "
              f"{pct(b['collision_free_rigid_reachable_fraction'])} | "
              f"{pct(b['collision_free_cuttable_fraction'])} | {pct(b['family_cuttable_fraction'])} | "
              f"{pct(c['achieved_fraction'])} | {'—' if r is None else f'{r:.3f}'} | "
              f"{'—' if rf is None else f'{rf:.3f}'} | {pct(b['certified_family_cuttable_fraction'])} | "
              f"{'—' if rc is None else f'{rc:.3f}'} | {b['bone_cut_mm3']:.1f} | "
              f"{b['body_penetration_max_mm']:.3f} | {c['tip_error_p95_mm']:.4f} | {c['infeasible_ticks']} | "
              f"{b['ticks_checked']} | {dt:.1f} |" + (
                  f"{extra} {b['waves']['count']} ({b['waves']['stopped'][:60]}) | "
                  f"{pct(b['left']['blocked_by_uncut_lesion']['fraction'])} |" if cleared else ""),
              flush=True)
    if ratios:
        print(f"\nachieved / collision-free cuttable: median {statistics.median(ratios):.3f}, "
              f"worst {min(ratios):.3f} over {len(ratios)} runs (target: median >= 0.95); "
              f"bone cut max {max(bone):.1f} mm³ (target 0); body penetration max {max(pen):.3f} mm "
              f"(target <= 0.05)")
    for what, vals in (("family cuttable", fam_ratios), ("certified family cuttable", cert_ratios)):
        if vals:
            print(f"achieved / {what}: median {statistics.median(vals):.3f}, worst {min(vals):.3f} "
                  f"over {len(vals)} runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
