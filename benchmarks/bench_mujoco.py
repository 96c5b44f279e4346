"""The physics plant and x-ray registration on the lesion path: the README's tables.

Run: ``python benchmarks/bench_mujoco.py`` (``--quick``: the arm table only). Prints, as
Markdown tables:

1. the arm: the kinematic plant against the MuJoCo arm (with and without velocity
   feed-forward, independent joint servos, planning from the encoders) at 5 and 50 mm/s:
   tip error mean / max, exact RCM distance max on the true state, infeasible ticks,
   physics and control time per tick (medians);
2. sensing on the data plant with 0.2 mm cable backlash: none, x-ray every 1 s and 5 s,
   a correction from the last image alone, the continuous tip sensor; the x-ray row over
   several seeds of the registration error;
3. the targets of the MuJoCo issue, each PASS or FAIL with the measured figure.

Every figure is measured by ``rcmsnake.simulate`` (or its run loop, for the last-image
row) on the embedded default scenario with the overrides named; tracking figures are
deterministic, times are this machine's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rcmsnake import XraySensor, build_run, load_scenario, run_loop, simulate
from rcmsnake.simulation.loop import run_metrics
from rcmsnake.simulation.recorders import RunStatistics

ARM_RUNS = (
    ("kinematic plant", {}),
    ("MuJoCo, feed-forward", {"arm": "mujoco"}),
    ("MuJoCo, no feed-forward", {"arm": "mujoco", "mujoco": {"velocity_feedforward": False}}),
    ("MuJoCo, feed-forward, independent joint servos", {"arm": "mujoco", "mujoco": {"decoupling": False}}),
    ("MuJoCo, feed-forward, planning from the encoders",
     {"arm": "mujoco", "mujoco": {"plan_from": "encoder"}}),
)
BACKLASH = {"model": "data", "backlash_mm": 0.2}
SENSING_RUNS = (
    ("no sensing", BACKLASH, {}),
    ("x-ray every 1 s", BACKLASH, {"xray_period_s": 1.0}),
    ("x-ray every 5 s", BACKLASH, {"xray_period_s": 5.0}),
    ("x-ray every 1 s, last image alone (offset only)", BACKLASH, "last"),
    ("continuous tip sensor (σ = 0.01 mm)", BACKLASH, {"tip_sensor": True, "tip_noise_mm": 0.01}),
    ("MuJoCo arm, x-ray every 1 s", BACKLASH | {"arm": "mujoco"}, {"xray_period_s": 1.0}),
    ("data plant without backlash, no sensing", {"model": "data"}, {}),
    ("data plant without backlash, x-ray every 1 s", {"model": "data"}, {"xray_period_s": 1.0}),
)
SEEDS = range(6)


def _arm_row(name: str, plant: dict, speed: float) -> tuple[str, dict]:
    scenario = load_scenario().with_overrides(path={"speed_mm_s": speed}, plant=plant)
    m = simulate(scenario, plots=False).metrics
    return name, m


def _fmt(x: float) -> str:
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def arm_table() -> dict[tuple[str, float], dict]:
    print("| run | speed [mm/s] | tip error mean / max [mm] | RCM distance max [mm] | infeasible ticks |"
          " physics / control per tick [µs] |")
    print("|---|---|---|---|---|---|")
    out = {}
    for speed in (5.0, 50.0):
        for name, plant in ARM_RUNS:
            _, m = _arm_row(name, plant, speed)
            out[(name, speed)] = m
            physics = m.get("plant_arm", {}).get("physics_time_median_us")
            times = f"{_fmt(physics)} / {_fmt(m['step_time_median_us'])}" if physics else \
                f"— / {_fmt(m['step_time_median_us'])}"
            tip = f"{_fmt(m['tip_error_mean_mm'])} / {_fmt(m['tip_error_max_mm'])}"
            print(f"| {name} | {speed:.0f} | {tip} | {_fmt(m['rcm_dist_max_mm'])} | "
                  f"{m['infeasible_ticks']} / {m['ticks']} | {times} |")
    return out


def _last_image_run() -> dict:
    """x-ray every 1 s whose correction is the last registration's offset alone."""
    scenario = load_scenario().with_overrides(plant=BACKLASH, sensing={"xray_period_s": 1.0})
    run = build_run(scenario)
    s = scenario.settings.sensing
    run.sensors = (XraySensor(1.0, s.xray_latency, s.xray_error, s.gate,
                              np.random.default_rng(scenario.settings.plant.seed + 2), run.controller.dt,
                              bias_prior=1.0, backlash_prior=0.0, window=1),)
    stats = RunStatistics(run.setup.hole.origin, None, np.ones(7), run.plant.read())
    run_loop(run, [stats])
    return run_metrics(scenario, run, stats)


def sensing_table() -> dict[str, dict]:
    print("\n| run (data plant, lesion path, 5 mm/s) | tip error mean ± std [mm] | max [mm] | "
          "RCM distance max [mm] | registrations |")
    print("|---|---|---|---|---|")
    out = {}
    for name, plant, sensing in SENSING_RUNS:
        if sensing == "last":
            m = _last_image_run()
        else:
            m = simulate(load_scenario().with_overrides(plant=plant, sensing=sensing), plots=False).metrics
        out[name] = m
        regs = m["fault_events"].get("xray_registered", 0)
        print(f"| {name} | {_fmt(m['tip_error_mean_mm'])} ± {_fmt(m['tip_error_std_mm'])} | "
              f"{_fmt(m['tip_error_max_mm'])} | {_fmt(m['rcm_dist_max_mm'])} | {regs} |")
    means = []
    for seed in SEEDS:
        scenario = load_scenario().with_overrides(plant=BACKLASH | {"seed": seed},
                                                  sensing={"xray_period_s": 1.0})
        means.append(simulate(scenario, plots=False).metrics["tip_error_mean_mm"])
    out["seeds"] = means
    print(f"\nx-ray every 1 s over plant.seed = {SEEDS.start}..{SEEDS.stop - 1} (the registration error's "
          f"draw): tip error mean {np.mean(means):.3g} mm (worst {max(means):.3g}, best {min(means):.3g})")
    return out


def targets(arm: dict, sensing: dict | None) -> None:
    print("\ntargets:")
    fast = arm[("MuJoCo, feed-forward", 50.0)]
    slow = arm[("MuJoCo, feed-forward", 5.0)]
    checks = [
        ("50 mm/s: tip error max <= 1 mm", fast["tip_error_max_mm"], fast["tip_error_max_mm"] <= 1.0),
        ("50 mm/s: RCM distance max <= 0.5 mm", fast["rcm_dist_max_mm"], fast["rcm_dist_max_mm"] <= 0.5),
        ("50 mm/s: no infeasible tick", fast["infeasible_ticks"], fast["infeasible_ticks"] == 0),
        ("5 mm/s: tip error mean <= 0.01 mm", slow["tip_error_mean_mm"], slow["tip_error_mean_mm"] <= 0.01),
    ]
    if sensing is not None:
        ratio = sensing["no sensing"]["tip_error_mean_mm"] / sensing["x-ray every 1 s"]["tip_error_mean_mm"]
        worst = sensing["no sensing"]["tip_error_mean_mm"] / max(sensing["seeds"])
        checks.append(("x-ray every 1 s: tip error mean >= 3x lower than no sensing", ratio, ratio >= 3.0))
        checks.append(("  the same, worst seed", worst, worst >= 3.0))
    for text, value, ok in checks:
        print(f"  {'PASS' if ok else 'FAIL'}  {text}: {value:.4g}")
    for speed in (5.0, 50.0):
        m = arm[("MuJoCo, feed-forward", speed)]
        pa = m["plant_arm"]
        print(f"  physics + control per tick at {speed:.0f} mm/s: {pa['physics_time_median_us']:.0f} + "
              f"{m['step_time_median_us']:.0f} µs (median; physics p95 {pa['physics_time_p95_us']:.0f} µs, "
              f"{pa['physics_steps_per_tick']} steps of {pa['physics_dt_ms']:.3g} ms), peak torque "
              f"{pa['torque_max_fraction']:.2f} of the limit")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the arm table and its targets only")
    args = parser.parse_args()
    t0 = time.perf_counter()
    arm = arm_table()
    sensing = None if args.quick else sensing_table()
    targets(arm, sensing)
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
