"""The output folder's lock: one owner at a time, a dead owner's lock taken over with a warning,
another host's lock never taken, the lock gone after the owner leaves (also on an error)."""

import json
import multiprocessing
import os
import socket
import subprocess
import sys

import pytest

from drakehand.base.folder_lock import LOCK_NAME, FolderLock, FolderLocked


def write_lock(folder, pid, host=None):
    (folder / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(),
                                                "purpose": "drakehand study run", "started": "earlier"}))


def dead_pid():
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_the_owner_is_recorded_and_the_lock_removed_on_exit(tmp_path):
    with FolderLock(tmp_path / "out"):
        owner = json.loads((tmp_path / "out" / LOCK_NAME).read_text())
        assert owner["pid"] == os.getpid() and owner["host"] == socket.gethostname()
    assert not (tmp_path / "out" / LOCK_NAME).exists()


def test_a_second_run_is_refused_naming_the_running_one(tmp_path):
    with FolderLock(tmp_path):
        with pytest.raises(FolderLocked, match=rf"{tmp_path}: in use by a study \(pid {os.getpid()} on "
                                               rf"{socket.gethostname()}, started .*delete .*{LOCK_NAME}"):
            with FolderLock(tmp_path):
                pass
        assert (tmp_path / LOCK_NAME).exists()  # the refused run leaves the owner's lock alone


def test_a_live_process_holds_it(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        write_lock(tmp_path, sleeper.pid)
        with pytest.raises(FolderLocked, match=rf"pid {sleeper.pid}"):
            with FolderLock(tmp_path):
                pass
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_dead_owners_lock_is_taken_over_with_a_warning(tmp_path):
    pid = dead_pid()
    write_lock(tmp_path, pid)
    with pytest.warns(UserWarning, match=rf"taking over the lock of pid {pid} .* no longer running"):
        with FolderLock(tmp_path):
            assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (tmp_path / LOCK_NAME).exists()


def test_another_hosts_lock_is_never_taken(tmp_path):
    write_lock(tmp_path, dead_pid(), host="another-host.example")
    with pytest.raises(FolderLocked, match=r"on another-host\.example"):
        with FolderLock(tmp_path):
            pass


def test_an_error_inside_releases_it_and_a_lock_taken_over_is_not_removed(tmp_path):
    with pytest.raises(RuntimeError):
        with FolderLock(tmp_path):
            raise RuntimeError("the study failed")
    assert not (tmp_path / LOCK_NAME).exists()
    with FolderLock(tmp_path):  # someone removed ours and took it: theirs stays
        write_lock(tmp_path, 1, host="another-host.example")
    assert json.loads((tmp_path / LOCK_NAME).read_text())["host"] == "another-host.example"


def _try_lock(folder, barrier, results):
    barrier.wait()
    try:
        with FolderLock(folder):
            results.put("got it")
            barrier.wait()  # hold it until every process has tried
    except FolderLocked:
        results.put("refused")
        barrier.wait()


def test_of_processes_starting_together_exactly_one_gets_it(tmp_path):
    context = multiprocessing.get_context("fork")
    barrier, results = context.Barrier(4), context.Queue()
    processes = [context.Process(target=_try_lock, args=(tmp_path, barrier, results)) for _ in range(4)]
    for p in processes:
        p.start()
    for p in processes:
        p.join(30)
    outcomes = sorted(results.get(timeout=5) for _ in processes)
    assert outcomes == ["got it", "refused", "refused", "refused"]


def test_a_results_folder_at_a_url_is_locked_too():
    """A store's folder (fsspec's memory filesystem here, S3 in the remote study test): the owner
    recorded, a second run refused naming the first, a dead owner's lock taken over, the lock
    removed on exit."""
    pytest.importorskip("upath")
    import fsspec

    fs = fsspec.filesystem("memory")
    url = "memory://locks/out"
    with FolderLock(url):
        owner = json.loads(fs.cat(f"/locks/out/{LOCK_NAME}"))
        assert owner["pid"] == os.getpid()
        with pytest.raises(FolderLocked, match=rf"memory://locks/out: in use by a study \(pid {os.getpid()} "):
            with FolderLock(url):
                pass
    assert not fs.exists(f"/locks/out/{LOCK_NAME}")
    fs.pipe(f"/locks/out/{LOCK_NAME}", json.dumps({"pid": dead_pid(), "host": socket.gethostname(),
                                                     "purpose": "a study", "started": "then"}).encode())
    with pytest.warns(UserWarning, match="taking over the lock"):
        with FolderLock(url):
            assert json.loads(fs.cat(f"/locks/out/{LOCK_NAME}"))["pid"] == os.getpid()
    assert not fs.exists(f"/locks/out/{LOCK_NAME}")
