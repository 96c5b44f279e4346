"""Guards that the type check (mypy, see README Development) made explicit: a value typed
Optional is checked where it is used, and a missing one is named instead of surfacing as an
AttributeError on None."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rcmsnake.errors import InputError
from rcmsnake.planning.sweep import SweepPlan
from rcmsnake.simulation.sweep import SweepCsv, SweepLog
from rcmsnake.simulation.sweep_report import admissible_labels


def _plan_without_grid() -> SweepPlan:
    return SweepPlan(points=np.zeros((2, 3)), q=np.zeros((2, 7)), times=np.array([0.0, 1.0]),
                     kinds=np.zeros(2, dtype=int), hole_index=3, cutter_radius=1e-3, spacing=1e-3,
                     overcut_tolerance=1e-4, speed=1e-3, layers=1, lanes=1)


def test_a_plan_without_its_admissible_grid_is_named():
    with pytest.raises(InputError, match="hole 3 has no admissible grid"):
        admissible_labels(_plan_without_grid())


def _tick() -> SimpleNamespace:
    return SimpleNamespace(row=(0.0, 1.0), t=0.0, true_state=SimpleNamespace(q=np.zeros(7)))


@pytest.mark.parametrize("make", [lambda tmp: SweepLog(8), lambda tmp: SweepCsv(tmp / "t.csv")])
def test_a_sweep_recorder_refuses_ticks_before_its_segment(make, tmp_path):
    recorder = make(tmp_path)
    with pytest.raises(RuntimeError, match=r"segment\(\) must be called"):
        recorder.record(_tick())
    if isinstance(recorder, SweepLog):
        assert recorder.rows == [] and recorder.holes == [] and recorder.cuts == []  # nothing half-kept
    else:
        recorder.finish()
