"""A run kept in free space: the ``[collision]`` free-space fixture of ``simulate``, and ``body.csv``.

This module's one job is the collision plumbing of a closed-loop run:

* :func:`with_free_space`: with ``[collision] enabled = true`` the scenario's set-up gets a
  :class:`~rcmsnake.control.fixtures.freespace.FreeSpaceFixture` for hole 0, built from
  ``F = cavity ∪ bore ∪ drilled channel ∪ lesion ∪ free-space mask``
  (:class:`~rcmsnake.planning.freespace.FreeSpace`): the lesion is ``collision.lesion``
  (``simulate --lesion``), the mask ``collision.free_space`` (``simulate --free-space``),
  both read with the ``[lesion]`` keys (frame, voxel, to_world; the lesion's label). A mask
  without a lesion is the grid itself (the channel is drilled to it). Its initial
  configuration must lie in F (else an error names the deepest sample), so a run starts
  outside bone and the fixture keeps it there;
* :class:`BodyCsv`: ``body.csv``, the tool's samples on every tick (the plant's true
  configuration through the controller's body model), so the guarantee can be checked from
  outside the controller; :class:`SweepBodyCsv` the same for every segment of a
  collision-aware sweep (``tick`` runs on across segments, as its ``trajectory.csv``'s rows).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..control.fixtures.freespace import FreeSpaceDistance, FreeSpaceFixture
from ..errors import ScenarioError
from ..kinematics.body import BodyModel

if TYPE_CHECKING:  # pragma: no cover
    from ..control.controller import Controller
    from ..kinematics.robot import CoupledRobot
    from ..planning.lesion import Lesion
    from ..planning.paths import HoleFrame
    from ..scenario import Scenario, Setup
    from .recorders import TickRecord

__all__ = ["BODY_COLUMNS", "BodyCsv", "SweepBodyCsv", "body_recorders", "free_space_fixture", "free_space_fixture_of",
           "free_space_of", "with_free_space"]

BODY_COLUMNS = ("tick", "sample", "part", "x_mm", "y_mm", "z_mm", "radius_mm", "clearance_mm")
"""``body.csv``: per tick (0-based, as trajectory.csv's rows) and sample (0 = the first shaft
ball), ``part`` 0 shaft / 1 body ball / 2 end sample (the tube's last radius and end), the
sample's world position, its required clearance (``BodyModel.clearances``) and its
clearance to bone."""

_ROW = "%d,%d,%d,%.6f,%.6f,%.6f,%.6f,%.6f"  # a body.csv row (np.savetxt's format of it)
INSIDE_TOLERANCE = 1e-9  # [m] how far a set-up's start may lie outside F (rounding)


def free_space_fixture(scenario: Scenario, robot: CoupledRobot, hole: HoleFrame, lesion: Lesion, *,
                       free_space: Lesion | None = None, index: int = 0) -> FreeSpaceFixture:
    """The free-space fixture of hole ``index`` (frame ``hole``) for a lesion (and mask)."""
    from ..planning.freespace import CollisionSettings, FreeSpace

    settings = CollisionSettings.from_scenario(scenario)
    space = FreeSpace(settings, index, hole, lesion, free_space=free_space)
    body = BodyModel(robot.sdm, settings.sdm_radius, nominal_length=settings.sdm_length)
    return FreeSpaceFixture(FreeSpaceDistance(space, settings.shaft_radius), robot, body,
                            shaft_radius=settings.shaft_radius)


def free_space_of(scenario: Scenario) -> tuple[Lesion, Lesion | None]:
    """The lesion and the free-space mask a run's F is made of (``collision.lesion``,
    ``collision.free_space``); a mask alone is the lesion's place."""
    from ..planning.lesion import load_lesion

    c, opts = scenario.settings.collision, scenario.settings.lesion
    hole = scenario.hole()
    if c.lesion is None and c.free_space is None:
        raise ScenarioError(
            f"{scenario.origin}: collision.enabled: a run needs its free space: a lesion "
            "(collision.lesion, simulate --lesion) or a CT free-space mask (collision.free_space, "
            "simulate --free-space)")
    mask = (load_lesion(c.free_space, frame=opts.frame, hole=hole, voxel=opts.voxel,
                        to_world=opts.to_world_mm) if c.free_space is not None else None)
    if c.lesion is None:
        assert mask is not None
        return mask, None
    return load_lesion(c.lesion, frame=opts.frame, hole=hole, voxel=opts.voxel, to_world=opts.to_world_mm,
                       label=opts.label), mask


def with_free_space(scenario: Scenario, setup: Setup) -> Setup:
    """``setup`` with the free-space fixture added to its controller when
    ``[collision] enabled`` (else ``setup`` itself); see the module doc.

    Raises:
        ScenarioError / InputError / DataFileError: no free space given, a file that cannot
            be read, a mask on another grid, a body wider than the bore, a channel that
            misses the lesion, or a start outside F (one line each).
    """
    if not scenario.settings.collision.enabled:
        return setup
    lesion, mask = free_space_of(scenario)
    fixture = free_space_fixture(scenario, setup.robot, setup.hole, lesion, free_space=mask)
    state = setup.robot.state(setup.q0)
    smp = fixture.samples(state)
    worst = int(np.argmin(smp.clearance))
    if smp.clearance[worst] < -INSIDE_TOLERANCE:
        part = ("shaft", "SDM body", "SDM tube's end")[int(smp.parts[worst])]
        where = np.round(setup.hole.to_hole(smp.points[worst]) * 1e3, 2).tolist()
        raise ScenarioError(
            f"{scenario.origin}: [collision]: the initial set-up (insertion.initial_depth_mm "
            f"{scenario.settings.insertion.initial_depth * 1e3:g} mm, SDM straight) puts the {part} "
            f"into bone at {where} mm (hole frame; clearance {smp.clearance[worst] * 1e3:.2f} mm): "
            "the free space must hold the start (a channel or mask reaching it)")
    controller = _with_fixture(setup.controller, fixture)
    return replace(setup, controller=controller)


def _with_fixture(controller: Controller, fixture: FreeSpaceFixture) -> Controller:
    from ..control.controller import CABLE_GUARD, Controller

    given = tuple(f for f in controller.fixtures if f.name != CABLE_GUARD)
    return Controller(controller.robot, (*given, fixture), dt=controller.dt, weights=controller.weights,
                      max_tip_step=controller.task.max_step, solver=controller.solver_name,
                      max_backtracks=controller.max_backtracks, tasks=controller.tasks,
                      pull_back=controller.pull_back)


def free_space_fixture_of(controller: Controller) -> FreeSpaceFixture | None:
    """The controller's free-space fixture, if any."""
    return next((f for f in controller.fixtures if isinstance(f, FreeSpaceFixture)), None)


class BodyCsv:
    """``body.csv`` (:data:`BODY_COLUMNS`): the tool's samples on every tick, from the
    plant's true configuration and the fixture's body model, ``%.6f`` mm (1 nm)."""

    def __init__(self, path: Path, fixture: FreeSpaceFixture | None) -> None:
        self.fixture = fixture
        self.min_clearance = np.inf
        self.ticks = self.samples = 0
        self._fh = open(path, "w", encoding="utf-8", newline="")
        self._fh.write(",".join(BODY_COLUMNS) + "\n")

    def record(self, rec: TickRecord) -> None:
        self._write([rec.k], [rec.true_state.q])

    def record_block(self, block) -> None:  # the compiled tick loop's ticks (recorders.TickBlock)
        self._write(range(block.k0, block.k0 + block.n), block.q)

    def _write(self, ticks, qs) -> None:
        """The samples of the true configurations ``qs`` as the rows of ``ticks``."""
        f = self.fixture
        if f is None:
            raise RuntimeError("body.csv: no free-space fixture to sample the body with")
        lines: list[str] = []
        for k, q in zip(ticks, qs):
            smp = f.samples(f.robot.state(np.asarray(q, dtype=float), measured=True))
            n = len(smp.radii)
            clearance = smp.clearance
            self.min_clearance = min(self.min_clearance, float(clearance.min()))
            self.ticks += 1
            self.samples = n
            body = np.column_stack((smp.points * 1e3, smp.radii * 1e3, clearance * 1e3)).tolist()
            parts = smp.parts.tolist()
            # np.savetxt's "%d,%d,%d,%.6f,..." per row
            lines.extend(_ROW % (k, i, p, *b) for i, (p, b) in enumerate(zip(parts, body)))
        if lines:
            self._fh.write("\n".join(lines) + "\n")

    def summary(self) -> dict[str, float | int | None]:
        """``metrics.json``'s ``free_space``: the least logged clearance [mm] (None before a
        tick), the ticks and the samples a tick."""
        return {"min_clearance_mm": float(self.min_clearance) * 1e3 if self.ticks else None,
                "ticks": self.ticks, "samples_per_tick": self.samples}

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def body_recorders(controller: Controller, directory: Path) -> list[BodyCsv]:
    """``[BodyCsv(directory / "body.csv")]`` when the controller keeps a free space, else []."""
    fixture = free_space_fixture_of(controller)
    return [] if fixture is None else [BodyCsv(Path(directory) / "body.csv", fixture)]


class SweepBodyCsv(BodyCsv):
    """``body.csv`` of a collision-aware sweep: every segment's ticks (``tick`` the row of
    the sweep's ``trajectory.csv``: it runs on across segments), each through its segment's
    free-space fixture (a wave's F with ``body_in = "cleared"``; the clearance is to it).

    A segment-aware recorder (as :class:`~rcmsnake.simulation.sweep.SweepCsv`): the sweep
    calls ``segment(...)`` and ``use_controller(controller)`` before each segment, ``close``
    ends a segment, :meth:`finish` closes the file."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, None)
        self._row0 = 0  # the sweep's rows before this segment

    def segment(self, offset: float, hole: int, tips: object) -> SweepBodyCsv:
        self._row0 = self.ticks
        return self

    def use_controller(self, controller: Controller) -> None:
        """The segment's controller: its free-space fixture samples the body."""
        self.fixture = free_space_fixture_of(controller)

    def record(self, rec: TickRecord) -> None:
        self._write([self._row0 + rec.k], [rec.true_state.q])

    def record_block(self, block) -> None:
        self._write(range(self._row0 + block.k0, self._row0 + block.k0 + block.n), block.q)

    def close(self) -> None:
        """Per segment: flush (the file stays open for the next segment)."""
        if not self._fh.closed:
            self._fh.flush()

    def finish(self) -> None:
        super().close()
