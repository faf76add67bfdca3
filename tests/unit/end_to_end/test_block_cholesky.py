"""The compiled block tri-diagonal Cholesky of the LM step (and the covariance's selected inverse) against numpy
on the dense matrix."""

import numpy as np
import pytest

from drakehand.end_to_end import block_tridiagonal as bt
from drakehand.end_to_end.step_system import decoupling


def block_tridiagonal(rng, N, b):
    """A random SPD block tri-diagonal matrix: its dense form and its blocks D (N, b, b), E (N, b, b)
    (E[i] couples block i with i - 1, Fortran-ordered as the factorisation takes it)."""
    n = N * b
    A = np.zeros((n, n))
    for i in range(N):
        A[i * b:(i + 1) * b, i * b:(i + 1) * b] = rng.normal(size=(b, b))
        if i:
            A[i * b:(i + 1) * b, (i - 1) * b:i * b] = rng.normal(size=(b, b))
    K = A @ A.T + 0.1 * np.eye(n)  # (A block lower bi-diagonal: K block tri-diagonal, SPD)
    D = np.stack([K[i * b:(i + 1) * b, i * b:(i + 1) * b] for i in range(N)])
    E_t = np.zeros((N, b, b))
    for i in range(1, N):
        E_t[i] = K[i * b:(i + 1) * b, (i - 1) * b:i * b].T
    return K, D, E_t.transpose(0, 2, 1)


@pytest.mark.parametrize("N, b, k", [(1, 3, 1), (6, 4, 3), (9, 7, 1), (5, 5, 0)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_factor_and_both_substitutions_match_the_dense_ones(N, b, k, dtype):
    rng = np.random.default_rng(N * b + k)
    K, D, E = block_tridiagonal(rng, N, b)
    D, E = D.astype(dtype), np.ascontiguousarray(E.transpose(0, 2, 1).astype(dtype)).transpose(0, 2, 1)
    B = rng.normal(size=(N, b, k))
    L, C, Y = bt.factor_and_forward(D, E, B.astype(dtype))
    assert L.dtype == C.dtype == Y.dtype == dtype
    tolerance = 1e-10 if dtype == np.float64 else 1e-3
    L_dense = np.linalg.cholesky(K)
    for i in range(N):
        np.testing.assert_allclose(L[i], L_dense[i * b:(i + 1) * b, i * b:(i + 1) * b], atol=tolerance)
        if i:
            np.testing.assert_allclose(C[i], L_dense[i * b:(i + 1) * b, (i - 1) * b:i * b], atol=tolerance)
    assert np.all(np.triu(L[0], 1) == 0)
    np.testing.assert_allclose(Y.reshape(N * b, k), np.linalg.solve(L_dense, B.reshape(N * b, k)), atol=10 * tolerance)
    X = bt.backward(L, C, Y)
    np.testing.assert_allclose(X.reshape(N * b, k), np.linalg.solve(K, B.reshape(N * b, k)), atol=100 * tolerance)
    np.testing.assert_allclose(bt.forward(L, C, B), Y, atol=1e-12 if dtype == np.float64 else 1e-5)


@pytest.mark.parametrize("chunk", [1, 3, 4, 9, 20])
def test_the_substitutions_in_chunks_are_the_whole_ones(chunk):
    rng = np.random.default_rng(chunk)
    N, b, k = 9, 4, 5
    K, D, E = block_tridiagonal(rng, N, b)
    B = rng.normal(size=(N, b, k))
    L, C, Y = bt.factor_and_forward(D, E, B)
    Y_before = Y.copy()
    parts = list(bt.backward_in_chunks(L, C, Y, chunk))
    assert [hi for _, hi, _ in parts] == list(range(N, 0, -chunk)) and parts[-1][0] == 0
    X = np.concatenate([x for _, _, x in reversed(parts)])
    np.testing.assert_allclose(X.reshape(N * b, k), np.linalg.solve(K, B.reshape(N * b, k)), atol=1e-9)
    np.testing.assert_array_equal(Y, Y_before)  # (only read)
    # the forward substitution in chunks, each chunk's B made when asked for
    made = [part.copy() for _, _, part in bt.forward_in_chunks(L, C, lambda lo, hi: B[lo:hi].copy(), chunk)]
    np.testing.assert_allclose(np.concatenate(made), Y, atol=1e-12)


def test_the_selected_inverse_is_the_dense_inverses_diagonal_blocks():
    rng = np.random.default_rng(11)
    N, b = 6, 4
    K, D, E = block_tridiagonal(rng, N, b)
    L, C, _ = bt.factor_and_forward(D, E, np.zeros((N, b, 1)))
    Z, inverse = bt.selected_inverse_diagonal(L, C), np.linalg.inv(K)
    for i in range(N):
        np.testing.assert_allclose(Z[i], inverse[i * b:(i + 1) * b, i * b:(i + 1) * b], rtol=1e-9, atol=1e-12)


def test_a_block_that_is_not_positive_definite_is_named():
    rng = np.random.default_rng(0)
    _, D, E = block_tridiagonal(rng, 4, 3)
    D[2] -= 100.0 * np.eye(3)
    with pytest.raises(np.linalg.LinAlgError, match="block 2: matrix not positive definite"):
        bt.factor_and_forward(D, E, np.zeros((4, 3, 1)))


@pytest.mark.parametrize("n", [5, 19])
def test_the_decoupling_solves_match_numpy_including_a_frame_that_is_not_positive_definite(n):
    rng = np.random.default_rng(3)
    n_q = 7
    J = rng.normal(size=(n, 9, n_q))
    H0 = J.transpose(0, 2, 1) @ J
    smooth, lam = rng.random((n, n_q)), 0.1 + rng.random((n, n_q))
    free = rng.random((n, n_q)) > 0.2
    cols, seen = np.array([1, 3, 4, 6]), np.array([0, 2])
    lam[3] -= 50.0  # (frame 3: not positive definite, solved by LU)
    fl, ft = free[:, cols], free[:, seen]
    G_ll = H0[:, cols][:, :, cols] * fl[:, :, None] * fl[:, None, :]
    G_ll += np.stack([np.diag(d) for d in (lam[:, cols] - smooth[:, cols]) * fl + ~fl])
    G_lt = H0[:, cols][:, :, seen] * fl[:, :, None] * ft[:, None, :]
    M, GtM = decoupling(H0, smooth, lam, free, cols, seen)
    expected = np.linalg.solve(G_ll, G_lt)
    np.testing.assert_allclose(M, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(GtM, G_lt.transpose(0, 2, 1) @ expected, rtol=1e-10, atol=1e-12)
