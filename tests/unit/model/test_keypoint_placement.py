"""Where keypoints sit around the model's markers: the fingertips' directions against Drake's
kinematics, the covariances by hand, and the synthetic participants' offsets against them."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.model.keypoint_placement import chain_end_markers, offset_covariances, offset_square_roots


@pytest.mark.parametrize("name", ["right_model", "left_model", "both_model"])
def test_the_fingertips_move_across_their_axis_as_drake_says(name, request):
    """The direction a fingertip marker moves when its DIP / IP turns, from the plant's Jacobian
    at a random pose rotated into the marker's body, is the table's ``across``; ``along`` points
    from that joint to the marker."""
    model = request.getfixturevalue(name)
    tips = chain_end_markers(model.table)
    assert sorted(model.marker_names[i] for i in tips) == sorted(n for n in model.marker_names if "_tip" in n)
    rng = np.random.default_rng(0)
    q = model.lower_limits + rng.uniform(0.3, 0.7, model.n_coordinates) * (model.upper_limits - model.lower_limits)
    names = [model.marker_names[i] for i in tips]
    kin = model.marker_kinematics(q[None], np.ones(model.n_scale_groups), None, markers=names)
    by_body = {s.name: s.joints[-1] for s in model.table.segments if s.joints}
    for k, (i, (along, across)) in enumerate(tips.items()):
        marker = model.table.markers[i]
        dip = model.coordinate_names.index(by_body[marker.body])
        R_WB = kin.d_offsets[0, k]
        moved = R_WB.T @ kin.d_coordinates[0, k, :, dip]
        assert np.linalg.norm(moved) == pytest.approx(np.linalg.norm(marker.position), rel=1e-6)
        np.testing.assert_allclose(moved / np.linalg.norm(moved), across, atol=1e-9)
        np.testing.assert_allclose(along, np.asarray(marker.position) / np.linalg.norm(marker.position))
        assert abs(along @ across) < 1e-12


def test_the_covariances_are_round_except_across_a_fingertip(right_model):
    table = right_model.table
    C = offset_covariances(table, 0.003, 0.001)
    S = offset_square_roots(table, 0.003, 0.001)
    np.testing.assert_allclose(S @ S, C, atol=1e-15)
    tips = chain_end_markers(table)
    for i in range(len(table.markers)):
        if i in tips:
            along, across = tips[i]
            assert along @ C[i] @ along == pytest.approx(0.003**2)
            assert across @ C[i] @ across == pytest.approx(0.001**2)
            assert np.linalg.det(C[i]) == pytest.approx(0.003**2 * 0.001**4)
        else:
            np.testing.assert_allclose(C[i], 0.003**2 * np.eye(3))
    with pytest.raises(ValueError, match="tip_across_spread_m"):
        offset_covariances(table, 0.003, -1.0)


def test_synthetic_participants_spread_their_fingertips_as_declared(right_model):
    """Over many participants, a fingertip's offset varies by 1 mm across its axis and 3 mm along
    it; the other markers by 3 mm in every component (clipped at 3 sd: sd about 0.986 of it)."""
    tips = chain_end_markers(right_model.table)
    offsets = np.array([syn.make_participant(right_model, "P", seed=s).offsets for s in range(400)])
    for i, (along, across) in tips.items():
        assert np.std(offsets[:, i] @ across) == pytest.approx(0.001, rel=0.12)
        assert np.std(offsets[:, i] @ along) == pytest.approx(0.003, rel=0.12)
    others = [i for i in range(right_model.n_markers) if i not in tips]
    assert np.std(offsets[:, others]) == pytest.approx(0.003 * 0.986, rel=0.03)
