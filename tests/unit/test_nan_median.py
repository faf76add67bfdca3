import warnings

import numpy as np
import pytest

from drakehand.nan_median import nanmedian


def numpys(a, axis):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (numpy warns on a slice without numbers)
        return np.nanmedian(a, axis=axis)


@pytest.mark.parametrize("frames", [9, 10])  # odd and even counts of numbers per slice
@pytest.mark.parametrize("axis", [0, 1, -1])
def test_nanmedian_is_numpys_bit_for_bit(frames, axis):
    rng = np.random.default_rng(frames)
    a = rng.normal(size=(frames, 5, 4))
    a[rng.random(a.shape) < 0.3] = np.nan
    a[:, 1] = np.nan  # slices without numbers
    a[1:, 2, 3] = np.nan  # one number
    a[:, 3, 0] = 7.0  # ties
    a[0, 0, :2] = [np.inf, -np.inf]
    np.testing.assert_array_equal(nanmedian(a, axis), numpys(a, axis))


def test_nanmedian_along_a_long_axis_is_numpys():  # (numpy's other path: axes of 600 or more)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 701))
    a[rng.random(a.shape) < 0.2] = np.nan
    np.testing.assert_array_equal(nanmedian(a, 1), numpys(a, 1))


def test_nanmedian_of_a_slice_without_numbers_is_nan_without_a_warning():
    a = np.array([[np.nan, np.nan], [1.0, 4.0], [2.0, np.nan]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = nanmedian(a, 1)
    np.testing.assert_array_equal(out, [np.nan, 2.5, 2.0])
