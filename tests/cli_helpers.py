"""The CLI as the plausibility and frame tests drive it: in-process, one error line checked."""

from __future__ import annotations

import pytest

from rcmsnake.cli import main
from rcmsnake.outputs.feedback import without_feedback


def run_cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, without_feedback(err)  # the phase lines (test_feedback.py) aside


def assert_clean_error(rc: int, err: str, *fragments: str) -> None:
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rcmsnake: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], err
