"""Keypoint files in and out: every reader returns a :class:`drakehand.keypoints.Keypoints2D`.

Readers: OpenPose JSON folders (one file per frame per camera), MMPose / RTMPose JSON predictions,
``.npz`` and tidy CSV, and :func:`read_keypoints`, which picks the reader from what a path is.
Writers (atomic): ``.npz``, tidy CSV and MMPose video predictions.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from drakehand.camera import CameraRig
from drakehand.io.atomic_files import atomic_write, atomic_write_text
from drakehand.io.keypoint_maps import KeypointMap, load_keypoint_map
from drakehand.io.natural_order import natural_key
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel

CSV_COLUMNS = ("camera", "frame", "keypoint", "u", "v", "confidence")
_OPENPOSE_SETS = ("pose_keypoints_2d", "hand_right_keypoints_2d", "hand_left_keypoints_2d",
                  "face_keypoints_2d")


def write_npz(keypoints: Keypoints2D, path: str | Path) -> Path:
    """Write ``keypoints``, ``camera_names``, ``keypoint_names``, ``fps`` (no pickles)."""
    def write(p: Path):
        with open(p, "wb") as f:
            np.savez_compressed(f, keypoints=keypoints.data, camera_names=np.array(keypoints.camera_names),
                                keypoint_names=np.array(keypoints.keypoint_names),
                                fps=np.array(keypoints.fps))
    return atomic_write(path, write)


def read_npz(path: str | Path) -> Keypoints2D:
    """Read a file written by :meth:`to_npz` (pickles refused)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in ("keypoints", "camera_names", "keypoint_names", "fps")
                       if k not in f.files]
            if missing:
                raise ValueError(f"{path}: missing arrays {missing} (has {f.files})")
            return _wrap(path, lambda: Keypoints2D(f["keypoints"], tuple(f["camera_names"]),
                                           tuple(f["keypoint_names"]), float(f["fps"])))
    except (OSError, EOFError) as error:
        raise ValueError(f"{path}: not a readable .npz file ({error})") from None


def write_csv(keypoints: Keypoints2D, path: str | Path) -> Path:
    """Tidy CSV with columns camera, frame, keypoint, u, v, confidence (observed rows only)."""
    return atomic_write_text(path, keypoints.to_dataframe().to_csv(index=False))


def read_csv(path: str | Path, *, fps: float, camera_names: Sequence[str] | None = None,
             keypoint_names: Sequence[str] | None = None, n_frames: int | None = None
             ) -> Keypoints2D:
    """Read a tidy CSV (columns camera, frame, keypoint, u, v, confidence).

    Cameras default to natural order of the names present, keypoints to order of appearance,
    frames to 0 .. max(frame). Absent rows are missing keypoints.
    """
    path = Path(path)
    try:
        table = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as error:
        raise ValueError(f"{path}: not a readable CSV file ({error})") from None
    missing = [c for c in CSV_COLUMNS if c not in table.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; expected {list(CSV_COLUMNS)}")
    for column in ("frame", "u", "v", "confidence"):
        if not pd.api.types.is_numeric_dtype(table[column]):
            raise ValueError(f"{path}: column '{column}': expected numbers")
    if (table["frame"] < 0).any() or (table["frame"] % 1 != 0).any():
        raise ValueError(f"{path}: column 'frame': expected integers >= 0")
    table["camera"] = table["camera"].astype(str)
    table["keypoint"] = table["keypoint"].astype(str)
    cams = list(camera_names) if camera_names is not None else sorted(
        table["camera"].unique(), key=natural_key)
    kps = list(keypoint_names) if keypoint_names is not None else list(
        dict.fromkeys(table["keypoint"]))
    F = int(table["frame"].max()) + 1 if n_frames is None else int(n_frames)
    ci = pd.Index(cams).get_indexer(table["camera"])
    ki = pd.Index(kps).get_indexer(table["keypoint"])
    fi = table["frame"].to_numpy(int)
    keep = (ci >= 0) & (ki >= 0) & (fi < F)
    data = np.full((len(cams), F, len(kps), 3), np.nan)
    data[..., 2] = 0.0
    data[ci[keep], fi[keep], ki[keep]] = table.loc[keep, ["u", "v", "confidence"]].to_numpy(float)
    return _wrap(path, lambda: Keypoints2D(data, tuple(cams), tuple(kps), fps))


def write_mmpose_predictions(keypoints: Keypoints2D, folder: str | Path) -> list[Path]:
    """One MMPose prediction file per camera, ``<folder>/<camera>.json`` (missing keypoints are
    written as (0, 0) with score 0, as pose estimators do)."""
    folder = Path(folder)
    id2name = {str(i): name for i, name in enumerate(keypoints.keypoint_names)}
    paths = []
    for c, camera in enumerate(keypoints.camera_names):
        frames = []
        for f in range(keypoints.n_frames):
            uv = np.nan_to_num(keypoints.uv[c, f])
            frames.append({"frame_id": f, "instances": [{
                "keypoints": np.round(uv, 3).tolist(),
                "keypoint_scores": np.round(keypoints.confidence[c, f], 4).tolist()}]})
        document = {"meta_info": {"dataset_name": "drakehand", "keypoint_id2name": id2name},
                    "instance_info": frames}
        paths.append(atomic_write_text(folder / f"{camera}.json", json.dumps(document)))
    return paths


# ------------------------------------------------------------------------------------------


def read_openpose(folders: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                  convention: str | KeypointMap | None = None,
                  keypoint_set: str = "pose_keypoints_2d", person: int | str = "best"
                  ) -> Keypoints2D:
    """Read OpenPose JSON folders, one per camera, one file per frame.

    Args:
        folders: camera name -> folder, or a sequence of folders (named after the folders).
        fps: frames per second.
        convention: a keypoint map (or its name) naming the keypoints in order; default
            "openpose_body25b" for 25-point bodies, "hand21" for hands, else kp_0, kp_1, ...
        keypoint_set: which array of each person to read (pose, hand_right, hand_left, face).
        person: "best" (highest mean confidence of the set) or an index into "people".

    The frame number of a file is the last number in its name (``cam01.0052.json`` -> 52);
    frames absent from a camera's folder are missing.
    """
    if keypoint_set not in _OPENPOSE_SETS:
        raise ValueError(f"keypoint_set: expected one of {list(_OPENPOSE_SETS)}, got {keypoint_set!r}")
    named = _named_folders(folders)
    per_camera: dict[str, dict[int, np.ndarray]] = {}
    n_points = None
    for camera, folder in named.items():
        files = sorted(Path(folder).glob("*.json"), key=lambda p: natural_key(p.name))
        if not files:
            raise ValueError(f"{folder}: no .json files (camera '{camera}')")
        frames = {}
        for path in files:
            number = _frame_number(path)
            arrays = _openpose_people(path, keypoint_set)
            chosen = _choose_person(arrays, person, path)
            if chosen is not None:
                if n_points is None:
                    n_points = len(chosen)
                elif len(chosen) != n_points:
                    raise ValueError(f"{path}: {keypoint_set}: expected {n_points} keypoints "
                                     f"like the other files, got {len(chosen)}")
                frames[number] = chosen
            else:
                frames.setdefault(number, None)
        per_camera[camera] = frames
    if n_points is None:
        raise ValueError(f"no person with '{keypoint_set}' in any file of {list(named.values())}")
    names = _keypoint_names(convention, n_points, keypoint_set)
    return Keypoints2D(_stack_frames(per_camera, n_points), tuple(named), names, fps)


def read_mmpose(files: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                convention: str | KeypointMap | None = None, person: int | str = "best"
                ) -> Keypoints2D:
    """Read MMPose / RTMPose JSON predictions, one file (or folder) per camera.

    Accepted layouts: a video prediction file (a list of ``{"frame_id", "instances"}``), the
    ``{"meta_info", "instance_info"}`` file of MMPose's demo scripts (keypoint names from its
    ``keypoint_id2name``), or a folder of per-image files (each a list of instances, frame
    number = last number in the file name). Each instance has ``keypoints`` [[x, y], ...] and
    ``keypoint_scores``.
    """
    named = _named_folders(files)
    per_camera: dict[str, dict[int, np.ndarray]] = {}
    n_points = None
    meta_names = None
    for camera, source in named.items():
        frames, names = _read_mmpose_source(Path(source), person)
        if names is not None:
            meta_names = names
        for number, points in frames.items():
            if points is None:
                continue
            if n_points is None:
                n_points = len(points)
            elif len(points) != n_points:
                raise ValueError(f"{source}: frame {number}: expected {n_points} keypoints, "
                                 f"got {len(points)}")
        per_camera[camera] = frames
    if n_points is None:
        raise ValueError(f"no instances in {list(named.values())}")
    if convention is None and meta_names is not None and len(meta_names) == n_points:
        names = tuple(meta_names)
    else:
        names = _keypoint_names(convention, n_points, None)
    return Keypoints2D(_stack_frames(per_camera, n_points), tuple(named), names, fps)


# -------------------------------------------------------------------------------------------------


def _wrap(path: Path, build):
    try:
        return build()
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _named_folders(folders) -> dict[str, Path]:
    if isinstance(folders, Mapping):
        return {str(k): Path(v) for k, v in folders.items()}
    paths = [Path(p) for p in folders]
    names = [p.stem if p.is_file() else p.name for p in paths]
    if len(set(names)) != len(names):
        raise ValueError(f"camera names from the paths are not unique: {names}; pass a mapping")
    return dict(zip(names, paths))


def _frame_number(path: Path) -> int:
    numbers = re.findall(r"\d+", path.stem)
    if not numbers:
        raise ValueError(f"{path}: no frame number in the file name")
    return int(numbers[-1])


def _load_json(path: Path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error})") from None


def _openpose_people(path: Path, keypoint_set: str) -> list[np.ndarray]:
    document = _load_json(path)
    if not isinstance(document, dict) or not isinstance(document.get("people"), list):
        raise ValueError(f"{path}: expected an object with a 'people' list (OpenPose JSON)")
    out = []
    for i, person in enumerate(document["people"]):
        if not isinstance(person, dict):
            raise ValueError(f"{path}: people[{i}]: expected an object")
        values = person.get(keypoint_set)
        if not values:  # e.g. an empty person {}
            continue
        flat = np.asarray(values, dtype=float)
        if flat.ndim != 1 or flat.size % 3:
            raise ValueError(f"{path}: people[{i}].{keypoint_set}: expected x, y, c triplets, got "
                             f"{flat.size} numbers")
        points = flat.reshape(-1, 3)
        undetected = points[:, 2] <= 0
        points[undetected] = [np.nan, np.nan, 0.0]
        out.append(points)
    return out


def _choose_person(people: list[np.ndarray], person, path) -> np.ndarray | None:
    if not people:
        return None
    if person == "best":
        return max(people, key=lambda p: float(np.mean(p[:, 2])))
    if isinstance(person, int) and not isinstance(person, bool):
        return people[person] if person < len(people) else None
    raise ValueError(f"person: expected 'best' or an index, got {person!r}")


def _keypoint_names(convention, n_points: int, keypoint_set: str | None) -> tuple[str, ...]:
    if convention is None:
        if keypoint_set == "pose_keypoints_2d" and n_points == 25:
            convention = "openpose_body25b"
        elif keypoint_set in ("hand_right_keypoints_2d", "hand_left_keypoints_2d") or n_points == 21:
            convention = "hand21"
        elif n_points == 133:
            convention = "coco_wholebody133"
        else:
            return tuple(f"kp_{i}" for i in range(n_points))
    kmap = load_keypoint_map(convention) if isinstance(convention, str) else convention
    if len(kmap.keypoints) != n_points:
        raise ValueError(f"convention '{kmap.name}' has {len(kmap.keypoints)} keypoints, the files "
                         f"have {n_points}")
    return kmap.keypoints


def _stack_frames(per_camera: dict[str, dict[int, np.ndarray | None]], n_points: int) -> np.ndarray:
    first = min(min(f) for f in per_camera.values() if f)
    last = max(max(f) for f in per_camera.values() if f)
    data = np.full((len(per_camera), last - first + 1, n_points, 3), np.nan)
    data[..., 2] = 0.0
    for c, frames in enumerate(per_camera.values()):
        for number, points in frames.items():
            if points is not None:
                data[c, number - first] = points
    return data


def _read_mmpose_source(source: Path, person) -> tuple[dict[int, np.ndarray | None], list | None]:
    if source.is_dir():
        files = sorted(source.glob("*.json"), key=lambda p: natural_key(p.name))
        if not files:
            raise ValueError(f"{source}: no .json files")
        return {_frame_number(p): _choose_instance(_load_json(p), person, p) for p in files}, None
    document = _load_json(source)
    names = None
    if isinstance(document, dict) and "instance_info" in document:
        meta = document.get("meta_info", {})
        id2name = meta.get("keypoint_id2name") if isinstance(meta, dict) else None
        if isinstance(id2name, dict):
            names = [id2name[k] for k in sorted(id2name, key=lambda k: int(k))]
        document = document["instance_info"]
    if not isinstance(document, list):
        raise ValueError(f"{source}: expected a list of frames or instances (MMPose predictions)")
    if document and isinstance(document[0], dict) and "instances" in document[0]:
        frames = {}
        for i, entry in enumerate(document):
            if not isinstance(entry, dict) or "instances" not in entry:
                raise ValueError(f"{source}: [{i}]: expected an object with 'instances'")
            frames[int(entry.get("frame_id", i))] = _choose_instance(entry["instances"], person,
                                                                     f"{source}: [{i}]")
        return frames, names
    return {0: _choose_instance(document, person, source)}, names


def _choose_instance(instances, person, where) -> np.ndarray | None:
    if not isinstance(instances, list):
        raise ValueError(f"{where}: expected a list of instances")
    people = []
    for i, instance in enumerate(instances):
        if not isinstance(instance, dict) or "keypoints" not in instance:
            raise ValueError(f"{where}: instances[{i}]: expected an object with 'keypoints'")
        xy = np.asarray(instance["keypoints"], dtype=float)
        if xy.ndim == 3:  # some versions nest one more level: [[[x, y], ...]]
            xy = xy[0]
        scores = np.asarray(instance.get("keypoint_scores", np.ones(len(xy))), dtype=float).ravel()
        if xy.ndim != 2 or xy.shape[1] != 2 or len(scores) != len(xy):
            raise ValueError(f"{where}: instances[{i}]: expected keypoints [[x, y], ...] and as many "
                             f"keypoint_scores, got {xy.shape} and {scores.shape}")
        people.append(np.c_[xy, scores])
    return _choose_person(people, person, where)


def read_keypoints(path: str | Path, *, fps: float | None = None) -> Keypoints2D:
    """Read keypoints of one recording, choosing the reader from what ``path`` is.

    - ``*.npz``: written by :func:`write_npz`;
    - ``*.csv``: tidy CSV (needs ``fps``);
    - a folder of per-camera subfolders of OpenPose JSON files (needs ``fps``; cameras are the
      subfolder names);
    - a folder of per-camera MMPose JSON prediction files ``<camera>.json`` (needs ``fps``).

    Raises:
        ValueError: naming the path when it is none of these or ``fps`` is missing.
    """
    path = Path(path)

    def need_fps():
        if fps is None:
            raise ValueError(f"{path}: this format carries no frame rate; pass fps")
        return fps

    if path.suffix == ".npz":
        return read_npz(path)
    if path.suffix == ".csv":
        return read_csv(path, fps=need_fps())
    if path.is_dir():
        subfolders = sorted((p for p in path.iterdir() if p.is_dir()), key=lambda p: natural_key(p.name))
        if subfolders:
            return read_openpose({p.name: p for p in subfolders}, fps=need_fps())
        files = sorted(path.glob("*.json"), key=lambda p: natural_key(p.name))
        if files:
            return read_mmpose({p.stem: p for p in files}, fps=need_fps())
    raise ValueError(f"{path}: expected a .npz or .csv file, or a folder of per-camera OpenPose "
                     "folders or MMPose .json files")


def read_recording(model: ArmHandModel, rig: CameraRig, path: str | Path, *, fps: float | None = None,
                   keypoint_map: str | KeypointMap | None = None) -> Keypoints2D:
    """One recording's keypoints ready for either method: read (:func:`read_keypoints`), in the
    rig's camera order, named after the model's markers (mapped with ``keypoint_map`` unless they
    already are).

    Raises:
        ValueError: naming the path when its cameras are not the rig's, or when its keypoints are not
            model markers and no keypoint map is given.
    """
    keypoints = read_keypoints(path, fps=fps)
    if set(keypoints.camera_names) != set(rig.names):
        missing = sorted(set(rig.names) - set(keypoints.camera_names))
        extra = sorted(set(keypoints.camera_names) - set(rig.names))
        raise ValueError(f"{path}: cameras {list(keypoints.camera_names)} are not the calibration's "
                         f"{list(rig.names)}" + (f"; missing {missing}" if missing else "")
                         + (f"; not calibrated {extra}" if extra else ""))
    keypoints = keypoints.select(cameras=rig.names)
    if set(keypoints.keypoint_names) <= set(model.marker_names):
        return keypoints
    if keypoint_map is None:
        raise ValueError(f"{path}: keypoints are not model markers; name a keypoint map (e.g. "
                         "coco_wholebody133, hand21, openpose_body25b, or a map file)")
    return keypoints.to_markers(model, keypoint_map)
