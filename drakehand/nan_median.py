"""The median along an axis ignoring NaN, by one sort.

``np.nanmedian`` takes a masked-array path for axes shorter than 600 that is several times slower
on the small axes drakehand reduces (a camera-frame's keypoints, a window of frames, a keypoint's
errors): this gives the same numbers by one ``np.sort`` (NaN sorts last) and the mean of the one
or two middle values, and NaN without a warning where a slice has no number.
"""

from __future__ import annotations

import numpy as np


def nanmedian(a: np.ndarray, axis: int) -> np.ndarray:
    """``np.nanmedian(a, axis=axis)``: the median of each slice's numbers (NaN where none)."""
    a = np.asarray(a, float)
    s = np.sort(a, axis=axis)
    n = np.expand_dims(np.count_nonzero(~np.isnan(a), axis=axis), axis)
    low = np.take_along_axis(s, np.maximum((n - 1) // 2, 0), axis=axis)
    high = np.take_along_axis(s, np.maximum(n // 2, 0), axis=axis)
    return np.squeeze(np.where(n > 0, (low + high) / 2, np.nan), axis=axis)
