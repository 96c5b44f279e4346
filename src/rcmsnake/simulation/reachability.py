"""The static reachability check of a scenario's path, before a run: every point must lie in
the SDM's tip set through the hole (insertion window, shaft cone, cable range)."""

from __future__ import annotations

import numpy as np

from ..errors import UnreachableError
from ..planning.workspace import out_of_reach_hint, unreachable_points
from ..scenario import Scenario, Setup

__all__ = ["check_reachable"]


def check_reachable(scenario: Scenario, setup: Setup) -> None:
    """Raise UnreachableError naming the first path point the SDM cannot reach."""
    d, ins, fx = scenario.data, scenario.settings.insertion, scenario.settings.fixtures
    points_hole = setup.hole.to_hole(setup.path_world)

    def unreachable(points: np.ndarray) -> np.ndarray:
        return unreachable_points(
            setup.robot.sdm, points, min_depth=ins.min_depth, max_depth=ins.max_depth, cone=fx.cone_max,
            radius=setup.radius, cable_lo=fx.cable_min, cable_hi=fx.cable_max,
        )

    bad = unreachable(points_hole)
    if bad.size:
        i = int(bad[0])
        p = np.round(points_hole[i] * 1e3, 2).tolist()
        path = d["path"]
        if setup.path_lines is not None:
            where = f"{path['file']}: line {setup.path_lines[i]}"
        else:
            where = f"{scenario.origin}: built-in path '{path['kind']}', point {i + 1}"
        raise UnreachableError(
            f"{where}: point {p} mm (hole frame) cannot be reached by the SDM through the hole (insertion "
            f"{d['insertion']['min_depth_mm']}-{d['insertion']['max_depth_mm']} mm, cone "
            f"{d['fixtures']['cone_max_deg']} deg); {bad.size} of {len(points_hole)} points are "
            "out of reach" + (out_of_reach_hint(setup.path_world, setup.hole, setup.path_frame,
                                                lambda p: 1.0 - unreachable(p).size / len(p),
                                                option="--path-frame")
                              if bad.size == len(points_hole) else "")
        )
