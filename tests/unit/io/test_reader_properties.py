"""Property-based tests of the keypoint and calibration readers: valid data round-trips exactly; any
document is read or refused with a ValueError (a one-line message), never another exception; and a
read that succeeds returns the values written.

The last needs documents a reader can accept, which random JSON or TOML almost never is: so besides
random documents, the strategies build well-formed MMPose / OpenPose documents and calibration field
values and corrupt some of them (wrong types, NaN and infinities, missing keys, extra nesting). Each
document is also read by a small model of its format written here (``expected_*``), which says what
the reader must return, that it must refuse, or that the format leaves it open (``Unspecified``).
"""

import json
import math
import warnings

import cv2
import numpy as np
import pytest
import tomli_w
import tomllib
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drakehand.io.calibration import read_calibration, write_calibration
from drakehand.io.keypoint_files import read_csv, read_mmpose, read_npz, read_openpose, write_csv, write_npz
from drakehand.keypoints import Keypoints2D
from tests.unit.io.test_calibration import make_rig

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
NEAR_VALID = settings(SETTINGS, max_examples=100)
NAN, INF = float("nan"), float("inf")
MAX_SCORE = 10.0  # drakehand.keypoints.MAX_CONFIDENCE, written out: larger scores are a misread file


class Refused(Exception):
    """The document breaks a rule of its format: the reader must refuse it."""


class Unspecified(Exception):
    """The format leaves open what the reader makes of this document (the test checks only that it
    is read or refused with a ValueError)."""


def _read_or_refuse(read):
    """The reader's result, or None where it refused with a one-line ValueError."""
    try:
        return read()
    except ValueError as error:
        assert str(error) and "\n" not in str(error).strip()
        return None


def _check(read, expected, must_read: bool):
    """Read; a refusal where ``expected`` raises Refused, else (where the read succeeds, or must)
    the values ``expected()`` computes from the document."""
    try:
        values = expected()
    except Unspecified:
        _read_or_refuse(read)
        return None
    except Refused:
        assert _read_or_refuse(read) is None, "the reader accepted a document its format refuses"
        return None
    result = _read_or_refuse(read)
    assert result is not None or not must_read, "the reader refused a well-formed document"
    return result, values


# ------------------------------------------------------------------------------------------------
# A model of the keypoint formats


def _scalar(value) -> float:
    """A coordinate or score: a number, null for a missing one."""
    if value is None:
        return NAN
    if isinstance(value, bool) or (isinstance(value, str) and value != "x"):
        raise Unspecified  # numpy reads true as 1 and "1.5" as 1.5
    if isinstance(value, (int, float)):
        return float(value)
    raise Refused  # a word, a list or an object where a number belongs


def _is_pairs(value) -> bool:
    return (isinstance(value, list) and len(value) > 0
            and all(isinstance(p, list) and len(p) == 2 and not any(isinstance(v, (list, dict)) for v in p)
                    for p in value))


def _mmpose_instance(instance):
    """An MMPose instance: (xy (K, 2), scores (K,)); keypoints may be nested one more level."""
    if not isinstance(instance, dict) or "keypoints" not in instance:
        raise Refused
    value = instance["keypoints"]
    if isinstance(value, list) and len(value) == 1 and _is_pairs(value[0]):
        value = value[0]
    elif isinstance(value, list) and len(value) > 1 and all(_is_pairs(v) for v in value):
        raise Unspecified  # several nested lists of points: the reader keeps the first
    if not _is_pairs(value):
        raise Refused
    xy = np.array([[_scalar(v) for v in p] for p in value])
    if "keypoint_scores" not in instance:
        return xy, np.ones(len(xy))  # no scores: as sure as the best detections
    scores = instance["keypoint_scores"]
    if isinstance(scores, list) and len(scores) == 1 and isinstance(scores[0], list):
        scores = scores[0]
    if isinstance(scores, dict) or scores == "x":
        raise Refused
    if not isinstance(scores, list) or any(isinstance(s, list) for s in scores):
        raise Unspecified  # other shapes of scores are flattened
    if any(isinstance(s, dict) for s in scores):
        raise Refused
    scores = np.array([_scalar(s) for s in scores])
    if len(scores) != len(xy) or np.any((scores < 0) | (scores > MAX_SCORE)):  # (NaN compares False)
        raise Refused
    return xy, scores


def _best(people):
    """The people the highest mean score picks (any of equal means; one whose mean is NaN may be
    picked too), as (K, 3) points with missing ones (score <= 0 or NaN, coordinates not finite) NaN, 0."""
    if not people:
        return None
    means = [float(np.mean(scores)) for _, scores in people]
    top = max((m for m in means if not math.isnan(m)), default=NAN)
    chosen = []
    for (xy, scores), mean in zip(people, means):
        if mean == top or math.isnan(mean):
            points = np.c_[xy, scores]
            missing = ~(scores > 0) | ~np.isfinite(xy).all(axis=1)
            points[missing] = [NAN, NAN, 0.0]
            chosen.append(points)
    if len({len(p) for p in chosen}) > 1:
        raise Unspecified
    return chosen


def _stack(per_camera):
    """{camera: {frame number: candidate points or None}} -> (n_points, first frame, frames span)."""
    sizes = [len(c[0]) for frames in per_camera.values() for c in frames.values() if c is not None]
    if not sizes:
        raise Refused  # no instance (person) in any file
    if len(set(sizes)) > 1:
        raise Refused  # frames with different numbers of keypoints
    numbers = [n for frames in per_camera.values() for n in frames]
    return sizes[0], min(numbers), max(numbers) - min(numbers) + 1


def _default_names(n_points):
    if n_points in (21, 25, 133):
        raise Unspecified  # hand21 / coco_wholebody133 names, or BODY_25 vs BODY_25B
    return tuple(f"kp_{i}" for i in range(n_points))


def expected_mmpose(documents):
    """{camera: document} -> (names or None where they follow a keypoint map, {camera: {frame
    number: candidates or None}}, n_points, first frame, span)."""
    per_camera, meta_names = {}, None
    for camera, document in documents.items():
        video = isinstance(document, dict) and "instance_info" in document
        if video:
            meta = document.get("meta_info", {})
            id2name = meta.get("keypoint_id2name") if isinstance(meta, dict) else None
            if isinstance(id2name, dict):
                if not all(k.isdigit() for k in id2name):
                    raise Refused
                if not all(k.isascii() for k in id2name):
                    raise Unspecified
                meta_names = [str(id2name[k]) for k in sorted(id2name, key=int)]
            document = document["instance_info"]
        if not isinstance(document, list):
            raise Refused
        if video or (document and isinstance(document[0], dict) and "instances" in document[0]):
            frames = {}
            for i, entry in enumerate(document):
                if not isinstance(entry, dict) or "instances" not in entry:
                    raise Refused
                number = entry.get("frame_id", i)
                if isinstance(number, bool) or not isinstance(number, int) or number < 0 or number in frames:
                    raise Refused
                if not isinstance(entry["instances"], list):
                    raise Refused
                frames[number] = _best([_mmpose_instance(x) for x in entry["instances"]])
            if not frames:
                raise Refused
        else:  # one image: a list of instances
            frames = {0: _best([_mmpose_instance(x) for x in document])}
        per_camera[camera] = frames
    n_points, first, span = _stack(per_camera)
    if meta_names is not None and len(meta_names) == n_points:
        if len(set(meta_names)) != n_points:
            raise Refused  # keypoint names must be unique
        names = tuple(meta_names)
    else:
        names = _default_names(n_points)
    return names, per_camera, n_points, first, span


def expected_openpose(documents):
    """{camera: [(frame number, document)]} -> as :func:`expected_mmpose` (the pose of each person)."""
    per_camera = {}
    for camera, files in documents.items():
        frames = {}
        for number, document in files:
            if not isinstance(document, dict) or not isinstance(document.get("people"), list):
                raise Refused
            people = []
            for person in document["people"]:
                if not isinstance(person, dict):
                    raise Refused
                values = person.get("pose_keypoints_2d")
                if values is None or values == []:
                    continue  # no pose found for this person
                if not values:
                    raise Unspecified  # 0, false, "" or {}: read as no pose
                if not isinstance(values, list) or any(isinstance(v, (list, dict)) for v in values):
                    raise Refused
                flat = np.array([_scalar(v) for v in values])
                if flat.size % 3:
                    raise Refused
                points = flat.reshape(-1, 3)
                if np.any((points[:, 2] < 0) | (points[:, 2] > MAX_SCORE)):
                    raise Refused
                people.append((points[:, :2], points[:, 2]))
            frames[number] = _best(people)
        per_camera[camera] = frames
    n_points, first, span = _stack(per_camera)
    if n_points == 25:
        raise Refused  # BODY_25 or BODY_25B: the convention must be named
    return _default_names(n_points), per_camera, n_points, first, span


def _assert_keypoints(result, expected):
    names, per_camera, n_points, first, span = expected
    assert result.camera_names == tuple(per_camera)
    assert result.keypoint_names == names
    assert result.data.shape == (len(per_camera), span, n_points, 3)
    for c, frames in enumerate(per_camera.values()):
        for f in range(span):
            candidates = frames.get(first + f)
            got = result.data[c, f]
            if candidates is None:  # a frame absent, or with nobody in it: missing
                assert np.isnan(got[:, :2]).all() and (got[:, 2] == 0).all(), (c, f, got)
            else:
                assert any(np.array_equal(got, p, equal_nan=True) for p in candidates), (c, f, got, candidates)


def check_mmpose(folder, documents, must_read=False):
    for camera, document in documents.items():
        (folder / f"{camera}.json").write_text(json.dumps(document))
    documents = {c: json.loads((folder / f"{c}.json").read_text()) for c in documents}  # as the reader sees them
    outcome = _check(lambda: read_mmpose({c: folder / f"{c}.json" for c in documents}, fps=30, person="best"),
                     lambda: expected_mmpose(documents), must_read)
    if outcome is not None and outcome[0] is not None:
        _assert_keypoints(*outcome)


def openpose_file(number):
    return f"f_{number:012d}_keypoints.json"


def check_openpose(folder, documents, must_read=False):
    for camera, files in documents.items():
        (folder / camera).mkdir()
        for number, document in files:
            (folder / camera / openpose_file(number)).write_text(json.dumps(document))
    documents = {c: [(n, json.loads((folder / c / openpose_file(n)).read_text())) for n, _ in files]
                 for c, files in documents.items()}
    outcome = _check(lambda: read_openpose({c: folder / c for c in documents}, fps=30, person="best"),
                     lambda: expected_openpose(documents), must_read)
    if outcome is not None and outcome[0] is not None:
        _assert_keypoints(*outcome)


# ------------------------------------------------------------------------------------------------
# Near-valid documents: well-formed, then some corrupted

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)
BAD_VALUES = st.sampled_from(["x", None, True, {}, [], [1.0, 2.0], NAN, INF, -INF, -1, 0, 11.0, 1e9, 0.5, 3])


def _paths(tree, path=()):
    yield path
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for key, child in items:
        yield from _paths(child, (*path, key))


@st.composite
def corrupted(draw, tree, depth=1):
    """``tree`` with up to two changes (a value replaced by a wrong one, a key or item removed, a value
    nested one more level) at least ``depth`` levels down, and whether it was changed."""
    n = draw(st.sampled_from([0, 1, 1, 2]))
    tree = json.loads(json.dumps(tree))  # a copy
    for _ in range(n):
        paths = [p for p in _paths(tree) if len(p) >= depth]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = tree
        for key in path[:-1]:
            parent = parent[key]
        kind = draw(st.sampled_from(["replace", "remove", "nest"]))
        if kind == "replace":
            parent[path[-1]] = draw(BAD_VALUES | json_values)
        elif kind == "remove":
            del parent[path[-1]]
        else:
            parent[path[-1]] = [parent[path[-1]]]
    return tree, n > 0


coordinates = st.floats(-200, 3000, allow_nan=False).map(lambda v: round(v, 3))
scores = st.floats(0, 1.2).map(lambda v: round(v, 4))


@st.composite
def detections(draw, n_cameras, n_points, numbers):
    """{camera: {frame number: [(points [[x, y], ...], scores)] per person}}, someone somewhere."""
    out = {}
    for c in range(n_cameras):
        out[f"cam_{c}"] = {n: [(draw(st.lists(st.tuples(coordinates, coordinates).map(list), min_size=n_points,
                                               max_size=n_points)),
                                 draw(st.lists(scores, min_size=n_points, max_size=n_points)))
                                for _ in range(draw(st.integers(0, 2)))] for n in numbers}
    first = out["cam_0"][numbers[0]]
    if not first:
        first.append(([[10.0, 20.0]] * n_points, [0.9] * n_points))
    return out


@st.composite
def mmpose_documents(draw):
    n_cameras, n_points = draw(st.integers(1, 2)), draw(st.integers(1, 4))
    start = draw(st.sampled_from([0, 7]))
    numbers = list(range(start, start + draw(st.integers(1, 3))))
    layout = draw(st.sampled_from(["video", "meta", "meta with names"]))
    documents = {}
    for camera, frames in draw(detections(n_cameras, n_points, numbers)).items():
        frames = [{"frame_id": n, "instances": [{"keypoints": xy, "keypoint_scores": s, "bbox": [[0, 0, 1, 1]]}
                                                for xy, s in people]} for n, people in frames.items()]
        if layout == "video":
            documents[camera] = frames
        else:
            meta = {"dataset_name": "test"}
            if layout == "meta with names":
                meta["keypoint_id2name"] = {str(i): f"point {i}" for i in range(n_points)}
            documents[camera] = {"meta_info": meta, "instance_info": frames}
    return draw(corrupted(documents))


@st.composite
def openpose_documents(draw):
    n_cameras, n_points = draw(st.integers(1, 2)), draw(st.integers(1, 4))
    start = draw(st.sampled_from([0, 7]))
    numbers = list(range(start, start + draw(st.integers(1, 3))))
    documents = {}
    for camera, frames in draw(detections(n_cameras, n_points, numbers)).items():
        documents[camera] = [
            [n, {"version": 1.3, "people": [{"person_id": [-1],
                                             "pose_keypoints_2d": [v for (x, y), c in zip(xy, s) for v in (x, y, c)],
                                             "hand_right_keypoints_2d": []} for xy, s in people]}]
            for n, people in frames.items()]
    tree, changed = draw(corrupted({c: [d for _, d in files] for c, files in documents.items()}, depth=3))
    # the frame numbers are file names, not part of the document
    return {c: [(n, d) for (n, _), d in zip(documents[c], tree[c])] for c in tree}, changed


# ------------------------------------------------------------------------------------------------
# Keypoints


@st.composite
def keypoints(draw):
    C, F, K = draw(st.integers(1, 3)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    uv = draw(st.lists(st.floats(-500, 3000, allow_nan=False), min_size=C * F * K * 2, max_size=C * F * K * 2))
    confidence = draw(st.lists(st.sampled_from([0.0, 0.1, 0.5, 0.99, 1.0, 1.3]), min_size=C * F * K,
                               max_size=C * F * K))
    data = np.concatenate([np.reshape(uv, (C, F, K, 2)), np.reshape(confidence, (C, F, K, 1))], axis=-1)
    return Keypoints2D(data, tuple(f"cam_{i}" for i in range(C)), tuple(f"k{i}" for i in range(K)), 30.0)


@SETTINGS
@given(kp=keypoints())
def test_npz_and_csv_round_trip_exactly(tmp_path_factory, kp):
    folder = tmp_path_factory.mktemp("rt")
    back = read_npz(write_npz(kp, folder / "k.npz"))
    np.testing.assert_array_equal(back.data, kp.data)
    back = read_csv(write_csv(kp, folder / "k.csv"), fps=30.0, camera_names=kp.camera_names,
                    keypoint_names=kp.keypoint_names, n_frames=kp.n_frames)
    np.testing.assert_array_equal(back.data, kp.data)


@NEAR_VALID
@given(documents=mmpose_documents())
def test_a_near_valid_mmpose_document_is_refused_or_read_as_written(tmp_path_factory, documents):
    """Each frame holds the chosen instance's keypoints and scores (the highest mean score), its
    missing keypoints NaN with score 0; a well-formed document is read."""
    documents, changed = documents
    check_mmpose(tmp_path_factory.mktemp("mm"), documents, must_read=not changed)


@NEAR_VALID
@given(documents=openpose_documents())
def test_a_near_valid_openpose_document_is_refused_or_read_as_written(tmp_path_factory, documents):
    documents, changed = documents
    check_openpose(tmp_path_factory.mktemp("op"), documents, must_read=not changed)


@SETTINGS
@given(document=json_values)
def test_any_mmpose_document_is_read_or_refused(tmp_path_factory, document):
    check_mmpose(tmp_path_factory.mktemp("mm"), {"cam_1": document})


@SETTINGS
@given(instances=json_values, frame_id=json_values)
def test_any_mmpose_frame_is_read_or_refused(tmp_path_factory, instances, frame_id):
    document = {"meta_info": {}, "instance_info": [{"frame_id": frame_id, "instances": instances}]}
    check_mmpose(tmp_path_factory.mktemp("mf"), {"cam_1": document})


@SETTINGS
@given(document=json_values)
def test_any_openpose_document_is_read_or_refused(tmp_path_factory, document):
    check_openpose(tmp_path_factory.mktemp("op"), {"cam_1": [(0, document)]})


def test_the_keypoint_model_here_reads_a_document_as_its_format_says(tmp_path):
    """The model the properties compare with, on a document worked by hand (and the reader agrees):
    the instance of higher mean score, a score of 0 and a null coordinate missing, scores 1 where
    none are given, an absent frame missing."""
    documents = {"cam_1": [{"frame_id": 4, "instances": [
        {"keypoints": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], "keypoint_scores": [0.2, 0.2, 0.2]},
        {"keypoints": [[7.0, 8.0], [None, 10.0], [11.0, 12.0]], "keypoint_scores": [0.0, 0.9, 0.8]}]},
        {"frame_id": 6, "instances": [{"keypoints": [[[13.0, 14.0], [15.0, 16.0], [17.0, 18.0]]]}]}]}
    names, per_camera, n_points, first, span = expected_mmpose(documents)
    assert (names, n_points, first, span) == (("kp_0", "kp_1", "kp_2"), 3, 4, 3)
    assert len(per_camera["cam_1"][4]) == 1 and 5 not in per_camera["cam_1"]
    np.testing.assert_array_equal(per_camera["cam_1"][4][0], [[NAN, NAN, 0], [NAN, NAN, 0], [11, 12, 0.8]])
    np.testing.assert_array_equal(per_camera["cam_1"][6][0], [[13, 14, 1], [15, 16, 1], [17, 18, 1]])
    check_mmpose(tmp_path, documents, must_read=True)


# ------------------------------------------------------------------------------------------------
# Calibrations

UNITS = {"m": 1.0, "mm": 1e-3}  # metres per unit, as the module docstring of drakehand.io.calibration says
CAMERA_FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation", "fisheye")


def _number(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Refused
    return float(value)


def _numbers(value, shape) -> np.ndarray:
    if len(shape) == 2:
        if not isinstance(value, list) or len(value) != shape[0]:
            raise Refused
        return np.array([_numbers(row, shape[1:]) for row in value])
    if not isinstance(value, list) or len(value) != shape[0]:
        raise Refused
    return np.array([_number(v) for v in value])


def _expected_camera(key, table, unit):
    """One camera table -> (name, K, distortion, R_CW, p_CW, image_size), by the format's rules."""
    name = table.get("name", key)
    if not isinstance(name, str):
        raise Refused
    for field in ("size", "matrix", "distortions", "rotation", "translation"):
        if field not in table:
            raise Refused
    size = _numbers(table["size"], (2,))
    K = _numbers(table["matrix"], (3, 3))
    distortion = table["distortions"]
    if not isinstance(distortion, list):
        raise Refused
    distortion = np.array([_number(v) for v in distortion])
    if distortion.size > 5:
        if np.any(distortion[5:] != 0):
            raise Refused  # rational / thin-prism terms
        distortion = distortion[:5]
    if distortion.size not in (4, 5):
        raise Refused
    rotation = table["rotation"]
    if isinstance(rotation, list) and len(rotation) == 3 and all(isinstance(r, list) for r in rotation):
        R = _numbers(rotation, (3, 3))
        if not (np.all(np.isfinite(R)) and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
            raise Refused
    else:
        R, _ = cv2.Rodrigues(_numbers(rotation, (3,)))
    translation = _numbers(table["translation"], (3,))
    if not all(np.all(np.isfinite(v)) for v in (size, K, distortion, R, translation)):
        raise Refused
    width, height = size
    if not (width >= 1 and height >= 1 and width == round(width) and height == round(height)):
        raise Refused
    diagonal = math.hypot(width, height)
    if not (0.05 * diagonal <= K[0, 0] <= 50 * diagonal and 0.05 * diagonal <= K[1, 1] <= 50 * diagonal):
        raise Refused  # implausible focal lengths
    if not (-0.5 * width <= K[0, 2] <= 1.5 * width and -0.5 * height <= K[1, 2] <= 1.5 * height):
        raise Refused  # principal point far outside the image
    if not np.allclose(K[2], [0, 0, 1]) or K[0, 1] != 0:
        raise Refused  # not an intrinsic matrix, or skew
    fisheye = table.get("fisheye", False)
    if fisheye is not False:
        raise Refused
    if distortion.size == 4:
        distortion = np.r_[distortion, 0.0]
    return name, K, distortion, R, translation * UNITS[unit], (int(width), int(height))


def expected_calibration(document, unit):
    """A calibration document -> {name: camera values}."""
    cameras = [_expected_camera(key, table, unit) for key, table in document.items() if key != "metadata"]
    names = [c[0] for c in cameras]
    if len(set(names)) != len(names):
        raise Refused  # duplicate camera names
    centres = [-R.T @ p for _, _, _, R, p, _ in cameras]
    spread = float(np.linalg.norm(centres[0] - centres[1]))  # two cameras
    if not 0.05 <= spread <= 50.0:
        raise Refused  # a rig implausible for the unit stated
    return {c[0]: c for c in cameras}


def check_calibration(path, document, unit, must_read=False):
    path.write_text(tomli_w.dumps(document))
    document = tomllib.loads(path.read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown extra fields are warned about and ignored
        outcome = _check(lambda: read_calibration(path, unit=unit), lambda: expected_calibration(document, unit),
                         must_read)
    if outcome is None or outcome[0] is None:
        return
    rig, expected = outcome
    assert sorted(rig.names) == sorted(expected)
    for camera in rig:
        name, K, distortion, R, p, size = expected[camera.name]
        np.testing.assert_array_equal(camera.K, K)
        np.testing.assert_array_equal(camera.distortion, distortion)
        np.testing.assert_array_equal(camera.R_CW, R)
        np.testing.assert_array_equal(camera.p_CW, p)
        assert camera.image_size == size


def _rotation_matrix(v):
    return cv2.Rodrigues(np.array(v, float))[0].tolist()


def well_formed_values(unit):
    """Values each camera field may hold (some implausible for the rest of the camera: refused)."""
    length = 1.0 / UNITS[unit]
    whole = st.integers(500, 4096)
    rodrigues = st.lists(st.floats(-3, 3), min_size=3, max_size=3)
    return {
        "name": st.text("abcdefgh_-0123456789", min_size=1, max_size=8),
        "size": st.tuples(whole, whole).map(lambda s: [float(s[0]), float(s[1])]) | st.tuples(whole, whole).map(list),
        "matrix": st.tuples(st.floats(100, 6000), st.floats(100, 6000), st.floats(-200, 2500),
                            st.floats(-200, 2000)).map(lambda k: [[k[0], 0.0, k[2]], [0.0, k[1], k[3]],
                                                                  [0.0, 0.0, 1.0]]),
        "distortions": st.lists(st.floats(-0.5, 0.5), min_size=4, max_size=5)
        | st.lists(st.floats(-0.5, 0.5), min_size=5, max_size=5).map(lambda d: d + [0.0, 0.0, 0.0]),
        "rotation": rodrigues | rodrigues.map(_rotation_matrix),
        "translation": st.lists(st.floats(-3 * length, 3 * length), min_size=3, max_size=3),
        "fisheye": st.just(False),
        "CreationDate": st.just("2024-01-01"),
    }


field_corruptions = st.sampled_from(["x", True, 0, -1, 1000.5, NAN, INF, -INF, [], [1.0], {"a": 1}, [[1.0, 2.0]]])


@st.composite
def calibration_changes(draw):
    """One field of one camera of a two-camera calibration written anew: a well-formed value (possibly
    nested one more level, or with one entry replaced by a wrong one or NaN), a wrong value, or none."""
    unit = draw(st.sampled_from(["m", "mm"]))
    field = draw(st.sampled_from([*CAMERA_FIELDS, "CreationDate"]))
    key = f"cam_{draw(st.integers(0, 1))}"
    value = draw(well_formed_values(unit)[field])
    change = draw(st.sampled_from(["none", "none", "none", "entry", "nan", "nest", "replace", "remove"]))
    if change in ("entry", "nan") and isinstance(value, list) and value:
        value = json.loads(json.dumps(value))
        parent = value if not isinstance(value[0], list) else value[draw(st.integers(0, len(value) - 1))]
        parent[draw(st.integers(0, len(parent) - 1))] = NAN if change == "nan" else draw(field_corruptions)
    elif change == "nest":
        value = [value]
    elif change == "replace":
        value = draw(field_corruptions)
    return unit, key, field, value, change


@NEAR_VALID
@given(change=calibration_changes())
def test_a_near_valid_calibration_is_refused_or_read_as_written(tmp_path_factory, change):
    """Each field of each camera as written (translations in the unit stated, converted to metres),
    the other camera unchanged; values breaking the format or the rig's plausibility refused."""
    unit, key, field, value, change = change
    path = tmp_path_factory.mktemp("cal") / "c.toml"
    write_calibration(make_rig(2), path, unit=unit)
    document = tomllib.loads(path.read_text())
    if change == "remove":
        document[key].pop(field, None)
    else:
        document[key][field] = value
    check_calibration(path, document, unit, must_read=change == "none")


def test_a_nan_in_any_entry_of_any_camera_field_is_refused(tmp_path):
    """Every entry of size, matrix, distortions, rotation (vector and matrix) and translation, NaN in
    turn in either camera: refused, as the model here says."""
    write_calibration(make_rig(2), tmp_path / "c.toml")
    written = tomllib.loads((tmp_path / "c.toml").read_text())
    written["cam_1"]["rotation"] = _rotation_matrix(written["cam_1"]["rotation"])
    cases = 0
    for key in ("cam_0", "cam_1"):
        for field in ("size", "matrix", "distortions", "rotation", "translation"):
            shape = np.shape(written[key][field])
            for index in np.ndindex(shape):
                document = json.loads(json.dumps(written))
                entry = document[key][field]
                for i in index[:-1]:
                    entry = entry[i]
                entry[index[-1]] = NAN
                check_calibration(tmp_path / "c.toml", document, "m")
                with pytest.raises(Refused):
                    expected_calibration(tomllib.loads((tmp_path / "c.toml").read_text()), "m")
                cases += 1
    assert cases == (2 + 9 + 5 + 3 + 3) + (2 + 9 + 5 + 9 + 3)  # a rotation vector, a rotation matrix


toml_values = st.recursive(
    st.booleans() | st.integers(-10**6, 10**6) | st.floats() | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(min_size=1, max_size=8), children,
                                                                      max_size=3),
    max_leaves=10)
FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation", "fisheye", "extra")


@SETTINGS
@given(field=st.sampled_from(FIELDS), value=toml_values, camera=st.integers(0, 1))
def test_any_calibration_field_value_is_read_or_refused(tmp_path_factory, field, value, camera):
    folder = tmp_path_factory.mktemp("cal")
    path = folder / "c.toml"
    write_calibration(make_rig(2), path)
    document = tomllib.loads(path.read_text())
    document[f"cam_{camera}"][field] = value
    check_calibration(path, document, "m")


@SETTINGS
@given(scale=st.floats(0.5, 2.0), offset=st.floats(-1.0, 1.0))
def test_calibrations_round_trip_with_any_sensible_values(tmp_path_factory, scale, offset):
    folder = tmp_path_factory.mktemp("calrt")
    rig = make_rig(3)
    path = folder / "c.toml"
    write_calibration(rig, path, unit="m")
    document = tomllib.loads(path.read_text())
    for key in ("cam_0", "cam_1", "cam_2"):
        document[key]["matrix"][0][0] *= scale
        document[key]["translation"][0] += offset
    path.write_text(tomli_w.dumps(document))
    back = read_calibration(path, unit="m")
    assert math.isclose(back[0].K[0, 0], rig[0].K[0, 0] * scale, rel_tol=1e-12)
    assert math.isclose(back[1].p_CW[0], rig[1].p_CW[0] + offset, rel_tol=1e-12, abs_tol=1e-12)


@pytest.mark.parametrize("keypoints", [None, 3, "12", 2.5])
def test_an_instance_whose_keypoints_are_not_a_list_is_one_line_refused(tmp_path, keypoints):
    """(Without keypoint_scores: their default once took len() of the keypoints, a TypeError.)"""
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"meta_info": {}, "instance_info": [
        {"frame_id": 0, "instances": [{"keypoints": keypoints}]}]}))
    with pytest.raises(ValueError, match=r"instances\[0\]") as refused:
        read_mmpose({"cam": path}, fps=30)
    assert "\n" not in str(refused.value)


@pytest.mark.parametrize("size", [[math.inf, 1080], [1920, -math.inf], [math.nan, 1080]])
def test_a_calibration_size_that_is_not_finite_is_one_line_refused(tmp_path, size):
    """(An infinite size once raised OverflowError from round(inf).)"""
    write_calibration(make_rig(2), tmp_path / "c.toml")
    document = tomllib.loads((tmp_path / "c.toml").read_text())
    document["cam_0"]["size"] = size
    (tmp_path / "c.toml").write_text(tomli_w.dumps(document))
    with pytest.raises(ValueError, match="size") as refused:
        read_calibration(tmp_path / "c.toml", unit="m")
    assert "\n" not in str(refused.value)
