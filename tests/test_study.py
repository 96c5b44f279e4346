"""Study files, job expansion and hashing, bad inputs, the worker side and the progress bar
(no cluster here: tests/test_study_cluster.py runs studies on Dask)."""

from __future__ import annotations

import io
import json
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rcmsnake.cli import main
from rcmsnake.errors import RcmSnakeError, ScenarioError
from rcmsnake.study import expand, load_study, run_study
from rcmsnake.study.runner import Progress
from rcmsnake.study.table import ResultTable
from rcmsnake.study.work import run_job

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def write_study(folder: Path, body: str, name: str = "study.toml") -> Path:
    shutil.copy(EXAMPLES / "cup_3holes.toml", folder / "cup.toml")
    path = folder / name
    path.write_text(textwrap.dedent(body), encoding="utf-8")
    return path


BASE = """
[study]
jobs = ["reach"]
[scenario]
file = "cup.toml"
set = {"lesion.voxel_mm" = 1.0}
[lesions]
phantoms = [{shape = "lobed", seeds = [1, 2], volume_ml = 0.5, centre_mm = [2, 1, 48], subdivisions = 2}]
"""


def cli_error(argv: list[str], capsys) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("rcmsnake: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_grid_expands_every_combination_named_by_content(tmp_path):
    path = write_study(tmp_path, BASE + """
    [grid]
    "fixtures.cone_max_deg" = [15, 30.0]
    lesion.cutter_radius_mm = [1.0, 2.0, 3.0]
    """)
    spec = load_study(path)
    assert spec.parameters == ("fixtures.cone_max_deg", "lesion.cutter_radius_mm")
    assert len(spec.designs) == 6
    exp = expand(spec)
    assert len(exp.jobs) == 2 * 6 and len({j.job_id for j in exp.jobs}) == 12
    assert [j.job_id for j in exp.jobs] == sorted(j.job_id for j in exp.jobs)
    assert len({j.lesion_sha256 for j in exp.jobs}) == 2
    # The same study written with 15.0 for 15 is the same study (the scenario resolves both alike).
    same = write_study(tmp_path, BASE + """
    [grid]
    "fixtures.cone_max_deg" = [15.0, 30.0]
    "lesion.cutter_radius_mm" = [1.0, 2.0, 3.0]
    """, name="same.toml")
    assert expand(load_study(same)).study_hash == exp.study_hash
    # Another value is another design, another job, another study.
    other = write_study(tmp_path, BASE + """
    [grid]
    "fixtures.cone_max_deg" = [16.0, 30.0]
    "lesion.cutter_radius_mm" = [1.0, 2.0, 3.0]
    """, name="other.toml")
    moved = expand(load_study(other))
    assert moved.study_hash != exp.study_hash
    assert len({j.job_id for j in moved.jobs} & {j.job_id for j in exp.jobs}) == 2 * 3  # the 30-deg half


def test_lesion_files_hash_by_content_and_calibrations_count_by_content(tmp_path):
    (tmp_path / "cohort").mkdir()
    shutil.copy(EXAMPLES / "lesion_lobed.stl", tmp_path / "cohort" / "a.stl")
    shutil.copy(EXAMPLES / "lesion_lobed.stl", tmp_path / "cohort" / "b.stl")
    cal = Path(__file__).resolve().parent.parent / "src" / "rcmsnake" / "data" / "sdm_default.json"
    shutil.copy(cal, tmp_path / "cal.json")
    path = write_study(tmp_path, """
    [scenario]
    file = "cup.toml"
    [lesions]
    files = ["cohort/*.stl"]
    [grid]
    "robot.sdm_calibration" = ["default", "cal.json"]
    """)
    exp = expand(load_study(path))
    assert sorted({j.lesion for j in exp.jobs}) == ["cohort/a.stl", "cohort/b.stl"]
    assert len({j.lesion_sha256 for j in exp.jobs}) == 1  # one content
    designs = {j.design: j for j in exp.jobs}
    assert designs[0].files == {} and list(designs[1].files) == ["robot.sdm_calibration"]
    sha = designs[1].files["robot.sdm_calibration"]
    assert exp.blobs[sha] == cal.read_bytes()  # shipped by content: no shared file system needed
    assert designs[0].scenario_sha256 != designs[1].scenario_sha256


def test_sample_is_seeded_and_within_its_bounds(tmp_path):
    body = BASE + """
    [sample]
    count = 7
    seed = SEED
    [sample.uniform]
    "insertion.min_depth_mm" = [20.0, 30.0]
    [sample.choice]
    "fixtures.cone_max_deg" = [15.0, 20.0, 30.0]
    """
    a = load_study(write_study(tmp_path, body.replace("SEED", "3"), "a.toml")).designs
    b = load_study(write_study(tmp_path, body.replace("SEED", "3"), "b.toml")).designs
    c = load_study(write_study(tmp_path, body.replace("SEED", "4"), "c.toml")).designs
    assert a == b and a != c and len(a) == 7
    assert all(20.0 <= d["insertion.min_depth_mm"] <= 30.0 for d in a)
    assert {d["fixtures.cone_max_deg"] for d in a} <= {15.0, 20.0, 30.0}


@pytest.mark.parametrize("extra, message", [
    ('[grid]\n"fixtures.cone_max" = [10.0]\n', "grid' key 'fixtures.cone_max' is not a scenario key"),
    ('[grid]\n"fixture.cone_max_deg" = [10.0]\n', "is not a scenario key"),
    ('[grid]\n"fixtures" = [10.0]\n', "is a table of the scenario"),
    ('[grid]\n"insertion.min_depth_mm" = [20.0, 60.0]\n', "design 1 (insertion.min_depth_mm=60.0)"),
    ('[grid]\n"fixtures.cone_max_deg" = ["wide"]\n', "'fixtures.cone_max_deg' must be a number"),
    ('[grid]\n"robot.sdm_calibration" = ["missing.json"]\n', "missing.json not found"),
    ('[grid]\n"fixtures.cone_max_deg" = 10.0\n', "must be a non-empty list of values"),
    ('[sample]\ncount = 3\n[sample.uniform]\n"lesion.cutter" = [1.0, 2.0]\n', "is not a scenario key"),
])
def test_bad_designs_are_one_line_errors_before_anything_runs(tmp_path, capsys, extra, message):
    path = write_study(tmp_path, BASE + extra)
    out = tmp_path / "out"
    err = cli_error(["study", str(path), "--out", str(out)], capsys)
    assert message in err
    assert not out.exists()


def test_bad_lesions_and_files_are_one_line_errors(tmp_path, capsys):
    glob_study = write_study(tmp_path, '[lesions]\nfiles = ["cohort/*.stl"]\n', "glob.toml")
    assert "glob 'cohort/*.stl' matches no file" in cli_error(["study", str(glob_study)], capsys)
    missing = write_study(tmp_path, '[lesions]\nfiles = ["nope.stl"]\n', "missing.toml")
    assert "lesion file nope.stl not found" in cli_error(["study", str(missing)], capsys)
    none = write_study(tmp_path, '[study]\njobs = ["reach"]\n', "none.toml")
    assert "names no lesion" in cli_error(["study", str(none)], capsys)
    kind = write_study(tmp_path, '[study]\njobs = ["simulate"]\n', "kind.toml")
    assert "'study.jobs' must be a list of distinct reach / sweep" in cli_error(["study", str(kind)], capsys)
    typo = write_study(tmp_path, '[studdy]\nname = "x"\n', "typo.toml")
    assert "unknown key 'studdy'" in cli_error(["study", str(typo)], capsys)
    fixed = write_study(tmp_path, BASE.replace('"lesion.voxel_mm"', '"lesion.voxel"'), "fixed.toml")
    err = cli_error(["study", str(fixed)], capsys)
    assert "'scenario.set' key 'lesion.voxel' is not a scenario key" in err
    fmt = tmp_path / "lesion.xyz"
    fmt.write_text("1 2 3\n")
    other = write_study(tmp_path, '[lesions]\nfiles = ["lesion.xyz"]\n', "format.toml")
    assert "lesion.xyz: unknown format" in cli_error(["study", str(other)], capsys)


def test_unreachable_scheduler_fails_fast_and_writes_nothing(tmp_path):
    path = write_study(tmp_path, BASE)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    with pytest.raises(RcmSnakeError, match=f"--scheduler tcp://127.0.0.1:{port}: cannot reach the Dask "
                                            "scheduler within 1 s"):
        run_study(path, out=out, scheduler=f"tcp://127.0.0.1:{port}", connect_timeout=1.0, progress=False)
    assert not out.exists()


def test_a_folder_holding_another_study_is_refused(tmp_path, capsys):
    path = write_study(tmp_path, BASE)
    out = tmp_path / "out"
    ResultTable(out).claim({"study_hash": "0123456789abcdef"})
    err = cli_error(["study", str(path), "--out", str(out), "--resume"], capsys)
    assert "holds another study (study hash 0123456789abcdef" in err
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    assert "is not a study's output" in cli_error(["study", str(path), "--out", str(stranger)], capsys)
    assert sorted(p.name for p in stranger.iterdir()) == ["notes.txt"]


def test_dry_run_prints_the_job_count_and_an_estimate(tmp_path, capsys):
    path = write_study(tmp_path, BASE + '[grid]\n"fixtures.cone_max_deg" = [15.0, 20.0, 30.0]\n')
    out = tmp_path / "out"
    assert main(["study", str(path), "--dry-run", "--workers", "2", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "6 jobs = 2 lesions x 3 designs x 1 kinds (reach)" in err
    assert "0 already in" in err and "6 to run" in err
    assert "estimated 4s on 2 workers (reach ~1.5 s/job (reference))" in err
    assert not out.exists()


def test_worker_side_runs_a_job_without_matplotlib(tmp_path):
    """The worker's import closure and a real reach job, in a fresh interpreter."""
    path = write_study(tmp_path, BASE)
    code = textwrap.dedent(f"""
        import sys
        from rcmsnake.study.jobs import expand
        from rcmsnake.study.spec import load_study
        from rcmsnake.study.work import run_job
        exp = expand(load_study({str(path)!r}))
        sys.modules.pop("matplotlib", None)  # expansion made the phantoms on the face side
        before = {{m for m in sys.modules if m.startswith("matplotlib")}}
        job = exp.jobs[0]
        out = run_job(job, exp.blobs[job.lesion_sha256], {{}})
        assert out.status == "ok", out.error
        after = {{m for m in sys.modules if m.startswith(("matplotlib", "distributed", "pyarrow"))}}
        assert not after - before, after - before
        print(out.metrics["reach.best_reachable_fraction"])
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert 0.0 < float(done.stdout) <= 1.0


def test_a_failing_job_records_its_error(tmp_path):
    far = BASE.replace("centre_mm = [2, 1, 48]", "centre_mm = [2, 1, 400]")
    path = write_study(tmp_path, far)
    exp = expand(load_study(path))
    job = exp.jobs[0]
    out = run_job(job, exp.blobs[job.lesion_sha256], {})
    assert out.status == "failed" and out.metrics == {}
    assert "entirely out of reach" in out.error and "\n" not in out.error
    assert "rcmsnake-job-" not in out.error  # the worker's temporary folder is not the user's file


def test_progress_prints_a_line_per_tenth_when_not_a_terminal():
    stream = io.StringIO()
    bar = Progress(20, stream, tty=False)
    for k in range(1, 21):
        bar.update(ok=k - k // 7, failed=k // 7, running=2)
    bar.update(ok=18, failed=2, running=0, final=True)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[-1].startswith("study [########################] 20/20 (18 done, 2 failed, 2 running)")
    assert "ETA 0s" in lines[-1]
    tty = io.StringIO()
    bar = Progress(4, tty, tty=True)
    bar.update(ok=1, failed=0, running=2, final=True)
    assert tty.getvalue().startswith("\rstudy [######..................] 1/4 (1 done, 0 failed, 2 running)")


def test_study_json_names_the_study(tmp_path):
    out = tmp_path / "out"
    table = ResultTable(out)
    table.claim({"study_hash": "feedfacefeedface"})
    assert json.loads((out / "study.json").read_text())["study_hash"] == "feedfacefeedface"
    table.check("feedfacefeedface", resume=True)  # the same study, resumed: accepted
    with pytest.raises(ScenarioError, match="already holds this study"):
        table.check("feedfacefeedface", resume=False)


def test_the_example_study_is_valid_and_small():
    spec = load_study(EXAMPLES / "study.toml")
    exp = expand(spec)
    assert len(spec.lesions) == 4 and len(spec.designs) == 6 and len(exp.jobs) == 24
    assert {j.kind for j in exp.jobs} == {"reach"}
    assert all(j.scenario["lesion"]["voxel_mm"] == 1.0 for j in exp.jobs)


def test_a_sweep_job_gives_its_coverage_and_keeps_its_run(tmp_path):
    path = write_study(tmp_path, """
    [study]
    jobs = ["sweep"]
    keep = "runs"
    [scenario]
    set = {"lesion.voxel_mm" = 1.0, "path.speed_mm_s" = 10.0}
    [lesions]
    phantoms = [{shape = "ellipsoid", seeds = [1], volume_ml = 0.3, centre_mm = [0, 0, 50], subdivisions = 2}]
    """)
    exp = expand(load_study(path))
    (job,) = exp.jobs
    out = run_job(job, exp.blobs[job.lesion_sha256], {}, True)
    assert out.status == "ok", out.error
    m = out.metrics
    assert m["sweep.hole_index"] == 0 and m["sweep.cutter_radius_mm"] == 2.0
    assert 0.0 < m["sweep.achieved_fraction"] <= 1.0 and 0.0 < m["sweep.reachable_fraction"] <= 1.0
    assert m["sweep.run.path_kind"] == "sweep" and m["sweep.run.sweep.holes.0.lanes"] >= 1
    assert all(isinstance(v, (bool, int, float, str)) or v is None for v in m.values())
    assert out.result.coverage["achieved_fraction"] == m["sweep.achieved_fraction"]  # kept for the face
    from rcmsnake.outputs.sweeps import write_sweep

    written = write_sweep(out.result, tmp_path / "run", plots=False, viewer=False)
    coverage = json.loads((written / "coverage.json").read_text())
    assert coverage["achieved_fraction"] == m["sweep.achieved_fraction"]


def test_a_multi_hole_sweep_job_keeps_every_segment_in_its_run_folder(tmp_path):
    """A study's kept sweep through two holes (the result pickled as from a worker) writes
    the folder ``rcmsnake sweep`` writes: every segment in trajectory.csv, a hole column in
    path.csv. Dask in this process (threads): the face is under test, not the cluster."""
    import pickle

    import distributed
    from conftest import two_hole_lesion_npz

    from rcmsnake.study.runner import Engine

    two_hole_lesion_npz(tmp_path / "pocket.npz")
    path = write_study(tmp_path, """
    [study]
    jobs = ["sweep"]
    keep = "runs"
    [scenario]
    file = "cup.toml"
    set = {"lesion.voxel_mm" = 1.0, "lesion.frame" = "world", "path.speed_mm_s" = 50.0}
    [lesions]
    files = ["pocket.npz"]
    """)

    def pickled(*args):
        return pickle.loads(pickle.dumps(run_job(*args)))

    client = distributed.Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None)
    engine = Engine(client, None, "in-process")
    try:
        result = run_study(path, out=tmp_path / "out", engine=engine, plots=False, progress=False,
                           function=pickled)
    finally:
        client.close()
    assert (result.total, result.ok, result.failed) == (1, 1, 0)
    (run,) = list((tmp_path / "out" / "runs").iterdir())
    coverage = json.loads((run / "coverage.json").read_text())
    holes = [h["hole_index"] for h in coverage["holes_used"]]
    assert len(holes) == 2
    rows = (run / "trajectory.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert header[-2:] == ["phase", "hole"] and len(rows) - 1 == coverage["ticks"]
    t = [float(r.split(",")[0]) for r in rows[1:]]
    assert all(b > a for a, b in zip(t, t[1:]))  # times run on across segments
    assert sorted({int(r.rsplit(",", 1)[1]) for r in rows[1:]}) == sorted(holes)
    path_rows = (run / "path.csv").read_text().splitlines()
    assert path_rows[:2] == ["# frame = world", "x_mm,y_mm,z_mm,hole"]
    assert sorted({int(r.rsplit(",", 1)[1]) for r in path_rows[2:]}) == sorted(holes)
