"""Where a result came from: the ``provenance`` object every output JSON carries.

It records the rcmsnake version and, when the package runs from a git checkout, its commit
(read at run time; absent from an installed wheel), the UTC date, the Python version and
platform, the versions of the numerical dependencies (and of the optional ones the process
has loaded), whether the compiled control step was on, and each input file with its
SHA-256. Nothing here may fail a run: what cannot be found is left out (the commit is then
``null``).
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import os
import platform
import subprocess
import sys
from collections.abc import Iterable
from importlib import metadata, resources
from pathlib import Path
from typing import Any

__all__ = ["PROVENANCE_KEY", "git_commit", "provenance", "scenario_inputs", "sha256_file", "version_line"]

PROVENANCE_KEY = "provenance"
# Always recorded: they shape every number of a run.
_CORE = ("numpy", "scipy", "qpsolvers", "daqp", "quadprog")
# Recorded when the process has imported them (module name -> distribution name).
_OPTIONAL = {"mujoco": "mujoco", "matplotlib": "matplotlib", "trimesh": "trimesh", "nibabel": "nibabel",
             "contourpy": "contourpy", "collada": "pycollada"}
_GIT_TIMEOUT_S = 5.0


def _version() -> str:
    from . import __version__

    return __version__


def _distribution_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


@functools.cache
def git_commit() -> tuple[str, bool] | None:
    """(commit, modified) of the git checkout this package runs from, or None.

    Only a source tree counts (``ROOT/src/rcmsnake`` beside ``ROOT/pyproject.toml``), so an
    installed copy inside some other repository (a venv in a project) reports nothing.
    ``modified``: tracked files differ from the commit.
    """
    package = Path(__file__).resolve().parent
    root = package.parent.parent
    if package.parent.name != "src" or not (root / "pyproject.toml").is_file():
        return None
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--verify", "HEAD"], capture_output=True,
                              text=True, timeout=_GIT_TIMEOUT_S, check=False)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=_GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = head.stdout.strip()
    if len(commit) < 40:
        return None
    return commit, dirty.returncode == 0 and bool(dirty.stdout.strip())


def version_line() -> str:
    """``rcmsnake X.Y.Z`` and the commit when known (``rcmsnake --version``)."""
    line = f"rcmsnake {_version()}"
    git = git_commit()
    if git is not None:
        line += f" (commit {git[0][:12]}{', modified' if git[1] else ''})"
    return line


def sha256_file(path: str | os.PathLike[str]) -> str | None:
    """The file's SHA-256 (hex), or None when it cannot be read."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    except OSError:
        return None
    return digest.hexdigest()


def _shipped(name: str) -> Path | None:
    try:
        p = Path(str(resources.files("rcmsnake") / "data" / name))
    except (TypeError, ModuleNotFoundError):
        return None
    return p if p.is_file() else None


# Scenario keys naming a file, and the shipped file a value of "default" stands for.
_SCENARIO_FILES = (("robot", "sdm_calibration", "sdm_default.json"), ("path", "file", None),
                   ("plant", "calibration_csv", "sdm_calibration.csv"),
                   ("collision", "lesion", None), ("collision", "free_space", None))


def scenario_inputs(scenario: Any) -> list[tuple[str, Path]]:
    """The files a scenario reads, as (role, path): the scenario file itself (none for the
    embedded default) and every file key that is set and used (``default`` -> the shipped file)."""
    out: list[tuple[str, Path]] = []
    if getattr(scenario, "path", None):
        out.append(("scenario", Path(scenario.path)))
    data = getattr(scenario, "data", {})
    for section, key, shipped in _SCENARIO_FILES:
        value = data.get(section, {}).get(key)
        if not value or not _reads(data, section):
            continue
        if value == "default":
            if shipped is None or (p := _shipped(shipped)) is None:
                continue
            out.append((f"{section}.{key}", p))
        else:
            out.append((f"{section}.{key}", Path(value)))
    return out


def _reads(data: dict[str, Any], section: str) -> bool:
    """Whether the run reads the file keys of ``section``: a path file only for
    ``path.kind = "csv"``, the raw calibration only for the data plant."""
    if section == "path":
        return data["path"].get("kind") == "csv"
    if section == "plant":
        return data["plant"].get("model") == "data"
    if section == "collision":  # the free space of a simulate run
        return bool(data["collision"].get("enabled"))
    return True


def _compiled_step() -> bool | None:
    compiled = sys.modules.get("rcmsnake.control.compiled")
    if compiled is None:
        return None
    return bool(compiled.available() and compiled.enabled())


def provenance(inputs: Iterable[tuple[str, str | os.PathLike[str]]] = ()) -> dict[str, Any]:
    """The ``provenance`` object of an output JSON.

    Args:
        inputs: (role, path) of each file the result was computed from, e.g.
            ``("lesion", "lesion.npz")``; each is recorded with its absolute path and SHA-256
            (``null`` when it cannot be read).
    """
    git = git_commit()
    deps = {name: _distribution_version(name) for name in _CORE}
    deps.update({dist: _distribution_version(dist) for module, dist in _OPTIONAL.items()
                 if module in sys.modules})
    seen: set[tuple[str, str]] = set()
    files = []
    for role, path in inputs:
        p = Path(path).resolve()
        if (role, str(p)) in seen:
            continue
        seen.add((role, str(p)))
        files.append({"role": role, "path": str(p), "sha256": sha256_file(p)})
    return {
        "rcmsnake": _version(),
        "commit": git[0] if git else None,
        "commit_modified": git[1] if git else None,
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "dependencies": {k: v for k, v in deps.items() if v is not None},
        "compiled_step": _compiled_step(),
        "inputs": files,
    }
