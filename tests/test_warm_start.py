"""The warm start: each step starts DAQP from the working set its state carries (README,
"Fast path", "Each step starts DAQP where the last one ended").

A start changes how many iterations DAQP takes, never where it ends (P is positive
definite: the optimum is unique), up to DAQP's rounding: here 1e-9 (rad, m) on step-shaped
problems whose solutions are ~1e-2, far below any change of the active set. Both paths
carry the working set on the state the step returns, identically (``tests/test_fast_path.py``
asserts it at every step it compares); pickles and copies keep it; a state made from a
configuration, or changed by hand, has none.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from shared_helpers import daqp_bounds, screened_bindings

from rcmsnake.control import kernel
from rcmsnake.control.controller import StepStatus
from rcmsnake.control.fixtures import Constraint, Fixture
from rcmsnake.errors import InputError


def _problems(n=150, seed=3):
    """Step-shaped QPs: 7 variables, a tip task pulling dq ~1 cm, small weights, 10-60 rows
    of unit-scale normals, a third of them tight (slack 0-1e-5), a speed box."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        J = rng.normal(size=(3, 7)) * 0.3
        P = J.T @ J + np.diag(rng.uniform(1e-4, 1e-2, size=7) ** 2)
        c = -J.T @ rng.normal(size=3) * 1e-2
        m = int(rng.integers(10, 60))
        G = rng.normal(size=(m, 7))
        h = np.abs(rng.normal(size=m)) * rng.choice([0.0, 1e-5, 1e-3, 1e-2], size=m)
        box = np.full(7, 0.02)
        out.append((P, c, G, h, -box, box))
    return out


def _starts(rng, working, m):
    """Starts of every kind for a problem of 7 + m bounds: its own working set, none,
    random marks (on infinite bounds too), every bound marked, the working set shifted."""
    own = working.copy()
    rand = rng.choice([0, 0, 0, 1, 3], size=7 + m).astype(np.intc)
    every = np.ones(7 + m, dtype=np.intc)
    shifted = np.roll(own, 3)
    return {"own": own, "none": np.zeros(7 + m, dtype=np.intc), "random": rand,
            "every": every, "shifted": shifted}


@pytest.mark.parametrize("binding", screened_bindings(), ids=lambda b: "C" if b is None else "binding")
def test_any_start_ends_where_the_cold_solve_does(binding):
    rng = np.random.default_rng(11)
    warm_fewer = 0
    for P, c, G, h, lb, ub in _problems():
        m = G.shape[0]
        bu, bl = daqp_bounds(G, h, lb, ub)
        bl[:2] = -1e30  # two infinite lower bounds: a mark there must be ignored
        x0, flag0, w0, it0 = kernel.daqp_solve_rows(P, c, G, bu.copy(), bl.copy(), 1e-10, binding)
        assert flag0 == 1
        # the working set: its rows and bounds hold with equality at the solution
        rows = np.nonzero(w0[7:])[0]
        assert np.abs(G[rows] @ x0 - h[rows]).max(initial=0.0) <= 1e-9
        for j in np.nonzero(w0[:7])[0]:
            assert x0[j] == pytest.approx(bu[j] if w0[j] == 1 else bl[j], abs=1e-12)
        for name, start in _starts(rng, w0, m).items():
            x, flag, w, it = kernel.daqp_solve_rows(P, c, G, bu.copy(), bl.copy(), 1e-10, binding,
                                                    start)
            assert flag == 1, name
            np.testing.assert_allclose(x, x0, rtol=0, atol=1e-9, err_msg=name)
            if name == "own":
                assert it <= max(int(np.count_nonzero(w0)), 1), (it, it0)
                warm_fewer += it < it0
    assert warm_fewer >= 100  # started from its own working set, DAQP all but stops at once


def test_a_start_of_the_wrong_size_is_refused():
    P, c, G, h, lb, ub = _problems(1)[0]
    bu, bl = daqp_bounds(G, h, lb, ub)
    with pytest.raises(ValueError, match="start"):
        kernel.daqp_solve_rows(P, c, G, bu, bl, 1e-10, screened_bindings()[-1],
                               np.zeros(3, dtype=np.intc))


def test_steps_carry_their_working_set(setup, make_controller, unit):
    """Towards targets 3-30 mm away (the RCM's, the insertion's and the speed box's limits
    active): each step's new state carries the keys of rows of its own problem that are
    active at dq (an ok step's dq is the QP's solution), and its bounds at their limits;
    the next step starts from them."""
    ctl = make_controller()
    state = setup.robot.state(setup.q0)
    assert state.working_set == ((), (0,) * 7)
    rng = np.random.default_rng(4)
    tip0 = state.tip
    targets = [tip0 + unit(rng) * rng.uniform(3e-3, 3e-2) for _ in range(20)]
    carried = rows = 0
    for k in range(400):
        result = ctl.step(state, targets[k // 20])
        keys, box = result.state.working_set
        p = result.problem
        if result.status is StepStatus.OK:
            assert set(keys) <= set(p.keys.tolist())
            index = {key: i for i, key in enumerate(p.keys.tolist())}
            for key in keys:
                i = index[key]
                assert abs(p.G[i] @ result.dq - p.h[i]) <= 1e-9
            for j, mark in enumerate(box):
                if mark:
                    assert result.dq[j] == pytest.approx(p.ub[j] if mark == 1 else p.lb[j], abs=1e-12)
            # the next step's start: exactly the carried rows and bounds
            start = kernel.start_flags(result.state, p.keys)
            assert start[:7].tolist() == list(box)
            assert sorted(p.keys[np.nonzero(start[7:])[0]].tolist()) == sorted(keys)
            carried += len(keys) > 0 or any(box)
            rows += len(keys) > 0
        state = result.state
    print(f"\n{carried} ok steps carried a working set, {rows} with rows")
    assert carried >= 100 and rows >= 5


def test_pickles_and_copies_keep_the_working_set_and_changes_drop_it(setup, make_controller):
    ctl = make_controller()
    state = setup.robot.state(setup.q0)
    target = state.tip + np.array([0.0, 0.03, 0.0])  # far: the step's bounds hold dq
    for _ in range(3):
        state = ctl.step(state, target).state
    assert any(state.working_set[1])
    for twin in (pickle.loads(pickle.dumps(state)), copy.copy(state), copy.deepcopy(state)):
        assert twin.working_set == state.working_set
        assert twin.q.tolist() == state.q.tolist()
    changed = pickle.loads(pickle.dumps(state))
    changed.q = state.q + 1e-6
    assert changed.working_set == ((), (0,) * 7)
    kernel.keep_working_set(state, np.zeros(0, dtype=np.int64), None)
    assert state.working_set == ((), (0,) * 7)
    with pytest.raises(ValueError, match="bits"):
        kernel.keep_working_set(state, np.zeros(2, dtype=np.int64), np.zeros(3, dtype=np.intc))


def test_row_keys_name_fixture_and_row():
    """A row's key: its fixture's position times KEY_FIXTURE plus its key there."""
    keys = kernel.row_keys([2, 3], [0, 2], [np.array([5, 6]), None])
    assert keys.tolist() == [5, 6, 2 * kernel.KEY_FIXTURE, 2 * kernel.KEY_FIXTURE + 1,
                             2 * kernel.KEY_FIXTURE + 2]
    with pytest.raises(ValueError, match="keys for a block"):
        kernel.row_keys([2], [0], [np.array([1])])


class _Keyed(Fixture):
    """A fixture written in Python that names its two rows by keys of its own."""

    name = "keyed"

    def constraint(self, state, ctx):
        return Constraint(self.name, state.tip_jacobian[:2], np.ones(2), keys=np.array([70, 71]))

    def margin(self, state):
        return 1.0


def test_a_python_fixtures_own_keys_reach_the_problem(setup, make_controller):
    ctl = make_controller(add=[_Keyed()])
    state = setup.robot.state(setup.q0)
    result = ctl.step(state, setup.path_world[0])
    p = result.problem
    position = [f.name for f in ctl.fixtures].index("keyed")
    ours = [k - position * kernel.KEY_FIXTURE for k in p.keys.tolist()
            if k // kernel.KEY_FIXTURE == position]
    assert ours == [70, 71]


def test_bad_row_keys_are_refused():
    G, h = np.zeros((2, 7)), np.zeros(2)
    for keys in (np.array([1]), np.array([0.5, 1.5]), np.zeros((2, 1), dtype=int)):
        with pytest.raises(InputError, match="row keys"):
            Constraint("x", G, h, keys=keys)
    assert Constraint("x", G, h, keys=np.array([3, 4])).keys.tolist() == [3, 4]
