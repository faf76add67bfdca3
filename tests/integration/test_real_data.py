"""Both methods on the shared real recordings (skipped without ``../shared/data``): where there is
no truth, what can be checked - reprojection against triangulation's own, segment lengths of an
adult, no scale at a bound; on real 3D hand motion seen by virtual cameras, marker error in mm."""

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("DRAKEHAND_SHARED_DATA", ROOT.parent / "shared" / "data"))
pytestmark = pytest.mark.skipif(not SHARED.is_dir(), reason=f"the shared recordings are not at {SHARED}")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_real", ROOT / "tools" / "bench_real.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def recordings(bench, right_model):
    out = {"pose2sim": bench.pose2sim(SHARED, right_model, 100),
           "handpose3d": bench.handpose3d(SHARED, right_model, 378)}
    rig, kp, truth = bench.glove_mocap(SHARED, right_model, 300)
    out["glove_mocap"] = (rig, kp)
    return out, truth


@pytest.fixture(scope="module")
def fits(bench, right_model, recordings):
    data, truth = recordings
    rows = {}
    for name, (rig, kp) in data.items():
        for row in bench.both_methods(right_model, rig, kp, name, truth if name == "glove_mocap" else None):
            rows[name, row["method"]] = row
    return rows


@pytest.mark.parametrize("name", ["pose2sim", "handpose3d"])
def test_end_to_end_reprojects_as_a_perfect_model_would_next_to_triangulation(bench, right_model, recordings,
                                                                               fits, name):
    """A point triangulated freely from C views keeps 2C - 3 of its 2C residual degrees of freedom,
    so with pixel noise alone its reprojection error is sqrt((2C - 3) / 2C) of a perfect model's: the
    end-to-end fit's 90th percentile on the same observations (those triangulation reconstructed,
    every view of them) may exceed triangulation's by that factor, no more. The thorax's markers are
    left out: the model's thorax has no spine, and a balancing trunk's hips and shoulders do not all
    fit one rigid body (the benchmark reports them too)."""
    rig, kp = recordings[0][name]
    _, own = bench.triangulation_metrics(rig, kp, model=right_model)
    C = len(rig)
    model_p90 = fits[name, "end_to_end"]["limb_triangulated_views_p90_px"]
    assert model_p90 <= np.sqrt(2 * C / (2 * C - 3)) * own["limb_every_view_p90_px"], (model_p90, own)


@pytest.mark.parametrize("name", ["pose2sim", "handpose3d"])
def test_segments_are_an_adults_or_the_result_says_so(fits, name):
    end_to_end = fits[name, "end_to_end"]
    assert end_to_end["segments"] and all(v["inside"] for v in end_to_end["segments"].values()), end_to_end
    for method in ("two_stage", "end_to_end"):
        row = fits[name, method]
        assert not any(w.startswith("scale_at_bound") for w in row["warnings"]), (method, row["warnings"])
        outside = [k for k, v in row["segments"].items() if not v["inside"]]
        # never silently: a segment outside an adult's range is a warning of the result
        assert not outside or any(w.startswith("segment_length") for w in row["warnings"]), (method, outside)
        assert row["status"] != "failed"


def test_real_hand_motion_is_reconstructed_within_the_triangulation_error(bench, recordings, fits):
    """Glove mocap: 4 virtual cameras, 2 px noise. A model fit (markers mapped onto the model's,
    their offsets fitted) may not be worse than twice the 3D error of triangulating the same
    detections with no model at all (median and 90th percentile)."""
    (rig, kp), truth = recordings[0]["glove_mocap"], recordings[1]
    tri, _ = bench.triangulation_metrics(rig, kp)
    error = 1e3 * np.linalg.norm(tri.points - truth, axis=-1)
    own_median, own_p90 = np.nanmedian(error), np.nanpercentile(error, 90)
    for method in ("two_stage", "end_to_end"):
        marker = fits["glove_mocap", method]["marker_error_mm"]
        assert marker["median"] < 2 * own_median and marker["p90"] < 2 * own_p90, (method, marker, own_median)
        assert fits["glove_mocap", method]["frames_trusted"] > 0.95


def test_the_detectors_placement_explains_the_pose2sim_shoulders(bench):
    """The Pose2Sim demo (OpenPose BODY_25B + MediaPipe hand) fitted with the model its maps place
    (shoulder points on the glenohumeral centre, hips 100 mm from the midline): the end-to-end fit
    has no segment_length warning and a shoulder-girdle scale of an adult's (0.88 measured), where
    the points on the model's markers give 0.80 and the warning; the two-stage girdle 0.94 (0.78)."""
    from drakehand.base.keypoint_maps import KeypointPlacement
    from drakehand.io.keypoint_maps import load_keypoint_map
    from drakehand.model import load_model
    from drakehand.model.anthropometry import adult_scale_range

    placement = KeypointPlacement({})
    for name in ("openpose_body25b", "hand21"):
        placement = placement.merged(load_keypoint_map(name).placement)
    girdle = {}
    for label, model in (("plain", load_model("right")), ("placed", load_model("right", placement=placement))):
        rig, kp = bench.pose2sim(SHARED, model, 100)
        for row in bench.both_methods(model, rig, kp, "pose2sim"):
            girdle[label, row["method"]] = (row["scales"]["shoulder_girdle"], row["warnings"])
    low, _ = adult_scale_range()
    scale, warnings = girdle["placed", "end_to_end"]
    assert scale >= low and not any(w.startswith("segment_length") for w in warnings), (scale, warnings)
    assert girdle["placed", "two_stage"][0] >= low, girdle["placed", "two_stage"]
    for method in ("two_stage", "end_to_end"):  # (the model's markers: the girdle too narrow)
        assert girdle["placed", method][0] > girdle["plain", method][0] + 0.05, girdle


def test_the_raw_pose2sim_detections_give_pose2sim_s_subject():
    """The raw OpenPose detections (1-3 people per camera-frame) associated across views and time
    choose the person Pose2Sim's own association kept, in 398 of its 399 camera-frames (the other:
    OpenPose split the subject into two skeletons in cam_01, frame 37)."""
    from drakehand.association import associate
    from drakehand.io.calibration import read_calibration
    from drakehand.io.keypoint_files import match_camera_names, read_instances

    demo = SHARED / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"

    def read(folder):
        found = read_instances(trial / folder, fps=60, convention="openpose_body25b")
        names = match_camera_names(found.camera_names, rig.names)
        return found.renamed([names[c] for c in found.camera_names]).select(rig.names)

    raw, kept = read("pose"), read("pose-associated")
    assert (raw.counts > 1).sum() >= 200  # two people in most camera-frames of two cameras
    choice = associate(raw, rig).choice
    agree = total = 0
    for c in range(raw.n_cameras):
        for f in range(raw.n_frames):
            if not kept.present[c, f, 0]:
                continue
            total += 1
            same = [p for p in range(raw.data.shape[2]) if raw.present[c, f, p]
                    and np.allclose(np.nan_to_num(raw.data[c, f, p]), np.nan_to_num(kept.data[c, f, 0]))]
            agree += choice[c, f] in same
    assert total == 399 and agree >= 0.99 * total
