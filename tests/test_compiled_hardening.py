"""The compiled step against the review of issue 18 (findings 10-14) and the bit-identity
of issue 19 (item 6): each finding's regression test.

- 10: arrays the kernel cannot read as native C doubles go to the Python path;
- 11: two threads on one controller in DAQP's Python-API mode get the serial results;
- 12: every daqp release not listed is probed once per install in a child interpreter,
  found robustly, the verdict cached; no interpreter, no probe and the Python API;
- 14: hand-made kernels and crafted states raise or fall back instead of crashing; a
  2000-sided polygon packs with the same formula codes as a small one would get.

Tests of the Python path's side of these (immutable values, lazy problems, pickling) are
in ``tests/test_guarantees.py``.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

from rcmsnake.control import compiled
from rcmsnake.control.compiled import CompiledStepResult, KernelState
from rcmsnake.control.controller import Controller
from rcmsnake.control.fixtures import JointPositionLimits, JointVelocityLimits, VirtualRCM
from rcmsnake.kinematics.arm import UR5
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.kinematics.sdm import ConstantCurvatureSDM, SDMModel
from rcmsnake.planning.paths import Reference

pytestmark = pytest.mark.skipif(not (compiled.available() and compiled.enabled()),
                                reason="the compiled step is not built or switched off")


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
@pytest.mark.parametrize("layout", ["big-endian", "misaligned", "strided"])
def test_arrays_the_kernel_cannot_read_natively_give_the_right_step(setup, make_controller, layout):
    ctl = make_controller()
    state = _settled(setup, ctl)
    target = state.tip + np.array([1.5e-3, -5e-4, 3e-4])
    tip = state.tip + np.array([2e-5, 0.0, -1e-5])
    ref = ctl._step_python(state, target, tip=tip)
    for kwargs in (dict(q=state, target=_layouts(target)[layout], tip=tip),
                   dict(q=state, target=target, tip=_layouts(tip)[layout]),
                   dict(q=_layouts(state.q.copy())[layout], target=target, tip=tip)):
        res = ctl.step(kwargs["q"], kwargs["target"], tip=kwargs["tip"])
        assert res.status is ref.status
        np.testing.assert_allclose(res.dq, ref.dq, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.state.tip, ref.state.tip, rtol=0, atol=1e-15)


def test_clip_geometry_and_state_function_read_byte_order(setup):
    x = np.array([0.1, -0.2, 0.3])
    lo, hi = np.full(3, -0.15), np.full(3, 0.25)
    for name, arr in _layouts(x).items():
        np.testing.assert_array_equal(compiled.clip(arr, lo, hi), np.clip(x, lo, hi), err_msg=name)
    f = compiled.state_function(setup.robot)
    q = setup.q0.copy()
    q[6] = 2e-3
    ref = setup.robot.state(q)
    for name, arr in _layouts(q).items():
        np.testing.assert_array_equal(f(arr).tip, ref.tip, err_msg=name)
    state = f(q)
    assert type(state) is KernelState
    target = state.tip + 1e-3
    expected = compiled.geometry(state, target, setup.path_world[0], None)
    got = compiled.geometry(state, target.astype(">f8"), setup.path_world[0], None)
    np.testing.assert_allclose(got[:3], expected[:3], rtol=0, atol=1e-15)


# ------------------------------------------------------------- finding 11: threads
def test_two_threads_on_one_controller_get_the_serial_results(setup, make_controller, monkeypatch):
    ctl = make_controller()
    state = _settled(setup, ctl)
    ref = Reference(setup.path_world, setup.speed * 4)
    inputs, s = [], state
    for k in range(300):  # a path of (state, target) pairs, stepped serially first
        target = ref.at((k + 1) * ctl.dt)
        inputs.append((s, target))
        s = ctl.step(s, target).state
    try:
        monkeypatch.setattr(compiled, "_settings_match", lambda *args: False)
        assert not compiled._probe_daqp()  # unbound: the kernel calls daqp.solve
        compiled.set_enabled(True)  # every controller re-packs
        assert ctl.fast_path == "compiled" and not ctl._kernel.direct
        serial = [ctl.step(q, t).dq for q, t in inputs]
        results: dict[int, list] = {0: [], 1: []}
        old = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can

        def work(n):
            for _ in range(4):
                results[n].append([ctl.step(q, t).dq for q, t in inputs])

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
                for a, b in zip(run, serial):
                    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    finally:
        monkeypatch.undo()
        assert compiled._probe_daqp()  # bound again for the other tests
        compiled.set_enabled(True)


# --------------------------------------------------------------- finding 12: probe
@pytest.fixture()
def unchecked(monkeypatch, tmp_path):
    """This daqp treated as a release not in the checked list, with an empty cache; the
    child runs are counted."""
    monkeypatch.setenv("RCMSNAKE_CACHE", str(tmp_path))
    monkeypatch.setattr(compiled, "_CHECKED_RELEASES", frozenset())
    calls = []
    real_run = compiled.subprocess.run

    def run(*args, **kwargs):
        calls.append(args[0])
        return real_run(*args, **kwargs)

    monkeypatch.setattr(compiled.subprocess, "run", run)
    return calls, tmp_path


def test_an_unlisted_release_is_probed_once_per_install(unchecked):
    calls, cache = unchecked
    assert compiled._bind_daqp() == "c-api"
    assert len(calls) == 1 and (cache / "daqp-probe.json").is_file()
    assert compiled._bind_daqp() == "c-api"  # the cached verdict: no second child
    assert len(calls) == 1


def test_a_cached_failed_probe_uses_the_python_api_without_a_child(unchecked, monkeypatch):
    calls, cache = unchecked
    monkeypatch.setattr(compiled, "_probe_in_child", lambda: False)
    assert compiled._bind_daqp() == "python"
    monkeypatch.undo()  # (undoes the cache too: set it again)
    monkeypatch.setenv("RCMSNAKE_CACHE", str(cache))
    monkeypatch.setattr(compiled, "_CHECKED_RELEASES", frozenset())
    monkeypatch.setattr(compiled.subprocess, "run", lambda *a, **k: pytest.fail("probed again"))
    assert compiled._bind_daqp() == "python"


def test_a_crashing_child_means_the_python_api(unchecked, monkeypatch):
    calls, _ = unchecked
    monkeypatch.setattr(compiled, "_child_python", lambda: sys.executable)
    real = compiled.subprocess.run

    def crash(cmd, **kwargs):
        calls.append(cmd)
        return real([cmd[0], "-c", "import os; os.abort()"], **kwargs)

    monkeypatch.setattr(compiled.subprocess, "run", crash)
    assert compiled._bind_daqp() == "python"


@pytest.mark.parametrize("host", ["frozen", "embedded", "empty"])
def test_no_trusted_interpreter_skips_the_probe(unchecked, monkeypatch, tmp_path, host):
    calls, _ = unchecked
    if host == "frozen":
        monkeypatch.setattr(sys, "frozen", True, raising=False)
    else:  # sys.executable is the host program (or nothing), with no python beside it
        monkeypatch.setattr(sys, "executable", "" if host == "empty" else "/usr/bin/blender")
        monkeypatch.setattr(sys, "exec_prefix", str(tmp_path / "nowhere"))
    assert compiled._child_python() is None
    assert compiled._bind_daqp() == "python"
    assert calls == []


# ------------------------------------------------------ finding 14: crash-proofing
def test_uninitialised_kernel_objects_raise(setup):
    from rcmsnake.control import _compiled

    hollow = _compiled.Kernel.__new__(_compiled.Kernel)
    with pytest.raises(RuntimeError, match="not initialised"):
        hollow.last_problem()
    with pytest.raises(RuntimeError, match="not initialised"):
        hollow.state(setup.q0)
    with pytest.raises(RuntimeError, match="not initialised"):
        hollow.rows  # noqa: B018
    assert hollow.direct is False
    with pytest.raises(RuntimeError, match="not initialised"):
        _compiled.Kinematics.__new__(_compiled.Kinematics).state(setup.q0, 0.0)


class _Evil:
    """A number whose conversion empties the list it sits in."""

    def __init__(self, box):
        self.box = box

    def __float__(self):
        self.box.clear()
        return 0.0


def _same_outcome(ctl, state, target):
    def outcome(step):
        try:
            res = step(state, target)
        except Exception as err:  # noqa: BLE001 - compared, not hidden
            return type(err)
        return res.status, res.dq.tolist()

    assert outcome(ctl.step) == outcome(ctl._step_python)


def test_crafted_state_lists_fall_back_instead_of_crashing(setup, make_controller):
    ctl = make_controller()
    target = setup.robot.tip_position(setup.q0) + 1e-3
    for field in ("_rot", "_cols"):
        state = setup.robot.state(setup.q0)
        crafted: list = []
        crafted.extend([_Evil(crafted)] * 9 if field == "_rot" else [(_Evil(crafted),) * 6] * 6)
        setattr(state, field, crafted)
        _same_outcome(ctl, state, target)
    state = setup.robot.state(setup.q0)
    state._cols = [[0.0] * 6] * 6  # lists, not tuples
    _same_outcome(ctl, state, target)


def test_a_step_with_a_robot_state_input_keeps_a_copy(setup, make_controller):
    """A plain RobotState's arrays changed after the step do not reach the lazy problem."""
    ctl = make_controller()
    state = setup.robot.state(_settled(setup, ctl).q.copy())
    target = state.tip + 1e-3
    res = ctl.step(state, target)
    assert isinstance(res, CompiledStepResult)
    expected = ctl._step_python(setup.robot.state(state.q.copy()), target).problem
    state.q[:] = 0.0  # RobotState arrays are the caller's
    np.testing.assert_allclose(res.problem.state.q, expected.state.q, rtol=0, atol=0)
    np.testing.assert_allclose(res.problem.P, expected.P, rtol=0, atol=1e-15)


def _pairwise_rcm_codes(m: int) -> tuple[int, ...]:
    """The formula codes as the loop over entries laid the operands out (the reference)."""
    import math

    from rcmsnake.control import _compiled

    rng = np.random.default_rng(1000 + m)
    parts = {"csb": ([], [], []), "nj": ([], [], []), "nu": ([], [], [])}
    for _ in range(compiled._TRIALS):
        angles = rng.uniform(0.0, 2.0 * math.pi, m)
        cs = np.column_stack((np.cos(angles), np.sin(angles)))
        basis = compiled._operands(rng, 2, 3)
        normals = cs @ basis
        jac, u = compiled._operands(rng, 3, 7), compiled._operands(rng, 3)
        for key, pairs, out in (
                ("csb", [(cs[i], basis[:, j]) for i in range(m) for j in range(3)], normals.ravel()),
                ("nj", [(normals[i], jac[:, j]) for i in range(m) for j in range(7)],
                 (normals @ jac).ravel()),
                ("nu", [(normals[i], u) for i in range(m)], normals @ u)):
            parts[key][0].append([a for a, _ in pairs])
            parts[key][1].append([b for _, b in pairs])
            parts[key][2].append(out)
    codes: tuple[int, ...] = ()
    for a, b, out in parts.values():
        codes += tuple(max(c, 0) for c in _compiled.formula_codes(np.array(a), np.array(b), np.array(out)))
    return codes


@pytest.mark.parametrize("m", [3, 16, 37])
def test_polygon_formula_codes_match_the_entrywise_layout(m):
    compiled._formulas.pop(("rcm", m), None)
    assert compiled._rcm_formulas(m) == _pairwise_rcm_codes(m)


def test_a_2000_sided_polygon_steps_compiled_and_agrees(setup, make_controller):
    rcm = next(f for f in setup.controller.fixtures if isinstance(f, VirtualRCM))
    ctl = make_controller(replace=(rcm.replace(sides=2000),))
    assert ctl.fast_path == "compiled" and ctl._kernel.rows >= 2000
    state = _settled(setup, ctl, steps=20)
    target = state.tip + np.array([1e-3, 0.0, 0.0])
    res, ref = ctl.step(state, target), ctl._step_python(state, target)
    assert isinstance(res, CompiledStepResult) and res.status is ref.status
    np.testing.assert_allclose(res.dq, ref.dq, rtol=0, atol=1e-12)


# ----------------------------------------------- issue 19 item 6: what agrees, how well
@pytest.mark.parametrize("model", ["bernstein", "constant-curvature"])
def test_compiled_kinematics_are_robot_states_bit_for_bit(model):
    """The kernel's kinematics use the scalar formulas and libm calls of RobotState (no
    numpy products), so they agree bit for bit on any machine, for both SDM models."""
    sdm = SDMModel.default() if model == "bernstein" else ConstantCurvatureSDM()
    robot = CoupledRobot(UR5(), sdm)
    f = compiled.state_function(robot)
    lo, hi = sdm.cable_range
    rng = np.random.default_rng(19)
    for _ in range(3000):
        q = np.r_[rng.uniform(-np.pi, np.pi, 6), rng.uniform(lo, hi)]
        a, b = f(q), robot.state(q)
        assert type(a) is KernelState
        for name in ("tip", "axis", "axis_point", "snake_base", "tip_jacobian", "arm_jacobian"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=(name, q))


@pytest.mark.parametrize("model", ["bernstein", "constant-curvature"])
def test_whole_episodes_agree_on_both_models(setup, model):
    """Episodes stepped on each path from the same start: dq to 1e-12 at every step (the
    documented agreement), and bit for bit while numpy's product rounding is reproduced
    (``formulas_exact``), which this machine's test of the compiled step asserts."""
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
    for _ in range(6):
        fast = slow = st0
        target = st0.tip + rng.normal(size=3) * 4e-3
        for _ in range(40):
            a, b = ctl.step(fast, target), ctl._step_python(slow, target)
            assert a.status is b.status
            np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-12)
            if compiled.formulas_exact():
                assert a.dq.tolist() == b.dq.tolist()
            fast, slow = a.state, b.state
