"""Cameras refined inside the end-to-end fit, on synthetic ground truth: a turned camera and a late
one recovered, the warning that names them without refinement, and the refined calibration
written in the calibration's own format."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drakehand import synthetic as syn
from drakehand.camera import Camera, CameraRig, rig_changes
from drakehand.end_to_end import EndToEndConfig, fit_end_to_end
from drakehand.end_to_end.time_offsets import shifted
from drakehand.io.calibration import read_calibration, read_time_offsets
from drakehand.io.results_files import write_reconstruction_outputs


@pytest.fixture(scope="module")
def faulty_session(right_model):
    """Two 5-s recordings of 8 cameras; camera 1 turned 1.5 deg about its centre, camera 6's frames
    3 late (its frame f shows the scene at f - 3)."""
    study = syn.make_study(right_model, n_participants=1, tasks=["grasp_ball", "key_pinch"], duration=5.0, seed=7)
    cams = list(study.rig.cameras)
    c = cams[1]
    R = Rotation.from_rotvec(np.radians(1.5) * np.array([0.0, 1.0, 0.0])).as_matrix() @ c.R_CW
    cams[1] = Camera(c.name, c.K, c.distortion, R, -R @ c.center_W, c.image_size)
    late = np.zeros(len(cams))
    late[6] = 3.0
    recordings = {r.name: shifted(r.keypoints, late) for r in study.recordings}
    return study, CameraRig(tuple(cams)), recordings


@pytest.fixture(scope="module")
def true_fit(right_model, faulty_session):
    study = faulty_session[0]
    return fit_end_to_end(right_model, study.rig, {r.name: r.keypoints for r in study.recordings})


def _mae(result, study):
    truth = {r.name: r.coordinates for r in study.recordings}
    return float(np.mean([np.degrees(np.abs(f.coordinates - truth[f.name]))[f.frame_ok][:, 3:].mean()
                          for f in result.recordings]))


def test_refinement_recovers_the_turned_and_the_late_camera(right_model, faulty_session, true_fit, tmp_path):
    study, rig, recordings = faulty_session
    plain = fit_end_to_end(right_model, rig, recordings)
    kinds = {w.split(":")[0] for f in plain.recordings for w in f.warnings}
    assert "camera_disagrees" in kinds and plain.cameras is None
    text = " ".join(plain.recordings[0].warnings)
    assert "camera 'cam_2' would be rotated" in text and "camera 'cam_7' matches the body best 3 frames late" in text
    refined = fit_end_to_end(right_model, rig, recordings, EndToEndConfig(refine_cameras=True, sync="auto"))
    cameras = refined.cameras
    assert rig_changes(study.rig, cameras.refined)[1, 0] < 0.25  # deg from the true camera
    for offsets in cameras.time_offsets.values():
        assert offsets[6] - np.median(np.delete(offsets, 6)) == pytest.approx(-3.0, abs=0.25)
    assert cameras.moved == ("cam_2",) and cameras.reprojection_after_px[1] < 0.5 * cameras.reprojection_before_px[1]
    print(f"MAE true calibration {_mae(true_fit, study):.3f}, faulty {_mae(plain, study):.3f}, "
          f"refined {_mae(refined, study):.3f} deg")
    assert _mae(refined, study) < _mae(true_fit, study) + 0.05 < _mae(plain, study)
    folder = write_reconstruction_outputs(right_model, refined, tmp_path)
    back = read_calibration(folder / "refined_calibration.toml", unit="m")
    np.testing.assert_allclose(rig_changes(cameras.refined, back)[:, :2], 0.0, atol=1e-5)  # deg (arccos), mm
    assert read_time_offsets(folder / "refined_calibration.toml")["cam_7"] == pytest.approx(
        float(np.median([d[6] for d in cameras.time_offsets.values()])))
    assert (folder / "cameras.csv").read_text().splitlines()[0].startswith("camera,rotation_deg")


def test_a_sound_session_is_not_flagged_and_refinement_does_not_hurt_it(right_model, faulty_session, true_fit):
    study, _, _ = faulty_session
    recordings = {r.name: r.keypoints for r in study.recordings}
    plain = true_fit
    assert not any(w.startswith("camera_disagrees") for f in plain.recordings for w in f.warnings)
    refined = fit_end_to_end(right_model, study.rig, recordings, EndToEndConfig(refine_cameras=True, sync="auto"))
    assert refined.cameras.moved == () and all(np.abs(d).max() == 0 for d in refined.cameras.time_offsets.values())
    assert _mae(refined, study) < _mae(plain, study) + 0.05
