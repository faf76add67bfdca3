"""The study runner: both methods on every recording of a study manifest, cached, resumable,
in parallel processes, continuing past failures; then metrics, statistics, figures and a report.

The manifest format: :mod:`drakehand.study.manifest`. Results folder:
``<out>/<participant>/<method>/`` (angles .csv/.mot, markers .trc, reconstruction.json),
``<out>/status.json`` (what ran, what failed and why), ``<out>/tables/``, ``<out>/stats/``,
``<out>/figures/``, ``<out>/report.html``.
"""

from __future__ import annotations

import json
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from drakehand.io.atomic_files import atomic_write_text, check_writable_folder
from drakehand.io.results_files import SCHEMA
from drakehand.result import SEVERITY_NAMES
from drakehand.study.inputs import METHODS, load_inputs, load_result, result_path
from drakehand.study.manifest import StudyManifest
from drakehand.study.methods_config import load_methods_config


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("drakehand")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "source"


# -------------------------------------------------------------------------------------------------
def run_study(manifest_path: str | Path, out: str | Path, *, jobs: int = 1, progress: bool = True,
              report: bool = True) -> dict:
    """Run both methods on every participant (cached, resumable), then the report.

    A participant's saved results are reused when the content of every input they depend on is
    unchanged (``StudyManifest.digest``) and each result file is complete and of this manifest;
    otherwise the participant runs again. Failures are recorded with their reason and never
    reused: a failed participant runs again next time.

    Returns the status document also written to ``<out>/status.json``; its "severity" ("ok",
    "warning", "failure") is the worst of every recording, read failure and method failure.

    Raises:
        ValueError: for a bad manifest or an output folder that cannot be written (before any fit).
    """
    manifest = StudyManifest.from_toml(manifest_path)
    load_methods_config(manifest.methods)  # a bad options file is bad input, refused before any fit
    out = check_writable_folder(out)
    status_path = out / "status.json"
    status = _read_status(status_path)
    status["manifest"] = str(manifest.path)
    status["participants"] = {p: v for p, v in status["participants"].items() if p in manifest.participants}
    todo = []
    for participant in manifest.participants:
        digest = manifest.digest(participant, salt=_SALT)
        previous = status["participants"].get(participant, {})
        reusable = previous.get("digest") == digest and not previous.get("failures") and all(
            previous.get(m, {}).get("state") == "done" and load_result(manifest, out, participant, m)[0]
            is not None for m in METHODS)
        if not reusable:
            todo.append((participant, digest))
    bar = _progress(len(todo) * len(METHODS), progress, "participants x methods")
    if todo:
        if jobs > 1:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {pool.submit(_run_participant, str(manifest.path), p, str(out)): (p, d)
                           for p, d in todo}
                for future in as_completed(futures):
                    p, d = futures[future]
                    status["participants"][p] = {"digest": d, **future.result()}
                    _write_status(status_path, status)
                    bar.update(len(METHODS))
        else:
            for p, d in todo:
                status["participants"][p] = {"digest": d, **_run_participant(str(manifest.path), p, str(out))}
                _write_status(status_path, status)
                bar.update(len(METHODS))
    bar.close()
    status["severity"] = _study_severity(status)
    if report:
        from drakehand.study.report import build_report
        status["report"] = str(build_report(manifest, out, status=status))
    _write_status(status_path, status)
    return status


# Results depend on the package too: a new version or result schema re-runs every participant.
_SALT = f"{_package_version()}:{SCHEMA}"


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


def _run_participant(manifest_path: str, participant: str, out: str) -> dict:
    """Both methods for one participant (run in a worker process). Never raises: failures are
    returned with their reason."""
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.io.results_files import write_reconstruction_outputs
    from drakehand.two_stage import fit_two_stage

    manifest = StudyManifest.from_toml(manifest_path)
    result: dict = {"failures": []}
    for m in METHODS:  # a result of an earlier run is never mistaken for this one's
        result_path(out, participant, m).unlink(missing_ok=True)
    try:
        rig, model, recordings = load_inputs(manifest, participant, result["failures"])
        methods = load_methods_config(manifest.methods)
    except (ValueError, OSError) as error:
        for m in METHODS:
            result[m] = {"state": "failed", "reason": str(error)}
        return result
    if not recordings:
        for m in METHODS:
            result[m] = {"state": "failed", "reason": "no readable recording"}
        return result
    two_stage = None
    for method in METHODS:
        start = time.perf_counter()
        try:
            if method == "two_stage":
                reconstruction = fit_two_stage(model, rig, recordings, methods.two_stage,
                                               participant=participant, health=methods.health)
                two_stage = reconstruction
            else:
                reconstruction = fit_end_to_end(model, rig, recordings, methods.end_to_end,
                                                participant=participant, initial=two_stage,
                                                two_stage_config=methods.two_stage, health=methods.health)
            write_reconstruction_outputs(model, reconstruction, Path(out) / participant)
            result[method] = {"state": "done", "seconds": time.perf_counter() - start,
                              "severity": reconstruction.severity,
                              "recordings": {f.name: f.status for f in reconstruction.recordings}}
        except Exception as error:  # noqa: BLE001 - a study run continues past any failure
            result[method] = {"state": "failed", "reason": f"{type(error).__name__}: {error}",
                              "traceback": traceback.format_exc(limit=5)}
            result_path(out, participant, method).unlink(missing_ok=True)
    return result
