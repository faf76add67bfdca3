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

from drakehand.io.atomic_files import atomic_write_text
from drakehand.study.inputs import METHODS, load_inputs
from drakehand.study.manifest import StudyManifest


# -------------------------------------------------------------------------------------------------
def run_study(manifest_path: str | Path, out: str | Path, *, jobs: int = 1, progress: bool = True,
              report: bool = True) -> dict:
    """Run both methods on every participant (cached, resumable), then the report.

    Returns the status document also written to ``<out>/status.json``.
    """
    manifest = StudyManifest.from_toml(manifest_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    status_path = out / "status.json"
    status = json.loads(status_path.read_text()) if status_path.exists() else {"participants": {}}
    status["manifest"] = str(manifest.path)
    todo = []
    for participant in manifest.participants:
        digest = manifest.digest(participant)
        previous = status["participants"].get(participant, {})
        done = previous.get("digest") == digest and all(
            previous.get(m, {}).get("state") in ("done", "failed")
            and (out / participant / m / "reconstruction.json").exists() == (previous.get(m, {}).get("state") == "done")
            for m in METHODS)
        if not done:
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
    if report:
        from drakehand.study.report import build_report
        status["report"] = str(build_report(manifest, out))
    _write_status(status_path, status)
    return status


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
    from drakehand.study.methods_config import load_methods_config
    from drakehand.two_stage import fit_two_stage

    manifest = StudyManifest.from_toml(manifest_path)
    out = Path(out) / participant
    result: dict = {"failures": []}
    try:
        rig, model, recordings = load_inputs(manifest, participant, result["failures"])
        methods = load_methods_config(manifest.methods)
    except ValueError as error:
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
                                               participant=participant)
                two_stage = reconstruction
            else:
                reconstruction = fit_end_to_end(model, rig, recordings, methods.end_to_end,
                                                participant=participant, initial=two_stage,
                                                two_stage_config=methods.two_stage)
            write_reconstruction_outputs(model, reconstruction, out)
            result[method] = {"state": "done", "seconds": time.perf_counter() - start,
                              "converged": reconstruction.converged,
                              "not_converged": [f.name for f in reconstruction.recordings if not f.converged]}
        except Exception as error:  # noqa: BLE001 - a study run continues past any failure
            result[method] = {"state": "failed", "reason": f"{type(error).__name__}: {error}",
                              "traceback": traceback.format_exc(limit=5)}
            stale = out / method / "reconstruction.json"
            if stale.exists():
                stale.unlink()
    return result
