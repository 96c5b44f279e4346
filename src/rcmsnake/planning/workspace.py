"""Which tip positions the SDM can reach through the screw hole (a static check).

With the shaft pivoting at the RCM (angle ``psi <= cone`` to the hole axis), the snake
base at depth ``s`` past the RCM and the SDM bent by cable ``c`` to ``(x_b, z_b)`` in its
base frame, the tip lies at distance ``rho = sqrt((s + z_b)^2 + x_b^2)`` from the RCM at
an angle ``beta = atan2(x_b, s + z_b)`` from the shaft; rolling the bending plane and
tilting the shaft sweep every direction whose angle ``phi`` to the hole axis lies in
``[max(0, beta - cone), beta + cone]``. A point is reachable when some cable and depth
give its distance and angle. The RCM's lateral freedom (epsilon) and the cable grid's
resolution are allowed for as tolerance, so the check never rejects a reachable point;
the arm's own reach is checked by running the controller.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..kinematics.sdm import SDM
from .paths import HoleFrame

__all__ = ["FITS_FRACTION", "out_of_reach_hint", "unreachable_points"]

FITS_FRACTION = 0.5
"""A file out of reach in its frame "fits" the other frame (or the flipped hole axis) when at
least this share of its points is reachable there."""
_HINT_SAMPLES = 4096  # points of a file tried in the other frame (evenly spaced)


def unreachable_points(sdm: SDM, points_hole: np.ndarray, *, min_depth: float, max_depth: float,
                       cone: float, radius: float, cable_lo: float, cable_hi: float,
                       samples: int = 141) -> np.ndarray:
    """Indices of the points (hole frame, [m], (N, 3)) the SDM cannot reach.

    Args:
        sdm: The SDM model.
        min_depth, max_depth: Insertion limits of the snake base past the RCM [m].
        cone: Largest shaft angle to the hole axis [rad].
        radius: RCM radius epsilon [m] (lateral slack of the pivot).
        cable_lo, cable_hi: Cable range used [m].
    """
    cables = np.linspace(cable_lo, cable_hi, samples)
    tips = np.array([sdm.tip(float(c)) for c in cables])
    xb, zb = np.abs(tips[:, 0]), tips[:, 2]
    # Tolerance: the pivot's lateral slack plus the tip motion between grid cables.
    grid_step = float(np.max(np.linalg.norm(np.diff(tips, axis=0), axis=1))) if samples > 1 else 0.0
    tol = radius + grid_step
    bad = []
    for i, p in enumerate(np.asarray(points_hole, dtype=float)):
        r = float(np.linalg.norm(p))
        phi = math.acos(max(-1.0, min(1.0, p[2] / r))) if r > 0 else 0.0
        s = np.sqrt(np.maximum(r * r - xb * xb, 0.0)) - zb
        depth_ok = np.maximum(np.maximum(min_depth - s, s - max_depth), 0.0) <= tol
        beta = np.arctan2(xb, s + zb)
        ang_tol = tol / max(r, 1e-9)
        angle_ok = (np.maximum(0.0, beta - cone) - ang_tol <= phi) & (phi <= beta + cone + ang_tol)
        if not np.any(depth_ok & angle_ok & (xb <= r + tol)):
            bad.append(i)
    return np.array(bad, dtype=int)


def out_of_reach_hint(points_world: np.ndarray, hole: HoleFrame, frame: str | None,
                      reachable_share: Callable[[np.ndarray], float], *, option: str) -> str:
    """The probable slip behind a file whose every point is out of reach, as text to append
    to the error (``""`` when neither explanation fits).

    Two slips are tried, in this order:

    * the other frame: the file's numbers read in the hole frame instead of the world (or
      the reverse) fit -> ``"did you mean `--frame world`?"`` (``option`` names the flag);
    * a hole axis pointing out of the body: with world-frame points, the points lie on the
      outer side of the RCM (negative depth along the axis) and the flipped axis fits.

    Args:
        points_world: The points as read, world frame [m] (N, 3).
        hole: The frame the file's hole-frame coordinates refer to (hole 0).
        frame: The frame the points were read in ("hole", "world"; None: unknown, e.g. a
            lesion brought in by a CT transform, so no frame hint).
        reachable_share: Hole-frame points (N, 3) [m] -> share of them in reach.
    """
    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    if len(pts) > _HINT_SAMPLES:  # a share is all it needs: evenly spaced points of a long file
        pts = pts[np.linspace(0, len(pts) - 1, _HINT_SAMPLES).astype(np.intp)]
    if frame in ("hole", "world"):
        # hole: world = H p_file, so p_file (read as world) = H^-1 world; world: the reverse.
        other = "world" if frame == "hole" else "hole"
        alt = hole.to_hole(pts) if frame == "hole" else hole.to_world(pts)
        if reachable_share(hole.to_hole(alt)) >= FITS_FRACTION:
            return f"; in the {other} frame it would fit: did you mean `{option} {other}`?"
    if frame == "world":
        depth = (pts - hole.origin) @ hole.axis
        if float(np.median(depth)) < 0.0:
            flipped = HoleFrame(hole.origin, -hole.axis)
            if reachable_share(flipped.to_hole(pts)) >= FITS_FRACTION:
                axis = (np.round(-hole.axis, 4) + 0.0).tolist()
                return (f"; the points lie outside the body, behind the RCM along the hole axis (which "
                        f"points into the body): is the axis' sign flipped? did you mean axis = {axis}?")
    return ""
