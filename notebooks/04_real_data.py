# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Real recordings
#
# The public recordings in `../shared/data` (see its README) through the same pipeline:
#
# - **pose2sim demo**: 4 calibrated cameras; OpenPose BODY_25B (shoulder, elbow, wrist) and
#   MediaPipe Holistic right-hand keypoints, merged onto the model's markers; both methods, with an
#   overlay on the real video;
# - **handpose3d**: 2 webcams, MediaPipe hand keypoints (no confidences, hand only).
#
# There is no ground truth: we look at convergence, reprojection error and the overlays.

# %%
import os
import sys
from pathlib import Path

import numpy as np

from drakehand.camera import Camera, CameraRig
from drakehand.end_to_end import fit_end_to_end
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_openpose
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.two_stage import fit_two_stage
from drakehand.viz.overlay import overlay_reconstructions

QUICK = os.environ.get("DRAKEHAND_QUICK") == "1"
SHARED = Path(os.environ.get("DRAKEHAND_SHARED_DATA", "../shared/data"))
if not SHARED.is_dir():
    print(f"the shared recordings are not at {SHARED.resolve()}: nothing to do")
    sys.exit(0)
OUT = Path("out/notebooks/04")
model = load_model("right")

# %% [markdown]
# ## pose2sim demo: body + hand keypoints, 4 cameras

# %%
demo = SHARED / "pose2sim_demo"
rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
body = read_openpose(
    {name: trial / "pose-associated" / f"cam{name[-2:]}_json" for name in rig.names}, fps=60,
        convention="openpose_body25b")
holistic = np.load(demo / "derived" / "mediapipe_holistic_balancing.npz")
xy = holistic["keypoints2d"][:, :, 33:54]  # the right hand, in the 21-point order
# MediaPipe gives no per-keypoint confidence here: present keypoints get 0.8
HAND21 = tuple(["wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"] +
               [f"{f}_{j}" for f in ("index_finger", "middle_finger", "ring_finger", "pinky")
                for j in ("mcp", "pip", "dip", "tip")])  # the hand21 convention's names
hand = Keypoints2D(np.concatenate([xy, np.where(np.isfinite(xy[..., :1]), 0.8, 0.0)], -1), rig.names,
                   HAND21, body.fps)
frames = slice(0, 30 if QUICK else 100)
markers = Keypoints2D.merge_observations(
    body.to_markers(model, load_keypoint_map("openpose_body25b")).select(frames=frames),
    hand.to_markers(model, load_keypoint_map("hand21")).select(frames=frames))
print("observed markers:", [n for n, o in zip(markers.keypoint_names, markers.observed().any(axis=(0, 1))) if o])

# %%
recordings = {"balancing": markers}
two_stage = fit_two_stage(model, rig, recordings, participant="S00_P00")
end_to_end = fit_end_to_end(model, rig, recordings, participant="S00_P00", initial=two_stage)
for result in (two_stage, end_to_end):
    fit = result.recording("balancing")
    print(f"{result.method}: {fit.status}, frames trusted {fit.frame_ok.mean():.0%}, "
          f"median reprojection {np.nanmedian(fit.diagnostics['reprojection_error_px']):.1f} px "
          f"{fit.message}")
# What to expect: on these real detections neither method is "converged" (the hand is seen by too
# few cameras in many frames, and the statuses say so; both list joints held at limits), and the
# end-to-end fit trusts at least as many frames.
assert end_to_end.recording("balancing").frame_ok.mean() >= two_stage.recording("balancing").frame_ok.mean()

# %%
overlay = overlay_reconstructions(model, rig, "cam_01", [two_stage, end_to_end], "balancing",
                                  OUT / "pose2sim_cam01.mp4", video=trial / "videos" / "cam01.mp4",
                                  keypoints=markers, png_frames=[10])
print("overlay:", overlay["mp4"], overlay["png"])

# %% [markdown]
# ## handpose3d: one hand, 2 webcams
# Its calibration is in board units (about 4-4.5 cm each, not metres); we declare 4.2 cm so the
# model's segment lengths are of the right order, and let the fit scale the hand.

# %%
data = np.load(SHARED / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
unit_m = 0.042
rig2 = CameraRig(tuple(Camera(f"c{i}", data["K"][i], data["dist"][i], data["R"][i], data["t"][i] * unit_m,
                              tuple(data["image_size_wh"][i])) for i in range(2)))
xy = data["keypoints2d"][:, : 60 if QUICK else 378]
hand2 = Keypoints2D(np.concatenate([xy, np.where(np.isfinite(xy[..., :1]), 0.8, 0.0)], -1), rig2.names,
                    HAND21, float(data["fps"])).to_markers(model, load_keypoint_map("hand21"))
result2 = fit_end_to_end(model, rig2, {"mouse": hand2}, participant="handpose3d")
fit2 = result2.recording("mouse")
median2 = np.nanmedian(fit2.diagnostics["reprojection_error_px"])
print(f"end-to-end: {fit2.status} {fit2.message}; median reprojection {median2:.1f} px, hand scale "
      f"{result2.scales[model.scale_group_names.index('hand')]:.2f}")
assert median2 < 5.0  # the model reprojects onto the detections within a few pixels
