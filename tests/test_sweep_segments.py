"""A sweep through several holes as one result: its log keeps every segment (``write_sweep``
of a result that came back pickled writes the streamed files), and its ``path.csv`` tells
the holes apart (``simulate --path`` refuses a file of several holes in one line).

The lesion: a ``deadzone-shell`` (``conftest.two_hole_lesion_npz``) that ``--hole auto``
sweeps through holes 2 then 1 of ``examples/cup_3holes.toml`` in seconds.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from conftest import two_hole_lesion_npz

from rcmsnake.cli import main
from rcmsnake.outputs.feedback import without_feedback
from rcmsnake.outputs.sweeps import write_sweep
from rcmsnake.planning.lesion import load_lesion
from rcmsnake.planning.paths import read_path_csv_file, write_path_csv
from rcmsnake.scenario.schema import load_scenario
from rcmsnake.simulation.sweep import SWEEP_COLUMNS, run_sweep

CUP_TOML = Path(__file__).resolve().parents[1] / "examples" / "cup_3holes.toml"
CUP = load_scenario(CUP_TOML)
SPEED_MM_S = 50.0


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    """(``rcmsnake sweep LESION cup_3holes.toml --frame world --speed 50`` output, the lesion
    file), the CLI in process."""
    base = tmp_path_factory.mktemp("segments")
    npz = two_hole_lesion_npz(base / "lesion.npz")
    out = base / "streamed"
    rc = main(["sweep", str(npz), str(CUP_TOML), "--frame", "world", "--speed", str(SPEED_MM_S),
               "--out", str(out), "--no-plots", "--no-viewer", "--quiet"])
    assert rc == 0
    return out, npz


@pytest.fixture(scope="module")
def job(streamed):
    """The same sweep as a job (no files), its lesion read as the CLI reads it."""
    _, npz = streamed
    scenario = CUP.with_overrides(path={"speed_mm_s": SPEED_MM_S})
    opts = scenario.data["lesion"]
    margin = (opts["cutter_radius_mm"] + opts["overcut_tolerance_mm"] + 2 * opts["voxel_mm"]) * 1e-3
    lesion = load_lesion(npz, frame="world", hole=scenario.hole(), voxel=opts["voxel_mm"] * 1e-3,
                         margin=margin)
    return run_sweep(scenario, lesion, hole="auto")


def test_the_lesion_needs_two_holes(streamed):
    out, _ = streamed
    coverage = json.loads((out / "coverage.json").read_text())
    assert len(coverage["holes_used"]) == 2, coverage["holes_used"]


def test_a_pickled_multi_hole_result_writes_the_streamed_files(streamed, job, tmp_path):
    out, _ = streamed
    blob = pickle.dumps(job)
    back = pickle.loads(blob)
    # the log keeps every segment: one row a tick, times running on, each with its hole
    s = back.samples
    ticks = job.coverage["ticks"]
    assert len(s["t_s"]) == len(s["hole"]) == len(s["cut"]) == ticks == sum(seg.ticks for seg in job.segments)
    assert np.all(np.diff(s["t_s"]) > 0)
    assert sorted(set(s["hole"].tolist())) == sorted(p.hole_index for p in job.plans)
    np.testing.assert_array_equal(s["cut"], np.concatenate([seg.cut for seg in job.segments]))
    # bounded: about 200 bytes a tick (the log) plus the lesion's grids (as tests/test_jobs.py)
    assert len(blob) < 20 * job.lesion.mask.size + 250 * ticks + 200_000, len(blob)
    later = write_sweep(back, tmp_path / "later", plots=False, viewer=False)
    for name in ("trajectory.csv", "path.csv"):
        assert (later / name).read_bytes() == (out / name).read_bytes(), name
    # coverage.json: the same bytes but for its provenance (the date; the CLI names the scenario too)
    a, b = (json.loads((d / "coverage.json").read_text()) for d in (later, out))
    assert a.pop("provenance") and b.pop("provenance")
    assert json.dumps(a, indent=2) == json.dumps(b, indent=2)
    header = (later / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == SWEEP_COLUMNS


def test_a_thinned_log_is_refused_by_write_sweep(job, tmp_path):
    from dataclasses import replace

    from rcmsnake.errors import InputError

    thinned = replace(job, samples={k: v[::2] for k, v in job.samples.items()})
    with pytest.raises(InputError, match="thinned"):
        write_sweep(thinned, tmp_path / "out", plots=False, viewer=False)
    assert not (tmp_path / "out").exists()


def test_the_log_of_a_long_sweep_is_bounded(streamed, job, monkeypatch):
    """Thinned over the whole sweep (not per segment) beyond the limit, as run_simulation's."""
    from rcmsnake.simulation import loop

    monkeypatch.setattr(loop, "_SAMPLE_LIMIT", 64)
    _, npz = streamed
    small = run_sweep(CUP.with_overrides(path={"speed_mm_s": SPEED_MM_S}), job.lesion, hole="auto")
    s = small.samples
    assert len(s["t_s"]) < 64 and len(set(s["hole"].tolist())) == 2
    assert np.all(np.diff(s["t_s"]) > 0)
    step = np.diff(s["t_s"])
    np.testing.assert_allclose(step, step[0], rtol=1e-6)  # evenly thinned across segments


def test_path_csv_tells_the_holes_apart_and_simulate_refuses_several(streamed, tmp_path, capsys):
    out, _ = streamed
    lines = (out / "path.csv").read_text().splitlines()
    assert lines[0] == "# frame = world" and lines[1] == "x_mm,y_mm,z_mm,hole"
    holes = [int(row.split(",")[3]) for row in lines[2:]]
    assert holes == sorted(holes, key=holes.index) and len(set(holes)) == 2  # one run per hole
    sim = tmp_path / "sim"
    code = main(["simulate", str(CUP_TOML), "--path", str(out / "path.csv"), "--out", str(sim),
                 "--no-plots", "--no-viewer", "--quiet"])
    err = without_feedback(capsys.readouterr().err).strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("rcmsnake: error: "), err
    assert "hole" in err[0] and f"line {2 + holes.index(holes[-1]) + 1}" in err[0], err[0]
    assert not sim.exists()
    # one hole's rows read as that hole's path, in the recorded frame
    one = tmp_path / "one.csv"
    one.write_text("\n".join(lines[:2] + [r for r, h in zip(lines[2:], holes) if h == holes[-1]]) + "\n")
    path = read_path_csv_file(one)
    assert path.frame == "world" and path.points.shape == (holes.count(holes[-1]), 3)


def test_write_path_csv_checks_its_holes(tmp_path):
    from rcmsnake.errors import InputError

    pts = np.array([[0.0, 0.0, 0.06], [0.001, 0.0, 0.06]])
    with pytest.raises(InputError, match="holes"):
        write_path_csv(tmp_path / "p.csv", pts, holes=[0])
    with pytest.raises(InputError, match="holes"):
        write_path_csv(tmp_path / "p.csv", pts, holes=[0.5, 1.0])
    write_path_csv(tmp_path / "p.csv", pts, holes=np.array([3, 3]))
    assert read_path_csv_file(tmp_path / "p.csv").points.shape == (2, 3)


def test_the_viewer_draws_a_multi_hole_sweep(job, tmp_path):
    """The viewer reads every hole's rows of path.csv (it draws the sweep, it does not run it)."""
    from rcmsnake.viz.viewer import load_results

    out = write_sweep(job, tmp_path / "v", plots=False, viewer=True)
    assert (out / "viewer.html").stat().st_size > 0
    data = load_results(out)
    total = sum(len(p.points) for p in job.plans)  # (less consecutive repeats, which a reader drops)
    assert data.path_source == "path.csv" and len(job.plans[0].points) < len(data.path) <= total
