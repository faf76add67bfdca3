"""Keypoint files in and out: every reader returns a :class:`drakehand.keypoints.Keypoints2D`.

Readers: OpenPose JSON folders (one file per frame per camera), MMPose / RTMPose JSON predictions,
``.npz`` and tidy CSV, and :func:`read_keypoints`, which picks the reader from what a path is.
Writers (atomic): ``.npz``, tidy CSV and MMPose video predictions.

Synchronisation of cameras whose files carry frame numbers (OpenPose file names, MMPose
``frame_id``), the ``align`` option:

- ``"frame_id"`` (default): equal frame numbers are the same instant; a frame a camera lacks is
  missing for that camera. Cameras whose frame numbers barely overlap (less than half of the
  shortest camera's span in common, e.g. one camera numbered from 1000) are an error, as is a
  camera with frames on less than ``min_camera_coverage`` (default half) of the recording's span
  (a truncated file), and a frame number twice in one camera.
- ``"first_frame"``: each camera's first frame is frame 0 (cameras started together, numbered
  from different offsets).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Literal, Mapping, Sequence, get_args

import numpy as np
import pandas as pd

from drakehand.base.atomic_files import atomic_write, atomic_write_text
from drakehand.base.keypoint_maps import KeypointMap, KeypointPlacement
from drakehand.base.locations import is_url, location
from drakehand.base.natural_order import natural_key
from drakehand.base.options import check_choice
from drakehand.camera import CameraRig
from drakehand.io.convention_check import check_convention
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import MAX_CONFIDENCE, Keypoints2D
from drakehand.model import ArmHandModel

CSV_COLUMNS = ("camera", "frame", "keypoint", "u", "v", "confidence")
_CSV_ALIASES = {"camera": ("camera",), "frame": ("frame",),
                "keypoint": ("keypoint", "landmark", "name", "id", "landmark_id"),
                "u": ("u", "x"), "v": ("v", "y"), "confidence": ("confidence", "visibility", "score", "likelihood")}
DEFAULT_CONFIDENCE = 1.0  # the score of a present keypoint where a detector gives none
Alignment = Literal["frame_id", "first_frame"]
ALIGNMENTS = get_args(Alignment)
_OPENPOSE_SET_SIZES = {"hand_right_keypoints_2d": 21, "hand_left_keypoints_2d": 21, "face_keypoints_2d": 70}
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
                  keypoint_set: str | Sequence[str] | None = None, person: int | str = "best",
                  align: Alignment = "frame_id", min_camera_coverage: float = 0.5) -> Keypoints2D:
    """Read OpenPose JSON folders, one per camera, one file per frame.

    Args:
        folders: camera name -> folder, or a sequence of folders (named after the folders).
        fps: frames per second.
        convention: a keypoint map (or its name) naming the keypoints in order. Needed for 25-point
            bodies, which are BODY_25 ("openpose_body25") or BODY_25B ("openpose_body25b"); 21-point
            hands default to "hand21".
        keypoint_set: the array(s) of each person to read, concatenated in order (pose, hand_right,
            hand_left, face); default the pose, or pose + right hand + left hand when the
            convention has 67 keypoints ("openpose_body25b_hands", "openpose_body25_hands").
        person: "best" (highest mean confidence over the sets) or an index into "people".
        align, min_camera_coverage: how cameras are synchronised (see the module docstring).

    The frame number of a file is the last number in its name (``cam01.0052.json`` -> 52);
    frames absent from a camera's folder are missing, as are the sets a person lacks.
    """
    kmap = load_keypoint_map(convention) if isinstance(convention, str) else convention
    if keypoint_set is None:
        keypoint_set = _OPENPOSE_SETS[:3] if kmap is not None and len(kmap.keypoints) == 67 else _OPENPOSE_SETS[0]
    sets = (keypoint_set,) if isinstance(keypoint_set, str) else tuple(keypoint_set)
    for name in sets:
        if name not in _OPENPOSE_SETS:
            raise ValueError(f"keypoint_set: expected some of {list(_OPENPOSE_SETS)}, got {name!r}")
    named = _named_folders(folders)
    per_camera: dict[str, dict[int, dict | None]] = {}
    sizes: dict[str, int] = {}  # points of each set, from the first file that has it
    for camera, folder in named.items():
        files = sorted(Path(folder).glob("*.json"), key=lambda p: natural_key(p.name))
        if not files:
            raise ValueError(f"{folder}: no .json files (camera '{camera}')")
        frames, file_of = {}, {}
        for path in files:
            number = _frame_number(path)
            if number in file_of:
                raise ValueError(f"{path}: frame {number} of camera '{camera}' again (also {file_of[number].name})")
            file_of[number] = path
            chosen = _choose_person(_openpose_people(path, sets), person, path)
            if chosen is not None:
                for name, points in chosen.items():
                    if sizes.setdefault(name, len(points)) != len(points):
                        raise ValueError(f"{path}: {name}: expected {sizes[name]} keypoints like the other "
                                         f"files, got {len(points)}")
            frames[number] = chosen
        per_camera[camera] = frames
    for name in sets:  # a set nobody showed (e.g. the left hand, never in view) is missing throughout
        if name not in sizes and name in _OPENPOSE_SET_SIZES:
            sizes[name] = _OPENPOSE_SET_SIZES[name]
    if sets[0] == "pose_keypoints_2d" and "pose_keypoints_2d" not in sizes and kmap is not None:
        sizes["pose_keypoints_2d"] = len(kmap.keypoints) - sum(sizes.get(s, 0) for s in sets[1:])
    missing = [name for name in sets if name not in sizes]
    if missing:
        raise ValueError(f"no person with {missing} in any file of {[str(p) for p in named.values()]}")
    n_points = sum(sizes[name] for name in sets)

    def joined(chosen):
        if chosen is None:
            return None
        parts = [chosen.get(name, np.tile([np.nan, np.nan, 0.0], (sizes[name], 1))) for name in sets]
        return np.concatenate(parts)

    per_camera_points = {c: {n: joined(p) for n, p in f.items()} for c, f in per_camera.items()}
    names = _keypoint_names(kmap, n_points, sets[0] if len(sets) == 1 else None)
    data = _stack_frames(per_camera_points, n_points, named, align, min_camera_coverage)
    return Keypoints2D(data, tuple(named), names, fps)


def read_mmpose(files: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                convention: str | KeypointMap | None = None, person: int | str = "best",
                align: Alignment = "frame_id", min_camera_coverage: float = 0.5) -> Keypoints2D:
    """Read MMPose / RTMPose JSON predictions, one file (or folder) per camera.

    Accepted layouts: a video prediction file (a list of ``{"frame_id", "instances"}``), the
    ``{"meta_info", "instance_info"}`` file of MMPose's demo scripts (keypoint names from its
    ``keypoint_id2name``), or a folder of per-image files (each a list of instances, frame
    number = last number in the file name). Each instance has ``keypoints`` [[x, y], ...] and
    ``keypoint_scores``. ``align``, ``min_camera_coverage``: see the module docstring.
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
    data = _stack_frames(per_camera, n_points, named, align, min_camera_coverage)
    return Keypoints2D(data, tuple(named), names, fps)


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
    except RecursionError:  # nesting deeper than Python's parser follows: no detector writes that
        raise ValueError(f"{path}: not keypoint JSON (nested deeper than {sys.getrecursionlimit()} levels)") from None
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error})") from None


def _openpose_people(path: Path, sets: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """Each person of a file: {set name: (n, 3) points} of the sets it has (undetected: NaN, 0)."""
    document = _load_json(path)
    if not isinstance(document, dict) or not isinstance(document.get("people"), list):
        raise ValueError(f"{path}: expected an object with a 'people' list (OpenPose JSON)")
    out = []
    for i, person in enumerate(document["people"]):
        if not isinstance(person, dict):
            raise ValueError(f"{path}: people[{i}]: expected an object")
        arrays = {}
        for name in sets:
            values = person.get(name)
            if not values:  # e.g. an empty person {}, or no hand found
                continue
            flat = _numbers(values, f"{path}: people[{i}].{name}")
            if flat.ndim != 1 or flat.size % 3:
                raise ValueError(f"{path}: people[{i}].{name}: expected x, y, c triplets, got {flat.size} numbers")
            points = flat.reshape(-1, 3)
            _check_scores(points[:, 2], f"{path}: people[{i}].{name}")
            points[points[:, 2] <= 0] = [np.nan, np.nan, 0.0]
            arrays[name] = points
        if arrays:
            out.append(arrays)
    return out


def _choose_person(people: list, person, path):
    """The chosen person of a frame (an (n, 3) array, or a {set: array} dict), or None."""
    if not people:
        return None
    if person == "best":
        def score(p):
            arrays = list(p.values()) if isinstance(p, dict) else [p]
            return float(np.mean(np.concatenate([a[:, 2] for a in arrays])))
        return max(people, key=score)
    if isinstance(person, int) and not isinstance(person, bool):
        return people[person] if person < len(people) else None
    raise ValueError(f"person: expected 'best' or an index, got {person!r}")


def _keypoint_names(convention, n_points: int, keypoint_set: str | None) -> tuple[str, ...]:
    """The names of ``n_points`` keypoints: the convention's, or the one their count implies."""
    if convention is None:
        if keypoint_set == "pose_keypoints_2d" and n_points == 25:
            raise ValueError("25 OpenPose body keypoints are BODY_25 or BODY_25B, whose orders differ: name "
                             "the convention (keypoint map openpose_body25 or openpose_body25b)")
        if keypoint_set in ("hand_right_keypoints_2d", "hand_left_keypoints_2d") or n_points == 21:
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


def _stack_frames(per_camera: dict[str, dict[int, np.ndarray | None]], n_points: int,
                  sources: Mapping[str, Path], align: Alignment, min_coverage: float) -> np.ndarray:
    """(C, F, n_points, 3) from each camera's {frame number: points}, synchronised by ``align``."""
    check_choice("align", align, Alignment)
    for camera, frames in per_camera.items():
        if not frames:
            raise ValueError(f"{sources[camera]}: no frames (camera '{camera}')")
    if align == "first_frame":
        per_camera = {c: {n - min(f): p for n, p in f.items()} for c, f in per_camera.items()}
    spans = {c: (min(f), max(f)) for c, f in per_camera.items()}
    first = min(a for a, _ in spans.values())
    last = max(b for _, b in spans.values())
    common = min(b for _, b in spans.values()) - max(a for a, _ in spans.values()) + 1
    shortest = min(b - a + 1 for a, b in spans.values())
    described = ", ".join(f"'{c}' {a}-{b}" for c, (a, b) in spans.items())
    if len(per_camera) > 1 and common < 0.5 * shortest:
        raise ValueError(f"{sources[next(iter(per_camera))].parent}: the cameras' frame numbers do not line up "
                         f"({described}); if every camera's first frame is the same instant, use "
                         "align='first_frame' (--align first_frame)")
    span = last - first + 1
    for camera, frames in per_camera.items():
        if len(frames) < min_coverage * span:
            raise ValueError(f"{sources[camera]}: camera '{camera}' has {len(frames)} frames where the "
                             f"recording spans {span} ({described}): a truncated file? (min_camera_coverage "
                             f"{min_coverage:g})")
    data = np.full((len(per_camera), span, n_points, 3), np.nan)
    data[..., 2] = 0.0
    for c, frames in enumerate(per_camera.values()):
        for number, points in frames.items():
            if points is not None:
                data[c, number - first] = points
    return data


def _numbers(value, where: str) -> np.ndarray:
    """A nested list of numbers as a float array, or a ValueError naming ``where``."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected numbers, got {str(value)[:60]}") from None
    return array


def _check_scores(scores: np.ndarray, where: str) -> None:
    bad = (scores < 0) | (scores > MAX_CONFIDENCE)
    if np.any(bad):
        raise ValueError(f"{where}: expected scores in [0, {MAX_CONFIDENCE:g}], got {scores[bad][0]:g}")


def _read_mmpose_source(source: Path, person) -> tuple[dict[int, np.ndarray | None], list | None]:
    if source.is_dir():
        files = sorted(source.glob("*.json"), key=lambda p: natural_key(p.name))
        if not files:
            raise ValueError(f"{source}: no .json files")
        return {_frame_number(p): _choose_instance(_load_json(p), person, p) for p in files}, None
    document = _load_json(source)
    names = None
    video = isinstance(document, dict) and "instance_info" in document
    if video:
        meta = document.get("meta_info", {})
        id2name = meta.get("keypoint_id2name") if isinstance(meta, dict) else None
        if isinstance(id2name, dict):
            if not all(str(k).isdigit() for k in id2name):
                raise ValueError(f"{source}: meta_info.keypoint_id2name: expected keys 0, 1, 2, ..., got "
                                 f"{list(id2name)[:5]}")
            names = [str(id2name[k]) for k in sorted(id2name, key=int)]
        document = document["instance_info"]
    if not isinstance(document, list):
        raise ValueError(f"{source}: expected a list of frames or instances (MMPose predictions)")
    if video or (document and isinstance(document[0], dict) and "instances" in document[0]):
        frames = {}
        for i, entry in enumerate(document):
            if not isinstance(entry, dict) or "instances" not in entry:
                raise ValueError(f"{source}: [{i}]: expected an object with 'instances'")
            number = entry.get("frame_id", i)
            if isinstance(number, bool) or not isinstance(number, int) or number < 0:
                raise ValueError(f"{source}: [{i}].frame_id: expected an integer >= 0, got {number!r}")
            if number in frames:
                raise ValueError(f"{source}: [{i}].frame_id: frame {number} appears twice")
            frames[number] = _choose_instance(entry["instances"], person, f"{source}: [{i}]")
        if not frames:
            raise ValueError(f"{source}: no frames")
        return frames, names
    return {0: _choose_instance(document, person, source)}, names


def _choose_instance(instances, person, where) -> np.ndarray | None:
    if not isinstance(instances, list):
        raise ValueError(f"{where}: expected a list of instances")
    people = []
    for i, instance in enumerate(instances):
        if not isinstance(instance, dict) or "keypoints" not in instance:
            raise ValueError(f"{where}: instances[{i}]: expected an object with 'keypoints'")
        xy = _numbers(instance["keypoints"], f"{where}: instances[{i}].keypoints")
        if xy.ndim == 3:  # some versions nest one more level: [[[x, y], ...]]
            xy = xy[0]
        scores = (_numbers(instance["keypoint_scores"], f"{where}: instances[{i}].keypoint_scores").ravel()
                  if "keypoint_scores" in instance else np.ones(len(xy) if xy.ndim else 0))  # (a number: refused below)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(scores) != len(xy):
            raise ValueError(f"{where}: instances[{i}]: expected keypoints [[x, y], ...] and as many "
                             f"keypoint_scores, got {xy.shape} and {scores.shape}")
        _check_scores(scores, f"{where}: instances[{i}].keypoint_scores")
        people.append(np.c_[xy, scores])
    return _choose_person(people, person, where)


def read_keypoints(path: str | Path, *, fps: float | None = None, align: Alignment = "frame_id",
                   convention: str | KeypointMap | None = None) -> Keypoints2D:
    """Read keypoints of one recording, choosing the reader from what ``path`` is.

    - ``*.npz``: written by :func:`write_npz`;
    - ``*.csv``: a long-format table (:func:`read_csv`; needs ``fps``);
    - a folder of per-camera subfolders of OpenPose JSON files (needs ``fps``; cameras are the
      subfolder names);
    - a folder of per-camera MMPose JSON prediction files ``<camera>.json`` (needs ``fps``).

    ``align``: how the cameras of OpenPose and MMPose files are synchronised (module docstring).
    ``convention``: the keypoint map naming the keypoints in order where the files do not (OpenPose,
    CSV indices); it also sets the order of a CSV's keypoints.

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
        return read_npz(path)
    if path.suffix == ".csv":
        return read_csv(path, fps=need_fps(), convention=convention)
    if path.is_dir():
        subfolders = sorted((p for p in path.iterdir() if p.is_dir()), key=lambda p: natural_key(p.name))
        if subfolders:
            return _wrap(path, lambda: read_openpose({p.name: p for p in subfolders}, fps=need_fps(),
                                                     align=align, convention=convention))
        files = sorted(path.glob("*.json"), key=lambda p: natural_key(p.name))
        if files:
            return read_mmpose({p.stem: p for p in files}, fps=need_fps(), align=align, convention=convention)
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
                   camera_names: Mapping[str, str] | None = None) -> Keypoints2D:
    """One recording's keypoints ready for either method: read (:func:`read_keypoints`) from every
    part of ``source`` (:func:`keypoint_sources`), each part's cameras matched to the rig
    (:func:`match_camera_names`, ``camera_names`` for explicit pairs) and put in its order, named
    after the model's markers with the part's keypoint map (unless they already are), and the
    parts merged (:meth:`Keypoints2D.merge_observations`: each marker from the first part that saw it).

    Raises:
        ValueError: naming the path when its cameras are not the rig's, when its keypoints are not
            model markers and no keypoint map is given, when they fit the model's bones far better
            in a neighbouring shipped order (``drakehand.io.convention_check``), or when parts do
            not share frames.
    """
    parts = keypoint_sources(source, keypoint_map) if not isinstance(keypoint_map, KeypointMap) else [
        (Path(source), keypoint_map)]
    mapped = []
    for path, part_map in parts:
        keypoints = read_keypoints(path, fps=fps, align=align, convention=part_map)
        match = match_camera_names(keypoints.camera_names, rig.names, camera_names)
        if set(match.values()) != set(rig.names) or len(match) != len(keypoints.camera_names):
            missing = sorted(set(rig.names) - set(match.values()))
            extra = sorted(set(keypoints.camera_names) - set(match))
            raise ValueError(f"{path}: cameras {list(keypoints.camera_names)} are not the calibration's "
                             f"{list(rig.names)}" + (f"; missing {missing}" if missing else "")
                             + (f"; not calibrated {extra}" if extra else "")
                             + " (name the pairs with camera_names / --camera-names FOUND=CALIBRATED,...)")
        keypoints = Keypoints2D(keypoints.data, tuple(match[c] for c in keypoints.camera_names),
                                keypoints.keypoint_names, keypoints.fps).select(cameras=rig.names)
        if not set(keypoints.keypoint_names) <= set(model.marker_names):
            if part_map is None:
                raise ValueError(f"{path}: keypoints are not model markers; name a keypoint map (e.g. "
                                 "coco_wholebody133, mediapipe_holistic75, openpose_body25b, hand21, or a map "
                                 "file)")
            part_map = part_map if isinstance(part_map, KeypointMap) else load_keypoint_map(part_map)
            check_convention(model, rig, keypoints, part_map, str(path))
            keypoints = keypoints.to_markers(model, part_map)
        mapped.append((path, keypoints))
    if len(mapped) == 1:
        return mapped[0][1]
    frames = {k.n_frames for _, k in mapped}
    if len(frames) != 1:
        raise ValueError(f"{source}: its parts have different frame counts "
                         f"{[(str(p), k.n_frames) for p, k in mapped]}")
    return Keypoints2D.merge_observations(*(_as_markers(model, k) for _, k in mapped))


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
