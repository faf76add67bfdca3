"""Symmetric positive definite block tri-diagonal systems T = L L^T: the trajectory part of the
structured LM's step (:mod:`~drakehand.end_to_end.step_system`) and of the Laplace covariance.

A banded variable Hessian (per recording: blocks H(v_i, v_{i+d}), d = 0..bandwidth) is grouped into
``bandwidth`` variables per block, which makes it block tri-diagonal: diagonal blocks D_i, sub-diagonal
E_i. Its factor L is block lower bi-diagonal (diagonal blocks L_i, sub-diagonal C_i). The recursion
is level-3 BLAS / LAPACK throughout (trsm, syrk, potrf), looped in compiled code
(``_block_cholesky``), in double or float32. Every (b, b) block is stored as a C-ordered
(N, b, b) array's slice read column-major (:func:`column_major_blocks`).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dtrtrs

from drakehand.end_to_end import _block_cholesky
from drakehand.workspace import scratch


def grouped_blocks(Hb: list, free: np.ndarray, diagonal: np.ndarray, workspace: tuple | None = None,
                    diagonal_off_bands: bool = False, dtype=np.float64):
    """Block tri-diagonal form of the banded variable Hessian with groups of ``bandwidth``
    variables, ``diagonal`` (n, n_q) added to its diagonal (the damping): D (N, b, b), E (N, b, b)
    (E[k] couples group k with k - 1; each E[k] Fortran-ordered, as the factorisation reads it)
    and the padded length; padding variables are held (identity). ``workspace``: (dict, key) of
    :func:`drakehand.workspace.scratch` for D and E. ``diagonal_off_bands``: the bands d >= 1 are
    diagonal blocks (per-frame coordinates coupled only by the smoothness): only their diagonals
    are read. ``dtype``: D's and E's (float32 for a factorisation in single precision)."""
    bw = len(Hb) - 1
    n, n_q = Hb[0].shape[:2]
    size = bw
    npad = padded_length(n, size)
    N = npad // size
    b = size * n_q
    store, key = (None, None) if workspace is None else workspace
    # (the factor's blocks L_i and C_i are made in D's and E's places)
    D = scratch(store, (key, "D"), (N, b, b), zero=True, dtype=dtype)
    E_t = scratch(store, (key, "E"), (N, b, b), zero=True, dtype=dtype)  # E_t[k] = E[k]^T
    D_blocks = D.reshape(N, size, n_q, size, n_q)  # [k, a, :, c, :]: variables k*size + a, k*size + c
    E_t_blocks = E_t.reshape(N, size, n_q, size, n_q)
    at = np.arange(n_q)

    def place(blocks, k, a, c, rows, d):  # blocks[k, a, :, c, :] = rows (only the diagonal of d >= 1 ones)
        if d and diagonal_off_bands:
            blocks[k, a, at, c, at] = np.einsum("nii->ni", rows)
        else:
            blocks[k, a, :, c, :] = rows

    for a in range(size):
        for c in range(size):
            d = c - a
            if d >= 0:  # rows k*size + a of band d (fewer than N at the end: padding stays zero)
                rows = Hb[d][a::size]
                place(D_blocks, slice(0, len(rows)), a, c, rows, d)
            else:
                rows = Hb[-d][c::size]
                place(D_blocks, slice(0, len(rows)), a, c, rows.transpose(0, 2, 1), -d)
            d = size + a - c  # E[k] row k*size + a, column (k-1)*size + c: band d at row (k-1)*size + c
            if d <= bw:
                rows = Hb[d][c::size][:N - 1]
                place(E_t_blocks, slice(1, 1 + len(rows)), c, a, rows, d)
    padded = np.zeros((npad, n_q))
    padded[:n] = diagonal
    D[:, np.arange(b), np.arange(b)] += padded.reshape(N, b)
    E = E_t.transpose(0, 2, 1)
    fr = np.zeros((npad, n_q), bool)
    fr[:n] = free
    fixed = ~fr.reshape(N, b)
    if fixed.any():  # held variables' rows and columns zeroed (usually few), a unit diagonal
        D[fixed] = 0.0
        D.transpose(0, 2, 1)[fixed] = 0.0
        D[:, np.arange(b), np.arange(b)] += fixed
        E[fixed] = 0.0
        E[1:].transpose(0, 2, 1)[fixed[:-1]] = 0.0
    return D, E, npad


def padded_length(n: int, group: int) -> int:
    """n variables padded to whole groups of ``group`` (the grouped blocks' length)."""
    return -(-n // group) * group


def factor(D: np.ndarray, E: np.ndarray):
    """(L, C) of :func:`factor_and_forward` without a right-hand side (D and E overwritten)."""
    D_memory, E_memory = column_major_blocks(D.transpose(0, 2, 1)), column_major_blocks(E)
    failed, info = _block_cholesky.factor(D_memory, E_memory)
    if failed >= 0:
        raise np.linalg.LinAlgError(f"block {failed}: matrix not positive definite (potrf info {info})")
    return D_memory.transpose(0, 2, 1), E_memory.transpose(0, 2, 1)


def factor_and_forward(D: np.ndarray, E: np.ndarray, B: np.ndarray, overwrite: bool = False):
    """Factor the SPD block tri-diagonal T = L L^T and forward-substitute Y = L^{-1} B (N, b, k).
    Returns (L, C, Y), L and C (N, b, b) (C_0 unused), in D's precision (double, or float32 with E
    and B float32 too).

    D (N, b, b) C-ordered and E (N, b, b), each E[i] Fortran-ordered (``E.transpose(0, 2, 1)``
    C-ordered, as :func:`grouped_blocks` makes it), are overwritten: L_i made in D_i's place, C_i
    in E_i's; B too with ``overwrite``. The recursion is level-3 BLAS throughout (C_i by trsm,
    D_i - C_i C_i^T by syrk, L_i by potrf).

    Raises:
        np.linalg.LinAlgError: a block is not positive definite (in D's precision).
    """
    L, C = factor(D, E)
    return L, C, forward(L, C, B, overwrite)


def column_major_blocks(M: np.ndarray) -> np.ndarray:
    """The C-ordered (N, b, b) array whose slices, read column-major, are the blocks M[i]: M's
    own memory when each M[i] is Fortran-ordered (no copy), else a copy."""
    return np.ascontiguousarray(M.transpose(0, 2, 1))


def forward(L: np.ndarray, C: np.ndarray, B: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Y = L^{-1} B (N, b, k) for the factor of :func:`factor_and_forward`, in L's precision (in B's
    place with ``overwrite`` when B is C-contiguous and of L's dtype)."""
    Y = B if overwrite and B.flags.c_contiguous and B.dtype == L.dtype else np.array(B, order="C", dtype=L.dtype)
    _block_cholesky.forward(column_major_blocks(L), column_major_blocks(C), Y)
    return Y


def backward(L: np.ndarray, C: np.ndarray, Y: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """X = L^{-T} Y (N, b, k) for the factor of :func:`factor_and_forward`, in L's precision (in Y's
    place with ``overwrite`` when Y is C-contiguous and of L's dtype)."""
    X = Y if overwrite and Y.flags.c_contiguous and Y.dtype == L.dtype else np.array(Y, order="C", dtype=L.dtype)
    _block_cholesky.backward(column_major_blocks(L), column_major_blocks(C), X)
    return X


def forward_in_chunks(L: np.ndarray, C: np.ndarray, right_hand_sides, chunk: int = 256):
    """Y = L^{-1} B (N, b, k) for the factor of :func:`factor_and_forward`, ``chunk`` blocks at a time
    from the first (neither B nor Y is ever whole): ``right_hand_sides(lo, hi)`` returns B[lo:hi], a
    C-contiguous (hi - lo, b, k) array in L's precision that is overwritten; yields (lo, hi,
    Y[lo:hi]) in its place, valid until the next chunk. Each chunk starts from the previous one's
    last block: y_lo <- y_lo - C_lo y_{lo-1}, then the recursion of :func:`forward`."""
    earlier = None
    for lo in range(0, len(L), chunk):
        hi = min(len(L), lo + chunk)
        Y = right_hand_sides(lo, hi)
        if earlier is not None:
            Y[0] -= C[lo] @ earlier
        forward(L[lo:hi], C[lo:hi], Y, overwrite=True)
        earlier = Y[-1].copy()
        yield lo, hi, Y


def backward_in_chunks(L: np.ndarray, C: np.ndarray, Y: np.ndarray, chunk: int = 256):
    """X = L^{-T} Y (N, b, k) for the factor of :func:`factor_and_forward`, ``chunk`` blocks at a time
    from the last: yields (lo, hi, X[lo:hi]), each a fresh (hi - lo, b, k) array in L's precision
    (the whole X is never made); Y is only read. Each chunk starts from the next one's first block:
    x_{hi-1} <- x_{hi-1} - C_hi^T x_hi, then the recursion of :func:`backward`."""
    later = None
    for hi in range(len(L), 0, -chunk):
        lo = max(0, hi - chunk)
        X = np.array(Y[lo:hi], order="C", dtype=L.dtype)
        if later is not None:
            X[-1] -= C[hi].T @ later
        backward(L[lo:hi], C[lo:hi], X, overwrite=True)
        later = X[0].copy()
        yield lo, hi, X


def triangular_solve(L: np.ndarray, B: np.ndarray, trans: int = 0) -> np.ndarray:
    """L^{-1} B, or L^{-T} B with ``trans`` = 1, for a lower triangular L (b, b) (LAPACK trtrs)."""
    x, info = dtrtrs(L, B, lower=1, trans=trans)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (trtrs info {info})")
    return x


def take_columns(a: np.ndarray, index: np.ndarray, axis: int = 1) -> np.ndarray:
    """a's entries ``index`` (sorted) along ``axis``: a view when they are consecutive, else a copy."""
    if len(index) and index[-1] - index[0] == len(index) - 1:
        return a[(slice(None),) * axis + (slice(int(index[0]), int(index[-1]) + 1),)]
    return np.take(a, index, axis=axis)


def take_rows_columns(a: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """a[:, rows][:, :, cols] for a (n, r, c) (two takes: faster than one fancy index)."""
    return np.take(np.take(a, rows, axis=1), cols, axis=2)


def selected_inverse_diagonal(L: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Diagonal blocks (N, b, b) of T^{-1} for T = L L^T (the factor of :func:`factor_and_forward`):
    from the last block, Z_NN = L_N^{-T} L_N^{-1} and Z_{i+1,i} = -Z_{i+1,i+1} C_{i+1} L_i^{-1},
    Z_ii = L_i^{-T} (L_i^{-1} - C_{i+1}^T Z_{i+1,i})."""
    N, b = len(L), L[0].shape[0]
    Z = np.empty((N, b, b))
    eye = np.eye(b)
    L_inv = triangular_solve(L[N - 1], eye)
    Z[N - 1] = L_inv.T @ L_inv
    for i in range(N - 2, -1, -1):
        L_inv = triangular_solve(L[i], eye)
        lower = -Z[i + 1] @ C[i + 1] @ L_inv  # Z_{i+1, i}
        Z[i] = L_inv.T @ (L_inv - C[i + 1].T @ lower)
        Z[i] = 0.5 * (Z[i] + Z[i].T)
    return Z
