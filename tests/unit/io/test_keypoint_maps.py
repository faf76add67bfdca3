"""Shipped keypoint maps load, have the documented sizes and point at real model markers."""

import pytest

from drakehand.io.keypoint_maps import available_keypoint_maps, load_keypoint_map

SIZES = {"hand21": 21, "paper28": 28, "paper56": 55, "openpose_body25b": 25, "openpose_body25": 25,
         "openpose_body25b_hands": 67, "openpose_body25_hands": 67, "mediapipe_blazepose33": 33,
         "mediapipe_holistic75": 75, "coco_wholebody133": 133}
THORAX = {"shoulder_other", "hip", "hip_other"}  # what makes the thorax determined


def test_all_conventions_are_shipped():
    assert set(available_keypoint_maps()) == set(SIZES)


@pytest.mark.parametrize("name", sorted(SIZES))
def test_maps_are_consistent_with_the_model(name, right_model, left_model):
    kmap = load_keypoint_map(name)
    assert len(kmap.keypoints) == SIZES[name]
    for side, model in (("right", right_model), ("left", left_model)):
        mapping = kmap.for_side(side)
        assert mapping, side
        assert set(mapping) <= set(model.marker_names)


def test_side_specific_inputs():
    kmap = load_keypoint_map("coco_wholebody133")
    assert kmap.right["index_tip"] == "right_hand_index_finger_tip"
    assert kmap.left["index_tip"] == "left_hand_index_finger_tip"
    assert kmap.keypoints[91] == "left_hand_wrist" and kmap.keypoints[112] == "right_hand_wrist"
    body = load_keypoint_map("openpose_body25b")
    assert body.keypoints.index("RWrist") == 10 and body.right["wrist_center"] == "RWrist"
    paper = load_keypoint_map("paper28")
    assert all(marker == keypoint for marker, keypoint in paper.right.items())
    standard = load_keypoint_map("openpose_body25")  # BODY_25 and BODY_25B differ in order
    assert standard.keypoints.index("RWrist") == 4 and standard.right["mid_hip"] == "MidHip"
    holistic = load_keypoint_map("mediapipe_holistic75")
    assert holistic.keypoints[33] == "right_hand_wrist" and holistic.keypoints[54] == "left_hand_wrist"
    assert holistic.right["wrist"] == "right_hand_wrist" and holistic.right["wrist_center"] == "right_wrist"
    assert "index_mcp" not in load_keypoint_map("openpose_body25b").right


@pytest.mark.parametrize("name", ["openpose_body25b", "openpose_body25", "openpose_body25b_hands",
                                  "mediapipe_blazepose33", "mediapipe_holistic75", "coco_wholebody133"])
def test_whole_body_maps_observe_the_thorax_and_mirror_sides(name):
    kmap = load_keypoint_map(name)
    assert THORAX <= set(kmap.right) and THORAX <= set(kmap.left)
    # the other shoulder of the right arm is the left arm's own shoulder, and vice versa
    assert kmap.right["shoulder_other"] == kmap.left["shoulder"]
    assert kmap.left["shoulder_other"] == kmap.right["shoulder"]
    assert kmap.right["hip"] == kmap.left["hip_other"]


@pytest.mark.parametrize("name", ["coco_wholebody133", "mediapipe_holistic75", "openpose_body25b_hands",
                                  "paper56"])
def test_two_arm_model_takes_each_sides_keypoints(name, both_model):
    kmap = load_keypoint_map(name)
    mapping = kmap.for_model(both_model)
    for marker, keypoint in mapping.items():
        side = both_model.marker_sides[both_model.marker_index(marker)]
        base = both_model.marker_base_names[both_model.marker_index(marker)]
        assert keypoint == kmap.for_side(side or "right")[base]
    for side in ("right", "left"):  # every marker a side's one-arm map observes, on that side
        assert len([m for m in mapping if both_model.marker_sides[both_model.marker_index(m)] == side]) == len(
            [b for b in kmap.for_side(side) if b not in ("shoulder_other", "hip_other", "sternum", "neck", "mid_hip")])
    assert len(set(mapping.values())) == len(mapping)  # no keypoint read twice


@pytest.mark.parametrize("name", ["paper28", "hand21"])
def test_one_arm_conventions_are_refused_for_two_arms(name, both_model):
    with pytest.raises(ValueError, match="would both take keypoint 'wrist': it names one arm's keypoints only"):
        load_keypoint_map(name).for_model(both_model)


def test_unknown_convention_and_bad_map(tmp_path):
    with pytest.raises(ValueError, match=r"unknown keypoint convention 'openpose25'; available"):
        load_keypoint_map("openpose25")
    bad = tmp_path / "bad.toml"
    bad.write_text('[convention]\nname = "x"\ndescription = "d"\nkeypoints = ["a", "b"]\n'
                   '[right]\nwrist = "c"\n[left]\n')
    with pytest.raises(ValueError, match=r"bad\.toml: \[right\]: input keypoints \['c'\] are not in"):
        load_keypoint_map(bad)
