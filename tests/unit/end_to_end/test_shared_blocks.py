"""H_vy by coordinate blocks against the dense array it stands for."""

import numpy as np

from drakehand.end_to_end.shared_blocks import SharedBlocks, local_index, paired_runs


def random_blocks(rng, n=5):
    """Three blocks over 7 coordinates and 9 shared parameters, each on some of them."""
    layout = [(np.array([0, 1]), np.arange(9)), (np.array([2, 3, 5]), np.array([0, 1, 4, 5, 6])),
              (np.array([4, 6]), np.array([0, 1, 7, 8]))]
    blocks = SharedBlocks.zeros(n, layout, 9)
    for r in blocks.rows:
        r[...] = rng.normal(size=r.shape)
    return blocks


def test_products_and_copies_are_the_dense_arrays():
    rng = np.random.default_rng(1)
    blocks = random_blocks(rng)
    dense = blocks.dense()
    assert dense.shape == (5, 7, 9)
    assert dense[:, 2, 2] .tolist() == [0.0] * 5 and dense[:, 4, 4].tolist() == [0.0] * 5  # outside the blocks
    y, d = rng.normal(size=9), rng.normal(size=(5, 7))
    np.testing.assert_allclose(blocks.matvec(y), dense @ y, rtol=1e-13)
    np.testing.assert_allclose(blocks.rmatvec(d), np.einsum("nqm,nq->m", dense, d), rtol=1e-13)
    for cols, shared in [(np.array([2, 3, 5]), np.array([0, 4, 6])),  # within one block
                         (np.array([1, 2, 4, 6]), np.array([0, 3, 5, 8])),  # across blocks (zeros between)
                         (np.array([4]), np.array([2, 3]))]:  # nothing held
        out = np.full((5, len(cols), len(shared)), np.nan)
        blocks.copy_into(out, cols, shared)
        np.testing.assert_array_equal(out, dense[:, cols[:, None], shared])
        np.testing.assert_array_equal(blocks.take(cols, shared), dense[:, cols[:, None], shared])


def test_index_helpers():
    assert local_index(np.array([2, 5, 6, 9]), np.array([5, 9, 3, 2, 10])).tolist() == [1, 3, -1, 0, -1]
    runs = paired_runs(np.array([0, 1, 2, 4, 5]), np.array([3, 4, 6, 7, 8]))
    assert runs == [(slice(0, 2), slice(3, 5)), (slice(2, 3), slice(6, 7)), (slice(4, 6), slice(7, 9))]


def test_the_blocks_are_views_of_one_buffer_where_row_starts_says():
    blocks = random_blocks(np.random.default_rng(2))
    coordinates = np.array([6, 0, 3, 5])
    row_start, frame_stride, block = blocks.row_starts(coordinates)
    assert block.tolist() == [2, 0, 1, 1]
    for f in range(5):
        for c, start, stride, i in zip(coordinates, row_start, frame_stride, block):
            row = list(blocks.columns[i]).index(c)
            width = len(blocks.shared[i])
            np.testing.assert_array_equal(blocks.buffer[start + f * stride:start + f * stride + width],
                                          blocks.rows[i][f, row])
    assert blocks.shared_columns(np.array([0, 4, 8])).tolist() == [[0, 4, 8], [0, 2, -1], [0, -1, 3]]
    blocks.fill(0.0)
    assert not any(r.any() for r in blocks.rows)
