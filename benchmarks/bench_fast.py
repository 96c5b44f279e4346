"""The compiled step against the Python path and the pink differential-IK peer, in one run.

Run: ``python benchmarks/bench_fast.py`` (``--quick`` for a short run; the peer needs
``pip install -e ".[bench]"``, else its rows say so). Prints:

1. ``Controller.step`` on tracking steps of the default set-up, compiled and on the Python
   path (``rcmsnake.control.compiled.set_enabled(False)``): median and p95 per step;
2. the pink peer: one 6-DoF RCM differential-IK tick -- a UR5 built in pinocchio from the
   same D-H table, a frame task on a rigid tool's tip, the same 16-sided RCM polygon as a
   pink ``Limit``, configuration and velocity limits, solved by DAQP, integrated -- median
   and p95 per tick;
3. the marginal simulated tick of ``rcmsnake simulate --no-viewer`` measured from outside:
   the wall time of two CLI runs of different length (``--speed``), ``(T2 - T1) / (N2 - N1)``, for
   both paths, and the start-up: the wall time of a run of a dozen ticks (``--speed 1000``);
4. the wall time of a 10^5-tick ``rcmsnake simulate`` (compiled, with and without figures);
5. with ``--baseline SRC`` (the ``src`` folder of another checkout, its extension built in
   place, e.g. a worktree of an older commit) or ``--baseline-rev REV`` (a git revision of
   this repository, e.g. ``main``: exported to a temporary folder and its extensions built
   there with ``setup.py build_ext --inplace``): that code's compiled step, measured in
   child processes interleaved with this code's rounds, the start-up of both -- the wall
   time of ``python -c "import rcmsnake..."`` up to the first compiled step, in fresh
   processes -- and, unless ``--steps-only``, its 10^5-tick ``rcmsnake simulate`` beside
   this code's (wall and CPU time, runs interleaved).

The machine is shared: steps and ticks are measured in interleaved rounds, each figure
is the least-disturbed round's (lowest median, lowest wall time), and the ratios are
between figures of this same run. The CPU times of the CLI runs (the children's rusage)
are printed beside their wall times: on a loaded machine the wall time of a tick includes
waiting for a core, and a p95 of a long tick includes the scheduler's time slices.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rcmsnake.control import compiled
from rcmsnake.planning.paths import Reference
from rcmsnake.scenario.schema import load_scenario


# ------------------------------------------------------------------ Controller.step
def _step_times(setup, targets, state0) -> np.ndarray:
    ctl = setup.controller
    state = state0
    out = np.empty(len(targets))
    for k, target in enumerate(targets):
        t0 = time.perf_counter()
        result = ctl.step(state, target)
        out[k] = time.perf_counter() - t0
        state = result.state
    return out


# ------------------------------------------------------------------ another checkout
_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
from rcmsnake.control import compiled
from rcmsnake.planning.paths import Reference
from rcmsnake.scenario.schema import load_scenario
setup = load_scenario().build()
ctl = setup.controller
state = setup.robot.state(setup.q0)
state = ctl.step(state, setup.path_world[0]).state
startup = time.perf_counter() - t0
n = int(sys.argv[1])
ref = Reference(setup.path_world, setup.speed)
targets = [ref.at((k + 1) * ctl.dt) for k in range(n)]
for _ in range(200):
    state = ctl.step(state, setup.path_world[0]).state
out = []
for target in targets:
    t = time.perf_counter()
    result = ctl.step(state, target)
    out.append(time.perf_counter() - t)
    state = result.state
print(json.dumps({"startup": startup, "fast_path": ctl.fast_path, "times": out if n else []}))
"""


def _export(rev: str) -> tuple[str, str]:
    """(temporary folder, its ``src``): revision ``rev`` of this repository exported there
    (``git archive``) with its extensions built in place."""
    import io
    import tarfile

    root = Path(__file__).resolve().parent.parent
    tmp = tempfile.mkdtemp(prefix="rcmsnake-baseline-")
    archive = subprocess.run(["git", "archive", rev], cwd=root, check=True, capture_output=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(tmp, filter="data")
    subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=tmp,
                   check=True, capture_output=True)
    return tmp, os.path.join(tmp, "src")


def _child(src: str | None, n: int) -> dict:
    """Start-up [s] and n step times [s] of the code under ``src`` (None: this code), in a
    fresh process."""
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    run = subprocess.run([sys.executable, "-c", _CHILD, str(n)], check=True, env=env,
                         capture_output=True, text=True)
    return json.loads(run.stdout)


# ---------------------------------------------------------------------- the peer
class PinkPeer:
    """One tick of a 6-DoF RCM differential-IK controller in pink (pinocchio + DAQP)."""

    def __init__(self, setup, sides: int = 16) -> None:
        import pink
        import pinocchio as pin
        from pink.limits import ConfigurationLimit, Limit, VelocityLimit
        from pink.tasks import FrameTask

        arm = setup.robot.arm
        model = pin.Model()
        parent = 0
        placement = pin.SE3.Identity()
        for i in range(6):
            parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
            model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
            # standard D-H: the next joint sits at Tz(d) Tx(a) Rx(alpha) of this one
            rot = pin.utils.rotate("x", float(arm.alpha[i]))
            placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, arm.d[i]])) * \
                pin.SE3(rot, np.array([arm.a[i], 0.0, 0.0]))
        model.addFrame(pin.Frame("flange", parent, placement, pin.FrameType.OP_FRAME))
        tool = placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, setup.robot.tool_length + 0.035]))
        model.addFrame(pin.Frame("tip", parent, tool, pin.FrameType.OP_FRAME))
        model.lowerPositionLimit = np.array(arm.q_min)
        model.upperPositionLimit = np.array(arm.q_max)
        model.velocityLimit = np.array(arm.qd_max)
        self.model, self.data = model, model.createData()
        self.pin, self.pink = pin, pink
        self.flange = model.getFrameId("flange")
        q = np.array(setup.q0[:6])
        pin.framesForwardKinematics(model, self.data, q)
        fk = setup.robot.arm.fk(q)
        self.fk_error = float(np.max(np.abs(self.data.oMf[self.flange].homogeneous - fk)))

        rcm_point = setup.hole.origin
        radius = setup.radius
        apothem = (radius - 0.02 * radius) * math.cos(math.pi / sides)
        angles = 2.0 * math.pi * np.arange(sides) / sides
        cos_sin = np.column_stack((np.cos(angles), np.sin(angles)))
        flange_id = self.flange

        class RcmLimit(Limit):
            """The shaft (flange z) axis's closest point to the RCM stays in a polygon."""

            def compute_qp_inequalities(self, configuration, dt):
                pose = configuration.get_transform_frame_to_world("flange")
                f, a = pose.translation, pose.rotation[:, 2]
                jac = pin.getFrameJacobian(model, configuration.data, flange_id,
                                           pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
                v, w = jac[:3], jac[3:]
                da = np.cross(w.T, a).T  # d(axis) = omega x axis
                wv = f - rcm_point
                s = -float(a @ wv)
                u = wv + s * a
                jc = v + s * da - np.outer(a, a @ v + wv @ da)
                e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
                e1 /= np.linalg.norm(e1)
                normals = cos_sin @ np.vstack((e1, np.cross(a, e1)))
                return normals @ jc, apothem - normals @ u

        self.task = FrameTask("tip", position_cost=1.0, orientation_cost=0.0)
        self.limits = [ConfigurationLimit(model), VelocityLimit(model), RcmLimit()]
        self.dt = setup.controller.dt
        self.q = q
        config = pink.Configuration(model, self.data, q)
        self.start = config.get_transform_frame_to_world("tip").copy()

    def tick(self, target: np.ndarray) -> None:
        pink = self.pink
        config = pink.Configuration(self.model, self.data, self.q)
        goal = self.start.copy()
        goal.translation = target
        self.task.set_target(goal)
        velocity = pink.solve_ik(config, [self.task], self.dt, solver="daqp", limits=self.limits,
                                 damping=1e-6, safety_break=False)
        self.q = config.integrate(velocity, self.dt)

    def tick_times(self, n: int) -> np.ndarray:
        centre = self.start.translation.copy()
        out = np.empty(n)
        for k in range(n):
            phase = 2.0 * math.pi * k / 1000.0  # 5 mm circle, ~5 mm/s at 125 Hz
            target = centre + 0.005 * np.array([math.cos(phase) - 1.0, math.sin(phase), 0.0])
            t0 = time.perf_counter()
            self.tick(target)
            out[k] = time.perf_counter() - t0
        return out


def _peer(setup) -> PinkPeer | None:
    try:
        return PinkPeer(setup)
    except ImportError:
        return None


# ------------------------------------------------------------- simulate from outside
def _simulate(speed_mm_s: float | None, *, fast: bool, plots: bool = False,
              src: str | None = None) -> tuple[float, int, float]:
    """Wall time [s], tick count and CPU time [s] of one ``rcmsnake simulate`` process (of
    the code under ``src``; None: this code)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "rcmsnake.cli", "simulate", "--quiet", "--no-viewer", "--out", str(out)]
        if speed_mm_s is not None:
            cmd += ["--speed", repr(speed_mm_s)]
        if not plots:
            cmd.append("--no-plots")
        env = {**os.environ, "RCMSNAKE_FAST": "1" if fast else "0"}
        if src is not None:
            env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env=env, cwd=tmp, capture_output=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        ticks = json.loads((out / "metrics.json").read_text())["ticks"]
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, ticks, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 3)")
    parser.add_argument("--baseline", metavar="SRC", default=None,
                        help="the src folder of another checkout (extension built in place) to "
                             "measure in the same run")
    parser.add_argument("--baseline-rev", metavar="REV", default=None,
                        help="a git revision of this repository (e.g. main) to export, build "
                             "and measure in the same run (instead of --baseline)")
    parser.add_argument("--steps-only", action="store_true",
                        help="only the step timings (and --baseline's), not the CLI runs")
    args = parser.parse_args()
    exported = None
    if args.baseline_rev:
        exported, args.baseline = _export(args.baseline_rev)
        print(f"--baseline-rev {args.baseline_rev}: exported and built in {exported}")
    try:
        _run(args)
    finally:
        if exported is not None:
            import shutil

            shutil.rmtree(exported, ignore_errors=True)


def _run(args: argparse.Namespace) -> None:
    n = 400 if args.quick else 2000
    rounds = args.rounds or (2 if args.quick else 3)

    setup = load_scenario().build()
    ctl = setup.controller
    ref = Reference(setup.path_world, setup.speed)
    targets = [ref.at((k + 1) * ctl.dt) for k in range(n)]
    state0 = setup.robot.state(setup.q0)
    for _ in range(200):
        state0 = ctl.step(state0, setup.path_world[0]).state
    peer = _peer(setup)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the start")
    print(f"default set-up, {n} tracking steps per round, {rounds} interleaved rounds; "
          f"compiled: {ctl.fast_path}, DAQP via {compiled.daqp_mode()}")
    if peer is not None:
        print(f"pink peer: pin-pink, pinocchio, DAQP; its UR5 flange matches rcmsnake's D-H "
              f"chain to {peer.fk_error:.1e} m")

    best: dict[str, np.ndarray] = {}
    startups: dict[str, float] = {}
    # With a baseline, this code's compiled step is also timed in a fresh process, as the
    # baseline's is: the in-process rounds follow the Python path's in the same process
    # (its allocations, a re-packed step), which costs the compiled step 1-3 us here.
    names = ("compiled", "python", "pink") + (("fresh", "baseline") if args.baseline else ())
    for _ in range(rounds):
        for name in names:
            if name == "pink":
                if peer is None:
                    continue
                times = peer.tick_times(n)
            elif name == "fresh":
                times = np.array(_child(None, n)["times"])
            elif name == "baseline":
                child = _child(args.baseline, n)
                times = np.array(child["times"])
                for key, src in (("baseline", args.baseline), ("this code", None)):
                    t = child["startup"] if key == "baseline" else _child(src, 0)["startup"]
                    startups[key] = min(startups.get(key, math.inf), t)
            else:
                compiled.set_enabled(name == "compiled")
                times = _step_times(setup, targets, state0)
            if name not in best or np.median(times) < np.median(best[name]):
                best[name] = times
    compiled.set_enabled(True)

    def stats(name: str) -> tuple[float, float]:
        t = best[name]
        return float(np.median(t)) * 1e6, float(np.percentile(t, 95)) * 1e6

    print(f"\n{'per step / tick':<40} {'median [us]':>12} {'p95 [us]':>10}")
    rows = [("Controller.step, compiled", "compiled"), ("Controller.step, Python path", "python"),
            ("pink peer tick (6-DoF RCM, DAQP)", "pink")]
    if args.baseline:
        rows += [("Controller.step, compiled, fresh process", "fresh"),
                 ("Controller.step, compiled, --baseline", "baseline")]
    for label, key in rows:
        if key in best:
            med, p95 = stats(key)
            print(f"{label:<40} {med:>12.1f} {p95:>10.1f}")
        else:
            print(f"{label:<40}   not installed: pip install -e '.[bench]'")
    if args.baseline:
        print(f"\nstart-up (import, default scenario, first step; fresh process, best of {rounds}): "
              f"this code {startups['this code']:.2f} s, --baseline {startups['baseline']:.2f} s "
              f"({startups['this code'] - startups['baseline']:+.2f} s)")
    if args.steps_only:
        return

    # marginal simulated tick, from outside
    length_mm = ref.length * 1e3
    speeds = (5.0, 2.0) if args.quick else (5.0, 0.5)
    walls: dict[tuple[bool, float], tuple[float, int, float]] = {}
    for _ in range(rounds):
        for fast in (True, False):
            for speed in (*speeds, 1000.0):
                run = _simulate(speed, fast=fast)
                key = (fast, speed)
                if key not in walls or run[0] < walls[key][0]:
                    walls[key] = run
    print(f"\nrcmsnake simulate --no-plots, the default path ({length_mm:.0f} mm) at "
          f"{speeds[0]:g} and {speeds[1]:g} mm/s, from outside:")
    print(f"{'path':<10} {'ticks':>13} {'wall [s]':>15} {'marginal tick [us]':>19} "
          f"{'(its CPU) [us]':>15} {'start-up [s]':>13}")
    marginal, startup, startup_cpu = {}, {}, {}
    for fast in (True, False):
        (w1, n1, c1), (w2, n2, c2) = walls[(fast, speeds[0])], walls[(fast, speeds[1])]
        m = (w2 - w1) / (n2 - n1)
        marginal[fast] = m
        startup[fast], short, startup_cpu[fast] = walls[(fast, 1000.0)]
        print(f"{'compiled' if fast else 'Python':<10} {n1:>6}/{n2:<6} {w1:>7.2f}/{w2:<7.2f} "
              f"{m * 1e6:>19.1f} {(c2 - c1) / (n2 - n1) * 1e6:>15.1f} {startup[fast]:>13.2f}")
    added = startup[True] - startup[False]
    print(f"(start-up: a run of {short} ticks; the compiled path adds {added:+.2f} s of wall time, "
          f"{startup_cpu[True] - startup_cpu[False]:+.2f} s of CPU time: "
          f"{startup_cpu[True]:.2f} s against {startup_cpu[False]:.2f} s)")

    # 10^5 ticks
    speed_1e5 = length_mm / (1e5 * ctl.dt)
    runs: dict[tuple[str, bool], tuple[float, int, float]] = {}
    codes = {"this code": None, **({"--baseline": args.baseline} if args.baseline else {})}
    for _ in range(1 if args.quick else 2):
        for plots in (False, True):
            for code, src in codes.items():
                run = _simulate(speed_1e5, fast=True, plots=plots, src=src)
                if (code, plots) not in runs or run[0] < runs[(code, plots)][0]:
                    runs[(code, plots)] = run
    print()
    for (code, plots), (wall, ticks, cpu) in sorted(runs.items(), key=lambda kv: (kv[0][1], kv[0][0] != "this code")):
        print(f"{ticks} ticks (--speed {speed_1e5:.4f}), compiled, {code}, "
              f"{'with figures' if plots else '--no-plots'}: {wall:.2f} s wall, {cpu:.2f} s CPU")

    print("\nratios (this run):")
    c_med, _ = stats("compiled")
    p_med, _ = stats("python")
    print(f"  Python path / compiled step (median): {p_med / c_med:.1f}x")
    print(f"  simulated tick, Python / compiled (marginal): {marginal[False] / marginal[True]:.1f}x")
    if "pink" in best:
        k_med, _ = stats("pink")
        print(f"  pink tick / compiled step (median): {k_med / c_med:.1f}x")
        print(f"  pink tick / compiled simulated tick (marginal, with plant and logging): "
              f"{k_med / (marginal[True] * 1e6):.1f}x")


if __name__ == "__main__":
    main()
