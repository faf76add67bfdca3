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
from pathlib import Path

from drakehand.io.atomic_files import atomic_write_text, check_writable_folder
from drakehand.io.results_files import results_salt
from drakehand.result import SEVERITY_NAMES
from drakehand.study.engines import TASKS, check_engine, run_tasks
from drakehand.study.inputs import METHODS, load_result
from drakehand.study.manifest import StudyManifest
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

    Raises:
        ValueError: for a bad manifest, engine or output folder that cannot be written (before any fit).
        ImportError: for engine "dask" without dask.distributed (before any fit).
    """
    manifest = StudyManifest.from_toml(manifest_path)
    load_methods_config(manifest.methods)  # a bad options file is bad input, refused before any fit
    check_engine(engine, jobs, scheduler)
    out = check_writable_folder(out)
    status_path = out / "status.json"
    status = _read_status(status_path)
    status["manifest"] = str(manifest.path)
    status["participants"] = {p: v for p, v in status["participants"].items() if p in manifest.participants}
    todo = {}
    for participant in manifest.participants:
        digest = manifest.digest(participant, salt=results_salt())
        previous = status["participants"].get(participant, {})
        reusable = previous.get("digest") == digest and not previous.get("failures") and all(
            previous.get(m, {}).get("state") == "done" and load_result(manifest, out, participant, m)[0]
            is not None for m in METHODS)
        if not reusable:
            todo[participant] = digest
    bar = _progress(len(todo) * len(TASKS), progress, "participants x tasks")
    for participant, digest in todo.items():  # nothing of an earlier run's counts until it runs again
        status["participants"][participant] = {"digest": digest, "failures": []}
        for task in TASKS:
            status["participants"][participant][task] = {"state": "pending"}

    def on_done(participant: str, task: str, record: dict) -> None:
        info = status["participants"][participant]
        info["failures"] = record.pop("failures", info["failures"])
        info[task] = record
        _write_status(status_path, status)
        bar.update(1)

    if todo:
        _write_status(status_path, status)
        run_tasks(str(manifest.path), str(out), list(todo), engine=engine, jobs=jobs, scheduler=scheduler,
                  on_done=on_done)
    bar.close()
    status["engine"] = {"name": engine, "jobs": jobs, "scheduler": scheduler}
    status["severity"] = _study_severity(status)
    if report:
        from drakehand.study.report import build_report
        status["report"] = str(build_report(manifest, out, status=status))
    _write_status(status_path, status)
    return status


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
