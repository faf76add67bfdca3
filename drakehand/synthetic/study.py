"""Synthetic studies with exact ground truth: participants, the reference study's 11 tasks, an
8-camera rig around a seated participant, and realistic 2D keypoints (noise, outliers, confidences,
occlusion by the manipulated object).

Everything is seeded and deterministic: the same arguments give the same arrays.

Tasks (each recording repeats its task three times, 5 s per repetition at 30 fps by default):
- postures ``asl_a, asl_b, asl_d, asl_f, asl_l, asl_o``: the letter is formed with the forearm
  supinated, held while the forearm pronates and supinates back, then released;
- objects ``grasp_ball, grasp_bottle, grasp_disk``: reach, grasp, lift, lower, release, return;
  ``key_pinch``: key pinch on a key in a deadbolt, turned by forearm rotation and back;
  ``drinking``: reach a cup, bring it to the mouth, set it down.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from drakehand.camera import CameraRig
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.keypoint_placement import offset_square_roots
from drakehand.side_assignment import hand_keypoints, twin_indices
from drakehand.synthetic.arm_occlusion import arm_occlusion_mask
from drakehand.synthetic.detections import KeypointNoise, mirror_through_thorax, simulate_detections
from drakehand.synthetic.objects import SyntheticObject, object_track, occlusion_mask
from drakehand.synthetic.rig import make_rig
from drakehand.synthetic.tasks import MIN_KEYFRAME_GAP_S, TASKS, paradigm_of, task_coordinates


@dataclass(frozen=True)
class Participant:
    """A synthetic participant: true scales (n_scale_groups,) and marker offsets (n_markers, 3) m."""

    name: str
    scales: np.ndarray
    offsets: np.ndarray


@dataclass(frozen=True)
class SyntheticRecording:
    """One recording with its exact ground truth.

    Attributes:
        name: e.g. "P01_asl_b_1".
        participant, task, paradigm: labels ("posture" or "object").
        coordinates: (F, n_coordinates) true coordinates (rad, m).
        markers_W: (F, n_model_markers, 3) true marker positions (scaled, with offsets), m.
        keypoints: the detections, (C, F, K, 3), named after model markers.
        clean_uv: (C, F, K, 2) exact projections of the true markers (NaN behind a camera).
        occluded: (C, F, K) hidden by the object.   outlier: (C, F, K) swapped labels.
        posture_hold: (F,) True while an ASL letter is held (through the forearm rotation).
        object: the manipulated object, or None for postures.
    """

    name: str
    participant: str
    task: str
    paradigm: str
    coordinates: np.ndarray
    markers_W: np.ndarray
    keypoints: Keypoints2D
    clean_uv: np.ndarray
    occluded: np.ndarray
    outlier: np.ndarray
    posture_hold: np.ndarray
    object: SyntheticObject | None = None

    @property
    def times(self) -> np.ndarray:
        return self.keypoints.times


@dataclass(frozen=True)
class SyntheticStudy:
    rig: CameraRig
    side: str
    participants: tuple[Participant, ...]
    recordings: tuple[SyntheticRecording, ...]
    marker_names: tuple[str, ...] = field(default=())
    keypoint_convention: str = "paper28"  # the keypoint map that names the recordings' keypoints

    def participant(self, name: str) -> Participant:
        for p in self.participants:
            if p.name == name:
                return p
        raise ValueError(f"unknown participant '{name}'")

    def recordings_of(self, participant: str) -> tuple[SyntheticRecording, ...]:
        return tuple(r for r in self.recordings if r.participant == participant)


def make_participant(model: ArmHandModel, name: str, seed: int, *, scale_range: float = 0.10,
                     proportion_range: float = 0.05, offset_sd: float = 0.003,
                     tip_across_sd: float | None = None) -> Participant:
    """Scales: a body size uniform in 1 +- scale_range times each group's proportion, uniform in
    1 +- proportion_range (one person's segments scale together: ``drakehand.model.anthropometry``);
    offsets Gaussian with sd ``offset_sd`` (m) per component, ``tip_across_sd`` across a fingertip's
    axis (``drakehand.model.keypoint_placement``; default the smaller of 1 mm and ``offset_sd``),
    clipped at 3 sd."""
    if tip_across_sd is None:
        tip_across_sd = min(0.001, offset_sd)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    size = rng.uniform(1 - scale_range, 1 + scale_range)
    scales = size * rng.uniform(1 - proportion_range, 1 + proportion_range, size=len(model.scale_group_names))
    z = np.clip(rng.normal(size=(model.n_markers, 3)), -3.0, 3.0)
    offsets = np.einsum("mij,mj->mi", offset_square_roots(model.table, offset_sd, tip_across_sd), z)
    return Participant(name, scales, offsets)


def simulate_recording(model: ArmHandModel, rig: CameraRig, participant: Participant, task: str,
                       *, name: str | None = None, duration: float = 15.0, fps: float = 30.0,
                       repetitions: int = 3, noise: KeypointNoise = KeypointNoise(),
                       keypoint_convention: str | None = None, seed: int = 0,
                       min_keyframe_gap_s: float = MIN_KEYFRAME_GAP_S) -> SyntheticRecording:
    """One recording of ``task`` by ``participant`` seen by ``rig``, with its ground truth
    (``min_keyframe_gap_s``: :func:`drakehand.synthetic.tasks.task_coordinates`'s).

    The detected keypoints are the model markers that ``keypoint_convention`` observes (default:
    the reference study's 28 per arm, ``paper28`` or for two arms ``paper56``), named after the
    markers.
    """
    keypoint_convention = keypoint_convention or default_convention(model)
    paradigm = paradigm_of(task)
    n_frames = int(round(duration * fps))
    if n_frames < 2 * repetitions or fps <= 0:
        raise ValueError(f"duration, fps: expected at least 2 frames per repetition, got "
                         f"{duration} s at {fps} fps for {repetitions} repetitions")
    times = np.arange(n_frames) / fps
    q, timeline = task_coordinates(model, task, times, repetitions=repetitions, seed=seed,
                                   min_keyframe_gap_s=min_keyframe_gap_s)
    kinematics = model.marker_kinematics(q, participant.scales, participant.offsets,
                                         with_jacobians=False)
    markers_W = kinematics.positions
    kmap = load_keypoint_map(keypoint_convention).for_model(model)
    observed = [m for m in model.marker_names if m in kmap]
    idx = model.marker_index(observed)
    obj = object_track(model, task, q, participant.scales, participant.offsets,
                       timeline.grasp, times) if paradigm == "object" else None
    occluded = (occlusion_mask(rig, obj, markers_W[:, idx]) if obj is not None
                else np.zeros((len(rig), n_frames, len(idx)), bool))
    occluded |= arm_occlusion_mask(model, rig, q, participant.scales, markers_W[:, idx], observed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4]))
    keypoints, clean, outlier = simulate_detections(
        rig, markers_W[:, idx], observed, occluded, noise, rng,
        mirror_W=mirror_through_thorax(model, q, markers_W[:, idx]), fps=fps,
        base_names=[model.marker_base_names[i] for i in idx],
        hands=twin_indices(model, observed, hand_keypoints()), arms=twin_indices(model, observed))
    hold = np.zeros(n_frames, bool)
    for start, end in timeline.hold:
        hold |= (times >= start) & (times <= end)
    return SyntheticRecording(
        name=name or f"{participant.name}_{task}", participant=participant.name, task=task,
        paradigm=paradigm, coordinates=q, markers_W=markers_W, keypoints=keypoints,
        clean_uv=clean, occluded=occluded, outlier=outlier, posture_hold=hold, object=obj)


def default_convention(model: ArmHandModel) -> str:
    """The reference study's keypoints on every arm of ``model``: paper28, or paper56 for two."""
    return "paper28" if len(model.sides) == 1 else "paper56"


def make_study(model: ArmHandModel, *, n_participants: int = 2, tasks: Sequence[str] = TASKS,
               recordings_per_task: int = 1, n_cameras: int = 8, duration: float = 15.0,
               fps: float = 30.0, noise: KeypointNoise = KeypointNoise(), seed: int = 0,
               rig: CameraRig | None = None, tip_across_sd: float | None = None,
               min_keyframe_gap_s: float = MIN_KEYFRAME_GAP_S) -> SyntheticStudy:
    """A whole synthetic study: participants x tasks x recordings, deterministic in ``seed``;
    ``tip_across_sd``: the participants' fingertip offsets across the finger's axis (m,
    ``make_participant``); ``min_keyframe_gap_s``: the tasks' keyframe spacing
    (:func:`drakehand.synthetic.tasks.task_coordinates`; 0: the world of 2026-12-25 and before,
    where a finger may move 80 deg between frames)."""
    for label, value in (("n_participants", n_participants), ("recordings_per_task", recordings_per_task)):
        if value < 1:
            raise ValueError(f"{label}: expected >= 1, got {value}")
    if not tasks:
        raise ValueError("tasks: expected at least one task")
    for task in tasks:
        paradigm_of(task)
    rig = rig or make_rig(n_cameras, seed=seed)
    participants = tuple(make_participant(model, f"P{p + 1:02d}", seed=seed * 1000 + p, tip_across_sd=tip_across_sd)
                         for p in range(n_participants))
    recordings = []
    for p, participant in enumerate(participants):
        for t, task in enumerate(tasks):
            for r in range(recordings_per_task):
                recordings.append(simulate_recording(
                    model, rig, participant, task, name=f"{participant.name}_{task}_{r + 1}",
                    duration=duration, fps=fps, noise=noise, min_keyframe_gap_s=min_keyframe_gap_s,
                    seed=int(np.random.SeedSequence([seed, p, t, r]).generate_state(1)[0])))
    return SyntheticStudy(rig, model.side, participants, tuple(recordings),
                          recordings[0].keypoints.keypoint_names if recordings else (),
                          default_convention(model))
