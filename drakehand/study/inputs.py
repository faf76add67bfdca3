"""What a study run reads back: a participant's inputs (rig, model, mapped keypoints), the cached
results of each method, and the ground truth of synthetic studies."""

from __future__ import annotations

from pathlib import Path
from typing import Container

import numpy as np

from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_recording
from drakehand.io.results_files import read_reconstruction_json
from drakehand.model import load_model
from drakehand.study.manifest import RecordingEntry, StudyManifest

METHODS = ("two_stage", "end_to_end")


def load_inputs(manifest: StudyManifest, participant: str, failures: list,
                only: Container[str] | None = None) -> tuple:
    """(rig, model, {recording: Keypoints2D}) of a participant (``only``: of these recordings alone,
    none for an empty tuple); unreadable recordings are left out and appended to ``failures`` with
    the reason."""
    model = load_model(manifest.side)
    entries = manifest.recordings_of(participant)
    calibrations = {e.calibration for e in entries}
    if len(calibrations) != 1:
        raise ValueError(f"participant {participant}: recordings use different calibrations "
                         f"{sorted(map(str, calibrations))}; a session needs one rig")
    rig = read_calibration(next(iter(calibrations)), unit=manifest.unit, force_unit=manifest.force_unit)
    recordings = {}
    for e in entries:
        if only is not None and e.name not in only:
            continue
        try:
            recordings[e.name] = read_recording(model, rig, e.keypoints, fps=manifest.fps,
                                                keypoint_map=manifest.keypoint_map, align=manifest.align,
                                                camera_names=manifest.camera_names)
        except ValueError as error:
            failures.append({"recording": e.name, "stage": "read", "reason": str(error)})
    return rig, model, recordings


def result_path(out: str | Path, participant: str, method: str) -> Path:
    """Where a participant's result of one method is saved."""
    return Path(out) / participant / method / "reconstruction.json"


def load_result(manifest: StudyManifest, out: str | Path, participant: str, method: str):
    """A saved result that is complete and belongs to this manifest, else None with the reason:
    (Reconstruction | None, reason)."""
    path = result_path(out, participant, method)
    if not path.exists():
        return None, "no result"
    try:
        result = read_reconstruction_json(path)
    except ValueError as error:
        return None, str(error)
    expected = {e.name for e in manifest.recordings_of(participant)}
    if result.method != method or result.participant != participant or result.side != manifest.side:
        return None, f"{path}: holds a {result.side} {result.method} result of '{result.participant}'"
    unknown = sorted({r.name for r in result.recordings} - expected)
    if unknown:
        return None, f"{path}: recordings {unknown} are not in the manifest"
    return result, ""


def load_truth(entry: RecordingEntry) -> dict | None:
    """The ground truth of a synthetic recording (None without one).

    Raises:
        ValueError: naming the file when it is not a readable .npz (pickles refused).
    """
    if entry.truth is None:
        return None
    try:
        with np.load(entry.truth, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"{entry.truth}: not a readable ground-truth .npz ({error})") from None
