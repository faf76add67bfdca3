"""A two-arm synthetic recording as a whole-body detector writes it: every keypoint of a
convention in its order, the points the model has no marker for (nose, eyes, ears, head top,
knees, ankles, feet) placed rigidly on the neck and hips, as a whole-body detector finds them
beside the arm's.

World axes of the synthetic rig (``drakehand.synthetic.rig``): z up, y to the participant's left,
x forward. The offsets are a typical adult's (m), not a measurement.
"""

from __future__ import annotations

import numpy as np

from drakehand.camera import CameraRig
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.synthetic.study import SyntheticRecording

# keypoint name -> (the marker it rides on, its offset in world axes (m)); "R"/"L" names take
# their side's hip for the legs.
_HEAD = {"Nose": (0.09, 0.0, 0.17), "REye": (0.07, -0.035, 0.21), "LEye": (0.07, 0.035, 0.21),
         "REar": (0.0, -0.075, 0.19), "LEar": (0.0, 0.075, 0.19), "Head": (0.0, 0.0, 0.30)}
_LEG = {"Knee": (0.03, 0.0, -0.45), "Ankle": (0.0, 0.0, -0.85), "BigToe": (0.17, 0.02, -0.9),
        "SmallToe": (0.15, 0.05, -0.9), "Heel": (-0.05, 0.0, -0.92)}
NOISE_PX = 2.0
CONFIDENCE = 0.8


def whole_body_keypoints(model: ArmHandModel, rig: CameraRig, recording: SyntheticRecording, convention: str,
                         seed: int = 0) -> Keypoints2D:
    """(C, F, K) keypoints named and ordered as ``convention``'s K keypoints.

    Args:
        model: the two-arm model ``recording`` was simulated with (with this ``convention``).
    """
    kmap = load_keypoint_map(convention)
    marker_of = {k: m for m, k in kmap.for_model(model).items()}
    column_of = {n: k for k, n in enumerate(recording.keypoints.keypoint_names)}
    points_W = whole_body_points_W(model, recording.markers_W, convention)
    rng = np.random.default_rng(seed)
    C, F = len(rig), recording.keypoints.n_frames
    data = np.full((C, F, len(kmap.keypoints), 3), np.nan)
    data[..., 2] = 0.0
    for k, name in enumerate(kmap.keypoints):
        if name in marker_of and marker_of[name] in column_of:
            data[:, :, k] = recording.keypoints.data[:, :, column_of[marker_of[name]]]
            continue
        if name in marker_of or _anchor(name)[0] is None:
            continue
        uv = rig.project(points_W[:, k]) + rng.normal(0.0, NOISE_PX, (C, F, 2))
        data[:, :, k, :2] = uv
        data[:, :, k, 2] = CONFIDENCE
    return Keypoints2D(data, recording.keypoints.camera_names, kmap.keypoints, recording.keypoints.fps)


def whole_body_points_W(model: ArmHandModel, markers_W: np.ndarray, convention: str) -> np.ndarray:
    """(F, K, 3) world positions (m) of ``convention``'s K keypoints on a body whose model markers
    are at ``markers_W`` (F, n_markers, 3): a marker's keypoint at its marker, a head or leg point
    on its anchor (the neck, a hip); NaN for the others (e.g. a face's)."""
    kmap = load_keypoint_map(convention)
    marker_of = {k: m for m, k in kmap.for_model(model).items()}
    points = np.full((len(markers_W), len(kmap.keypoints), 3), np.nan)
    for k, name in enumerate(kmap.keypoints):
        anchor, offset = (marker_of[name], np.zeros(3)) if name in marker_of else _anchor(name)
        if anchor is not None:
            points[:, k] = markers_W[:, model.marker_index([anchor])[0]] + offset
    return points


def _anchor(name: str) -> tuple[str | None, np.ndarray]:
    if name in _HEAD:
        return "neck", np.array(_HEAD[name])
    side, part = name[:1], name[1:]
    if side in "RL" and part in _LEG:
        x, y, z = _LEG[part]
        return ("hip_r" if side == "R" else "hip_l"), np.array([x, y if side == "L" else -y, z])
    return None, np.zeros(3)
