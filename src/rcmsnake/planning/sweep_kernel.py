"""The sweep planner's compiled inner loops, where they are built.

:data:`kernel` is the C extension ``rcmsnake.planning._sweep`` (``setup.py``; optional) or
None: built without a C compiler, or switched off by ``RCMSNAKE_FAST=0`` in the
environment (as the compiled control step is). Its callers read ``sweep_kernel.kernel``
at each call and keep their Python path, which stays the reference: the swept volume
(:func:`~rcmsnake.planning.sweep_field.swept_volume`), the cable choice and its scores
(:meth:`~rcmsnake.planning.throughhole.ThroughHoleModel.choose_cables`), the reach margin
(:meth:`~rcmsnake.planning.throughhole.ThroughHoleModel.reach_margin`), the link search
(:class:`~rcmsnake.planning.sweep_links.Linker`), the arm's joints along a path
(:func:`~rcmsnake.planning.sweep_ik.configurations`), the tip workspace's rows
(:class:`~rcmsnake.planning.tip_workspace.TipWorkspace`), the lesion's signed distance at
points (:meth:`~rcmsnake.planning.sweep_field.LesionField.distance`), the waypoints kept
along a path (``sweep_path._waypoints``) and the tabulated reach margin's interpolation
(:class:`~rcmsnake.planning.sweep_lattice.MarginTable`).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

# Every loop the callers use: an extension built from an older _sweep.c (an in-place build
# not redone after an update) lacks some, and counts as not built.
_LOOPS = ("first_contact", "cable_path", "cable_scores", "arm_path", "reach_margin", "grid_astar",
          "row_intervals", "trilinear", "waypoint_keep",
          "margin_table")

_built: ModuleType | None
try:
    _built = importlib.import_module("rcmsnake.planning._sweep")
except ImportError:  # built without a C compiler
    _built = None
if _built is not None and not all(hasattr(_built, name) for name in _LOOPS):
    _built = None

kernel: ModuleType | None = _built if os.environ.get("RCMSNAKE_FAST", "1").strip() != "0" else None
