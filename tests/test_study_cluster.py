"""Studies on a real Dask cluster with the real engine: a LocalCluster of 2 worker processes,
a scheduler and workers started as processes and reached by address, a worker SIGKILLed
mid-study, a study interrupted and resumed, 1 worker against 2.

Jobs are reach jobs on small phantoms at 1 mm voxels with a narrow insertion window
(under a second each); one lesion file is not a mesh, so every study also has failed rows
that must not stop it. One LocalCluster serves the module (the SIGKILL test kills one of
its workers; the nanny starts another).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")
pq = pytest.importorskip("pyarrow.parquet")

from rcmsnake.cli import main  # noqa: E402
from rcmsnake.study import run_study  # noqa: E402
from rcmsnake.study.runner import connect  # noqa: E402

STUDY = """
[study]
name = "cluster-test"
jobs = ["reach"]
keep = "KEEP"
[scenario]
set = {"lesion.voxel_mm" = 1.0, "insertion.min_depth_mm" = 38.0, "insertion.max_depth_mm" = 44.0}
[lesions]
files = ["broken.stl"]
phantoms = [{shape = "lobed", seeds = [1], volume_ml = 0.5, centre_mm = [2.0, 1.0, 76.0], subdivisions = 2}]
[grid]
"fixtures.cone_max_deg" = [12.0, 30.0]
"lesion.cutter_radius_mm" = [1.0, 2.0]
"""
JOBS = 2 * 4
OK = 4  # broken.stl's 4 jobs fail
TIMING = {"wall_s"}  # the only columns allowed to differ between runs


def make_study(folder: Path, keep: str = "metrics") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "broken.stl").write_text("solid nothing\nendsolid nothing\n")
    path = folder / "study.toml"
    path.write_text(textwrap.dedent(STUDY).replace("KEEP", keep), encoding="utf-8")
    return path


def table(folder: Path) -> list[dict]:
    """The final table's rows (sorted by job id), without the wall-time columns."""
    rows = pq.read_table(folder / "results.parquet").to_pylist()
    assert [r["job_id"] for r in rows] == sorted(r["job_id"] for r in rows)
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def assert_same_rows(a: list[dict], b: list[dict]) -> None:
    """Same inputs, statuses, messages and metrics; floats equal to 1e-12 (same machine,
    same code: the results are deterministic, the margin only absorbs nothing but noise)."""
    assert [r["job_id"] for r in a] == [r["job_id"] for r in b]
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for key in ra:
            x, y = ra[key], rb[key]
            if isinstance(x, float) and isinstance(y, float) and not (math.isnan(x) and math.isnan(y)):
                assert math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-15), key
            else:
                assert x == y, (key, x, y)


@pytest.fixture(scope="module")
def engine():
    """A LocalCluster of 2 worker processes, one thread each."""
    engine = connect(workers=2)
    try:
        yield engine
    finally:
        engine.close()


@pytest.fixture(scope="module")
def reference(engine, tmp_path_factory):
    """The study on the 2-process LocalCluster, and what its workers imported."""
    base = tmp_path_factory.mktemp("reference")
    path = make_study(base)
    assert engine.workers == 2
    result = run_study(path, out=base / "out", engine=engine, progress=False)
    imported = engine.client.run(lambda: sorted(m for m in sys.modules if m.startswith("matplotlib")))
    return path, base / "out", result, imported


def test_local_cluster_of_two_processes_runs_the_study(reference):
    path, out, result, imported = reference
    assert (result.total, result.ran, result.ok, result.failed, result.lost) == (JOBS, JOBS, OK, JOBS - OK, 0)
    assert len(imported) == 2 and all(mods == [] for mods in imported.values())  # workers: no matplotlib
    rows = table(out)
    assert len(rows) == JOBS
    broken = [r for r in rows if r["lesion"] == "broken.stl"]
    assert len(broken) == JOBS - OK
    assert all(r["status"] == "failed" and r["error"].startswith("broken.stl: ") for r in broken)
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["error"] is None and 0 < r["reach.best_reachable_fraction"] <= 1 for r in ok)
    assert {r["param.fixtures.cone_max_deg"] for r in rows} == {12.0, 30.0}
    # A wider cone reaches at least as much of each lesion with the same cutter (the tip
    # set only grows), and a rigid tool never more than the SDM.
    for r in ok:
        assert r["reach.best_rigid_reachable_fraction"] <= r["reach.best_reachable_fraction"]
        if r["param.fixtures.cone_max_deg"] == 12.0:
            twin = next(t for t in ok if t["lesion"] == r["lesion"]
                        and t["param.fixtures.cone_max_deg"] == 30.0
                        and t["param.lesion.cutter_radius_mm"] == r["param.lesion.cutter_radius_mm"])
            assert twin["reach.union_reachable_fraction"] >= r["reach.union_reachable_fraction"] - 1e-12
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == JOBS + 1 and csv_lines[0].startswith('"job_id","kind","lesion"')
    assert not (out / "parts").exists()
    report = (out / "report.md").read_text()
    # The cone does not matter to this lesion on the hole axis: the tie goes to the lower design.
    assert "| mean coverage, best hole (reach) | design 1 (fixtures.cone_max_deg = 12, " \
           "lesion.cutter_radius_mm = 2) |" in report
    # Failed for every design: named, and left out of each objective's means.
    assert report.count(" | broken.stl |\n") == 3
    for name in ("coverage_by_parameter.png", "best_hole.png", "rigid_vs_sdm.png"):
        assert (out / name).stat().st_size > 1000


def test_scheduler_and_workers_started_as_processes_by_address(reference, tmp_path, capsys):
    _, out, *_ = reference
    path = make_study(tmp_path / "study", keep="runs")
    dask = Path(sys.executable).parent / "dask"
    command = [str(dask)] if dask.exists() else [sys.executable, "-m", "dask"]
    scheduler_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([*command, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(scheduler_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        import json

        time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([*command, "worker", address, "--nthreads", "1", "--no-dashboard",
                                           "--host", "127.0.0.1"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        code = main(["study", str(path), "--scheduler", address, "--out", str(tmp_path / "out"), "--quiet",
                     "--no-plots"])
        assert code == 0, capsys.readouterr().err
    finally:  # workers first (killed: nothing of theirs is kept), then the scheduler
        for p in procs[1:]:
            p.kill()
        procs[0].terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert_same_rows(table(tmp_path / "out"), table(out))
    runs = sorted((tmp_path / "out" / "runs").iterdir())
    assert len(runs) == OK  # keep = "runs": one folder per successful job, written by the face
    assert all((r / "reach.json").is_file() for r in runs)


def test_a_worker_killed_mid_study_loses_nothing(engine, reference, tmp_path):
    _, out, *_ = reference
    path = make_study(tmp_path / "study")
    killed: list[int] = []

    def kill_a_busy_worker() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            busy = [w for w, keys in engine.client.processing().items()
                    if any(str(k).startswith("rcmsnake-job-") for k in keys)]
            parts = list((tmp_path / "out" / "parts").glob("*.json"))
            if busy and len(parts) >= 1:
                pid = engine.client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_a_busy_worker)
    killer.start()
    result = run_study(path, out=tmp_path / "out", engine=engine, progress=False, plots=False)
    killer.join()
    assert killed, "no worker was killed: the study ended first"
    engine.client.wait_for_workers(2, timeout=60)
    assert killed[0] not in engine.client.run(os.getpid).values()  # gone; the nanny started another
    assert (result.ok, result.failed, result.lost) == (OK, JOBS - OK, 0)
    assert_same_rows(table(tmp_path / "out"), table(out))


def test_a_killed_study_resumes_with_only_what_is_missing_on_one_worker(reference, tmp_path):
    """The study's process and its workers SIGKILLed mid-study (no clean-up at all), then
    resumed: nothing finished is lost, only the missing jobs run, and the rows, all computed
    on 1 worker, are those of the 2-worker study."""
    _, out, *_ = reference
    path = make_study(tmp_path / "study")
    folder = tmp_path / "out"
    # Its own session: the kill reaches the study's process and its worker processes alike.
    proc = subprocess.Popen([sys.executable, "-m", "rcmsnake.cli", "study", str(path), "--workers", "1",
                             "--out", str(folder), "--no-plots", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list((folder / "parts").glob("*.json"))) < 2:
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    kept = {p.stem for p in (folder / "parts").glob("*.json")}
    assert 2 <= len(kept) < JOBS
    assert not (folder / "results.parquet").exists()
    with pytest.raises(Exception, match="already holds this study"):
        run_study(path, out=folder, workers=1, progress=False, plots=False)
    result = run_study(path, out=folder, workers=1, resume=True, progress=False, plots=False)
    assert result.ran == JOBS - len(kept)
    assert_same_rows(table(folder), table(out))
    assert not (folder / "parts").exists()
    again = run_study(path, out=folder, resume=True, dry_run=True, progress=False)
    assert again.ran == 0 and again.ok == OK
