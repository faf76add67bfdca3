"""Model kinematics against Drake and against central finite differences."""

import numpy as np
import pytest
from pydrake.multibody.tree import JacobianWrtVariable

from drakehand.model import load_model

N_FRAMES = 4


def random_state(model, seed, n=N_FRAMES):
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lower_limits, model.upper_limits, size=(n, model.n_coordinates))
    q[:, :3] = rng.normal(scale=0.5, size=(n, 3))  # thorax translation (m)
    q[:, 3:6] = rng.uniform(-1.2, 1.2, size=(n, 3))  # thorax rotation away from the singularity
    scales = rng.uniform(0.9, 1.1, size=model.n_scale_groups)
    offsets = rng.normal(scale=0.005, size=(model.n_markers, 3))
    return q, scales, offsets


@pytest.fixture(params=["right", "left", "both"])
def model(request, right_model, left_model, both_model):
    return {"right": right_model, "left": left_model, "both": both_model}[request.param]


def test_dimensions(model):
    if model.side == "both":  # 6 thorax + 2 x 28; thorax markers sternum, neck, mid hip, hips
        assert (model.n_coordinates, model.plant.num_positions(), model.n_markers) == (62, 70, 63)
        assert model.scale_group_names == ("thorax", "shoulder_girdle_r", "upper_arm_r", "forearm_r",
                                           "hand", "fingers", "shoulder_girdle_l", "upper_arm_l",
                                           "forearm_l")
        return
    assert model.n_coordinates == 34
    assert model.plant.num_positions() == 38  # 34 coordinates + 4 coupled joints
    assert model.coupling_matrix.shape == (38, 34)
    assert len(model.scale_group_names) == 6
    assert model.n_markers == 35  # 28 of the reference study, 2 joint centres, 5 on the thorax


def test_positions_equal_drake_on_the_scaled_model(model):
    plant = model.plant
    for seed in range(3):
        q, scales, offsets = random_state(model, seed)
        kin = model.marker_kinematics(q, scales, offsets)
        for f in range(len(q)):
            context = model.create_context(q[f], scales, offsets)
            for m, frame in enumerate(model.marker_frames):
                p = plant.CalcPointsPositions(context, frame, np.zeros((3, 1)), plant.world_frame())
                np.testing.assert_allclose(kin.positions[f, m], p.ravel(), atol=1e-12)


def test_coordinate_jacobian_equals_drake_kqdot_through_the_coupling(model):
    plant = model.plant
    q, scales, offsets = random_state(model, 7, n=2)
    kin = model.marker_kinematics(q, scales, offsets)
    for f in range(len(q)):
        context = model.create_context(q[f], scales, offsets)
        for m, frame in enumerate(model.marker_frames):
            J = plant.CalcJacobianTranslationalVelocity(
                context, JacobianWrtVariable.kQDot, frame, np.zeros(3), plant.world_frame(),
                plant.world_frame())
            np.testing.assert_allclose(kin.d_coordinates[f, m], J @ model.coupling_matrix,
                                       atol=1e-12)


def central_difference(fun, x, h=1e-6):
    x = np.asarray(x, float)
    columns = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        columns.append((fun(x + e.reshape(x.shape)) - fun(x - e.reshape(x.shape))) / (2 * h))
    return np.stack(columns, axis=-1)


def relative_error(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("seed", [0, 1])
def test_jacobians_match_central_differences(model, seed):
    q, scales, offsets = random_state(model, seed)
    kin = model.marker_kinematics(q, scales, offsets)

    def positions(q_, s_, d_):
        return model.marker_kinematics(q_, s_, d_, with_jacobians=False).positions

    d_q = np.stack([central_difference(lambda x: positions(x[None], scales, offsets)[0], q[f])
                    for f in range(len(q))])
    d_s = central_difference(lambda s: positions(q, s, offsets), scales)
    d_d = central_difference(lambda d: positions(q, scales, d), offsets)  # (F, M, 3, M*3)
    assert relative_error(kin.d_coordinates, d_q) < 1e-6
    assert relative_error(kin.d_scales, d_s) < 1e-6
    assert relative_error(kin.d_offsets_dense(), d_d) < 1e-6
    assert np.abs(kin.d_offsets_dense() - d_d).max() < 1e-8  # zeros really are zeros


def test_coordinate_support_is_the_jacobians_sparsity(model):
    q, scales, offsets = random_state(model, 6)
    moves = (np.abs(model.marker_kinematics(q, scales, offsets).d_coordinates) > 0).any(axis=(0, 2))
    np.testing.assert_array_equal(model.coordinate_support(), moves)
    if model.side == "both":  # a side's markers never move with the other arm
        support = model.coordinate_support([model.marker_name("left", "index_tip")])[0]
        assert not support[[i for i, s in enumerate(model.coordinate_sides) if s == "right"]].any()


def test_scale_support_is_the_scale_jacobians_sparsity(model):
    q, scales, offsets = random_state(model, 6)
    moves = (np.abs(model.marker_kinematics(q, scales, offsets).d_scales) > 0).any(axis=(0, 2))
    np.testing.assert_array_equal(model.scale_support(), moves)
    assert 0 < moves.sum() < moves.size  # (markers see some scale groups, not all)
    subset = [model.marker_name(model.sides[-1], n) for n in ("index_tip", "sternum")]
    np.testing.assert_array_equal(model.scale_support(subset), moves[model.marker_index(subset)])


def test_marker_subset_matches_full_evaluation(model):
    q, scales, offsets = random_state(model, 3)
    full = model.marker_kinematics(q, scales, offsets)
    subset = [model.marker_name(model.sides[-1], n) for n in ("index_tip", "sternum", "thumb_cmc")]
    part = model.marker_kinematics(q, scales, offsets, markers=subset)
    idx = model.marker_index(subset)
    assert part.marker_names == tuple(subset)
    np.testing.assert_array_equal(part.positions, full.positions[:, idx])
    np.testing.assert_allclose(part.d_coordinates, full.d_coordinates[:, idx], atol=1e-15)
    np.testing.assert_allclose(part.d_scales, full.d_scales[:, idx], atol=1e-15)
    np.testing.assert_allclose(part.d_offsets, full.d_offsets[:, idx], atol=1e-15)


def test_jacobians_made_in_a_workspace_equal_fresh_ones(model):
    """Grouped Jacobians made in an earlier call's arrays (zeroed, overwritten) equal fresh ones."""
    support = model.coordinate_support()
    rows = np.arange(model.n_markers)
    groups = [(rows[k::2], np.flatnonzero(support[k::2].any(axis=0))) for k in (0, 1)]
    workspace = {}
    for seed in (4, 5):  # (the second call overwrites the first's arrays)
        q, scales, offsets = random_state(model, seed)
        fresh = model.marker_kinematics(q, scales, offsets, jacobian_groups=groups)
        kept = model.marker_kinematics(q, scales, offsets, jacobian_groups=groups, workspace=workspace)
        for a, b in zip(kept.d_coordinates + (kept.d_scales, kept.d_offsets),
                        fresh.d_coordinates + (fresh.d_scales, fresh.d_offsets)):
            np.testing.assert_array_equal(a, b)
    assert kept.d_scales is workspace["d_s"] and kept.d_coordinates[1] is workspace[("d_q", 1)]


def test_coupling_round_trip_and_values(right_model):
    model = right_model
    q, _, _ = random_state(model, 4)
    positions = model.plant_positions_from_coordinates(q)
    np.testing.assert_allclose(model.coordinates_from_plant_positions(positions), q, atol=1e-14)
    plant = model.plant
    i = model.coordinate_index("shoulder_elv")
    for joint, coefficient in [("sc_elevation", 0.25), ("ac_upward_rotation", 0.25),
                               ("shoulder_elv", 1.0)]:
        start = plant.GetJointByName(joint).position_start()
        np.testing.assert_allclose(positions[:, start], coefficient * q[:, i])
    start = plant.GetJointByName("cmc5_flex").position_start()
    np.testing.assert_allclose(positions[:, start], 0.22 * q[:, model.coordinate_index("mcp5_flex")])
    broken = positions.copy()
    broken[:, start] += 0.1
    with pytest.raises(ValueError, match="coupled joints disagree"):
        model.coordinates_from_plant_positions(broken)


def test_left_arm_is_the_mirror_image(right_model, left_model):
    """Same coordinates (thorax at the origin, unrotated) give reflected markers: same anatomy."""
    q, scales, offsets = random_state(right_model, 5)
    q[:, :6] = 0.0
    mirror = np.diag([1.0, -1.0, 1.0])
    right = right_model.marker_kinematics(q, scales, offsets).positions
    left = left_model.marker_kinematics(q, scales, offsets @ mirror).positions
    np.testing.assert_allclose(left, right @ mirror, atol=1e-12)


def test_both_arms_move_as_the_one_arm_models(right_model, left_model, both_model):
    """Each side of the two-arm model is the one-arm model of that side: same coordinates, scales
    and offsets give the same markers (thorax markers included); the sides are independent."""
    q2, _, _ = random_state(both_model, 8)
    rng = np.random.default_rng(9)
    scales2 = rng.uniform(0.9, 1.1, both_model.n_scale_groups)
    offsets2 = rng.normal(scale=0.005, size=(both_model.n_markers, 3))
    positions2 = both_model.marker_kinematics(q2, scales2, offsets2).positions
    for one in (right_model, left_model):
        side = one.side
        q = q2[:, [both_model.coordinate_index(both_model.coordinate_name(side, n))
                   for n in one.coordinate_names]]
        scales = scales2[[both_model.scale_group_names.index(both_model.scale_group_name(side, g))
                          for g in one.scale_group_names]]
        common = [n for n in one.marker_names if n not in ("shoulder_other", "hip_other")]
        index2 = both_model.marker_index([both_model.marker_name(side, n) for n in common])
        offsets = one.default_offsets()
        offsets[one.marker_index(common)] = offsets2[index2]
        positions = one.marker_kinematics(q, scales, offsets, markers=common).positions
        np.testing.assert_allclose(positions2[:, index2], positions, atol=1e-12)
    # the right arm's coordinates move no left-side marker
    J = both_model.marker_kinematics(q2, scales2, offsets2).d_coordinates
    right_columns = [i for i, s in enumerate(both_model.coordinate_sides) if s == "right"]
    left_markers = [i for i, s in enumerate(both_model.marker_sides) if s == "left"]
    assert np.abs(J[:, left_markers][..., right_columns]).max() == 0.0


def test_the_two_arm_model_names_sides_and_shares_hand_scales(both_model):
    m = both_model
    assert m.sides == ("right", "left") and m.side == "both"
    assert m.coordinate_name("left", "elbow_flexion") == "elbow_flexion_l"
    assert m.coordinate_name("left", "thorax_rz") == "thorax_rz"  # shared
    assert m.marker_name("right", "hip") == "hip_r" and m.marker_name("left", "neck") == "neck"
    assert m.scale_group_name("left", "hand") == m.scale_group_name("right", "hand") == "hand"
    assert m.side_groups("left", ["arm", "wrist"]) == ("arm_l", "wrist_l")
    for side in m.sides:  # limits are the one-arm model's, mirrored (same values)
        i = m.coordinate_index(m.coordinate_name(side, "pro_sup"))
        assert np.degrees([m.lower_limits[i], m.upper_limits[i]]).round().tolist() == [-90, 90]
    separate = load_model("both", shared_scale_groups=())
    assert {"hand_r", "hand_l", "fingers_r", "fingers_l"} <= set(separate.scale_group_names)
    with pytest.raises(ValueError, match="no marker 'hip_other' on the left side"):
        m.marker_name("left", "hip_other")
    with pytest.raises(ValueError, match="only the two-arm model"):
        load_model("right", shared_scale_groups=())


def test_anatomical_signs(right_model):
    """Spot checks of the sign conventions written in the parameter table."""
    model = right_model

    def marker(name, **degrees):
        q = model.neutral_coordinates()
        for k, v in degrees.items():
            q[model.coordinate_index(k)] = np.radians(v)
        return model.marker_kinematics(q, with_jacobians=False).positions[0, model.marker_index(name)]

    rest = marker("wrist")
    assert marker("wrist", elbow_flexion=90)[0] > rest[0] + 0.2  # flexion brings the hand forward
    assert marker("wrist", shoulder_elv=60)[1] < rest[1] - 0.2  # right arm abducts to the right (-y)
    assert marker("wrist", elv_angle=90, shoulder_elv=60)[0] > rest[0] + 0.2  # forward flexion
    tip = marker("index_tip")
    assert marker("index_tip", mcp2_flex=90)[1] > tip[1] + 0.05  # flexion toward the palm (+y)
    # supination turns the palm (+y at neutral) forward: the thumb side moves laterally (-y)
    assert marker("thumb_tip", pro_sup=80)[1] < marker("thumb_tip")[1] - 0.03


def test_bad_shapes_are_clear_errors(right_model):
    with pytest.raises(ValueError, match=r"q: expected shape \(n_frames, 34\) or \(34,\), got \(5, 33\)"):
        right_model.marker_kinematics(np.zeros((5, 33)))
    with pytest.raises(ValueError, match=r"scales: expected shape \(6,\)"):
        right_model.marker_kinematics(np.zeros(34), np.ones(5))
    with pytest.raises(ValueError, match=r"offsets: expected shape \(35, 3\)"):
        right_model.marker_kinematics(np.zeros(34), np.ones(6), np.zeros((28, 3)))
    with pytest.raises(ValueError, match="unknown marker 'pinky_tip'"):
        right_model.marker_kinematics(np.zeros(34), markers=["pinky_tip"])


def test_the_model_says_what_its_coordinates_are(model):
    """Groups, translations and the floating base come from the table and agree with Drake's
    RpyFloatingJoint (roll, pitch, yaw, then x, y, z positions)."""
    joint = model.plant.GetJointByName(model.floating_joint_name)
    assert joint.type_name() == "rpy_floating"
    start = joint.position_start()
    own = model.coordinate_position_index
    np.testing.assert_array_equal(own[model.base_rotation_index], start + np.arange(3))
    np.testing.assert_array_equal(own[model.base_translation_index], start + 3 + np.arange(3))
    assert np.flatnonzero(model.is_translation).tolist() == sorted(model.base_translation_index.tolist())
    assert model.coordinate_units.count("m") == 3
    assert sum(len(v) for v in model.coordinate_groups.values()) == model.n_coordinates
    assert model.coordinates_in(model.base_group).tolist() == sorted(
        np.r_[model.base_rotation_index, model.base_translation_index].tolist())
    digits = model.coordinates_in(*model.digit_groups)
    assert [model.coordinate_base_names[i] for i in digits[:2]] == ["cmc1_flex", "cmc1_abd"]
    assert len(digits) == 21 * len(model.sides)
    with pytest.raises(ValueError, match=r"unknown coordinate group\(s\) \['toes'\]"):
        model.coordinates_in("toes")


def test_display_units_convert_rotations_only(right_model):
    q = np.tile(right_model.neutral_coordinates(), (2, 1))
    q[:, right_model.base_translation_index] = 0.25
    q[:, right_model.coordinate_index("pro_sup")] = np.pi / 4
    shown = right_model.to_display_units(q)
    assert (shown[:, right_model.base_translation_index] == 0.25).all()
    assert shown[0, right_model.coordinate_index("pro_sup")] == pytest.approx(45.0)
    assert q[0, right_model.coordinate_index("pro_sup")] == pytest.approx(np.pi / 4)  # input untouched
