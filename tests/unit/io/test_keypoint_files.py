"""Keypoint files: readers (OpenPose, MMPose, npz, CSV) and writers, with their error messages."""

import json

import numpy as np
import pytest

from drakehand.io.keypoint_files import read_csv, read_mmpose, read_npz, read_openpose, write_csv, write_npz
from drakehand.keypoints import Keypoints2D

rng = np.random.default_rng(0)


def make_keypoints(C=3, F=5, K=4, missing=0.2):
    data = np.concatenate([rng.uniform(0, 2000, (C, F, K, 2)), rng.uniform(0.1, 1, (C, F, K, 1))], -1)
    data[rng.random((C, F, K)) < missing] = [np.nan, np.nan, 0.0]
    return Keypoints2D(data, tuple(f"cam_{i}" for i in range(C)), tuple(f"k{i}" for i in range(K)), 30.0)


def test_npz_and_csv_round_trips(tmp_path):
    kp = make_keypoints()
    back = read_npz(write_npz(kp, tmp_path / "k.npz"))
    np.testing.assert_array_equal(back.data, kp.data)
    assert (back.camera_names, back.keypoint_names, back.fps) == (kp.camera_names, kp.keypoint_names, 30.0)
    back = read_csv(write_csv(kp, tmp_path / "k.csv"), fps=30.0,
                    keypoint_names=kp.keypoint_names, n_frames=kp.n_frames)
    np.testing.assert_allclose(back.data, kp.data)
    assert back.camera_names == kp.camera_names


def test_bad_files_name_the_file(tmp_path):
    path = tmp_path / "k.csv"
    path.write_text("camera,frame,keypoint,v\ncam_0,0,a,2\n")
    with pytest.raises(ValueError, match=r"k\.csv: missing columns \['u'\]; expected camera, frame, keypoint"):
        read_csv(path, fps=30)
    path.write_text("camera,frame,keypoint,u,v,confidence\ncam_0,0.5,a,1,2,1\n")
    with pytest.raises(ValueError, match=r"k\.csv: column 'frame': expected integers >= 0"):
        read_csv(path, fps=30)
    np.savez(tmp_path / "k.npz", something=np.zeros(3))
    with pytest.raises(ValueError, match=r"k\.npz: missing arrays \['keypoints'"):
        read_npz(tmp_path / "k.npz")
    np.savez(tmp_path / "p.npz", keypoints=np.zeros((1, 1, 1, 3)), camera_names=np.array([{"a": 1}]),
             keypoint_names=np.array(["k"]), fps=np.array(30.0))
    with pytest.raises(ValueError, match=r"p\.npz"):
        read_npz(tmp_path / "p.npz")  # object arrays need pickles: refused


def write_openpose(folder, frames, n=25, people_per_frame=1):
    folder.mkdir(parents=True)
    truth = {}
    for f in frames:
        people = []
        for p in range(people_per_frame):
            pts = np.c_[rng.uniform(0, 1000, (n, 2)), np.full(n, 0.3 + 0.3 * p)]
            pts[3] = 0.0  # undetected keypoint
            people.append({"person_id": [-1], "pose_keypoints_2d": pts.ravel().tolist()})
            truth[f] = pts  # the last (most confident) person is the best
        (folder / f"video_{f:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": people}))
    return truth


def test_openpose_folders(tmp_path):
    t0 = write_openpose(tmp_path / "cam_10", [0, 1, 2], people_per_frame=2)
    t1 = write_openpose(tmp_path / "cam_2", [0, 2])  # frame 1 absent
    with pytest.raises(ValueError, match=r"several people in 3 camera-frames: associating the participant needs "
                                         r"the calibration"):  # no silent guess: the default associates
        read_openpose({"cam_2": tmp_path / "cam_2", "cam_10": tmp_path / "cam_10"}, fps=60,
                      convention="openpose_body25b")
    kp = read_openpose({"cam_2": tmp_path / "cam_2", "cam_10": tmp_path / "cam_10"}, fps=60,
                       convention="openpose_body25b", person="best")
    assert kp.data.shape == (2, 3, 25, 3)
    assert kp.keypoint_names[10] == "RWrist"  # BODY_25B names
    np.testing.assert_allclose(kp.data[1, 2, 5], t0[2][5])
    np.testing.assert_allclose(kp.data[0, 2, 0], t1[2][0])
    assert not kp.observed()[0, 1].any()  # absent file -> missing frame
    assert not kp.observed()[:, :, 3].any()  # 0, 0, 0 -> missing
    first = read_openpose({"a": tmp_path / "cam_10"}, fps=60, person=0, convention="openpose_body25b")
    np.testing.assert_allclose(first.confidence[0, 0, 0], 0.3)


def test_openpose_errors(tmp_path):
    (tmp_path / "cam").mkdir()
    (tmp_path / "cam" / "f_0.json").write_text("{broken")
    with pytest.raises(ValueError, match=r"f_0\.json: not valid JSON"):
        read_openpose([tmp_path / "cam"], fps=30)
    (tmp_path / "cam" / "f_0.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": [1, 2]}]}))
    with pytest.raises(ValueError, match=r"f_0\.json: people\[0\]\.pose_keypoints_2d: expected x, y, c triplets"):
        read_openpose([tmp_path / "cam"], fps=30)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no \.json files"):
        read_openpose([tmp_path / "empty"], fps=30)


def mmpose_instances(n, score):
    return [{"keypoints": rng.uniform(0, 500, (n, 2)).tolist(), "keypoint_scores": [score] * n,
             "bbox": [[0, 0, 1, 1]], "bbox_score": 0.9}]


def test_mmpose_layouts(tmp_path):
    video = [{"frame_id": i, "instances": mmpose_instances(21, 0.8) + mmpose_instances(21, 0.2)}
             for i in range(4)]
    (tmp_path / "cam_0.json").write_text(json.dumps(video))
    demo = {"meta_info": {"keypoint_id2name": {str(i): f"p{i}" for i in range(21)}},
            "instance_info": [{"frame_id": i, "instances": mmpose_instances(21, 0.5)} for i in range(4)]}
    (tmp_path / "cam_1.json").write_text(json.dumps(demo))
    kp = read_mmpose([tmp_path / "cam_0.json", tmp_path / "cam_1.json"], fps=30, person="best")
    assert kp.camera_names == ("cam_0", "cam_1") and kp.data.shape == (2, 4, 21, 3)
    assert kp.keypoint_names[0] == "p0"  # from meta_info
    np.testing.assert_allclose(kp.data[0, 2, :, :2], video[2]["instances"][0]["keypoints"])
    np.testing.assert_allclose(kp.confidence[0], 0.8)  # the best instance
    hand = read_mmpose([tmp_path / "cam_0.json"], fps=30, convention="hand21", person=1)
    np.testing.assert_allclose(hand.confidence[0], 0.2)  # the second instance
    assert hand.keypoint_names[8] == "index_finger_tip"
    folder = tmp_path / "cam_2"
    folder.mkdir()
    for i in (0, 3):
        (folder / f"frame_{i:04d}.json").write_text(json.dumps(mmpose_instances(21, 0.7)))
    images = read_mmpose({"cam_2": folder}, fps=30)
    assert images.n_frames == 4 and not images.observed()[0, 1].any()
    (tmp_path / "bad.json").write_text(json.dumps([{"frame_id": 0, "instances": [{"keypoints": [[1, 2]],
                                                                                 "keypoint_scores": [1, 1]}]}]))
    with pytest.raises(ValueError, match=r"bad\.json: \[0\]: instances\[0\]: expected keypoints"):
        read_mmpose([tmp_path / "bad.json"], fps=30)


@pytest.mark.shared_data
def test_reads_pose2sim_openpose_folders(shared_data):
    trial = shared_data / "pose2sim_demo" / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
    folders = {f"cam_0{i}": trial / "pose-associated" / f"cam0{i}_json" for i in range(1, 5)}
    kp = read_openpose(folders, fps=60, convention="openpose_body25b")
    assert kp.data.shape == (4, 100, 25, 3)
    reference = np.load(shared_data / "pose2sim_demo" / "derived" / "pose2sim_s00_arrays.npz")
    expected = reference["balancing_keypoints2d"]
    observed = expected[..., 2] > 0
    np.testing.assert_array_equal(kp.observed(), observed)
    np.testing.assert_allclose(kp.data[observed], expected[observed], atol=1e-9)
    assert not kp.observed()[2, 52].any()  # cam03.0052.json holds an empty person {}
    assert list(kp.keypoint_names) == [str(n) for n in reference["keypoint_names"]]


def test_read_keypoints_picks_the_reader_from_the_path(tmp_path):
    from drakehand.io.keypoint_files import read_keypoints
    from drakehand.io.pose_json import write_mmpose_predictions

    kp = make_keypoints(C=2, F=3, K=21)
    np.testing.assert_array_equal(read_keypoints(write_npz(kp, tmp_path / "k.npz")).data, kp.data)
    csv = read_keypoints(write_csv(kp, tmp_path / "k.csv"), fps=30).select(keypoints=kp.keypoint_names)
    np.testing.assert_allclose(csv.data[csv.observed()], kp.data[kp.observed()])
    write_mmpose_predictions(kp, tmp_path / "mm")
    mm = read_keypoints(tmp_path / "mm", fps=30)
    assert mm.camera_names == kp.camera_names and mm.keypoint_names == kp.keypoint_names
    np.testing.assert_allclose(mm.uv[mm.observed()], kp.uv[kp.observed()], atol=1e-3)
    write_openpose(tmp_path / "op" / "cam_1", [0, 1])
    assert read_keypoints(tmp_path / "op", fps=30, convention="openpose_body25").camera_names == ("cam_1",)
    with pytest.raises(ValueError, match=r"k\.csv: this format carries no frame rate; pass fps"):
        read_keypoints(tmp_path / "k.csv")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(ValueError, match=r"x\.txt: expected a \.npz or \.csv file, or a folder"):
        read_keypoints(tmp_path / "x.txt")
    with pytest.raises(ValueError, match=r"fps: expected a positive number, got -3"):
        read_keypoints(tmp_path / "mm", fps=-3)


def test_long_format_landmark_tables(tmp_path):
    """MediaPipe-style exports: landmark ids indexing a convention, x / y, visibility where given."""
    path = tmp_path / "landmarks.csv"
    path.write_text("frame,camera,landmark_id,x,y,visibility\n"
                    "0,cam_2,12,10.0,20.0,0.9\n"       # right_shoulder (BlazePose index 12)
                    "0,cam_2,33,30.0,40.0,\n"          # right_hand_wrist: no visibility for hands
                    "1,cam_10,0,1.0,2.0,0.5\n")
    kp = read_csv(path, fps=30, convention="mediapipe_holistic75")
    assert kp.camera_names == ("cam_2", "cam_10") and kp.n_frames == 2
    assert kp.keypoint_names[:2] == ("nose", "left_eye_inner") and len(kp.keypoint_names) == 75  # declared order
    np.testing.assert_array_equal(kp.data[0, 0, 12], [10.0, 20.0, 0.9])
    np.testing.assert_array_equal(kp.data[0, 0, 33], [30.0, 40.0, 1.0])  # the default score
    np.testing.assert_array_equal(kp.data[1, 1, 0], [1.0, 2.0, 0.5])
    named = tmp_path / "named.csv"
    named.write_text("camera,frame,landmark,x,y\ncam_1,0,right_elbow,5,6\ncam_1,0,nose,7,8\n")
    by_name = read_csv(named, fps=30, convention="mediapipe_blazepose33", default_confidence=0.8)
    assert by_name.keypoint_names[0] == "nose" and by_name.confidence[0, 0, 14] == 0.8
    assert read_csv(named, fps=30).keypoint_names == ("right_elbow", "nose")  # nothing declared: as they come
    path.write_text("frame,camera,landmark_id,x,y\n0,cam_1,99,1,2\n")
    with pytest.raises(ValueError, match=r"landmarks\.csv: column 'landmark_id': expected indices 0-74 of convention "
                                         r"'mediapipe_holistic75'"):
        read_csv(path, fps=30, convention="mediapipe_holistic75")


def test_openpose_bodies_need_their_convention_and_hands_come_with_them(tmp_path):
    folder = tmp_path / "cam_1"
    folder.mkdir()
    body = np.c_[rng.uniform(0, 500, (25, 2)), np.full(25, 0.7)]
    right = np.c_[rng.uniform(0, 500, (21, 2)), np.full(21, 0.6)]
    (folder / "f_0.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": body.ravel().tolist(),
                                                             "hand_right_keypoints_2d": right.ravel().tolist(),
                                                             "hand_left_keypoints_2d": []}]}))
    (folder / "f_1.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": body.ravel().tolist()}]}))
    with pytest.raises(ValueError, match=r"25 OpenPose body keypoints are BODY_25 or BODY_25B"):
        read_openpose({"cam_1": folder}, fps=30)
    kp = read_openpose({"cam_1": folder}, fps=30, convention="openpose_body25_hands")
    assert kp.n_keypoints == 67 and kp.keypoint_names[4] == "RWrist" and kp.keypoint_names[25] == "right_hand_wrist"
    np.testing.assert_allclose(kp.data[0, 0, :25], body)
    np.testing.assert_allclose(kp.data[0, 0, 25:46], right)
    assert not kp.observed()[0, 0, 46:].any()  # no left hand found
    assert not kp.observed()[0, 1, 25:].any() and kp.observed()[0, 1, :25].all()  # no hands at all in frame 1


def test_camera_names_are_matched_by_a_documented_rule():
    from drakehand.io.keypoint_files import match_camera_names

    calibrated = ("cam_01", "cam_02", "cam_10")
    assert match_camera_names(("cam01_json", "cam02_json", "Cam-10"), calibrated) == {
        "cam01_json": "cam_01", "cam02_json": "cam_02", "Cam-10": "cam_10"}
    assert match_camera_names(("left", "cam_02"), calibrated, {"left": "cam_10"}) == {
        "left": "cam_10", "cam_02": "cam_02"}
    assert match_camera_names(("front",), calibrated) == {}  # no rule matches: the caller names the pair
    with pytest.raises(ValueError, match=r"several keypoint cameras match \['cam_01'\]"):
        match_camera_names(("cam1", "cam01"), calibrated)
    with pytest.raises(ValueError, match=r"\['nowhere'\] are neither keypoint cameras"):
        match_camera_names(("cam1",), calibrated, {"cam1": "nowhere"})
