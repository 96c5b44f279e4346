"""Fault injection in the closed-loop simulation: the hard guarantees hold in the plant's log.

Every run follows the default lesion path at 40 mm/s (321 ticks, ~0.15 s) so the suite
stays fast. For each fault -- plant noise, lag, backlash, a sticking cable, a solver that
fails, a tip measurement that jumps -- the plant's log (its *true* state after every tick)
must keep:

- the exact RCM distance <= epsilon (``rcm_dist_mm``);
- the cable inside the calibrated range and the scenario's cable limits;
- the arm joints inside their limits, the insertion depth and the shaft angle inside theirs;
- no NaN anywhere;

and the log's ``status`` column must record each event, and the tracking error must come
back to its fault-free level a few ticks after the fault ends.

Plant noise is a disturbance the controller cannot prevent: the guarantee needs the
noise's effect at the RCM within one tick to stay below the RCM safety margin
(0.1 mm by default). A joint noise of sigma rad moves the shaft at the hole by about
sigma x 1 m (the levers of the six joints), so 1e-5 rad (~10 um per tick, 3 sigma
~30 um) is safe even with the shaft at the polygon's edge (no centring); with the
default centring task the shaft stays near the hole's centre and 2e-5 rad is far inside.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake.outputs import simulate
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.loop import COLUMNS

FAST = load_scenario().with_overrides(path={"speed_mm_s": 40.0})
ROUNDING_MM = 1e-9  # [mm] rounding allowance of the logged values
RECOVERY_TOLERANCE_MM = 0.05  # "back near nominal": within 50 um of the fault-free run


def run(**overrides):
    return simulate(FAST.with_overrides(**overrides) if overrides else FAST, plots=False)


@pytest.fixture(scope="module")
def nominal():
    return run()


def assert_log_safe(result, *, check_speed: bool = True) -> None:
    """The hard guarantees in the plant's log of a run (see the module docstring)."""
    s, m = result.samples, result.metrics
    d = m["scenario"]
    for name in COLUMNS:
        if name != "status":
            assert np.all(np.isfinite(s[name])), f"non-finite values in column {name}"
    eps_mm = d["hole"]["radius_mm"]
    worst = float(np.max(s["rcm_dist_mm"]))
    assert worst <= eps_mm + ROUNDING_MM, (
        f"the plant's shaft left the RCM: {worst:.6f} mm > epsilon {eps_mm} mm "
        f"(first at t = {s['t_s'][np.argmax(s['rcm_dist_mm'] > eps_mm)]:.3f} s)")
    assert math.isclose(m["rcm_dist_max_mm"], worst)
    lo, hi = (x * 1e3 for x in result.setup.robot.sdm.cable_range)
    cable = s["cable_mm"]
    assert lo - ROUNDING_MM <= cable.min() and cable.max() <= hi + ROUNDING_MM
    fx = d["fixtures"]
    assert fx["cable_min_mm"] - ROUNDING_MM <= cable.min()
    assert cable.max() <= fx["cable_max_mm"] + ROUNDING_MM
    arm = result.setup.robot.arm
    q = s["q"][:, :6]
    assert np.all(q >= arm.q_min) and np.all(q <= arm.q_max)
    ins = d["insertion"]
    assert ins["min_depth_mm"] - ROUNDING_MM <= m["insertion_min_mm"], m["insertion_min_mm"]
    assert m["insertion_max_mm"] <= ins["max_depth_mm"] + ROUNDING_MM, m["insertion_max_mm"]
    assert m["shaft_angle_max_deg"] <= fx["cone_max_deg"] + 1e-9
    if check_speed:  # noise is added by the plant after the drives' limits
        assert m["joint_speed_max_fraction"] <= 1.0 + 1e-9
    assert len(s["status"]) == m["ticks"]


def assert_recovers(result, nominal, after: int, within: int = 25, span: int = 40) -> None:
    """From tick ``after + within`` on (for ``span`` ticks) the error is the fault-free one."""
    err = result.samples["tip_error_mm"]
    ref = nominal.samples["tip_error_mm"]
    window = slice(after + within, after + within + span)
    excess = float(np.max(err[window] - ref[window]))
    assert excess <= RECOVERY_TOLERANCE_MM, (
        f"{within} ticks after the fault the error is still {excess:.4f} mm above the "
        f"fault-free run's")


def ticks_with(result, tag: str) -> list[int]:
    return [k for k, s in enumerate(result.samples["status"]) if tag in s.split("+")]


# --------------------------------------------------------------------------- baseline
def test_fault_free_run_is_safe_and_tracks(nominal):
    assert_log_safe(nominal)
    assert set(nominal.samples["status"]) <= {"ok", "scaled"}
    # bounds in this file: 2-3x what these seeded runs measure
    assert nominal.metrics["tip_error_mean_mm"] < 0.007  # measured 0.00306
    assert nominal.metrics["tip_error_max_mm"] < 0.012  # measured 0.00545
    assert nominal.metrics["ticks"] == 321


# --------------------------------------------------------------------------- solver
def test_solver_failures_hold_the_robot_and_are_logged_then_tracking_recovers(nominal):
    fails = [100, 101, 102, 150]
    result = run(faults={"solver_fail_ticks": fails})
    assert_log_safe(result)
    status = result.samples["status"]
    assert ticks_with(result, "solver_fault") == fails
    for k in fails:
        assert status[k] == "solver_failed+solver_fault", status[k]
        # dq = 0 and an ideal plant: the configuration did not change on that tick
        assert np.array_equal(result.samples["q"][k], result.samples["q"][k - 1])
    assert result.metrics["fault_events"]["solver_fault"] == len(fails)
    assert result.metrics["status_counts"]["solver_failed"] == len(fails)
    assert result.metrics["infeasible_ticks"] == len(fails)
    assert_recovers(result, nominal, after=102, within=5, span=40)
    assert_recovers(result, nominal, after=150, within=5, span=60)


# --------------------------------------------------------------------------- sensor
def test_a_tip_measurement_jump_beyond_the_gate_is_rejected_and_changes_nothing(nominal):
    result = run(sensing={"tip_sensor": True}, faults={"sensor_jump_ticks": [120, 200],
                                                       "sensor_jump_mm": 10.0})
    assert_log_safe(result)
    status = result.samples["status"]
    assert status[120] == "ok+sensor_jump+sensor_rejected"
    assert status[200] == "ok+sensor_jump+sensor_rejected"
    assert ticks_with(result, "sensor_rejected") == [120, 200]
    assert result.metrics["fault_events"]["sensor_jump"] == 2
    assert result.metrics["fault_events"]["sensor_rejected"] == 2
    # the controller used its model estimate on those ticks: tracking as without the fault
    np.testing.assert_allclose(result.samples["tip_error_mm"], nominal.samples["tip_error_mm"],
                               atol=1e-6)


def test_a_tip_measurement_jump_inside_the_gate_misleads_one_tick_then_recovers(nominal):
    result = run(sensing={"tip_sensor": True}, faults={"sensor_jump_ticks": [120],
                                                       "sensor_jump_mm": 2.0})
    assert_log_safe(result)
    assert result.samples["status"][120] == "ok+sensor_jump"
    assert ticks_with(result, "sensor_rejected") == []
    err = result.samples["tip_error_mm"]
    assert err[120] > 1.0  # the step chased the false measurement ...
    assert err[120] <= 2.0 + 0.1  # ... by at most the jump
    assert_recovers(result, nominal, after=120, within=5)


# --------------------------------------------------------------------------- cable
def test_a_sticking_cable_is_logged_keeps_the_guarantees_and_tracking_recovers(nominal):
    # ticks 220-250: the stretch of the path where the SDM bends (the cable is pulled)
    result = run(faults={"cable_stick_ticks": [[220, 250]]})
    assert_log_safe(result)
    assert ticks_with(result, "cable_stuck") == list(range(220, 250))
    assert result.metrics["fault_events"]["cable_stuck"] == 30
    cable = result.samples["cable_mm"]
    assert np.all(cable[220:250] == cable[219])  # the cable did not move while stuck
    assert not np.all(cable[250:260] == cable[219])  # ... and moves again afterwards
    assert np.any(np.abs(np.diff(nominal.samples["cable_mm"][219:250])) > 0.01)  # it should have
    assert result.metrics["tip_error_max_mm"] > nominal.metrics["tip_error_max_mm"]
    assert_recovers(result, nominal, after=250, within=20, span=50)


def test_cable_backlash_keeps_the_guarantees_and_a_bounded_error():
    backlash_mm = 0.2
    result = run(plant={"backlash_mm": backlash_mm})
    assert_log_safe(result)
    # The model does not know the dead band: the error is at most about half the band
    # times the tip's greatest sensitivity to the cable, and stays bounded.
    sdm = result.setup.robot.sdm
    lo, hi = sdm.cable_range
    gain = max(float(np.linalg.norm(sdm.tip_derivative(c))) for c in np.linspace(lo, hi, 141))
    assert result.metrics["tip_error_max_mm"] < 0.5 * backlash_mm * gain + 0.05
    assert 0.2 < result.metrics["tip_error_mean_mm"] < 1.0  # measured 0.446
    assert result.metrics["tip_error_max_mm"] < 1.5  # measured 0.679
    assert set(result.samples["status"]) <= {"ok", "scaled"}


# --------------------------------------------------------------------------- plant
@pytest.mark.parametrize("centering, joint_noise_rad, max_error_mm, max_rcm_mm",
                         [(0.3, 2e-5, 0.15, 0.12), (0.0, 1e-5, 0.075, None)],
                         ids=["centred-2e-5rad", "no-centring-1e-5rad"])
def test_plant_noise_below_the_safety_margin_keeps_the_guarantees(centering, joint_noise_rad,
                                                                  max_error_mm, max_rcm_mm):
    """Measured: max tip error 0.060 / 0.030 mm; RCM distance 0.045 mm with centring (without
    it the shaft rides the polygon's edge, 4.91 mm, and only epsilon bounds it)."""
    result = simulate(FAST.with_overrides(
        control={"centering_gain": centering},
        plant={"joint_noise_rad": joint_noise_rad, "cable_noise_mm": 1e-4, "seed": 3}),
        plots=False)
    assert_log_safe(result, check_speed=False)
    assert result.metrics["tip_error_max_mm"] < max_error_mm
    if max_rcm_mm is not None:
        assert result.metrics["rcm_dist_max_mm"] < max_rcm_mm


def test_noise_above_the_margin_is_a_disturbance_the_controller_recovers_from():
    """No centring, 3e-4 rad joint noise (~0.3 mm per tick at the hole, 3x the margin): the
    plant may leave epsilon, but the controller reports ``recovery`` and is back inside
    within 10 ticks every time; the cable stays in range throughout."""
    result = simulate(FAST.with_overrides(control={"centering_gain": 0.0},
                                          plant={"joint_noise_rad": 3e-4, "seed": 1}),
                      plots=False)
    s = result.samples
    outside = s["rcm_dist_mm"] > 5.0
    assert "recovery" in set(s["status"])
    longest, cur = 0, 0
    for flag in outside:
        cur = cur + 1 if flag else 0
        longest = max(longest, cur)
    assert longest <= 10, f"outside epsilon for {longest} consecutive ticks"
    assert float(np.max(s["rcm_dist_mm"])) < 5.0 + 1.0
    lo, hi = (x * 1e3 for x in result.setup.robot.sdm.cable_range)
    assert lo <= s["cable_mm"].min() and s["cable_mm"].max() <= hi


def test_the_data_plant_model_mismatch_keeps_the_guarantees():
    result = run(plant={"model": "data"})
    assert_log_safe(result)
    assert result.metrics["tip_error_mean_mm"] < 0.035  # measured 0.0142
    assert result.metrics["tip_error_max_mm"] < 0.05  # measured 0.0210


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_command_lag_keeps_the_guarantees(lag):
    """Commands reach the plant ``lag`` ticks late (``plant.lag_ticks``). The controller
    plans from the encoders plus the commands still in flight (a Smith predictor), so the
    loop does not oscillate (without it, 2 ticks took the shaft out of the 5 mm RCM and 3
    diverged); the tip trails the reference by the ``lag`` ticks of motion in flight."""
    result = run(plant={"lag_ticks": lag})
    assert_log_safe(result)
    d = result.metrics["scenario"]
    trail_mm = lag * d["path"]["speed_mm_s"] / d["control"]["rate_hz"]  # 0.32 mm per tick
    m = result.metrics
    assert 0.95 * trail_mm <= m["tip_error_mean_mm"] <= 1.05 * trail_mm  # measured 0.996x
    assert m["tip_error_max_mm"] <= 1.2 * trail_mm  # measured 1.003-1.006x
    assert m["rcm_dist_max_mm"] <= 0.03  # measured 0.0125, as without lag


def test_every_fault_at_once_keeps_the_guarantees_and_logs_each_event(nominal):
    result = run(
        plant={"joint_noise_rad": 1e-5, "cable_noise_mm": 1e-4, "backlash_mm": 0.1,
               "lag_ticks": 1, "seed": 7},
        sensing={"tip_sensor": True, "tip_noise_mm": 0.01},
        faults={"solver_fail_ticks": [60, 61], "sensor_jump_ticks": [90, 250],
                "sensor_jump_mm": 10.0, "cable_stick_ticks": [[150, 170]]},
    )
    assert_log_safe(result, check_speed=False)
    status = result.samples["status"]
    assert status[60].startswith("solver_failed") and "solver_fault" in status[60]
    assert "sensor_rejected" in status[90] and "sensor_rejected" in status[250]
    assert ticks_with(result, "cable_stuck") == list(range(150, 170))
    events = result.metrics["fault_events"]
    assert events == {"solver_fault": 2, "sensor_jump": 2, "sensor_rejected": 2,
                      "cable_stuck": 20}
    assert result.metrics["tip_error_max_mm"] < 1.5  # measured 0.690
    assert result.metrics["rcm_dist_max_mm"] < 0.12  # measured 0.047
