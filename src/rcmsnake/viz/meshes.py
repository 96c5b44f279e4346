"""Arm link meshes for the viewer: the UR visual meshes of the PyPI package ``example-robot-data``.

The meshes (ROS-Industrial ``ur_description``, BSD licence) are read from the installed
package at build time, never copied into this repository. Each URDF link is rigid to one
D-H frame of rcmsnake's arm: ``pose_urdf_link_i(q) = frames(q)[i] @ offset_i``. The offsets
are computed from the URDF's own joint chain (URDF ``base_link`` is the D-H base turned by
pi about z, joint angles equal) and checked to be the same at several random
configurations, so a mesh set whose URDF does not match the D-H table is refused rather
than drawn in the wrong place. Arms without meshes (UR5e) get schematic links.

Needs the ``[viewer]`` extra (``trimesh`` and ``pycollada`` to read the COLLADA files).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from ..errors import RcmSnakeError
from ..kinematics.arm import DHArm

__all__ = ["ArmMeshes", "LinkPart", "MeshSetError", "arm_meshes", "link_offsets", "ur_description"]

_LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
          "wrist_2_link", "wrist_3_link")
_URDF = {"UR3": "ur3_robot.urdf", "UR5": "ur5_robot.urdf", "UR10": "ur10_robot.urdf"}
_PACKAGE_PREFIX = "package://example-robot-data/robots/"
_OFFSET_TOLERANCE = 1e-6  # [m] and [-]: the offsets must agree this well across configurations


class MeshSetError(RcmSnakeError):
    """The arm meshes are missing, unreadable, or do not fit rcmsnake's D-H frames."""


@dataclass(frozen=True)
class LinkPart:
    """One single-colour part of a link mesh, in the link's URDF frame [m].

    Attributes:
        positions: Vertex positions (V, 3) float32.
        normals: Unit vertex normals (V, 3) float32.
        indices: Triangles (F, 3) uint32.
        color: RGB in [0, 1].
    """

    positions: np.ndarray
    normals: np.ndarray
    indices: np.ndarray
    color: tuple[float, float, float]


@dataclass(frozen=True)
class ArmMeshes:
    """The meshes of one arm: parts per D-H frame 0..6 and the constant frame -> link offsets.

    Attributes:
        source: What the meshes are ("example-robot-data 6.0.0 ur_description/ur5 (BSD)").
        links: For D-H frame i (0 = base .. 6 = flange), the parts rigid to it.
        offsets: (7, 4, 4): link pose = D-H frame pose @ offset.
    """

    source: str
    links: tuple[tuple[LinkPart, ...], ...]
    offsets: np.ndarray


def ur_description() -> tuple[Path, str]:
    """The installed ``ur_description`` folder of example-robot-data, and the package version."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise MeshSetError(
            "the viewer's arm meshes come from the package example-robot-data: "
            "pip install 'rcmsnake[viewer]'"
        ) from None
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/ur_description")))
    if not (root / "urdf").is_dir():
        raise MeshSetError(f"example-robot-data {dist.version} has no ur_description at {root}")
    return root, dist.version


def _floats(text: str | None, n: int, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        values = np.array([])
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise MeshSetError(f"{where}: expected {n} numbers, got {text!r}")
    return values


def _rpy(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) as a rotation matrix."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(elem: ET.Element | None, where: str) -> np.ndarray:
    out = np.eye(4)
    if elem is not None:
        out[:3, :3] = _rpy(_floats(elem.get("rpy", "0 0 0"), 3, f"{where} origin rpy"))
        out[:3, 3] = _floats(elem.get("xyz", "0 0 0"), 3, f"{where} origin xyz")
    return out


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
    return out


@dataclass(frozen=True)
class _Urdf:
    joints: tuple[tuple[np.ndarray, np.ndarray], ...]  # per arm joint: (origin, axis), parent->child
    visuals: tuple[tuple[tuple[Path, np.ndarray], ...], ...]  # per link: (mesh file, origin)


def _read_urdf(path: Path, package_root: Path) -> _Urdf:
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as err:
        raise MeshSetError(f"{path}: unreadable URDF: {err}") from None
    by_child = {(c.get("link") if (c := j.find("child")) is not None else ""): j
                for j in root.iter("joint")}
    links = {link.get("name"): link for link in root.iter("link")}
    joints = []
    for parent, child in zip(_LINKS[:-1], _LINKS[1:]):
        j = by_child.get(child)
        if j is None or (jp := j.find("parent")) is None or jp.get("link") != parent:
            raise MeshSetError(f"{path}: no joint from {parent} to {child}")
        if j.get("type") not in ("revolute", "continuous"):
            raise MeshSetError(f"{path}: joint {j.get('name')} is not revolute")
        axis_elem = j.find("axis")
        axis = _floats(axis_elem.get("xyz") if axis_elem is not None else "1 0 0", 3,
                       f"{path} joint {j.get('name')} axis")
        joints.append((_origin(j.find("origin"), f"{path} joint {j.get('name')}"), axis))
    visuals = []
    for name in _LINKS:
        link = links.get(name)
        if link is None:
            raise MeshSetError(f"{path}: no link {name}")
        parts = []
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is None:
                continue
            filename = mesh.get("filename", "")
            if not filename.startswith(_PACKAGE_PREFIX):
                raise MeshSetError(f"{path}: link {name} mesh {filename!r} is outside example-robot-data")
            file = package_root / filename[len(_PACKAGE_PREFIX):]
            parts.append((file, _origin(vis.find("origin"), f"{path} link {name} visual")))
        visuals.append(tuple(parts))
    return _Urdf(tuple(joints), tuple(visuals))


def _urdf_link_poses(urdf: _Urdf, q: np.ndarray) -> list[np.ndarray]:
    """URDF link poses (base_link .. wrist_3_link) in the D-H base frame at joint angles q."""
    pose = _axis_rotation(np.array([0.0, 0.0, 1.0]), math.pi)  # base_link = D-H base turned by pi
    out = [pose]
    for (origin, axis), angle in zip(urdf.joints, q):
        pose = pose @ origin @ _axis_rotation(axis, float(angle))
        out.append(pose)
    return out


def link_offsets(arm: DHArm, urdf: _Urdf, trials: int = 6) -> np.ndarray:
    """The constant (7, 4, 4) offsets with ``URDF link pose = frames(q)[i] @ offset_i``.

    Raises MeshSetError when the offsets differ between random configurations: the URDF
    and the D-H table describe different arms (or joint conventions).
    """
    rng = np.random.default_rng(12)
    found: list[list[np.ndarray]] = []
    for _ in range(trials):
        q = rng.uniform(-math.pi, math.pi, 6)
        frames = arm.frames(q)
        found.append([np.linalg.solve(f, p) for f, p in zip(frames, _urdf_link_poses(urdf, q))])
    arr = np.array(found)
    spread = float(np.max(np.abs(arr - arr[0])))
    if spread > _OFFSET_TOLERANCE:
        raise MeshSetError(f"the {arm.name} URDF does not fit rcmsnake's D-H frames "
                           f"(link offsets vary by {spread:.3g} between configurations)")
    return arr[0]


def _load_parts(file: Path, origin: np.ndarray) -> list[LinkPart]:
    try:
        import trimesh
    except ImportError as err:
        raise MeshSetError(f"the viewer needs trimesh ({err}): pip install 'rcmsnake[viewer]'") from None
    try:
        scene = trimesh.load(file, force="scene", process=False)
    except Exception as err:  # trimesh raises many kinds; any is "unreadable mesh"
        raise MeshSetError(f"{file}: unreadable mesh ({type(err).__name__}: {err})") from None
    if not isinstance(scene, trimesh.Scene):  # what force="scene" promises
        raise MeshSetError(f"{file}: not a mesh scene ({type(scene).__name__})")
    scale = {"meters": 1.0, "m": 1.0, "millimeters": 1e-3, "mm": 1e-3}.get(str(scene.units or "meters"))
    if scale is None:
        raise MeshSetError(f"{file}: unknown mesh units {scene.units!r}")
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        mesh = scene.geometry[name]
        if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            continue
        node = np.asarray(transform, dtype=float)  # in the file's units, like the vertices
        in_file = np.asarray(mesh.vertices, dtype=float) @ node[:3, :3].T + node[:3, 3]
        pos = (in_file * scale) @ origin[:3, :3].T + origin[:3, 3]
        normals = np.asarray(mesh.vertex_normals, dtype=float) @ (origin[:3, :3] @ node[:3, :3]).T
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        try:
            rgba = np.asarray(mesh.visual.material.main_color, dtype=float)
        except AttributeError:
            rgba = np.array([160.0, 160.0, 160.0, 255.0])
        parts.append(LinkPart(pos.astype(np.float32), normals.astype(np.float32),
                              np.asarray(mesh.faces, dtype=np.uint32),
                              (float(rgba[0]) / 255, float(rgba[1]) / 255, float(rgba[2]) / 255)))
    if not parts:
        raise MeshSetError(f"{file}: no triangles")
    return parts


def _merge_by_colour(parts: list[LinkPart]) -> tuple[LinkPart, ...]:
    groups: dict[tuple[float, float, float], list[LinkPart]] = {}
    for part in parts:
        r, g, b = part.color
        groups.setdefault((round(r, 3), round(g, 3), round(b, 3)), []).append(part)
    out = []
    for colour, members in groups.items():
        offset = 0
        idx = []
        for m in members:
            idx.append(m.indices + offset)
            offset += m.positions.shape[0]
        out.append(LinkPart(np.vstack([m.positions for m in members]),
                            np.vstack([m.normals for m in members]),
                            np.vstack(idx).astype(np.uint32), colour))
    return tuple(out)


def arm_meshes(arm: DHArm) -> ArmMeshes | None:
    """The visual meshes of ``arm`` placed on its D-H frames, or None when the package has none.

    Raises MeshSetError when the package is missing or its files do not fit the arm.
    """
    if arm.name not in _URDF:
        return None
    root, version = ur_description()
    urdf = _read_urdf(root / "urdf" / _URDF[arm.name], root.parent)
    offsets = link_offsets(arm, urdf)
    links = tuple(_merge_by_colour([p for file, origin in visuals for p in _load_parts(file, origin)])
                  for visuals in urdf.visuals)
    return ArmMeshes(f"example-robot-data {version}, ur_description/{arm.name.lower()} visual meshes "
                     "(ROS-Industrial, BSD licence)", links, offsets)
