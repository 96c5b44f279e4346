"""The run loop is a composition of parts: a user's own plant, sensor and recorder plug in.

Everything here uses the public API only (``rcmsnake``), as a user's code would: the parts
are written in this file, the package is not touched.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rcmsnake import (
    CoupledRobot,
    JointCommand,
    OutputDirectory,
    Plant,
    RobotState,
    Sensor,
    TickRecord,
    TrajectoryCsv,
    build_run,
    load_scenario,
    rcm_distance,
    run_loop,
)
from rcmsnake.errors import ScenarioError

SCENARIO = load_scenario().with_overrides(path={"speed_mm_s": 40.0})
BIAS = 2e-4  # [rad] on joint 2


class BiasedPlant:
    """Joint 2 sits BIAS off what its encoder reads (a miscalibrated joint offset)."""

    def __init__(self, robot: CoupledRobot, q0: np.ndarray, dt: float) -> None:
        self.robot = robot
        self.dt = dt
        self.q = np.array(q0, dtype=float)
        self.commands: list[JointCommand] = []

    def read(self) -> np.ndarray:
        return self.q.copy()

    def apply(self, command: JointCommand, *, cable_stuck: bool = False) -> None:
        self.commands.append(command)
        self.q = np.array(command.q_target, dtype=float)

    def predicted_q(self) -> np.ndarray:
        return self.q.copy()

    def true_state(self) -> RobotState:
        q = self.q.copy()
        q[1] += BIAS
        return self.robot.state(q)


class EveryTenthTick:
    """Measures the true tip on every 10th tick only, and tags those ticks."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def measure(self, k: int, t: float, plant: Plant, estimate: RobotState,
                tags: list[str]) -> np.ndarray | None:
        self.calls.append(k)
        if k % 10:
            return None
        tags.append("tenth")
        return plant.true_state().tip


class TickCounter:
    def __init__(self) -> None:
        self.ticks = 0
        self.records: list[TickRecord] = []
        self.closed = 0

    def record(self, rec: TickRecord) -> None:
        self.ticks += 1
        self.records.append(rec)

    def close(self) -> None:
        self.closed += 1


@pytest.fixture(scope="module")
def custom_run():
    run = build_run(SCENARIO)
    plant = BiasedPlant(run.setup.robot, run.plant.read(), run.controller.dt)
    sensor = EveryTenthTick()
    counter = TickCounter()
    run = dataclasses.replace(run, plant=plant, sensors=(sensor,))
    run_loop(run, [counter])
    return run, plant, sensor, counter


def test_user_parts_satisfy_the_protocols(custom_run):
    run, plant, sensor, counter = custom_run
    assert isinstance(plant, Plant)
    assert isinstance(sensor, Sensor)


def test_every_tick_reaches_the_recorder_once_and_it_is_closed(custom_run):
    run, plant, sensor, counter = custom_run
    assert counter.ticks == run.ticks == len(plant.commands) == len(sensor.calls)
    assert [r.k for r in counter.records] == list(range(run.ticks))
    assert counter.closed == 1
    dt = run.controller.dt
    assert all(math.isclose(r.t, (r.k + 1) * dt) for r in counter.records)


def test_the_sensor_measures_every_tenth_tick_and_tags_it(custom_run):
    run, plant, sensor, counter = custom_run
    tagged = [r.k for r in counter.records if "tenth" in r.tags]
    assert tagged == list(range(0, run.ticks, 10))
    assert all(r.status.endswith("+tenth") for r in counter.records if r.k % 10 == 0)


def test_the_log_shows_the_plants_truth_and_the_bias(custom_run):
    run, plant, sensor, counter = custom_run
    rcm = run.setup.hole.origin
    for rec, cmd in zip(counter.records, plant.commands):
        assert rec.true_state.q[1] == pytest.approx(cmd.q_target[1] + BIAS, abs=1e-15)
        # the loop sums the three squares in order (kernel.geometry), np.linalg.norm by BLAS:
        # equal to a few ulps (1e-15 relative is ~5 of them), not bit for bit
        assert rec.tip_error == pytest.approx(float(np.linalg.norm(rec.true_state.tip - rec.target)), rel=1e-15)
        assert rec.rcm_distance == rcm_distance(rec.true_state, rcm)
    # A 0.2 mrad joint-2 bias moves the tip by ~0.1 mm; the measured ticks pull it back.
    errors = np.array([r.tip_error for r in counter.records])
    assert 2e-5 < float(np.mean(errors)) < 5e-4


def test_commands_are_increments_from_the_planning_state(custom_run):
    """The plant reads what it was commanded, so each command starts where the last ended."""
    run, plant, sensor, counter = custom_run
    assert all(cmd.dt == run.controller.dt for cmd in plant.commands)
    for prev, cmd in zip(plant.commands, plant.commands[1:]):
        np.testing.assert_allclose(cmd.q_target, prev.q_target + cmd.dq, rtol=0, atol=1e-15)
    assert max(float(np.max(np.abs(c.dq))) for c in plant.commands) > 1e-4  # it did move


def test_a_failing_part_still_closes_every_recorder():
    run = build_run(SCENARIO)

    class Broken(TickCounter):
        def record(self, rec):
            super().record(rec)
            if self.ticks == 5:
                raise RuntimeError("disk full")

    broken, other = Broken(), TickCounter()
    with pytest.raises(RuntimeError, match="disk full"):
        run_loop(run, [broken, other])
    assert broken.closed == other.closed == 1
    assert other.ticks == 4  # the failing recorder comes first and stops the tick


def test_the_trajectory_csv_is_written_in_blocks(tmp_path):
    run = build_run(SCENARIO)
    counter = TickCounter()
    run_loop(dataclasses.replace(run, ticks=10), [counter])
    path = tmp_path / "trajectory.csv"
    csv = TrajectoryCsv(path, block=4)
    for i, rec in enumerate(counter.records):
        csv.record(rec)
        csv._fh.flush()
        rows = path.read_text().count("\n")
        assert rows == 1 + 4 * ((i + 1) // 4)  # the header, then whole blocks only
    csv.close()
    assert path.read_text().count("\n") == 11


def test_output_directory_is_moved_into_place_or_removed(tmp_path):
    out = tmp_path / "nested" / "run"
    with OutputDirectory(out, known=("a.txt",)) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(RuntimeError):
        with OutputDirectory(out, known=("a.txt",)) as tmp:
            (tmp / "a.txt").write_text("2")
            raise RuntimeError("boom")
    assert (out / "a.txt").read_text() == "1"  # the earlier outputs are untouched
    assert sorted(p.name for p in out.parent.iterdir()) == ["run"]  # no temporary left
    with pytest.raises(RuntimeError):
        with OutputDirectory(tmp_path / "new" / "deeper" / "run", known=()):
            raise RuntimeError("boom")
    assert not (tmp_path / "new").exists()  # the parents it created are removed too
    (out / "notes.md").write_text("mine")
    with pytest.raises(ScenarioError, match="did not write"):
        OutputDirectory(out, known=("a.txt",))


def test_ticks_beyond_the_rcm_tolerance_are_counted_and_the_summary_warns():
    """``rcm_exceeded_ticks`` counts the ticks whose true shaft axis lies beyond epsilon: here
    a tolerance of 1 um, which the centred shaft (~1 um off) crosses on some ticks only."""
    from rcmsnake import RunStatistics
    from rcmsnake.simulation.loop import run_warnings

    run = build_run(SCENARIO)
    counter = TickCounter()
    stats = RunStatistics(run.setup.hole.origin, None, np.full(7, np.inf), run.plant.read(), radius=1e-6)
    run_loop(run, [stats, counter])
    expected = sum(r.rcm_distance > 1e-6 for r in counter.records)
    assert 0 < expected < run.ticks
    m = stats.metrics()
    assert m["rcm_exceeded_ticks"] == expected
    m.update(rcm_radius_mm=1e-3)
    warning = run_warnings(m)
    assert warning.startswith("\nWARNING: the plant's shaft left the RCM tolerance")
    assert f"on {expected} ticks" in warning
    assert run_warnings({**m, "rcm_exceeded_ticks": 0}) == ""
    assert "3 ticks were recovery steps" in run_warnings({**m, "rcm_exceeded_ticks": 0,
                                                          "status_counts": {"ok": 5, "recovery": 3}})


# ------------------------------------------------- custom parts, standard outputs
def test_simulate_gives_custom_parts_the_standard_outputs(tmp_path):
    """Issue 18, item 7: a run with a user's plant, sensor and recorder gets metrics.json
    and trajectory.csv (and the figures and viewer, see test_readme.py) like a scenario's."""
    from rcmsnake import simulate

    run = build_run(SCENARIO)
    plant = BiasedPlant(run.setup.robot, run.plant.read(), run.controller.dt)
    sensor, counter = EveryTenthTick(), TickCounter()
    out = tmp_path / "custom"
    result = simulate(SCENARIO, run=run, plant=plant, sensors=[sensor], recorders=[counter], out_dir=out,
                      plots=False, viewer=False)
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]
    ticks = result.metrics["ticks"]
    assert counter.ticks == ticks == len(plant.commands) == len(sensor.calls) and counter.closed == 1
    rows = (out / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rows) == ticks
    assert sum(row.endswith("+tenth") for row in rows) == len(range(0, ticks, 10))
    # the metrics are the biased plant's truth: its tip error is the bias's (about 0.08 mm),
    # not the model plant's (0.003 mm on this path)
    assert result.metrics["tip_error_mean_mm"] > 10 * 0.0031
    worst = max(r.tip_error for r in counter.records) * 1e3
    assert worst == pytest.approx(result.metrics["tip_error_max_mm"])


def test_a_sweep_takes_a_plant_factory_and_recorders(tmp_path):
    """A sweep's run starts at its plan's first configuration, so its plant may be a
    function of the built run."""
    from conftest import ellipsoid_npz

    from rcmsnake import load_lesion, sweep

    lesion = load_lesion(ellipsoid_npz(tmp_path / "lesion.npz"), hole=SCENARIO.hole())
    plants: list[BiasedPlant] = []

    def biased(run):
        plants.append(BiasedPlant(run.setup.robot, run.plant.read(), run.controller.dt))
        return plants[-1]

    counter = TickCounter()
    out = tmp_path / "sweep"
    result = sweep(SCENARIO, lesion, hole=0, speed=0.04, plant=biased, recorders=[counter], out_dir=out,
                   plots=False, viewer=False)
    assert len(plants) == 1 and len(plants[0].commands) == counter.ticks == result.coverage["ticks"]
    assert counter.closed == 1
    assert {"coverage.json", "metrics.json", "trajectory.csv", "lesion.npz", "path.csv"} == {
        p.name for p in out.iterdir()}
    assert result.metrics["tip_error_mean_mm"] > 0.03  # the biased plant's tip (0.005 mm unbiased)
