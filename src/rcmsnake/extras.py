"""The optional parts of rcmsnake and the packages each needs: every missing one named at once.

Each optional part (figures, the viewer, mesh or NIfTI lesions, sweep planning, the MuJoCo
plant) sits behind a pip extra of ``pyproject.toml``; ``[all]`` holds them all. A command
checks, before any work, every part it will use, so a plain ``pip install rcmsnake`` meets
one message naming all the missing packages, not one per attempt.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from .errors import RcmSnakeError

__all__ = ["PARTS", "MissingExtraError", "Part", "lesion_part", "missing", "require"]


@dataclass(frozen=True)
class Part:
    """An optional part: its pip extra, the packages it needs (distribution name, module to
    find or ``None`` for a data-only distribution) and the option that leaves it out."""

    extra: str
    packages: tuple[tuple[str, str | None], ...]
    skip: str | None = None


PARTS: dict[str, Part] = {
    "figures": Part("plot", (("matplotlib", "matplotlib"),), "--no-plots"),
    "viewer": Part("viewer", (("trimesh", "trimesh"), ("pycollada", "collada"),
                              ("example-robot-data", None)), "--no-viewer"),
    "mesh": Part("mesh", (("trimesh", "trimesh"),)),
    "sweep": Part("sweep", (("contourpy", "contourpy"),)),
    "nifti": Part("nifti", (("nibabel", "nibabel"),)),
    "mujoco": Part("mujoco", (("mujoco", "mujoco"),)),
}


class MissingExtraError(RcmSnakeError):
    """Optional packages that the requested outputs need are not installed."""


def _installed(distribution: str, module: str | None) -> bool:
    if module is not None:
        try:
            return importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            return False
    try:
        metadata.distribution(distribution)
    except metadata.PackageNotFoundError:
        return False
    return True


def missing(*parts: str) -> dict[str, list[str]]:
    """``{part: [missing distribution, ...]}`` for the parts named (unknown names raise KeyError)."""
    out: dict[str, list[str]] = {}
    for name in dict.fromkeys(parts):
        absent = [dist for dist, module in PARTS[name].packages if not _installed(dist, module)]
        if absent:
            out[name] = absent
    return out


def require(*parts: str) -> None:
    """Raise one :class:`MissingExtraError` naming every package the ``parts`` lack.

    The message lists each part with its packages and extra, suggests
    ``pip install "rcmsnake[all]"`` and the options that leave a part out.
    """
    gaps = missing(*parts)
    if not gaps:
        return
    listed = "; ".join(f"{', '.join(dists)} ({name}, extra [{PARTS[name].extra}])"
                       for name, dists in gaps.items())
    skips = [skip for name in gaps if (skip := PARTS[name].skip)]
    extras = ",".join(dict.fromkeys(PARTS[name].extra for name in gaps))
    text = (f"missing optional packages: {listed}; install them with: pip install \"rcmsnake[all]\" "
            f"(or \"rcmsnake[{extras}]\")")
    if skips:
        text += f", or leave those outputs out: {' '.join(skips)}"
    raise MissingExtraError(text)


def lesion_part(path: str | Path) -> str | None:
    """The part a lesion file needs to be read: ``mesh`` (STL, OBJ, PLY), ``nifti`` (.nii,
    .nii.gz) or ``None`` (a .npz mask needs numpy only)."""
    name = Path(path).name.lower()
    if name.endswith((".nii", ".nii.gz")):
        return "nifti"
    if name.endswith((".stl", ".obj", ".ply")):
        return "mesh"
    return None
