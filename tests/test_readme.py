"""The README's Python example runs as written, and CI runs the quick start's test command."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_python_example_runs(tmp_path, monkeypatch):
    code = re.findall(r"```python\n(.*?)```", README, re.S)[0]
    monkeypatch.chdir(tmp_path)  # it writes results/ into the working directory
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["result"].status.value == "ok"
    assert namespace["problem"].P.shape == (7, 7)
    assert (tmp_path / "results" / "metrics.json").exists()


def test_ci_runs_the_quick_starts_test_command():
    block = re.search(r"## Quick start\n\n```bash\n(.*?)```", README, re.S).group(1)
    commands = [line for line in block.splitlines() if line.strip()]
    assert len(commands) == 2
    ci_lines = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert commands[1] in ci_lines  # the very same command, as its own line


def _block_after(heading: str, index: int = 0) -> str:
    """The ``index``-th Python block of the README section that starts at ``heading``."""
    section = README.split(heading, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)[index]


def test_the_architecture_snippet_runs_as_written(tmp_path, monkeypatch):
    """Custom parts (a sensor, a recorder) through the bare loop and through ``simulate``,
    which gives them the standard outputs (issue 18, item 7: it raised NameError)."""
    code = _block_after("## Architecture")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    worst, result = namespace["worst"], namespace["result"]
    assert worst.ticks == result.metrics["ticks"] > 1000
    assert abs(worst.worst_mm - result.metrics["tip_error_max_mm"]) < 1e-9
    out = tmp_path / "results-custom"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["trajectory.csv", "metrics.json", "fig7_tracking.png", "fig8_configurations.png",
         "tip_error.png", "viewer.html"])


def test_the_jobs_and_writers_example_runs(tmp_path, monkeypatch):
    code = _block_after("## Python API", 1)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["result"].out_dir is None
    assert (tmp_path / "results-later" / "trajectory.csv").is_file()
    assert not (tmp_path / "results-later" / "viewer.html").exists()
