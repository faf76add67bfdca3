"""One arm hides the other's markers where its own geometry lies between camera and marker."""

import numpy as np

from drakehand.camera import Camera, CameraRig
from drakehand.synthetic.arm_occlusion import arm_occlusion_mask
from drakehand.synthetic.shapes import Capsule, Ellipsoid


def camera_at(center, name):
    return Camera(name=name, K=np.array([[1000.0, 0, 500], [0, 1000, 500], [0, 0, 1]]),
                  distortion=np.zeros(5), R_CW=np.eye(3), p_CW=-np.asarray(center, float),
                  image_size=(1000, 1000))


def test_capsule_and_ellipsoid_entries_are_the_hand_computed_ones():
    capsule = Capsule(radius=0.1, length=1.0)  # axis z from -0.5 to 0.5, caps to +-0.6
    a, b = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, -2.0], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(capsule.segment_entry(a, b), [(2.0 - 0.6) / 4.0, (1.0 - 0.1) / 2.0])
    assert capsule.segment_entry(np.array([0.2, 0.0, 2.0]), np.array([0.2, 0.0, -2.0])) == np.inf
    ellipsoid = Ellipsoid((0.5, 0.1, 0.2))
    np.testing.assert_allclose(ellipsoid.segment_entry(np.array([2.0, 0, 0]), np.array([-2.0, 0, 0])),
                               (2.0 - 0.5) / 4.0)


def test_the_left_hand_hides_a_right_marker_behind_it(both_model):
    m = both_model
    q = m.neutral_coordinates()[None]
    scales = m.default_scales()
    names = ["wrist_r", "wrist_l"]
    markers = m.marker_kinematics(q, scales, markers=names, with_jacobians=False).positions
    R, p = m.body_poses(q, scales, ["hand_l"])
    palm_l = p[0, 0] + R[0, 0] @ np.array([0.004, 0.002, -0.052])  # the hand's ellipsoid centre
    behind = palm_l + 1.0 * (palm_l - markers[0, 0]) / np.linalg.norm(palm_l - markers[0, 0])
    above = markers[0, 0] + np.array([0.0, 0.0, 1.0])
    rig = CameraRig((camera_at(behind, "behind_left_hand"), camera_at(above, "above")))
    hidden = arm_occlusion_mask(m, rig, q, scales, markers, names)
    assert hidden[:, 0, 0].tolist() == [True, False]  # wrist_r: hidden only through the left hand
    assert not hidden[:, 0, 1].any()  # a hand never hides its own markers here


def test_one_arm_has_no_other_arm(right_model):
    q = right_model.neutral_coordinates()[None]
    markers = right_model.marker_kinematics(q, with_jacobians=False).positions
    rig = CameraRig((camera_at([0, 0, 3.0], "c"),))
    assert not arm_occlusion_mask(right_model, rig, q, right_model.default_scales(), markers,
                                  list(right_model.marker_names)).any()
