"""Where a sweep's time goes: per-phase wall and CPU time of ``run_sweep`` (issue 16's speed targets).

    .venv/bin/python benchmarks/bench_sweep_time.py                    # every case
    .venv/bin/python benchmarks/bench_sweep_time.py --cases 10ml,cup   # some
    .venv/bin/python benchmarks/bench_sweep_time.py --profile 10ml     # cProfile's top functions too
    .venv/bin/python benchmarks/bench_sweep_time.py --repeat 3         # each case 3 times (a row each)

Cases (2 mm cutter, 0.5 mm voxels, 0.5 mm tolerance, the scenario's 5 mm/s, as ``rcmsnake sweep``):

* ``example``: ``examples/lesion_lobed.stl`` through hole 0 of the default scenario;
* ``10ml``: a 10 mL ``ellipsoid`` of :mod:`rcmsnake.planning.lesion_classes` (seed 7), hole 0;
* ``20ml``: a 20 mL ``blob`` (seed 7), hole 0;
* ``cup``: the example lesion through ``examples/cup_3holes.toml`` with ``--hole auto``;
* ``cup10``: the 10 mL ellipsoid through the 3-hole cup, ``--hole auto``.

The phases are the job's own (its reporter's ``phase`` calls): reach, planning (every hole's
plan, the hole sequence), settling (the runs built), simulating (the closed-loop runs,
their recorders), coverage. Wall time is ``time.perf_counter``; CPU time is the process's
user + system time (``resource.getrusage``), which is what to compare on a shared machine.
Targets (issue 16, wall on this 2-core machine): one hole 10 mL <= 5 s, 20 mL <= 10 s; 10 mL
through the 3-hole cup <= 15 s. The load average is printed with the numbers.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from rcmsnake.planning.lesion import load_lesion  # noqa: E402
from rcmsnake.planning.lesion_classes import class_lesion  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402

EXAMPLE = ROOT / "examples" / "lesion_lobed.stl"
CUP = ROOT / "examples" / "cup_3holes.toml"
# Scales of the classes that give 10 mL (ellipsoid) and 20 mL (blob) at seed 7, 0.5 mm voxels.
CASES = {
    "example": ("example", None, 0),
    "10ml": ("ellipsoid", 2.227, 0),
    "20ml": ("blob", 1.026, 0),
    "cup": ("example", None, "auto"),
    "cup10": ("ellipsoid", 2.227, "auto"),
}


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class PhaseClock:
    """A reporter that times the job's phases (wall and CPU), one entry per phase name."""

    def __init__(self) -> None:
        self.marks: list[tuple[str, float, float]] = []

    def phase(self, name: str, detail: str = "") -> None:
        self.marks.append((name, time.perf_counter(), _cpu()))

    def progress(self, done: int, total: int, unit: str = "") -> None:
        pass

    def totals(self, end_wall: float, end_cpu: float) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        ends = [(w, c) for _, w, c in self.marks[1:]] + [(end_wall, end_cpu)]
        for (name, w0, c0), (w1, c1) in zip(self.marks, ends):
            w, c = out.get(name, (0.0, 0.0))
            out[name] = (w + w1 - w0, c + c1 - c0)
        return out


def lesion_of(case: str, scenario):
    kind, scale, _ = CASES[case]
    if kind == "example":
        opts = scenario.settings.lesion  # as `rcmsnake sweep` reads it
        return load_lesion(EXAMPLE, hole=scenario.hole(), voxel=opts.voxel, margin=opts.sweep_margin)
    return class_lesion(kind, scenario.hole(), seed=7, scale=scale, voxel_mm=0.5)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    parser.add_argument("--profile", help="comma-separated cases to profile with cProfile (top 25 by own time)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs of each case, one row each (a shared machine's noise; compare the minima)")
    args = parser.parse_args()
    names = args.cases.split(",")
    profiled = set(args.profile.split(",")) if args.profile else set()
    for name in names + sorted(profiled - set(names)):
        if name not in CASES:
            parser.error(f"unknown case {name!r}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}   cores: {os.cpu_count()}")
    phases = ("reach", "planning", "settling", "simulating", "coverage")
    head = "| case | mL | holes | " + " | ".join(f"{p} wall / CPU [s]" for p in phases) + \
        " | total wall [s] | total CPU [s] | achieved / cuttable | load (1 min) |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1), flush=True)
    for name in [n for n in names for _ in range(max(1, args.repeat))]:
        scenario = load_scenario(CUP) if CASES[name][2] == "auto" else load_scenario()
        lesion = lesion_of(name, scenario)
        clock = PhaseClock()
        prof = cProfile.Profile() if name in profiled else None
        w0, c0 = time.perf_counter(), _cpu()
        if prof is not None:
            prof.enable()
        result = run_sweep(scenario, lesion, hole=CASES[name][2], reporter=clock)
        if prof is not None:
            prof.disable()
        w1, c1 = time.perf_counter(), _cpu()
        t = clock.totals(w1, c1)
        c = result.coverage
        holes = "+".join(str(h["hole_index"]) for h in c["holes_used"])
        cells = " | ".join(f"{t.get(p, (0.0, 0.0))[0]:.2f} / {t.get(p, (0.0, 0.0))[1]:.2f}" for p in phases)
        print(f"| {name} | {c['lesion_volume_ml']:.2f} | {holes} | {cells} | {w1 - w0:.2f} | {c1 - c0:.2f} | "
              f"{c['achieved_over_cuttable']:.4f} | {os.getloadavg()[0]:.2f} |", flush=True)
        if prof is not None:
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(25)
            print(s.getvalue(), file=sys.stderr)
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(40)
            print(s.getvalue(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
