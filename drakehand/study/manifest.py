"""The study manifest: participants, recordings with task and paradigm, calibration and keypoint
paths, optional ground truth.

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
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from drakehand.io.strict_toml import TableReader, load_toml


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
