"""Segment entry into spheres, cylinders and boxes against dense sampling along the segment."""

import numpy as np
import pytest

from drakehand.synthetic.shapes import Box, Cylinder, Sphere, segment_entry_world


def inside(shape, P):
    if isinstance(shape, Sphere):
        return np.linalg.norm(P, axis=-1) <= shape.radius
    if isinstance(shape, Cylinder):
        return (np.hypot(P[..., 0], P[..., 1]) <= shape.radius) & (np.abs(P[..., 2]) <= shape.height / 2)
    return np.all(np.abs(P) <= np.array(shape.half_extents), axis=-1)


@pytest.mark.parametrize("shape", [Sphere(0.3), Cylinder(0.2, 0.5), Cylinder(0.3, 0.05),
                                   Box((0.1, 0.2, 0.3))])
def test_entry_matches_dense_sampling(shape):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(400, 3))
    b = rng.normal(size=(400, 3)) * 0.5
    a[:20, :2] = 0.05  # some segments parallel to the cylinder axis / box faces
    b[:20, :2] = 0.05
    t = shape.segment_entry(a, b)
    s = np.linspace(0, 1, 8001)
    hits = inside(shape, a[:, None] + s[None, :, None] * (b - a)[:, None])
    sampled = np.where(hits.any(1), s[np.argmax(hits, 1)], np.inf)
    finite = np.isfinite(sampled)
    assert np.array_equal(np.isfinite(t), finite)
    np.testing.assert_allclose(t[finite], sampled[finite], atol=2e-4)
    assert 0.05 < finite.mean() < 0.95  # the test exercises both hits and misses


def test_posed_shape_and_start_inside():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    p = np.array([1.0, 2.0, 3.0])
    box = Box((0.5, 0.1, 0.1))  # long along its x, which is world y after R
    t = segment_entry_world(box, R, p, np.array([1.0, 0.0, 3.0]), np.array([1.0, 4.0, 3.0]))
    assert t == pytest.approx((2.0 - 0.5) / 4.0)
    assert Sphere(1.0).segment_entry(np.zeros(3), np.array([5.0, 0, 0])) == 0.0
