"""Time the control step with the free-space fixture, and check a run's body.csv from outside.

Run: ``python benchmarks/bench_freespace.py`` (``--quick``: one repetition, fewer checks).

The set-up: the default scenario with ``[collision] enabled`` and a 20 mm ball lesion
around the default path's depth (hole frame (0, 0, 65) mm, 0.5 mm voxels); F = the cup's
inside, the bore, the drilled channel and the ball. The path drives the tip out through the
ball's wall, 10 mm into bone (hole -y, the SDM's bending side), then along the wall (x), at
20 mm/s: the shaft holds at the bore's and the channel's wall, the body slides along the
lesion's. Prints:

1. the step time (``StepResult.step_time``, kinematics + fixtures + solve + exact check) per
   tick of that run, median and p95, and the path it ran on (``Controller.fast_path``:
   "compiled" where the step is compiled -- it calls the fixture's kernel, a
   ``kernel.BufferFixture``, from C -- and whether the fixture's own arithmetic is
   compiled, ``freespace.COMPILED``), beside the same
   scenario without collisions on the Python path and compiled; best of three repetitions
   (lowest median), so a burst of load from another process on the shared machine does not
   decide it; the load average; the fixture's ``culled_misses`` (exact checks where a sample
   without a row came within the safety margin: 0 means the culled rows were inactive);
2. where the fixture's time goes (a new state; the exact margin of a new state; the rows of
   a new state), CPU time (``time.process_time``) as well as wall time;
3. the status counts, and ``body.csv`` of the same run (``simulate``) checked from outside
   the controller: every logged ball's sphere, shrunk by 0.05 mm, must lie in the voxelised
   F (lesion voxels, bore, channel; ``FreeSpace.contains``, no distance field) -- the
   target "body/shaft samples outside F on any executed tick: none beyond 0.05 mm".
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rcmsnake.control import compiled
from rcmsnake.control.fixtures import freespace
from rcmsnake.control.fixtures.freespace import FreeSpaceFixture
from rcmsnake.outputs import simulate
from rcmsnake.planning.freespace import CollisionSettings, FreeSpace
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.loop import build_run, run_loop

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from shared_helpers import write_ball, write_path  # noqa: E402  (tests/ holds the shared helpers)

PATH_MM = [(0, 0, 68), (0, -30, 66), (15, -30, 66)]


class _Times:
    def __init__(self) -> None:
        self.times: list[float] = []
        self.status: dict[str, int] = {}

    def record(self, rec) -> None:
        self.times.append(rec.step.step_time)
        self.status[rec.step.status.value] = self.status.get(rec.step.status.value, 0) + 1

    def close(self) -> None:
        pass


def time_run(scenario, repeats: int) -> tuple[np.ndarray, dict[str, int], str, int]:
    best = None
    for _ in range(repeats):
        run = build_run(scenario)
        rec = _Times()
        run_loop(run, [rec])
        t = np.array(rec.times)
        fx = next((f for f in run.controller.fixtures if isinstance(f, FreeSpaceFixture)), None)
        misses = fx.culled_misses if fx is not None else 0
        if best is None or np.median(t) < np.median(best[0]):
            best = (t, rec.status, run.controller.fast_path, misses)
    return best  # type: ignore[return-value]


def _median_us(fn, n: int = 300, clock=time.perf_counter) -> float:
    ts = []
    for _ in range(n):
        t0 = clock()
        fn()
        ts.append(clock() - t0)
    return float(np.median(ts)) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repetition, a sampled check")
    args = parser.parse_args()
    repeats = 1 if args.quick else 3
    tmp = Path(tempfile.mkdtemp(prefix="bench_freespace_"))
    ball = write_ball(tmp / "ball.npz")
    csv = tmp / "path.csv"
    write_path(csv, PATH_MM)
    path = {"kind": "csv", "file": str(csv), "frame": "hole", "speed_mm_s": 20.0}
    with_fs = load_scenario(None).with_overrides(collision={"enabled": True, "lesion": str(ball)}, path=path)
    without = load_scenario(None).with_overrides(path=path)

    print(f"1. step time per tick of the into-bone run (best of {repeats} repetitions; load average "
          f"{os.getloadavg()[0]:.1f}; the fixture's arithmetic "
          f"{'compiled' if freespace.COMPILED else 'Python (not compiled)'})")
    rows = []
    t, status, fast, misses = time_run(with_fs, repeats)
    rows.append(("free-space fixture", fast, t, status))
    compiled.set_enabled(False)
    try:
        t0, s0, f0, _ = time_run(without, repeats)
    finally:
        compiled.set_enabled(True)
    rows.append(("no collisions", f0, t0, s0))
    t1, s1, f1, _ = time_run(without, repeats)
    rows.append(("no collisions", f1, t1, s1))
    print(f"  {'set-up':20s} {'path':58s} {'median us':>10s} {'p95 us':>9s}  statuses")
    for name, where, times, st in rows:
        print(f"  {name:20s} {where[:58]:58s} {np.median(times) * 1e6:10.1f} "
              f"{np.percentile(times, 95) * 1e6:9.1f}  {st}")
    print(f"  culled misses (free-space run): {misses}")

    print("2. the fixture's parts at a state on the wall (median of 300; wall, CPU)")
    run = build_run(with_fs)
    c = run.controller
    fx = next(f for f in c.fixtures if isinstance(f, FreeSpaceFixture))
    state = c.robot.state(run.plant.read(), measured=True)
    target = run.setup.hole.to_world(np.array([0.0, -0.03, 0.066]))
    for _ in range(150):
        state = c.step(state, target).state
    smp = fx.samples(state)
    rows_now = fx.constraint(state, c._ctx)
    print(f"  {len(smp.points)} samples ({int((smp.parts == 0).sum())} shaft), {rows_now.G.shape[0]} rows, "
          f"least clearance {smp.clearance.min() * 1e3:.4f} mm")
    q = state.q.copy()
    for name, fn in (("a new state", lambda: c.robot.state(q, measured=True)),
                     ("+ exact margin", lambda: fx.margin(c.robot.state(q, measured=True))),
                     ("+ rows (constraint)", lambda: fx.constraint(c.robot.state(q, measured=True), c._ctx))):
        print(f"  {name:22s} {_median_us(fn):8.1f} us  {_median_us(fn, clock=time.process_time):8.1f} us")

    print("3. body.csv of `simulate` checked from outside (voxelised F, balls shrunk by 0.05 mm)")
    out = tmp / "run"
    result = simulate(with_fs, out_dir=out, plots=False, viewer=False)
    body = np.loadtxt(out / "body.csv", delimiter=",", skiprows=1)
    hole = with_fs.hole()
    lesion = load_lesion(ball, hole=hole, frame="hole")
    space = FreeSpace(CollisionSettings.from_scenario(with_fs), 0, hole, lesion)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(48, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    pick = np.arange(len(body)) if not args.quick else rng.choice(len(body), 5000, replace=False)
    outside = 0
    for chunk in np.array_split(pick, max(1, len(pick) // 5000)):
        centres = hole.to_hole(body[chunk, 3:6] * 1e-3)
        shrunk = np.maximum(body[chunk, 6] * 1e-3 - 0.05e-3, 0.0)
        surface = centres[:, None, :] + shrunk[:, None, None] * dirs[None]
        inside = space.contains(surface.reshape(-1, 3)).reshape(len(chunk), -1)
        outside += int((~inside).any(axis=1).sum())
    print(f"  {result.metrics['ticks']} ticks, {len(body)} logged samples ({len(pick)} checked), "
          f"statuses {result.metrics['status_counts']}")
    print(f"  least logged clearance {body[:, 7].min():.4f} mm; samples with a point of their "
          f"sphere (less 0.05 mm) outside the voxelised F: {outside}")


if __name__ == "__main__":
    main()
