"""DAQP's C code compiled into the kernel: which path a build takes, and that it solves the
step's QPs as daqp's own extension does.

``setup.py`` compiles the C sources of the installed daqp release into
:mod:`rcmsnake.control.kernel`; the compiled step and the Python path's ``"daqp"`` backend
then both call that one build (so they agree bit for bit: ``tests/test_fast_path.py``).
Against daqp's wheel (another compiler, with daqp's ``-fassociative-math``) the solutions
may differ by rounding: here they must agree to 1e-12 (rad, m), a picometre, a hundredth
of DAQP's primal tolerance (1e-10, the 0.1 nm a constraint may be violated by) and far
below any change of the active set (which moves ``dq`` by micrometres or more), with the
same exit flag.
"""

from __future__ import annotations

import importlib.metadata

import numpy as np
import pytest
from shared_helpers import daqp_bounds, screened_bindings

from rcmsnake.control import compiled, kernel, solvers
from rcmsnake.control.solvers import get_solver
from rcmsnake.errors import SolverError
from rcmsnake.planning.paths import Reference

WITH_C = bool(kernel.daqp_c_version())
needs_c = pytest.mark.skipif(not WITH_C, reason="the kernel holds no DAQP C code (not compiled, "
                             "or built without DAQP's sources): the step calls daqp.solve")


def test_the_mode_names_the_daqp_path():
    mode = compiled.daqp_mode()
    built = kernel.daqp_c_version()
    if built and built == importlib.metadata.version("daqp"):
        assert mode == f"C {built}"
        assert solvers.daqp_c()[0] is kernel.daqp_solve
    else:
        assert mode.startswith("python (") and solvers.daqp_c()[0] is None, mode


@needs_c
def test_another_installed_release_is_called_through_its_binding(monkeypatch):
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version",
                        lambda name: "0.0.1" if name == "daqp" else real(name))
    fn, mode = solvers.daqp_c.__wrapped__()
    assert fn is None
    assert mode == f"python (DAQP {kernel.daqp_c_version()} compiled in, daqp 0.0.1 installed)"


@needs_c
def test_the_compiled_step_calls_the_c_code_not_the_binding(setup, make_controller, monkeypatch):
    import daqp

    calls = []
    real = daqp.solve

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(daqp, "solve", counting)  # before the controller packs its step
    was = compiled.enabled()
    compiled.set_enabled(True)  # also under RCMSNAKE_FAST=0: this test is about the compiled step
    try:
        ctl = make_controller()
        state = setup.robot.state(setup.q0)
        for _ in range(20):
            result = ctl.step(state, setup.path_world[0])
            assert isinstance(result, compiled.CompiledStepResult), result.message
            state = result.state
        assert ctl._kernel.calls_daqp_c and calls == []
        ctl._step_python(state, setup.path_world[0])  # the Python path's backend: the same C code
        assert calls == []
    finally:
        compiled.set_enabled(was)


def _step_problems(setup, make_controller, n=400):
    """The QPs of n tracking steps along the default path (P, c, G, h, lb, ub)."""
    ctl = make_controller()
    ref = Reference(setup.path_world, setup.speed * 4)
    state = setup.robot.state(setup.q0)
    out = []
    for k in range(n):
        target = ref.at((k + 1) * ctl.dt) if k >= 100 else setup.path_world[0]
        p = ctl.build(state, target)
        out.append((p.P, p.c, p.G, p.h, p.lb, p.ub))
        state = ctl.step(state, target).state
    return out


def _random_problems(n=300, seed=7, pull=1e-3, rows=(4, 33), slacks=(0.0, 1e-6, 1e-3)):
    """Step-shaped QPs: 7 variables, a 3-row tip task (its target ~``pull`` away) plus
    small weights, ``rows`` (4..32) rows of unit-scale normals with slacks from ``slacks``
    (0 to a millimetre) times |N(0, 1)|, a speed box."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        J = rng.normal(size=(3, 7)) * 0.3
        P = J.T @ J + np.diag(rng.uniform(1e-4, 1e-2, size=7) ** 2)
        c = -J.T @ rng.normal(size=3) * pull
        m = int(rng.integers(*rows))
        G = rng.normal(size=(m, 7))
        h = np.abs(rng.normal(size=m)) * rng.choice(list(slacks), size=m)
        box = np.full(7, 0.02)
        out.append((P, c, G, h, -box, box))
    return out


@needs_c
@pytest.mark.parametrize("source", ["steps", "random"])
def test_the_compiled_in_daqp_solves_as_the_wheel_does(setup, make_controller, source):
    import daqp

    problems = (_step_problems(setup, make_controller) if source == "steps"
                else _random_problems())
    identical = 0
    for P, c, G, h, lb, ub in problems:
        n = P.shape[0]
        bu, bl = daqp_bounds(G, h, lb, ub)
        x_c, flag_c = kernel.daqp_solve(P, c, G, bu.copy(), bl.copy(),
                                        np.zeros(n + h.shape[0], np.intc), 1e-10)
        x_w, _, flag_w, _ = daqp.solve(P, c, G, bu.copy(), bl.copy(),
                                       np.zeros(n + h.shape[0], np.intc), primal_tol=1e-10)
        assert flag_c == flag_w
        if flag_c in (1, 2):
            np.testing.assert_allclose(x_c, x_w, rtol=0, atol=1e-12)
            identical += x_c.tolist() == np.asarray(x_w).tolist()
    print(f"\n{source}: {identical} of {len(problems)} solutions bit-identical to the wheel's")


@needs_c
def test_malformed_problems_raise():
    P, c = np.eye(7), np.zeros(7)
    G = np.ones((2, 7))
    bu, bl, sense = np.ones(9), -np.ones(9), np.zeros(9, np.intc)
    x, flag = kernel.daqp_solve(P, c, G, bu, bl, sense, 1e-10)
    assert flag == 1 and np.allclose(x, 0.0)
    for bad in ((np.eye(6), c, G, bu, bl, sense), (P, c, np.ones((2, 6)), bu, bl, sense),
                (P, c, G, bu[:8], bl, sense), (P, c, G, bu, bl, sense[:8])):
        with pytest.raises(ValueError, match="do not fit"):
            kernel.daqp_solve(*bad, 1e-10)
    with pytest.raises(SolverError, match="daqp failed"):
        get_solver("daqp")(P, c, np.ones((2, 6)), np.ones(2), -np.ones(7), np.ones(7))


# ------------------------------------------------------------------ the screened solve
def _bounds(P, G, h, lb, ub):
    return (P.shape[0], *daqp_bounds(G, h, lb, ub))


def _far_problems():
    """Step-shaped QPs whose rows' slacks span 0 to 50 mm, so that the screen leaves many
    out, and whose tip task pulls dq far enough that some rows left out are violated by the
    first solve (its optimum): the re-solves run."""
    return _random_problems(200, 11, pull=2e-2, rows=(8, 60), slacks=(0.0, 1e-4, 1e-3, 1e-2, 5e-2))


@pytest.mark.parametrize("binding", screened_bindings(), ids=lambda b: "C" if b is None else "binding")
def test_the_screened_solve_solves_the_whole_problem(setup, make_controller, binding):
    """The rows left out of the first solve change nothing: the screened solve's solution
    is the whole problem's (the same exit flag; x to 1e-9, below any change of the active
    set), on the step's QPs, step-shaped random ones, and ones whose first solve violates
    rows it left out (counted: the re-solve runs)."""
    import daqp

    problems = (_step_problems(setup, make_controller, n=150) + _random_problems(n=150)
                + _far_problems())
    resolved = screened_out = 0
    for P, c, G, h, lb, ub in problems:
        n, bu, bl = _bounds(P, G, h, lb, ub)
        x_s, flag_s, _, _ = kernel.daqp_solve_rows(P, c, G, bu.copy(), bl.copy(), 1e-10, binding)
        x_w, _, flag_w, _ = daqp.solve(P, c, G, bu.copy(), bl.copy(),
                                       np.zeros(n + h.shape[0], np.intc), primal_tol=1e-10)
        assert flag_s == flag_w
        if flag_s in (1, 2):
            np.testing.assert_allclose(x_s, x_w, rtol=0, atol=1e-9)
            assert np.all(G @ x_s <= h + 1e-9)
        box = np.maximum(np.abs(bu[:n]), np.abs(bl[:n]))
        left = h > kernel.SCREEN * (np.abs(G) @ box)
        screened_out += int(left.sum())
        if left.any() and flag_w in (1, 2):
            x_r = daqp.solve(P, c, G[~left], np.concatenate([bu[:n], h[~left]]),
                             np.concatenate([bl[:n], np.full(int((~left).sum()), -1e30)]),
                             np.zeros(n + int((~left).sum()), np.intc), primal_tol=1e-10)[0]
            resolved += bool(np.any(G[left] @ x_r > h[left]))
    assert screened_out > 1000 and resolved >= 10, (screened_out, resolved)


@pytest.mark.parametrize("binding", screened_bindings(), ids=lambda b: "C" if b is None else "binding")
def test_the_screened_solve_finds_what_the_rows_left_out_forbid(binding):
    """A row left out of the first solve that its optimum violates is added and holds; an
    infeasible problem whose conflict needs a row left out is reported infeasible, as the
    whole problem is."""
    P, c = np.eye(2), np.array([-10.0, 0.0])  # the unconstrained optimum x = (10, 0)
    lb, ub = np.full(2, -20.0), np.full(2, 20.0)
    G, h = np.array([[1.0, 0.0]]), np.array([1.0])  # x0 <= 1: slack 1 > 0.005 * 20, left out
    n, bu, bl = _bounds(P, G, h, lb, ub)
    assert h[0] > kernel.SCREEN * 20.0
    x, flag, _, _ = kernel.daqp_solve_rows(P, c, G, bu, bl, 1e-10, binding)
    assert flag == 1 and x[0] == pytest.approx(1.0, abs=1e-12) and x[1] == pytest.approx(0.0, abs=1e-12)
    # x0 <= -0.9 (kept: a negative slack) and x0 >= -0.85 (slack 0.85 > 0.005: left out)
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    h = np.array([-0.9, 0.85])
    n, bu, bl = _bounds(P, G, h, np.full(2, -1.0), np.full(2, 1.0))
    x, flag, _, _ = kernel.daqp_solve_rows(np.eye(2), np.zeros(2), G, bu, bl, 1e-10, binding)
    assert flag == -1  # DAQP's "infeasible"
    # the kept rows alone infeasible (x0 <= -0.9, x0 >= 0.95), a row left out (x1 <= 0.9):
    # the failed first solve hands the whole problem to DAQP, which finds it infeasible
    G = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    h = np.array([-0.9, -0.95, 0.9])
    n, bu, bl = _bounds(P, G, h, np.full(2, -1.0), np.full(2, 1.0))
    x, flag, _, _ = kernel.daqp_solve_rows(np.eye(2), np.zeros(2), G, bu, bl, 1e-10, binding)
    assert flag == -1
    # a two-sided row (0.5 <= x0 <= 1, slack 1 > 0.005) is never left out
    G, h = np.array([[1.0, 0.0]]), np.array([1.0])
    n, bu, bl = _bounds(P, G, h, np.full(2, -1.0), np.full(2, 1.0))
    bl[n] = 0.5
    x, flag, _, _ = kernel.daqp_solve_rows(np.eye(2), np.zeros(2), G, bu, bl, 1e-10, binding)
    assert flag == 1 and x[0] == pytest.approx(0.5, abs=1e-12)
    with pytest.raises(ValueError, match="do not fit"):
        kernel.daqp_solve_rows(P, c, np.ones((2, 3)), bu, bl, 1e-10, binding)


def test_the_re_solves_are_bounded_and_end_in_the_whole_problem():
    """Counted through daqp's binding: one solve where no row left out is violated; where
    the solves with rows left out keep violating others (here one more per solve), the
    third solve is the whole problem's, with its solution."""
    import daqp

    calls = []

    def counting(*args, **kwargs):
        calls.append(args[2].shape[0])  # the rows handed to DAQP
        return daqp.solve(*args, **kwargs)

    P, c = np.eye(2), np.array([-10.0, -10.0])  # the unconstrained optimum (10, 10)
    lb, ub = np.full(2, -20.0), np.full(2, 20.0)
    # A: x0 <= 1; B: -x0 + x1 / 2 <= 1; both slacks above 0.005 of their reach (0.1, 0.15)
    G, h = np.array([[1.0, 0.0], [-1.0, 0.5]]), np.array([1.0, 1.0])
    _, bu, bl = _bounds(P, G, h, lb, ub)
    x, flag, _, _ = kernel.daqp_solve_rows(P, c, G, bu.copy(), bl.copy(), 1e-10, counting)
    # (10, 10) breaks A only; (1, 10) then breaks B: after two solves, the whole problem
    assert calls == [0, 1, 2] and flag == 1
    np.testing.assert_allclose(x, [1.0, 4.0], rtol=0, atol=1e-12)
    calls.clear()
    G, h = np.array([[1.0, 0.0]]), np.array([15.0])  # left out, and not violated at (10, 10)
    _, bu, bl = _bounds(P, G, h, lb, ub)
    x, flag, _, _ = kernel.daqp_solve_rows(P, c, G, bu, bl, 1e-10, counting)
    assert calls == [0] and flag == 1
    np.testing.assert_allclose(x, [10.0, 10.0], rtol=0, atol=1e-12)
