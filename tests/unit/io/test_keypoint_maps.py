"""Shipped keypoint maps load, have the documented sizes and point at real model markers."""

import pytest

from drakehand.io.keypoint_maps import available_keypoint_maps, load_keypoint_map

SIZES = {"hand21": 21, "paper28": 28, "openpose_body25b": 25, "mediapipe_blazepose33": 33,
         "coco_wholebody133": 133}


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


def test_unknown_convention_and_bad_map(tmp_path):
    with pytest.raises(ValueError, match=r"unknown keypoint convention 'openpose25'; available"):
        load_keypoint_map("openpose25")
    bad = tmp_path / "bad.toml"
    bad.write_text('[convention]\nname = "x"\ndescription = "d"\nkeypoints = ["a", "b"]\n'
                   '[right]\nwrist = "c"\n[left]\n')
    with pytest.raises(ValueError, match=r"bad\.toml: \[right\]: input keypoints \['c'\] are not in"):
        load_keypoint_map(bad)
