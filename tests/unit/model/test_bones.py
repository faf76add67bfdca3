"""Bones, chirality and anthropometric priors against the model's own kinematics."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.model import load_model
from drakehand.model.anthropometry import adult_length_range, dip_pip_pairs, ratio_prior_rows
from drakehand.model.bones import bone_lengths, rigid_bones, scales_from_bone_lengths
from drakehand.model.chirality import hand_chirality


def test_bones_keep_their_length_in_every_pose_and_scale_with_their_group(right_model):
    bones = rigid_bones(right_model)
    names = {b.name: b for b in bones}
    # the proximal phalanx, the forearm and the upper arm as a user would name them
    assert names["middle_mcp-middle_pip"].group == "fingers"
    assert names["elbow-wrist_center"].group == "forearm"
    assert names["shoulder-elbow"].group == "upper_arm"
    assert "wrist-middle_tip" not in names  # changes with finger flexion
    rng = np.random.default_rng(3)
    q = right_model.lower_limits + (right_model.upper_limits - right_model.lower_limits) * rng.uniform(size=(50, 34))
    scales = rng.uniform(0.8, 1.2, right_model.n_scale_groups)
    positions = right_model.marker_kinematics(q, scales, right_model.default_offsets(), with_jacobians=False).positions
    lengths = bone_lengths(positions, right_model.marker_names, bones)
    expected = np.array([b.length_m * scales[right_model.scale_group_names.index(b.group)] for b in bones])
    # within 1 % (the rigidity tolerance) in every pose, and within 5 % for the share of other groups
    assert np.all(np.abs(lengths / expected - 1) < 0.05)
    assert np.median(np.abs(lengths / expected - 1)) < 1e-6


def test_scales_from_bone_lengths_are_robust_to_wrong_points(right_model):
    rng = np.random.default_rng(4)
    scales = right_model.default_scales() * rng.uniform(0.85, 1.15, right_model.n_scale_groups)
    q = np.tile(right_model.neutral_coordinates(), (60, 1))
    q[:, right_model.coordinates_in(*right_model.digit_groups)] += rng.uniform(0, 0.8, (60, 21))
    points = right_model.marker_kinematics(q, scales, right_model.default_offsets(), with_jacobians=False).positions
    points[rng.random(points.shape[:2]) < 0.2] += rng.normal(scale=0.1, size=3)  # a fifth of the points 10 cm off
    estimate, samples = scales_from_bone_lengths(right_model, [points], right_model.marker_names)
    measured = [right_model.scale_group_names.index(g) for g in ("upper_arm", "forearm", "hand", "fingers")]
    np.testing.assert_allclose(estimate[measured], scales[measured], rtol=0.01)
    assert samples[measured].min() > 100


def test_chirality_tells_a_left_hand_from_a_right_one(right_model, left_model):
    rig = syn.make_rig(seed=0)
    for task in ("asl_a", "grasp_bottle"):
        for model, other in ((right_model, left_model), (left_model, right_model)):
            participant = syn.make_participant(model, "P01", seed=1)
            rec = syn.simulate_recording(model, rig, participant, task, duration=3.0, seed=2)
            assert hand_chirality(model, rec.markers_W, model.marker_names).side == model.side
            assert hand_chirality(other, rec.markers_W, model.marker_names).side == model.side
    flat = np.zeros((30, 3, 3))
    assert hand_chirality(right_model, flat, ("wrist", "index_mcp", "little_mcp")).side is None  # no fingers


def test_chirality_without_the_index_and_little_knuckles(right_model, left_model):
    """A glove's markers (wrist, thumb base, middle knuckle, the fingers' PIPs and tips; no index or
    little-finger MCP): the palm triangle is the wrist, thumb base and middle knuckle, and the hand
    is still told, also where every marker is named and those off the glove are never seen (with only
    the first triangle, or the first whose names are there, nothing is)."""
    glove = ("wrist", "thumb_cmc", "middle_mcp") + tuple(f"{f}_{j}" for f in ("index", "middle", "ring", "little")
                                                       for j in ("pip", "tip"))
    rig = syn.make_rig(seed=0)
    for model, other in ((right_model, left_model), (left_model, right_model)):
        participant = syn.make_participant(model, "P01", seed=1)
        rec = syn.simulate_recording(model, rig, participant, "grasp_bottle", duration=3.0, seed=2)
        points = rec.markers_W[:, model.marker_index(list(glove))]
        assert hand_chirality(model, points, glove).side == model.side
        shown = hand_chirality(other, points, glove)
        assert (shown.side, shown.expected) == (model.side, other.side)
        every = np.full_like(rec.markers_W, np.nan)  # every marker named, those off the glove never seen
        every[:, model.marker_index(list(glove))] = points
        assert hand_chirality(model, every, model.marker_names).side == model.side


def test_chirality_reads_each_hand_of_two_arms(both_model):
    m = both_model
    participant = syn.make_participant(m, "P01", seed=1)
    rec = syn.simulate_recording(m, syn.make_rig(seed=0), participant, "asl_a", duration=3.0, seed=2)
    for side in m.sides:  # the right hand forms the letter, the left rests
        assert hand_chirality(m, rec.markers_W, m.marker_names, side).side == side
    other = {"right": "left", "left": "right"}
    swapped = [m.marker_name(other[s], b) if s else n
               for n, s, b in zip(m.marker_names, m.marker_sides, m.marker_base_names)]
    for side in m.sides:  # a detector that swapped the hands' labels
        shown = hand_chirality(m, rec.markers_W, swapped, side)
        assert (shown.side, shown.expected) == (other[side], side)
    with pytest.raises(ValueError, match="two hands"):
        hand_chirality(m, rec.markers_W, m.marker_names)


def test_ratio_priors_are_linear_rows_and_checked(right_model):
    A, b = ratio_prior_rows(right_model, {"fingers/hand": 0.05})
    s = right_model.default_scales().copy()
    s[right_model.scale_group_names.index("fingers")] = 1.1
    assert (A @ s - b)[0] == pytest.approx(0.1 / 0.05)
    with pytest.raises(ValueError, match="expected 'group/group'"):
        ratio_prior_rows(right_model, {"fingers/palm": 0.05})
    with pytest.raises(ValueError, match="standard deviation > 0"):
        ratio_prior_rows(right_model, {"fingers/hand": 0.0})
    low, high = adult_length_range(right_model, "upper_arm", 0.315)
    assert low == pytest.approx(0.27, abs=0.005) and high == pytest.approx(0.373, abs=0.005)


def test_ratio_priors_hold_on_each_side_of_two_arms(both_model):
    m = both_model
    A, _ = ratio_prior_rows(m, {"forearm/upper_arm": 0.05, "fingers/hand": 0.05})
    assert A.shape == (3, m.n_scale_groups)  # forearm/upper arm per side, the shared hand once
    pairs = {tuple(m.scale_group_names[i] for i in np.flatnonzero(row > 0).tolist()
                   + np.flatnonzero(row < 0).tolist()) for row in A}
    assert pairs == {("forearm_r", "upper_arm_r"), ("forearm_l", "upper_arm_l"), ("fingers", "hand")}


@pytest.mark.parametrize("side", ["right", "left", "both"])
def test_dip_pip_pairs_are_the_fingers_distal_and_middle_joints(side):
    """Each finger's DIP with its PIP, on each side the model has; not the thumb's IP and MCP."""
    model = load_model(side)
    dips, pips = dip_pip_pairs(model)
    suffixes = {"right": [""], "left": [""], "both": ["_r", "_l"]}[side]
    expected = [(f"dip{k}_flex{s}", f"pip{k}_flex{s}") for s in suffixes for k in (2, 3, 4, 5)]
    assert [(model.coordinate_names[d], model.coordinate_names[p]) for d, p in zip(dips, pips)] == expected
