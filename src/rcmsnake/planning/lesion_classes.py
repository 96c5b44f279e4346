"""Seeded voxel lesions of the classes that break sweeps (tests, benchmarks, unseen shapes).

This module's one job is to make :class:`~rcmsnake.planning.lesion.Lesion` masks of hard
lesion *classes* directly on a voxel grid (no mesh, no ``trimesh``): each class is an
implicit solid in hole 0's frame (mm), turned by a seeded azimuth about the hole axis and
placed with a seeded jitter, so one class gives many instances. The classes name the
failure causes of issue 16, not particular lesions:

* ``ellipsoid``: a tilted ellipsoid (the easy case);
* ``dumbbell``: two bodies joined by a neck narrower than the cutter (a split admissible set);
* ``two-parts``: a small shallow body and a larger deep one, apart;
* ``thin-layer``: a slab normal to the hole axis whose admissible depth range is less than
  one layer spacing;
* ``torus``, ``crescent``: a ring (or 240 deg of one) around the hole axis (wrist wind-up);
* ``blob``: a large irregular lobed body (20 mL by default);
* ``deadzone-shell``: a body straddling the dead zone behind the cup (partly unreachable);
* ``pocket``: a body with a concave pocket cut into it;
* ``open-pocket``: the pocket's body centred on the hole axis, its pocket open towards the
  hole on the axis: the drilled channel runs through the pocket's mouth to its floor, and
  where it opens into the lesion the body must stay nearly straight (the admissible set
  there is a narrow column about the axis, which links and transits cross);
* ``finger``: a thin tilted finger (a capsule a little thicker than the cutter);
* ``tilted-pancake``: a flat ellipsoid tilted to the hole axis;
* ``small-offaxis``: a small sphere far off the axis;
* ``tilted-disc``: a thin disc (3.2-3.8 mm: the admissible set is about a voxel thick)
  tilted by a random 8-60 deg to the hole axis: on the voxel grid the admissible set
  splits into strips at different depths;
* ``parallel-slab``: a flat slab 4.5-5.5 mm thick whose faces are normal to the hole axis
  (parallel to the layers), a random outline;
* ``strips``: 2-4 thin bars (3.4-4.2 mm thick) at random depths and directions, apart;
* ``partly-out``: a sphere (7-10 mm radius) 50-60 deg off the hole axis at a random
  azimuth, straddling the tip set's lateral boundary (only part of it reachable: the
  band along the reach boundary);
* ``partly-far``: a sphere (6-8 mm radius) within 5 mm of the hole axis, centred 86.5-93.5 mm
  deep: across the tip set's far end, where the insertion limit (not the cone) bounds the
  reach (the band along the depth-bounded face).

``voxel_mm`` may be three edges (x, y, z of the world-aligned grid), e.g. CT-like
``(0.6, 0.6, 1.25)``: anisotropic voxels.

Absolute features (the neck, the slab's thickness, the finger's radius) are in mm and do
not scale with ``scale``, which scales the rest of the body. The last three classes draw
their shape parameters (tilt, thickness, outline, count) from the seed too.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..errors import InputError
from ..validation import finite_scalar
from .lesion import Lesion
from .paths import HoleFrame

__all__ = ["LESION_CLASSES", "class_lesion"]

LESION_CLASSES = ("ellipsoid", "dumbbell", "two-parts", "thin-layer", "torus", "crescent", "blob",
                  "deadzone-shell", "pocket", "open-pocket", "finger", "tilted-pancake", "small-offaxis",
                  "tilted-disc", "parallel-slab", "strips", "partly-out", "partly-far")

_Sdf = Callable[[np.ndarray], np.ndarray]  # points (N, 3) [mm], local frame -> < 0 inside


def class_lesion(kind: str, hole: HoleFrame, *, seed: int = 0, scale: float = 1.0,
                 voxel_mm: float | tuple[float, float, float] = 0.5,
                 depth_mm: float | None = None, pad_mm: float = 3.5) -> Lesion:
    """A lesion of class ``kind`` (see the module docstring) behind ``hole``.

    Args:
        kind: One of :data:`LESION_CLASSES`.
        hole: The hole frame the body is placed in (its centre at ``depth_mm`` on the axis,
            plus the class's own offset and a seeded jitter of up to 1.5 mm).
        seed: Seeds the azimuth, the jitter and the lobes.
        scale: Scales the body's size (not its absolute features).
        voxel_mm: Voxel edge [mm] of the world-aligned grid, or its three edges (x, y, z).
        depth_mm: Depth of the body's centre [mm] (default: the class's).
        pad_mm: Empty margin around the body [mm] (the sweep's over-cut is measured there).
    """
    if kind not in LESION_CLASSES:
        raise InputError(f"lesion class must be one of {', '.join(LESION_CLASSES)}, got {kind!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    s = finite_scalar(scale, "scale", lo=0.1, hi=5.0)
    edges = np.atleast_1d(np.asarray(voxel_mm, dtype=float)) if not isinstance(voxel_mm, bool) else None
    if edges is None or edges.shape not in ((1,), (3,)):
        raise InputError(f"voxel_mm must be one edge or three, got {voxel_mm!r}")
    h = np.array([finite_scalar(float(e), "voxel_mm", lo=0.05, hi=5.0, unit="mm") for e in edges])
    h = np.broadcast_to(h, (3,)).copy()
    rng = np.random.default_rng(seed)
    sdf, extent, default_depth, offset = _CLASSES[kind](s, rng)
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    jitter = rng.uniform(-1.5, 1.5, size=3)
    depth = default_depth if depth_mm is None else finite_scalar(depth_mm, "depth_mm", unit="mm")
    centre_local = np.array([offset[0], offset[1], depth]) + jitter
    rot = _rot_z(azimuth)
    centre_hole = rot @ centre_local if kind in ("torus", "crescent", "partly-out", "partly-far") else centre_local
    # The body's bounding box in the hole frame -> a world-aligned grid around it.
    r = extent + pad_mm
    corners = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-r, r)])
    world = hole.to_world((centre_hole + corners) * 1e-3) * 1e3
    lo, hi = world.min(axis=0), world.max(axis=0)
    n = np.ceil((hi - lo) / h).astype(int) + 1
    axes = [lo[k] + h[k] * np.arange(n[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    local = (hole.to_hole(grid * 1e-3) * 1e3 - centre_hole) @ rot  # body frame (azimuth undone)
    mask = (sdf(local) <= 0.0).reshape(tuple(n))
    if not mask.any():
        raise InputError(f"lesion class {kind!r} at scale {s:g} has no voxel at {voxel_mm} mm")
    affine = np.diag([*(h * 1e-3), 1.0])
    affine[:3, 3] = lo * 1e-3
    return Lesion(mask, affine, f"class:{kind}:seed{seed}")


# ------------------------------------------------------------------------------ primitives
def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ellipsoid(centre, semi, rot=None) -> _Sdf:
    c, a = np.asarray(centre, float), np.asarray(semi, float)
    m = np.eye(3) if rot is None else rot

    def f(p: np.ndarray) -> np.ndarray:
        q = (p - c) @ m
        k = np.linalg.norm(q / a, axis=1)
        return (k - 1.0) * float(a.min())  # < 0 inside, roughly a distance near the skin

    return f


def _capsule(a, b, radius: float) -> _Sdf:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a

    def f(p: np.ndarray) -> np.ndarray:
        u = np.clip((p - a) @ ab / float(ab @ ab), 0.0, 1.0)
        return np.linalg.norm(p - a - u[:, None] * ab, axis=1) - radius

    return f


def _torus(major: float, minor: float, arc: float = 2 * math.pi) -> _Sdf:
    def f(p: np.ndarray) -> np.ndarray:
        rho = np.hypot(p[:, 0], p[:, 1])
        d = np.hypot(rho - major, p[:, 2]) - minor
        if arc < 2 * math.pi:
            phi = np.abs(np.arctan2(p[:, 1], p[:, 0]))
            d = np.where(phi <= 0.5 * arc, d, np.maximum(d, 1.0))
        return d

    return f


def _union(*fs: _Sdf) -> _Sdf:
    return lambda p: np.min([f(p) for f in fs], axis=0)


def _minus(f: _Sdf, g: _Sdf) -> _Sdf:
    return lambda p: np.maximum(f(p), -g(p))


def _lobed(radius: float, rng: np.random.Generator, count: int) -> _Sdf:
    dirs = rng.normal(size=(count, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    amps = rng.uniform(0.3, 0.6, size=count)

    def f(p: np.ndarray) -> np.ndarray:
        n = np.linalg.norm(p, axis=1)
        d = p / np.maximum(n, 1e-9)[:, None]
        bumps = np.exp((d @ dirs.T - 1.0) * 3.0) @ amps
        return n - radius * (1.0 + bumps) / (1.0 + 0.5 * amps.mean())

    return f


# ------------------------------------------------------------------------------ the classes
# Each: (scale, rng) -> (sdf in the body frame [mm], half extent [mm], default depth [mm],
# (x, y) offset of the centre from the hole axis [mm]).
def _c_ellipsoid(s, rng):
    body = _ellipsoid((0, 0, 0), np.array([8.0, 6.0, 4.5]) * s, _rot_x(math.radians(30)))
    return body, 8.0 * s, 62.0, (2.0, 3.0)


def _c_dumbbell(s, rng):
    neck = 1.4  # [mm] radius: thinner than a 2 mm cutter less its 0.5 mm tolerance
    a, b = np.array([-7.0 * s - 3.0, 0, 0]), np.array([7.0 * s + 3.0, 0, 0])
    f = _union(_ellipsoid(a, np.array([5.0, 4.5, 4.0]) * s), _ellipsoid(b, np.array([5.0, 4.5, 4.0]) * s),
               _capsule(a, b, neck))
    return f, 12.0 * s + 3.0, 62.0, (0.0, 8.0)


def _c_two_parts(s, rng):
    small = _ellipsoid((0.0, 0.0, -9.0 * s - 2.0), np.array([3.2, 3.0, 2.8]) * s)
    large = _ellipsoid((0.0, 4.0 * s, 6.0 * s), np.array([8.0, 6.5, 5.0]) * s)
    return _union(small, large), 12.0 * s + 2.0, 62.0, (3.0, 0.0)


def _c_thin_layer(s, rng):
    half = 2.75  # [mm]: 5.5 mm thick; with a 2 mm cutter and 0.5 mm tolerance the
    # admissible depth range is 2.5 mm, less than the 2.85 mm layer spacing
    semi = np.array([9.0, 7.0]) * s

    def f(p: np.ndarray) -> np.ndarray:
        lateral = np.linalg.norm(p[:, :2] / semi, axis=1) - 1.0
        return np.maximum(lateral * float(semi.min()), np.abs(p[:, 2]) - half)

    return f, 9.0 * s + 1.0, 62.0, (3.0, -2.0)


def _c_torus(s, rng):
    return _torus(15.0 * s, 4.0 * s), 19.0 * s, 64.0, (0.0, 0.0)


def _c_crescent(s, rng):
    return _torus(14.0 * s, 4.5 * s, math.radians(240.0)), 19.0 * s, 62.0, (0.0, 0.0)


def _c_blob(s, rng):
    return _lobed(14.0 * s, rng, 5), 24.0 * s, 64.0, (2.0, 2.0)


def _c_deadzone(s, rng):
    # Centred near the 45.4 mm dead-zone boundary of the default insertion window.
    return _ellipsoid((0, 0, 0), np.array([9.0, 7.5, 6.0]) * s), 9.0 * s, 47.0, (3.0, 0.0)


def _c_pocket(s, rng):
    body = _ellipsoid((0, 0, 0), np.array([10.0, 8.0, 6.5]) * s)
    cavity = _ellipsoid((0.0, 0.0, -6.0 * s), np.array([6.0, 5.0, 5.0]) * s)
    return _minus(body, cavity), 10.0 * s, 63.0, (2.0, -3.0)


def _c_open_pocket(s, rng):
    body = _ellipsoid((0, 0, 0), np.array([10.0, 8.0, 6.5]) * s)
    cavity = _ellipsoid((0.0, 0.0, -6.0 * s), np.array([5.0, 4.5, 5.0]) * s)  # opens towards the hole
    return _minus(body, cavity), 10.0 * s, 63.0, (0.0, 0.0)


def _c_finger(s, rng):
    radius = 2.9  # [mm]: a little thicker than the cutter
    direction = _rot_x(math.radians(50.0)) @ np.array([0.0, 0.0, 1.0])
    half = 11.0 * s
    return _capsule(-half * direction, half * direction, radius), half + radius, 62.0, (6.0, 0.0)


def _c_tilted_pancake(s, rng):
    return (_ellipsoid((0, 0, 0), np.array([10.0, 8.0, 3.2]) * s, _rot_x(math.radians(40.0))),
            10.0 * s, 62.0, (2.0, 0.0))


def _c_small_offaxis(s, rng):
    return _ellipsoid((0, 0, 0), np.array([4.0, 4.0, 4.0]) * s), 4.0 * s, 60.0, (16.0, 0.0)


def _c_partly_out(s, rng):
    radius = rng.uniform(7.0, 10.0) * s
    theta = math.radians(rng.uniform(50.0, 60.0))  # the body's centre off the hole axis
    dist = rng.uniform(60.0, 68.0)
    return (_ellipsoid((0, 0, 0), np.array([radius] * 3)), radius, dist * math.cos(theta),
            (dist * math.sin(theta), 0.0))


def _c_partly_far(s, rng):
    radius = rng.uniform(6.0, 8.0) * s
    off = rng.uniform(0.0, 5.0)  # [mm] the centre's distance from the hole axis
    depth = rng.uniform(88.0, 92.0)  # the default window's far end: ~89.1 mm on the axis
    return _ellipsoid((0, 0, 0), np.array([radius] * 3)), radius, depth, (off, 0.0)


def _slab(half: float, semi: np.ndarray, rot: np.ndarray | None = None) -> _Sdf:
    """A flat elliptic slab of half thickness ``half`` [mm] (normal: local z, turned by ``rot``)."""
    m = np.eye(3) if rot is None else rot

    def f(p: np.ndarray) -> np.ndarray:
        q = p @ m
        lateral = (np.linalg.norm(q[:, :2] / semi, axis=1) - 1.0) * float(semi.min())
        return np.maximum(lateral, np.abs(q[:, 2]) - half)

    return f


def _c_tilted_disc(s, rng):
    half = 0.5 * rng.uniform(3.2, 3.8)  # [mm]: 0.1-0.7 mm of admissible thickness (2 mm cutter)
    radius = rng.uniform(7.0, 10.0) * s
    tilt = math.radians(rng.uniform(8.0, 60.0))
    rot = _rot_z(rng.uniform(0.0, 2 * math.pi)) @ _rot_x(tilt)
    semi = np.array([radius, radius * rng.uniform(0.75, 1.0)])
    return _slab(half, semi, rot), radius + half, 62.0, (2.0, 1.0)


def _c_parallel_slab(s, rng):
    half = 0.5 * rng.uniform(4.5, 5.5)  # [mm]: an admissible depth range of 1.4-2.4 mm
    semi = np.array([rng.uniform(8.0, 11.0), rng.uniform(6.0, 9.0)]) * s
    return _slab(half, semi), float(semi.max()) + half, 62.0, (rng.uniform(-3, 3), rng.uniform(-3, 3))


def _c_strips(s, rng):
    n = int(rng.integers(2, 5))
    bars = []
    for k in range(n):
        half = 0.5 * rng.uniform(3.4, 4.2)  # [mm] radius of a bar: thinner than two cutter radii
        depth = rng.uniform(-6.0, 6.0)
        lateral = (k - 0.5 * (n - 1)) * 7.0 * s
        turn = _rot_z(rng.uniform(-0.4, 0.4))
        direction = turn @ np.array([0.0, 1.0, math.tan(math.radians(rng.uniform(-15.0, 15.0)))])
        direction /= np.linalg.norm(direction)
        length = rng.uniform(5.0, 9.0) * s
        c = np.array([lateral, 0.0, depth])
        bars.append(_capsule(c - length * direction, c + length * direction, half))
    return _union(*bars), 0.5 * (n - 1) * 7.0 * s + 11.0 * s, 62.0, (3.0, 0.0)


_CLASSES = {
    "ellipsoid": _c_ellipsoid, "dumbbell": _c_dumbbell, "two-parts": _c_two_parts,
    "thin-layer": _c_thin_layer, "torus": _c_torus, "crescent": _c_crescent, "blob": _c_blob,
    "deadzone-shell": _c_deadzone, "pocket": _c_pocket, "open-pocket": _c_open_pocket, "finger": _c_finger,
    "tilted-pancake": _c_tilted_pancake, "small-offaxis": _c_small_offaxis, "tilted-disc": _c_tilted_disc,
    "parallel-slab": _c_parallel_slab, "strips": _c_strips, "partly-out": _c_partly_out,
    "partly-far": _c_partly_far,
}
