"""The study manifest: participants, recordings with task and paradigm, calibration and keypoint
paths, optional ground truth.

Manifest (TOML; paths relative to the manifest)::

    [study]
    name = "my study"
    side = "right"                     # or "left", or "both" (two arms on one thorax)
    calibration = "calibration.toml"   # default for every recording
    unit = "mm"                        # of the calibration's translations
    fps = 30.0                         # for keypoint formats that carry none
    keypoint_map = "coco_wholebody133" # input convention -> model markers (or a map .toml)
    force_unit = false                 # accept a rig implausible for the unit (normally an error)
    align = "frame_id"                 # or "first_frame" (drakehand.io.keypoint_files)
    person = "auto"                    # who the participant is where files hold several people:
                                       # "auto", "track:N", "best" or an index (drakehand.association)
    [study.camera_names]               # optional pairs where names differ beyond the rule
    cam01_json = "cam_01"
    methods = "methods.toml"           # optional method options (drakehand.study.methods_config)

    [[participants]]                   # optional: ground truth (synthetic studies)
    name = "P01"
    truth = "truth/P01.npz"            # scales, offsets

    [[recordings]]
    participant = "P01"
    name = "P01_asl_b_1"
    task = "asl_b"
    paradigm = "posture"               # or "object"
    keypoints = "keypoints/P01_asl_b_1"   # or PATH@MAP+PATH@MAP: parts merged
    calibration = "..."                # optional override
    person = "track:1"                 # optional override of [study].person
    truth = "truth/P01_asl_b_1.npz"    # optional: coordinates, markers_W, posture_hold

The manifest and every path in it may be URLs (``s3://bucket/study/manifest.toml``; relative
paths are then relative to the manifest's URL: ``drakehand.base.locations``).

Participant and recording names become folder and file names: a name with a separator, a leading
dot or ``..`` is refused when the manifest is read, before any work, and so is a participant named
like one of the study's own outputs (:data:`STUDY_OUTPUTS`, in any letter case). Two recordings
reading the same keypoint file or folder are refused too (they would count the same detections
twice in every table).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

from drakehand.association import person_choice
from drakehand.base.locations import content_key, folder_content_keys, is_url, joined, location
from drakehand.base.strict_toml import TableReader, load_toml
from drakehand.io.file_names import check_file_name
from drakehand.io.keypoint_files import ALIGNMENTS, keypoint_sources

#: What a study writes beside its participants' folders (``drakehand.study.runner``, ``.report``).
STUDY_OUTPUTS = ("status.json", "report.html", "tables", "stats", "figures")


@dataclass(frozen=True)
class RecordingEntry:
    participant: str
    name: str
    task: str
    paradigm: str
    keypoints: Path | str  # a path, or PATH@MAP+PATH@MAP (drakehand.io.keypoint_files.keypoint_sources)
    calibration: Path
    truth: Path | None
    person: int | str = "auto"  # who the participant is among several people (drakehand.association)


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
    force_unit: bool = False
    align: str = "frame_id"
    camera_names: dict = field(default_factory=dict)

    @classmethod
    def from_toml(cls, path: str | Path) -> "StudyManifest":
        """Read and check a manifest; raises ValueError naming the file and field."""
        path = location(path)
        root = TableReader(load_toml(path), str(path))
        study = root.table("study")
        base = path.parent
        calibration = study.str("calibration", default=None) if "calibration" in study else None
        unit = study.choice("unit", ("m", "mm"))
        fps = study.float("fps") if "fps" in study else None
        name = study.str("name", default=path.stem)
        side = study.choice("side", ("right", "left", "both"), default="right")
        keypoint_map = study.str("keypoint_map", default=None)
        if keypoint_map is not None and keypoint_map.endswith(".toml"):  # a map file, beside the manifest
            keypoint_map = str(joined(base, keypoint_map))
        methods = joined(base, study.str("methods")) if "methods" in study else None
        force_unit = study.bool("force_unit", default=False)
        align = study.choice("align", ALIGNMENTS, default="frame_id")
        person = person_choice(study.raw("person", default="auto"), f"{study.where}.person")
        pairs = study.table("camera_names", required=False)
        camera_names = {key: pairs.str(key) for key in pairs.keys()}
        pairs.finish()
        study.finish()
        truths = {}
        for t in root.table_list("participants"):
            truths[check_file_name(t.str("name"), f"{t.where}.name")] = joined(base, t.str("truth"))
            t.finish()
        entries, seen, sources = [], set(), {}
        for t in root.table_list("recordings"):
            own_calibration = t.str("calibration", default=calibration or "")
            entry = RecordingEntry(
                participant=check_file_name(t.str("participant"), f"{t.where}.participant"),
                name=check_file_name(t.str("name"), f"{t.where}.name"), task=t.str("task"),
                paradigm=t.choice("paradigm", ("posture", "object")),
                keypoints=_keypoints_source(base, t.str("keypoints")),
                calibration=joined(base, own_calibration),
                truth=joined(base, t.str("truth")) if "truth" in t else None,
                person=person_choice(t.raw("person", default=person), f"{t.where}.person"))
            if not own_calibration:
                raise ValueError(f"{t.where}.calibration: missing (no [study].calibration default)")
            t.finish()
            if entry.name in seen:
                raise ValueError(f"{t.where}.name: duplicate recording name '{entry.name}'")
            if entry.participant.lower() in STUDY_OUTPUTS:
                raise ValueError(f"{t.where}.participant: '{entry.participant}' is the name of one of the "
                                 f"study's own outputs {list(STUDY_OUTPUTS)}; choose another name")
            for part in _source_parts(entry.keypoints):
                if part in sources:
                    raise ValueError(f"{t.where}.keypoints: {part} is also the keypoints of recording "
                                     f"'{sources[part]}' (each recording needs its own detections)")
                sources[part] = entry.name
            seen.add(entry.name)
            entries.append(entry)
        root.finish()
        if not entries:
            raise ValueError(f"{path}: [[recordings]]: expected at least one recording")
        return cls(path, name, side, unit, fps, keypoint_map, methods, tuple(entries), truths, force_unit,
                   align, camera_names)

    @property
    def participants(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(e.participant for e in self.recordings))

    def recordings_of(self, participant: str) -> tuple[RecordingEntry, ...]:
        return tuple(e for e in self.recordings if e.participant == participant)

    def inputs(self) -> dict[str, Path | str]:
        """Every file and folder the study reads: {what, e.g. "keypoints of recording 'P01_a'": path}."""
        found = {"methods options": self.methods} if self.methods is not None else {}
        for e in self.recordings:
            for i, (path, _) in enumerate(keypoint_sources(e.keypoints)):
                found[f"keypoints of recording '{e.name}'" + (f" (part {i + 1})" if i else "")] = path
            found[f"calibration of recording '{e.name}'"] = e.calibration
            if e.truth is not None:
                found[f"ground truth of recording '{e.name}'"] = e.truth
        found.update({f"ground truth of participant '{p}'": path for p, path in self.participant_truth.items()})
        return found

    def digest(self, participant: str, *, salt: str = "") -> str:
        """Identifies everything a participant's results depend on: the entries, the content of
        every input file (keypoints, calibration, methods options, a keypoint map given as a path),
        the study options and ``salt`` (e.g. the package version and result schema). Times and
        sizes are not used: touching a file changes nothing, editing it re-runs the participant."""
        h = hashlib.sha256(salt.encode())
        for e in self.recordings_of(participant):
            h.update(repr((e.name, e.task, e.paradigm, str(e.keypoints), e.person)).encode())
            parts = [path for path, _ in keypoint_sources(e.keypoints)]
            parts += [location(m) for _, m in keypoint_sources(e.keypoints) if m and m.endswith(".toml")]
            for p in parts + [e.calibration]:
                keys = folder_content_keys(p) if p.is_dir() else {p.name: content_key(p)}
                for name, key in keys.items():
                    h.update(name.encode())
                    h.update(key)
        options = [self.methods] if self.methods is not None else []
        if self.keypoint_map is not None and self.keypoint_map.endswith(".toml"):
            options.append(location(self.keypoint_map))
        for f in options:
            h.update(content_key(f))
        h.update(f"{self.side}:{self.unit}:{self.fps}:{self.keypoint_map}:{self.force_unit}:{self.align}:"
                 f"{sorted(self.camera_names.items())}".encode())
        return h.hexdigest()[:16]


def _source_parts(keypoints) -> list[str]:
    """The files or folders a recording's keypoints are read from, each in one spelling (a local
    path resolved, symbolic links followed; a URL as written)."""
    parts = []
    for path, _ in keypoint_sources(keypoints):
        text = str(path)
        parts.append(text if is_url(text) else str(Path(text).resolve()))
    return parts


def _keypoints_source(base, text: str):
    """A recording's keypoints relative to the manifest: a path, or parts PATH@MAP joined by '+'
    whose paths (and map files) are resolved against the manifest's folder."""
    if ("+" not in text and "@" not in text) or joined(base, text).exists():
        return joined(base, text)
    resolved = []
    for path, name in keypoint_sources(text):
        if name and name.endswith(".toml"):
            name = str(joined(base, name))
        resolved.append(f"{joined(base, str(path))}@{name}" if name else str(joined(base, str(path))))
    return "+".join(resolved)
