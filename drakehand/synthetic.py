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
from pydrake.math import RigidTransform, RotationMatrix

from drakehand.camera import Camera, CameraRig
from drakehand.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.shapes import Box, Cylinder, Sphere, segment_entry_world

POSTURE_TASKS = ("asl_a", "asl_b", "asl_d", "asl_f", "asl_l", "asl_o")
OBJECT_TASKS = ("grasp_ball", "grasp_bottle", "grasp_disk", "key_pinch", "drinking")
TASKS = POSTURE_TASKS + OBJECT_TASKS
FINGERS = ("index", "middle", "ring", "little")
_FINGER_NUMBER = {"index": 2, "middle": 3, "ring": 4, "little": 5}


def paradigm_of(task: str) -> str:
    """"posture" for the ASL letters, "object" for the object tasks."""
    if task in POSTURE_TASKS:
        return "posture"
    if task in OBJECT_TASKS:
        return "object"
    raise ValueError(f"unknown task '{task}'; expected one of {list(TASKS)}")


# -------------------------------------------------------------------------------------------------
# Configuration
# -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeypointNoise:
    """How synthetic detections depart from the exact projections.

    Attributes:
        pixel_sigma: Gaussian pixel noise (px, per coordinate).
        confidence_mean, confidence_sd: confidence of a visible keypoint (clipped to [0.3, 0.99]).
        occluded_confidence: (low, high) uniform confidence of a keypoint hidden by the object.
        occluded_displacement_probability: chance an occluded keypoint is also misplaced.
        occluded_displacement_px: (low, high) size of that misplacement (px).
        finger_swap_probability: per camera and frame, two adjacent fingers swap labels.
        hand_swap_probability: per camera and frame, the detector returns the other hand
            (a mirror image through the thorax's sagittal plane), with high confidence.
        dropout_probability: a keypoint is simply not detected.
    """

    pixel_sigma: float = 2.0
    confidence_mean: float = 0.85
    confidence_sd: float = 0.06
    occluded_confidence: tuple[float, float] = (0.05, 0.45)
    occluded_displacement_probability: float = 0.5
    occluded_displacement_px: tuple[float, float] = (10.0, 40.0)
    finger_swap_probability: float = 0.01
    hand_swap_probability: float = 0.01
    dropout_probability: float = 0.01

    @classmethod
    def none(cls) -> "KeypointNoise":
        """Exact projections: no pixel noise, outliers, displacement or dropout; visible keypoints
        get confidence ``confidence_mean``, occluded ones still get a low confidence."""
        return cls(pixel_sigma=0.0, confidence_sd=0.0, occluded_displacement_probability=0.0,
                   finger_swap_probability=0.0, hand_swap_probability=0.0, dropout_probability=0.0)


@dataclass(frozen=True)
class Participant:
    """A synthetic participant: true scales (6,) and marker offsets (n_markers, 3) m."""

    name: str
    scales: np.ndarray
    offsets: np.ndarray


@dataclass(frozen=True)
class SyntheticObject:
    """The manipulated object: its shape and its pose in every frame."""

    kind: str  # "ball", "bottle", "disk", "deadbolt", "cup"
    shape: Sphere | Cylinder | Box
    R_WO: np.ndarray  # (F, 3, 3)
    p_WO: np.ndarray  # (F, 3) m
    held: np.ndarray  # (F,) True while it moves with the hand


@dataclass(frozen=True)
class SyntheticRecording:
    """One recording with its exact ground truth.

    Attributes:
        name: e.g. "P01_asl_b_1".
        participant, task, paradigm: labels ("posture" or "object").
        coordinates: (F, 34) true coordinates (rad, m).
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

    def participant(self, name: str) -> Participant:
        for p in self.participants:
            if p.name == name:
                return p
        raise ValueError(f"unknown participant '{name}'")

    def recordings_of(self, participant: str) -> tuple[SyntheticRecording, ...]:
        return tuple(r for r in self.recordings if r.participant == participant)


# -------------------------------------------------------------------------------------------------
# Rig and participants
# -------------------------------------------------------------------------------------------------
WORKSPACE_CENTER_W = np.array([0.30, -0.22, 0.95])  # where the right hand works, m
THORAX_ORIGIN_W = np.array([0.0, 0.0, 1.10])  # jugular notch of a seated adult, m


def make_rig(n_cameras: int = 8, *, image_size: tuple[int, int] = (2048, 1536), seed: int = 0,
             target_W: np.ndarray = WORKSPACE_CENTER_W) -> CameraRig:
    """Cameras on a ring around and above a seated participant, aimed at the hand's workspace
    (2048x1536, focal length about 1700 px as with 6 mm lenses, mild radial distortion)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    cameras = []
    for i in range(n_cameras):
        azimuth = 2 * np.pi * i / n_cameras + rng.uniform(-0.15, 0.15) + np.pi / n_cameras
        radius = rng.uniform(1.2, 1.6)
        height = rng.uniform(1.6, 2.2)
        center = target_W + np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), 0.0])
        center[2] = height
        R_CW = _look_at(center, target_W + rng.normal(scale=0.05, size=3))
        f = 1700.0 * rng.uniform(0.95, 1.05)
        K = np.array([[f, 0.0, image_size[0] / 2 + rng.uniform(-20, 20)],
                      [0.0, f * rng.uniform(0.998, 1.002), image_size[1] / 2 + rng.uniform(-20, 20)],
                      [0.0, 0.0, 1.0]])
        distortion = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.05, 0.05),
                               rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0])
        cameras.append(Camera(name=f"cam_{i + 1}", K=K, distortion=distortion, R_CW=R_CW,
                              p_CW=-R_CW @ center, image_size=image_size))
    return CameraRig(tuple(cameras))


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_CW of an OpenCV camera at ``center`` looking at ``target`` with world z up in the image."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def make_participant(model: ArmHandModel, name: str, seed: int, *, scale_range: float = 0.10,
                     offset_sd: float = 0.003) -> Participant:
    """Scales uniform in 1 +- scale_range, offsets Gaussian (sd m, clipped at 3 sd)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    scales = rng.uniform(1 - scale_range, 1 + scale_range, size=len(model.scale_group_names))
    offsets = np.clip(rng.normal(scale=offset_sd, size=(model.n_markers, 3)), -3 * offset_sd,
                      3 * offset_sd)
    return Participant(name, scales, offsets)


# -------------------------------------------------------------------------------------------------
# Postures (degrees) and task timelines
# -------------------------------------------------------------------------------------------------
def _hand(mcp=0.0, pip=0.0, dip=0.0, abd=0.0, fingers=FINGERS, **extra) -> dict[str, float]:
    out = {}
    for f in fingers:
        n = _FINGER_NUMBER[f]
        out.update({f"mcp{n}_flex": mcp, f"pip{n}_flex": pip, f"dip{n}_flex": dip, f"mcp{n}_abd": abd})
    out.update(extra)
    return out


def _thumb(cmc_flex, cmc_abd, mcp_flex, ip_flex, mcp_abd=0.0) -> dict[str, float]:
    return dict(cmc1_flex=cmc_flex, cmc1_abd=cmc_abd, mcp1_flex=mcp_flex, ip1_flex=ip_flex,
                mcp1_abd=mcp_abd)


REST_ARM = dict(elv_angle=60.0, shoulder_elv=15.0, shoulder_rot=10.0, elbow_flexion=95.0,
                pro_sup=-55.0, deviation=0.0, flexion=-10.0)
RELAXED_HAND = {**_hand(20, 25, 10), **_thumb(10, 15, 10, 10)}
OPEN_HAND = {**_hand(-5, 5, 0, 8), **_thumb(-10, 35, 0, 0)}
PRESENT_ARM = dict(elv_angle=70.0, shoulder_elv=25.0, shoulder_rot=0.0, elbow_flexion=125.0,
                   deviation=0.0, flexion=0.0)

ASL_SHAPES: dict[str, dict[str, float]] = {
    "asl_a": {**_hand(85, 95, 50), **_thumb(5, 10, 15, 10)},
    "asl_b": {**_hand(3, 0, 0), "mcp4_abd": -3.0, "mcp5_abd": -3.0, **_thumb(35, 10, 45, 30)},
    "asl_d": {**_hand(70, 80, 40, fingers=("middle", "ring", "little")), **_hand(5, 0, 0, fingers=("index",)),
              **_thumb(30, 30, 30, 20)},
    "asl_f": {**_hand(5, 3, 0, 10, fingers=("middle", "ring", "little")),
              **_hand(50, 60, 40, fingers=("index",)), **_thumb(25, 35, 20, 25)},
    "asl_l": {**_hand(85, 95, 50, fingers=("middle", "ring", "little")), **_hand(0, 0, 0, fingers=("index",)),
              **_thumb(-20, 40, 0, 0)},
    "asl_o": {**_hand(40, 60, 35), **_thumb(25, 35, 25, 25)},
}

_GRASPS = {
    "grasp_ball": {**_hand(35, 40, 25, 10), **_thumb(30, 40, 20, 15)},
    "grasp_bottle": {**_hand(45, 60, 30), **_thumb(30, 30, 15, 15)},
    "grasp_disk": {**_hand(40, 30, 15, 5), **_thumb(25, 35, 20, 15)},
    "key_pinch": {**_hand(60, 80, 40, fingers=("middle", "ring", "little")),
                  **_hand(45, 70, 30, fingers=("index",)), **_thumb(20, 10, 20, 20)},
    "drinking": {**_hand(45, 55, 30), **_thumb(30, 30, 15, 15)},
}
_REACH_ARM = {
    "grasp_ball": dict(elv_angle=80.0, shoulder_elv=35.0, shoulder_rot=5.0, elbow_flexion=60.0,
                       pro_sup=-35.0, flexion=-20.0),
    "grasp_bottle": dict(elv_angle=75.0, shoulder_elv=35.0, shoulder_rot=0.0, elbow_flexion=60.0,
                         pro_sup=0.0, flexion=-15.0),
    "grasp_disk": dict(elv_angle=80.0, shoulder_elv=32.0, shoulder_rot=10.0, elbow_flexion=65.0,
                       pro_sup=-70.0, flexion=-10.0),
    "key_pinch": dict(elv_angle=75.0, shoulder_elv=30.0, shoulder_rot=0.0, elbow_flexion=75.0,
                      pro_sup=30.0, flexion=0.0),
    "drinking": dict(elv_angle=75.0, shoulder_elv=35.0, shoulder_rot=0.0, elbow_flexion=62.0,
                     pro_sup=0.0, flexion=-15.0),
}
_OBJECTS = {
    "grasp_ball": ("ball", Sphere(0.033), True),
    "grasp_bottle": ("bottle", Cylinder(0.035, 0.20), True),
    "grasp_disk": ("disk", Cylinder(0.045, 0.015), True),
    "key_pinch": ("deadbolt", Cylinder(0.028, 0.05), False),
    "drinking": ("cup", Cylinder(0.040, 0.10), True),
}


@dataclass(frozen=True)
class _Timeline:
    keyframes: list  # (time s, {coordinate: degrees}) full postures
    hold: list  # (start, end) s of a held ASL posture
    grasp: list  # (grasp time, release time) s


def _repetition(task: str, start: float, period: float, rng) -> _Timeline:
    """Keyframes of one repetition of a task, starting at ``start`` and lasting ``period`` s."""
    jitter = lambda: rng.uniform(-0.04, 0.04) * period  # noqa: E731
    vary = lambda posture, sd=4.0: {k: v + rng.normal(scale=sd) for k, v in posture.items()}  # noqa: E731
    rest = {**REST_ARM, **RELAXED_HAND}
    t = lambda fraction: start + fraction * period + (jitter() if 0 < fraction < 1 else 0.0)  # noqa: E731
    if task in POSTURE_TASKS:
        shape = vary(ASL_SHAPES[task], 3.0)
        supinated = {**vary(PRESENT_ARM, 3.0), "pro_sup": 75.0 + rng.normal(scale=4), **shape}
        pronated = {**supinated, "pro_sup": -75.0 + rng.normal(scale=4)}
        t_formed, t_pronated, t_back = t(0.22), t(0.50), t(0.78)
        keyframes = [(start, rest), (t_formed, supinated), (t(0.30), supinated),
                     (t_pronated, pronated), (t_back, supinated), (start + period, rest)]
        return _Timeline(keyframes, [(t(0.30), t_back)], [])
    reach = {**REST_ARM, **vary(_REACH_ARM[task], 3.0), **OPEN_HAND}
    grasp = {**reach, **vary(_GRASPS[task], 3.0)}
    if task == "key_pinch":
        turned = {**grasp, "pro_sup": grasp["pro_sup"] - 110.0, "shoulder_rot": grasp["shoulder_rot"] + 25.0}
        t_grasp, t_release = t(0.30), t(0.80)
        keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.55), turned),
                     (t(0.75), grasp), (t_release, reach), (start + period, rest)]
        return _Timeline(keyframes, [], [(t_grasp, t_release)])
    if task == "drinking":
        mouth = {**grasp, "elv_angle": 85.0, "shoulder_elv": 40.0, "elbow_flexion": 135.0,
                 "pro_sup": 10.0, "flexion": 0.0, "shoulder_rot": -5.0}
        t_grasp, t_release = t(0.30), t(0.80)
        keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.48), mouth),
                     (t(0.58), mouth), (t(0.75), grasp), (t_release, reach), (start + period, rest)]
        return _Timeline(keyframes, [], [(t_grasp, t_release)])
    lifted = {**grasp, "shoulder_elv": grasp["shoulder_elv"] + 10.0,
              "elbow_flexion": grasp["elbow_flexion"] + 20.0}
    t_grasp, t_release = t(0.30), t(0.75)
    keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.45), lifted),
                 (t(0.55), lifted), (t(0.70), grasp), (t_release, reach), (start + period, rest)]
    return _Timeline(keyframes, [], [(t_grasp, t_release)])


def task_coordinates(model: ArmHandModel, task: str, times: np.ndarray, *, repetitions: int = 3,
                     seed: int = 0) -> tuple[np.ndarray, _Timeline]:
    """(F, 34) coordinates (rad, m) of ``repetitions`` repetitions of ``task`` over ``times``.

    Minimum-jerk motion between keyframes, small smooth variability on every joint, a seated
    thorax with slow sway; clipped inside the joint limits.
    """
    paradigm_of(task)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    duration = float(times[-1] - times[0]) + (times[1] - times[0] if len(times) > 1 else 0.0)
    period = duration / repetitions
    keyframes, hold, grasp = [], [], []
    for r in range(repetitions):
        rep = _repetition(task, times[0] + r * period, period, rng)
        keyframes += rep.keyframes if r == 0 else rep.keyframes[1:]
        hold += rep.hold
        grasp += rep.grasp
    names = model.coordinate_names
    q = np.zeros((len(times), len(names)))
    key_t = np.array([k[0] for k in keyframes])
    for i, name in enumerate(names):
        if name.startswith("thorax"):
            continue
        values = np.array([k[1].get(name, 0.0) for k in keyframes])
        q[:, i] = np.radians(_min_jerk(times, key_t, values))
    # natural variability: two slow sinusoids of about 1.5 deg per joint
    for i, name in enumerate(names):
        if not name.startswith("thorax"):
            for _ in range(2):
                q[:, i] += np.radians(rng.uniform(0.5, 1.5)) * np.sin(
                    2 * np.pi * rng.uniform(0.1, 0.6) * times + rng.uniform(0, 2 * np.pi))
    thorax = {"thorax_tx": THORAX_ORIGIN_W[0] + rng.normal(scale=0.02),
              "thorax_ty": THORAX_ORIGIN_W[1] + rng.normal(scale=0.02),
              "thorax_tz": THORAX_ORIGIN_W[2] + rng.normal(scale=0.02),
              "thorax_rx": np.radians(rng.normal(scale=2.0)),
              "thorax_ry": np.radians(rng.normal(scale=3.0)),
              "thorax_rz": np.radians(rng.normal(scale=5.0))}
    for name, base in thorax.items():
        amplitude = 0.01 if name.endswith(("tx", "ty", "tz")) else np.radians(1.5)
        q[:, names.index(name)] = base + amplitude * np.sin(
            2 * np.pi * rng.uniform(0.05, 0.2) * times + rng.uniform(0, 2 * np.pi))
    margin = np.radians(0.5)
    q = np.clip(q, model.lower_limits + margin, model.upper_limits - margin)
    return q, _Timeline(keyframes, hold, grasp)


def _min_jerk(t: np.ndarray, key_t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise minimum-jerk interpolation through (key_t, values), constant outside."""
    k = np.clip(np.searchsorted(key_t, t, side="right") - 1, 0, len(key_t) - 2)
    span = key_t[k + 1] - key_t[k]
    s = np.clip((t - key_t[k]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    w = s**3 * (10 - 15 * s + 6 * s**2)
    return values[k] + w * (values[k + 1] - values[k])


# -------------------------------------------------------------------------------------------------
# Objects and occlusion
# -------------------------------------------------------------------------------------------------
def _object_track(model, task, q, participant, timeline, times) -> SyntheticObject:
    kind, shape, carried = _OBJECTS[task]
    plant = model.plant
    hand = plant.GetBodyByName("hand", model.model_instance)
    context = model.create_context(q[0], participant.scales, participant.offsets)

    def hand_pose(f):
        plant.SetPositions(context, model.plant_positions_from_coordinates(q[f]))
        return hand.EvalPoseInWorld(context)

    markers = model.marker_kinematics(q, participant.scales, participant.offsets,
                                      markers=["thumb_tip", "index_tip", "middle_tip", "ring_tip"],
                                      with_jacobians=False).positions
    F = len(times)
    R = np.tile(np.eye(3), (F, 1, 1))
    p = np.zeros((F, 3))
    held = np.zeros(F, bool)
    current = None  # (R, p) where the object rests
    for g, (t_grasp, t_release) in enumerate(timeline.grasp):
        f_grasp = int(np.clip(np.searchsorted(times, t_grasp), 0, F - 1))
        f_release = int(np.clip(np.searchsorted(times, t_release), 0, F - 1))
        X_WH = hand_pose(f_grasp)
        R_WH = X_WH.rotation().matrix()
        # Held objects touch the palm: centre one radius (+ soft tissue) in front of the palm
        # centre, along the palm normal (+y of the hand frame).
        palm = X_WH.multiply(np.array([0.0, 0.015, -0.06]) * participant.scales[4])
        radius = shape.radius if hasattr(shape, "radius") else 0.03
        grip = palm + (radius + 0.01) * R_WH[:, 1]
        if kind == "deadbolt":  # fixed lock just beyond the pinched key, axis along the hand
            grip = 0.5 * (markers[f_grasp, 0] + markers[f_grasp, 1])  # between thumb and index tips
            distal = -R_WH[:, 2]
            z = distal / np.linalg.norm(distal)
            x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            R_WO = np.stack([x, np.cross(z, x), z], axis=1)
            rest = (R_WO, grip + 0.045 * z)
        else:
            rest = (np.eye(3), grip)
        if current is None:
            R[:], p[:] = rest
            current = rest
        X_HO = X_WH.inverse().multiply(RigidTransform(RotationMatrix(rest[0]), rest[1]))
        if carried:
            for f in range(f_grasp, F):
                X = hand_pose(f).multiply(X_HO) if f <= f_release else RigidTransform(
                    RotationMatrix(R[f_release]), p[f_release])
                R[f], p[f] = X.rotation().matrix(), X.translation()
            held[f_grasp:f_release + 1] = True
        else:
            R[f_grasp:], p[f_grasp:] = rest
    return SyntheticObject(kind, shape, R, p, held)


def occlusion_mask(rig: CameraRig, obj: SyntheticObject, markers_W: np.ndarray,
                   clearance: float = 0.003) -> np.ndarray:
    """(C, F, M) True where the object lies on the segment from a camera to a marker, more than
    ``clearance`` (m) before the marker (markers on the object's visible surface stay visible)."""
    centers = rig.centers_W[:, None, None, :]  # (C, 1, 1, 3)
    b = markers_W[None]  # (1, F, M, 3)
    t = segment_entry_world(obj.shape, obj.R_WO[None, :, None], obj.p_WO[None, :, None],
                            centers, b)
    length = np.linalg.norm(b - centers, axis=-1)
    return t < 1.0 - clearance / length


# -------------------------------------------------------------------------------------------------
# Detections
# -------------------------------------------------------------------------------------------------
def simulate_detections(rig: CameraRig, markers_W: np.ndarray, marker_names: Sequence[str],
                        occluded: np.ndarray, noise: KeypointNoise, rng, *, mirror_W: np.ndarray,
                        fps: float) -> tuple[Keypoints2D, np.ndarray, np.ndarray]:
    """Detections of ``markers_W`` (F, K, 3) by every camera.

    Args:
        occluded: (C, F, K) hidden by the object.
        mirror_W: (F, K, 3) the other hand (used by hand swaps).

    Returns:
        keypoints, clean_uv (C, F, K, 2) and the outlier mask (C, F, K).
    """
    C, (F, K) = len(rig), markers_W.shape[:2]
    clean = rig.project(markers_W)
    in_front = rig.in_front(markers_W)
    clean[~in_front] = np.nan
    uv = clean.copy()
    conf = np.clip(rng.normal(noise.confidence_mean, noise.confidence_sd, (C, F, K)), 0.3, 0.99)
    tips = np.array([n.endswith("_tip") for n in marker_names])
    conf[..., tips] = np.clip(conf[..., tips] - 0.05, 0.3, 0.99)
    low, high = noise.occluded_confidence
    conf = np.where(occluded, rng.uniform(low, high, (C, F, K)), conf)
    displaced = occluded & (rng.random((C, F, K)) < noise.occluded_displacement_probability)
    angle = rng.uniform(0, 2 * np.pi, (C, F, K))
    size = rng.uniform(*noise.occluded_displacement_px, (C, F, K))
    uv += displaced[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1) * size[..., None]
    outlier = np.zeros((C, F, K), bool)
    names = list(marker_names)
    hand_idx = [i for i, n in enumerate(names) if n == "wrist" or n.startswith(("thumb_",) + tuple(
        f + "_" for f in FINGERS))]
    if noise.hand_swap_probability > 0 and hand_idx:
        swap = rng.random((C, F)) < noise.hand_swap_probability
        other = rig.project(mirror_W[:, hand_idx])
        for c, f in zip(*np.nonzero(swap)):
            uv[c, f, hand_idx] = other[c, f]
            outlier[c, f, hand_idx] = True
    if noise.finger_swap_probability > 0:
        pairs = [(a, b) for a, b in zip(FINGERS[:-1], FINGERS[1:])
                 if all(f"{x}_{j}" in names for x in (a, b) for j in ("mcp", "pip", "dip", "tip"))]
        swap = rng.random((C, F)) < noise.finger_swap_probability
        for c, f in zip(*np.nonzero(swap)):
            if not pairs:
                break
            a, b = pairs[rng.integers(len(pairs))]
            ia = [names.index(f"{a}_{j}") for j in ("mcp", "pip", "dip", "tip")]
            ib = [names.index(f"{b}_{j}") for j in ("mcp", "pip", "dip", "tip")]
            uv[c, f, ia], uv[c, f, ib] = uv[c, f, ib].copy(), uv[c, f, ia].copy()
            outlier[c, f, ia + ib] = True
    uv += rng.normal(scale=noise.pixel_sigma, size=uv.shape) if noise.pixel_sigma > 0 else 0.0
    w, h = np.array([c.image_size for c in rig.cameras]).T
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w[:, None, None] - 1) & (uv[..., 1] >= 0) & (
        uv[..., 1] <= h[:, None, None] - 1)
    dropped = rng.random((C, F, K)) < noise.dropout_probability
    missing = ~inside | ~in_front | dropped | ~np.isfinite(uv).all(-1)
    conf[missing] = 0.0
    data = np.concatenate([uv, conf[..., None]], axis=-1)
    keypoints = Keypoints2D(data, rig.names, tuple(marker_names), fps)
    return keypoints, clean, outlier & ~missing


def _mirror_through_thorax(model: ArmHandModel, q: np.ndarray, points_W: np.ndarray) -> np.ndarray:
    """Reflect points (F, K, 3) through the thorax's sagittal plane (its x-z plane)."""
    i = model.coordinate_index(["thorax_tx", "thorax_ty", "thorax_tz"])
    origin = q[:, i]
    rz = q[:, model.coordinate_index("thorax_rz")]
    normal = np.stack([-np.sin(rz), np.cos(rz), np.zeros_like(rz)], axis=1)  # thorax y, yaw only
    d = np.einsum("fki,fi->fk", points_W - origin[:, None], normal)
    return points_W - 2 * d[..., None] * normal[:, None]


# -------------------------------------------------------------------------------------------------
# Recordings and studies
# -------------------------------------------------------------------------------------------------
def simulate_recording(model: ArmHandModel, rig: CameraRig, participant: Participant, task: str,
                       *, name: str | None = None, duration: float = 15.0, fps: float = 30.0,
                       repetitions: int = 3, noise: KeypointNoise = KeypointNoise(),
                       keypoint_convention: str = "paper28", seed: int = 0) -> SyntheticRecording:
    """One recording of ``task`` by ``participant`` seen by ``rig``, with its ground truth.

    The detected keypoints are the model markers that ``keypoint_convention`` observes (default:
    the reference study's 28), named after the markers.
    """
    paradigm = paradigm_of(task)
    n_frames = int(round(duration * fps))
    if n_frames < 2 * repetitions or fps <= 0:
        raise ValueError(f"duration, fps: expected at least 2 frames per repetition, got "
                         f"{duration} s at {fps} fps for {repetitions} repetitions")
    times = np.arange(n_frames) / fps
    q, timeline = task_coordinates(model, task, times, repetitions=repetitions, seed=seed)
    kinematics = model.marker_kinematics(q, participant.scales, participant.offsets,
                                         with_jacobians=False)
    markers_W = kinematics.positions
    kmap = load_keypoint_map(keypoint_convention).for_side(model.side)
    observed = [m for m in model.marker_names if m in kmap]
    idx = model.marker_index(observed)
    obj = _object_track(model, task, q, participant, timeline, times) if paradigm == "object" else None
    occluded = (occlusion_mask(rig, obj, markers_W[:, idx]) if obj is not None
                else np.zeros((len(rig), n_frames, len(idx)), bool))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4]))
    keypoints, clean, outlier = simulate_detections(
        rig, markers_W[:, idx], observed, occluded, noise, rng,
        mirror_W=_mirror_through_thorax(model, q, markers_W[:, idx]), fps=fps)
    hold = np.zeros(n_frames, bool)
    for start, end in timeline.hold:
        hold |= (times >= start) & (times <= end)
    return SyntheticRecording(
        name=name or f"{participant.name}_{task}", participant=participant.name, task=task,
        paradigm=paradigm, coordinates=q, markers_W=markers_W, keypoints=keypoints,
        clean_uv=clean, occluded=occluded, outlier=outlier, posture_hold=hold, object=obj)


def make_study(model: ArmHandModel, *, n_participants: int = 2, tasks: Sequence[str] = TASKS,
               recordings_per_task: int = 1, n_cameras: int = 8, duration: float = 15.0,
               fps: float = 30.0, noise: KeypointNoise = KeypointNoise(), seed: int = 0,
               rig: CameraRig | None = None) -> SyntheticStudy:
    """A whole synthetic study: participants x tasks x recordings, deterministic in ``seed``."""
    for label, value in (("n_participants", n_participants), ("recordings_per_task", recordings_per_task)):
        if value < 1:
            raise ValueError(f"{label}: expected >= 1, got {value}")
    if not tasks:
        raise ValueError("tasks: expected at least one task")
    for task in tasks:
        paradigm_of(task)
    rig = rig or make_rig(n_cameras, seed=seed)
    participants = tuple(make_participant(model, f"P{p + 1:02d}", seed=seed * 1000 + p)
                         for p in range(n_participants))
    recordings = []
    for p, participant in enumerate(participants):
        for t, task in enumerate(tasks):
            for r in range(recordings_per_task):
                recordings.append(simulate_recording(
                    model, rig, participant, task, name=f"{participant.name}_{task}_{r + 1}",
                    duration=duration, fps=fps, noise=noise,
                    seed=int(np.random.SeedSequence([seed, p, t, r]).generate_state(1)[0])))
    return SyntheticStudy(rig, model.side, participants, tuple(recordings),
                          recordings[0].keypoints.keypoint_names if recordings else ())
