"""What "converged" means: the solver's verdict and the health checks, on hand-made cases."""

import re

import numpy as np
import pytest

from drakehand.health import FEW_VIEWS, NOT_SOLVED, REPROJECTION_OUTLIER, HealthConfig, SolverVerdict, assess
from drakehand.result import SEVERITY

DIAGONAL = 2560.0  # a 2048 x 1536 image


def errors(n_frames=100, value=2.0, cameras=4, keypoints=10):
    return np.full((cameras, n_frames, keypoints), value)


def test_a_clean_recording_is_converged():
    a = assess(SolverVerdict("converged"), np.ones(100, bool), errors(), np.ones(100), DIAGONAL)
    assert (a.status, a.message) == ("converged", "") and a.frame_ok.all()


def test_iteration_limit_on_a_plateau_is_a_warning_and_elsewhere_a_failure():
    config = HealthConfig(small_change=1e-3, small_change_window=10)
    plateau = [100.0] * 5 + list(10.0 + 1e-3 * np.arange(20, 0, -1))  # 0.01 % over the last 10 steps
    verdict = SolverVerdict.from_history(False, "iteration limit reached", plateau, config)
    change = (plateau[-11] - plateau[-1]) / plateau[-1]
    assert change < 1e-3 and verdict.status == "iteration_limit_small_change"
    assert f"the cost changed by {100 * change:.2g}% over the last 10 iterations" in verdict.message
    falling = list(100.0 * 0.9 ** np.arange(30))
    assert SolverVerdict.from_history(False, "limit", falling, config).status == "not_converged"
    assert SolverVerdict.from_history(False, "limit", plateau[:5], config).status == "not_converged"
    assert SolverVerdict.from_history(True, "tolerance", falling, config).status == "converged"
    a = assess(verdict, np.ones(100, bool), errors(), np.ones(100), DIAGONAL)
    assert a.status == "iteration_limit_small_change" and SEVERITY[a.status] == 1


def test_a_reprojection_error_too_large_for_the_image_is_a_failure():
    a = assess(SolverVerdict("converged"), np.ones(100, bool), errors(value=6000.0), np.ones(100), DIAGONAL)
    assert a.status == "reprojection_too_large" and SEVERITY[a.status] == 2
    assert "median reprojection error 6000 px > 51.2 px (2% of the image diagonal)" in a.message
    assert assess(SolverVerdict("converged"), np.ones(100, bool), errors(value=50.0), np.ones(100),
                  DIAGONAL).status == "converged"


def test_outlier_frames_single_views_and_unsolved_frames_are_flagged():
    e = errors()
    e[:, 10] = 30.0  # one frame's pose is off: every observation 15x the rest
    e[0, 20, :3] = 500.0  # a few wrong detections in frame 20 do not make it an outlier
    views = np.ones(100)
    views[40:43] = 0.2  # three frames where most markers are seen by one camera
    solved = np.ones(100, bool)
    solved[90:92] = False
    a = assess(SolverVerdict("converged"), solved, e, views, DIAGONAL)
    assert a.frame_flags[10] == REPROJECTION_OUTLIER and a.frame_flags[20] == 0
    assert (a.frame_flags[40:43] == FEW_VIEWS).all() and (a.frame_flags[90:92] == NOT_SOLVED).all()
    assert a.frame_ok.sum() == 94
    assert a.status == "frames_flagged"  # 6 % flagged: above the 5 % warning, below the 20 % failure
    assert a.message == ("frames_flagged: 6 of 100 frames not trusted (6%): 2 not solved, 1 reprojection "
                         "outliers of the rest, 3 seen by fewer than two cameras (frames 10, 40-42, 90-91)")


def test_flagged_fractions_decide_warning_and_failure():
    config = HealthConfig(warn_flagged_fraction=0.05, max_flagged_fraction=0.2)
    for n_unsolved, expected in ((5, "converged"), (6, "frames_flagged"), (20, "frames_flagged"),
                                 (21, "too_many_frames_flagged")):
        solved = np.ones(100, bool)
        solved[:n_unsolved] = False
        e = errors()
        e[:, ~solved] = np.nan
        a = assess(SolverVerdict("converged"), solved, e, np.ones(100), DIAGONAL, config)
        assert a.status == expected, n_unsolved
    a = assess(SolverVerdict("converged"), np.zeros(100, bool), np.full((4, 100, 10), np.nan),
               np.zeros(100), DIAGONAL, config)
    assert a.status == "too_many_frames_flagged" and "100 of 100 frames not trusted" in a.message


def test_the_prevailing_reason_names_the_status_and_every_reason_is_listed_in_precedence_order():
    solved = np.ones(100, bool)
    solved[:30] = False
    e = errors(value=6000.0)
    e[:, ~solved] = np.nan
    a = assess(SolverVerdict("not_converged", "snopt: kIterationLimit"), solved, e, np.ones(100), DIAGONAL)
    assert a.status == "reprojection_too_large"  # three failures: the table's first
    assert re.fullmatch(r"reprojection_too_large: median reprojection error 6000 px > .*; not_converged: snopt: "
                        r"kIterationLimit; too_many_frames_flagged: 30 of 100 frames not trusted .*", a.message)


def test_config_is_checked():
    with pytest.raises(ValueError, match=r"warn_flagged_fraction, max_flagged_fraction: expected 0 <= warn"):
        HealthConfig(warn_flagged_fraction=0.5, max_flagged_fraction=0.2)
    with pytest.raises(ValueError, match="max_median_reprojection: expected > 0"):
        HealthConfig(max_median_reprojection=0)


def _fit(model, q, *, held=(), ok=None, status="converged"):
    from drakehand.result import RecordingFit

    F = len(q)
    return RecordingFit("r", np.arange(F) / 30, q, model.coordinate_names,
                        np.ones(F, bool) if ok is None else ok, status=status, held=held)


def test_plausibility_checks_name_what_is_wrong(right_model):
    from drakehand.health import plausibility_warnings, with_warnings
    from drakehand.model.chirality import Chirality

    model = right_model
    q = np.tile(model.neutral_coordinates(), (100, 1))
    assert plausibility_warnings(model, _fit(model, q), model.default_scales(), (0.7, 1.4)) == ()
    pip, dip = model.coordinate_index("pip3_flex"), model.coordinate_index("dip2_flex")
    q[:25, pip] = model.lower_limits[pip]  # 25 % of the frames at the hyperextension limit
    q[50, dip] = np.radians(70.0)  # one frame 70 deg away from its neighbours: two jumps
    scales = model.default_scales().copy()
    scales[model.scale_group_names.index("fingers")] = 1.4
    warnings = plausibility_warnings(model, _fit(model, q), scales, (0.7, 1.4),
                                     chirality=[Chirality("left", 0.0, 0.8, 90)])
    assert warnings[0].startswith("wrong_side: the right hand's keypoints show a left hand (fingers on the right "
                                  "hand's dorsal side in 80% of 90 frames); fit it with the left model (--side left)")
    assert warnings[1] == "scale_at_bound: fingers scale 1.400 at its upper bound"
    assert warnings[2].startswith("segment_length: fingers scale 1.400 makes its segments an adult's of 2.37 m")
    assert warnings[3] == ("joint_at_limit: pip3_flex 25% at its lower limit of the trusted frames (a wrong side or "
                           "keypoint map, or the model's limit narrower than this person's)")
    assert warnings[4] == "frame_jump: jumps > 60 deg between consecutive frames (dip2_flex 2)"
    scales[model.scale_group_names.index("fingers")] = 1.15  # 1.94 m: an adult's
    assert plausibility_warnings(model, _fit(model, np.tile(model.neutral_coordinates(), (100, 1))), scales,
                                 (0.7, 1.4)) == ()
    scales[model.scale_group_names.index("fingers")] = 1.4
    # held coordinates are not measurements; untrusted frames are not counted; given scales not checked
    ok = np.ones(100, bool)
    ok[50] = False
    quiet = plausibility_warnings(model, _fit(model, q, held=("pip3_flex",), ok=ok), scales, None,
                                  chirality=[Chirality(None, 0.1, 0.1, 90)])
    assert quiet == ()
    below = q.copy()
    below[:19, pip] = model.lower_limits[pip]
    below[19:25, pip] = model.lower_limits[pip] + np.radians(1.5)  # 1.5 deg inside: not at the limit
    assert not any(w.startswith("joint_at_limit") for w in plausibility_warnings(
        model, _fit(model, below), model.default_scales(), (0.7, 1.4)))
    fit = with_warnings(_fit(model, q), warnings)
    assert fit.status == "implausible" and fit.severity == "warning" and fit.warnings == warnings
    assert fit.message.startswith("implausible: wrong_side")
    failed = with_warnings(_fit(model, q, status="not_converged"), warnings[:1])
    assert failed.status == "not_converged" and failed.warnings == warnings[:1]
    assert with_warnings(_fit(model, q), ()).status == "converged"


def test_coordinates_uncertain_in_many_frames_are_named(right_model):
    """dip2_flex above 10 deg in 60 of 100 trusted frames is named (more than the warn fraction);
    pip2_flex above it in 3 frames is counted per frame, not named; untrusted frames get NaN."""
    from drakehand.health import uncertain_coordinates_message, with_standard_deviations

    model, F = right_model, 100
    ok = np.ones(F, bool)
    ok[:5] = False
    sd = np.full((F, model.n_coordinates), np.radians(1.0))
    dip, pip = model.coordinate_names.index("dip2_flex"), model.coordinate_names.index("pip2_flex")
    sd[40:, dip] = np.radians(12.0)
    sd[10:13, pip] = np.radians(15.0)
    config = HealthConfig()
    fit, uncertain = with_standard_deviations(model, _fit(model, np.zeros((F, model.n_coordinates)), ok=ok), sd, config)
    assert uncertain == ["dip2_flex"]
    assert np.isnan(fit.coordinate_sd[:5]).all() and fit.coordinate_sd[5, 0] == pytest.approx(np.radians(1.0))
    np.testing.assert_array_equal(fit.diagnostics["n_uncertain_coordinates"][[5, 10, 50]], [0, 1, 1])
    message = uncertain_coordinates_message("rec", uncertain, config)
    assert message == ("rec: standard deviation above 10 deg in more than "
                       f"{100 * config.warn_flagged_fraction:g} % of the frames: dip2_flex")


def test_a_per_frame_solver_at_its_iteration_limit_in_many_trusted_frames_is_named(right_model):
    """8 of 95 trusted frames at the limit (more than the 5 % warn fraction) make the warning, with
    their frames; 4 of 95 do not; untrusted frames are not counted."""
    from drakehand.health import iteration_limit_warning

    model, F = right_model, 100
    ok = np.ones(F, bool)
    ok[:5] = False
    fit = _fit(model, np.zeros((F, model.n_coordinates)), ok=ok)
    converged = np.ones(F, bool)
    converged[:5] = False  # (untrusted: not counted)
    converged[[10, 11, 12, 40, 41, 70, 80, 90]] = False
    text = iteration_limit_warning(fit, converged, 100, "inverse kinematics", "[two_stage.ik] max_iterations")
    assert text.startswith("iteration_limit: the inverse kinematics reached its limit of 100 iterations before its "
                           "tolerance in 8 of 95 trusted frames (frames 10-12, 40-41, 70, 80, ...)")
    assert "raise [two_stage.ik] max_iterations" in text
    converged[[40, 41, 70, 80]] = True
    assert iteration_limit_warning(fit, converged, 100, "inverse kinematics", "[two_stage.ik] max_iterations") is None


def hand_made(n_frames=40, cameras=3, size=(640, 480)):
    """Keypoints on a 3-camera rig: each camera sees 5 keypoints at hand-chosen pixels every frame."""
    from drakehand.camera import Camera, CameraRig
    from drakehand.keypoints import Keypoints2D

    K = np.array([[500.0, 0, size[0] / 2], [0, 500.0, size[1] / 2], [0, 0, 1]])
    rig = CameraRig(tuple(Camera(f"cam_{c}", K, np.zeros(5), np.eye(3), np.array([0.1 * c, 0, 0]), size)
                          for c in range(cameras)))
    data = np.zeros((cameras, n_frames, 5, 3))
    data[..., 0] = np.linspace(10, size[0] - 10, 5)
    data[..., 1] = size[1] / 2
    data[..., 2] = 0.9
    return rig, Keypoints2D(data, rig.names, tuple(f"k{i}" for i in range(5)), 30.0)


def test_camera_checks_name_the_camera_and_stay_silent_on_sound_keypoints():
    from drakehand.health import CameraCoverage, camera_warnings

    rig, kp = hand_made()
    assert camera_warnings(CameraCoverage.of(rig, kp)) == ()
    data = kp.data.copy()
    data[1, :, 4, 0] = 700.0  # one keypoint of five right of cam_1's 640 px: 20 % outside
    data[1, :3, 3, 0] = 641.0  # within a pixel of the edge: inside
    data[2] = [np.nan, np.nan, 0.0]  # cam_2 saw nothing
    lines = camera_warnings(CameraCoverage.of(rig, type(kp)(data, kp.camera_names, kp.keypoint_names, kp.fps)))
    assert lines == ("camera_outside_image: camera 'cam_1': 20% of its keypoints lie outside its calibrated "
                     "640x480 image (they reach u 700, v 240 px): is the calibration's image size the video's?",
                     "camera_empty: camera 'cam_2' saw no keypoint in any frame (a file without detections, a "
                     "covered camera, or another recording's camera?)")
    data[1, :, 4, 0] = 630.0
    data[1, :2, 4, 0] = 700.0  # 2 of 200 keypoints outside: 1 %, under the 5 % a warning needs
    lines = camera_warnings(CameraCoverage.of(rig, type(kp)(data, kp.camera_names, kp.keypoint_names, kp.fps)))
    assert [line.split(":")[0] for line in lines] == ["camera_empty"]


def test_a_camera_at_another_frame_rate_is_named_by_its_span():
    from drakehand.health import CameraCoverage, camera_warnings
    from drakehand.keypoints import Keypoints2D

    rig, kp = hand_made(n_frames=80)
    data = kp.data.copy()
    data[1:, 40:] = [np.nan, np.nan, 0.0]  # cam_1, cam_2 at 30 fps over 40 frames; cam_0 at 60 fps over 80
    lines = camera_warnings(CameraCoverage.of(rig, Keypoints2D(data, kp.camera_names, kp.keypoint_names, 30.0)))
    assert lines == ("frame_rate: camera 'cam_0' has detections over 80 frames where the cameras' span a "
                     "median 40 (2.00x): recorded at another frame rate, or cut? (every camera is read at one fps)",)
    data[1, 30:40] = [np.nan, np.nan, 0.0]  # the person leaves cam_1 a little early: 30 of 40, not a warning
    data[0, 44:] = [np.nan, np.nan, 0.0]
    assert camera_warnings(CameraCoverage.of(rig, Keypoints2D(data, kp.camera_names, kp.keypoint_names, 30.0))) == ()
    with pytest.raises(ValueError, match="frame_span_ratio: expected > 1"):
        HealthConfig(frame_span_ratio=1.0)
    with pytest.raises(ValueError, match="max_outside_image_fraction: expected a fraction"):
        HealthConfig(max_outside_image_fraction=2.0)


@pytest.fixture(scope="module")
def truth(right_model):
    """A synthetic recording and its true reconstruction (the participant's scales and offsets)."""
    from drakehand import synthetic as syn

    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=2.0, seed=11)
    return study.rig, study.recordings[0], study.participants[0]


def camera_lines(model, rig, recording, participant):
    from drakehand.health import SolverVerdict, recording_fit

    solved = np.ones(len(recording.coordinates), bool)
    fit = recording_fit(model, rig, recording.name, recording.keypoints, recording.coordinates, participant.scales,
                        participant.offsets, SolverVerdict("converged"), solved=solved)
    return [w for w in fit.warnings if w.startswith("camera_reprojection")]


def test_a_camera_reprojected_far_worse_is_named_with_the_cause(right_model, truth):
    """At the true pose: a camera turned by 3 deg, its rotation transposed, two names swapped, a camera
    at the origin; the sound rig names none."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from drakehand.camera import CameraRig

    rig, recording, participant = truth
    assert camera_lines(right_model, rig, recording, participant) == []

    def changed(**cameras):
        return CameraRig(tuple(cameras.get(c.name, c) for c in rig.cameras))

    cam = {c.name: c for c in rig.cameras}
    turned = changed(cam_3=replace(cam["cam_3"], R_CW=Rotation.from_euler("y", 3, degrees=True).as_matrix()
                                   @ cam["cam_3"].R_CW))
    [line] = camera_lines(right_model, turned, recording, participant)
    assert re.match(r"camera_reprojection: camera 'cam_3' reprojects a median \d+\.\d px where the median camera's "
                    r"is \d\.\d px: its calibration \(pose, intrinsics\) or its keypoints\?$", line), line
    [line] = camera_lines(right_model, changed(cam_3=replace(cam["cam_3"], R_CW=cam["cam_3"].R_CW.T)), recording,
                          participant)
    assert re.search(r"camera 'cam_3' .* With its rotation transposed it reprojects a median \d\.\d px: written "
                     r"camera-to-world\?$", line), line
    swapped = changed(cam_3=replace(cam["cam_4"], name="cam_3"), cam_4=replace(cam["cam_3"], name="cam_4"))
    [line] = camera_lines(right_model, swapped, recording, participant)
    assert re.search(r"cameras 'cam_3' and 'cam_4' reproject .* with their calibrations swapped \d\.\d px: their "
                     r"names swapped in the calibration\?$", line), line
    [line] = camera_lines(right_model, changed(cam_5=replace(cam["cam_5"], p_CW=np.zeros(3))), recording, participant)
    assert line.startswith("camera_reprojection: camera 'cam_5' sees 100% of its keypoints on points the "
                           "reconstruction puts behind it"), line


@pytest.mark.parametrize("beyond_deg, pushed", [(20.0, True), (0.0, False)])
def test_a_limit_counts_only_where_the_keypoints_push_beyond_it(right_model, beyond_deg, pushed):
    """Keypoints of a hand whose PIP3 lies ``beyond_deg`` past the model's hyperextension limit (2 px
    noise, 8 cameras), its fit held at the limit: at 20 deg the keypoints push it out in nearly every
    frame and the joint_at_limit warning stands; a hand resting exactly at the limit (0 deg) is not
    pushed, and the same fit gets no warning."""
    from drakehand.health import limit_pushes, plausibility_warnings
    from drakehand.keypoints import Keypoints2D
    from drakehand.model.reprojection import project_markers
    from drakehand.synthetic import make_rig

    model = right_model
    rig = make_rig(8, seed=4)
    rng = np.random.default_rng(5)
    pip = model.coordinate_index("pip3_flex")
    F = 40
    q = np.tile(model.neutral_coordinates(), (F, 1))
    q[:, model.coordinate_index("pip2_flex")] = np.radians(30.0)
    truth = q.copy()
    truth[:, pip] = model.lower_limits[pip] - np.radians(beyond_deg)
    q[:, pip] = model.lower_limits[pip]
    names = model.marker_names
    uv = project_markers(model, rig, truth, model.default_scales(), model.default_offsets(), names)
    uv = uv + rng.normal(0.0, 2.0, uv.shape)
    keypoints = Keypoints2D(np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1), rig.names, names, 30.0)
    fit = _fit(model, q)
    pushes = limit_pushes(model, rig, keypoints, fit, model.default_scales(), model.default_offsets())
    assert pushes[:, pip].mean() >= 0.9 if pushed else pushes[:, pip].mean() <= 0.05
    others = np.delete(np.arange(model.n_coordinates), pip)
    assert pushes[:, others].mean() < 0.01
    warned = [w for w in plausibility_warnings(model, fit, model.default_scales(), (0.7, 1.4), pushes=pushes)
              if w.startswith("joint_at_limit")]
    if pushed:
        assert warned and re.search(r"pip3_flex (9\d|100)% at its lower limit .*the keypoints pushing", warned[0])
    else:
        assert warned == []


def test_a_scale_outside_an_adults_is_claimed_only_beyond_its_standard_deviations(right_model):
    """segment_length with the fit's scale standard deviations: 0.84 (an adult of 1.42 m, the range
    from 0.858) is claimed at sd 0.005 and without one, not at sd 0.02 (0.84 + 2 x 0.02 = 0.88);
    NaN (a scale at its bound) counts as 0."""
    from drakehand.health import HealthConfig, plausibility_warnings

    model = right_model
    fit = _fit(model, np.tile(model.neutral_coordinates(), (20, 1)))
    girdle = model.scale_group_names.index("shoulder_girdle")
    scales = model.default_scales().copy()
    scales[girdle] = 0.84

    def claimed(sd, config=HealthConfig()):
        scale_sd = None if sd is None else np.full(len(scales), sd)
        return [w for w in plausibility_warnings(model, fit, scales, (0.7, 1.4), scale_sd=scale_sd, config=config)
                if w.startswith("segment_length")]

    assert claimed(None)[0].startswith("segment_length: shoulder_girdle scale 0.840 makes")
    assert claimed(0.005)[0].startswith("segment_length: shoulder_girdle scale 0.840 +- 0.005 makes")
    assert claimed(np.nan) and claimed(None) == claimed(0.0)
    assert claimed(0.02) == []
    assert claimed(0.02, HealthConfig(segment_length_sd=0.0))  # the margin is the config's
    with pytest.raises(ValueError, match="segment_length_sd"):
        HealthConfig(segment_length_sd=-1.0)


def test_camera_disagreement_names_the_camera_that_stands_out():
    from drakehand.health import camera_disagreement_warnings

    names = [f"cam_{i}" for i in range(1, 9)]
    changes = np.zeros((8, 3))
    changes[1] = [1.5, 2.0, 0.0]
    moves = np.full(8, 0.3)
    moves[1] = 1.5
    lines = camera_disagreement_warnings(names, changes, moves, refined=False)
    assert len(lines) == 1 and lines[0].startswith("camera_disagrees: camera 'cam_2' would be rotated 1.5 deg")
    moves[:] = 4.0  # every camera far off: a rig-wide mismatch names no camera ...
    assert camera_disagreement_warnings(names, changes, moves, refined=False) == ()
    refined = camera_disagreement_warnings(names, changes, moves, refined=True)  # ... and says so when refined
    assert len(refined) == 1 and "moved 8 of 8 cameras beyond" in refined[0]
    late = camera_disagreement_warnings(names, changes, np.zeros(8), refined=False, time_shifts={"cam_8": -3})
    assert late == ("camera_disagrees: camera 'cam_8' matches the body best 3 frames late (time offset -3): not "
                    "synchronised? ([end_to_end] sync = \"auto\", --sync auto)",)
