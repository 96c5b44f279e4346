"""The compiled tick loop (simulation/tickloop.py, kernel.Step.ticks) against the Python loop,
and a collision-aware sweep's body.csv checked from outside.

Both loops run the same operations in the same order, so on one machine their logs agree to
the last bit; the tests compare them at 1e-12 (m, rad; the log's mm at 1e-9 mm) so that a
different compiler's rounding would still pass. A set-up the compiled loop does not cover
says so (``loop_path``) and runs on the Python loop.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from shared_helpers import ball_lesion  # noqa: E402

from rcmsnake.control import compiled  # noqa: E402
from rcmsnake.control.controller import StepStatus  # noqa: E402
from rcmsnake.control.fixtures import PlaneFixture  # noqa: E402
from rcmsnake.kinematics.body import BodyModel  # noqa: E402
from rcmsnake.scenario.schema import load_scenario  # noqa: E402
from rcmsnake.simulation import tickloop  # noqa: E402
from rcmsnake.simulation.freespace_run import BODY_COLUMNS  # noqa: E402
from rcmsnake.simulation.loop import build_run, loop_path, run_simulation  # noqa: E402
from rcmsnake.simulation.recorders import TickRecord  # noqa: E402
from rcmsnake.simulation.sweep import run_sweep  # noqa: E402

SCENARIO = load_scenario().with_overrides(path={"speed_mm_s": 40.0})
TOL = 1e-9  # [mm] in the log (1e-12 m)
COMPILED = compiled.available() and compiled.enabled()
LOOP = COMPILED and tickloop.enabled()  # the compiled loop can run here
# Where the compiled loop cannot run, both loops are the Python loop: nothing to compare.
needs_loop = pytest.mark.skipif(not LOOP, reason="no compiled tick loop here (not built, or switched off): "
                                                 "both loops are the Python loop")


def _common_path() -> str:
    """What ``loop_path`` starts with for the common set-up on this install and switches."""
    if not tickloop.enabled():
        return "python: switched off"
    if not compiled.available():
        return "python: the kernel is not compiled"
    if not compiled.enabled():
        return "python: the step is not compiled (python: switched off"
    return "compiled"


def _both(make):
    """make() run on the compiled loop and on the Python loop (both on the Python loop
    where the compiled one cannot run); the switch is left as it was."""
    out = []
    before = tickloop.enabled()
    for flag in (True, False):
        tickloop.set_enabled(flag)
        try:
            out.append(make())
        finally:
            tickloop.set_enabled(before)
    return out


def _same_samples(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "status":
            assert a[key] == b[key]
        else:
            x, y = np.asarray(a[key], dtype=float), np.asarray(b[key], dtype=float)
            assert x.shape == y.shape, key
            np.testing.assert_allclose(x, y, rtol=0, atol=TOL, err_msg=key)


def _same_metrics(a: dict, b: dict) -> None:
    for key, value in a.items():
        if "step_time" in key:  # measured times
            continue
        if isinstance(value, float):
            assert value == pytest.approx(b[key], rel=1e-12, abs=1e-12), key
        elif key != "segments":
            assert value == b[key], key


def test_the_common_set_up_takes_the_compiled_loop():
    run = build_run(SCENARIO)
    assert loop_path(run, []).startswith(_common_path())


@pytest.mark.parametrize("change", [{}, {"plant": {"model": "data", "backlash_mm": 0.05}}])
def test_simulate_gives_the_same_run_on_both_loops(change):
    """The default set-up, and the data-driven SDM plant with a cable dead band (the plant's
    SDM differs from the controller's: the next planning state is the encoders')."""
    sc = SCENARIO.with_overrides(**change)
    assert loop_path(build_run(sc), []).startswith(_common_path())
    a, b = _both(lambda: run_simulation(sc))
    _same_samples(a.samples, b.samples)
    _same_metrics(a.metrics, b.metrics)
    assert a.metrics["ticks"] > 300


def test_held_and_halved_steps_in_the_compiled_loop_are_the_python_paths():
    """A tip wall across the path: the run's steps leave the compiled step's common case
    (here recovery steps: the Python path's, called from inside the compiled loop); both
    loops log the same ticks."""

    def walled():
        run = build_run(SCENARIO)
        pts = run.reference.points
        mid = pts[len(pts) // 2]
        normal = (pts[0] - mid) / np.linalg.norm(pts[0] - mid)  # the allowed side: the start's
        ctl = run.controller
        ctl.update(fixtures=[*ctl.fixtures, PlaneFixture(mid + 0.3 * (pts[0] - mid), -normal,
                                                         name="tip_wall")])
        log: list[str] = []

        class Statuses:
            def record(self, rec: TickRecord) -> None:
                log.append(rec.status)

            def record_block(self, block) -> None:
                log.extend(block.status_names())

            def close(self) -> None:
                pass

        res = run_simulation(SCENARIO, run=run, recorders=[Statuses()])
        kern = ctl._kernel
        return res, log, None if kern is None else kern.compiled_steps

    (a, la, compiled_a), (b, lb, _) = _both(walled)
    assert la == lb
    python_only = {StepStatus.RECOVERY.value, StepStatus.INTERIOR.value, StepStatus.INFEASIBLE.value,
                   StepStatus.SOLVER_FAILED.value}  # statuses the compiled step never gives
    python_steps = [s for s in la if s in python_only]
    assert python_steps  # the wall did change the steps
    if COMPILED:  # and the compiled loop ran those on the Python path
        assert compiled_a is not None and compiled_a <= len(la) - len(python_steps)
    _same_samples(a.samples, b.samples)
    _same_metrics(a.metrics, b.metrics)


@needs_loop
def test_a_sweep_gives_the_same_run_on_both_loops():
    sc = load_scenario().with_overrides(path={"speed_mm_s": 20.0}, lesion={"voxel_mm": 1.0})
    lesion = ball_lesion(sc.hole(), [((0, 0, 62), 8)], 1e-3, pad=5)
    a, b = _both(lambda: run_sweep(sc, lesion, hole=0))
    _same_samples(a.samples, b.samples)
    assert a.coverage["achieved_fraction"] == pytest.approx(b.coverage["achieved_fraction"], abs=1e-12)
    np.testing.assert_array_equal(np.isfinite(a.removed_at), np.isfinite(b.removed_at))
    np.testing.assert_allclose(a.tip_errors, b.tip_errors, rtol=0, atol=1e-12)
    assert a.metrics["infeasible_ticks"] == b.metrics["infeasible_ticks"] == 0


@pytest.mark.parametrize("change, reason", [
    (dict(plant={"lag_ticks": 1}), "lags"),
    (dict(plant={"joint_noise_rad": 1e-6}), "noisy"),
    (dict(sensing={"tip_sensor": True}), "sensors"),
    (dict(faults={"solver_fail_ticks": [3]}), "faults"),
])
def test_set_ups_the_compiled_loop_does_not_cover_take_the_python_loop(change, reason):
    sc = SCENARIO.with_overrides(**change)
    run = build_run(sc)
    path = loop_path(run, [])
    # the set-up's own reason where the compiled loop could run; else the install's or the switch's
    assert path.startswith("python:") and (reason in path if LOOP else path.startswith(_common_path())), path
    res = run_simulation(sc, run=run)  # and it runs, tick by tick
    assert res.metrics["ticks"] == run.ticks


def test_a_recorder_without_record_block_takes_the_python_loop():
    seen: list[int] = []

    class PerTick:
        def record(self, rec: TickRecord) -> None:
            seen.append(rec.k)

        def close(self) -> None:
            pass

    run = build_run(SCENARIO)
    path = loop_path(run, [PerTick()])
    assert ("record_block" in path) if LOOP else path.startswith(_common_path()), path
    before = tickloop.enabled()
    tickloop.set_enabled(False)
    try:
        assert "switched off" in loop_path(run, [])
    finally:
        tickloop.set_enabled(before)
    run_simulation(SCENARIO, run=run, recorders=[PerTick()])
    assert seen == list(range(run.ticks))


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=object)


def test_a_collision_sweep_writes_body_csv_every_tick_from_the_body_model(tmp_path):
    """body.csv of ``sweep --collision``, read back: one block of samples per row of
    trajectory.csv; the body balls are the body model's at the logged configuration (an
    independent evaluation: BodyModel from the trajectory's q); every sample in F."""
    from rcmsnake.outputs.sweeps import sweep
    from rcmsnake.planning.freespace import CollisionSettings
    from rcmsnake.planning.sweep_collision import bone_of

    sc = load_scenario().with_overrides(collision={"enabled": True}, path={"speed_mm_s": 40.0},
                                        lesion={"voxel_mm": 1.0})
    # an 8 mm ball (2285 ticks); 6 mm (281 ticks) on the Python step, where the free-space
    # fixture and the planner's distances run as Python: the same file, checked the same way
    lesion = ball_lesion(sc.hole(), [((0, 0, 62), 8 if COMPILED else 6)], 1e-3, pad=5)
    res = sweep(sc, lesion, hole=0, out_dir=tmp_path / "out", plots=False, viewer=False)
    head, traj = _read_csv(tmp_path / "out" / "trajectory.csv")
    with open(tmp_path / "out" / "body.csv", encoding="utf-8") as fh:
        assert fh.readline().strip() == ",".join(BODY_COLUMNS)
    body = np.loadtxt(tmp_path / "out" / "body.csv", delimiter=",", skiprows=1)
    ticks = body[:, 0].astype(int)
    n_ticks = traj.shape[0]
    assert n_ticks == res.coverage["ticks"]
    assert np.array_equal(np.unique(ticks), np.arange(n_ticks))  # every row of trajectory.csv
    assert np.all(np.diff(ticks) >= 0)  # in tick order, samples 0, 1, ... in each
    per_tick = np.bincount(ticks)  # the shaft's balls from the cup's face: fewer when deeper
    start = np.r_[0, np.cumsum(per_tick)[:-1]]
    assert np.array_equal(body[:, 1].astype(int), np.arange(len(ticks)) - np.repeat(start, per_tick))
    # The body balls (part 1) from the body model at the logged q, independently.
    settings = CollisionSettings.from_scenario(sc)
    model = BodyModel(sc.sdm(), settings.sdm_radius, nominal_length=settings.sdm_length)
    robot = sc.build().robot
    qcols = [head.index(c) for c in ("q1_rad", "q2_rad", "q3_rad", "q4_rad", "q5_rad", "q6_rad")]
    cable = head.index("cable_mm")
    for k in np.linspace(0, n_ticks - 1, 12).astype(int):
        q = np.r_[traj[k, qcols].astype(float), float(traj[k, cable]) * 1e-3]
        rows = body[ticks == k]
        tip = robot.sdm.tip(q[6])
        pts_b, need = model.samples_from_tips(np.array([tip[0]]), np.array([tip[2]]))
        pose = robot.snake_base_pose(q)
        world = pts_b[0] @ pose[:3, :3].T + pose[:3, 3]
        balls = rows[rows[:, 2] != 0]
        # the log's q is %.9g: a few micrometres at most at the body
        np.testing.assert_allclose(balls[:, 3:6], world[: len(balls)] * 1e3, atol=5e-3)
        np.testing.assert_allclose(balls[:, 6], need[: len(balls)] * 1e3, atol=1e-6)
        shaft = rows[rows[:, 2] == 0][:, 3:6] * 1e-3  # on the shaft's axis, behind the snake base
        d = pose[:3, 2]
        off = shaft - pose[:3, 3]
        assert np.max(np.linalg.norm(off - (off @ d)[:, None] * d, axis=1)) < 1e-8
        assert np.all(off @ d <= 1e-8)  # (the file has 1 nm)
    # Every sample in F: its logged clearance, and its centre by the voxels of F.
    assert body[:, 7].min() >= -0.05
    assert res.metrics["free_space"]["min_clearance_mm"] == pytest.approx(body[:, 7].min(), abs=1e-6)
    bone = bone_of(res.plans[0])
    space = bone.space
    assert np.all(space.contains(sc.hole().to_hole(body[:, 3:6] * 1e-3)))


def test_the_polylines_tick_targets_are_its_at():
    from rcmsnake.planning.paths import Reference

    rng = np.random.default_rng(5)
    for trial in range(12):
        pts = np.cumsum(rng.normal(size=(int(rng.integers(2, 20)), 3)) * 1e-3, axis=0)
        if len(pts) > 5:
            pts[3:5] = pts[3]  # a repeated vertex
        if trial == 1:
            pts[:] = pts[0]  # length 0
        ref = Reference(pts, 5e-3)
        dt = 0.008
        n = int(ref.duration / dt) + 20
        tips, postures = ref.tick_targets(0, n, dt)
        assert postures is None
        np.testing.assert_allclose(tips, [ref.at((k + 1) * dt) for k in range(n)], rtol=0, atol=1e-15)
        np.testing.assert_allclose(ref.tick_targets(3, 5, dt)[0], tips[3:8], rtol=0, atol=1e-15)


@needs_loop
def test_the_files_of_both_loops_agree(tmp_path):
    """simulate's trajectory.csv and a sweep's (phase and hole columns), written by both loops
    (the compiled loop formats a block at once): the same rows."""
    from rcmsnake.outputs.runs import simulate
    from rcmsnake.outputs.sweeps import sweep

    sc = load_scenario().with_overrides(path={"speed_mm_s": 20.0}, lesion={"voxel_mm": 1.0})
    lesion = ball_lesion(sc.hole(), [((0, 0, 62), 6)], 1e-3, pad=5)
    names = iter(("a", "b"))

    def both():
        name = next(names)
        simulate(SCENARIO, out_dir=tmp_path / f"sim_{name}", plots=False, viewer=False)
        sweep(sc, lesion, hole=0, out_dir=tmp_path / f"sweep_{name}", plots=False, viewer=False)

    _both(both)
    for kind in ("sim", "sweep"):
        head_a, a = _read_csv(tmp_path / f"{kind}_a" / "trajectory.csv")
        head_b, b = _read_csv(tmp_path / f"{kind}_b" / "trajectory.csv")
        assert head_a == head_b and a.shape == b.shape and a.shape[0] > 100
        text = [head_a.index("status")] + ([head_a.index("phase"), head_a.index("hole")] if kind == "sweep" else [])
        num = [j for j in range(len(head_a)) if j not in text]
        assert (a[:, text] == b[:, text]).all()
        np.testing.assert_allclose(a[:, num].astype(float), b[:, num].astype(float), rtol=0, atol=TOL)
