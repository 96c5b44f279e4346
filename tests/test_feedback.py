"""Feedback (issue 18, item 6): one line per phase on stderr, also when stderr is not a
terminal, with the progress every 10 % there and a bar on a terminal; ``--quiet`` silences it.
Jobs never print: they call the reporter they are given."""

from __future__ import annotations

import io
import re
import subprocess
import sys

from conftest import ellipsoid_npz

from rcmsnake import load_scenario, run_simulation
from rcmsnake.outputs.feedback import StderrReporter, is_feedback_line, without_feedback

STAMP = r"\[ *\d+\.\d s\] "


def _phases(stderr: str) -> list[str]:
    """The phase names of a command's stderr, in order (progress lines left out)."""
    names = []
    for line in stderr.splitlines():
        assert is_feedback_line(line), f"not a feedback line: {line!r}"
        m = re.match(STAMP + r"(\w+) (.*)$", line)
        assert m, line
        if not re.match(r" *\d+% ", m.group(2)):
            names.append(m.group(1))
    return names


def _progress(stderr: str, phase: str) -> list[int]:
    return [int(m.group(1)) for m in re.finditer(STAMP + phase + r" +(\d+)% \d+/\d+", stderr)]


def test_simulate_shows_each_phase_and_its_progress_in_a_log(default_cli_run):
    """``rcmsnake simulate`` with stderr a pipe (conftest: a subprocess)."""
    err = (default_cli_run / "stderr.txt").read_text(encoding="utf-8")
    assert "\r" not in err  # no bar drawn in place outside a terminal
    assert _phases(err) == ["reading", "checking", "settling", "simulating", "writing", "figures", "viewer"]
    assert _progress(err, "simulating") == [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
    assert re.search(STAMP + r"simulating 100% (\d+)/\1 ticks$", err, re.M)


def test_sweep_shows_its_long_phases(sweep_cli_run):
    """The phases that were silent (reach, planning, coverage) each get a line."""
    err = sweep_cli_run[1].stderr
    assert _phases(err) == ["reading", "checking", "reading", "reach", "planning", "settling",
                            "simulating", "coverage", "writing", "figures", "viewer"]
    assert _progress(err, "simulating") == [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
    assert sweep_cli_run[1].stdout.startswith("sweep through hole 0")  # the summary stays on stdout


def test_reach_shows_its_phases(reach_cli_run):
    err = reach_cli_run[1].stderr
    assert _phases(err) == ["reading", "checking", "reading", "reach", "writing", "figures"]
    assert _progress(err, "reach") == [100]  # the one hole of the default cup


def test_quiet_silences_the_feedback(tmp_path):
    lesion = ellipsoid_npz(tmp_path / "lesion.npz")
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "reach", str(lesion), "--out", "out",
                           "--no-plots", "--quiet"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == ""
    assert (tmp_path / "out" / "reach.json").is_file()


def test_an_error_after_some_phases_is_still_one_error_line(tmp_path):
    """The phase lines come first; the error is the last line, alone of its kind."""
    path = tmp_path / "deep.csv"
    path.write_text("x_mm,y_mm,z_mm\n0,0,60\n0,0,200\n")  # 200 mm past the hole: out of reach
    proc = subprocess.run([sys.executable, "-m", "rcmsnake.cli", "simulate", "--path", str(path), "--out",
                           "out"], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert _phases("\n".join(lines[:-1])) == ["reading", "checking", "settling"]
    assert "deep.csv: line 3" in lines[-1]
    assert lines[-1].startswith("rcmsnake: error: ") and "Traceback" not in proc.stderr
    assert without_feedback(proc.stderr) == lines[-1] + "\n"
    assert not (tmp_path / "out").exists()


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.5
        return self.t


def test_on_a_terminal_the_bar_is_redrawn_in_place():
    stream = io.StringIO()
    reporter = StderrReporter(stream, tty=True, clock=_Clock())
    reporter.phase("simulating", "4 ticks")
    for done in range(1, 5):
        reporter.progress(done, 4, "ticks")
    reporter.phase("figures")
    text = stream.getvalue()
    lines = text.split("\n")
    assert lines[0] == "[   0.5 s] simulating 4 ticks"
    frames = lines[1].split("\r")[1:]  # each redraw starts with \r
    assert len(frames) == 4 and frames[-1].endswith("[#########################] 100% 4/4 ticks")
    assert frames[0].endswith("[######                   ]  25% 1/4 ticks")
    assert re.fullmatch(STAMP + "figures", lines[2]) and lines[3] == ""
    # an unfinished bar gets its line ended before what follows (an error, another phase)
    reporter.phase("coverage")
    reporter.progress(1, 3)
    reporter.end_line()
    assert stream.getvalue().endswith(" 33% 1/3\n")


def test_in_a_log_progress_is_a_line_every_10_percent():
    stream = io.StringIO()
    reporter = StderrReporter(stream, tty=False, clock=_Clock())
    reporter.phase("simulating")
    for done in range(1, 1001):
        reporter.progress(done, 1000, "ticks")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 11 and lines[1].endswith("simulating  10% 100/1000 ticks")
    assert lines[-1].endswith("simulating 100% 1000/1000 ticks")


class _Counting:
    def __init__(self) -> None:
        self.phases: list[str] = []
        self.calls: list[tuple[int, int, str]] = []

    def phase(self, name: str, detail: str = "") -> None:
        self.phases.append(name)

    def progress(self, done: int, total: int, unit: str = "") -> None:
        self.calls.append((done, total, unit))


def test_a_job_reports_to_the_reporter_it_is_given(capsys):
    """Once per whole percent, and nothing printed by the job itself."""
    reporter = _Counting()
    result = run_simulation(load_scenario().with_overrides(path={"speed_mm_s": 40.0}), reporter=reporter)
    ticks = result.metrics["ticks"]
    assert reporter.phases == ["settling", "simulating"]
    assert 90 <= len(reporter.calls) <= 101 and reporter.calls[-1] == (ticks, ticks, "ticks")
    assert [d for d, _, _ in reporter.calls] == sorted({d for d, _, _ in reporter.calls})
    assert capsys.readouterr() == ("", "")
