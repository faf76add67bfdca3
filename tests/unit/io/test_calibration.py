"""anipose / Pose2Sim calibration files: round trips, units, natural order, errors, real data."""

import warnings

import cv2
import numpy as np
import pytest
import tomli_w
import tomllib

from drakehand.base.natural_order import natural_key
from drakehand.camera import Camera, CameraRig
from drakehand.io.calibration import CalibrationUnitWarning, read_calibration, read_text_calibration, write_calibration


def make_rig(n=3, k3=0.01):
    cams = []
    for i in range(n):
        angle = 2 * np.pi * i / n
        R, _ = cv2.Rodrigues(np.array([0.1, angle, 0.05]))
        cams.append(Camera(name=f"cam_{i + 1}", K=np.array([[1500.0, 0, 1024], [0, 1501, 768], [0, 0, 1]]),
                           distortion=np.array([-0.1, 0.02, 0.001, -0.002, k3]), R_CW=R,
                           p_CW=np.array([0.1 * i, -0.2, 2.5]), image_size=(2048, 1536)))
    return CameraRig(tuple(cams))


def assert_same_rig(a, b):
    assert a.names == b.names
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.K, y.K)
        np.testing.assert_allclose(x.distortion, y.distortion)
        np.testing.assert_allclose(x.R_CW, y.R_CW, atol=1e-12)
        np.testing.assert_allclose(x.p_CW, y.p_CW, atol=1e-12)
        assert x.image_size == y.image_size


@pytest.mark.parametrize("unit", ["m", "mm"])
def test_anipose_round_trip(tmp_path, unit):
    rig = make_rig()
    path = tmp_path / "calibration.toml"
    write_calibration(rig, path, unit=unit)
    assert_same_rig(read_calibration(path, unit=unit), rig)
    if unit == "mm":
        assert "2500.0" in path.read_text()


def test_pose2sim_round_trip_and_k3_refused(tmp_path):
    rig = make_rig(k3=0.0)
    path = tmp_path / "Calib.toml"
    write_calibration(rig, path, flavour="pose2sim")
    text = path.read_text()
    assert "[cam_1]" in text and "fisheye = false" in text
    assert_same_rig(read_calibration(path, unit="m"), rig)
    with pytest.raises(ValueError, match="k3 = 0.01 cannot be written in the Pose2Sim flavour"):
        write_calibration(make_rig(k3=0.01), path, flavour="pose2sim")


def test_natural_camera_order(tmp_path):
    rig = make_rig(12, k3=0.0)
    shuffled = CameraRig(tuple(rig[i] for i in [10, 2, 0, 11, 1, 9, 3, 4, 5, 6, 7, 8]))
    path = tmp_path / "c.toml"
    write_calibration(shuffled, path, flavour="pose2sim")
    names = read_calibration(path, unit="m").names
    assert names == tuple(f"cam_{i}" for i in range(1, 13))  # cam_2 before cam_10
    assert sorted(["cam_10", "cam_2", "cam_1"], key=natural_key) == ["cam_1", "cam_2", "cam_10"]
    explicit = read_calibration(path, unit="m", camera_order=["cam_3", "cam_1"])
    assert explicit.names == ("cam_3", "cam_1")


def test_rotation_as_matrix(tmp_path):
    rig = make_rig(2)
    path = tmp_path / "c.toml"
    write_calibration(rig, path)
    document = tomllib.loads(path.read_text())
    assert len(document["cam_0"]["rotation"]) == 3  # written as a Rodrigues vector
    document["cam_0"]["rotation"] = rig[0].R_CW.tolist()
    path.write_text(tomli_w.dumps(document))
    assert_same_rig(read_calibration(path, unit="m"), rig)


def test_implausible_unit_is_an_error_unless_forced(tmp_path):
    path = tmp_path / "c.toml"
    write_calibration(make_rig(), path, unit="mm")  # translations written in mm
    with pytest.raises(ValueError, match=r"c\.toml: unit: with unit='m' the cameras are a median 4297 m apart, "
                                         r"implausible .*is the unit 'mm'\? \(force_unit / --force-unit accepts it\)"):
        read_calibration(path, unit="m")
    with pytest.warns(CalibrationUnitWarning, match=r"is the unit 'mm'\?"):
        read_calibration(path, unit="m", force_unit=True)
    write_calibration(make_rig(), path, unit="m")
    with pytest.raises(ValueError, match=r"is the unit 'm'\?"):
        read_calibration(path, unit="mm")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_calibration(path, unit="m")
    with pytest.raises(ValueError, match=r"unit: expected one of \['m', 'mm'\], got 'cm'"):
        read_calibration(path, unit="cm")


def test_malformed_files_name_file_table_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    write_calibration(make_rig(2), path)
    good = path.read_text()
    path.write_text(good.replace("matrix = [", "matrix = [[1.0, 2.0], ", 1))
    with pytest.raises(ValueError, match=r"bad\.toml: \[cam_0\]\.matrix: expected a 3x3 array"):
        read_calibration(path, unit="m")
    path.write_text(good.replace("translation", "translatio", 1))
    with pytest.raises(ValueError, match=r"bad\.toml: \[cam_0\]\.translation: missing field"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read_calibration(path, unit="m")
    path.write_text("[cam_0]\nmatrix = 3\n[cam_0.x]\n")
    with pytest.raises(ValueError, match=r"bad\.toml"):
        read_calibration(path, unit="m")
    path.write_text("not toml ===")
    with pytest.raises(ValueError, match=r"bad\.toml: not valid TOML"):
        read_calibration(path, unit="m")
    with pytest.raises(ValueError, match=r"missing\.toml: file not found"):
        read_calibration(tmp_path / "missing.toml", unit="m")


@pytest.mark.shared_data
def test_reads_the_pose2sim_demo_calibration(shared_data):
    path = shared_data / "pose2sim_demo" / "S00_Calibration" / "Calib_qualisys.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # metres are plausible for this rig: no warning
        rig = read_calibration(path, unit="m")
    assert rig.names == ("cam_01", "cam_02", "cam_03", "cam_04")
    cam = rig["cam_01"]
    assert cam.image_size == (1088, 1920)
    np.testing.assert_allclose(cam.K[0, 0], 1681.244873046875)
    np.testing.assert_allclose(cam.distortion, [-0.000721609375, 0.002187234375, 9.5e-06,
                                                1.078125e-05, 0.0])
    R, _ = cv2.Rodrigues(np.array([1.6882754799999993, 1.0483220499999997, -0.41955852000000016]))
    np.testing.assert_allclose(cam.R_CW, R)
    # Cameras a few metres from the lab origin (Qualisys, Z up).
    distances = np.linalg.norm(rig.centers_W, axis=1)
    assert np.all((distances > 1.0) & (distances < 10.0))


HAND_WRITTEN = """# two cameras as anipose writes them (translations in mm), with an extra metadata table
[cam_0]
name = "left"
size = [1280, 720]
matrix = [[900.0, 0.0, 640.5], [0.0, 905.0, 359.5], [0.0, 0.0, 1.0]]
distortions = [-0.12, 0.03, 0.001, -0.0005, 0.0]
rotation = [0.05, -0.3, 0.02]
translation = [120.0, -40.0, 2100.0]

[cam_1]
name = "right"
size = [1280, 720]
matrix = [[910.0, 0.0, 630.0], [0.0, 912.0, 362.0], [0.0, 0.0, 1.0]]
distortions = [-0.1, 0.02, 0.0, 0.0, 0.001]
rotation = [[0.9950041652780258, 0.0, 0.09983341664682815], [0.0, 1.0, 0.0],
            [-0.09983341664682815, 0.0, 0.9950041652780258]]
translation = [-300.0, 10.0, 2000.0]

[metadata]
adjusted = true
error = 0.31
"""


def test_a_hand_written_calibration_projects_as_opencv(tmp_path):
    """Without ../shared: every value of a hand-written file reaches the rig, and projecting through
    it equals cv2.projectPoints with the file's own numbers."""
    path = tmp_path / "calibration.toml"
    path.write_text(HAND_WRITTEN)
    rig = read_calibration(path, unit="mm")
    assert rig.names == ("left", "right") and rig["left"].image_size == (1280, 720)
    points = np.array([[0.1, 0.05, 0.2], [-0.2, 0.1, -0.1], [0.0, 0.0, 0.0]])
    for camera, (rvec, tvec_mm, K, dist) in zip(rig, (
            ([0.05, -0.3, 0.02], [120.0, -40.0, 2100.0], [[900.0, 0, 640.5], [0, 905.0, 359.5], [0, 0, 1]],
             [-0.12, 0.03, 0.001, -0.0005, 0.0]),
            (cv2.Rodrigues(np.array([[0.9950041652780258, 0.0, 0.09983341664682815], [0.0, 1.0, 0.0],
                                     [-0.09983341664682815, 0.0, 0.9950041652780258]]))[0].ravel(),
             [-300.0, 10.0, 2000.0], [[910.0, 0, 630.0], [0, 912.0, 362.0], [0, 0, 1]], [-0.1, 0.02, 0, 0, 0.001]))):
        expected, _ = cv2.projectPoints(points, np.array(rvec, float), np.array(tvec_mm) / 1000.0,
                                        np.array(K), np.array(dist))
        np.testing.assert_allclose(camera.project(points), expected[:, 0], atol=1e-6)
    np.testing.assert_allclose(rig["right"].R_CW[0, 2], 0.09983341664682815)


def test_calibration_error_branches(tmp_path):
    path = tmp_path / "c.toml"
    cases = {
        HAND_WRITTEN.replace("matrix = [[900.0, 0.0, 640.5], [0.0, 905.0, 359.5], [0.0, 0.0, 1.0]]", "matrix = 3", 1):
            r"c\.toml: \[cam_0\]\.matrix: expected a 3x3 array of numbers, got 3",
        HAND_WRITTEN.replace("matrix = [[910.0, 0.0, 630.0], [0.0, 912.0, 362.0], [0.0, 0.0, 1.0]]\n", "", 1):
            r"c\.toml: \[cam_1\]\.matrix: missing field",
        HAND_WRITTEN.replace('size = [1280, 720]', 'size = "hd"', 1): r"\[cam_0\]\.size: expected \[width, height\]",
        HAND_WRITTEN.replace("rotation = [0.05, -0.3, 0.02]", "rotation = [0.05, true, 0.02]", 1):
            r"\[cam_0\]\.rotation: expected a Rodrigues vector",
        HAND_WRITTEN.replace("translation = [120.0, -40.0, 2100.0]", "translation = [120.0, -40.0]", 1):
            r"\[cam_0\]\.translation: expected 3 numbers",
        HAND_WRITTEN.replace('name = "right"', 'name = 7', 1): r"\[cam_1\]\.name: expected a string, got 7",
        HAND_WRITTEN.replace("distortions = [-0.12, 0.03, 0.001, -0.0005, 0.0]", "distortions = [0.1, 0.2, 0.3]", 1):
            r"\[cam_0\]\.distortions: expected 4 or 5 numbers, got 3",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            read_calibration(path, unit="mm")
    extras = HAND_WRITTEN.replace('[cam_1]', '[cam_1]\ncolour = "red"', 1)
    path.write_text('CreationDate = 2026-01-01T10:00:00\n' + extras)
    with pytest.warns(UserWarning) as caught:  # one warning listing everything ignored
        rig = read_calibration(path, unit="mm")
    assert [str(w.message).split(": ", 1)[1] for w in caught] == [
        "ignoring entries that are not camera fields: CreationDate, [cam_1].colour"]
    assert rig.names == ("left", "right")
    with pytest.raises(ValueError, match=r"camera_order: \['middle'\] not in"):
        path.write_text(HAND_WRITTEN)
        read_calibration(path, unit="mm", camera_order=["middle"])


# ------------------------------------------------------------------------------------------------
# The plain text of OpenCV stereo-calibration scripts (handpose3d's camera_parameters)
def write_text_calibration(folder, rig, metres_per_unit, comment_block=True):
    """The files such a script writes: c<i>.dat, rot_trans_c<i>.dat (translations in board units)."""
    folder.mkdir(exist_ok=True)
    for i, camera in enumerate(rig):
        rows = lambda m: "\n".join(" ".join(repr(float(v)) for v in row) + " " for row in np.atleast_2d(m))  # noqa: E731
        (folder / f"c{i}.dat").write_text(f"intrinsic:\n{rows(camera.K)}\ndistortion:\n{rows(camera.distortion)}\n")
        text = f"R:\n{rows(camera.R_CW)}\nT:\n{rows((camera.p_CW / metres_per_unit)[:, None])}\n"
        if comment_block and i == 1:  # such scripts append the camera-to-camera pose after a comment
            text += ("\n#below is rotation and translation to go from cam0 to cam1.\n"
                     "R:\n1 0 0\n0 1 0\n0 0 1\nT:\n9\n9\n9\n")
        (folder / f"rot_trans_c{i}.dat").write_text(text)


def test_plain_text_calibration_reads_back_the_rig_it_was_written_from(tmp_path):
    rig = CameraRig(tuple(Camera(f"c{i}", c.K, c.distortion, c.R_CW, c.p_CW, c.image_size)
                          for i, c in enumerate(make_rig(3))))
    write_text_calibration(tmp_path / "params", rig, metres_per_unit=0.025)
    read = read_text_calibration(tmp_path / "params", metres_per_unit=0.025, image_size=(2048, 1536))
    assert_same_rig(read, rig)  # the comment block after '#' is not a second R/T


def test_plain_text_calibration_errors_name_the_file_and_block(tmp_path):
    rig = CameraRig(tuple(Camera(f"c{i}", c.K, c.distortion, c.R_CW, c.p_CW, c.image_size)
                          for i, c in enumerate(make_rig(2))))
    folder = tmp_path / "params"

    def error(**kwargs):
        args = {"metres_per_unit": 0.025, "image_size": (2048, 1536)} | kwargs
        with pytest.raises(ValueError) as caught:
            read_text_calibration(folder, **args)
        return str(caught.value)

    assert error().endswith("params: not a folder (expected c<i>.dat and rot_trans_c<i>.dat files)")
    write_text_calibration(folder, rig, 0.025)
    assert error(metres_per_unit=-1.0) == "metres_per_unit: expected a length in metres > 0, got -1.0"
    assert error(metres_per_unit=25.0).startswith(f"{folder}: unit: with unit='25 m' the cameras are a median")
    assert "focal lengths" in error(image_size=(20, 15)) and "c0.dat: intrinsic" in error(image_size=(20, 15))
    (folder / "rot_trans_c1.dat").unlink()
    assert error() == f"{folder / 'rot_trans_c1.dat'}: file not found (the pose of the camera of c1.dat)"
    write_text_calibration(folder, rig, 0.025)
    text = (folder / "c1.dat").read_text()
    (folder / "c1.dat").write_text(text.replace("distortion:", "distortions:"))
    assert error() == (f"{folder / 'c1.dat'}: distortion: missing (expected a line 'distortion:' and 1 rows "
                       "of 5 numbers; has ['distortions', 'intrinsic'])")
    lines = text.splitlines()
    (folder / "c1.dat").write_text("\n".join(lines[:2] + lines[3:]))
    assert error() == (f"{folder / 'c1.dat'}: intrinsic (line 1): expected 3 rows of 3 numbers, "
                       "got rows of [3, 3] numbers")
    (folder / "c1.dat").write_text(text.replace("0.0", "zero", 1))
    assert error() == f"{folder / 'c1.dat'}: line 2: expected numbers or a label such as 'R:', got " + repr(
        text.splitlines()[1].replace("0.0", "zero", 1).strip())
    (folder / "c1.dat").write_text("1 2 3\n" + text)
    assert error() == f"{folder / 'c1.dat'}: line 1: numbers before any label such as 'intrinsic:'"
    (folder / "c1.dat").write_text(text)
    pose = (folder / "rot_trans_c0.dat").read_text()
    (folder / "rot_trans_c0.dat").write_text(pose.replace("R:\n", "R:\n2 0 0\n0 2 0\n0 0 2\nX:\n", 1))
    assert error() == f"{folder / 'rot_trans_c0.dat'}: R: the 3x3 matrix is not a rotation"
    (folder / "rot_trans_c0.dat").write_text(pose.replace("T:\n", "T:\nnan\n", 1).replace("\n\n", "\n"))
    assert "rot_trans_c0.dat: T (line 5): expected 3 rows of 1 numbers" in error()


def test_calibration_convert_writes_the_toml_in_metres(tmp_path, capsys):
    from drakehand.cli import main

    rig = make_rig(3)
    write_calibration(rig, tmp_path / "mm.toml", unit="mm")
    assert main(["calibration", "convert", str(tmp_path / "mm.toml"), "--out", str(tmp_path / "m.toml")]) == 2
    expected = "--unit: expected m or mm for a TOML calibration (its translations)"
    assert capsys.readouterr().err.strip().endswith(expected)
    assert main(["calibration", "convert", str(tmp_path / "mm.toml"), "--unit", "mm", "--out",
                 str(tmp_path / "m.toml")]) == 0
    assert_same_rig(read_calibration(tmp_path / "m.toml", unit="m"), rig)
    text_rig = CameraRig(tuple(Camera(f"c{i}", c.K, c.distortion, c.R_CW, c.p_CW, c.image_size)
                               for i, c in enumerate(rig)))
    write_text_calibration(tmp_path / "params", text_rig, metres_per_unit=0.025)
    assert main(["calibration", "convert", str(tmp_path / "params"), "--out", str(tmp_path / "t.toml")]) == 2
    assert "expected --metres-per-unit and --image-size WxH" in capsys.readouterr().err
    assert main(["calibration", "convert", str(tmp_path / "params"), "--metres-per-unit", "0.025",
                 "--image-size", "2048x1536", "--out", str(tmp_path / "t.toml")]) == 0
    assert_same_rig(read_calibration(tmp_path / "t.toml", unit="m"), text_rig)
    assert main(["calibration", "convert", str(tmp_path / "params"), "--metres-per-unit", "0.025",
                 "--image-size", "2048 by 1536", "--out", str(tmp_path / "t.toml")]) == 2
    assert "--image-size 2048 by 1536: expected WIDTHxHEIGHT in pixels (720x720)" in capsys.readouterr().err
