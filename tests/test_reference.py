"""Stored reference results pin the closed loop's behaviour (architecture issue: "no change").

``tests/reference/`` holds, for the default scenario, ``examples/realistic.toml`` and a
scenario with every fault kind (``every_fault.toml``), each run's logged columns at full
precision and its metrics without timings, made by ``tests/reference/make_reference.py``
before the run loop was split into parts. A refactor of the loop must reproduce them.

The runs are not bit-identical across machines: numpy and OpenBLAS choose their SIMD kernels
at run time (AVX-512, AVX2, SSE), which changes the rounding of sums and products, and the
compiled step follows numpy's rounding on the machine it runs on. So the tolerances below
are set by how such rounding propagates, measured under emulated CPUs
(``NPY_DISABLE_CPU_FEATURES="X86_V4"`` / ``"X86_V3"`` with ``OPENBLAS_CORETYPE=Nehalem``) and
on an AVX2 machine (the references were made on another CPU), on both the compiled and the
Python path (``RCMSNAKE_FAST=0``):

* **default, realistic** (no faults): the closed loop is contractive -- each tick steers the
  tip back towards the reference -- so per-tick rounding (~1e-16 relative, amplified by the
  step QP's conditioning) does not grow. The largest cross-CPU difference seen is 9e-11 mm
  (a tip column of ``realistic``) and 2e-12 rad. Every column is compared to
  :data:`COLUMN_TOL` = 1e-8 in its unit (mm or rad; 1e-8 rad moves the tip by ~5 nm at the
  UR5's reach), the statuses tick by tick exactly, and the metrics to
  :data:`METRIC_RTOL`/:data:`METRIC_ATOL`: 100x above the rounding, and five orders of
  magnitude below a real change (a 0.03 cable weight moves ``tip_x_mm`` by 1.1e-3 mm).
* **every_fault** is chaotic: backlash switches direction on the sign of a motion, lag and
  a sticking cable make that sign depend on the rounding of earlier ticks, so a 1e-16
  difference grows to ~1e-7 rad and ~3e-5 mm within the run (3.5e-7 rad measured on an
  AVX2 machine, 2e-7 under X86_V3/Nehalem) -- bounded by the backlash band, but not
  reproducible column by column. It is compared by what the faults decide, which is not
  chaotic: the status of every tick exactly (solver outages, sensor jumps and the cable
  stick are scheduled, the sensor gate is 3 mm against 10 mm jumps: decisions far from
  their thresholds next to a 3e-5 mm divergence; identical on every CPU tried),
  the reference targets (open-loop) to :data:`COLUMN_TOL`, and the metrics to
  :data:`CHAOTIC_ATOL` = 1e-4 (mm, deg, fractions; counts exactly): 100x above the largest
  cross-CPU metric difference seen (8.8e-7 mm) and 200x below the effect of a 5 % change
  of the backlash (>= 0.02 mm), which also changes statuses.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent / "reference"
_spec = importlib.util.spec_from_file_location("make_reference", HERE / "make_reference.py")
make_reference = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_reference)


COLUMN_TOL = 1e-8
"""[mm or rad] Largest difference from a stored column of a run without faults."""
METRIC_RTOL, METRIC_ATOL = 1e-8, 1e-9
"""Relative and absolute tolerance of a float metric of a run without faults."""
CHAOTIC_ATOL = 1e-4
"""[mm, deg, fraction] Absolute tolerance of a float metric of the chaotic run."""
CHAOTIC = {"every_fault"}
"""Runs compared by statuses, targets and metrics, not by every column."""
OPEN_LOOP_COLUMNS = ("t_s", "target_x_mm", "target_y_mm", "target_z_mm")


def _close(a, b, path="metrics", rtol=METRIC_RTOL, atol=METRIC_ATOL):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: keys differ: {sorted(a.keys() ^ b.keys())}"
        for k in a:
            _close(a[k], b[k], f"{path}.{k}", rtol, atol)
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]", rtol, atol)
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=rtol, abs_tol=atol), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def _compare(name, run):
    """Assert ``run`` matches the stored reference ``name`` (see the module docstring)."""
    ref = np.load(HERE / f"{name}.npz")
    s = run.samples
    assert list(s["status"]) == ref["status"].tolist(), f"{name}: status strings differ"
    chaotic = name in CHAOTIC
    for key in ref.files:
        if key == "status" or (chaotic and key not in OPEN_LOOP_COLUMNS):
            continue
        got = np.asarray(s[key], dtype=float)
        assert got.shape == ref[key].shape, f"{name}: column {key} has shape {got.shape}"
        worst = float(np.max(np.abs(got - ref[key]))) if got.size else 0.0
        assert worst <= COLUMN_TOL, f"{name}: column {key} differs from the reference by {worst:.3g}"
    expected = json.loads((HERE / f"{name}.json").read_text())
    tolerances = (1e-6, CHAOTIC_ATOL) if chaotic else (METRIC_RTOL, METRIC_ATOL)
    _close(make_reference.comparable_metrics(run.metrics), expected, "metrics", *tolerances)


@pytest.mark.parametrize("name", list(make_reference.CASES))
def test_run_reproduces_the_stored_reference(name):
    _compare(name, make_reference.run_case(name))


def test_the_reference_catches_a_changed_result():
    """The comparison is not vacuous: a run with another weight does not match."""
    from rcmsnake import load_scenario, simulate

    run = simulate(load_scenario().with_overrides(control={"weight_cable": 0.03}), plots=False)
    ref = np.load(HERE / "default.npz")
    assert float(np.max(np.abs(run.samples["tip_x_mm"] - ref["tip_x_mm"]))) > 1e4 * COLUMN_TOL
    with pytest.raises(AssertionError, match="default: "):
        _compare("default", run)


def test_the_chaotic_reference_catches_a_changed_fault():
    """The looser comparison of the chaotic run still sees a 5 % change of the backlash."""
    from rcmsnake import load_scenario, simulate

    scenario = load_scenario(make_reference.CASES["every_fault"]).with_overrides(plant={"backlash_mm": 0.21})
    run = simulate(scenario, plots=False)
    with pytest.raises(AssertionError, match="every_fault: status strings differ"):
        _compare("every_fault", run)
    metrics = make_reference.comparable_metrics(run.metrics)
    expected = json.loads((HERE / "every_fault.json").read_text())
    assert abs(metrics["tip_error_mean_mm"] - expected["tip_error_mean_mm"]) > 100 * CHAOTIC_ATOL
    with pytest.raises(AssertionError, match="metrics"):
        _close(metrics, expected, "metrics", 1e-6, CHAOTIC_ATOL)


def test_ci_reruns_the_suite_under_an_emulated_older_cpu():
    """.ci/run runs the README's test command again with SSE-era numpy and OpenBLAS kernels."""
    ci = (Path(__file__).resolve().parent.parent / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    ci = [line.strip() for line in ci]
    assert 'NPY_DISABLE_CPU_FEATURES="X86_V3" OPENBLAS_CORETYPE=Nehalem .venv/bin/python -m pytest' in ci
