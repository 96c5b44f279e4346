"""Arm joints for a sweep's waypoints, many at once (the plan's hot loop).

This module's one job: :func:`configurations` gives the same configurations as
:meth:`ThroughHoleModel.configurations` (one continuous IK branch, seeded by the previous
configuration) in far fewer Python steps. Where the sweep kernel is built
(:mod:`.sweep_kernel`), the whole continuation runs in C (the model's algorithm, step for
step). Else every ``stride``-th waypoint is solved in turn by Newton's method from the
previous one (continuation keeps the branch); the waypoints between get the interpolated
joints of their neighbours as seeds and are solved together by a batched Newton's method
(the arm's D-H chain and Jacobian in numpy over the batch). Anything unusual — a waypoint
that does not converge, a joint jump, the first waypoint of a plan — is handed to the
model's own sequential method, which raises its errors.
"""

from __future__ import annotations

import math

import numpy as np

from . import sweep_kernel
from .throughhole import ThroughHoleModel

_TOL = 1e-10


def _fk_jacobian(arm, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flange rotations (M, 3, 3), positions (M, 3) and Jacobians (M, 6, 6) of joints (M, 6),
    operation for operation the arm's scalar D-H chain."""
    m = q.shape[0]
    r = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
    p = np.zeros((m, 3))
    zs, ps = [], []
    for k, (di, ai, ca, sa) in enumerate(zip(arm._d, arm._a, arm._ca, arm._sa)):
        zs.append(r[:, :, 2].copy())
        ps.append(p.copy())
        ct, st = np.cos(q[:, k])[:, None], np.sin(q[:, k])[:, None]
        x = r[:, :, 0] * ct + r[:, :, 1] * st
        y = r[:, :, 1] * ct - r[:, :, 0] * st
        z = r[:, :, 2]
        ny = y * ca + z * sa
        nz = z * ca - y * sa
        p = p + z * di + x * ai
        r = np.stack((x, ny, nz), axis=2)
    jac = np.empty((m, 6, len(zs)))
    for k, (z, pk) in enumerate(zip(zs, ps)):
        jac[:, :3, k] = np.cross(z, p - pk)
        jac[:, 3:, k] = z
    return r, p, jac


def _newton(arm, poses: np.ndarray, seeds: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Batched Newton on flange poses (M, 4, 4) from seeds (M, 6): (joints, converged)."""
    q = seeds.copy()
    tr, tp = poses[:, :3, :3], poses[:, :3, 3]
    done = np.zeros(q.shape[0], dtype=bool)
    for _ in range(iterations):
        act = ~done
        if not act.any():
            break
        r, p, jac = _fk_jacobian(arm, q[act])
        mm = r @ np.transpose(tr[act], (0, 2, 1))
        err = np.column_stack((tp[act] - p, 0.5 * (mm[:, 1, 2] - mm[:, 2, 1]),
                               0.5 * (mm[:, 2, 0] - mm[:, 0, 2]),
                               0.5 * (mm[:, 0, 1] - mm[:, 1, 0])))
        ok = np.max(np.abs(err), axis=1) < _TOL
        idx = np.flatnonzero(act)
        done[idx[ok]] = True
        if ok.all():
            break
        go = ~ok
        try:
            dq = np.linalg.solve(jac[go], err[go][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            return q, done  # a singular batch: the caller falls back to the sequential method
        norm = np.max(np.abs(dq), axis=1)
        dq *= np.minimum(1.0, 0.3 / np.maximum(norm, 1e-300))[:, None]
        q[idx[go]] += dq
    return q, done


def configurations(model: ThroughHoleModel, points_hole: np.ndarray, cables: np.ndarray, seed: np.ndarray,
                   *, continuing: bool, max_joint_step: float = 0.2, stride: int = 6) -> np.ndarray:
    """Full configurations (N, 7) along a path (see the module docstring); the contract and
    the errors (``UnreachableError``) of :meth:`ThroughHoleModel.configurations`."""
    n = np.asarray(points_hole).reshape(-1, 3).shape[0]
    kernel = sweep_kernel.kernel
    if continuing and kernel is not None and n:
        return _compiled_path(kernel, model, points_hole, cables, seed, max_joint_step)
    if not continuing or n < 3 * stride:
        return model.configurations(points_hole, cables, seed, continuing=continuing,
                                    max_joint_step=max_joint_step)
    arm = model.robot.arm
    poses, _, _ = model.flange_poses(points_hole, cables)
    key = list(range(stride - 1, n, stride))
    if key[-1] != n - 1:
        key.append(n - 1)
    q = np.zeros((n, 6))
    prev = np.asarray(seed, dtype=float)[:6]
    before = prev
    for k in key:  # the continuation: each key waypoint from the one before
        guess = prev + (prev - before) if k > key[0] else prev
        sol = model.arm_ik(poses[k], guess)
        if sol is None:
            sol = model.arm_ik(poses[k], prev)
        if sol is None or float(np.max(np.abs(sol - prev))) > max_joint_step * stride:
            return model.configurations(points_hole, cables, seed, continuing=True,
                                        max_joint_step=max_joint_step)
        q[k] = sol
        before, prev = prev, sol
    # Between the key waypoints: seeds interpolated, one batched solve.
    anchors = np.array([-1] + key)
    values = np.vstack((np.asarray(seed, dtype=float)[:6], q[key]))
    rest = np.setdiff1d(np.arange(n), key)
    seeds = np.column_stack([np.interp(rest, anchors, values[:, j]) for j in range(6)])
    sol, ok = _newton(arm, poses[rest], seeds)
    if not ok.all():
        return model.configurations(points_hole, cables, seed, continuing=True, max_joint_step=max_joint_step)
    q[rest] = sol
    steps = np.abs(np.diff(np.vstack((np.asarray(seed, dtype=float)[:6], q)), axis=0))
    if float(steps.max()) > max_joint_step or np.any(q < arm.q_min) or np.any(q > arm.q_max) or \
            not math.isfinite(float(q.sum())):
        return model.configurations(points_hole, cables, seed, continuing=True, max_joint_step=max_joint_step)
    return np.column_stack((q, cables))


def _compiled_path(kernel, model: ThroughHoleModel, points_hole: np.ndarray, cables: np.ndarray,
                   seed: np.ndarray, max_joint_step: float) -> np.ndarray:
    """:meth:`ThroughHoleModel.configurations` (``continuing=True``) in C: the same
    continuation, predictor and Newton steps (the arm's D-H chain and Jacobian with the
    same operations, a 6x6 solve by partial pivoting). Where a joint leaves its limits or
    jumps, the model's error is raised from the C solution (the sequential method would
    stop at the same waypoint: re-running it only to say so cost a third of the plan);
    where Newton does not converge or meets a singular Jacobian, the model's own method
    runs the path and raises its error, or gets past it."""
    arm = model.robot.arm
    poses = np.ascontiguousarray(model.flange_poses(points_hole, cables)[0])
    n = poses.shape[0]
    q = np.zeros((n, 6))
    dh = [np.ascontiguousarray(x, dtype=float) for x in (arm._d, arm._a, arm._ca, arm._sa)]
    start = np.ascontiguousarray(np.asarray(seed, dtype=float)[:6])
    limits = [np.ascontiguousarray(x, dtype=float) for x in (arm.q_min, arm.q_max)]
    status, index, joint = kernel.arm_path(poses, start, q, *dh, *limits, float(max_joint_step))
    if status == 2:  # a joint outside its limits: the model's error, from the C solution
        raise model.limit_error(points_hole, index, joint, float(q[index, joint]))
    if status == 3:  # a jump: likewise
        before = q[index - 1] if index else start
        raise model.jump_error(points_hole, index, float(np.max(np.abs(q[index] - before))))
    if status:
        # No convergence or a singular Jacobian: the model's own method says so (its
        # error), or gets past it (its least squares on a singular step).
        return model.configurations(points_hole, cables, seed, continuing=True, max_joint_step=max_joint_step)
    return np.column_stack((q, cables))

