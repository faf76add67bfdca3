"""The study runner: both methods on every recording of a study manifest, cached, resumable,
in parallel (processes, or a dask cluster: ``drakehand.study.engines``), continuing past failures;
then metrics, statistics, figures and a report.

The manifest format: :mod:`drakehand.study.manifest`. Results folder:
``<out>/<participant>/<method>/`` (angles .csv/.mot, markers .trc, reconstruction.json),
``<out>/<participant>/tables.json`` (its metric tables), ``<out>/status.json`` (what ran, what
failed and why), ``<out>/tables/``, ``<out>/stats/``, ``<out>/figures/``, ``<out>/report.html``.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from drakehand.base.atomic_files import atomic_write_text
from drakehand.base.folder_lock import FolderLock
from drakehand.base.locations import check_output_apart, is_url
from drakehand.io.remote_folders import check_writable, mirror
from drakehand.io.results_files import results_salt
from drakehand.result import SEVERITY_NAMES
from drakehand.study.engines import TASKS, check_engine, run_tasks
from drakehand.study.inputs import METHODS, load_result, output_keys, result_key
from drakehand.study.manifest import STUDY_OUTPUTS, StudyManifest
from drakehand.study.methods_config import load_methods_config


# -------------------------------------------------------------------------------------------------
def run_study(manifest_path: str | Path, out: str | Path, *, jobs: int = 1, progress: bool = True,
              report: bool = True, engine: str = "local", scheduler: str | None = None) -> dict:
    """Run both methods and the metric tables on every participant (cached, resumable), then the
    report.

    A participant's saved results are reused when the content of every input they depend on is
    unchanged (``StudyManifest.digest``) and each result file is complete and of this manifest;
    otherwise the participant runs again. Failures are recorded with their reason and never
    reused: a failed participant runs again next time. ``engine``, ``jobs``, ``scheduler``: where
    the tasks run (``drakehand.study.engines``); each task's time, peak memory and host are in
    the status. A failed tables task does not count in the severity: the report computes the
    tables again (and lists what it cannot use).

    Returns the status document also written to ``<out>/status.json``; its "severity" ("ok",
    "warning", "failure") is the worst of every recording, read failure and method failure.

    ``manifest_path``, ``out`` and the manifest's paths may be URLs (``drakehand.base.locations``):
    every task copies in what it reads and writes back what it changed
    (``drakehand.io.remote_folders``), on any engine.

    Raises:
        ValueError: for a bad manifest, engine or output folder that cannot be written, or a local
            output folder another live run holds (``drakehand.base.folder_lock``; before any fit).
        ValueError: for engine "dask" without dask.distributed (before any fit), naming the extra.
        StudyFailed: for an error once the tasks began (the report could not be written, ...).
    """
    manifest = StudyManifest.from_toml(manifest_path)
    load_methods_config(manifest.methods)  # a bad options file is bad input, refused before any fit
    check_engine(engine, jobs, scheduler)
    check_output_apart(out, manifest.inputs(), (*manifest.participants, *STUDY_OUTPUTS), option="out")
    out = check_writable(out)
    if is_url(str(out)):  # the study's status and results read and written through a local mirror
        with FolderLock(str(out), purpose="drakehand study run"), mirror(str(out), ["status.json"]) as local, \
                _failures_after_work():
            return _run_study(manifest, str(out), local.path, lambda: local.push(["status.json"]), jobs=jobs,
                              progress=progress, report=report, engine=engine, scheduler=scheduler)
    with FolderLock(out, purpose="drakehand study run"), _failures_after_work():  # one run per folder at a time
        return _run_study(manifest, str(out), Path(out), lambda: None, jobs=jobs, progress=progress, report=report,
                          engine=engine, scheduler=scheduler)


class StudyFailed(RuntimeError):
    """An error once the study's tasks began (not a bad input: work was done)."""


@contextmanager
def _failures_after_work():
    """A ValueError or OSError once the checks passed is a ``StudyFailed`` naming it."""
    try:
        yield
    except (ValueError, OSError) as error:
        raise StudyFailed(f"{type(error).__name__}: {error}") from error


def _run_study(manifest: StudyManifest, out: str, local_out: Path, publish_status: Callable[[], None], *,
               jobs: int, progress: bool, report: bool, engine: str, scheduler: str | None) -> dict:
    """``run_study`` with the results folder ``out`` (a path or URL) read and written at
    ``local_out`` (the same folder, or a mirror of it whose status ``publish_status`` writes back)."""
    status_path = local_out / "status.json"
    status = _read_status(status_path)
    status["manifest"] = str(manifest.path)
    status["participants"] = {p: v for p, v in status["participants"].items() if p in manifest.participants}
    todo = {}
    for participant in manifest.participants:
        digest = manifest.digest(participant, salt=results_salt())
        previous = status["participants"].get(participant, {})
        reusable = previous.get("digest") == digest and not previous.get("failures") and all(
            previous.get(m, {}).get("state") == "done" and _result_intact(manifest, out, local_out, participant, m,
                                                                           previous[m]) for m in METHODS)
        if not reusable:
            todo[participant] = digest
    bar = _progress(len(todo) * len(TASKS), progress, "participants x tasks")
    for participant, digest in todo.items():  # nothing of an earlier run's counts until it runs again
        status["participants"][participant] = {"digest": digest, "failures": []}
        for task in TASKS:
            status["participants"][participant][task] = {"state": "pending"}

    def write_status() -> None:
        _write_status(status_path, status)
        publish_status()

    def on_done(participant: str, task: str, record: dict) -> None:
        info = status["participants"][participant]
        info["failures"] = record.pop("failures", info["failures"])
        info[task] = record
        write_status()
        bar.update(1)

    if todo:
        write_status()
        run_tasks(str(manifest.path), out, list(todo), engine=engine, jobs=jobs, scheduler=scheduler,
                  on_done=on_done)
    bar.close()
    status["engine"] = {"name": engine, "jobs": jobs, "scheduler": scheduler}
    status["severity"] = _study_severity(status)
    if report:
        from drakehand.study.report import build_report
        status["report"] = str(build_report(manifest, out, status=status))
    write_status()
    return status


def _result_intact(manifest: StudyManifest, out: str, local_out: Path, participant: str, method: str,
                   record: dict) -> bool:
    """A saved result is what its task wrote: every file of the method's folder (the angles,
    markers and models derived from the result, and the result) has the content its task recorded,
    and the result is read whole and checked against the manifest in a local folder; at a URL, the
    store's identifiers of the contents are compared (written whole and checked when they were
    written; nothing downloaded)."""
    if record.get("outputs") != output_keys(out, participant, method):
        return False
    if is_url(out):
        return record.get("result_key") == result_key(out, participant, method)
    return load_result(manifest, local_out, participant, method)[0] is not None


def _study_severity(status: dict) -> str:
    worst = 0
    for info in status["participants"].values():
        if info.get("failures"):
            worst = 2
        for m in METHODS:
            state = info.get(m, {})
            if state.get("state") != "done":
                worst = 2
            else:
                worst = max(worst, SEVERITY_NAMES.index(state.get("severity", "failure")))
    return SEVERITY_NAMES[worst]


def _read_status(path: Path) -> dict:
    """The previous run's status (a damaged file counts as none: everything is checked anyway)."""
    try:
        status = json.loads(path.read_text())
        if isinstance(status, dict) and isinstance(status.get("participants"), dict):
            return status
    except (OSError, ValueError):
        pass
    return {"participants": {}}


def _write_status(path: Path, status: dict) -> None:
    atomic_write_text(path, json.dumps(status, indent=1))


def _progress(total: int, enabled: bool, label: str):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: no bar
        enabled = False
    if not enabled:
        class _Silent:
            def update(self, n=1):
                pass

            def close(self):
                pass
        return _Silent()
    return tqdm(total=total, desc=label, unit="run")
