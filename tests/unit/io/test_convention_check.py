"""Keypoints read with the neighbouring OpenPose order are refused, naming the right one; keypoints
read in their own order pass (synthetic whole-body detections, and Pose2Sim's real BODY_25B)."""

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.camera import CameraRig
from drakehand.cli import main
from drakehand.io.calibration import read_calibration, write_calibration
from drakehand.io.convention_check import MAX_MISFIT, check_convention, convention_fit
from drakehand.io.keypoint_files import read_openpose, read_recording
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.synthetic.whole_body import whole_body_keypoints


@pytest.fixture(scope="module")
def body25b(both_model):
    """(rig, BODY_25B keypoints of a two-arm synthetic recording as OpenPose writes them)."""
    rig = syn.make_rig(seed=3)
    participant = syn.make_participant(both_model, "P01", seed=4)
    rec = syn.simulate_recording(both_model, rig, participant, "drinking", duration=4.0, repetitions=1, seed=5,
                                 keypoint_convention="openpose_body25b")
    return rig, whole_body_keypoints(both_model, rig, rec, "openpose_body25b", seed=6)


def read_as(keypoints, convention):
    kmap = load_keypoint_map(convention)
    return Keypoints2D(keypoints.data, keypoints.camera_names, kmap.keypoints, keypoints.fps), kmap


@pytest.mark.parametrize("side", ["right", "left", "both"])
def test_the_right_order_passes_and_the_neighbouring_one_is_refused(request, body25b, side):
    model = request.getfixturevalue(f"{side}_model")
    rig, keypoints = body25b
    check_convention(model, rig, *read_as(keypoints, "openpose_body25b"), "rec")  # no error
    assert convention_fit(model, rig, *read_as(keypoints, "openpose_body25b")).misfit < MAX_MISFIT / 2
    with pytest.raises(ValueError, match=r"^rec: read as openpose_body25, the triangulated bones are a mean "
                       r"\d+% off .*; read as openpose_body25b, \d+%: are these openpose_body25b keypoints\?"):
        check_convention(model, rig, *read_as(keypoints, "openpose_body25"), "rec")


def test_a_bone_misfit_is_the_bones_disproportion_not_the_participants_size(right_model, body25b):
    rig, keypoints = body25b
    given = convention_fit(right_model, rig, *read_as(keypoints, "openpose_body25b"))
    # a participant 30 % larger: the cameras' translations 1.3x put every triangulated point, and
    # every bone, at 1.3x
    big_rig = CameraRig(tuple(replace(c, p_CW=1.3 * c.p_CW) for c in rig))
    bigger = convention_fit(right_model, big_rig, *read_as(keypoints, "openpose_body25b"))
    assert bigger.misfit == pytest.approx(given.misfit, abs=1e-6)


def write_openpose(keypoints, folder):
    """OpenPose's layout: a folder per camera, a file per frame with one person."""
    for c, camera in enumerate(keypoints.camera_names):
        (folder / camera).mkdir(parents=True)
        for f in range(keypoints.n_frames):
            points = np.nan_to_num(keypoints.data[c, f]).round(2).ravel().tolist()
            (folder / camera / f"{camera}_{f:012d}_keypoints.json").write_text(
                json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": points}]}))


def test_the_command_line_refuses_the_neighbouring_order_before_fitting(body25b, tmp_path, capsys):
    rig, keypoints = body25b
    write_openpose(keypoints.select(frames=slice(0, 40)), tmp_path / "op")
    write_calibration(rig, tmp_path / "calibration.toml")
    arguments = ["fit", "--calibration", str(tmp_path / "calibration.toml"), "--keypoints", str(tmp_path / "op"),
                 "--unit", "m", "--fps", "30", "--out", str(tmp_path / "out"), "--keypoint-map"]
    assert main(arguments + ["openpose_body25"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(r"op: read as openpose_body25, .* are these openpose_body25b keypoints\? "
                                       r"\(--keypoint-map / keypoint_map openpose_body25b\)$", err[0]), err
    assert not [p for p in (tmp_path / "out").rglob("*") if p.is_file()]  # nothing fitted, nothing written


def test_pose2sims_real_body25b_passes_and_read_as_body25_is_refused(shared_data, right_model, left_model,
                                                                   both_model):
    demo = shared_data / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    for trial in ("S00_P00_T00_StaticTrial", "S00_P00_T01_BalancingTrial"):
        folder = demo / "S00_P00_SingleParticipant" / trial / "pose-associated"
        for model in (right_model, left_model, both_model):
            assert read_recording(model, rig, folder, fps=60, keypoint_map="openpose_body25b").n_frames > 0
            with pytest.raises(ValueError, match="are these openpose_body25b keypoints"):
                read_recording(model, rig, folder, fps=60, keypoint_map="openpose_body25")
    raw = read_openpose({n: folder / f"cam{n[-2:]}_json" for n in rig.names}, fps=60, convention="openpose_body25b")
    assert convention_fit(right_model, rig, *read_as(raw, "openpose_body25b")).misfit < 0.2
