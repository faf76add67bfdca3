"""Which coordinates and scales the observed markers determine: hand-made marker sets with known
answers, checked against the rank of the remaining Jacobian."""

import numpy as np
import pytest

from drakehand.model.observability import (
    generic_pose,
    held_coordinates,
    held_scales,
    hold_order,
    observed_markers,
    required_markers,
)

HAND = ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip") + tuple(
    f"{f}_{j}" for f in ("index", "middle", "ring", "little") for j in ("mcp", "pip", "dip", "tip"))
BODY = ("shoulder", "elbow", "wrist_center", "shoulder_other", "hip", "hip_other", "neck")


def names(model, mask):
    return [model.coordinate_names[i] for i in np.flatnonzero(mask)]


def held(model, markers):
    return held_coordinates(model, model.default_scales(), model.default_offsets(), markers)


@pytest.fixture(params=["right", "left"])
def model(request, right_model, left_model):
    return right_model if request.param == "right" else left_model


def test_the_reference_studys_keypoints_determine_everything(model):
    assert not held(model, model.marker_names[:28]).any()
    assert not held(model, BODY[:-1] + HAND).any()  # BlazePose / COCO body with the hand


def test_body_keypoints_leave_the_hand_and_forearm_rotation_undetermined(model):
    mask = held(model, BODY)
    assert set(names(model, mask)) == {"pro_sup", "deviation", "flexion"} | {
        model.coordinate_names[i] for i in model.coordinates_in(*model.digit_groups)}
    # without thorax keypoints beyond the shoulder, the thorax's rotation trades with the shoulder's
    only_arm = held(model, ("shoulder", "elbow", "wrist_center"))
    assert set(names(model, only_arm)) == set(names(model, mask)) | {"thorax_rx", "thorax_ry", "thorax_rz"}
    assert names(model, held(model, ("shoulder", "elbow", "wrist_center") + HAND)) == [
        "thorax_rx", "thorax_ry", "thorax_rz"]


def test_a_hand_alone_is_carried_by_the_floating_base(model):
    mask = held(model, HAND)  # 6 base + 7 arm and wrist coordinates place a 6-DoF hand: 7 are spare
    assert set(names(model, mask)) == {"elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup",
                                       "deviation", "flexion"}


@pytest.mark.parametrize("markers", [BODY, HAND, ("shoulder", "elbow", "wrist_center") + HAND])
def test_what_is_left_free_is_determined_and_holding_less_is_not(model, markers):
    mask = held(model, markers)
    J = model.marker_kinematics(generic_pose(model), markers=list(markers)).d_coordinates.reshape(
        -1, model.n_coordinates)
    free = J[:, ~mask]
    assert np.linalg.matrix_rank(free / np.linalg.norm(free, axis=0), tol=1e-6) == free.shape[1]
    structural = mask & (np.linalg.norm(J, axis=0) > 1e-2)  # held for rank, not for a zero column
    for i in np.flatnonzero(structural & ~np.isin(np.arange(model.n_coordinates), model.coordinates_in("arm"))):
        released = J[:, ~mask | (np.arange(model.n_coordinates) == i)]
        assert np.linalg.matrix_rank(released / np.linalg.norm(released, axis=0), tol=1e-6) < released.shape[1]


def test_unmeasurable_scales(model):
    s, o = model.default_scales(), model.default_offsets()

    def groups(markers):
        mask = held_scales(model, s, o, markers, held(model, markers))
        return [g for g, h in zip(model.scale_group_names, mask) if h]

    assert groups(model.marker_names[:28]) == []
    assert groups(BODY) == ["hand", "fingers"]
    assert groups(HAND) == ["thorax", "shoulder_girdle", "upper_arm", "forearm"]
    assert groups(()) == list(model.scale_group_names)


def test_hold_order_and_observed_markers(right_model):
    order = hold_order(right_model)
    assert [right_model.coordinate_names[i] for i in order[:6]] == [
        "thorax_rx", "thorax_ry", "thorax_rz", "thorax_tx", "thorax_ty", "thorax_tz"]
    assert sorted(order) == list(range(right_model.n_coordinates))
    hand_first = hold_order(right_model, HAND)
    assert right_model.coordinate_names[hand_first[0]] == "elv_angle" and sorted(hand_first) == sorted(order)
    from drakehand.keypoints import Keypoints2D
    data = np.full((3, 10, 2, 3), np.nan)
    data[..., 2] = 0.0
    data[:2, :5, 0] = [1, 1, 0.9]  # seen by two cameras in half the frames
    data[0, :, 1] = [1, 1, 0.9]  # seen by one camera only
    kp = Keypoints2D(data, ("a", "b", "c"), ("wrist", "elbow"), 30)
    assert observed_markers(kp) == ("wrist",)
    assert observed_markers(kp, min_views=1) == ("wrist", "elbow")
    assert required_markers(35, 8) == 8 and required_markers(7, 8) == 6 and required_markers(2, 8) == 3
