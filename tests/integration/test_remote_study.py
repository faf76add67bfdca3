"""A study whose manifest, inputs and results are in an S3 bucket (a moto server on localhost): the
same results as from local folders, on the local engine and on a dask cluster whose workers reach
the bucket themselves; a second run reuses what is in the bucket."""

import os
import socket

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.io.results_files import read_reconstruction_json
from drakehand.study.runner import run_study
from drakehand.synthetic.files import write_synthetic_study

moto_server = pytest.importorskip("moto.server")
s3fs = pytest.importorskip("s3fs")
pytest.importorskip("upath")
METHODS = ("two_stage", "end_to_end")


@pytest.fixture(scope="module")
def bucket():
    """A bucket on an S3 server of this machine, reached through the AWS_* variables as any S3 (the
    dask workers inherit them)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    names = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")
    saved = {k: os.environ.get(k) for k in names}
    os.environ.update(dict(zip(names, ("test", "test", "us-east-1", f"http://127.0.0.1:{port}"))))
    s3fs.S3FileSystem.clear_instance_cache()
    fs = s3fs.S3FileSystem()
    fs.mkdir("study")
    yield fs
    server.stop()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def inputs(right_model, tmp_path_factory, bucket):
    study = syn.make_study(right_model, n_participants=2, tasks=("asl_b",), duration=2.0, seed=8)
    manifest = write_synthetic_study(study, tmp_path_factory.mktemp("remote") / "inputs")
    for path in manifest.parent.rglob("*"):
        if path.is_file():
            bucket.put_file(str(path), f"study/inputs/{path.relative_to(manifest.parent).as_posix()}")
    return manifest


@pytest.fixture(scope="module")
def local_run(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    return out, run_study(inputs, out, jobs=1, progress=False, report=False)


def assert_same_results(local, bucket, prefix, tmp_path):
    for p in ("P01", "P02"):
        for m in METHODS:
            copy = tmp_path / prefix / p / m / "reconstruction.json"
            copy.parent.mkdir(parents=True, exist_ok=True)
            bucket.get_file(f"study/{prefix}/{p}/{m}/reconstruction.json", str(copy))
            x, y = read_reconstruction_json(local / p / m / "reconstruction.json"), read_reconstruction_json(copy)
            np.testing.assert_array_equal(x.scales, y.scales)
            for r, s in zip(x.recordings, y.recordings, strict=True):
                np.testing.assert_array_equal(r.coordinates, s.coordinates)
                np.testing.assert_array_equal(r.coordinate_sd, s.coordinate_sd)


def test_a_study_in_a_bucket_gives_the_local_results_and_a_second_run_reuses_them(bucket, inputs, local_run,
                                                                                    tmp_path, monkeypatch):
    local, _ = local_run
    status = run_study("s3://study/inputs/manifest.toml", "s3://study/results", jobs=1, progress=False)
    for p in ("P01", "P02"):
        assert [status["participants"][p][t]["state"] for t in (*METHODS, "tables")] == ["done"] * 3
    assert status["report"] == "s3://study/results/report.html"
    assert bucket.cat_file("study/results/report.html").startswith(b"<!doctype html>")
    for name in ("P01/two_stage/P01_asl_b_1.mot", "P01/tables.json", "tables/pck.csv", "status.json"):
        assert bucket.isfile(f"study/results/{name}"), name
    assert not [k for k in bucket.find("study/results") if ".drakehand-write-test" in k or ".tmp" in k]
    assert_same_results(local, bucket, "results", tmp_path)

    from drakehand.study import engines
    calls = []
    monkeypatch.setattr(engines, "run_method", lambda *a: calls.append(a[1:3]) or {"state": "failed"})
    again = run_study("s3://study/inputs/manifest.toml", "s3://study/results", jobs=1, progress=False, report=False)
    assert calls == [] and again["severity"] == status["severity"]  # everything in the bucket reused
    bucket.pipe_file("study/inputs/keypoints/P02_asl_b_1/cam_1.json",
                     bucket.cat_file("study/inputs/keypoints/P02_asl_b_1/cam_1.json") + b"\n")
    bucket.pipe_file("study/results/P01/end_to_end/reconstruction.json", b"{}")
    run_study("s3://study/inputs/manifest.toml", "s3://study/results", jobs=1, progress=False, report=False)
    # a result replaced in the bucket, an input edited there: those participants run again
    assert calls == [("P01", "two_stage"), ("P01", "end_to_end"), ("P02", "two_stage"), ("P02", "end_to_end")]


def test_dask_workers_read_and_write_the_bucket_themselves(bucket, inputs, local_run, tmp_path):
    pytest.importorskip("distributed")
    local, _ = local_run
    status = run_study("s3://study/inputs/manifest.toml", "s3://study/results-dask", jobs=3, engine="dask",
                       progress=False, report=False)
    for p in ("P01", "P02"):
        record = status["participants"][p]["two_stage"]
        assert record["state"] == "done", record
        assert record["recordings_solved_apart"] == 1  # the steps apart too
        assert status["participants"][p]["tables"]["state"] == "done"
    assert_same_results(local, bucket, "results-dask", tmp_path)


def test_a_missing_input_in_the_bucket_is_named_and_the_rest_run(bucket, inputs, tmp_path):
    for key in bucket.find("study/inputs"):
        bucket.copy(key, key.replace("study/inputs/", "study/broken/"))
    bucket.rm("study/broken/keypoints/P01_asl_b_1", recursive=True)
    status = run_study("s3://study/broken/manifest.toml", "s3://study/broken-results", jobs=1, progress=False,
                       report=False)
    failure, = status["participants"]["P01"]["failures"]  # as an unreadable recording of a local folder
    assert failure["recording"] == "P01_asl_b_1" and "s3://study/broken/keypoints/P01_asl_b_1" in failure["reason"]
    assert status["participants"]["P01"]["two_stage"]["reason"] == "no readable recording"
    assert status["participants"]["P02"]["end_to_end"]["state"] == "done"


def test_a_second_run_on_a_bucket_folder_is_refused_naming_the_first(bucket, inputs):
    """The lock is created in the bucket with S3's exclusive create: a second taker is refused, and
    a study run while another holds the folder does nothing there."""
    from drakehand.base.folder_lock import FolderLock, FolderLocked

    with FolderLock("s3://study/locked", purpose="drakehand study run"):
        assert bucket.isfile("study/locked/.drakehand.lock")
        with pytest.raises(FolderLocked, match=r"s3://study/locked: in use by drakehand study run \(pid "):
            with FolderLock("s3://study/locked"):
                pass
        with pytest.raises(ValueError, match="in use by drakehand study run"):
            run_study("s3://study/inputs/manifest.toml", "s3://study/locked", jobs=1, progress=False)
        assert bucket.find("study/locked") == ["study/locked/.drakehand.lock"]
    assert not bucket.exists("study/locked/.drakehand.lock")
