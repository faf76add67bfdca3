"""Both arms on one thorax: both methods on the two-arm model beside one arm on the same keypoints,
left-right label swaps undone, the bimanual tasks, and a bimanual study through the command line."""

import numpy as np
import pandas as pd
import pytest

from drakehand import synthetic as syn
from drakehand.cli import main
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.problem import EndToEndConfig
from drakehand.keypoints import Keypoints2D
from drakehand.side_assignment import assign_sides, swap_groups
from drakehand.synthetic.arm_occlusion import arm_occlusion_mask
from drakehand.two_stage import TwoStageConfig, fit_two_stage

NO_HAND_SWAPS = syn.KeypointNoise(hand_swap_probability=0.0)


def side_errors(model, coordinates, truth, side):
    """Mean absolute errors (deg) of one side: (arm and wrist, hand)."""
    error = np.degrees(np.abs(coordinates - truth))
    columns = [i for i, s in enumerate(model.coordinate_sides) if s == side]
    arm_groups = model.side_groups(side, ["arm", "wrist"])
    arm = [i for i in columns if model.coordinate_group_of[i] in arm_groups]
    hand = [i for i in columns if i not in arm]
    return np.nanmean(error[:, arm]), np.nanmean(error[:, hand])


def right_side_of(both, keypoints):
    """The right arm's and the thorax's keypoints, named as the right-arm model's markers."""
    keep = [i for i, n in enumerate(keypoints.keypoint_names)
            if both.marker_sides[both.marker_index(n)] in ("right", "")]
    names = tuple(both.marker_base_names[both.marker_index(keypoints.keypoint_names[i])] for i in keep)
    return Keypoints2D(keypoints.data[:, :, keep], keypoints.camera_names, names, keypoints.fps)


def hands_swapped(model, keypoints, seed):
    """The keypoints with the two hands' labels exchanged in 5 % of the camera-frames, and (C, F)
    where."""
    hand = {g.name: g for g in swap_groups(model, keypoints.keypoint_names)}["hand"]
    swap = np.random.default_rng(seed).random((keypoints.n_cameras, keypoints.n_frames)) < 0.05
    c, f = (i[:, None] for i in np.nonzero(swap))
    data = keypoints.data.copy()
    data[c, f, hand.right], data[c, f, hand.left] = keypoints.data[c, f, hand.left], keypoints.data[c, f, hand.right]
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps), swap


@pytest.fixture(scope="module")
def scene(both_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(both_model, "P01", seed=1)
    rec = syn.simulate_recording(both_model, rig, participant, "grasp_ball", duration=8.0, seed=2,
                                 noise=NO_HAND_SWAPS)
    two_stage = fit_two_stage(both_model, rig, {rec.name: rec.keypoints})
    end_to_end = fit_end_to_end(both_model, rig, {rec.name: rec.keypoints}, initial=two_stage)
    return rig, rec, two_stage, end_to_end


def test_two_arms_determine_the_thorax_and_arms_better_than_one(both_model, right_model, scene):
    """The same detections of the right arm, fitted with and without the left arm's: the other
    shoulder and arm fix the thorax, so the right arm's angles improve; the hands stay alike."""
    rig, rec, two_stage, end_to_end = scene
    one = right_side_of(both_model, rec.keypoints)
    truth_right = rec.coordinates[:, [both_model.coordinate_index(both_model.coordinate_name("right", n))
                                      for n in right_model.coordinate_names]]
    one_two_stage = fit_two_stage(right_model, rig, {rec.name: one})
    one_end_to_end = fit_end_to_end(right_model, rig, {rec.name: one}, initial=one_two_stage)
    thorax = both_model.base_rotation_index
    for both_fit, one_fit in ((two_stage, one_two_stage), (end_to_end, one_end_to_end)):
        assert both_fit.recordings[0].severity != "failure", both_fit.recordings[0].message
        q2, q1 = both_fit.recordings[0].coordinates, one_fit.recordings[0].coordinates
        arm2, hand2 = side_errors(both_model, q2, rec.coordinates, "right")
        arm1, hand1 = side_errors(right_model, q1, truth_right, "right")
        thorax2 = np.degrees(np.abs(q2[:, thorax] - rec.coordinates[:, thorax])).mean()
        thorax1 = np.degrees(np.abs(q1[:, thorax] - truth_right[:, thorax])).mean()
        # measured (two-stage / end-to-end): right arm 1.21 / 1.43 deg vs 2.66 / 2.75 alone, right
        # hand 5.15 / 4.12 vs 5.13 / 2.87. The end-to-end right thumb and little finger (ip1_flex 13
        # vs 8 deg) settle elsewhere with the two hands' shared finger scale (1.6 % long: the
        # resting left hand's thumb sits at its abduction limit) and cost less there (8.89 against
        # 9.06 with the one-arm hand angles)
        assert thorax2 < 0.6 * thorax1 and arm2 < 0.7 * arm1, (thorax2, thorax1, arm2, arm1)
        assert hand2 < 1.5 * hand1, (hand2, hand1)
        left_arm, left_hand = side_errors(both_model, q2, rec.coordinates, "left")
        # the resting left hand barely moves: its DIP angles trade with the fingertip offsets
        assert left_arm < 3.5 and left_hand < 9.0, (left_arm, left_hand)


def test_whole_hand_swaps_are_undone_and_cost_nothing(both_model, scene):
    """5 % of the camera-frames with the two hands' labels exchanged: each is found, none is
    invented, and both methods give the swap-free result; without undoing, the two-stage method
    pays for them."""
    rig, rec, two_stage, end_to_end = scene
    kp = rec.keypoints
    swapped, swap = hands_swapped(both_model, kp, seed=7)
    truth_W = rec.markers_W[:, both_model.marker_index(kp.keypoint_names)]
    found = assign_sides(both_model, rig, swapped, truth_W).swapped["hand"]
    assert (found == swap).all()
    two = fit_two_stage(both_model, rig, {rec.name: swapped})
    e2e = fit_end_to_end(both_model, rig, {rec.name: swapped}, initial=two)
    assert two.recordings[0].diagnostics["n_side_swaps"].sum() == swap.sum()
    for fit, clean in ((two, two_stage), (e2e, end_to_end)):
        for side in both_model.sides:
            cost = np.subtract(side_errors(both_model, fit.recordings[0].coordinates, rec.coordinates, side),
                               side_errors(both_model, clean.recordings[0].coordinates, rec.coordinates, side))
            assert np.abs(cost).max() < 0.5, (fit.method, side, cost)
    kept = fit_two_stage(both_model, rig, {rec.name: swapped}, TwoStageConfig(undo_side_swaps=False))
    assert "n_side_swaps" not in kept.recordings[0].diagnostics
    not_undone = fit_end_to_end(both_model, rig, {rec.name: swapped}, EndToEndConfig(undo_side_swaps=False),
                                initial=kept)
    assert np.isfinite(not_undone.recordings[0].coordinates).all()


def test_frames_the_start_did_not_solve_are_predicted_by_its_triangulation(both_model, scene, monkeypatch):
    """Where the two-stage start has no pose, the swaps are judged against the triangulation it made
    (given, not made again): here the true markers, so every swap is found and undone."""
    import drakehand.end_to_end.fit as fit_module

    rig, rec, two_stage, _ = scene
    kp = rec.keypoints
    swapped, swap = hands_swapped(both_model, kp, seed=8)
    truth_W = rec.markers_W[:, both_model.marker_index(kp.keypoint_names)]
    monkeypatch.setattr(fit_module, "triangulate", lambda *args, **kwargs: pytest.fail("triangulated again"))
    unsolved = {rec.name: np.full((kp.n_frames, both_model.n_coordinates), np.nan)}
    out, swaps = fit_module._undo_side_swaps(both_model, rig, {rec.name: swapped}, unsolved, two_stage.scales,
                                             two_stage.offsets, None, {rec.name: truth_W})
    assert swaps[rec.name].sum() == swap.sum()
    np.testing.assert_array_equal(out[rec.name].data, kp.data)


def test_arm_label_swaps_are_undone(both_model, scene):
    rig, rec, _, _ = scene
    kp = rec.keypoints
    arm = {g.name: g for g in swap_groups(both_model, kp.keypoint_names)}["arm"]
    swap = np.zeros((kp.n_cameras, kp.n_frames), bool)
    swap[2, 10:20] = swap[5, 100:103] = True
    c, f = (i[:, None] for i in np.nonzero(swap))
    data = kp.data.copy()
    data[c, f, arm.right], data[c, f, arm.left] = kp.data[c, f, arm.left], kp.data[c, f, arm.right]
    swapped = Keypoints2D(data, kp.camera_names, kp.keypoint_names, kp.fps)
    truth_W = rec.markers_W[:, both_model.marker_index(kp.keypoint_names)]
    assignment = assign_sides(both_model, rig, swapped, truth_W)
    assert (assignment.swapped["arm"] == swap).all() and not assignment.swapped["hand"].any()
    np.testing.assert_array_equal(assignment.keypoints.data, kp.data)


@pytest.mark.parametrize("task", syn.BIMANUAL_TASKS)
def test_bimanual_tasks_bring_the_hands_together_with_an_object(both_model, task):
    participant = syn.make_participant(both_model, "P01", seed=3)
    rig = syn.make_rig(seed=3)
    rec = syn.simulate_recording(both_model, rig, participant, task, duration=6.0, repetitions=2, seed=4)
    wrists = rec.markers_W[:, both_model.marker_index(["wrist_center_r", "wrist_center_l"])]
    apart = np.linalg.norm(wrists[:, 0] - wrists[:, 1], axis=-1)
    assert 0.08 < apart.min() < 0.25  # they meet, palms apart by the object
    assert rec.object is not None and rec.object.held.mean() > 0.4
    names = list(rec.keypoints.keypoint_names)
    by_arm = arm_occlusion_mask(both_model, rig, rec.coordinates, participant.scales,
                                rec.markers_W[:, both_model.marker_index(names)], names)
    assert by_arm.any() and not (by_arm & ~rec.occluded).any()  # the other arm hides some markers


def test_one_arm_cannot_do_a_bimanual_task(right_model):
    with pytest.raises(ValueError, match="task 'ball_pass' needs both arms: load_model\\('both'\\)"):
        syn.simulate_recording(right_model, syn.make_rig(seed=0), syn.make_participant(right_model, "P", seed=0),
                               "ball_pass", duration=2.0)


def test_a_bimanual_study_runs_through_the_command_line(both_model, tmp_path, capsys):
    study = syn.make_study(both_model, n_participants=1, tasks=("ball_pass", "asl_b"), duration=4.0, seed=5)
    manifest = syn.write_synthetic_study(study, tmp_path / "study")
    assert main(["study", "run", str(manifest), "--out", str(tmp_path / "out"), "--no-progress"]) in (0, 3)
    out = capsys.readouterr().out
    assert "MAE R" in out and "MAE L" in out
    errors = pd.read_csv(tmp_path / "out" / "tables" / "errors_vs_truth.csv")
    assert set(errors["side"].dropna()) == {"right", "left"}
    assert set(errors["method"]) == {"two_stage", "end_to_end"}
    measured = errors[errors["side"].isin(["right", "left"]) & ~errors["held"]]
    per_side = measured.groupby(["method", "side"])["mae"].mean()
    # measured on these 4 s recordings: end-to-end 3.5 (right) / 5.0 (left) deg, two-stage 4.3 / 10.1
    assert (per_side["end_to_end"] < 6.0).all() and (per_side["two_stage"] < 12.0).all(), per_side
    assert (tmp_path / "out" / "report.html").is_file()
