"""Videos to keypoints to joint angles, offline: MediaPipe Holistic (in the detector's own
environment) on the Pose2Sim demo's four synchronised videos gives, bit for bit, the landmarks the
shared data's README documents for MediaPipe 0.10.21 (``derived/mediapipe_holistic_balancing.npz``),
and the chain videos -> keypoints -> both methods -> report runs through ``drakehand study run``.
Skipped without the shared recordings. The detector's environment (``drakehand.detect.environment``)
is never created here (it is about 100 MB from the package registry): where it is absent the tests
that run the detector skip, or fail where DRAKEHAND_REQUIRE_DETECTOR=1 asks for them; create it
with ``drakehand detect --setup``."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drakehand.detect.environment import detector_python
from drakehand.detect.videos import detect_videos
from drakehand.io.keypoint_files import read_npz
from drakehand.study.runner import run_study

CAMERAS = ("cam01", "cam02", "cam03", "cam04")
SHARED = Path(os.environ.get("DRAKEHAND_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


def detector_environment() -> Path:
    """The detector's environment, as found (never created or downloaded): a skip with the reason
    where it is absent, a failure where DRAKEHAND_REQUIRE_DETECTOR=1 requires the detector tests."""
    try:
        return detector_python(create=False).parent.parent
    except RuntimeError as error:
        message = f"{error}; the tests never download the detector environment"
    if os.environ.get("DRAKEHAND_REQUIRE_DETECTOR") == "1":
        pytest.fail(f"{message}; DRAKEHAND_REQUIRE_DETECTOR=1 requires the detector tests")
    pytest.skip(message)


def one_recording_study(folder, calibration, keypoints, *, participant, name, side="right"):
    """``drakehand study run`` of one detected recording (whole-body map) into folder/results;
    both methods finish it."""
    manifest = folder / "study.toml"
    manifest.write_text(f'[study]\nname = "videos"\ncalibration = "{calibration}"\nunit = "m"\n'
                        f'keypoint_map = "mediapipe_holistic75"\nside = "{side}"\n'
                        f'[[recordings]]\nparticipant = "{participant}"\nname = "{name}"\ntask = "{name}"\n'
                        f'paradigm = "posture"\nkeypoints = "{keypoints}"\n')
    status = run_study(manifest, folder / "results", progress=False)
    for method in ("two_stage", "end_to_end"):
        assert status["participants"][participant][method]["state"] == "done"


@pytest.fixture(scope="module")
def detected(tmp_path_factory):
    trial = SHARED / "pose2sim_demo" / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial" / "videos"
    if not trial.is_dir():
        pytest.skip(f"the Pose2Sim demo's videos are not at {trial}")
    environment = detector_environment()
    out = tmp_path_factory.mktemp("detect")
    return SHARED, out, detect_videos([trial / f"{c}.mp4" for c in CAMERAS], out, environment=environment,
                                      progress=False)


def test_the_detector_gives_mediapipes_documented_landmarks_on_the_real_videos(detected):
    shared, out, path = detected
    reference = np.load(shared / "pose2sim_demo" / "derived" / "mediapipe_holistic_balancing.npz")
    keypoints = read_npz(path)
    assert keypoints.camera_names == CAMERAS and keypoints.data.shape == (4, 100, 75, 3)
    np.testing.assert_array_equal(keypoints.data[..., :2], reference["keypoints2d"])  # NaN where not found
    np.testing.assert_array_equal(keypoints.data[..., :33, 2], reference["pose_visibility"])
    found = np.stack([np.load(out / f"{c}.holistic.npz")["found"] for c in CAMERAS])  # (4, 100, 3)
    assert found[..., 0].all()  # the body in every frame of every camera
    assert (found[..., 1:].mean(axis=1) >= 0.5).all()  # each hand in at least half of each camera's frames


def test_videos_to_joint_angles_and_report_through_a_study(detected, tmp_path):
    shared, out, path = detected
    calibration = shared / "pose2sim_demo" / "S00_Calibration" / "Calib_qualisys.toml"
    one_recording_study(tmp_path, calibration, path, participant="S00", name="balancing")
    reprojection = pd.read_csv(tmp_path / "results" / "tables" / "reprojection.csv")
    median = reprojection.set_index("method")["median_px"]
    # the views agree through the calibration about as well as MediaPipe's hands do (README: 12-17 px)
    assert median["end_to_end"] < 20 and median["two_stage"] < 20, median
    # and straight from detection: each view agrees with the others through the calibration
    from drakehand.io.calibration import read_calibration
    from drakehand.io.keypoint_files import read_recording
    from drakehand.model import load_model
    from drakehand.two_stage.triangulation import triangulate

    rig = read_calibration(calibration, unit="m")
    by_camera = triangulate(rig, read_recording(load_model("both"), rig, path, keypoint_map="mediapipe_holistic75")
                            ).median_error_by_camera()
    assert all(0 < e < 20 for e in by_camera.values()), by_camera
    page = (tmp_path / "results" / "report.html").read_text()
    assert "figures/difference_map.png" in page  # the two methods compared, joint by joint
    assert (tmp_path / "results" / "figures" / "difference_map.png").stat().st_size > 10_000


def test_hand_videos_to_joint_angles_through_the_plain_text_calibration(hands_detected, tmp_path):
    """The handpose3d chain as a user runs it: its plain-text stereo calibration converted to the
    TOML in metres (``drakehand calibration convert``; one board unit 4.2 cm, the README's 4-4.5 cm),
    the detected hand through both methods and the report. The converted rig is the one the shared
    data's README documents (its arrays in ``derived/``), and both methods reproject the real hand
    within a few pixels (the README: two-view reprojection about 1.5 px after triangulation)."""
    from drakehand.io.calibration import read_calibration

    out, path = hands_detected
    calibration = tmp_path / "calibration.toml"
    done = subprocess.run([sys.executable, "-m", "drakehand", "calibration", "convert",
                           str(SHARED / "handpose3d_2cam" / "camera_parameters"), "--out", str(calibration),
                           "--metres-per-unit", "0.042", "--image-size", "720x720"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rig = read_calibration(calibration, unit="m")
    documented = np.load(SHARED / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
    for i, camera in enumerate(rig):
        np.testing.assert_allclose(camera.K, documented["K"][i], rtol=1e-12)
        np.testing.assert_allclose(camera.R_CW, documented["R"][i], atol=1e-12)
        np.testing.assert_allclose(camera.p_CW, documented["t"][i] * 0.042, atol=1e-12)
    one_recording_study(tmp_path, calibration, path, participant="H0", name="mouse", side="right")
    median = pd.read_csv(tmp_path / "results" / "tables" / "reprojection.csv").set_index("method")["median_px"]
    assert median["end_to_end"] < 5 and median["two_stage"] < 5, median
    assert "figures/difference_map.png" in (tmp_path / "results" / "report.html").read_text()


def test_a_calibration_without_its_unit_is_refused_before_any_detection(tmp_path):
    done = subprocess.run([sys.executable, "-m", "drakehand", "detect", str(tmp_path / "cam01.mp4"), "--calibration",
                           str(tmp_path / "calib.toml"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and done.stderr.strip().endswith("--unit: expected m or mm with --calibration "
                                                                 "(the calibration's translations)")


def test_camera_names_one_per_video_or_refused_before_any_detection(tmp_path):
    videos = [str(tmp_path / "a.mp4"), str(tmp_path / "b.mp4")]
    done = subprocess.run([sys.executable, "-m", "drakehand", "detect", *videos, "--cameras", "c0",
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert done.stderr.strip().endswith("--cameras c0: expected 2 distinct names, one per video")


def test_the_command_names_a_video_it_cannot_read(tmp_path):
    environment = detector_environment()  # the detector's own process finds the video unreadable
    broken = tmp_path / "cam01.mp4"
    broken.write_bytes(b"not a video")
    done = subprocess.run([sys.executable, "-m", "drakehand", "detect", str(broken), "--out", str(tmp_path / "o"),
                           "--detector-env", str(environment), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(f"drakehand detect: error: {broken}: ")


@pytest.fixture(scope="module")
def hands_detected(tmp_path_factory):
    media = SHARED / "handpose3d_2cam" / "media"
    if not media.is_dir():
        pytest.skip(f"the handpose3d videos are not at {media}")
    environment = detector_environment()
    out = tmp_path_factory.mktemp("hands")
    videos = [media / f"cam{i}_test.mp4" for i in range(2)]
    return out, detect_videos(videos, out, camera_names=("c0", "c1"), environment=environment, solution="hands",
                              max_hands=1, progress=False)


def test_hands_alone_are_mediapipe_hands_documented_landmarks_on_the_persons_side(hands_detected):
    """The shared data's Hands detections (max_num_hands 1): the same landmarks, put on the right
    hand wherever MediaPipe's mirror-image label says "Left" (anatomically right), on the left in
    the few frames its label flips; the right hand found in nearly every frame."""
    _, path = hands_detected
    reference = np.load(SHARED / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
    keypoints = read_npz(path)
    right, left = keypoints.data[:, :, 33:54], keypoints.data[:, :, 54:75]
    labelled_right = reference["handedness_label"] == "Left"
    np.testing.assert_array_equal(right[labelled_right][..., :2], reference["keypoints2d"][labelled_right])
    np.testing.assert_array_equal(left[reference["handedness_label"] == "Right"][..., :2],
                                  reference["keypoints2d"][reference["handedness_label"] == "Right"])
    # (the scores as MediaPipe's float32 inference gives them: its last bit differs from CPU to CPU)
    np.testing.assert_allclose(right[labelled_right][:, 0, 2], reference["handedness_score"][labelled_right],
                               rtol=1e-6, atol=0)
    assert (np.isfinite(right[..., 0, 0]).mean(axis=1) > 0.9).all()
    assert np.isnan(keypoints.data[:, :, :33, :2]).all()  # Hands finds no body


def test_the_two_views_of_the_detected_hand_agree_through_the_calibration(hands_detected):
    """Triangulated through the shared stereo calibration, the detected hand reprojects within a few
    pixels in both views (the README: about 1.5 px)."""
    from drakehand.camera import Camera, CameraRig
    from drakehand.two_stage.triangulation import triangulate

    _, path = hands_detected
    calibration = np.load(SHARED / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
    rig = CameraRig(tuple(Camera(f"c{i}", calibration["K"][i], calibration["dist"][i], calibration["R"][i],
                                 calibration["t"][i] * 0.042, tuple(calibration["image_size_wh"][i]))
                          for i in range(2)))
    keypoints = read_npz(path)
    triangulation = triangulate(rig, keypoints.select(keypoints=list(keypoints.keypoint_names[33:54])))
    median = float(np.nanmedian(triangulation.reprojection_error_px))
    assert median < 3.0, median
