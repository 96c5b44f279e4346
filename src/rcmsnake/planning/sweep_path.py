"""The executable path of a sweep: configurations for every waypoint, and timing.

This module's one job is turning tip polylines (hole frame) into executable waypoints:
:class:`PathBuilder` grows the path piece by piece, solving the cable and the arm's
joints of every waypoint by continuation (a piece whose configurations would leave a
joint's range or jump is refused before it is committed, so the caller can try it
another way); :func:`time_scale` gives every waypoint its time.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import UnreachableError
from . import sweep_kernel
from .sweep_ik import configurations
from .throughhole import ThroughHoleModel

SPEED_HEADROOM = 0.8  # a plan asks at most this fraction of any joint's speed limit
JOINT_LIMIT_MARGIN = 0.1  # [rad] a plan keeps the arm joints this far inside their limits
_WAYPOINT = 5e-4  # [m] largest waypoint spacing
_WAYPOINT_AZIMUTH = math.radians(5.0)  # largest roll (azimuth) change between waypoints
OUT_OF_REACH = "a waypoint is out of reach"  # PathBuilder.last_error: a waypoint has no cable


class PathBuilder:
    """The executable path, grown piece by piece: waypoints, cables and arm joints are
    solved as each piece is appended (continuation from the previous configuration), so a
    piece whose configurations would leave a joint's range or jump can be tried the other
    way round, or left out, before it is committed."""

    def __init__(self, model: ThroughHoleModel, seed: np.ndarray) -> None:
        self.model = model
        self.seed = np.asarray(seed, dtype=float)
        self.points: list[np.ndarray] = []
        self.kinds: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.last_error = ""
        self._seam: float | None = None
        self._sense = 0.0
        arm = model.robot.arm
        self._lo = arm.q_min + JOINT_LIMIT_MARGIN
        self._hi = arm.q_max - JOINT_LIMIT_MARGIN

    @property
    def size(self) -> int:
        """Waypoints committed so far."""
        return sum(p.shape[0] for p in self.points)

    def roll_sense(self) -> float:
        """+1 if the wrist turns with the azimuth about the hole axis, -1 against it (0: unknown)."""
        self.seam()
        return self._sense

    def seam(self) -> float | None:
        """The azimuth about the hole axis [rad] where the wrist is at +-pi, the middle of
        its range for loops that turn it by 2 pi either way: closed lanes start and end
        there. From the first configuration and the wrist's turning sense (probed)."""
        if self._seam is None and self.q:
            p = self.points[0][0]
            q0 = self.q[0][0]
            r, phi = math.hypot(p[0], p[1]), math.atan2(p[1], p[0])
            if r < 1e-9:
                return None
            probe = np.array([[r * math.cos(phi + 0.05), r * math.sin(phi + 0.05), p[2]]])
            cable = self.model.choose_cables(probe, start=float(q0[6]))
            if np.isnan(cable).any():
                return None
            pose = self.model.flange_poses(probe, cable)[0][0]
            q1 = self.model.arm_ik(pose, q0[:6])
            if q1 is None:
                return None
            sense = 1.0 if q1[5] >= q0[5] else -1.0
            self._sense = sense
            wrist = float(q0[5])
            target = math.pi if wrist >= 0 else -math.pi
            self._seam = phi + sense * (target - wrist)
        return self._seam

    @property
    def end(self) -> np.ndarray | None:
        return self.points[-1][-1] if self.points else None

    @property
    def wrist(self) -> float | None:
        return float(self.q[-1][-1, 5]) if self.q else None

    def solve(self, pts: np.ndarray, kinds: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
        """Waypoints, kinds and configurations of a piece that continues the path (its
        first point is not the path's current end), or None if it cannot be executed."""
        if self.points:
            pts = np.vstack((self.points[-1][-1], pts))  # self.end
            kinds = np.concatenate((kinds[:1], kinds))
        wp, wk = _waypoints(pts, kinds)
        start_cable = float(self.q[-1][-1, 6]) if self.q else None
        cables = self.model.choose_cables(wp, start=start_cable)
        if np.isnan(cables).any():
            self.last_error = OUT_OF_REACH
            return None
        seed = self.q[-1][-1] if self.q else self.seed
        try:
            q = configurations(self.model, wp, cables, seed, continuing=bool(self.q))
        except UnreachableError as err:
            self.last_error = str(err)
            return None
        bad = (q[:, :6] < self._lo) | (q[:, :6] > self._hi)
        if bad.any():
            j = int(np.flatnonzero(bad.any(axis=0))[0])
            self.last_error = (f"joint {j + 1}{' (the wrist roll)' if j == 5 else ''} would come within "
                               f"{JOINT_LIMIT_MARGIN:g} rad of its limit")
            return None
        lead = int(wk[0])
        if self.points:
            wp, wk, q = wp[1:], wk[1:], q[1:]
        return wp, wk, q, lead

    def commit(self, solved: tuple[np.ndarray, np.ndarray, np.ndarray, int]) -> None:
        wp, wk, q, lead = solved
        if self.kinds and wp.shape[0]:
            # A waypoint's kind is that of the segment leaving it: the path's old end now
            # leaves by the new body's first segment (a link or a transit).
            self.kinds[-1][-1] = lead
        if wp.shape[0]:
            self.points.append(wp)
            self.kinds.append(wk)
            self.q.append(q)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.vstack(self.points), np.concatenate(self.kinds), np.vstack(self.q)



def _waypoints(path: np.ndarray, kinds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints on the path at most ``_WAYPOINT`` apart and ``_WAYPOINT_AZIMUTH`` of
    azimuth about the hole axis apart (the roll follows the azimuth)."""
    fine_step = 1e-4
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    n = max(2, int(math.ceil(cum[-1] / fine_step)) + 1)
    s = np.unique(np.concatenate((np.linspace(0.0, cum[-1], n), cum)))
    fine = np.column_stack([np.interp(s, cum, path[:, k]) for k in range(3)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(kinds) - 1)
    fine_kinds = kinds[idx]
    phi = np.unwrap(np.arctan2(fine[:, 1], fine[:, 0]))
    kernel = sweep_kernel.kernel
    if kernel is not None:  # the same loop in C
        vertex_at = np.zeros(s.shape[0])
        at = np.searchsorted(s, cum)
        vertex_at[at[at < s.shape[0]]] = 1.0
        kept = np.empty(s.shape[0] + 1)
        count = kernel.waypoint_keep(np.ascontiguousarray(s), np.ascontiguousarray(phi), vertex_at,
                                     _WAYPOINT, _WAYPOINT_AZIMUTH, kept)
        keep_a = kept[:count].astype(np.intp)
        return fine[keep_a], fine_kinds[keep_a]
    keep = [0]
    last_s, last_phi = s[0], phi[0]
    vertex = set(np.searchsorted(s, cum).tolist())  # keep the path's own corners
    for i in range(1, s.shape[0] - 1):
        if (i in vertex and s[i] - last_s > 1e-9) or s[i + 1] - last_s > _WAYPOINT or \
                abs(phi[i + 1] - last_phi) > _WAYPOINT_AZIMUTH:
            keep.append(i)
            last_s, last_phi = s[i], phi[i]
    keep.append(s.shape[0] - 1)
    keep_a = np.array(keep)
    return fine[keep_a], fine_kinds[keep_a]


def time_scale(path: np.ndarray, q: np.ndarray, speed: float, limits: np.ndarray) -> np.ndarray:
    """Waypoint times: each segment at the sweep speed, slower where a joint needs it."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1) / speed
    joint = np.max(np.abs(np.diff(q, axis=0)) / (SPEED_HEADROOM * limits), axis=1)
    return np.concatenate(([0.0], np.cumsum(np.maximum(seg, joint))))
