"""Property-based tests of the keypoint and calibration readers: valid data round-trips exactly, and
any malformed document gives a ValueError (a one-line message), never another exception."""

import json
import math
import warnings

import numpy as np
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drakehand.io.calibration import read_calibration, write_calibration
from drakehand.io.keypoint_files import read_csv, read_mmpose, read_npz, read_openpose, write_csv, write_npz
from drakehand.keypoints import Keypoints2D
from tests.unit.io.test_calibration import make_rig

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)


@st.composite
def keypoints(draw):
    C, F, K = draw(st.integers(1, 3)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    uv = draw(st.lists(st.floats(-500, 3000, allow_nan=False), min_size=C * F * K * 2, max_size=C * F * K * 2))
    confidence = draw(st.lists(st.sampled_from([0.0, 0.1, 0.5, 0.99, 1.0, 1.3]), min_size=C * F * K,
                               max_size=C * F * K))
    data = np.concatenate([np.reshape(uv, (C, F, K, 2)), np.reshape(confidence, (C, F, K, 1))], axis=-1)
    return Keypoints2D(data, tuple(f"cam_{i}" for i in range(C)), tuple(f"k{i}" for i in range(K)), 30.0)


@SETTINGS
@given(kp=keypoints())
def test_npz_and_csv_round_trip_exactly(tmp_path_factory, kp):
    folder = tmp_path_factory.mktemp("rt")
    back = read_npz(write_npz(kp, folder / "k.npz"))
    np.testing.assert_array_equal(back.data, kp.data)
    back = read_csv(write_csv(kp, folder / "k.csv"), fps=30.0, camera_names=kp.camera_names,
                    keypoint_names=kp.keypoint_names, n_frames=kp.n_frames)
    np.testing.assert_array_equal(back.data, kp.data)


def _must_be_value_error(read):
    try:
        read()
    except ValueError as error:
        assert str(error) and "\n" not in str(error).strip()


@SETTINGS
@given(document=json_values)
def test_any_mmpose_document_is_read_or_refused(tmp_path_factory, document):
    folder = tmp_path_factory.mktemp("mm")
    (folder / "cam_1.json").write_text(json.dumps(document))
    _must_be_value_error(lambda: read_mmpose({"cam_1": folder / "cam_1.json"}, fps=30))


@SETTINGS
@given(instances=json_values, frame_id=json_values)
def test_any_mmpose_frame_is_read_or_refused(tmp_path_factory, instances, frame_id):
    folder = tmp_path_factory.mktemp("mf")
    document = {"meta_info": {}, "instance_info": [{"frame_id": frame_id, "instances": instances}]}
    (folder / "cam_1.json").write_text(json.dumps(document))
    _must_be_value_error(lambda: read_mmpose({"cam_1": folder / "cam_1.json"}, fps=30))


@SETTINGS
@given(document=json_values)
def test_any_openpose_document_is_read_or_refused(tmp_path_factory, document):
    folder = tmp_path_factory.mktemp("op") / "cam_1"
    folder.mkdir()
    (folder / "f_000000000000_keypoints.json").write_text(json.dumps(document))
    _must_be_value_error(lambda: read_openpose({"cam_1": folder}, fps=30))


toml_values = st.recursive(
    st.booleans() | st.integers(-10**6, 10**6) | st.floats() | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(min_size=1, max_size=8), children,
                                                                      max_size=3),
    max_leaves=10)
FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation", "fisheye", "extra")


@SETTINGS
@given(field=st.sampled_from(FIELDS), value=toml_values, camera=st.integers(0, 1))
def test_any_calibration_field_value_is_read_or_refused(tmp_path_factory, field, value, camera):
    folder = tmp_path_factory.mktemp("cal")
    path = folder / "c.toml"
    write_calibration(make_rig(2), path)
    import tomllib
    document = tomllib.loads(path.read_text())
    document[f"cam_{camera}"][field] = value
    path.write_text(tomli_w.dumps(document))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown extra fields are warned about and ignored
        _must_be_value_error(lambda: read_calibration(path, unit="m"))


@SETTINGS
@given(scale=st.floats(0.5, 2.0), offset=st.floats(-1.0, 1.0))
def test_calibrations_round_trip_with_any_sensible_values(tmp_path_factory, scale, offset):
    folder = tmp_path_factory.mktemp("calrt")
    rig = make_rig(3)
    path = folder / "c.toml"
    write_calibration(rig, path, unit="m")
    import tomllib
    document = tomllib.loads(path.read_text())
    for key in ("cam_0", "cam_1", "cam_2"):
        document[key]["matrix"][0][0] *= scale
        document[key]["translation"][0] += offset
    path.write_text(tomli_w.dumps(document))
    back = read_calibration(path, unit="m")
    assert math.isclose(back[0].K[0, 0], rig[0].K[0, 0] * scale, rel_tol=1e-12)
    assert math.isclose(back[1].p_CW[0], rig[1].p_CW[0] + offset, rel_tol=1e-12, abs_tol=1e-12)
