"""The study runner on dask.distributed: the same results as the local engine, a worker killed
mid-task replaced with nothing lost or duplicated, a task whose worker dies twice recorded as failed
while the rest continue."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.io.results_files import read_reconstruction_json
from drakehand.study.engines import ALLOWED_FAILURES
from drakehand.study.runner import run_study
from drakehand.synthetic.files import write_synthetic_study

distributed = pytest.importorskip("distributed")
METHODS = ("two_stage", "end_to_end")


@pytest.fixture(scope="module")
def manifest(right_model, tmp_path_factory):
    study = syn.make_study(right_model, n_participants=2, tasks=("asl_b",), duration=2.0, seed=8)
    return write_synthetic_study(study, tmp_path_factory.mktemp("engines") / "inputs")


@pytest.fixture(scope="module")
def local_run(manifest, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    return out, run_study(manifest, out, jobs=1, progress=False, report=False)


def assert_same_results(a, b, participants=("P01", "P02"), methods=METHODS):
    for p in participants:
        for m in methods:
            x = read_reconstruction_json(a / p / m / "reconstruction.json")
            y = read_reconstruction_json(b / p / m / "reconstruction.json")
            np.testing.assert_array_equal(x.scales, y.scales)
            np.testing.assert_array_equal(x.offsets, y.offsets)
            for r, s in zip(x.recordings, y.recordings, strict=True):
                np.testing.assert_array_equal(r.coordinates, s.coordinates)
                np.testing.assert_array_equal(r.coordinate_sd, s.coordinate_sd)


def assert_same_tables(a, b, participants=("P01", "P02")):
    """The saved metric tables agree except for what differs run to run (the solvers' seconds)."""
    for p in participants:
        x, y = (json.loads((root / p / "tables.json").read_text())["tables"] for root in (a, b))
        for name in x:
            columns = [c for c in x[name]["columns"] if c != "seconds"]
            assert columns == [c for c in y[name]["columns"] if c != "seconds"], name
            for c in columns:
                i, j = x[name]["columns"].index(c), y[name]["columns"].index(c)
                same = json.dumps(x[name]["values"][i]) == json.dumps(y[name]["values"][j])  # NaN too
                assert same, (p, name, c)


def assert_nothing_left_over(out):
    stray = [p for p in out.rglob("*") if p.is_file() and (".tmp" in p.name or p.name.startswith("."))]
    assert stray == []


def test_a_two_worker_local_cluster_gives_the_local_engines_results(manifest, local_run, tmp_path):
    local_out, _ = local_run
    out = tmp_path / "dask"
    status = run_study(manifest, out, jobs=2, engine="dask", progress=False, report=False)
    assert status["engine"] == {"name": "dask", "jobs": 2, "scheduler": None}
    for p in ("P01", "P02"):
        for m in METHODS:
            record = status["participants"][p][m]
            assert record["state"] == "done", record
            assert record["seconds"] > 0 and 50 < record["peak_memory_mb"] < 4000 and ":" in record["host"]
        # as many workers as participants: each participant's recordings are triangulated in its task
        assert status["participants"][p]["two_stage"]["recordings_prepared_apart"] == 0
        tables = status["participants"][p]["tables"]  # the metric tables: a task after both methods
        assert tables["state"] == "done" and tables["problems"] == 0 and ":" in tables["host"]
    assert_same_results(local_out, out)
    assert_same_tables(local_out, out)
    assert_nothing_left_over(out)


def test_workers_the_participants_leave_idle_triangulate_recordings_apart(manifest, local_run, tmp_path):
    """3 workers for 2 participants: each recording's triangulation and filtering, the participant's
    scaling and each recording's inverse kinematics run as tasks of their own before its
    participant's two-stage task gathers them; the results are still the local engine's."""
    local_out, local_status = local_run
    out = tmp_path / "dask"
    status = run_study(manifest, out, jobs=3, engine="dask", progress=False, report=False)
    for p in ("P01", "P02"):
        steps = ("recordings_prepared_apart", "scaled_apart", "recordings_solved_apart")
        assert [status["participants"][p]["two_stage"][k] for k in steps] == [1, True, 1]
        assert [local_status["participants"][p]["two_stage"][k] for k in steps] == [0, False, 0]
    assert_same_results(local_out, out)


def _pid_running(client, prefix: str, not_pid: int | None = None, timeout: float = 180.0) -> int:
    """The process id of a worker that has a task whose key starts with ``prefix``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for worker, keys in client.processing().items():
            if any(str(k).startswith(prefix) for k in keys):
                try:
                    pid = client.run(os.getpid, workers=[worker])[worker]
                except (KeyError, OSError, distributed.comm.CommClosedError):
                    continue  # the worker went away meanwhile
                if pid != not_pid:
                    return pid
        time.sleep(0.05)
    raise AssertionError(f"no worker ran a task '{prefix}*' within {timeout} s")


def _run_in_thread(manifest, out, address):
    box = {}
    thread = threading.Thread(target=lambda: box.update(status=run_study(
        manifest, out, engine="dask", scheduler=address, progress=False, report=False)))
    thread.start()
    return thread, box


def test_a_worker_killed_mid_task_is_replaced_and_nothing_is_lost_or_duplicated(manifest, local_run, tmp_path):
    local_out, _ = local_run
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        thread, box = _run_in_thread(manifest, out, cluster.scheduler_address)
        os.kill(_pid_running(client, "two_stage-P01"), signal.SIGKILL)
        thread.join(timeout=600)
    status = box["status"]
    for p in ("P01", "P02"):
        assert [status["participants"][p][m]["state"] for m in METHODS] == ["done", "done"]
    assert_same_results(local_out, out)
    assert_nothing_left_over(out)
    assert sorted(q.name for q in (out / "P01").iterdir()) == sorted(METHODS + ("tables.json",))


def test_a_task_whose_worker_dies_twice_is_recorded_as_failed_and_the_rest_continue(manifest, local_run, tmp_path):
    local_out, _ = local_run
    out = tmp_path / "dask"
    import dask

    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}), \
            distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        thread, box = _run_in_thread(manifest, out, cluster.scheduler_address)
        first = _pid_running(client, "two_stage-P01")
        os.kill(first, signal.SIGKILL)
        os.kill(_pid_running(client, "two_stage-P01", not_pid=first), signal.SIGKILL)
        thread.join(timeout=600)
    status = box["status"]
    failed = status["participants"]["P01"]
    assert failed["two_stage"]["state"] == "failed" and "worker died 2 times" in failed["two_stage"]["reason"]
    assert failed["end_to_end"]["state"] == "failed"
    assert [status["participants"]["P02"][m]["state"] for m in METHODS] == ["done", "done"]
    assert status["severity"] == "failure"
    assert_same_results(local_out, out, participants=("P02",))


def test_the_command_line_runs_the_study_on_dask(manifest, local_run, tmp_path):
    """``python -m drakehand study run --engine dask``: the spawned workers import the package's
    ``__main__`` without running the command again."""
    import subprocess
    import sys

    local_out, _ = local_run
    out = tmp_path / "cli"
    done = subprocess.run([sys.executable, "-m", "drakehand", "study", "run", str(manifest), "--out", str(out),
                           "--engine", "dask", "--jobs", "2", "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode in (0, 3), done.stdout[-2000:] + done.stderr[-2000:]
    assert "report:" in done.stdout
    assert_same_results(local_out, out)


@pytest.mark.parametrize("options, message", [
    (dict(engine="slurm"), "engine: expected one of \\['local', 'dask'\\], got 'slurm'"),
    (dict(engine="local", scheduler="tcp://127.0.0.1:8786"), "scheduler: only the dask engine"),
    (dict(engine="dask", jobs=0), "jobs: expected >= 1, got 0")])
def test_an_engine_that_cannot_run_is_refused_before_any_work(manifest, tmp_path, options, message):
    with pytest.raises(ValueError, match=message):
        run_study(manifest, tmp_path / "out", progress=False, report=False, **options)
    assert not (tmp_path / "out").exists()
