"""The scenario's mm -> m conversion happens once, in the settings loader (issue 20, item 2).

Every module computes in SI from ``scenario.settings``; a length in mm is converted only
where it enters: the scenario's settings loader (``scenario/settings.py``) and the readers
of files whose columns are in mm. This test greps ``src/`` for unit
conversions by a thousand (``x * 1e-3``, ``1e-3 * x``, ``x *= 1e-3``, ``x / 1e3``,
``x / 1000``) and allows only the loader and the explicit list below, each with its reason.
A new conversion elsewhere fails here: read the value from ``scenario.settings`` instead.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "rcmsnake"
CONVERSION = re.compile(
    r"\*=?\s*\d*\.?\d+e-3\b"            # x * 1e-3, x *= 1e-3, x * 0.5e-3
    r"|(?<![\w.])\d*\.?\d+e-3\s*\*"     # 1e-3 * x
    r"|/=?\s*(?:1e3|1000(?:\.0*)?)\b"   # x / 1e3, x / 1000.0
)
LOADER = {"scenario/settings.py"}
# (file, the code that converts, why it is not a scenario setting read in mm)
ALLOWED = [
    ("planning/lesion_mesh.py", "v_m = v_mm * 1e-3", "lesion mesh reader: the file's mm"),
    ("planning/lesion.py", "axis=0) * 1e-3)", "lesion reader: the mask file's mm affine"),
    ("planning/lesion.py", "affine[:3, :] *= 1e-3", "lesion reader: the mask file's mm affine"),
    ("planning/path_csv.py", "pts / 1000.0", "path CSV reader: x_mm, y_mm, z_mm columns"),
    ("planning/paths.py", "(origin * 1e-3).tolist()", "unit-slip hint of an error message"),
    ("validation.py", "{value * 1e-3:.6g} m?", "unit-slip hint of an error message"),
    ("validation.py", "(by default x1000, /1000, x10, /10)", "a docstring"),
    ("calibration/fit.py", "cable=cable_mm * 1e-3", "calibration CSV reader: cable_mm column"),
    ("calibration/fit.py", "tip_x=x_mm * 1e-3", "calibration CSV reader: tip_x_mm column"),
    ("calibration/fit.py", "tip_z=z_mm * 1e-3", "calibration CSV reader: tip_z_mm column"),
    ("calibration/fit.py", "float(b) * 1e-3 for b in beta_mm", "the fit runs in the data's mm"),
    ("calibration/fit.py", "(a * 1e-3, b * 1e3, c)", "the fit runs in the data's mm"),
    ("simulation/plants.py", "float(levels[0]) * 1e-3, float(levels[-1]) * 1e-3",
     "data SDM: splines fitted in mm (the GCV search is not scale-free)"),
    ("simulation/plants.py", "float(self._z(c))]) * 1e-3", "data SDM: splines fitted in mm"),
    ("planning/lesion_classes.py", "(centre_hole + corners) * 1e-3",
     "generated lesions: built on the mm grid of the lesion files they stand in for"),
    ("planning/lesion_classes.py", "hole.to_hole(grid * 1e-3)", "generated lesions: mm grid"),
    ("planning/lesion_classes.py", "[*(h * 1e-3), 1.0]", "generated lesions: mm grid"),
    ("planning/lesion_classes.py", "lo * 1e-3", "generated lesions: mm grid"),
    ("viz/viewer.py", '[f"target_{a}_mm"] for a in "xyz"]) * 1e-3', "trajectory.csv reader"),
    ("viz/viewer.py", 'cols["cable_mm"] * 1e-3', "trajectory.csv reader"),
    ("viz/viewer.py", '"points": rows[:, 3:6] * 1e-3, "clearance": rows[:, 7] * 1e-3', "body.csv reader"),
    ("viz/viewer.py", '[f"tip_{a}_mm"] for a in "xyz"]) * 1e-3', "trajectory.csv reader"),
    ("viz/viewer.py", 'np.linalg.det(lesion["affine"][:3, :3])) * 1e-3', "lesion.npz reader: mm³ voxel, mL"),
    ("control/compiled.py", "rng.normal(size=7) * 1e-3", "self-test: random QP data, not a unit"),
]


def _code(line: str) -> str:
    return line.split("#", 1)[0]


def conversions() -> list[tuple[str, int, str]]:
    """Every line of src/ (outside the loader) that converts by a thousand."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel in LOADER:
            continue
        for n, line in enumerate(path.read_text("utf-8").splitlines(), 1):
            if CONVERSION.search(_code(line)):
                found.append((rel, n, line.strip()))
    return found


def test_mm_to_m_only_in_the_loader_and_file_readers():
    unexplained = [f"{rel}:{n}: {line}" for rel, n, line in conversions()
                   if not any(rel == f and snippet in line for f, snippet, _ in ALLOWED)]
    assert not unexplained, ("unit conversions outside the settings loader (read scenario.settings "
                             "instead, or list a file reader's conversion in ALLOWED):\n"
                             + "\n".join(unexplained))


@pytest.mark.parametrize("text", ["x = d['a_mm'] * 1e-3", "x = 1e-3 * d['a_mm']", "x *= 1e-3",
                                  "r = 0.5e-3 * d", "x = d / 1e3", "x = d / 1000.0"])
def test_the_grep_sees_each_form(text):
    assert CONVERSION.search(text)


@pytest.mark.parametrize("text", ["tol = 1e-3", "x = y + 1e-3", "mm = x * 1e3", "lo=0.0, hi=1e-3,",
                                  "eps = 1e-30 * x"])
def test_the_grep_passes_non_conversions(text):
    assert not CONVERSION.search(text)


def test_the_readme_settings_example_runs(monkeypatch):
    root = SRC.parents[1]
    section = (root / "README.md").read_text("utf-8").split("### Scenario settings (SI)", 1)[1]
    code = re.findall(r"```python\n(.*?)```", section.split("\n### ", 1)[0], re.S)[0]
    monkeypatch.chdir(root)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    st = namespace["st"]
    assert (st.insertion.min_depth, st.control.dt) == pytest.approx((0.025, 0.008))
    assert len(st.holes) == 3 and st.holes[1].radius == pytest.approx(0.005)
