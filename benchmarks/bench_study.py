"""Benchmark of ``rcmsnake study`` on Dask distributed (README "Studies", targets of issue 21).

Measures, each with the machine's load average (``os.getloadavg``) before and after:

1. the speed-up of a 16-sweep study (4 phantoms x 4 designs), 2 workers against 1
   (target >= 1.7x on a 2-core machine);
2. the engine's overhead per job: a study of trivial jobs (a worker function that returns
   at once) through the same runner, progress and table writer (target <= 50 ms per job);
3. a 100-reach study (5 phantoms x 20 designs, default voxels) on 2 workers (target <= 2 min).

Times are the study's own (``StudyResult.elapsed_s``: from a connected cluster to the
written table); starting the cluster is reported apart. Run:
``python benchmarks/bench_study.py [--only speedup|overhead|reach100] [--trivial-jobs N]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from rcmsnake.study import run_study
from rcmsnake.study.runner import connect
from rcmsnake.study.work import Outcome

PHANTOMS = textwrap.dedent("""
    phantoms = [
        {shape = "lobed", seeds = [1, 2], volume_ml = 2.0, centre_mm = [2.0, 1.0, 50.0]},
        {shape = "multilobe", seeds = [3], volume_ml = 3.0, centre_mm = [-2.0, 2.0, 52.0]},
        {shape = "ellipsoid", seeds = [4], volume_ml = 2.0, centre_mm = [3.0, -2.0, 48.0]},
        {shape = "tilted", seeds = [5], volume_ml = 2.0, centre_mm = [0.0, 0.0, 50.0], tilt_deg = 40.0},
    ]
""")

SWEEPS = """
[study]
name = "bench-sweeps"
jobs = ["sweep"]
[scenario]
set = {"lesion.voxel_mm" = 1.0}
[lesions]
phantoms = [
    {shape = "lobed", seeds = [1, 2], volume_ml = 1.0, centre_mm = [2.0, 1.0, 50.0], subdivisions = 3},
    {shape = "ellipsoid", seeds = [3, 4], volume_ml = 1.0, centre_mm = [0.0, 0.0, 48.0], subdivisions = 3},
]
[grid]
"lesion.cutter_radius_mm" = [1.5, 2.0]
"path.speed_mm_s" = [8.0, 10.0]
"""

REACH100 = f"""
[study]
name = "bench-reach100"
jobs = ["reach"]
[lesions]
{PHANTOMS}
[grid]
"fixtures.cone_max_deg" = [15.0, 20.0, 25.0, 30.0, 35.0]
"lesion.cutter_radius_mm" = [1.0, 1.5, 2.0, 2.5]
"""


def trivial_study(jobs: int) -> str:
    cones = ", ".join(f"{10.0 + 20.0 * k / jobs:.6f}" for k in range(jobs))
    return f"""
[study]
name = "bench-trivial"
jobs = ["reach"]
[lesions]
phantoms = [{{shape = "lobed", seeds = [1], volume_ml = 0.5, subdivisions = 1}}]
[grid]
"fixtures.cone_max_deg" = [{cones}]
"""


def _spin(count: int) -> float:
    start = time.perf_counter()
    x = 0
    for i in range(count):
        x += i
    return time.perf_counter() - start


def free_parallelism() -> str:
    """A control without Dask or rcmsnake: a CPU-bound loop alone, then two at once in two
    processes. On an idle 2-core machine both take the same time (2 cores free); on a shared
    one the pair is slower, and no study can beat the ratio printed."""
    import multiprocessing

    alone = _spin(6_000_000)
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_spin, [1, 1], chunksize=1)  # both up, this module imported, before the clock
        start = time.perf_counter()
        pool.map(_spin, [6_000_000, 6_000_000], chunksize=1)
        pair = time.perf_counter() - start
    return (f"control: a loop alone {alone:.2f} s, two at once {pair:.2f} s: at most "
            f"{2 * alone / pair:.2f}x from 2 processes now")


def trivial_job(job, lesion_bytes, files, keep_runs=False):
    """A job that does nothing: what remains of a study's time is the engine's."""
    return Outcome("ok", None, 0.0, {"trivial.len": len(lesion_bytes)})


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def occupancy(result, workers: int) -> str:
    """The share of the workers' time spent in jobs: sum of the rows' wall_s over
    workers x elapsed. Near 1: the engine kept every worker busy (a low speed-up is then
    the machine's: other processes taking the cores), well below 1: the engine's overhead."""
    import pyarrow.parquet as pq

    walls = pq.read_table(result.out_dir / "results.parquet", columns=["wall_s"]).column(0).to_pylist()
    busy = sum(walls) / (workers * result.elapsed_s)
    return f"worker occupancy {busy:.2f}, mean job {sum(walls) / len(walls):.2f} s"


def study(text: str, folder: Path, workers: int, **options) -> tuple[float, float, object]:
    path = folder / "study.toml"
    path.write_text(text, encoding="utf-8")
    start = time.perf_counter()
    engine = connect(workers=workers)
    started = time.perf_counter() - start
    try:
        result = run_study(path, out=folder / f"out-{workers}", engine=engine, plots=False,
                           progress=False, **options)
    finally:
        engine.close()
    return started, result.elapsed_s, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["speedup", "overhead", "reach100"])
    parser.add_argument("--trivial-jobs", type=int, default=200)
    args = parser.parse_args()
    print(f"{load()}; python {sys.version.split()[0]}")
    with tempfile.TemporaryDirectory(prefix="bench-study-") as tmp:
        base = Path(tmp)
        if args.only in (None, "speedup"):
            print(free_parallelism())
            times = {}
            for workers in (1, 2):
                folder = base / f"sweeps-{workers}"
                folder.mkdir()
                before = load()
                started, elapsed, result = study(SWEEPS, folder, workers)
                assert result.ok == 16, result
                times[workers] = elapsed
                print(f"16-sweep study, {workers} worker(s): {elapsed:.1f} s (cluster start {started:.1f} s; "
                      f"{result.ok} ok; {occupancy(result, workers)}) [{before} -> {load()}]")
            print(f"speed-up 2 vs 1 workers: {times[1] / times[2]:.2f}x (target >= 1.7x)")
            print(free_parallelism())
        if args.only in (None, "overhead"):
            for workers in (1, 2):
                folder = base / f"trivial-{workers}"
                folder.mkdir()
                before = load()
                started, elapsed, result = study(trivial_study(args.trivial_jobs), folder, workers,
                                                 function=trivial_job)
                assert result.ok == args.trivial_jobs, result
                print(f"{args.trivial_jobs} trivial jobs, {workers} worker(s): {elapsed:.2f} s = "
                      f"{1e3 * elapsed / args.trivial_jobs:.1f} ms per job (target <= 50 ms) "
                      f"[{before} -> {load()}]")
        if args.only in (None, "reach100"):
            folder = base / "reach100"
            folder.mkdir()
            before = load()
            started, elapsed, result = study(REACH100, folder, 2)
            print(f"100-reach study (5 lesions x 20 designs), 2 workers: {elapsed:.1f} s "
                  f"(target <= 120 s; cluster start {started:.1f} s; {result.ok} ok, {result.failed} failed; "
                  f"{occupancy(result, 2)}) [{before} -> {load()}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
