"""Typed SI settings (issue 20, item 2): ``Scenario.settings`` holds every scenario key in SI
units, frozen, made once from the checked document; the run's objects are built from it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rcmsnake.control.fixtures import CableLimits, InsertionLimits, JointVelocityLimits, VirtualRCM
from rcmsnake.errors import ScenarioError
from rcmsnake.scenario import load_scenario
from rcmsnake.simulation.faults import FaultInjector


def test_settings_are_si_and_frozen():
    st = load_scenario().settings
    assert st.insertion.max_depth == pytest.approx(0.055)
    assert st.fixtures.cable_max == pytest.approx(0.007)
    assert st.fixtures.cone_max == pytest.approx(0.5235987755982988)
    assert st.control.dt == pytest.approx(0.008)
    assert st.plant.mujoco.physics_dt == pytest.approx(0.001)
    assert st.hole.rcm == pytest.approx((-0.45, -0.1, 0.1))
    assert st.lesion.sweep_margin == pytest.approx(0.0035)
    with pytest.raises(AttributeError):
        st.insertion.max_depth = 1.0  # type: ignore[misc]


def test_overrides_give_new_settings_and_leave_the_old():
    base = load_scenario()
    new = base.with_overrides(insertion={"max_depth_mm": 50.0}, limits={"joint_speed_deg_s": [90.0] * 6},
                              fixtures={"planes": [{"point_mm": [1.0, 2.0, 3.0], "normal": [0, 0, 1.0]}]})
    assert new.settings.insertion.max_depth == pytest.approx(0.05)
    assert base.settings.insertion.max_depth == pytest.approx(0.055)
    assert new.settings.limits.joint_speeds == pytest.approx((math.pi / 2,) * 6)
    assert base.settings.limits.joint_speeds is None
    (plane,) = new.settings.fixtures.planes
    assert plane.point == pytest.approx((0.001, 0.002, 0.003)) and plane.body == "tip"


def test_the_controller_is_built_from_the_settings():
    sc = load_scenario().with_overrides(limits={"cable_speed_mm_s": 3.0}, fixtures={"cable_max_mm": 6.0})
    st, setup = sc.settings, sc.build()
    fx = {type(f): f for f in setup.controller.fixtures}
    assert fx[VirtualRCM].radius == pytest.approx(st.hole.radius)
    assert fx[InsertionLimits].max_depth == pytest.approx(st.insertion.max_depth)
    assert fx[CableLimits].hi == pytest.approx(0.006)
    assert fx[JointVelocityLimits].speeds[6] == pytest.approx(0.003)
    assert setup.controller.dt == pytest.approx(st.control.dt)
    assert np.allclose(setup.hole.origin, st.hole.rcm) and setup.speed == pytest.approx(st.path.speed)


def test_a_hole_swap_swaps_the_settings():
    sc = load_scenario("examples/cup_3holes.toml")
    swapped = sc.through_hole(2)
    assert swapped.settings.hole.rcm == pytest.approx(sc.settings.holes[2].rcm)
    assert swapped.settings.holes[2].rcm == pytest.approx(sc.settings.hole.rcm)


def test_faults_from_settings():
    sc = load_scenario().with_overrides(faults={"sensor_jump_mm": 4.0, "cable_stick_ticks": [[3, 7]]})
    st = sc.settings
    inj = FaultInjector.from_settings(st.faults)
    assert inj.sensor_jump_size == pytest.approx(0.004) and inj.cable_stick_ticks == ((3, 7),)


def test_a_bad_key_is_named_once_by_the_loader(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[limits]\ncable_speed_mm_s = -3.0\n")
    with pytest.raises(ScenarioError, match=r"bad.toml: 'limits.cable_speed_mm_s' must be positive"):
        load_scenario(f)


def test_every_section_is_a_frozen_dataclass():
    st = load_scenario().settings
    for f in dataclasses.fields(st):
        value = getattr(st, f.name)
        for item in value if isinstance(value, tuple) else (value,):
            if dataclasses.is_dataclass(item):
                assert type(item).__dataclass_params__.frozen, f.name  # type: ignore[attr-defined]
