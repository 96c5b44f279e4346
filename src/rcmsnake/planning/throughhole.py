"""Configurations of the coupled robot with the shaft through a screw hole's centre.

This module's one job: for a tip position behind the hole, the configurations that put
the tip there with the shaft passing through the RCM point, and the margins they keep to
every limit. With the shaft through the RCM along ``d`` (angle ``psi <= cone`` to the
hole axis), the snake base at depth ``s`` past the RCM and the SDM bent by cable ``c`` to
``(x_b, z_b)`` in its base frame, the tip lies at distance ``rho = sqrt((s + z_b)^2 +
x_b^2)`` from the RCM at the angle ``beta = atan2(x_b, s + z_b)`` from the shaft.

The **outward branch** used by sweeps: the bending plane contains the hole axis and the
tip, the SDM bending away from the axis (the roll about the shaft follows the tip's
azimuth about the hole axis). The shaft then lies in the same plane at the signed angle
``psi = theta - beta`` (``theta`` the tip's angle to the hole axis), and each cable gives
exactly one configuration. This branch reaches every point the symmetric reach model
reaches (``|theta - beta| <= cone`` for some cable with ``s`` in the window), and is
smooth everywhere except on the hole axis itself, where the azimuth is undefined; sweeps
go around the axis, never through it.

The arm's joints for such a pose come from Newton's method on the flange pose, seeded by
a neighbouring configuration (the continuation keeps one IK branch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import UnreachableError
from ..kinematics.robot import CoupledRobot
from . import sweep_kernel
from .paths import HoleFrame

__all__ = ["Margins", "ThroughHoleModel"]


@dataclass(frozen=True)
class Margins:
    """How far inside each limit a plan keeps: the controller's own margins (its cone row
    keeps 0.1 deg, its insertion rows 0.1 mm, inside the limits; the cable box none) plus a
    tracking allowance, so the reference keeps off a row the controller holds: 0.02 deg of
    shaft angle (12-22 um of tip at 35-64 mm; the sweeps of lesions along the reach boundary
    track to p95 0.0001-0.006 mm), 0.05 mm of insertion and of cable. A tracking error beyond
    it costs tracking, never a limit: the controller holds its rows either way.

    Attributes:
        insertion: Insertion window margin [m].
        cone: Shaft-angle margin [rad].
        cable: Cable-range margin [m].
    """

    insertion: float = 1.5e-4
    cone: float = math.radians(0.12)
    cable: float = 5e-5


class ThroughHoleModel:
    """Tip positions <-> outward-branch configurations through one hole (see module doc).

    Args:
        robot: The coupled robot (its SDM model and tool length are used).
        hole: The hole frame (origin = RCM point, z = hole axis).
        min_depth, max_depth: Insertion window of the snake base past the RCM [m].
        cone: Largest shaft angle to the hole axis [rad].
        cable_lo, cable_hi: Cable range [m].
        margins: Margins kept inside the limits.
        samples: Cable samples of the SDM table.
    """

    def __init__(self, robot: CoupledRobot, hole: HoleFrame, *, min_depth: float, max_depth: float,
                 cone: float, cable_lo: float, cable_hi: float, margins: Margins = Margins(),
                 samples: int = 561) -> None:
        self.robot = robot
        self.hole = hole
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.cone = float(cone)
        self.cable_lo, self.cable_hi = float(cable_lo), float(cable_hi)
        self.margins = margins
        lo, hi = self.cable_lo + margins.cable, self.cable_hi - margins.cable
        self.cables = np.linspace(lo, hi, samples)
        tips = np.array([robot.sdm.tip(float(c)) for c in self.cables])
        self.xb = tips[:, 0].copy()
        self.zb = tips[:, 2].copy()
        for arr in (self.cables, self.xb, self.zb):
            arr.setflags(write=False)
        # reach_margin's table: every other cable (its max over cables moves by < 1 um)
        self._coarse = slice(None, None, 2) if samples > 300 else slice(None)
        # (points (n, 3), score (n, K)) -> score: a further rule on the cable choice, e.g. the
        # collision-free cables of a collision-aware sweep (planning/sweep_collision.py)
        self.cable_score: Any = None

    @classmethod
    def from_scenario(cls, scenario, robot: CoupledRobot, hole: HoleFrame,
                      margins: Margins = Margins()) -> ThroughHoleModel:
        ins, fx = scenario.settings.insertion, scenario.settings.fixtures
        return cls(robot, hole, min_depth=ins.min_depth, max_depth=ins.max_depth, cone=fx.cone_max,
                   cable_lo=fx.cable_min, cable_hi=fx.cable_max, margins=margins)

    # ------------------------------------------------------------------ margins
    def _table(self, rho: np.ndarray, theta: np.ndarray, which: slice = slice(None)
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per point and cable (N, K): insertion depth s, shaft angle psi, and the
        limiting margin [m] (insertion, cone as tip displacement rho * angle, cable)."""
        r = rho[:, None]
        xb, zb = self.xb[which], self.zb[which]
        q2 = r * r - xb[None, :] ** 2
        length = np.sqrt(np.maximum(q2, 0.0))
        s = length - zb[None, :]
        beta = np.arctan2(xb[None, :], length)
        psi = theta[:, None] - beta
        m = self.margins
        margin = np.minimum(np.minimum(s - self.min_depth, self.max_depth - s) - m.insertion,
                            r * (self.cone - m.cone - np.abs(psi)))
        margin = np.where(q2 > 0.0, margin, -np.inf)
        return s, psi, margin

    @staticmethod
    def _polar(points_hole: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        rho = np.linalg.norm(p, axis=1)
        theta = np.arccos(np.clip(p[:, 2] / np.maximum(rho, 1e-12), -1.0, 1.0))
        phi = np.arctan2(p[:, 1], p[:, 0])
        return rho, theta, phi

    def reach_margin(self, points_hole: object, chunk: int = 2048) -> np.ndarray:
        """Largest margin [m] over the cables at which the point is reached (>= 0: the
        planner may put the tip there), shape (N,)."""
        rho, theta, _ = self._polar(np.asarray(points_hole, dtype=float))
        out = np.empty(rho.shape[0])
        kernel = sweep_kernel.kernel
        if kernel is not None:  # the same margins in C, skipping cables that cannot be the max
            m = self.margins
            kernel.reach_margin(rho, theta, np.ascontiguousarray(self.xb[self._coarse]),
                                np.ascontiguousarray(self.zb[self._coarse]), out, self.min_depth,
                                self.max_depth, self.cone - m.cone, m.insertion)
            return out
        for i in range(0, rho.shape[0], chunk):
            out[i:i + chunk] = self._table(rho[i:i + chunk], theta[i:i + chunk],
                                           self._coarse)[2].max(axis=1)
        return out

    # ------------------------------------------------------------------ choose a cable
    def choose_cables(self, points_hole: np.ndarray, *, smooth: float = 2e-4,
                      start: float | None = None) -> np.ndarray:
        """The cable of every point of a path (N,), on one continuous branch.

        Each cable maximises the log-barrier of the point's margins (the configuration
        farthest inside every limit) plus a continuity term ``-((c - c_prev)/smooth)^2``
        that keeps neighbouring points on the same branch. A point that no cable reaches
        gets NaN.
        """
        rho, theta, _ = self._polar(points_hole)
        n = rho.shape[0]
        out = np.full(n, np.nan)
        prev = start
        scale_s = 0.5 * (self.max_depth - self.min_depth)
        m = self.margins
        mc = np.minimum(self.cables - self.cables[0], self.cables[-1] - self.cables) + 1e-4
        bias = 0.25 * np.log(mc / (self.cables[-1] - self.cables[0]))  # the cable-range term
        for i0 in range(0, n, 512):
            kernel = sweep_kernel.kernel
            if kernel is not None:  # the same scores in C (the same operations, in order)
                score = np.empty((min(512, n - i0), self.cables.shape[0]))
                kernel.cable_scores(rho[i0:i0 + 512], theta[i0:i0 + 512], self.xb, self.zb, bias, score,
                                    self.min_depth, self.max_depth, self.cone - m.cone, m.insertion,
                                    self.cone, scale_s)
            else:
                s, psi, margin = self._table(rho[i0:i0 + 512], theta[i0:i0 + 512])
                ms = np.minimum(s - self.min_depth, self.max_depth - s) - m.insertion
                mp = self.cone - m.cone - np.abs(psi)
                with np.errstate(divide="ignore", invalid="ignore"):
                    score = (np.log(np.maximum(ms, 1e-12) / scale_s)
                             + np.log(np.maximum(mp, 1e-12) / self.cone) + bias[None, :])
                score = np.where(margin >= 0.0, score, -np.inf)
            if self.cable_score is not None:
                chunk = np.asarray(points_hole, dtype=float).reshape(-1, 3)[i0:i0 + 512]
                score = self.cable_score(chunk, score)
            if kernel is not None:  # the same row loop in C (the same operations, in order)
                last = kernel.cable_path(np.ascontiguousarray(score), self.cables,
                                         out[i0:i0 + score.shape[0]],
                                         math.nan if prev is None else float(prev), float(smooth))
                prev = None if math.isnan(last) else last
                continue
            for j in range(score.shape[0]):
                row = score[j]
                if not np.isfinite(row.max()):
                    continue
                if prev is not None:
                    row = row - ((self.cables - prev) / smooth) ** 2 * 1e-2
                k = int(np.argmax(row))
                out[i0 + j] = self.cables[k]
                prev = self.cables[k]
        return out

    # ------------------------------------------------------------------ poses
    def flange_poses(self, points_hole: np.ndarray, cables: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flange poses (N, 4, 4) in the world, insertion depths s (N,) and shaft angles
        psi (N,) of the outward-branch configurations reaching the points with the cables."""
        p = np.asarray(points_hole, dtype=float).reshape(-1, 3)
        c = np.asarray(cables, dtype=float)
        rho, theta, phi = self._polar(p)
        xb, zb = self._tips(c)
        length = np.sqrt(np.maximum(rho**2 - xb**2, 0.0))
        s = length - zb
        psi = theta - np.arctan2(xb, length)
        u = np.column_stack((np.cos(phi), np.sin(phi), np.zeros_like(phi)))
        z = np.array([0.0, 0.0, 1.0])
        d = np.sin(psi)[:, None] * u + np.cos(psi)[:, None] * z
        e = np.cos(psi)[:, None] * u - np.sin(psi)[:, None] * z
        y = np.cross(d, e)
        base = np.stack((e, y, d), axis=2)  # columns x, y, z of the snake base (hole frame)
        cr, sr = math.cos(self.robot.roll), math.sin(self.robot.roll)
        rz_inv = np.array([[cr, sr, 0.0], [-sr, cr, 0.0], [0.0, 0.0, 1.0]])
        rot = self.hole.rotation @ base @ rz_inv
        origin = self.hole.origin + ((s - self.robot.tool_length)[:, None] * d) @ self.hole.rotation.T
        poses = np.zeros((p.shape[0], 4, 4))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = origin
        poses[:, 3, 3] = 1.0
        return poses, s, psi

    def _tips(self, cables: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The SDM tip (x, z) in its base frame for every cable; cables of the table (those
        :meth:`choose_cables` gives) are looked up, the same values ``sdm.tip`` gives."""
        c = np.asarray(cables, dtype=float).reshape(-1)
        k = np.clip(np.searchsorted(self.cables, c), 0, self.cables.shape[0] - 1)
        hit = self.cables[k] == c
        xb, zb = self.xb[k], self.zb[k]
        for i in np.flatnonzero(~hit):
            tip = self.robot.sdm.tip(float(c[i]))
            xb[i], zb[i] = tip[0], tip[2]
        return xb, zb

    def arm_ik(self, pose: np.ndarray, seed: np.ndarray, *, iterations: int = 30,
               tol: float = 1e-10) -> np.ndarray | None:
        """Arm joints (6,) whose flange is at ``pose``, by Newton's method from ``seed``
        (None if it does not converge; the joint limits are the caller's to check)."""
        arm = self.robot.arm
        q = np.array(seed, dtype=float)
        target_r = pose[:3, :3]
        target_p = pose[:3, 3]
        for _ in range(iterations):
            fk, jac = arm.fk_jacobian(q)
            r = fk[:3, :3]
            err = np.empty(6)
            err[:3] = target_p - fk[:3, 3]
            # Rotation error: 1/2 sum_i r_i x t_i (the small rotation taking r to t), the
            # columns' cross products summed: the skew part of M = R T^T.
            m = r @ target_r.T
            err[3] = 0.5 * (m[1, 2] - m[2, 1])
            err[4] = 0.5 * (m[2, 0] - m[0, 2])
            err[5] = 0.5 * (m[0, 1] - m[1, 0])
            if float(np.max(np.abs(err))) < tol:
                return q
            try:
                dq = np.linalg.solve(jac, err)
            except np.linalg.LinAlgError:
                dq = np.linalg.lstsq(jac, err, rcond=1e-10)[0]
            norm = float(np.max(np.abs(dq)))
            if norm > 0.3:
                dq *= 0.3 / norm
            q = q + dq
        return None

    def arm_ik_far(self, pose: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        """Arm joints (6,) for ``pose`` from a seed that may be far away (bounded nonlinear
        least squares, then Newton to full precision); None if the arm cannot take it."""
        from scipy.optimize import least_squares

        arm = self.robot.arm
        target_r, target_p = pose[:3, :3], pose[:3, 3]

        def residual(x: np.ndarray) -> np.ndarray:
            fk = arm.fk(x)
            return np.concatenate((fk[:3, 3] - target_p, 0.3 * (fk[:3, :3] - target_r).ravel()))

        sol = least_squares(residual, np.asarray(seed, dtype=float)[:6], xtol=1e-14, ftol=1e-14,
                            gtol=1e-14, max_nfev=3000, bounds=(arm.q_min, arm.q_max))
        return self.arm_ik(pose, sol.x)

    def configurations(self, points_hole: np.ndarray, cables: np.ndarray, seed: np.ndarray,
                       *, max_joint_step: float = 0.2, continuing: bool = False) -> np.ndarray:
        """Full configurations (N, 7) along a path, each arm IK seeded by the previous one
        (the first from ``seed``: a neighbouring configuration when ``continuing``, else
        any, e.g. the scenario's set-up).

        Raises:
            UnreachableError: the arm cannot take a pose, or two neighbouring points need a
                joint jump larger than ``max_joint_step`` [rad] (a branch switch).
        """
        poses, _, _ = self.flange_poses(points_hole, cables)
        out = np.zeros((poses.shape[0], 7))
        q = np.asarray(seed, dtype=float)[:6]
        q_prev = q
        for i, pose in enumerate(poses):
            # Predictor: the previous step again (a smooth path), then Newton.
            q_new = self.arm_ik(pose, 2 * q - q_prev) if i > 1 else (
                self.arm_ik(pose, q) if i or continuing else self.arm_ik_far(pose, q))
            if q_new is not None and i == 0 and not continuing:
                # The wrist (joint 6, the roll about the shaft) gives the same pose every
                # 2 pi: start it in (-pi, pi], the middle of its +-2 pi range.
                q_new[5] -= 2 * math.pi * round(q_new[5] / (2 * math.pi))
            if q_new is None and i > 1:
                q_new = self.arm_ik(pose, q)
            if q_new is None:
                where = np.round(self.hole.to_world(np.asarray(points_hole)[i]) * 1e3, 2).tolist()
                raise UnreachableError(
                    f"the arm cannot put the shaft through the hole for the sweep point {where} mm "
                    "(world) within its joint limits")
            outside = np.flatnonzero((q_new < self.robot.arm.q_min) | (q_new > self.robot.arm.q_max))
            if outside.size:
                raise self.limit_error(points_hole, i, int(outside[0]), float(q_new[outside[0]]))
            if (i or continuing) and float(np.max(np.abs(q_new - q))) > max_joint_step:
                raise self.jump_error(points_hole, i, float(np.max(np.abs(q_new - q))))
            out[i, :6] = q_new
            out[i, 6] = cables[i]
            q_prev, q = q, q_new
        return out

    def limit_error(self, points_hole: np.ndarray, i: int, joint: int, value: float) -> UnreachableError:
        """The error of :meth:`configurations` when waypoint ``i`` needs ``joint`` (0-based)
        at ``value`` [rad], outside its limits."""
        where = np.round(self.hole.to_world(np.asarray(points_hole).reshape(-1, 3)[i]) * 1e3, 2).tolist()
        return UnreachableError(f"the sweep point {where} mm (world) needs joint {joint + 1} at "
                                f"{math.degrees(value):.1f} deg, outside its limits")

    def jump_error(self, points_hole: np.ndarray, i: int, jump: float) -> UnreachableError:
        """The error of :meth:`configurations` when the joints jump by ``jump`` [rad] at
        waypoint ``i`` (a branch switch)."""
        where = np.round(self.hole.to_world(np.asarray(points_hole).reshape(-1, 3)[i]) * 1e3, 2).tolist()
        return UnreachableError(f"the sweep's configurations jump by {jump:.3f} rad at {where} mm (world): "
                                "no continuous branch there")
