"""What a study run reads back: a participant's inputs (rig, model, mapped keypoints), the cached
results of each method, and the ground truth of synthetic studies."""

from __future__ import annotations

import hashlib
import io
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Container, Literal, get_args

import numpy as np

from drakehand.base.locations import content_key, folder_content_keys, is_url, location
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import keypoint_placement, keypoint_sources, read_participant
from drakehand.io.remote_folders import copy_from_store
from drakehand.io.results_files import read_reconstruction_json
from drakehand.model import ArmHandModel, load_model
from drakehand.study.manifest import RecordingEntry, StudyManifest

Method = Literal["two_stage", "end_to_end"]
METHODS = get_args(Method)


def load_inputs(manifest: StudyManifest, participant: str, failures: list,
                only: Container[str] | None = None, min_confidence: float | None = None,
                people: dict | None = None) -> tuple:
    """(rig, model, {recording: Keypoints2D}) of a participant (``only``: of these recordings alone,
    none for an empty tuple); recordings that cannot be read, or that no method can use at
    ``min_confidence`` (``Keypoints2D.check_usable``; the highest threshold a method reads at), are
    left out and appended to ``failures`` with the reason; ``people``, where given, receives how
    each recording's participant was chosen ({recording: drakehand.association.Association}).
    Inputs at URLs are copied into a temporary folder first (``staged_inputs``)."""
    people = {} if people is None else people
    if _has_urls(manifest, participant):
        with tempfile.TemporaryDirectory(prefix="drakehand-inputs-") as folder:
            staged = staged_inputs(manifest, participant, Path(folder), only, failures)
            return _read_inputs(staged, participant, failures, only, min_confidence, people)
    return _read_inputs(manifest, participant, failures, only, min_confidence, people)


def participant_model(manifest: StudyManifest, participant: str) -> ArmHandModel:
    """The model a participant's recordings are fitted with: the manifest's side, its markers where
    the recordings' keypoint maps put their detectors' points (``keypoint_placement``)."""
    sources = [e.keypoints for e in manifest.recordings_of(participant)]
    return load_model(manifest.side, placement=keypoint_placement(sources, manifest.keypoint_map))


def _read_inputs(manifest: StudyManifest, participant: str, failures: list, only: Container[str] | None,
                 min_confidence: float | None, people: dict) -> tuple:
    model = participant_model(manifest, participant)
    entries = manifest.recordings_of(participant)
    calibrations = {e.calibration for e in entries}
    if len(calibrations) != 1:
        raise ValueError(f"participant {participant}: recordings use different calibrations "
                         f"{sorted(map(str, calibrations))}; a session needs one rig")
    rig = read_calibration(next(iter(calibrations)), unit=manifest.unit, force_unit=manifest.force_unit)
    recordings = {}
    unreadable = {f["recording"] for f in failures}  # e.g. not copied from its store
    for e in entries:
        if (only is not None and e.name not in only) or e.name in unreadable:
            continue
        try:
            keypoints, people[e.name] = read_participant(model, rig, e.keypoints, fps=manifest.fps,
                                                         keypoint_map=manifest.keypoint_map, align=manifest.align,
                                                         camera_names=manifest.camera_names, person=e.person)
            if min_confidence is not None:
                keypoints.check_usable(rig, min_confidence, e.name)
            recordings[e.name] = keypoints
        except ValueError as error:
            failures.append({"recording": e.name, "stage": "read", "reason": str(error)})
    return rig, model, recordings


def result_path(out: str | Path, participant: str, method: str) -> Path:
    """Where a participant's result of one method is saved."""
    return Path(out) / participant / method / "reconstruction.json"


def result_key(out: str, participant: str, method: str) -> str:
    """What identifies the content of a saved result in a results folder at a path or URL, read
    without downloading it (``drakehand.base.locations.content_key``), as hex."""
    return content_key(location(f"{str(out).rstrip('/')}/{participant}/{method}/reconstruction.json")).hex()


def output_keys(out: str, participant: str, method: str) -> dict[str, str]:
    """The content key (hex) of every file in a participant's folder of one method's outputs
    (angles, markers, models, reconstruction.json), at a path or URL, by name relative to it
    (``drakehand.base.locations.folder_content_keys``): what a run that reuses them compares."""
    folder = location(f"{str(out).rstrip('/')}/{participant}/{method}")
    if not folder.is_dir():
        return {}
    return {name: key.hex() for name, key in folder_content_keys(folder).items()}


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
        return read_arrays(entry.truth)
    except (OSError, ValueError, EOFError) as error:
        raise ValueError(f"{entry.truth}: not a readable ground-truth .npz ({error})") from None


def read_arrays(place) -> dict:
    """Every array of an .npz file at a path or URL (pickles refused)."""
    source = io.BytesIO(location(place).read_bytes()) if is_url(place) else place
    with np.load(source, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def staged_inputs(manifest: StudyManifest, participant: str, folder: Path,
                  only: Container[str] | None = None, failures: list | None = None) -> StudyManifest:
    """The manifest with the participant's recordings read from local copies in ``folder`` of what
    is at URLs: their calibrations, keypoints (files, folders, parts and their map files; of the
    recordings in ``only`` alone where given) and the study's keypoint map file. Other paths are
    left as they are. A recording whose keypoints cannot be copied is appended to ``failures``
    with the reason, as an unreadable local one, and not read (raised without ``failures``)."""
    copies: dict[str, Path] = {}

    def local(place):
        if not is_url(place):
            return place
        key = str(place)
        if key not in copies:
            copies[key] = _download(location(key), folder / hashlib.sha256(key.encode()).hexdigest()[:12])
        return copies[key]

    def keypoints(spec):
        parts = keypoint_sources(spec)
        if len(parts) == 1 and parts[0][1] is None and str(parts[0][0]) == str(location(str(spec))):
            return local(spec)
        return "+".join(f"{local(path)}@{local(name) if name and name.endswith('.toml') else name}" if name
                        else str(local(path)) for path, name in parts)

    entries = []
    for e in manifest.recordings:
        if e.participant == participant:
            try:
                e = replace(e, keypoints=keypoints(e.keypoints) if only is None or e.name in only else e.keypoints)
            except ValueError as error:
                if failures is None:
                    raise
                failures.append({"recording": e.name, "stage": "read", "reason": str(error)})
            e = replace(e, calibration=local(e.calibration))
        entries.append(e)
    keypoint_map = manifest.keypoint_map
    if keypoint_map is not None and keypoint_map.endswith(".toml"):
        keypoint_map = str(local(keypoint_map))
    return replace(manifest, recordings=tuple(entries), keypoint_map=keypoint_map)


def _download(remote, target: Path) -> Path:
    """A file or a folder (every file under it) at a URL copied to ``target``/its name."""
    destination = target / remote.name
    try:
        copy_from_store(remote.fs, remote.path.rstrip("/"), destination)
    except OSError as error:
        raise ValueError(f"{remote}: cannot be copied from its store ({type(error).__name__}: {error})") from None
    return destination


def _has_urls(manifest: StudyManifest, participant: str) -> bool:
    places = [str(e.keypoints) for e in manifest.recordings_of(participant)]
    places += [str(e.calibration) for e in manifest.recordings_of(participant)] + [str(manifest.keypoint_map)]
    return any(is_url(part) for p in places for part in p.split("+"))
