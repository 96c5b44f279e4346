"""Shared set-ups for the robot, fixture and controller tests.

The default scenario is built once per session (it solves the initial pose by least
squares); tests that change a controller build their own from it with ``make_controller``
so no test leaks a replaced backend or a tightened fixture into another.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rcmsnake.control.controller import Controller
from rcmsnake.kinematics.arm import UR5
from rcmsnake.kinematics.robot import CoupledRobot
from rcmsnake.scenario.schema import load_scenario

try:
    from rcmsnake.kinematics.sdm import SDMModel

    def default_sdm():
        return SDMModel.default()
except ImportError:  # pragma: no cover - the fitted model is not importable yet
    from rcmsnake.kinematics.sdm import ConstantCurvatureSDM

    def default_sdm():
        return ConstantCurvatureSDM()


@pytest.fixture(scope="module", params=["compiled", "python"])
def step_path(request):
    """Run a module's tests on the compiled step and again on the Python path only
    (``pytestmark = pytest.mark.usefixtures("step_path")``)."""
    from rcmsnake.control import compiled

    if request.param == "compiled" and not compiled.available():
        pytest.skip("the compiled extension is not built (tests/test_fast_path.py says so)")
    before = compiled.enabled()
    compiled.set_enabled(request.param == "compiled")
    try:
        yield request.param
    finally:
        compiled.set_enabled(before)


@pytest.fixture(scope="session")
def setup():
    """The default scenario's set-up (robot, controller, hole, q0, path)."""
    return load_scenario().build()


@pytest.fixture(scope="session")
def robot(setup) -> CoupledRobot:
    return setup.robot


@pytest.fixture(scope="session")
def sdm():
    return default_sdm()


@pytest.fixture(scope="session")
def ur5_robot(sdm) -> CoupledRobot:
    """UR5 + the default SDM model, 30 cm tool, no roll."""
    return CoupledRobot(UR5(), sdm)


@pytest.fixture()
def make_controller(setup):
    """Factory: a fresh controller with the default settings; any of them may be replaced.

    ``make_controller(fixtures=None, replace=(), add=(), **settings)``: ``fixtures``
    replaces the default list, ``replace`` swaps fixtures of the same name, ``add``
    appends fixtures.
    """
    base = setup.controller

    def make(fixtures=None, *, replace=(), add=(), **settings) -> Controller:
        fx = list(base.fixtures if fixtures is None else fixtures)
        for new in replace:
            names = [f.name for f in fx]
            assert new.name in names, f"no fixture named {new.name!r} to replace"
            fx[names.index(new.name)] = new
        fx.extend(add)
        kwargs = {"dt": base.dt, "weights": base.weights, "max_tip_step": base.task.max_step,
                  "solver": base.solver_name, "max_backtracks": base.max_backtracks,
                  "tasks": base.tasks}
        kwargs.update(settings)
        return Controller(base.robot, fx, **kwargs)

    return make


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@pytest.fixture()
def unit():
    """``unit(rng)``: a uniformly random unit 3-vector."""
    return random_unit


def drive(controller: Controller, q, target, steps: int):
    """Step ``controller`` from ``q`` towards ``target``; return the list of results."""
    results = []
    for _ in range(steps):
        res = controller.step(q, target)
        results.append(res)
        q = res.state
    return results


@pytest.fixture()
def run():
    """``run(controller, q, target, steps)`` -> list of StepResult."""
    return drive


@pytest.fixture(scope="session")
def default_cli_run(tmp_path_factory: pytest.TempPathFactory):
    """``rcmsnake simulate`` with no arguments, run once per test session in a fresh working
    directory (it writes ``results/`` there); returns that directory."""
    import subprocess
    import sys

    base = tmp_path_factory.mktemp("default_cli_run")
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "simulate"], check=False,
                          cwd=base, capture_output=True, text=True, timeout=600)
    (base / "stdout.txt").write_text(proc.stdout, encoding="utf-8")
    (base / "stderr.txt").write_text(proc.stderr, encoding="utf-8")
    assert proc.returncode == 0, proc.stderr
    return base


@pytest.fixture(scope="session")
def sweep_cli_run(tmp_path_factory: pytest.TempPathFactory):
    """``rcmsnake sweep LESION --speed 40 --out out`` of a small ellipsoid (``ellipsoid_npz``)
    in a subprocess (stderr a pipe, as in a log), once per session; returns (directory,
    completed process)."""
    import subprocess
    import sys

    base = tmp_path_factory.mktemp("sweep_cli_run")
    lesion = ellipsoid_npz(base / "lesion.npz")
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "sweep", str(lesion), "--speed", "40",
                           "--out", "out"], check=False, cwd=base, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    return base, proc


@pytest.fixture(scope="session")
def reach_cli_run(tmp_path_factory: pytest.TempPathFactory):
    """``rcmsnake reach LESION --out out`` of the same ellipsoid, as ``sweep_cli_run``."""
    import subprocess
    import sys

    base = tmp_path_factory.mktemp("reach_cli_run")
    lesion = ellipsoid_npz(base / "lesion.npz")
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "reach", str(lesion), "--out", "out"],
                          check=False, cwd=base, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return base, proc


def load_readme_tables():
    """``benchmarks/readme_tables.py`` (the README's tables as a registry of rows), as a module."""
    import importlib.util
    import sys
    from pathlib import Path

    name = "readme_tables"
    if name not in sys.modules:
        path = Path(__file__).resolve().parent.parent / "benchmarks" / "readme_tables.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up by name
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="session")
def row_run():
    """``row_run(key)``: the SimulationResult of the README results table's row ``key`` (the
    default scenario with the row's overrides), run once per session and shared by every test
    that asks for it."""
    from rcmsnake.outputs import simulate
    from rcmsnake.scenario.schema import load_scenario

    table = load_readme_tables().RESULTS
    cache: dict = {}

    def run(key: str):
        if key not in cache:
            overrides = {k: dict(v) for k, v in table.row(key).overrides.items()}
            cache[key] = simulate(load_scenario().with_overrides(**overrides), plots=False)
        return cache[key]

    return run


def ellipsoid_npz(path, centre_mm=(2.0, -1.0, 66.0), semi_mm=(6.0, 5.0, 4.0), voxel_mm=0.5):
    """An ellipsoid in hole 0's frame as a .npz mask (mm affine, hole frame)."""
    extent = max(semi_mm) + 1.0
    n = int(math.ceil(2 * extent / voxel_mm)) + 1
    lo = np.asarray(centre_mm) - extent
    idx = np.indices((n, n, n)).reshape(3, -1).T
    local = lo + idx * voxel_mm - np.asarray(centre_mm)
    mask = (np.sum((local / np.asarray(semi_mm)) ** 2, axis=1) <= 1.0).reshape(n, n, n)
    affine = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])
    affine[:3, 3] = lo
    np.savez(path, mask=mask, affine=affine)
    return path


def two_hole_lesion_npz(path):
    """A ``deadzone-shell`` lesion (seed 4, scale 0.75, 42 mm deep, 1 mm voxels: most of it
    in hole 0's dead zone, hole 2 reaching 82 % of what can be cut, hole 1 5 % more) as a
    world-frame ``.npz`` that ``--hole auto`` sweeps through two holes (2 then 1) of
    ``examples/cup_3holes.toml``, in seconds (tests/test_sweep_segments.py checks that it
    takes two). (A ``pocket`` took two holes only while one hole's plan left part of it.)"""
    from pathlib import Path

    from rcmsnake.planning.lesion import write_lesion_npz
    from rcmsnake.planning.lesion_classes import class_lesion
    from rcmsnake.scenario.schema import load_scenario

    cup = load_scenario(Path(__file__).resolve().parents[1] / "examples" / "cup_3holes.toml")
    write_lesion_npz(path, class_lesion("deadzone-shell", cup.hole(), seed=4, scale=0.75, voxel_mm=1.0,
                                        depth_mm=42.0))
    return path
