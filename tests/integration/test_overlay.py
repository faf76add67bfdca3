"""Overlays of reprojected markers on video frames (synthetic canvas and the shared videos)."""

import cv2
import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.camera import Camera, CameraRig
from drakehand.end_to_end import fit_end_to_end
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_openpose
from drakehand.keypoints import Keypoints2D
from drakehand.model.reprojection import project_markers
from drakehand.two_stage import fit_two_stage
from drakehand.two_stage.triangulation import TriangulationConfig, triangulate
from drakehand.viz.overlay import BGR, overlay_reconstructions, write_overlay


def test_both_methods_on_a_blank_canvas(right_model, tmp_path):
    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=1.0, seed=2)
    rec = study.recordings[0]
    two_stage = fit_two_stage(right_model, study.rig, {rec.name: rec.keypoints})
    end_to_end = fit_end_to_end(right_model, study.rig, {rec.name: rec.keypoints}, initial=two_stage)
    out = overlay_reconstructions(right_model, study.rig, "cam_2", [two_stage, end_to_end], rec.name,
                                  tmp_path / "o.mp4", keypoints=rec.keypoints, png_frames=[0, 15])
    capture = cv2.VideoCapture(str(out["mp4"]))
    assert capture.get(cv2.CAP_PROP_FRAME_COUNT) == 30
    image = cv2.imread(str(out["png"][1]))
    assert image.shape == (1536, 2048, 3)
    uv = {result.method: project_markers(right_model, study.rig.subset(["cam_2"]),
                                         result.recording(rec.name).coordinates, result.scales, result.offsets,
                                         right_model.marker_names)[0, 15] for result in (two_stage, end_to_end)}
    apart = np.linalg.norm(uv["two_stage"] - uv["end_to_end"], axis=-1)
    marker = int(np.nanargmax(apart))  # where the two methods disagree most, both dots are visible
    assert apart[marker] > 10
    for method, points in uv.items():  # each layer is drawn at its own reprojected markers
        x, y = np.round(points[marker]).astype(int)
        patch = image[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
        assert np.any(np.all(np.abs(patch - BGR[method]) < 40, axis=1)), method
    blank = np.all(image == 40, axis=-1)  # the canvas grey
    assert 0.9 < blank.mean() < 0.9999  # drawn on, but only where the arm is


def test_on_the_handpose3d_videos(shared_data, tmp_path):
    data = np.load(shared_data / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
    cameras = tuple(Camera(f"c{i}", data["K"][i], data["dist"][i], data["R"][i], data["t"][i],
                           tuple(data["image_size_wh"][i])) for i in range(2))
    rig = CameraRig(cameras)
    xy = data["keypoints2d"][:, :60]
    kp = Keypoints2D(np.concatenate([xy, np.isfinite(xy[..., :1]).astype(float)], -1), rig.names,
                     tuple(str(n) for n in data["keypoint_names"]), float(data["fps"]))
    tri = triangulate(rig, kp, TriangulationConfig(min_confidence=0.0, weight_by_confidence=False))
    reprojected = rig.project(np.nan_to_num(tri.points))
    reprojected[:, ~np.isfinite(tri.points).all(-1)] = np.nan
    out = write_overlay({"two_stage": reprojected[0]}, kp.keypoint_names, rig[0].image_size,
                        tmp_path / "cam0.mp4", fps=kp.fps,
                        video=shared_data / "handpose3d_2cam" / "media" / "cam0_test.mp4",
                        keypoints=kp.uv[0], png_frames=[30])
    assert cv2.VideoCapture(str(out["mp4"])).get(cv2.CAP_PROP_FRAME_COUNT) == 60
    frame = cv2.imread(str(out["png"][0]))
    original = cv2.VideoCapture(str(shared_data / "handpose3d_2cam" / "media" / "cam0_test.mp4"))
    original.set(cv2.CAP_PROP_POS_FRAMES, 30)
    ok, raw = original.read()
    assert ok and frame.shape == raw.shape
    changed = np.abs(frame.astype(int) - raw.astype(int)).sum(-1) > 60
    assert 200 < changed.sum() < 0.2 * changed.size  # drawn over the video, not over a blank


def test_on_the_pose2sim_videos(shared_data, tmp_path):
    demo = shared_data / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
    kp = read_openpose({n: trial / "pose-associated" / f"cam{n[-2:]}_json" for n in rig.names},
                       fps=60, convention="openpose_body25b").select(frames=slice(0, 20))
    tri = triangulate(rig, kp)
    uv = rig.project(np.nan_to_num(tri.points))
    uv[:, ~np.isfinite(tri.points).all(-1)] = np.nan
    out = write_overlay({"two_stage": uv[0]}, kp.keypoint_names, rig[0].image_size,
                        tmp_path / "cam01.mp4", fps=60, video=trial / "videos" / "cam01.mp4",
                        keypoints=kp.uv[0], png_frames=[10])
    frame = cv2.imread(str(out["png"][0]))
    original = cv2.VideoCapture(str(trial / "videos" / "cam01.mp4"))
    original.set(cv2.CAP_PROP_POS_FRAMES, 10)
    ok, raw = original.read()
    assert ok and frame.shape == (1920, 1088, 3)
    raw = cv2.resize(raw, (1088, 1920))  # the video is 1080 wide, the calibration's image 1088
    changed = np.abs(frame.astype(int) - raw.astype(int)).sum(-1) > 60
    assert 100 < changed.sum() < 0.05 * changed.size  # the skeleton drawn over the video, not a blank
    keypoint = np.round(kp.uv[0, 10][np.isfinite(kp.uv[0, 10]).all(-1)][0]).astype(int)
    assert changed[keypoint[1] - 4:keypoint[1] + 5, keypoint[0] - 4:keypoint[0] + 5].any()
    with pytest.raises(ValueError, match="cannot be opened as a video"):
        write_overlay({"two_stage": uv[0]}, kp.keypoint_names, rig[0].image_size,
                      tmp_path / "x.mp4", fps=60, video=tmp_path / "missing.mp4")
