"""The study runner: both methods on every recording of a study manifest, cached, resumable,
in parallel processes, continuing past failures; then metrics, statistics, figures and a report.

Manifest (TOML; paths relative to the manifest)::

    [study]
    name = "my study"
    side = "right"
    calibration = "calibration.toml"   # default for every recording
    unit = "mm"                        # of the calibration's translations
    fps = 30.0                         # for keypoint formats that carry none
    keypoint_map = "coco_wholebody133" # input convention -> model markers
    methods = "methods.toml"           # optional method options (drakehand.config)

    [[participants]]                   # optional: ground truth (synthetic studies)
    name = "P01"
    truth = "truth/P01.npz"            # scales, offsets

    [[recordings]]
    participant = "P01"
    name = "P01_asl_b_1"
    task = "asl_b"
    paradigm = "posture"               # or "object"
    keypoints = "keypoints/P01_asl_b_1"
    calibration = "..."                # optional override
    truth = "truth/P01_asl_b_1.npz"    # optional: coordinates, markers_W, posture_hold

Results folder: ``<out>/<participant>/<method>/`` (angles .csv/.mot, markers .trc,
reconstruction.json), ``<out>/status.json`` (what ran, what failed and why), ``<out>/tables/``,
``<out>/stats/``, ``<out>/figures/``, ``<out>/report.html``.
"""

from __future__ import annotations

import hashlib
import json
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drakehand.atomic_files import atomic_write_text
from drakehand.strict_toml import TableReader, load_toml

METHODS = ("two_stage", "end_to_end")


@dataclass(frozen=True)
class RecordingEntry:
    participant: str
    name: str
    task: str
    paradigm: str
    keypoints: Path
    calibration: Path
    truth: Path | None


@dataclass(frozen=True)
class StudyManifest:
    path: Path
    name: str
    side: str
    unit: str
    fps: float | None
    keypoint_map: str | None
    methods: Path | None
    recordings: tuple[RecordingEntry, ...]
    participant_truth: dict

    @classmethod
    def from_toml(cls, path: str | Path) -> "StudyManifest":
        """Read and check a manifest; raises ValueError naming the file and field."""
        path = Path(path)
        root = TableReader(load_toml(path), str(path))
        study = root.table("study")
        base = path.parent
        calibration = study.str("calibration", default=None) if "calibration" in study else None
        unit = study.choice("unit", ("m", "mm"))
        fps = study.float("fps") if "fps" in study else None
        name = study.str("name", default=path.stem)
        side = study.choice("side", ("right", "left"), default="right")
        keypoint_map = study.str("keypoint_map") if "keypoint_map" in study else None
        methods = base / study.str("methods") if "methods" in study else None
        study.finish()
        truths = {}
        for t in root.table_list("participants"):
            truths[t.str("name")] = base / t.str("truth")
            t.finish()
        entries, seen = [], set()
        for t in root.table_list("recordings"):
            entry = RecordingEntry(
                participant=t.str("participant"), name=t.str("name"), task=t.str("task"),
                paradigm=t.choice("paradigm", ("posture", "object")),
                keypoints=base / t.str("keypoints"),
                calibration=base / t.str("calibration", default=calibration or ""),
                truth=base / t.str("truth") if "truth" in t else None)
            if entry.calibration == base:
                raise ValueError(f"{t.where}.calibration: missing (no [study].calibration default)")
            t.finish()
            if entry.name in seen:
                raise ValueError(f"{t.where}.name: duplicate recording name '{entry.name}'")
            seen.add(entry.name)
            entries.append(entry)
        root.finish()
        if not entries:
            raise ValueError(f"{path}: [[recordings]]: expected at least one recording")
        return cls(path, name, side, unit, fps, keypoint_map, methods, tuple(entries), truths)

    @property
    def participants(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(e.participant for e in self.recordings))

    def recordings_of(self, participant: str) -> tuple[RecordingEntry, ...]:
        return tuple(e for e in self.recordings if e.participant == participant)

    def digest(self, participant: str) -> str:
        """Identifies a participant's inputs (entries, file sizes and times, method options)."""
        h = hashlib.sha256()
        for e in self.recordings_of(participant):
            h.update(repr((e.name, e.task, str(e.keypoints), str(e.calibration))).encode())
            for p in (e.keypoints, e.calibration):
                for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
                    if f.exists() and f.is_file():
                        stat = f.stat()
                        h.update(f"{f.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
        if self.methods is not None and self.methods.exists():
            h.update(self.methods.read_bytes())
        h.update(f"{self.side}:{self.unit}:{self.fps}:{self.keypoint_map}".encode())
        return h.hexdigest()[:16]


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
        from drakehand.report import build_report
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


def load_inputs(manifest: StudyManifest, participant: str, failures: list) -> tuple:
    """(rig, model, {recording: Keypoints2D}) of a participant; unreadable recordings are left out
    and appended to ``failures`` with the reason."""
    from drakehand.calibration_io import read_calibration
    from drakehand.keypoints import read_keypoints
    from drakehand.model import load_model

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
            kp = read_keypoints(e.keypoints, fps=manifest.fps)
            missing = set(rig.names) - set(kp.camera_names)
            if missing:
                raise ValueError(f"{e.keypoints}: cameras {sorted(missing)} of the calibration are missing")
            kp = kp.select(cameras=rig.names)
            if not set(kp.keypoint_names) <= set(model.marker_names):
                if manifest.keypoint_map is None:
                    raise ValueError(f"{e.keypoints}: keypoints are not model markers and the "
                                     "manifest sets no [study].keypoint_map")
                kp = kp.to_markers(manifest.keypoint_map, model.marker_names, side=manifest.side)
            recordings[e.name] = kp
        except ValueError as error:
            failures.append({"recording": e.name, "stage": "read", "reason": str(error)})
    return rig, model, recordings


def _run_participant(manifest_path: str, participant: str, out: str) -> dict:
    """Both methods for one participant (run in a worker process). Never raises: failures are
    returned with their reason."""
    from drakehand.config import load_methods_config
    from drakehand.results_io import write_reconstruction_outputs
    from drakehand.fit.solve import fit_end_to_end
    from drakehand.twostage.pipeline import fit_two_stage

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
                reconstruction = fit_two_stage(rig, recordings, model, methods.two_stage,
                                               participant=participant)
                two_stage = reconstruction
            else:
                reconstruction = fit_end_to_end(rig, recordings, model, methods.end_to_end,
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


def load_results(manifest: StudyManifest, out: str | Path) -> dict:
    """{method: {participant: Reconstruction}} of every cached result."""
    from drakehand.results_io import read_reconstruction_json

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
