"""The participant among several people: chosen across views and time (drakehand.association),
against known answers: two synthetic point clouds projected through a synthetic rig, the instances
shuffled, the bystander the more confident."""

import numpy as np
import pytest

from drakehand.association import AssociationConfig, associate, choose_person
from drakehand.instances import ABSENT, Instances2D
from drakehand.synthetic.rig import WORKSPACE_CENTER_W, make_rig

F, K = 40, 12
FPS = 30.0


def body(rng, centre, velocity=(0.0, 0.0, 0.0)):
    """(F, K, 3) a 0.4 m cloud of keypoints, swaying, moving at ``velocity`` (m/s)."""
    offsets = rng.uniform(-0.2, 0.2, (K, 3))
    t = np.arange(F) / FPS
    sway = 0.05 * np.sin(2 * np.pi * 0.5 * t)[:, None, None] * np.array([1.0, 0.5, 0.0])
    return centre + offsets[None] + sway + t[:, None, None] * np.asarray(velocity)


def observe(rig, points, score, rng, noise_px=1.0):
    """(C, F, K, 3) pixels and scores of ``points`` (NaN: absent), out of the image missing."""
    uv = rig.project(np.nan_to_num(points, nan=0.0)) + rng.normal(scale=noise_px, size=(len(rig), F, K, 2))
    inside = np.stack([(u[..., 0] >= 0) & (u[..., 0] < c.image_size[0]) & (u[..., 1] >= 0)
                       & (u[..., 1] < c.image_size[1]) for c, u in zip(rig, uv)])
    seen = inside & rig.in_front(np.nan_to_num(points, nan=0.0)) & np.isfinite(points).all(-1)[None]
    out = np.concatenate([uv, np.full(uv.shape[:-1] + (1,), score)], -1)
    out[~seen] = [np.nan, np.nan, 0.0]
    return out


def shuffled(people, rng):
    """Instances2D of several people's observations, in a random order in every camera-frame;
    returns it and the participant's (people[0]) slot in each camera-frame."""
    C = people[0].shape[0]
    stack = np.stack(people, 2)  # (C, F, P, K, 3)
    order = np.stack([[rng.permutation(len(people)) for _ in range(F)] for _ in range(C)])  # (C, F, P)
    data = np.take_along_axis(stack, order[..., None, None], axis=2)
    slot = np.argmax(order == 0, axis=-1)
    return data, slot


@pytest.fixture(scope="module")
def rig():
    return make_rig(6, seed=3)


def scene(rig, bystander_offset=(0.0, 0.8, 0.0), velocity=(0.0, 0.0, 0.0), seed=0, present=None):
    """A participant at the rig's target and a more confident bystander: the shuffled instances,
    the participant's slot per camera-frame (ABSENT: unseen), both people's observations."""
    rng = np.random.default_rng(seed)
    participant = body(rng, WORKSPACE_CENTER_W)
    other = body(rng, WORKSPACE_CENTER_W + np.asarray(bystander_offset), velocity)
    if present is not None:
        other[~present] = np.nan
    p_obs = observe(rig, participant, 0.6, rng)
    b_obs = observe(rig, other, 0.95, rng)  # more confident than the participant
    data, slot = shuffled([p_obs, b_obs], rng)
    instances = Instances2D(data, rig.names, tuple(f"k{i}" for i in range(K)), FPS)
    truth = np.where(np.isfinite(p_obs[..., 0]).any(-1), slot, ABSENT)
    return instances, truth, p_obs, b_obs


def test_a_more_confident_bystander_listed_in_random_order_is_not_followed(rig):
    instances, truth, p_obs, b_obs = scene(rig)
    keypoints, found = choose_person(instances, "auto", rig)
    assert np.array_equal(found.choice, truth)
    np.testing.assert_allclose(keypoints.data, np.where(np.isnan(p_obs), np.nan, p_obs), equal_nan=True)
    assert (found.other_people > 0).all() and found.tracks[0].camera_frames > found.tracks[1].camera_frames * 0.8
    # the bystander is 0.8 m from the participant, as built (median positions of the tracks)
    assert abs(np.linalg.norm(found.tracks[1].position - found.tracks[0].position) - 0.8) < 0.05
    # what the scores alone would pick: the bystander wherever it is seen
    best, _ = choose_person(instances, "best", rig)
    assert (np.abs(np.nan_to_num(best.data - p_obs)) > 50).any()
    # the other track is the bystander
    other, _ = choose_person(instances, "track:1", rig)
    both = np.isfinite(other.data[..., 0]) & np.isfinite(b_obs[..., 0])
    assert both.sum() > 0.9 * np.isfinite(b_obs[..., 0]).sum()
    np.testing.assert_allclose(other.data[both], b_obs[both])


def test_a_bystander_crossing_in_front_is_told_apart_while_near(rig):
    # walks 1 m/s through the participant's side, from 1.2 m on its right to 0.0 m and on
    instances, truth, _, _ = scene(rig, bystander_offset=(0.5, -0.6, 0.0), velocity=(0.0, 1.0, 0.0), seed=1)
    found = associate(instances, rig)
    assert (found.choice == truth).mean() > 0.98


def test_a_person_entering_and_leaving_and_a_participant_out_of_view(rig):
    present = np.zeros(F, bool)
    present[10:30] = True
    instances, truth, _, _ = scene(rig, present=present, seed=2)
    data = np.array(instances.data)
    # the participant leaves every camera for frames 18-21: those frames stay missing, not the bystander's
    for c in range(len(rig)):
        for f in range(18, 22):
            data[c, f, truth[c, f]] = [np.nan, np.nan, 0.0]
    instances = Instances2D(data, instances.camera_names, instances.keypoint_names, FPS)
    truth[:, 18:22] = ABSENT
    found = associate(instances, rig)
    assert np.array_equal(found.choice, truth)
    assert np.array_equal(found.other_people > 0, present)


def test_a_single_view_of_the_participant_is_kept_within_its_track(rig):
    instances, truth, _, _ = scene(rig, seed=4)
    data = np.array(instances.data)
    # frame 20: the participant only in camera 0 (the others lost it); the bystander everywhere
    for c in range(1, len(rig)):
        data[c, 20, truth[c, 20]] = [np.nan, np.nan, 0.0]
    instances = Instances2D(data, instances.camera_names, instances.keypoint_names, FPS)
    found = associate(instances, rig)
    assert found.choice[0, 20] == truth[0, 20]
    assert (found.choice[1:, 20] == ABSENT).all()


def test_the_choices_by_hand_and_their_errors(rig):
    instances, truth, _, _ = scene(rig, seed=5)
    keypoints, found = choose_person(instances, 1, rig)
    assert found.rule == "index 1" and np.array_equal(found.choice, np.where(instances.counts > 1, 1, ABSENT))
    with pytest.raises(ValueError, match="trial: several people in .* needs the calibration of 2\\+ cameras"):
        choose_person(instances, "auto", None, where="trial")
    with pytest.raises(ValueError, match="track 7 not found; the association found 2 tracks"):
        choose_person(instances, "track:7", rig)
    with pytest.raises(ValueError, match="person: expected 'auto', 'best', 'track:N' or an index, got 'someone'"):
        choose_person(instances, "someone", rig)
    one = Instances2D(instances.data[:, :, :1], instances.camera_names, instances.keypoint_names, FPS)
    _, single = choose_person(one, "auto", None)  # one person: no calibration needed
    assert single.rule == "single" and not single.several


def test_the_gate_decides_who_joins(rig):
    # a tighter gate than the detection noise (1 px of 2560) leaves the participant unassociated
    instances, truth, _, _ = scene(rig, seed=6)
    with pytest.raises(ValueError, match="trial: no person seen by 2\\+ cameras"):
        associate(instances, rig, AssociationConfig(gate=1e-5), where="trial")
    with pytest.raises(ValueError, match="trial: associating the participant needs the calibration of 2\\+ cameras, "
                                         "got 1"):
        associate(Instances2D(instances.data[:1], instances.camera_names[:1], instances.keypoint_names, FPS),
                  rig.subset(rig.names[:1]), where="trial")


def test_a_participant_lost_by_most_cameras_for_a_while_is_one_track_again(rig):
    # the participant seen by one camera only in frames 12-31 (longer than max_gap_s): its two
    # pieces are joined, and together they outweigh a bystander seen by two cameras throughout
    instances, truth, _, _ = scene(rig, seed=7)
    data = np.array(instances.data)
    for c in range(len(rig)):
        for f in range(F):
            if truth[c, f] == ABSENT:
                continue
            other = 1 - truth[c, f]
            if c >= 2:
                data[c, f, other] = [np.nan, np.nan, 0.0]  # the bystander: cameras 0 and 1 only
            if c >= 1 and 12 <= f < 32:
                data[c, f, truth[c, f]] = [np.nan, np.nan, 0.0]
    instances = Instances2D(data, instances.camera_names, instances.keypoint_names, FPS)
    found = associate(instances, rig)
    kept = truth.copy()
    kept[1:, 12:32] = ABSENT
    assert np.array_equal(found.choice, np.where(instances.present[np.arange(len(rig))[:, None], np.arange(F),
                                                                   np.maximum(kept, 0)] & (kept >= 0), kept, ABSENT))
    assert found.tracks[0].first == 0 and found.tracks[0].last == F - 1
