"""What a study run reads back: a participant's inputs (rig, model, mapped keypoints), the cached
results of each method, and the ground truth of synthetic studies."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_recording
from drakehand.io.results_files import read_reconstruction_json
from drakehand.model import load_model
from drakehand.study.manifest import RecordingEntry, StudyManifest

METHODS = ("two_stage", "end_to_end")


def load_inputs(manifest: StudyManifest, participant: str, failures: list) -> tuple:
    """(rig, model, {recording: Keypoints2D}) of a participant; unreadable recordings are left out
    and appended to ``failures`` with the reason."""
    model = load_model(manifest.side)
    entries = manifest.recordings_of(participant)
    calibrations = {e.calibration for e in entries}
    if len(calibrations) != 1:
        raise ValueError(f"participant {participant}: recordings use different calibrations "
                         f"{sorted(map(str, calibrations))}; a session needs one rig")
    rig = read_calibration(next(iter(calibrations)), unit=manifest.unit)
    recordings = {}
    for e in entries:
        try:
            recordings[e.name] = read_recording(model, rig, e.keypoints, fps=manifest.fps,
                                                keypoint_map=manifest.keypoint_map)
        except ValueError as error:
            failures.append({"recording": e.name, "stage": "read", "reason": str(error)})
    return rig, model, recordings


def load_results(manifest: StudyManifest, out: str | Path) -> dict:
    """{method: {participant: Reconstruction}} of every cached result."""
    out = Path(out)
    results = {m: {} for m in METHODS}
    for participant in manifest.participants:
        for m in METHODS:
            path = out / participant / m / "reconstruction.json"
            if path.exists():
                results[m][participant] = read_reconstruction_json(path)
    return results


def load_truth(entry: RecordingEntry) -> dict | None:
    if entry.truth is None or not entry.truth.exists():
        return None
    with np.load(entry.truth, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}
