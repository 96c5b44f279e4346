"""Synthetic lesion meshes (phantoms) for examples, tests and measurements on unseen shapes.

This module's one job is to make closed, consistently oriented triangle meshes of plausible
osteolytic lesions: star-shaped bodies (an icosphere whose vertices are pushed along their
rays by a smooth radial function), scaled to a given volume and placed in the hole frame.
Coordinates are in mm (like lesion files). Needs ``trimesh`` (the ``[mesh]`` extra).

Shapes:

* ``lobed``: a blob with a few broad lobes (the example lesion);
* ``ellipsoid``: an ellipsoid with semi-axes in ratio 1 : 0.75 : 0.55;
* ``multilobe``: a body of five or six narrower, stronger lobes;
* ``tilted``: an elongated ellipsoid (1 : 0.45 : 0.45) tilted by ``tilt_deg``.

Every shape is also turned by ``tilt_deg`` about the hole x axis and a seeded random
azimuth, so one shape family gives many orientations.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import InputError
from ..validation import as_vector, finite_scalar
from .lesion_mesh import _import_trimesh

__all__ = ["SHAPES", "lesion_mesh"]

SHAPES = ("lobed", "ellipsoid", "multilobe", "tilted")


def lesion_mesh(shape: str = "lobed", *, centre_mm: object = (4.0, -3.0, 50.0), volume_ml: float = 10.0,
                seed: int = 0, tilt_deg: float = 0.0, subdivisions: int = 4) -> Any:
    """A closed lesion mesh (``trimesh.Trimesh``, mm) of ``volume_ml`` centred at ``centre_mm``.

    Args:
        shape: One of :data:`SHAPES`.
        centre_mm: Centre of the body (its radial origin) [mm], hole frame or world as you use it.
        volume_ml: Volume of the mesh [mL] (= 1000 mm^3).
        seed: Seeds the lobes' directions and sizes and the azimuth of the orientation.
        tilt_deg: Turn about the x axis [deg] (after a random turn about z).
        subdivisions: Icosphere subdivisions (4: 5120 triangles).
    """
    trimesh = _import_trimesh()
    if shape not in SHAPES:
        raise InputError(f"lesion shape must be one of {', '.join(SHAPES)}, got {shape!r}")
    centre = as_vector(centre_mm, 3, "centre_mm")
    volume = finite_scalar(volume_ml, "volume_ml", lo=0.0, lo_open=True, hi=1000.0, unit="mL") * 1e3
    tilt = math.radians(finite_scalar(tilt_deg, "tilt_deg", unit="deg"))
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, int) or not 1 <= subdivisions <= 6:
        raise InputError(f"subdivisions must be an integer in 1-6, got {subdivisions!r}")
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    d = np.asarray(sphere.vertices, dtype=float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if shape == "lobed":
        radius = _lobes(d, rng, count=4, width=0.8, height=(0.25, 0.45))
    elif shape == "multilobe":
        radius = _lobes(d, rng, count=int(rng.integers(5, 7)), width=0.5, height=(0.45, 0.7))
    else:
        axes = np.array([1.0, 0.75, 0.55]) if shape == "ellipsoid" else np.array([1.0, 0.45, 0.45])
        # The ray through d meets the ellipsoid sum (x_i / a_i)^2 = 1 at this radius.
        radius = 1.0 / np.sqrt(np.sum((d / axes) ** 2, axis=1))
    vertices = d * radius[:, None]
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    vertices = vertices @ (_rot_x(tilt) @ _rot_z(azimuth)).T
    mesh = trimesh.Trimesh(vertices=vertices, faces=sphere.faces, process=False)
    mesh.apply_scale((volume / float(mesh.volume)) ** (1.0 / 3.0))
    mesh.apply_translation(centre)
    return mesh


def _lobes(d: np.ndarray, rng: np.random.Generator, *, count: int, width: float,
           height: tuple[float, float]) -> np.ndarray:
    """A radial function 1 + sum of smooth bumps (von Mises-like) about random directions."""
    dirs = rng.normal(size=(count, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    amps = rng.uniform(*height, size=count)
    cosang = d @ dirs.T  # (V, count)
    bumps = np.exp((cosang - 1.0) / (width * width) * 2.0)
    return 1.0 + bumps @ amps


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
