"""Pose estimators' JSON files: OpenPose folders (one file per frame per camera) and MMPose /
RTMPose predictions, read with every person of each frame (:class:`drakehand.instances.Instances2D`)
or with one chosen (``person``: :func:`drakehand.association.choose_person`), and MMPose
predictions written.

Synchronisation of cameras by the files' frame numbers (OpenPose file names, MMPose ``frame_id``),
the ``align`` option:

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

from drakehand.association import choose_person
from drakehand.base.atomic_files import atomic_write_text
from drakehand.base.keypoint_maps import KeypointMap
from drakehand.base.natural_order import natural_key
from drakehand.base.options import check_choice
from drakehand.instances import Instances2D
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import MAX_CONFIDENCE, Keypoints2D

Alignment = Literal["frame_id", "first_frame"]
ALIGNMENTS = get_args(Alignment)
OPENPOSE_SETS = ("pose_keypoints_2d", "hand_right_keypoints_2d", "hand_left_keypoints_2d", "face_keypoints_2d")
_OPENPOSE_SET_SIZES = {"hand_right_keypoints_2d": 21, "hand_left_keypoints_2d": 21, "face_keypoints_2d": 70}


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


def read_openpose(folders: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                  convention: str | KeypointMap | None = None,
                  keypoint_set: str | Sequence[str] | None = None, person: int | str = "auto",
                  align: Alignment = "frame_id", min_camera_coverage: float = 0.5) -> Keypoints2D:
    """Read OpenPose JSON folders with one person chosen per camera and frame.

    ``person``: "auto" (the only person; several in a camera-frame need the calibration: read them
    with :func:`drakehand.io.keypoint_files.read_recording`, which associates the participant
    across views and time), "best" (highest mean score over the sets) or an index into "people".
    The other arguments: :func:`read_openpose_instances`.
    """
    instances = read_openpose_instances(folders, fps=fps, convention=convention, keypoint_set=keypoint_set,
                                        align=align, min_camera_coverage=min_camera_coverage)
    return choose_person(instances, person, where=_where(folders))[0]


def read_openpose_instances(folders: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                            convention: str | KeypointMap | None = None,
                            keypoint_set: str | Sequence[str] | None = None, align: Alignment = "frame_id",
                            min_camera_coverage: float = 0.5) -> Instances2D:
    """Read OpenPose JSON folders, one per camera, one file per frame, every person of each file.

    Args:
        folders: camera name -> folder, or a sequence of folders (named after the folders).
        fps: frames per second.
        convention: a keypoint map (or its name) naming the keypoints in order. Needed for 25-point
            bodies, which are BODY_25 ("openpose_body25") or BODY_25B ("openpose_body25b"); 21-point
            hands default to "hand21".
        keypoint_set: the array(s) of each person to read, concatenated in order (pose, hand_right,
            hand_left, face); default the pose, or pose + right hand + left hand when the
            convention has 67 keypoints ("openpose_body25b_hands", "openpose_body25_hands").
        align, min_camera_coverage: how cameras are synchronised (see the module docstring).

    The frame number of a file is the last number in its name (``cam01.0052.json`` -> 52);
    frames absent from a camera's folder are missing, as are the sets a person lacks; a person
    with none of the sets (``{}``) is not an instance.
    """
    kmap = load_keypoint_map(convention) if isinstance(convention, str) else convention
    if keypoint_set is None:
        keypoint_set = OPENPOSE_SETS[:3] if kmap is not None and len(kmap.keypoints) == 67 else OPENPOSE_SETS[0]
    sets = (keypoint_set,) if isinstance(keypoint_set, str) else tuple(keypoint_set)
    for name in sets:
        if name not in OPENPOSE_SETS:
            raise ValueError(f"keypoint_set: expected some of {list(OPENPOSE_SETS)}, got {name!r}")
    named = _named_folders(folders)
    per_camera: dict[str, dict[int, list[dict]]] = {}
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
            people = _openpose_people(path, sets)
            for person in people:
                for name, points in person.items():
                    if sizes.setdefault(name, len(points)) != len(points):
                        raise ValueError(f"{path}: {name}: expected {sizes[name]} keypoints like the other "
                                         f"files, got {len(points)}")
            frames[number] = people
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

    def joined(person):
        return np.concatenate([person.get(name, np.tile([np.nan, np.nan, 0.0], (sizes[name], 1))) for name in sets])

    per_camera_points = {c: {n: [joined(p) for p in people] for n, people in f.items()} for c, f in per_camera.items()}
    names = _keypoint_names(kmap, n_points, sets[0] if len(sets) == 1 else None)
    data = _stack_frames(per_camera_points, n_points, named, align, min_camera_coverage)
    return Instances2D(data, tuple(named), names, fps)


def read_mmpose(files: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                convention: str | KeypointMap | None = None, person: int | str = "auto",
                align: Alignment = "frame_id", min_camera_coverage: float = 0.5) -> Keypoints2D:
    """Read MMPose / RTMPose JSON predictions with one person chosen per camera and frame
    (``person``: as :func:`read_openpose`; the other arguments: :func:`read_mmpose_instances`)."""
    instances = read_mmpose_instances(files, fps=fps, convention=convention, align=align,
                                      min_camera_coverage=min_camera_coverage)
    return choose_person(instances, person, where=_where(files))[0]


def read_mmpose_instances(files: Mapping[str, str | Path] | Sequence[str | Path], *, fps: float,
                          convention: str | KeypointMap | None = None, align: Alignment = "frame_id",
                          min_camera_coverage: float = 0.5) -> Instances2D:
    """Read MMPose / RTMPose JSON predictions, one file (or folder) per camera, every instance.

    Accepted layouts: a video prediction file (a list of ``{"frame_id", "instances"}``), the
    ``{"meta_info", "instance_info"}`` file of MMPose's demo scripts (keypoint names from its
    ``keypoint_id2name``), or a folder of per-image files (each a list of instances, frame
    number = last number in the file name). Each instance has ``keypoints`` [[x, y], ...] and
    ``keypoint_scores``. ``align``, ``min_camera_coverage``: see the module docstring.
    """
    named = _named_folders(files)
    per_camera: dict[str, dict[int, list[np.ndarray]]] = {}
    n_points = None
    meta_names = None
    for camera, source in named.items():
        frames, names = _read_mmpose_source(Path(source))
        if names is not None:
            meta_names = names
        for number, people in frames.items():
            for points in people:
                if n_points is None:
                    n_points = len(points)
                elif len(points) != n_points:
                    raise ValueError(f"{source}: frame {number}: expected {n_points} keypoints, got {len(points)}")
        per_camera[camera] = frames
    if n_points is None:
        raise ValueError(f"no instances in {list(named.values())}")
    if convention is None and meta_names is not None and len(meta_names) == n_points:
        names = tuple(meta_names)
    else:
        names = _keypoint_names(convention, n_points, None)
    data = _stack_frames(per_camera, n_points, named, align, min_camera_coverage)
    return Instances2D(data, tuple(named), names, fps)


def _where(sources) -> str:
    paths = list(sources.values()) if isinstance(sources, Mapping) else list(sources)
    return str(Path(paths[0]).parent) if paths else "keypoints"


# ---------------------------------------------------------------------------------------------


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


def _stack_frames(per_camera: dict[str, dict[int, list[np.ndarray]]], n_points: int,
                  sources: Mapping[str, Path], align: Alignment, min_coverage: float) -> np.ndarray:
    """(C, F, P, n_points, 3) from each camera's {frame number: [points (n_points, 3) per person]},
    synchronised by ``align``; P the most people of a camera-frame (at least 1)."""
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
    most = max([1] + [len(people) for frames in per_camera.values() for people in frames.values()])
    data = np.full((len(per_camera), span, most, n_points, 3), np.nan)
    data[..., 2] = 0.0
    for c, frames in enumerate(per_camera.values()):
        for number, people in frames.items():
            for p, points in enumerate(people):
                data[c, number - first, p] = points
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


def _read_mmpose_source(source: Path) -> tuple[dict[int, list[np.ndarray]], list | None]:
    """{frame number: [points (n, 3) of each instance]} and the file's keypoint names (or None)."""
    if source.is_dir():
        files = sorted(source.glob("*.json"), key=lambda p: natural_key(p.name))
        if not files:
            raise ValueError(f"{source}: no .json files")
        return {_frame_number(p): _instances(_load_json(p), p) for p in files}, None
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
            frames[number] = _instances(entry["instances"], f"{source}: [{i}]")
        if not frames:
            raise ValueError(f"{source}: no frames")
        return frames, names
    return {0: _instances(document, source)}, names


def _instances(instances, where) -> list[np.ndarray]:
    """The (n, 3) points of each instance of an MMPose list of instances."""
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
    return people
