"""The collision checks' compiled inner loops, where they are built.

:data:`kernel` is the C extension ``rcmsnake.planning._collision`` (``setup.py``; optional)
or None: built without a C compiler, or switched off by ``RCMSNAKE_FAST=0`` in the
environment (as the sweep's and the control step's kernels are). Its callers read
``collision_kernel.kernel`` at each call and keep their Python path, which stays the
reference: collision-aware reach's search
(:meth:`~rcmsnake.planning.collision_search.CollisionSearch.free_tips`) and the free
space's distance (:meth:`~rcmsnake.planning.freespace.FreeSpace.clearance`, by
:func:`clearance`).
"""

from __future__ import annotations

import importlib
import math
import os
from types import ModuleType

import numpy as np

__all__ = ["clearance", "kernel"]

_built: ModuleType | None
try:
    _built = importlib.import_module("rcmsnake.planning._collision")
except ImportError:  # built without a C compiler
    _built = None

kernel: ModuleType | None = _built if os.environ.get("RCMSNAKE_FAST", "1").strip() != "0" else None


def clearance(field: np.ndarray, to_index: np.ndarray, channel_depth: float | None, channel_radius: float,
              points_hole: np.ndarray) -> np.ndarray | None:
    """FreeSpace.clearance by the kernel: the field interpolated trilinearly at hole-frame
    points (..., 3) (``to_index`` (3, 4) or (4, 4): hole frame -> field index; -1 beyond
    the grid), raised to the channel's exact clearance; None without the kernel."""
    k = kernel
    if k is None:
        return None
    p = np.ascontiguousarray(np.asarray(points_hole, dtype=float))
    out = np.empty(p.shape[:-1])
    ch = math.nan if channel_depth is None else float(channel_depth)
    k.clearance(out.reshape(-1), p.reshape(-1, 3), np.ascontiguousarray(field, dtype=float),
                np.ascontiguousarray(np.asarray(to_index, dtype=float)[:3]), (ch, float(channel_radius)))
    return out
