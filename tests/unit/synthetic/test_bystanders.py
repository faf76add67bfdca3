"""Bystanders: placed where their scenario says, seen where they project into an image, hiding the
participant only where nearer the camera, and written as detector files listing every person in
the given order (read back with the readers' ``person`` index)."""

import json

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.io.keypoint_files import read_mmpose, read_openpose
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.synthetic.bystanders import (
    WALKING_SPEED,
    bystander_keypoints,
    bystander_points_W,
    hide,
    occluded_by,
    write_mmpose_people,
    write_openpose_people,
)
from drakehand.synthetic.whole_body import whole_body_keypoints, whole_body_points_W

BODY = "openpose_body25b"
F = 60  # 2 s at 30 fps


@pytest.fixture(scope="module")
def rig():
    return syn.make_rig(4, seed=0)


def participant_scene(model, rig, convention):
    """(recording, the participant's keypoints, its keypoints' world points (F, K, 3))."""
    participant = syn.make_participant(model, "P01", seed=1)
    rec = syn.simulate_recording(model, rig, participant, "drinking", duration=F / 30, repetitions=1, seed=2,
                                 keypoint_convention=convention)
    return rec, whole_body_keypoints(model, rig, rec, convention), whole_body_points_W(model, rec.markers_W, convention)


@pytest.fixture(scope="module")
def body(both_model, rig):
    return participant_scene(both_model, rig, BODY)


def column(keypoints, name):
    return keypoints.keypoint_names.index(name)


def mid_hips(rig, keypoints):
    """(F, 3) the triangulated midpoint of the hips, m."""
    i = [column(keypoints, "LHip"), column(keypoints, "RHip")]
    return rig.triangulate_dlt(keypoints.uv[:, :, i], keypoints.confidence[:, :, i]).mean(axis=1)


@pytest.mark.parametrize("distance", [0.8, -0.6])
def test_a_still_bystander_stands_distance_beside_the_participant(both_model, rig, body, distance):
    rec, participant, _ = body
    bystander = bystander_keypoints(both_model, rig, rec, BODY, "still", distance=distance, seed=3)
    assert (bystander.camera_names, bystander.keypoint_names, bystander.n_frames, bystander.fps) == (
        participant.camera_names, participant.keypoint_names, participant.n_frames, participant.fps)
    theirs, ours = mid_hips(rig, bystander), mid_hips(rig, participant)
    both = np.isfinite(theirs).all(-1) & np.isfinite(ours).all(-1)
    assert both.mean() > 0.9
    apart = theirs[both] - ours[both]
    np.testing.assert_allclose(np.linalg.norm(apart[:, :2], axis=-1), abs(distance), atol=0.03)
    assert np.all(np.sign(apart[:, 1]) == -np.sign(distance))  # > 0: on the participant's right (-y)
    np.testing.assert_allclose(apart[:, 2], 0.40, atol=0.05)  # standing beside a seated participant


def test_the_bystander_is_seen_where_it_projects_into_an_image(both_model, rig, body):
    rec, _, _ = body
    bystander = bystander_keypoints(both_model, rig, rec, BODY, "crossing", seed=3)
    points_W = bystander_points_W(both_model, rec, BODY, "crossing", seed=3)
    uv = rig.project(points_W)
    size = np.array([c.image_size for c in rig])[:, None, None]  # (C, 1, 1, 2)

    def inside(margin):  # the exact projection inside the image shrunk by margin (px)
        return rig.in_front(points_W) & np.all((uv >= margin) & (uv <= size - 1 - margin), axis=-1)

    seen = bystander.observed()
    assert 0.2 < inside(0).mean() < 0.9  # walking through the scene: partly out of the images
    assert not np.any(seen & ~inside(-12))  # never seen outside an image (but by its 2 px noise)
    assert (inside(12) & ~seen).mean() < 0.03  # seen inside, but for the 1 % dropped
    assert np.abs(bystander.uv[seen] - uv[seen]).max() < 12.0  # 2 px noise


def test_an_entering_bystander_is_absent_at_the_start_and_the_end(both_model, rig, body):
    rec, _, _ = body
    present = bystander_keypoints(both_model, rig, rec, BODY, "entering", seed=3).observed().any(axis=(0, 2))
    assert present.tolist() == [False] * 15 + [True] * 30 + [False] * 15


def test_a_crossing_bystander_walks_past_in_front(both_model, rig, body):
    rec, _, _ = body
    points_W = bystander_points_W(both_model, rec, BODY, "crossing", distance=0.7, seed=3)
    neck_W = points_W[:, load_keypoint_map(BODY).keypoints.index("Neck")]
    participant_neck = rec.markers_W[:, both_model.marker_index(["neck"])[0]].mean(axis=0)
    velocity = np.diff(neck_W, axis=0) * rec.keypoints.fps
    np.testing.assert_allclose(velocity, np.tile([0.0, WALKING_SPEED, 0.0], (F - 1, 1)), atol=0.02)
    assert WALKING_SPEED == 1.0
    np.testing.assert_allclose(neck_W[:, 0] - participant_neck[0], 0.7, atol=0.02)  # its line, 0.7 m ahead
    assert abs(neck_W[F // 2, 1] - participant_neck[1]) < 0.05  # level with it halfway
    depth = np.stack([c.points_in_camera(neck_W[F // 2])[2] - c.points_in_camera(participant_neck)[2] for c in rig])
    assert (depth < 0).any() and (depth > 0).any()  # between the participant and some cameras only


def test_a_crossing_bystander_hides_the_participant_only_where_nearer(both_model, rig, body):
    rec, participant, participant_W = body
    bystander = bystander_keypoints(both_model, rig, rec, BODY, "crossing", seed=3)
    bystander_W = bystander_points_W(both_model, rec, BODY, "crossing", seed=3)
    hidden = occluded_by(participant, bystander, rig, participant_W, bystander_W)
    seen = bystander.observed()
    low = np.where(seen[..., None], bystander.uv, np.inf).min(axis=2)[:, :, None]
    high = np.where(seen[..., None], bystander.uv, -np.inf).max(axis=2)[:, :, None]
    covered = participant.observed() & np.all((participant.uv >= low) & (participant.uv <= high), axis=-1)
    depth_b = np.stack([np.where(seen[c], cam.points_in_camera(bystander_W)[..., 2], np.nan)
                        for c, cam in enumerate(rig)])
    depth_p = np.stack([cam.points_in_camera(participant_W)[..., 2] for cam in rig])
    with np.errstate(invalid="ignore"):
        behind_all = depth_p > np.nanmax(np.where(seen, depth_b, -np.inf), axis=-1)[..., None]  # behind all of it
        before_all = depth_p < np.nanmin(np.where(seen, depth_b, np.inf), axis=-1)[..., None]
    assert hidden.sum() > 50 and not np.any(hidden & ~covered)  # only under its bounding box
    assert np.all(hidden[covered & behind_all])  # behind the whole bystander: hidden
    assert not np.any(hidden[covered & before_all]) and np.any(covered & before_all)  # nearer than it: seen
    per_camera = hidden.any(axis=(1, 2))
    assert per_camera.any() and not per_camera.all()  # the cameras behind the participant see it all
    shown = hide(participant, hidden)
    assert not shown.observed()[hidden].any()
    np.testing.assert_array_equal(shown.data[~hidden], participant.data[~hidden])


@pytest.mark.parametrize("score, low, high", [("high", 0.9, 1.0), ("low", 0.15, 0.45)])
def test_scores(both_model, rig, body, score, low, high):
    rec, participant, _ = body
    bystander = bystander_keypoints(both_model, rig, rec, BODY, "still", seed=3, score=score)
    scores = bystander.confidence[bystander.observed()]
    assert scores.min() >= low and scores.max() <= high
    mean = participant.confidence[participant.observed()].mean()
    assert (scores.mean() > mean) == (score == "high")


def test_wrong_options_are_refused(both_model, rig, body):
    rec, participant, _ = body
    with pytest.raises(ValueError, match=r"^scenario: expected one of \['still', 'crossing', 'entering'\], "
                       r"got 'walking'"):
        bystander_points_W(both_model, rec, BODY, "walking")
    with pytest.raises(ValueError, match=r"^score: expected one of \['high', 'low'\], got 'medium'"):
        bystander_keypoints(both_model, rig, rec, BODY, "still", score="medium")
    with pytest.raises(ValueError, match=r"^order: expected one of \['participant_first', 'bystander_first', "
                       r"'random', 'alternating'\], got 'last'"):
        write_mmpose_people([participant], "unused", order="last")
    short = participant.select(frames=slice(0, 10))
    with pytest.raises(ValueError, match=r"^people\[1\]: expected the cameras, keypoints, frames and fps of "
                       r"people\[0\], got 4 cameras, 25 keypoints, 10 frames at 30 fps"):
        write_openpose_people([participant, short], "unused")


# ------------------------------------------------------------------------------------------------
# files


@pytest.fixture(scope="module")
def wholebody(both_model, rig):
    """(participant, an entering bystander) in COCO-WholeBody's 133 keypoints."""
    rec, participant, _ = participant_scene(both_model, rig, "coco_wholebody133")
    return participant, bystander_keypoints(both_model, rig, rec, "coco_wholebody133", "entering", seed=3)


def first_listed(people, ranking):
    """(C, F, K, 3) the first of ``ranking`` (indices into people) seen in each camera-frame."""
    out = np.full(people[0].data.shape, np.nan)
    out[..., 2] = 0.0
    for p in reversed(ranking):
        seen = people[p].observed().any(axis=-1)
        out[seen] = people[p].data[seen]
    return out


def who_is_first(read, people):
    """(C, F) the index of the person whose keypoints ``read`` holds (-1: none)."""
    out = np.full(read.data.shape[:2], -1)
    for p, person in enumerate(people):
        same = np.all(np.isclose(read.data, person.data, atol=1e-6, equal_nan=True), axis=(-1, -2))
        out[same & person.observed().any(-1)] = p
    return out


def mmpose_files(folder, people):
    return {c: folder / f"{c}.json" for c in people[0].camera_names}


@pytest.mark.parametrize("order, ranking", [("participant_first", [0, 1]), ("bystander_first", [1, 0])])
def test_mmpose_files_list_the_people_in_order(wholebody, tmp_path, order, ranking):
    people = list(wholebody)
    paths = write_mmpose_people(people, tmp_path, order=order)
    assert paths == [tmp_path / f"{c}.json" for c in people[0].camera_names]
    first = read_mmpose(mmpose_files(tmp_path, people), fps=30, person=0)
    assert first.keypoint_names == people[0].keypoint_names
    np.testing.assert_allclose(first.data, first_listed(people, ranking), atol=1e-6)
    both = people[0].observed().any(-1) & people[1].observed().any(-1)
    second = read_mmpose(mmpose_files(tmp_path, people), fps=30, person=1)
    np.testing.assert_allclose(second.data[both], people[ranking[1]].data[both], atol=1e-6)
    assert not second.observed()[~both].any()  # a person unseen in a camera-frame is not listed
    document = json.loads(paths[0].read_text())
    assert len(document["instance_info"]) == 60 and set(document["instance_info"][0]["instances"][0]) == {
        "keypoints", "keypoint_scores", "bbox", "bbox_score"}


def test_random_and_alternating_orders_change_who_is_first(wholebody, tmp_path):
    people = list(wholebody)
    both = people[0].observed().any(-1) & people[1].observed().any(-1)
    assert both.sum() > 50 and (~both).sum() > 50
    firsts = {}
    for order in ("random", "alternating"):
        write_mmpose_people(people, tmp_path / order, order=order, seed=4)
        firsts[order] = who_is_first(read_mmpose(mmpose_files(tmp_path / order, people), fps=30, person=0), people)
        alone = np.where(people[0].observed().any(-1), 0, np.where(people[1].observed().any(-1), 1, -1))
        assert np.all(firsts[order][~both] == alone[~both])
    assert 0.3 < (firsts["random"][both] == 1).mean() < 0.7  # either person first
    assert any(len(set(firsts["random"][both[:, f], f])) > 1 for f in range(F))  # shuffled per camera-frame
    odd = np.broadcast_to(np.arange(F) % 2 == 1, both.shape)
    assert np.all(firsts["alternating"][both] == odd[both])  # the bystander first in odd frames


def test_openpose_folders_list_three_people_in_order(both_model, rig, body, tmp_path):
    rec, participant, _ = body
    people = [participant, bystander_keypoints(both_model, rig, rec, BODY, "still", seed=3),
              bystander_keypoints(both_model, rig, rec, BODY, "crossing", distance=-0.7, seed=5)]
    folders = write_openpose_people(people, tmp_path, order="bystander_first")
    assert folders == [tmp_path / c for c in participant.camera_names]
    assert sorted(p.name for p in folders[0].iterdir())[:2] == ["cam_1_000000000000_keypoints.json",
                                                               "cam_1_000000000001_keypoints.json"]
    for index in range(3):
        read = read_openpose(folders, fps=30, convention=BODY, person=index)
        expected = np.full(participant.data.shape, np.nan)
        expected[..., 2] = 0
        seen = np.stack([p.observed().any(-1) for p in people])  # (P, C, F)
        for c, f in np.ndindex(seen.shape[1:]):
            listed = [p for p in (1, 2, 0) if seen[p, c, f]]
            if index < len(listed):
                expected[c, f] = people[listed[index]].data[c, f]
        np.testing.assert_allclose(read.data, expected, atol=1e-6)
    c, f = (int(i[0]) for i in np.nonzero((~participant.observed()).any(-1)))  # a camera-frame missing some
    name = participant.camera_names[c]
    document = json.loads((folders[c] / f"{name}_{f:012d}_keypoints.json").read_text())
    points = np.reshape(document["people"][-1]["pose_keypoints_2d"], (-1, 3))  # the participant, listed last
    np.testing.assert_array_equal(points[~participant.observed()[c, f]], 0.0)


def test_openpose_body_and_hands_are_written_as_three_sets(tmp_path):
    rng = np.random.default_rng(0)
    data = np.concatenate([rng.uniform(0, 1000, (2, 3, 67, 2)), rng.uniform(0.1, 1, (2, 3, 67, 1))], axis=-1)
    data[0, 1, 30:40] = np.nan  # part of the right hand missing
    people = [Keypoints2D(data, ("a", "b"), tuple(f"k{i}" for i in range(67)), 30.0)]
    folders = write_openpose_people(people, tmp_path)
    document = json.loads((folders[0] / "a_000000000001_keypoints.json").read_text())
    assert [len(document["people"][0][s]) for s in ("pose_keypoints_2d", "hand_right_keypoints_2d",
                                                    "hand_left_keypoints_2d")] == [75, 63, 63]
    read = read_openpose(folders, fps=30, convention="openpose_body25b_hands", person=0)
    np.testing.assert_allclose(read.data, people[0].data, atol=1e-6)
