"""Keypoint files in and out: every reader returns a :class:`drakehand.keypoints.Keypoints2D`.

Readers: ``.npz`` and tidy CSV here; OpenPose JSON folders (one file per frame per camera) and
MMPose / RTMPose JSON predictions in :mod:`drakehand.io.pose_json` (which also states how their
cameras are synchronised, the ``align`` option); :func:`read_keypoints`, which picks the reader
from what a path is; and :func:`read_recording`, which reads a recording for the methods: its
cameras matched to the calibration, the participant found among the people in view
(:mod:`drakehand.association`), its keypoints named after the model's markers.
Writers (atomic): ``.npz`` and tidy CSV (MMPose video predictions: ``pose_json``).
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from drakehand.association import Association, AssociationConfig, choose_person
from drakehand.base.atomic_files import atomic_write, atomic_write_text
from drakehand.base.keypoint_maps import KeypointMap, KeypointPlacement
from drakehand.base.locations import is_url, location
from drakehand.base.natural_order import natural_key
from drakehand.camera import CameraRig
from drakehand.hand_sides import reside_hands
from drakehand.instances import Instances2D
from drakehand.io.convention_check import check_convention
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.io.pose_json import (  # noqa: F401 - ALIGNMENTS, read_mmpose, read_openpose and
    ALIGNMENTS,  # write_mmpose_predictions are read from here too (they were defined here before)
    Alignment,
    read_mmpose,
    read_mmpose_instances,
    read_openpose,
    read_openpose_instances,
    write_mmpose_predictions,
)
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel

CSV_COLUMNS = ("camera", "frame", "keypoint", "u", "v", "confidence")
_CSV_ALIASES = {"camera": ("camera",), "frame": ("frame",),
                "keypoint": ("keypoint", "landmark", "name", "id", "landmark_id"),
                "u": ("u", "x"), "v": ("v", "y"), "confidence": ("confidence", "visibility", "score", "likelihood")}
DEFAULT_CONFIDENCE = 1.0  # the score of a present keypoint where a detector gives none

def write_npz(keypoints: Keypoints2D, path: str | Path) -> Path:
    """Write ``keypoints``, ``camera_names``, ``keypoint_names``, ``fps`` (no pickles)."""
    def write(p: Path):
        with open(p, "wb") as f:
            np.savez_compressed(f, keypoints=keypoints.data, camera_names=np.array(keypoints.camera_names),
                                keypoint_names=np.array(keypoints.keypoint_names),
                                fps=np.array(keypoints.fps))
    return atomic_write(path, write)


def read_npz(path: str | Path) -> Keypoints2D:
    """Read a file written by :func:`write_npz` (pickles refused)."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError) as error:
        raise ValueError(f"{path}: not a readable .npz file ({str(error).split('. ')[0]})") from None
    if not hasattr(archive, "files"):
        raise ValueError(f"{path}: not a readable .npz file (a single array, not an archive)")
    with archive as f:
        missing = [k for k in ("keypoints", "camera_names", "keypoint_names", "fps") if k not in f.files]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (has {f.files})")
        try:
            arrays = {k: f[k] for k in ("keypoints", "camera_names", "keypoint_names", "fps")}
        except ValueError as error:  # object arrays need pickles: refused
            raise ValueError(f"{path}: not a readable .npz file ({str(error).split('. ')[0]})") from None
    if arrays["fps"].size != 1:
        raise ValueError(f"{path}: fps: expected one number, got {arrays['fps'].size}")
    return _wrap(path, lambda: Keypoints2D(arrays["keypoints"], tuple(arrays["camera_names"]),
                                           tuple(arrays["keypoint_names"]), float(arrays["fps"])))


def write_csv(keypoints: Keypoints2D, path: str | Path) -> Path:
    """Tidy CSV with columns camera, frame, keypoint, u, v, confidence (observed rows only)."""
    return atomic_write_text(path, keypoints.to_dataframe().to_csv(index=False))


def read_csv(path: str | Path, *, fps: float, camera_names: Sequence[str] | None = None,
             keypoint_names: Sequence[str] | None = None, n_frames: int | None = None,
             convention: str | KeypointMap | None = None,
             default_confidence: float = DEFAULT_CONFIDENCE) -> Keypoints2D:
    """Read a long-format keypoint table, one row per observed (camera, frame, keypoint).

    Columns (any order; the names in brackets are accepted for the same column): ``camera``,
    ``frame``, ``keypoint`` [``landmark``, ``name``] holding names, or ``id`` [``landmark_id``]
    holding indices into ``convention``'s keypoints, ``u`` [``x``], ``v`` [``y``] in pixels, and
    optionally ``confidence`` [``visibility``, ``score``, ``likelihood``]. Where a detector gives no
    score (no such column, or an empty cell) a present keypoint gets ``default_confidence`` (1.0:
    as sure as its best detections). Duplicated (camera, frame, keypoint) rows are an error.

    Order: cameras as ``camera_names``, else natural order of the names present; keypoints as
    ``keypoint_names``, else ``convention``'s order, else order of first appearance; frames 0 ..
    max(frame) (or ``n_frames``). Absent rows are missing keypoints.
    """
    path = Path(path)
    try:
        table = pd.read_csv(path)
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as error:
        raise ValueError(f"{path}: not a readable CSV file ({error})") from None
    table = table.rename(columns={c: c.strip().lower() for c in table.columns})
    columns = {}
    for column, aliases in _CSV_ALIASES.items():
        found = [a for a in aliases if a in table.columns]
        if len(found) > 1:
            raise ValueError(f"{path}: columns {found} both mean '{column}'; keep one")
        if found:
            columns[column] = found[0]
    missing = [c for c in ("camera", "frame", "keypoint", "u", "v") if c not in columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; expected camera, frame, keypoint (or landmark, "
                         "id), u (or x), v (or y)[, confidence (or visibility, score)]")
    table = table.rename(columns={v: k for k, v in columns.items()})
    if table.empty and n_frames is None:
        raise ValueError(f"{path}: no rows (pass n_frames to read a recording with nothing observed)")
    if "confidence" not in table:
        table["confidence"] = np.nan
    for column in ("frame", "u", "v", "confidence"):
        if not table.empty and not (pd.api.types.is_numeric_dtype(table[column]) or table[column].isna().all()):
            raise ValueError(f"{path}: column '{columns.get(column, column)}': expected numbers")
    table["confidence"] = table["confidence"].astype(float)
    if (table["frame"] < 0).any() or (table["frame"] % 1 != 0).any():
        raise ValueError(f"{path}: column 'frame': expected integers >= 0")
    kmap = load_keypoint_map(convention) if isinstance(convention, str) else convention
    if columns["keypoint"] in ("id", "landmark_id") or pd.api.types.is_integer_dtype(table["keypoint"]):
        if kmap is None:
            raise ValueError(f"{path}: column '{columns['keypoint']}' holds indices: name the convention (keypoint "
                             "map) they index")
        ids = table["keypoint"].to_numpy()
        if not pd.api.types.is_integer_dtype(table["keypoint"]) or ids.min() < 0 or ids.max() >= len(kmap.keypoints):
            raise ValueError(f"{path}: column '{columns['keypoint']}': expected indices 0-{len(kmap.keypoints) - 1} "
                             f"of convention '{kmap.name}'")
        table["keypoint"] = np.array(kmap.keypoints)[ids]
    table["camera"] = table["camera"].astype(str)
    table["keypoint"] = table["keypoint"].astype(str)
    table["confidence"] = table["confidence"].fillna(float(default_confidence))
    cams = list(camera_names) if camera_names is not None else sorted(table["camera"].unique(), key=natural_key)
    if keypoint_names is not None:
        kps = list(keypoint_names)
    elif kmap is not None:
        kps = list(kmap.keypoints)
        unknown = sorted(set(table["keypoint"]) - set(kps))
        if unknown:
            raise ValueError(f"{path}: keypoints {unknown[:5]} are not in convention '{kmap.name}'")
    else:
        kps = list(dict.fromkeys(table["keypoint"]))
    F = int(table["frame"].max()) + 1 if n_frames is None else int(n_frames)
    ci = pd.Index(cams).get_indexer(table["camera"])
    ki = pd.Index(kps).get_indexer(table["keypoint"])
    fi = table["frame"].to_numpy(int)
    duplicated = table.duplicated(["camera", "frame", "keypoint"])
    if duplicated.any():
        row = table[duplicated].iloc[0]
        raise ValueError(f"{path}: row {int(duplicated.to_numpy().argmax()) + 2}: camera '{row['camera']}', frame "
                         f"{int(row['frame'])}, keypoint '{row['keypoint']}' appears twice "
                         f"({int(duplicated.sum())} duplicated rows)")
    keep = (ci >= 0) & (ki >= 0) & (fi < F)
    data = np.full((len(cams), F, len(kps), 3), np.nan)
    data[..., 2] = 0.0
    data[ci[keep], fi[keep], ki[keep]] = table.loc[keep, ["u", "v", "confidence"]].to_numpy(float)
    return _wrap(path, lambda: Keypoints2D(data, tuple(cams), tuple(kps), fps))


# ------------------------------------------------------------------------------------------


# -------------------------------------------------------------------------------------------------


def _wrap(path: Path, build):
    try:
        return build()
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def read_keypoints(path: str | Path, *, fps: float | None = None, align: Alignment = "frame_id",
                   convention: str | KeypointMap | None = None, person: int | str = "auto") -> Keypoints2D:
    """Read keypoints of one recording (:func:`read_instances`) with one person per camera-frame
    (``person``: :func:`drakehand.io.pose_json.read_openpose`)."""
    return choose_person(read_instances(path, fps=fps, align=align, convention=convention), person,
                         where=str(path))[0]


def read_instances(path: str | Path, *, fps: float | None = None, align: Alignment = "frame_id",
                   convention: str | KeypointMap | None = None) -> Instances2D:
    """Read every person of one recording, choosing the reader from what ``path`` is.

    - ``*.npz``: written by :func:`write_npz` (one person);
    - ``*.csv``: a long-format table (:func:`read_csv`; one person; needs ``fps``);
    - a folder of per-camera subfolders of OpenPose JSON files (needs ``fps``; cameras are the
      subfolder names);
    - a folder of per-camera MMPose JSON prediction files ``<camera>.json`` (needs ``fps``).

    ``align``: how the cameras of OpenPose and MMPose files are synchronised
    (:mod:`drakehand.io.pose_json`). ``convention``: the keypoint map naming the keypoints in
    order where the files do not (OpenPose, CSV indices); it also sets the order of a CSV's keypoints.

    Raises:
        ValueError: naming the path when it is none of these or ``fps`` is missing.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")

    def need_fps():
        if fps is None:
            raise ValueError(f"{path}: this format carries no frame rate; pass fps")
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: expected a positive number, got {fps!r}")
        return fps

    if path.suffix == ".npz":
        return Instances2D.of(read_npz(path))
    if path.suffix == ".csv":
        return Instances2D.of(read_csv(path, fps=need_fps(), convention=convention))
    if path.is_dir():
        subfolders = sorted((p for p in path.iterdir() if p.is_dir()), key=lambda p: natural_key(p.name))
        if subfolders:
            return _wrap(path, lambda: read_openpose_instances({p.name: p for p in subfolders}, fps=need_fps(),
                                                               align=align, convention=convention))
        files = sorted(path.glob("*.json"), key=lambda p: natural_key(p.name))
        if files:
            return read_mmpose_instances({p.stem: p for p in files}, fps=need_fps(), align=align,
                                         convention=convention)
    raise ValueError(f"{path}: expected a .npz or .csv file, or a folder of per-camera OpenPose "
                     "folders or MMPose .json files")


def keypoint_sources(spec: str | Path, keypoint_map: str | None = None) -> list[tuple[Path, str | None]]:
    """The parts of one recording's keypoints: ``PATH[@MAP]`` joined by ``+`` (e.g.
    ``body_json@openpose_body25b+hands.csv@hand21``), each with its keypoint map (default
    ``keypoint_map``). A path that exists is taken whole, whatever characters it holds; paths may
    be URLs (``drakehand.base.locations``; a URL's map follows its last ``@``)."""
    if location(spec).exists():
        return [(location(spec), keypoint_map)]
    parts = []
    for part in str(spec).split("+"):
        path, at, name = part.rpartition("@") if is_url(part) else part.partition("@")
        path, name = (path, name) if at or not is_url(part) else (name, "")
        if not path:
            raise ValueError(f"{spec}: expected PATH[@MAP] parts joined by '+', got an empty part")
        parts.append((location(path), name or keypoint_map))
    return parts


def match_camera_names(found: Sequence[str], calibrated: Sequence[str],
                       explicit: Mapping[str, str] | None = None) -> dict[str, str]:
    """Which calibrated camera each keypoint camera is: {found name: calibrated name}.

    Rule: ``explicit`` pairs first, then equal names, then names equal once lower-cased, stripped of
    a ``_json`` / ``_keypoints`` suffix and of everything but letters and numbers, numbers without
    leading zeros (``cam01_json`` is ``cam_01``; ``Cam-1`` is ``cam1``); a camera matched by no rule,
    or two cameras matched to one, is an error.
    """
    explicit = dict(explicit or {})
    unknown = sorted(set(explicit) - set(found)) + sorted(set(explicit.values()) - set(calibrated))
    if unknown:
        raise ValueError(f"camera names: {unknown} are neither keypoint cameras {list(found)} nor calibrated "
                         f"cameras {list(calibrated)}")
    match = {f: explicit[f] for f in found if f in explicit}
    for f in found:
        if f not in match and f in calibrated:
            match[f] = f
    keys = {}
    for c in calibrated:
        keys.setdefault(_camera_key(c), []).append(c)
    for f in found:
        if f not in match and len(keys.get(_camera_key(f), [])) == 1:
            match[f] = keys[_camera_key(f)][0]
    taken = [c for c in match.values()]
    doubled = sorted({c for c in taken if taken.count(c) > 1})
    if doubled:
        raise ValueError(f"camera names: several keypoint cameras match {doubled}; give the pairs explicitly")
    return match


def _camera_key(name: str) -> str:
    name = re.sub(r"(_|-|\.)(json|keypoints)$", "", name.lower())
    name = re.sub(r"[^a-z0-9]", "", name)
    return re.sub(r"\d+", lambda m: str(int(m.group())), name)


def read_recording(model: ArmHandModel, rig: CameraRig, source: str | Path, *, fps: float | None = None,
                   keypoint_map: str | KeypointMap | None = None, align: Alignment = "frame_id",
                   camera_names: Mapping[str, str] | None = None, person: int | str = "auto",
                   association: AssociationConfig = AssociationConfig()) -> Keypoints2D:
    """One recording's keypoints ready for either method (:func:`read_participant`, without how
    the participant was chosen)."""
    return read_participant(model, rig, source, fps=fps, keypoint_map=keypoint_map, align=align,
                            camera_names=camera_names, person=person, association=association)[0]


def read_participant(model: ArmHandModel, rig: CameraRig, source: str | Path, *, fps: float | None = None,
                     keypoint_map: str | KeypointMap | None = None, align: Alignment = "frame_id",
                     camera_names: Mapping[str, str] | None = None, person: int | str = "auto",
                     association: AssociationConfig = AssociationConfig()) -> tuple[Keypoints2D, Association]:
    """One recording's keypoints ready for either method, and how its participant was chosen.

    Every part of ``source`` (:func:`keypoint_sources`) is read with all its people
    (:func:`read_instances`), its cameras matched to the rig (:func:`match_camera_names`,
    ``camera_names`` for explicit pairs) and put in its order; one person is chosen per camera
    and frame (``person``: "auto" associates the participant across views and time wherever a
    camera-frame holds several people, :func:`drakehand.association.choose_person`); the keypoints
    are named after the model's markers with the part's keypoint map (unless they already are),
    and the parts merged (:meth:`Keypoints2D.merge_observations`: each marker from the first part
    that saw it). The association returned is the first part's that held several people (else the
    first part's; "several" also where hands changed sides).

    Raises:
        ValueError: naming the path when its cameras are not the rig's, when its keypoints are not
            model markers and no keypoint map is given, when they fit the model's bones far better
            in a neighbouring shipped order (``drakehand.io.convention_check``), or when parts do
            not share frames.
    """
    parts = keypoint_sources(source, keypoint_map) if not isinstance(keypoint_map, KeypointMap) else [
        (Path(source), keypoint_map)]
    mapped, chosen = [], []
    for path, part_map in parts:
        instances = read_instances(path, fps=fps, align=align, convention=part_map)
        match = match_camera_names(instances.camera_names, rig.names, camera_names)
        if set(match.values()) != set(rig.names) or len(match) != len(instances.camera_names):
            missing = sorted(set(rig.names) - set(match.values()))
            extra = sorted(set(instances.camera_names) - set(match))
            raise ValueError(f"{path}: cameras {list(instances.camera_names)} are not the calibration's "
                             f"{list(rig.names)}" + (f"; missing {missing}" if missing else "")
                             + (f"; not calibrated {extra}" if extra else "")
                             + " (name the pairs with camera_names / --camera-names FOUND=CALIBRATED,...)")
        instances = instances.renamed(tuple(match[c] for c in instances.camera_names)).select(rig.names)
        keypoints, found = choose_person(instances, person, rig, association, where=str(path))
        if not set(keypoints.keypoint_names) <= set(model.marker_names):
            if part_map is None:
                raise ValueError(f"{path}: keypoints are not model markers; name a keypoint map (e.g. "
                                 "coco_wholebody133, mediapipe_holistic75, openpose_body25b, hand21, or a map "
                                 "file)")
            part_map = part_map if isinstance(part_map, KeypointMap) else load_keypoint_map(part_map)
            hands = _two_hands(part_map, keypoints.keypoint_names) if association.reside_hands else None
            if hands is not None:
                keypoints, sides = reside_hands(model, rig, keypoints, *hands, association)
                found = replace(found, hands=sides)
            check_convention(model, rig, keypoints, part_map, str(path))
            keypoints = keypoints.to_markers(model, part_map)
        chosen.append(found)
        mapped.append((path, keypoints))
    found = next((a for a in chosen if a.several), chosen[0])
    if len(mapped) == 1:
        return mapped[0][1], found
    frames = {k.n_frames for _, k in mapped}
    if len(frames) != 1:
        raise ValueError(f"{source}: its parts have different frame counts "
                         f"{[(str(p), k.n_frames) for p, k in mapped]}")
    return Keypoints2D.merge_observations(*(_as_markers(model, k) for _, k in mapped)), found


def _two_hands(kmap: KeypointMap, names: Sequence[str]) -> tuple[list[int], list[int], list[str]] | None:
    """Where ``kmap`` names both hands' 21 keypoints (a two-hand detector): the indices into
    ``names`` of the right hand's and the left hand's, in one order, and their one-arm marker names."""
    hand = load_keypoint_map("hand21").right
    bases = [b for b in hand if b in kmap.right and b in kmap.left]
    if len(bases) < len(hand):
        return None
    names = list(names)
    if not all(kmap.right[b] in names and kmap.left[b] in names and kmap.right[b] != kmap.left[b] for b in bases):
        return None  # (a one-hand map names the same keypoints for either side)
    return [names.index(kmap.right[b]) for b in bases], [names.index(kmap.left[b]) for b in bases], bases


def keypoint_placement(sources: Sequence[str | Path], keypoint_map: str | KeypointMap | None = None
                       ) -> KeypointPlacement:
    """Where the detectors of ``sources`` (recordings as :func:`read_recording` takes them) put their
    points on the model: their keypoint maps' placements, each marker from the first part whose map
    observes it; load the model with it (``load_model(side, placement=...)``).

    Raises:
        ValueError: naming the recordings when two of them place their points differently (one model
            serves every recording of a participant).
    """
    found: list[tuple[KeypointPlacement, str]] = []
    for source in sources:
        parts = keypoint_sources(source, keypoint_map) if not isinstance(keypoint_map, KeypointMap) else [
            (Path(source), keypoint_map)]
        placement = KeypointPlacement({})
        for _, part_map in parts:
            if part_map is not None:
                part_map = part_map if isinstance(part_map, KeypointMap) else load_keypoint_map(part_map)
                placement = placement.merged(part_map.placement)
        if not any(placement == other for other, _ in found):
            found.append((placement, str(source)))
    if len(found) > 1:
        raise ValueError(f"recordings {[source for _, source in found]} are read with keypoint maps that place "
                         "their points differently on the model; one participant's recordings need one placement")
    return found[0][0] if found else KeypointPlacement({})


def _as_markers(model: ArmHandModel, keypoints: Keypoints2D) -> Keypoints2D:
    """Keypoints named after some model markers, widened to all of them (the rest missing)."""
    data = np.full((keypoints.n_cameras, keypoints.n_frames, model.n_markers, 3), np.nan)
    data[..., 2] = 0.0
    data[:, :, model.marker_index(list(keypoints.keypoint_names))] = keypoints.data
    return Keypoints2D(data, keypoints.camera_names, model.marker_names, keypoints.fps)
