"""Synthetic ground truth: exact projections, determinism, occlusion, noise statistics, tasks."""

import numpy as np
import pytest

from drakehand import synthetic as syn


@pytest.fixture(scope="module")
def rig():
    return syn.make_rig(seed=0)


@pytest.fixture(scope="module")
def participant(right_model):
    return syn.make_participant(right_model, "P01", seed=3)


def test_rig_looks_at_the_workspace(rig):
    assert len(rig) == 8 and rig[0].image_size == (2048, 1536)
    uv = rig.project(syn.WORKSPACE_CENTER_W)
    for point in uv:
        assert 0.3 * 2048 < point[0] < 0.7 * 2048 and 0.3 * 1536 < point[1] < 0.7 * 1536


def test_participant_ranges(right_model, participant):
    assert np.all(np.abs(participant.scales - 1) <= 1.10 * 1.05 - 1)  # body size x proportion
    proportions = participant.scales / np.exp(np.mean(np.log(participant.scales)))
    assert np.all(np.abs(proportions - 1) <= 0.105)  # segments scale together
    sizes = [syn.make_participant(right_model, "P", seed=s).scales for s in range(20)]
    assert np.ptp([np.mean(np.log(x)) for x in sizes]) > 0.1  # participants differ in size
    assert participant.offsets.shape == (right_model.n_markers, 3)
    assert 0 < np.abs(participant.offsets).max() <= 0.009


@pytest.mark.parametrize("task", syn.TASKS)
def test_clean_keypoints_are_the_projections_of_the_ground_truth(right_model, rig, participant, task):
    rec = syn.simulate_recording(right_model, rig, participant, task, noise=syn.KeypointNoise.none(),
                                 duration=6.0, repetitions=1, seed=5)
    assert rec.coordinates.shape == (180, 34)
    assert np.all(rec.coordinates >= right_model.lower_limits)
    assert np.all(rec.coordinates <= right_model.upper_limits)
    names = rec.keypoints.keypoint_names
    assert len(names) == 28
    markers = right_model.marker_kinematics(rec.coordinates, participant.scales, participant.offsets,
                                            markers=names, with_jacobians=False).positions
    np.testing.assert_allclose(rec.markers_W[:, right_model.marker_index(names)], markers, atol=1e-12)
    expected = rig.project(markers)
    observed = rec.keypoints.observed()
    assert observed.mean() > 0.95
    np.testing.assert_allclose(rec.keypoints.uv[observed], expected[observed], atol=1e-9)
    visible = observed & ~rec.occluded
    np.testing.assert_allclose(rec.keypoints.confidence[visible & ~np.char.endswith(
        np.array(names), "_tip")[None, None]], 0.85)
    low, high = syn.KeypointNoise().occluded_confidence
    occluded_conf = rec.keypoints.confidence[observed & rec.occluded]
    assert np.all((occluded_conf >= low) & (occluded_conf <= high))
    assert not rec.outlier.any()
    assert (rec.paradigm == "object") == (rec.object is not None)


def test_deterministic(right_model, rig, participant):
    a = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=3, seed=9)
    b = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=3, seed=9)
    c = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=3, seed=10)
    np.testing.assert_array_equal(a.keypoints.data, b.keypoints.data)
    np.testing.assert_array_equal(a.coordinates, b.coordinates)
    assert not np.allclose(a.coordinates, c.coordinates)


def test_noise_outliers_and_occlusion_statistics(right_model, rig, participant):
    noise = syn.KeypointNoise(pixel_sigma=2.0, finger_swap_probability=0.02,
                              hand_swap_probability=0.02, dropout_probability=0.01)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_bottle", noise=noise, seed=2)
    kp = rec.keypoints
    observed = kp.observed()
    clean = observed & ~rec.outlier & ~rec.occluded
    error = kp.uv[clean] - rec.clean_uv[clean]
    assert np.std(error) == pytest.approx(2.0, rel=0.05)
    assert 0.02 < rec.outlier.mean() < 0.06  # hand swaps move 21 of 28 keypoints
    swapped = observed & rec.outlier
    assert np.median(np.linalg.norm(kp.uv[swapped] - rec.clean_uv[swapped], axis=-1)) > 10
    assert 0.05 < rec.occluded.mean() < 0.5  # the bottle hides part of the hand
    assert 0.005 < (~observed).mean() < 0.05


def test_occlusion_agrees_with_a_brute_force_sphere_check(right_model, rig, participant):
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball",
                                 noise=syn.KeypointNoise.none(), seed=4)
    obj = rec.object
    assert obj.kind == "ball" and obj.held.any() and not obj.held.all()
    names = rec.keypoints.keypoint_names
    markers = rec.markers_W[:, right_model.marker_index(names)]
    for c, camera in enumerate(rig):
        s = np.linspace(0, 1, 2001)[:-7]  # stop short of the marker (3 mm clearance, ~1.5 m rays)
        a = camera.center_W
        for f in range(0, rec.coordinates.shape[0], 37):
            points = a + s[None, :, None] * (markers[f] - a)[:, None]
            hit = (np.linalg.norm(points - obj.p_WO[f], axis=-1) <= obj.shape.radius).any(axis=1)
            agree = hit == rec.occluded[c, f]
            assert agree.mean() >= 0.96  # only grazing rays within the clearance may differ


def test_held_object_moves_rigidly_with_the_hand(right_model, rig, participant):
    rec = syn.simulate_recording(right_model, rig, participant, "drinking", seed=1)
    obj = rec.object
    held = np.nonzero(obj.held)[0]
    wrist = rec.markers_W[:, right_model.marker_index("wrist_center")]
    index = rec.markers_W[:, right_model.marker_index("wrist")]  # also on the hand body
    first_stretch = held[: np.argmax(np.diff(held) > 1)] if np.any(np.diff(held) > 1) else held
    d1 = np.linalg.norm(obj.p_WO[first_stretch] - wrist[first_stretch], axis=1)
    d2 = np.linalg.norm(obj.p_WO[first_stretch] - index[first_stretch], axis=1)
    assert np.ptp(d1) < 1e-9 and np.ptp(d2) < 1e-9
    assert np.ptp(obj.p_WO[first_stretch, 2]) > 0.1  # the cup is brought to the mouth


def test_asl_b_is_held_extended_through_pronation(right_model, rig, participant):
    rec = syn.simulate_recording(right_model, rig, participant, "asl_b", seed=0)
    q = np.degrees(rec.coordinates[rec.posture_hold])
    for n in (2, 3, 4, 5):
        assert np.abs(q[:, right_model.coordinate_index(f"dip{n}_flex")]).max() < 15
        assert np.abs(q[:, right_model.coordinate_index(f"pip{n}_flex")]).max() < 15
    pro_sup = q[:, right_model.coordinate_index("pro_sup")]
    assert pro_sup.max() > 60 and pro_sup.min() < -60
    assert 0.3 < rec.posture_hold.mean() < 0.6


def test_study_layout(right_model):
    study = syn.make_study(right_model, n_participants=2, tasks=("asl_b", "grasp_ball"),
                           duration=2.0, seed=1)
    assert [r.name for r in study.recordings] == ["P01_asl_b_1", "P01_grasp_ball_1",
                                                  "P02_asl_b_1", "P02_grasp_ball_1"]
    assert not np.allclose(study.participants[0].scales, study.participants[1].scales)
    assert len(study.recordings_of("P02")) == 2
    assert study.recordings[0].keypoints.camera_names == study.rig.names
    with pytest.raises(ValueError, match="unknown task 'asl_z'"):
        syn.make_study(right_model, tasks=("asl_z",))


def test_task_keyframes_are_kept_apart_and_the_world_before_is_kept(right_model):
    """The paper-sized world's key pinches and drinks: with the keyframes 0.2 s apart no rotation
    moves more than 30 deg between frames at 30 fps (a minimum-jerk 80 deg over 0.2 s peaks at 25);
    with ``min_keyframe_gap_s=0`` the keyframes are used as drawn, and in some recordings a finger
    jumps by more than 60 deg (the world before, kept as a scenario); the windows an object is
    held in move with the keyframes."""
    model = right_model
    times = np.arange(450) / 30.0
    rotations = ~model.is_translation
    steps = {}
    for gap in (0.0, syn.tasks.MIN_KEYFRAME_GAP_S):
        largest = []
        for task in ("key_pinch", "drinking", "grasp_bottle"):
            for seed in range(12):
                q, timeline = syn.task_coordinates(model, task, times, seed=seed, min_keyframe_gap_s=gap)
                largest.append(np.degrees(np.abs(np.diff(q[:, rotations], axis=0))).max())
                key_t = np.array([k[0] for k in timeline.keyframes])
                if gap > 0:
                    assert np.all(np.diff(key_t) >= gap - 1e-9)
                    assert all(key_t[0] <= a < b <= key_t[-1] for a, b, *_ in timeline.grasp)
        steps[gap] = max(largest)
    assert steps[syn.tasks.MIN_KEYFRAME_GAP_S] < 30.0, steps
    assert steps[0.0] > 60.0, steps
    with pytest.raises(ValueError, match="min_keyframe_gap_s"):
        syn.task_coordinates(model, "asl_b", times, min_keyframe_gap_s=-1.0)
