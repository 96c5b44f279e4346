"""The README's tables of measured figures are what the code measures today.

Every row of every table registered in ``benchmarks/readme_tables.py`` is rerun and its cells,
formatted as the README prints them (its rounding), must equal the README's, timings excepted.
A changed result fails here until the README is regenerated:
``python benchmarks/readme_tables.py --write``.

Across CPUs a figure differs by rounding (numpy's and OpenBLAS's SIMD kernels are chosen at
run time; the closed-loop runs differ by < 1e-9 relative, tests/test_reference.py), which
changes a printed digit only when the figure sits on a rounding boundary. So a cell also
passes when it is what the figures give after a relative nudge of :data:`NUDGE` (1e-6) up
or down: 1000x above the cross-CPU spread, 100x below the last printed digit of a
four-significant-digit cell; any real change still fails.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import pytest
from conftest import load_readme_tables

tables = load_readme_tables()
README = tables.README.read_text(encoding="utf-8")
# rows marked checked = False (hypothesis-drawn, see the README) are printed by the script,
# never compared, so they are not rerun here
ROWS = [(t.name, r.key) for t in tables.TABLES for r in t.rows if r.checked]


@pytest.fixture(scope="session")
def figures(row_run):
    """``figures(table, key)``: a row's figures (results rows share the session's runs)."""
    cache: dict = {}

    def get(table_name: str, key: str):
        if (table_name, key) not in cache:
            if table_name == tables.RESULTS.name:
                cache[table_name, key] = row_run(key).metrics
            else:
                cache[table_name, key] = _table(table_name).row(key).compute()
        return cache[table_name, key]

    return get


NUDGE = 1e-6


def _table(name: str):
    return next(t for t in tables.TABLES if t.name == name)


def _nudged(value: Any, factor: float) -> Any:
    """``value`` with every float (in nested mappings and lists) times ``factor``."""
    if isinstance(value, float):
        return value * factor
    if isinstance(value, Mapping):
        return {k: _nudged(v, factor) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_nudged(v, factor) for v in value)
    return value


def mismatches(table, row, figures, text: str) -> list[str]:
    """``readme_tables.mismatches``, except that a cell matching the figures nudged by
    1 -/+ NUDGE (a rounding boundary) passes."""
    problems = tables.mismatches(table, row, figures, text)
    if not problems:
        return []
    printed = {cells[0]: cells for cells in tables.readme_rows(text, table)}.get(row.label)
    if printed is None or len(printed) != len(table.columns) + 1:
        return problems  # a structural problem: no nudge helps
    renders = [table.render_row(row, _nudged(dict(figures), f))[1:] for f in (1.0, 1 - NUDGE, 1 + NUDGE)]
    out = []
    for i, (col, got) in enumerate(zip(table.columns, printed[1:])):
        if col.checked and all(render[i] != got for render in renders):
            out.append(f"{table.name}: row {row.key!r}, column {col.header!r}: README.md says "
                       f"{got!r}, the run gives {renders[0][i]!r}")
    return out


@pytest.mark.parametrize("table_name", [t.name for t in tables.TABLES])
def test_the_readme_has_every_registered_row_in_order(table_name):
    assert tables.structure_mismatches(_table(table_name), README) == []


@pytest.mark.parametrize("table_name, key", ROWS, ids=[f"{t}-{k}" for t, k in ROWS])
def test_a_rerun_prints_the_readmes_digits(figures, table_name, key):
    table = _table(table_name)
    problems = mismatches(table, table.row(key), figures(table_name, key), README)
    assert problems == [], ("\n".join(problems)
                            + "\n(regenerate with: python benchmarks/readme_tables.py --write)")


def test_the_check_sees_a_changed_cell_and_ignores_timings(figures):
    """The comparison is not vacuous: a changed digit is reported, a changed timing is not."""
    table = tables.RESULTS
    row = table.row("lesion")
    m = dict(figures(table.name, "lesion"))
    assert mismatches(table, row, m, README) == []
    changed = dict(m, tip_error_max_mm=m["tip_error_max_mm"] * 1.01)
    problems = mismatches(table, row, changed, README)
    assert len(problems) == 1 and "'max [mm]'" in problems[0]
    # a cell on a rounding boundary passes either way; one digit off does not
    mean = m["tip_error_mean_mm"]
    printed = float(tables.sig(mean, 4))
    unit = 10.0 ** (math.floor(math.log10(abs(printed))) - 3)  # the last of 4 significant digits
    on_edge = dict(m, tip_error_mean_mm=(printed + unit / 2) * (1 + NUDGE / 10))
    assert tables.sig(on_edge["tip_error_mean_mm"], 4) != tables.sig(mean, 4)
    assert mismatches(table, row, on_edge, README) == []
    off = dict(m, tip_error_mean_mm=printed + 1.5 * unit)
    assert len(mismatches(table, row, off, README)) == 1
    slower = dict(m, step_time_median_us=m["step_time_median_us"] * 3 + 100)
    assert mismatches(table, row, slower, README) == []
    # and a README edited by hand is caught the same way
    line = next(x for x in README.splitlines() if x.startswith(f"| {row.label} |"))
    edited = README.replace(line, line.replace(" 0 / ", " 1 / ", 1))
    assert edited != README
    assert "infeasible ticks" in mismatches(table, row, m, edited)[0]


@pytest.mark.parametrize("x, digits, text", [
    (0.0001029, 4, "0.0001029"), (8.469e-05, 4, "0.00008469"), (6.0e-05, 2, "0.000060"),
    (0.00375, 3, "0.00375"), (0.0009996, 3, "0.00100"), (0.4249, 4, "0.4249"), (12.345, 3, "12.3"),
    (1234.5, 2, "1200"), (0.0, 3, "0.00"), (-0.0411, 3, "-0.0411"),
])
def test_significant_digits_in_fixed_point(x, digits, text):
    assert tables.sig(x, digits) == text


def test_a_row_label_names_its_scenario_keys():
    row = tables.RESULTS.row("data_sensor")
    assert row.label == ('lesion, data plant + tip sensor (`plant.model = "data"`, '
                         '`sensing.tip_sensor = true`, `sensing.tip_noise_mm = 0.01`)')
    assert tables.split_row("| a `x | y` | b |") == ["a `x | y`", "b"]


def test_unchecked_rows_are_marked_in_their_label():
    for table in tables.TABLES:
        for row in table.rows:
            assert row.label.endswith(" †") == (not row.checked), row.key
