"""The compiled step at its edges: inputs it cannot read natively, threads, copies of its
states, large polygons, whole episodes on both SDM models.

Agreement with the Python path is exact here too: both paths run the same kernels
(:mod:`rcmsnake.control.kernel`); an input the compiled step does not read natively is
handed to the Python path, which gives the same result.
"""

from __future__ import annotations

import copy
import csv
import io
import pickle
import sys
import threading

import numpy as np
import pytest

from rcmsnake.control import compiled, kernel
from rcmsnake.control.compiled import CompiledStepResult
from rcmsnake.control.controller import Controller
from rcmsnake.control.fixtures import JointPositionLimits, JointVelocityLimits, VirtualRCM
from rcmsnake.errors import InputError
from rcmsnake.kinematics.robot import CoupledRobot, RobotState
from rcmsnake.kinematics.sdm import ConstantCurvatureSDM, SDMModel
from rcmsnake.planning.paths import Reference
from rcmsnake.simulation import recorders

pytestmark = pytest.mark.skipif(not (compiled.available() and compiled.enabled()),
                                reason="the compiled step is not built or switched off")

STATE_FIELDS = ("q", "tip", "axis", "axis_point", "snake_base", "tip_jacobian", "arm_jacobian")


def _settled(setup, ctl, steps=120):
    state = setup.robot.state(setup.q0)
    for _ in range(steps):
        state = ctl.step(state, setup.path_world[0]).state
    return state


def _unaligned_copy(values) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    buf = bytearray(values.nbytes + 16)
    base = np.frombuffer(buf, dtype=np.uint8)
    offset = (8 - base.ctypes.data % 8) % 8 + 1  # one byte past an aligned address
    out = np.frombuffer(buf, dtype=float, count=values.size, offset=offset).reshape(values.shape)
    out[...] = values
    assert not out.flags.aligned
    return out


def _layouts(v: np.ndarray) -> dict[str, np.ndarray]:
    """The same values as arrays the kernel must not read as native doubles."""
    strided = np.zeros(2 * v.size)
    strided[::2] = v
    return {"big-endian": v.astype(">f8"), "misaligned": _unaligned_copy(v),
            "strided": strided[::2], "fortran": np.asfortranarray(v)}


# -------------------------------------------------------------- finding 10: layouts
@pytest.mark.parametrize("layout", ["big-endian", "misaligned", "strided", "fortran"])
def test_arrays_the_kernel_cannot_read_natively_give_the_same_step(setup, make_controller, layout):
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([1.5e-3, -5e-4, 3e-4])
    tip = state.tip + np.array([2e-5, 0.0, -1e-5])
    ref = ctl._step_python(state, target, tip=tip)
    for kwargs in (dict(q=state, target=_layouts(target)[layout], tip=tip),
                   dict(q=state, target=target, tip=_layouts(tip)[layout]),
                   dict(q=_layouts(state.q.copy())[layout], target=target, tip=tip)):
        res = ctl.step(kwargs["q"], kwargs["target"], tip=kwargs["tip"])  # the Python path's
        assert res.status is ref.status
        assert res.dq.tolist() == ref.dq.tolist()
        assert res.state.tip.tolist() == ref.state.tip.tolist()


def test_clip_is_numpys(setup):
    rng = np.random.default_rng(4)
    lo, hi = -np.ones(7), np.ones(7)
    for _ in range(50):
        x, add = rng.normal(size=7) * 2, rng.normal(size=7)
        x[rng.integers(7)] = np.nan if rng.uniform() < 0.3 else x[0]
        for a in (None, add):
            got = compiled.clip(x, lo, hi, a)
            want = np.minimum(np.maximum(x if a is None else x + a, lo), hi)
            np.testing.assert_array_equal(got, want)
    big = compiled.clip(np.zeros(7).astype(">f8"), lo, hi)  # any layout: numpy's answer
    np.testing.assert_array_equal(big, np.zeros(7))


def _csv_module(rows) -> str:
    out = io.StringIO(newline="")
    csv.writer(out).writerows([[f"{v:.9g}" if isinstance(v, float) else v for v in row] for row in rows])
    return out.getvalue()


def test_log_rows_are_the_csv_modules_text():
    rng = np.random.default_rng(7)
    special = [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308,
               1e-5, 123456789.5, -2.5e-12, 0.1, np.float64(1 / 3)]
    rows = [tuple([float(v) for v in rng.normal(size=16) * 10.0 ** rng.integers(-12, 12)]) + ("ok",)
            for _ in range(300)]
    rows.append(tuple(special[:16]) + (0.5,) * (16 - len(special[:16])) + ("scaled+sensor_rejected",))
    rows.append((1.0, "é"))  # a non-ASCII status
    text = compiled.csv_block(rows)
    assert text == _csv_module(rows)
    assert recorders.csv_rows(rows) == text
    # statuses csv quotes, and rows of anything else: the kernel declines, csv_rows formats
    for odd in ([(1.0, 'a "b"')], [(1.0, "a,b")], [(1.0, "a\nb")], [("",)], [(1, "ok")],
                [(1.0, 2.0)], [[1.0, "ok"]]):
        assert compiled.csv_block(odd) is None
        assert recorders.csv_rows(odd) == _csv_module(odd)


def test_the_planning_state_function_is_robot_state(setup):
    robot = setup.robot
    rng = np.random.default_rng(5)
    lo, hi = robot.sdm.cable_range
    for measured in (False, True):
        state_of = compiled.state_function(robot, measured=measured)
        for _ in range(20):
            q = setup.q0 + rng.normal(size=7) * 0.05
            q[6] = rng.uniform(lo, hi)
            got, want = state_of(q), robot.state(q, measured=measured)
            assert type(got) is RobotState
            for name in STATE_FIELDS:
                assert getattr(got, name).tolist() == getattr(want, name).tolist(), name
                assert not getattr(got, name).flags.writeable
        assert state_of(list(setup.q0)).q.tolist() == robot.state(setup.q0).q.tolist()
        for bad in (np.r_[setup.q0[:6], hi + 1e-3], np.r_[np.nan, setup.q0[1:]], setup.q0[:6]):
            with pytest.raises(InputError) as got_err:
                state_of(bad)
            with pytest.raises(InputError) as want_err:
                robot.state(bad, measured=measured)
            assert str(got_err.value) == str(want_err.value)


def test_tick_geometry_is_the_fixtures_measure(setup):
    state = setup.robot.state(setup.q0)
    target, point = state.tip + np.array([1e-3, -2e-3, 5e-4]), setup.hole.origin
    err, dist, depth, angle = compiled.geometry(state, target, point, np.array([0.0, 0.0, 1.0]))
    assert err == pytest.approx(np.linalg.norm(state.tip - target), rel=1e-15)
    w = state.axis_point - point
    assert dist == pytest.approx(np.linalg.norm(w - (w @ state.axis) * state.axis), rel=1e-12)
    assert depth == pytest.approx(state.axis @ (state.snake_base - point), rel=1e-12)
    assert angle == pytest.approx(np.arccos(np.clip(state.axis[2], -1.0, 1.0)), rel=1e-12)
    assert np.isnan(compiled.geometry(state, list(target), tuple(point), None)[3])


def test_two_threads_on_one_controller_get_the_serial_results(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    ref = Reference(setup.path_world, setup.speed * 4)
    inputs, s = [], state
    for k in range(300):  # a path of (state, target) pairs, stepped serially first
        target = ref.at((k + 1) * ctl.dt)
        inputs.append((s, target))
        s = ctl.step(s, target).state
    serial = [ctl.step(q, t).dq.tolist() for q, t in inputs]
    results: dict[int, list] = {0: [], 1: []}
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can

    def work(n):
        for _ in range(4):
            results[n].append([ctl.step(q, t).dq.tolist() for q, t in inputs])

    try:
        threads = [threading.Thread(target=work, args=(n,)) for n in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    for n in (0, 1):
        for run in results[n]:
            assert run == serial


def test_states_copy_and_pickle_bit_for_bit(setup, make_controller):
    ctl = make_controller()
    state = _settled(setup, ctl)
    assert type(state) is RobotState and isinstance(state, kernel.RobotState)
    for name in STATE_FIELDS:
        assert not getattr(state, name).flags.writeable
    point = setup.hole.origin
    for clone in (pickle.loads(pickle.dumps(state)), copy.deepcopy(state), copy.copy(state)):
        assert type(clone) is RobotState
        for name in STATE_FIELDS:
            assert getattr(clone, name).tolist() == getattr(state, name).tolist()
        assert clone.closest_point(point)[2].tolist() == state.closest_point(point)[2].tolist()
    robot = pickle.loads(pickle.dumps(setup.robot))
    assert robot.state(setup.q0).tip.tolist() == setup.robot.state(setup.q0).tip.tolist()
    res = ctl.step(state, state.tip + 1e-3)
    assert isinstance(res, CompiledStepResult)
    again = pickle.loads(pickle.dumps(res))
    assert again.dq.tolist() == res.dq.tolist() and again.problem is not None


def test_a_2000_sided_polygon_steps_compiled_and_agrees(setup, make_controller):
    rcm = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    ctl = make_controller(replace=(rcm.replace(sides=2000),))
    assert ctl.fast_path == "compiled" and ctl._kernel.rows >= 2000
    state = _settled(setup, ctl, steps=20)
    target = state.tip + np.array([1e-3, 0.0, 0.0])
    res, ref = ctl.step(state, target), ctl._step_python(state, target)
    assert isinstance(res, CompiledStepResult) and res.status is ref.status
    assert res.dq.tolist() == ref.dq.tolist()


@pytest.mark.parametrize("model", ["bernstein", "constant-curvature"])
def test_whole_episodes_agree_bit_for_bit_on_both_models(setup, model):
    """Episodes stepped on each path from the same start, each path from its own states:
    the same dq at every step, bit for bit (same kernels)."""
    sdm = SDMModel.default() if model == "bernstein" else ConstantCurvatureSDM()
    robot = CoupledRobot(setup.robot.arm, sdm)
    base = setup.controller
    st0 = robot.state(setup.q0)
    point = st0.axis_point + 0.25 * st0.axis
    cable_speed = next(f for f in base.fixtures if isinstance(f, JointVelocityLimits)).speeds[6]
    fixtures = [VirtualRCM(point, 5e-3), JointPositionLimits(robot),
                JointVelocityLimits(robot, cable_speed)]
    ctl = Controller(robot, fixtures, dt=base.dt)
    assert ctl.fast_path == "compiled"
    rng = np.random.default_rng(6)
    compiled_steps = 0
    for _ in range(6):
        fast = slow = st0
        target = st0.tip + rng.normal(size=3) * 4e-3
        for _ in range(40):
            a, b = ctl.step(fast, target), ctl._step_python(slow, target)
            compiled_steps += isinstance(a, CompiledStepResult)
            assert a.status is b.status
            assert a.dq.tolist() == b.dq.tolist()
            fast, slow = a.state, b.state
    assert compiled_steps >= 200
