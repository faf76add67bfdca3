"""Where a detector's points sit on the model (a keypoint map's ``[placement]``): the placed markers
against the plant's kinematics on both sides, the shipped maps' points at the joint centres their
sources give, the declared spreads in both methods' priors, and the map files' errors."""

import numpy as np
import pytest

from drakehand.base.keypoint_maps import KeypointMap, KeypointPlacement, MarkerPlacement
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.io.keypoint_files import keypoint_placement
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.model.keypoint_placement import chain_end_markers, offset_covariances, prior_weight_roots
from drakehand.synthetic import make_rig

SHOULDER = MarkerPlacement((0.004, 0.020, -0.010), (0.010, 0.015, 0.008))
PLACEMENT = KeypointPlacement({"shoulder": SHOULDER}, observed=("shoulder", "elbow"))
MIRROR = np.diag([1.0, -1.0, 1.0])


@pytest.mark.parametrize("side", ["right", "left", "both"])
def test_a_placed_marker_moves_by_its_offset_in_its_body_frame(side):
    """At a random pose and scales, the placed shoulder is the model's plus R_WB (offset, mirrored for
    the left arm), R_WB the humerus's rotation from Drake's kinematics; every other marker stays."""
    plain, placed = load_model(side), load_model(side, placement=PLACEMENT)
    rng = np.random.default_rng(3)
    q = plain.lower_limits + rng.uniform(0.2, 0.8, plain.n_coordinates) * (plain.upper_limits - plain.lower_limits)
    scales = rng.uniform(0.9, 1.1, plain.n_scale_groups)
    before = plain.marker_kinematics(q[None], scales, None)
    after = placed.marker_kinematics(q[None], scales, None, with_jacobians=False).positions[0]
    shoulders = [i for i, n in enumerate(plain.marker_names) if n.startswith("shoulder")
                 and not n.startswith("shoulder_other")]
    for i in shoulders:
        mirror = MIRROR if plain.marker_sides[i] == "left" else np.eye(3)
        group = plain.table.markers[i].body
        scale = scales[plain.scale_group_names.index(next(s.group for s in plain.table.segments if s.name == group))]
        expected = before.positions[0, i] + scale * before.d_offsets[0, i] @ (mirror @ SHOULDER.offset_m)
        np.testing.assert_allclose(after[i], expected, atol=1e-12)
    others = np.setdiff1d(np.arange(plain.n_markers), shoulders)
    np.testing.assert_allclose(after[others], before.positions[0, others], atol=1e-12)


@pytest.mark.parametrize("name", ["openpose_body25b", "openpose_body25", "mediapipe_blazepose33",
                                  "mediapipe_holistic75", "coco_wholebody133"])
def test_the_body_detectors_shoulders_sit_at_the_glenohumeral_centre(name):
    """OpenCap's placement: the shoulder point on the shoulder joint's centre (the humerus origin),
    the other shoulder on its mirror image, elbow and wrist points on the elbow and wrist centres."""
    kmap = load_keypoint_map(name)
    model = load_model("right", placement=kmap.placement)
    markers = {m.name: m for m in model.table.markers}
    np.testing.assert_allclose(markers["shoulder"].placed_position, 0.0, atol=1e-12)
    np.testing.assert_allclose(markers["elbow"].placed_position,
                               next(s.location for s in model.table.segments if s.name == "ulna"), atol=1e-12)
    q = model.neutral_coordinates()[None]
    at = model.marker_kinematics(q, None, None, with_jacobians=False).positions[0]
    mine, other = at[model.marker_index("shoulder")], at[model.marker_index("shoulder_other")]
    np.testing.assert_allclose(other, MIRROR @ mine, atol=1e-12)
    assert kmap.placement.sources


def test_the_hand_detectors_wrist_sits_at_the_wrist_centre():
    for name in ("hand21", "mediapipe_holistic75", "coco_wholebody133", "openpose_body25b_hands"):
        model = load_model("left", placement=load_keypoint_map(name).placement)
        wrist = next(m for m in model.table.markers if m.name == "wrist")
        np.testing.assert_allclose(wrist.placed_position, 0.0, atol=1e-12)


def test_declared_spreads_replace_the_priors_and_weaken_the_objectives_prior():
    """The shoulder's covariance is its diag(spread^2); a map-wide 8 mm makes every observed marker's
    8 mm, a fingertip's 1 mm across its axis; the end-to-end objective's offset prior weight is
    w (3 mm / spread)^2 along each declared axis (the identity where nothing is declared)."""
    placed = load_model("right", placement=PLACEMENT)
    i = placed.marker_index("shoulder")
    C = offset_covariances(placed.table, 0.003, 0.001)
    np.testing.assert_allclose(C[i], np.diag(np.square(SHOULDER.spread_m)), atol=1e-18)
    elbow = placed.marker_index("elbow")
    np.testing.assert_allclose(C[elbow], 0.003**2 * np.eye(3), atol=1e-18)
    L = prior_weight_roots(placed.table, 0.003, 0.001)
    np.testing.assert_allclose(L[i], np.diag(0.003 / np.asarray(SHOULDER.spread_m)), atol=1e-12)
    np.testing.assert_allclose(L[elbow], np.eye(3), atol=1e-15)

    everything = load_model("right").marker_names
    wide = load_model("right", placement=KeypointPlacement({}, spread_m=0.008, observed=everything))
    C = offset_covariances(wide.table, 0.003, 0.001)
    for k, (along, across) in chain_end_markers(wide.table).items():
        assert along @ C[k] @ along == pytest.approx(0.008**2)
        assert across @ C[k] @ across == pytest.approx(0.001**2)
    np.testing.assert_allclose(C[elbow], 0.008**2 * np.eye(3), atol=1e-18)

    rig = make_rig(4, seed=0)
    data = np.ones((len(rig), 3, placed.n_markers, 3))
    keypoints = {"r": Keypoints2D(data, rig.names, placed.marker_names, 30.0)}
    config = EndToEndConfig(offset_prior_weight_px2_per_m2=100.0)
    problem = EndToEndProblem(placed, rig, keypoints, config)
    d = np.zeros((placed.n_markers, 3))
    d[i] = [0.001, 0.002, -0.003]
    prior = problem.prior_residuals(np.ones(placed.n_scale_groups), d)[-3 * placed.n_markers:]
    expected = 100.0 * np.sum((0.003 / np.asarray(SHOULDER.spread_m)) ** 2 * d[i] ** 2)
    assert float(prior @ prior) == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(problem.offset_prior_matrix, problem.offset_prior_root().T @ problem.offset_prior_root())


def test_a_recordings_parts_take_each_markers_placement_from_the_first_map_observing_it():
    body, hand = load_keypoint_map("openpose_body25b"), load_keypoint_map("hand21")
    merged = body.placement.merged(hand.placement)
    assert merged.markers["shoulder"] == body.placement.markers["shoulder"]
    assert merged.markers["wrist"] == hand.placement.markers["wrist"]
    assert keypoint_placement(["a@openpose_body25b+b@hand21"]) == merged
    with pytest.raises(ValueError, match=r"recordings \['a@hand21', 'b@paper28'\] .* place their points differently"):
        keypoint_placement(["a@hand21", "b@paper28"])


def _map_file(tmp_path, placement: str):
    path = tmp_path / "mine.toml"
    path.write_text('[convention]\nname = "mine"\ndescription = "d"\nkeypoints = ["s", "e"]\n'
                    '[right]\nshoulder = "s"\nelbow = "e"\n[left]\nshoulder = "s"\nelbow = "e"\n' + placement)
    return path


@pytest.mark.parametrize("placement, message", [
    ('[placement.markers]\nshoulder = { offset_m = [0.0, 20.0, -10.0] }\n',
     r"mine.toml: \[placement.markers\].shoulder.offset_m: \[0.0, 20.0, -10.0\] m is more than 10 cm .* metres"),
    ('[placement.markers]\nwrist = { offset_m = [0.0, 0.0, 0.0] }\n',
     r"\[placement.markers\].wrist: not a marker this map observes"),
    ('[placement.markers]\nshoulder = { spread_m = [0.01, 0.0, 0.01] }\n',
     r"\[placement.markers\].shoulder.spread_m: expected 3 numbers > 0 m"),
    ('[placement]\ntip_across_spread_m = 0.001\n', r"\[placement\].tip_across_spread_m: only with"),
    ('[placement]\nspread_m = -0.003\n', r"\[placement\].spread_m: expected > 0 m"),
    ('[placement.markers]\nshoulder = { offset = [0.0, 0.0, 0.0] }\n', r"offset"),
])
def test_a_maps_bad_placement_is_named(tmp_path, placement, message):
    with pytest.raises(ValueError, match=message):
        KeypointMap.from_toml(_map_file(tmp_path, placement))


def test_a_users_map_gives_its_placement(tmp_path):
    kmap = KeypointMap.from_toml(_map_file(tmp_path, '[placement]\nspread_m = 0.008\nsources = ["lab"]\n'
                                           '[placement.markers]\nshoulder = { offset_m = [0.0, 0.02, -0.01] }\n'))
    assert kmap.placement.markers["shoulder"].offset_m == (0.0, 0.02, -0.01)
    model = load_model("right", placement=kmap.placement)
    C = offset_covariances(model.table, 0.003, 0.001)
    np.testing.assert_allclose(C[model.marker_index(["shoulder", "elbow"])], 0.008**2 * np.eye(3)[None].repeat(2, 0))
    np.testing.assert_allclose(C[model.marker_index("wrist")], 0.003**2 * np.eye(3))


def test_a_left_parameter_table_takes_the_mirror_image_of_the_placement():
    """Placing a left table (a user's ``table_path``) equals mirroring the placed right table."""
    from drakehand.model.keypoint_placement import placed_table
    from drakehand.model.table import ModelTable

    right = ModelTable.from_toml(None)
    assert right.side == "right"
    a = placed_table(right.mirrored(), PLACEMENT).markers
    b = placed_table(right, PLACEMENT).mirrored().markers
    assert [m.name for m in a] == [m.name for m in b]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.placed_position, y.placed_position, atol=1e-15)
        assert (x.spread is None) == (y.spread is None)
        if x.spread is not None:
            np.testing.assert_allclose(x.spread, y.spread, atol=1e-15)
