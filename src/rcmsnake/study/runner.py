"""Run a study's jobs on Dask distributed: a local cluster of processes or a scheduler's.

This module's one job is the engine side: connect (:func:`connect`: a ``LocalCluster`` of
one single-threaded worker process per core by default, or a scheduler by address), ship
each file's bytes once (a task of its own, so that a lost copy is recomputed from the
scheduler's record, never lost), submit one task per job and hand each outcome to the
caller as it finishes, with a progress bar on stderr. A worker that dies mid-job makes the
scheduler rerun the job elsewhere; a job whose workers keep dying (Dask's
``allowed-failures``) comes back as status "lost".
"""

from __future__ import annotations

import math
import os
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from ..errors import RcmSnakeError
from .jobs import Job
from .work import Outcome, run_job

__all__ = ["CONNECT_TIMEOUT_S", "Engine", "Progress", "connect", "cores", "run_jobs"]

CONNECT_TIMEOUT_S = 5.0  # [s] a scheduler that does not answer by then is a wrong address


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError as err:
        raise RcmSnakeError(f"studies run on Dask distributed ({err}); install it with: "
                            "pip install 'rcmsnake[study]'") from err
    return distributed


@dataclass
class Engine:
    """A connected client, the cluster it started (None for a scheduler's) and its size."""

    client: Any
    cluster: Any | None
    description: str

    @property
    def workers(self) -> int:
        """Worker threads now connected (each runs one job at a time)."""
        return sum(self.client.nthreads().values())

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def cores() -> int:
    """The cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def connect(scheduler: str | None = None, workers: int | None = None, *,
            timeout: float = CONNECT_TIMEOUT_S) -> Engine:
    """A client on ``scheduler`` (an address such as ``tcp://host:8786``), or on a new
    ``LocalCluster`` of ``workers`` processes (default: one per core), one thread each.

    Raises:
        RcmSnakeError: the scheduler does not answer within ``timeout`` seconds.
    """
    distributed = _import_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as err:
            detail = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise RcmSnakeError(f"--scheduler {scheduler}: cannot reach the Dask scheduler within "
                                f"{timeout:g} s ({detail})") from None
        return Engine(client, None, f"scheduler {scheduler}")
    import logging

    n = workers if workers is not None else cores()
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise RcmSnakeError(f"--workers must be a whole number >= 1, got {n!r}")
    # processes: the engine's numpy and QP work holds the GIL; one thread per worker.
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.ERROR)
    return Engine(distributed.Client(cluster), cluster, f"local cluster of {n} worker processes")


class Progress:
    """A progress bar over jobs on ``stream``: done / failed / running and the ETA.

    On a terminal the bar is redrawn in place (at most ~5 times a second); otherwise a
    line is printed at every tenth of the jobs (and at the end).
    """

    def __init__(self, total: int, stream: TextIO | None = None, *, enabled: bool = True,
                 tty: bool | None = None) -> None:
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and total > 0
        self.tty = self.stream.isatty() if tty is None else tty
        self.start = time.monotonic()
        self.ok = self.failed = self.running = 0
        self._decile = 0
        self._drawn = 0.0

    def update(self, *, ok: int, failed: int, running: int, final: bool = False) -> None:
        self.ok, self.failed, self.running = ok, failed, running
        if not self.enabled:
            return
        finished = ok + failed
        if self.tty:
            now = time.monotonic()
            if final or now - self._drawn >= 0.2:
                self._drawn = now
                self.stream.write("\r" + self.line() + ("\n" if final else ""))
                self.stream.flush()
            return
        decile = math.floor(10 * finished / self.total)
        if decile > self._decile or (final and finished == self.total and self._decile < 10):
            self._decile = decile
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def line(self) -> str:
        finished = self.ok + self.failed
        width = 24
        filled = int(width * finished / self.total) if self.total else width
        elapsed = time.monotonic() - self.start
        if finished:
            eta = elapsed / finished * (self.total - finished)
            eta_text = f"ETA {_duration(eta)}"
        else:
            eta_text = "ETA --"
        return (f"study [{'#' * filled}{'.' * (width - filled)}] {finished}/{self.total} "
                f"({self.ok} done, {self.failed} failed, {self.running} running) "
                f"{_duration(elapsed)} elapsed, {eta_text}")


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def _identity(data: bytes) -> bytes:
    return data


def run_jobs(engine: Engine, jobs: Sequence[Job], blobs: dict[str, bytes],
             on_outcome: Callable[[Job, Outcome], None], *, keep_runs: bool = False,
             progress: Progress | None = None,
             function: Callable[..., Outcome] = run_job) -> None:
    """Run ``jobs`` on ``engine``, calling ``on_outcome(job, outcome)`` (in this process) as
    each finishes, in completion order. ``function(job, lesion_bytes, files, keep_runs)``
    runs on the workers (default :func:`~rcmsnake.study.work.run_job`)."""
    distributed = _import_distributed()
    client = engine.client
    token = uuid.uuid4().hex[:8]  # two studies on one scheduler never share a key
    needed = {j.lesion_sha256 for j in jobs} | {sha for j in jobs for sha in j.files.values()}
    blob_futures = {sha: client.submit(_identity, blobs[sha], key=f"rcmsnake-file-{sha[:16]}-{token}",
                                       pure=False) for sha in sorted(needed)}
    by_key: dict[str, Job] = {}
    futures = []
    for job in jobs:
        key = f"rcmsnake-job-{job.job_id}-{token}"
        by_key[key] = job
        files = {sha: blob_futures[sha] for sha in job.files.values()}
        futures.append(client.submit(function, job, blob_futures[job.lesion_sha256], files, keep_runs,
                                     key=key, pure=False))
    ok = failed = 0
    pending = set(futures)
    last_poll = 0.0
    running = 0
    try:
        ac = distributed.as_completed(futures)
        while pending:
            batch = ac.next_batch(block=False) if ac.has_ready() else []
            if not batch:
                time.sleep(0.02)
            for future in batch:
                job = by_key[future.key]
                outcome = _outcome(future, distributed)
                pending.discard(future)
                future.release()
                if outcome.status == "ok":
                    ok += 1
                else:
                    failed += 1
                on_outcome(job, outcome)
            now = time.monotonic()
            if progress is not None and (batch or now - last_poll > 0.5):
                if now - last_poll > 0.5:  # an RPC: at most twice a second
                    last_poll = now
                    running = _running(client, token)
                progress.update(ok=ok, failed=failed, running=min(running, len(pending)))
    finally:  # an interrupted study leaves nothing queued on a shared scheduler
        if pending:
            client.cancel(list(pending))
        client.cancel(list(blob_futures.values()))
    if progress is not None:
        progress.update(ok=ok, failed=failed, running=0, final=True)


def _outcome(future: Any, distributed: Any) -> Outcome:
    try:
        return future.result()
    except distributed.KilledWorker as err:
        return Outcome("lost", f"its workers died {_attempts(err)}while running it (KilledWorker)", 0.0)
    except Exception as err:  # noqa: BLE001  (the engine's own failures become this job's row)
        detail = str(err).splitlines()[0] if str(err) else ""
        return Outcome("lost", f"{type(err).__name__}: {detail}", 0.0)


def _attempts(err: Any) -> str:
    count = getattr(err, "allowed_failures", None)
    return f"{count + 1} times " if isinstance(count, int) else ""


def _running(client: Any, token: str) -> int:
    """Jobs being computed: a worker holds up to ~1.1 tasks per thread ("processing"), so
    each worker's count is capped by its threads."""
    try:
        processing = client.processing()
        threads = client.nthreads()
    except Exception:  # noqa: BLE001  (the bar's count only; never stop the study for it)
        return 0
    return sum(min(threads.get(w, 1), sum(1 for k in keys if str(k).endswith(token)))
               for w, keys in processing.items())
