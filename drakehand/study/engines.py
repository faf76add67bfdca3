"""Where a study's tasks run: "local" or "dask".

The graph is the same on both: per participant, the two-stage task, then the end-to-end task that
starts from its result, then the tables task that computes the participant's metrics from both
(``drakehand.study.tasks``); participants are independent. On dask with
more worker threads than participants, the two-stage method's steps also run as tasks of their
own: each recording's triangulation and filtering beside the others', the participant's scaling
from all of them, each recording's inverse kinematics at that scaling, and the two-stage task
gathers them into the result; the numbers are the same.

- "local": in this process (``jobs`` 1) or a pool of ``jobs`` processes.
- "dask": on ``dask.distributed``, the ``cluster`` extra. Without ``scheduler``, a ``LocalCluster``
  of ``jobs`` single-threaded worker processes; with it, the scheduler running at that address:
  any cluster, e.g. dask-jobqueue's ``SLURMCluster`` / ``PBSCluster`` started beside the study
  (every worker needs drakehand installed and the study's files at the same paths).
  A worker that dies mid-task (killed, out of memory, its node lost) has its task run again on
  another; a task whose worker dies twice (``ALLOWED_FAILURES``) is recorded as failed with that
  reason, and the rest continue. For a scheduler started elsewhere, that limit is the scheduler's
  own ``distributed.scheduler.allowed-failures``.

Tasks write their outputs atomically and return a record; only this process writes the study's
status, so a task run twice leaves one result and one record.
"""

from __future__ import annotations

import os
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Literal, Sequence, get_args

from drakehand.base.options import check_choice
from drakehand.study.manifest import StudyManifest
from drakehand.study.tasks import (
    prepare_recording_task,
    run_method,
    scale_participant_task,
    solve_recording_task,
    tables_task,
)

Engine = Literal["local", "dask"]
ENGINES = get_args(Engine)
TASKS = ("two_stage", "end_to_end", "tables")  # per participant, in this order
ALLOWED_FAILURES = 1  # worker deaths a task survives (dask): killed twice, it is recorded as failed

OnDone = Callable[[str, str, dict], None]  # (participant, task in TASKS, record)


def run_tasks(manifest_path: str, out: str, participants: Sequence[str], *, engine: Engine = "local", jobs: int = 1,
              scheduler: str | None = None, on_done: OnDone) -> None:
    """Every task (``TASKS``) of every participant in ``participants`` on ``engine``; ``on_done``
    receives each task's record as it finishes (in this process).

    Raises:
        ValueError: for an unknown engine, ``jobs`` < 1 or a scheduler with the local engine.
        ValueError: for engine "dask" without dask.distributed installed (with how to install it).
    """
    check_engine(engine, jobs, scheduler)
    if engine == "dask":
        _run_dask(manifest_path, out, participants, jobs, scheduler, on_done)
    elif jobs == 1:
        for p in participants:
            for method in ("two_stage", "end_to_end"):
                on_done(p, method, run_method(manifest_path, p, method, out))
            on_done(p, "tables", tables_task(manifest_path, p, out))
    else:
        _run_pool(manifest_path, out, participants, jobs, on_done)


def check_engine(engine: Engine, jobs: int, scheduler: str | None) -> None:
    """Refuse a choice of engine that cannot run, before any work (``run_tasks``' errors)."""
    check_choice("engine", engine, Engine)
    if jobs < 1:
        raise ValueError(f"jobs: expected >= 1, got {jobs}")
    if scheduler is not None and engine != "dask":
        raise ValueError("scheduler: only the dask engine takes a scheduler address")
    if engine == "dask":
        try:
            import distributed  # noqa: F401
        except ImportError:  # a missing extra is a bad choice for this machine, refused like one
            raise ValueError("engine 'dask' needs dask.distributed: pip install 'drakehand[cluster]'") from None


def worker_environment(workers: int, cores: int | None = None) -> dict:
    """The environment of a LocalCluster's worker processes: each worker's share of the cores for
    BLAS. dask's own default (one BLAS thread, and ``MALLOC_TRIM_THRESHOLD_`` = 64 KiB, which
    fixes glibc's mmap threshold at 128 KiB so that numpy's temporaries are mapped and unmapped on
    every call) made a 450-frame fit 1.7 x slower than in a plain process. Workers started
    elsewhere take theirs from their own dask config (``distributed.nanny.pre-spawn-environ``)."""
    share = str(max(1, (cores or os.cpu_count() or 1) // workers))
    return {name: share for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}


def _failed(reason: str) -> dict:
    return {"state": "failed", "reason": reason}


def _run_pool(manifest_path: str, out: str, participants: Sequence[str], jobs: int, on_done: OnDone) -> None:
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending = {pool.submit(run_method, manifest_path, p, "two_stage", out): (p, "two_stage")
                   for p in participants}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                p, task = pending.pop(future)
                try:
                    record = future.result()
                except Exception as error:  # noqa: BLE001 - a worker process that died
                    record = _failed(f"the worker process running it stopped: {type(error).__name__}: {error}")
                on_done(p, task, record)
                if task == "two_stage":
                    pending[pool.submit(run_method, manifest_path, p, "end_to_end", out)] = (p, "end_to_end")
                elif task == "end_to_end":
                    pending[pool.submit(tables_task, manifest_path, p, out)] = (p, "tables")


def _run_dask(manifest_path: str, out: str, participants: Sequence[str], jobs: int, scheduler: str | None,
              on_done: OnDone) -> None:
    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    run = uuid.uuid4().hex[:8]
    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
                          "distributed.nanny.pre-spawn-environ": worker_environment(jobs)}):
        cluster = None if scheduler else LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                                      dashboard_address=None)
        try:
            with Client(scheduler or cluster) as client:
                tasks = {}
                manifest = StudyManifest.from_toml(manifest_path)
                # recordings apart only for workers the participants leave idle: a task of its own
                # reads the recording's files again (about 1 s for 450 frames x 8 cameras)
                apart = sum(client.nthreads().values()) > len(participants)
                for p in participants:
                    prepared, scaling, solved = None, None, None
                    if apart:
                        prepared = {e.name: client.submit(prepare_recording_task, manifest_path, p, e.name,
                                                          key=f"prepare-{p}-{e.name}-{run}", pure=False)
                                    for e in manifest.recordings_of(p)}
                        scaling = client.submit(scale_participant_task, manifest_path, prepared,
                                                key=f"scale-{p}-{run}", pure=False)
                        solved = {name: client.submit(solve_recording_task, manifest_path, p, name, recording,
                                                      scaling, key=f"ik-{p}-{name}-{run}", pure=False)
                                  for name, recording in prepared.items()}
                    first = client.submit(run_method, manifest_path, p, "two_stage", out, None, prepared, scaling,
                                          solved, key=f"two_stage-{p}-{run}", pure=False)
                    second = client.submit(run_method, manifest_path, p, "end_to_end", out, first,
                                           key=f"end_to_end-{p}-{run}", pure=False)
                    third = client.submit(tables_task, manifest_path, p, out, second, key=f"tables-{p}-{run}",
                                          pure=False)
                    tasks[first], tasks[second], tasks[third] = (p, "two_stage"), (p, "end_to_end"), (p, "tables")
                for future in as_completed(tasks):
                    p, task = tasks[future]
                    try:
                        record = future.result()
                    except KilledWorker:
                        record = _failed(f"its worker died {ALLOWED_FAILURES + 1} times while running it"
                                         + (" (or while running a task it starts from)"
                                            if task != "two_stage" or apart else ""))
                    except Exception as error:  # noqa: BLE001 - the rest of the study continues
                        record = _failed(f"{type(error).__name__}: {error}")
                    on_done(p, task, record)
        finally:
            if cluster is not None:
                cluster.close()
