"""The study's tasks: one method on one participant's session, or its metric tables, by path, in
any process.

A task reads the manifest and the inputs from their paths, writes its outputs under
``<out>/<participant>/<method>/`` (atomically: a task killed mid-way leaves the previous file or
none, never half of one) and returns a JSON-able record of what happened. It never raises: a
failure is returned with its reason, so an engine that runs it (``drakehand.study.engines``) only
has to deliver the record. The end-to-end task starts from the participant's two-stage result on
disk, which the two-stage task writes first; the tables task reads both results
(``drakehand.study.participant_tables``): the same graph, and the same numbers, on every engine.
"""

from __future__ import annotations

import os
import resource
import socket
import time
import traceback
from pathlib import Path

from drakehand.base.locations import is_url
from drakehand.base.options import check_choice
from drakehand.io.remote_folders import mirrored
from drakehand.study.inputs import (
    METHODS,
    Method,
    load_inputs,
    load_result,
    output_keys,
    participant_model,
    result_key,
    result_path,
)
from drakehand.study.manifest import StudyManifest
from drakehand.study.methods_config import load_methods_config


def prepare_recording_task(manifest_path: str, participant: str, recording: str):
    """The two-stage method's first stage for one recording (triangulation, filtering:
    ``drakehand.two_stage.pipeline.prepare_recording``), to run beside the participant's other
    recordings; None where it cannot (the two-stage task then prepares the recording itself and
    reports what went wrong)."""
    from drakehand.two_stage.pipeline import prepare_recording

    try:
        manifest = StudyManifest.from_toml(manifest_path)
        rig, model, recordings = load_inputs(manifest, participant, [], only=(recording,))
        if recording not in recordings:
            return None
        return prepare_recording(model, rig, recordings[recording], load_methods_config(manifest.methods).two_stage)
    except Exception:  # noqa: BLE001 - the two-stage task does it again, and says why it fails
        return None


def scale_participant_task(manifest_path: str, prepared: dict):
    """The participant's scaling (``drakehand.two_stage.pipeline.scale_participant``) from every
    one of its recordings prepared apart (``prepared``: name -> ``prepare_recording_task``'s
    result, in the manifest's order); None where one is missing or it fails (the two-stage task
    then does it itself)."""
    from drakehand.two_stage.pipeline import scale_participant

    try:
        if not prepared or any(r is None for r in prepared.values()):
            return None
        manifest = StudyManifest.from_toml(manifest_path)
        participant = next(e.participant for e in manifest.recordings if e.name in prepared)
        return scale_participant(participant_model(manifest, participant), prepared,
                                 load_methods_config(manifest.methods).two_stage)
    except Exception:  # noqa: BLE001 - the two-stage task does it again, and says why it fails
        return None


def solve_recording_task(manifest_path: str, participant: str, recording: str, prepared, scaling):
    """One recording's inverse kinematics at the participant's scaling
    (``drakehand.two_stage.pipeline.solve_recording``), beside the participant's other recordings;
    None where its inputs are missing or it fails (the two-stage task then does it itself)."""
    from drakehand.two_stage.pipeline import solve_recording

    try:
        if prepared is None or scaling is None:
            return None
        manifest = StudyManifest.from_toml(manifest_path)
        rig, model, _ = load_inputs(manifest, participant, [], only=())
        methods = load_methods_config(manifest.methods)
        return solve_recording(model, rig, recording, prepared, scaling, methods.two_stage, methods.health)
    except Exception:  # noqa: BLE001 - the two-stage task does it again, and says why it fails
        return None


def run_method(manifest_path: str, participant: str, method: str, out: str, after: object = None,
               prepared: dict | None = None, scaling: object = None, solved: dict | None = None) -> dict:
    """``method`` ("two_stage" or "end_to_end") on ``participant``: a record with "state" ("done"
    or "failed"), "seconds", "peak_memory_mb" (the process's peak resident memory during the task),
    "host", the recordings' statuses and, from the two-stage task, "failures" (recordings that could
    not be read). ``after``: ignored; an engine passes the upstream task's record to order tasks.
    ``prepared``, ``scaling``, ``solved``: for the two-stage task, the steps done by the tasks above
    (recording name -> ``prepare_recording_task``'s result; ``scale_participant_task``'s; name ->
    ``solve_recording_task``'s); what is None or missing the task does itself. A done record has
    "outputs": the content key of every file the method's folder holds (``output_keys``), which
    the runner compares before it reuses them."""
    start = time.perf_counter()
    _reset_peak_memory()
    record = {"host": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        with mirrored(out, [participant]) as local_out:  # a results folder at a URL: worked on locally
            try:
                record.update(_run(manifest_path, participant, method, str(local_out), prepared or {}, scaling,
                                   solved or {}))
            except Exception as error:  # noqa: BLE001 - a study run continues past any failure
                record.update(state="failed", reason=f"{type(error).__name__}: {error}",
                              traceback=traceback.format_exc(limit=5))
                result_path(local_out, participant, method).unlink(missing_ok=True)
    except Exception as error:  # noqa: BLE001 - the results folder's store could not be read or written
        record.update(state="failed", reason=f"results at {out}: {type(error).__name__}: {error}",
                      traceback=traceback.format_exc(limit=5))
    if record.get("state") == "done":  # what the runner checks before reusing it
        record["outputs"] = output_keys(out, participant, method)
        if is_url(out):
            record["result_key"] = result_key(out, participant, method)
    record["seconds"] = time.perf_counter() - start
    record["peak_memory_mb"] = _peak_memory_mb()
    return record


def tables_task(manifest_path: str, participant: str, out: str, after: object = None) -> dict:
    """The participant's metric tables from its saved results, saved beside them for the report: a
    record with "state", "seconds", "peak_memory_mb", "host" and "problems" (how many of what
    could not be used; the report lists them). ``after``: ignored, as in ``run_method``."""
    from drakehand.study.participant_tables import participant_tables

    start = time.perf_counter()
    _reset_peak_memory()
    record = {"host": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        with mirrored(out, [participant]) as local_out:
            _, problems = participant_tables(StudyManifest.from_toml(manifest_path), local_out, participant)
        record.update(state="done", problems=len(problems))
    except Exception as error:  # noqa: BLE001 - the report computes them again, and says why it fails
        record.update(state="failed", reason=f"{type(error).__name__}: {error}",
                      traceback=traceback.format_exc(limit=5))
    record["seconds"] = time.perf_counter() - start
    record["peak_memory_mb"] = _peak_memory_mb()
    return record


def _run(manifest_path: str, participant: str, method: str, out: str, prepared: dict, scaling,
         solved: dict) -> dict:
    from drakehand.association import with_people
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.io.results_files import write_reconstruction_outputs
    from drakehand.two_stage import fit_two_stage

    check_choice("method", method, Method)
    manifest = StudyManifest.from_toml(manifest_path)
    # a result of an earlier run is never mistaken for this one's: the two-stage task, which runs
    # first, clears both
    for m in (METHODS if method == "two_stage" else (method,)):
        result_path(out, participant, m).unlink(missing_ok=True)
    failures: list = []
    names = [e.name for e in manifest.recordings_of(participant)]
    # every recording prepared apart (so readable): their screened keypoints stand for the files
    all_prepared = method == "two_stage" and all(prepared.get(n) is not None for n in names)
    try:
        methods = load_methods_config(manifest.methods)
        usable_at = max(methods.two_stage.triangulation.min_confidence, methods.end_to_end.min_confidence)
        people: dict = {}  # how each recording's participant was chosen (not of recordings prepared apart)
        rig, model, recordings = load_inputs(manifest, participant, failures, only=() if all_prepared else None,
                                             min_confidence=usable_at, people=people)
        if all_prepared:
            recordings = {n: prepared[n].keypoints for n in names}
    except (ValueError, OSError) as error:
        return {"state": "failed", "reason": str(error), "failures": failures}
    if not recordings:
        return {"state": "failed", "reason": "no readable recording", "failures": failures}
    if method == "two_stage":
        ready = {k: v for k, v in prepared.items() if v is not None and k in recordings}
        # the scaling done apart is of every recording prepared apart: used only if that is all of them
        scaling = scaling if scaling is not None and set(ready) == set(recordings) else None
        solved = {k: v for k, v in solved.items() if v is not None and k in recordings} if scaling else {}
        reconstruction = fit_two_stage(model, rig, recordings, methods.two_stage, participant=participant,
                                       health=methods.health, prepared=ready, scaling=scaling, solved=solved)
    else:
        initial, _ = load_result(manifest, out, participant, "two_stage")  # None: the fit starts its own
        reconstruction = fit_end_to_end(model, rig, recordings, methods.end_to_end, participant=participant,
                                        initial=initial, two_stage_config=methods.two_stage,
                                        health=methods.health)
    reconstruction = with_people(reconstruction, people)
    write_reconstruction_outputs(model, reconstruction, Path(out) / participant)
    record = {"state": "done", "severity": reconstruction.severity,
              "recordings": {f.name: f.status for f in reconstruction.recordings}}
    if method == "two_stage":
        record["failures"] = failures
        record["recordings_prepared_apart"] = len(ready)  # on a cluster: triangulated beside the others
        record["scaled_apart"] = scaling is not None
        record["recordings_solved_apart"] = len(solved)  # and their inverse kinematics
    return record


def _reset_peak_memory() -> None:
    """Start the process's peak resident memory anew (Linux: /proc/self/clear_refs, 5), so that a
    worker that runs many tasks reports each task's own peak."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:  # not Linux, or not allowed: the peak is the process's since it started
        pass


def _peak_memory_mb() -> float:
    """The process's peak resident memory (MB): VmHWM where Linux has it, else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
