"""Other people in view: a bystander's detector keypoints beside a synthetic participant, the
participant's keypoints it hides, and detector files that list every person of each frame.

A bystander is another synthetic person (its own size and marker offsets) doing another task, its
whole-body keypoints (:func:`drakehand.synthetic.whole_body.whole_body_points_W`) moved rigidly to
a place relative to the participant's neck, standing: its seated body lifted ``STANDING_LIFT``
(hips at about 1 m, head top at about 1.8 m). World axes of :mod:`drakehand.synthetic.rig`: z up,
x the participant's forward, y its left. Scenarios, with ``distance`` d (m):

- ``"still"``: standing d to the participant's right (-y, the side of the right hand's workspace,
  where the rig's cameras look; negative d: its left), necks d apart horizontally, facing the
  participant's way, the whole recording;
- ``"crossing"``: walking at ``WALKING_SPEED`` along a straight line d in front of the participant
  (negative: behind), from its right to its left, facing where it walks, level with it at the
  recording's middle: it passes between the participant and the cameras on that side;
- ``"entering"``: as ``"still"`` from a quarter to three quarters of the recording, absent before
  and after (no keypoint in any camera).

A bystander nearer a camera hides the participant behind it (:func:`occluded_by`, :func:`hide`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from drakehand.base.atomic_files import atomic_write_text
from drakehand.base.options import check_choice
from drakehand.camera import CameraRig
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.synthetic.detections import KeypointNoise, simulate_detections
from drakehand.synthetic.study import SyntheticRecording, make_participant
from drakehand.synthetic.tasks import TASKS, task_coordinates
from drakehand.synthetic.whole_body import whole_body_points_W

Scenario = Literal["still", "crossing", "entering"]
Score = Literal["high", "low"]
Order = Literal["participant_first", "bystander_first", "random", "alternating"]

STANDING_LIFT = 0.40  # m: the synthetic body is seated (hips at 0.6 m); standing puts them at 1 m
WALKING_SPEED = 1.0  # m/s, a slow walk
REPETITION_S = 5.0  # s per repetition of the bystander's task, as in a synthetic recording
SCORE_RANGES = {"high": (0.9, 1.0), "low": (0.15, 0.45)}  # a present keypoint's score, uniform
REFERENCE_MARKER = "neck"  # where a person is: its neck
OPENPOSE_HAND_POINTS = 21  # 67 keypoints are written as OpenPose's body + right hand + left hand


def bystander_points_W(model: ArmHandModel, recording: SyntheticRecording, convention: str, scenario: Scenario,
                       *, distance: float = 0.8, seed: int = 0) -> np.ndarray:
    """(F, K, 3) world positions (m) of a bystander's K ``convention`` keypoints over the F frames
    of ``recording``; NaN where it is absent (``"entering"``) or has no such point (a face's).

    Args:
        model: the (two-arm, for a whole-body convention) model ``recording`` was simulated with.
        scenario: where the bystander is and how it moves (the module docstring).
        distance: m, beside (``"still"``, ``"entering"``: > 0 the participant's right) or in front
            of the participant (``"crossing"``: > 0 in front, < 0 behind).
        seed: the bystander (its body, its task, the task's timing).

    Raises:
        ValueError: an unknown ``scenario``, a ``distance`` not a finite number.
    """
    check_choice("scenario", scenario, Scenario)
    if not np.isfinite(distance):
        raise ValueError(f"distance: expected a finite number of metres, got {distance}")
    times = recording.times
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    person = make_participant(model, "bystander", seed=int(rng.integers(2**31)))
    task = str(rng.choice([t for t in TASKS if t != recording.task]))
    q, _ = task_coordinates(model, task, times, repetitions=max(1, round(times[-1] / REPETITION_S)),
                            seed=int(rng.integers(2**31)))
    markers_W = model.marker_kinematics(q, person.scales, person.offsets, with_jacobians=False).positions
    neck = model.marker_index([REFERENCE_MARKER])[0]
    target_W, yaw = _placement(recording.markers_W[:, neck].mean(axis=0), scenario, distance, times)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(times), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    points = whole_body_points_W(model, markers_W, convention) - markers_W[:, neck].mean(axis=0)
    return np.einsum("fij,fkj->fki", R, points) + target_W[:, None]


def _placement(neck_W: np.ndarray, scenario: Scenario, distance: float, times: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The bystander's neck (F, 3) m (NaN: absent) and heading (F,) rad about z (0: +x)."""
    F = len(times)
    if scenario == "crossing":
        walked = WALKING_SPEED * (times - 0.5 * (times[0] + times[-1]))
        target = neck_W + np.array([distance, 0.0, STANDING_LIFT]) + walked[:, None] * np.array([0.0, 1.0, 0.0])
        return target, np.full(F, np.pi / 2)
    target = np.tile(neck_W + np.array([0.0, -distance, STANDING_LIFT]), (F, 1))
    if scenario == "entering":
        present = (np.arange(F) >= round(F / 4)) & (np.arange(F) < round(3 * F / 4))
        target[~present] = np.nan
    return target, np.zeros(F)


def bystander_keypoints(model: ArmHandModel, rig: CameraRig, recording: SyntheticRecording, convention: str,
                        scenario: Scenario, *, distance: float = 0.8, seed: int = 0, score: Score = "high",
                        noise: KeypointNoise = KeypointNoise()) -> Keypoints2D:
    """A bystander's detector keypoints (C, F, K): ``convention``'s K keypoints in ``rig``'s cameras
    over ``recording``'s frames and fps, missing where it is absent, behind a camera or outside an
    image (and dropped with ``noise.dropout_probability``).

    Args:
        scenario, distance, seed: :func:`bystander_points_W`.
        score: a present keypoint's score, uniform in ``SCORE_RANGES[score]``: "high" (0.9-1.0, above
            a synthetic participant's 0.85) or "low" (0.15-0.45).
        noise: its pixel noise and dropout (swaps and confidences are not used).

    Raises:
        ValueError: an unknown ``scenario`` or ``score``.
    """
    check_choice("score", score, Score)
    points_W = bystander_points_W(model, recording, convention, scenario, distance=distance, seed=seed)
    names = load_keypoint_map(convention).keypoints
    C, (F, K) = len(rig), points_W.shape[:2]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 12]))
    detected, _, _ = simulate_detections(rig, points_W, names, np.zeros((C, F, K), bool), noise, rng,
                                         mirror_W=points_W, fps=recording.keypoints.fps)
    data = np.array(detected.data)
    present = detected.observed()
    data[..., 2] = np.where(present, rng.uniform(*SCORE_RANGES[score], (C, F, K)), 0.0)
    return Keypoints2D(data, detected.camera_names, detected.keypoint_names, detected.fps)


def occluded_by(participant: Keypoints2D, bystander: Keypoints2D, rig: CameraRig, participant_W: np.ndarray,
                bystander_W: np.ndarray) -> np.ndarray:
    """(C, F, K) True where the bystander hides a seen participant keypoint: inside the bystander's
    image bounding box (the extent of its seen keypoints in that camera-frame) and farther from
    the camera than the bystander (the median depth of its seen keypoints).

    Args:
        participant: (C, F, K) keypoints; bystander: (C, F, Kb), the same cameras (``rig``'s) and frames.
        participant_W: (F, K, 3) the participant's keypoints in the world frame (m), e.g.
            :func:`drakehand.synthetic.whole_body.whole_body_points_W` of its markers.
        bystander_W: (F, Kb, 3) the bystander's (:func:`bystander_points_W`).

    Raises:
        ValueError: keypoints of other cameras or frames, or points of other shapes.
    """
    C, F, K = participant.data.shape[:3]
    Kb = bystander.n_keypoints
    if participant.camera_names != rig.names or bystander.camera_names != rig.names or bystander.n_frames != F:
        raise ValueError(f"participant, bystander: expected the rig's cameras {list(rig.names)} and one number of "
                         f"frames, got {list(participant.camera_names)} ({F} frames) and "
                         f"{list(bystander.camera_names)} ({bystander.n_frames} frames)")
    for label, points, k in (("participant_W", participant_W, K), ("bystander_W", bystander_W, Kb)):
        if np.shape(points) != (F, k, 3):
            raise ValueError(f"{label}: expected shape {(F, k, 3)}, got {np.shape(points)}")
    seen = bystander.observed()
    low = np.where(seen[..., None], bystander.uv, np.inf).min(axis=2)  # (C, F, 2)
    high = np.where(seen[..., None], bystander.uv, -np.inf).max(axis=2)
    inside = np.all((participant.uv >= low[:, :, None]) & (participant.uv <= high[:, :, None]), axis=-1)
    nearer = np.zeros((C, F, K), bool)
    for c, camera in enumerate(rig):
        depth = np.where(seen[c], camera.points_in_camera(bystander_W)[..., 2], np.nan)  # (F, Kb)
        rows = seen[c].any(axis=-1)
        own = camera.points_in_camera(participant_W)[..., 2]  # (F, K)
        nearer[c, rows] = np.nanmedian(depth[rows], axis=-1)[:, None] < own[rows]
    return participant.observed() & inside & nearer


def hide(keypoints: Keypoints2D, hidden: np.ndarray) -> Keypoints2D:
    """``keypoints`` with those where ``hidden`` (C, F, K) is True missing."""
    data = np.array(keypoints.data)
    data[np.asarray(hidden, bool)] = [np.nan, np.nan, 0.0]
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)


# -------------------------------------------------------------------------------------------------


def write_mmpose_people(people: Sequence[Keypoints2D], folder: str | Path, *, order: Order = "participant_first",
                        seed: int = 0) -> list[Path]:
    """One MMPose video prediction file per camera, ``<folder>/<camera>.json`` (the layout of
    drakehand's MMPose writer, ``write_mmpose_predictions``), its frames' ``instances`` the people
    seen there (a person without a keypoint in a camera-frame is not listed), in ``order``.

    Args:
        people: the participant first, then the bystanders: (C, F, K) keypoints of one convention,
            the same cameras, frames and fps.
        order: the listing in each camera-frame: "participant_first" (then the bystanders in
            turn), "bystander_first" (the bystanders, then the participant), "alternating"
            (participant first in even frames, bystander first in odd ones), "random" (a seeded
            shuffle per camera-frame).

    An instance has ``keypoints`` [[x, y], ...] (missing: 0, 0) and ``keypoint_scores`` at full
    precision, its ``bbox`` [[x1, y1, x2, y2]] the seen keypoints' extent and ``bbox_score`` their
    mean score. Returns the files.
    """
    listing = _listing(people, order, seed)
    first = people[0]
    id2name = {str(i): name for i, name in enumerate(first.keypoint_names)}
    paths = []
    for c, camera in enumerate(first.camera_names):
        frames = [{"frame_id": f, "instances": [_mmpose_instance(people[p], c, f) for p in listing[c][f]]}
                  for f in range(first.n_frames)]
        document = {"meta_info": {"dataset_name": "drakehand", "keypoint_id2name": id2name}, "instance_info": frames}
        paths.append(atomic_write_text(Path(folder) / f"{camera}.json", json.dumps(document)))
    return paths


def write_openpose_people(people: Sequence[Keypoints2D], folder: str | Path, *,
                          order: Order = "participant_first", seed: int = 0) -> list[Path]:
    """OpenPose's layout: a folder per camera, ``<folder>/<camera>/``, a file per frame,
    ``<camera>_<frame:012d>_keypoints.json``, ``{"version": 1.3, "people": [...]}`` listing the
    people seen in that camera-frame in ``order`` (``people``, ``order``, ``seed``:
    :func:`write_mmpose_people`).

    A person's keypoints are ``pose_keypoints_2d`` [x, y, c, ...] (missing: 0, 0, 0) at full
    precision; 67 keypoints (BODY_25(B) with hands) are split as OpenPose writes them, 25 in
    ``pose_keypoints_2d``, then 21 each in ``hand_right_keypoints_2d`` and ``hand_left_keypoints_2d``
    (read back in that order). Returns the camera folders.
    """
    listing = _listing(people, order, seed)
    first = people[0]
    K = first.n_keypoints
    sets = {"pose_keypoints_2d": slice(0, K)}
    if K == 25 + 2 * OPENPOSE_HAND_POINTS:
        body, hand = K - 2 * OPENPOSE_HAND_POINTS, OPENPOSE_HAND_POINTS
        sets = {"pose_keypoints_2d": slice(0, body), "hand_right_keypoints_2d": slice(body, body + hand),
                "hand_left_keypoints_2d": slice(body + hand, K)}
    folders = []
    for c, camera in enumerate(first.camera_names):
        for f in range(first.n_frames):
            listed = []
            for p in listing[c][f]:
                points = np.nan_to_num(people[p].data[c, f])
                arrays = {name: points[part].ravel().tolist() for name, part in sets.items()}
                listed.append({"person_id": [-1], **arrays})
            atomic_write_text(Path(folder) / camera / f"{camera}_{f:012d}_keypoints.json",
                              json.dumps({"version": 1.3, "people": listed}))
        folders.append(Path(folder) / camera)
    return folders


def _listing(people: Sequence[Keypoints2D], order: Order, seed: int) -> list[list[list[int]]]:
    """Per camera and frame, the indices into ``people`` of those seen there, in ``order``."""
    check_choice("order", order, Order)
    if not people:
        raise ValueError("people: expected the participant and its bystanders, got none")
    first = people[0]
    for i, other in enumerate(people[1:], 1):
        if (other.camera_names, other.keypoint_names, other.n_frames, other.fps) != (
                first.camera_names, first.keypoint_names, first.n_frames, first.fps):
            raise ValueError(f"people[{i}]: expected the cameras, keypoints, frames and fps of people[0], got "
                             f"{len(other.camera_names)} cameras, {other.n_keypoints} keypoints, {other.n_frames} "
                             f"frames at {other.fps:g} fps (people[0]: {len(first.camera_names)}, "
                             f"{first.n_keypoints}, {first.n_frames} at {first.fps:g})")
    P, C, F = len(people), first.n_cameras, first.n_frames
    forward, backward = np.arange(P), np.r_[1:P, 0]
    if order == "random":
        ranks = np.random.default_rng(np.random.SeedSequence([seed, 13])).permuted(
            np.tile(forward, (C, F, 1)), axis=-1)
    else:
        odd = np.arange(F) % 2 == 1
        flip = {"participant_first": np.zeros(F, bool), "bystander_first": np.ones(F, bool), "alternating": odd}[order]
        ranks = np.tile(np.where(flip[:, None], backward, forward), (C, 1, 1))
    seen = np.stack([p.observed().any(axis=-1) for p in people])  # (P, C, F)
    return [[[int(p) for p in ranks[c, f] if seen[p, c, f]] for f in range(F)] for c in range(C)]


def _mmpose_instance(person: Keypoints2D, c: int, f: int) -> dict:
    seen = person.observed()[c, f]
    uv = person.uv[c, f, seen]
    return {"keypoints": np.nan_to_num(person.uv[c, f]).tolist(),
            "keypoint_scores": person.confidence[c, f].tolist(),
            "bbox": [np.r_[uv.min(axis=0), uv.max(axis=0)].tolist()],
            "bbox_score": float(person.confidence[c, f, seen].mean())}
