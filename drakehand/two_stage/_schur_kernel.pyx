# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The per-frame solves and elimination of the block least-squares step (``drakehand.two_stage.
block_least_squares``): a Cholesky factor per frame and its triangular solves, SciPy's BLAS / LAPACK
(``scipy.linalg.cython_blas`` / ``cython_lapack``) called from C instead of batched NumPy solves.
A C-ordered (n, k) slice is read column-major as its (k, n) transpose."""

from scipy.linalg.cython_blas cimport dgemv, dsyrk, dtrsm, dtrsv
from scipy.linalg.cython_lapack cimport dpotrf, dpotrs


def eliminate(double[:, :, ::1] A, double[:, :, ::1] B, double[:, ::1] r, double[:, ::1] S, double[::1] s):
    """In place, per frame f of A (F, n, n) SPD, B (F, n, m), r (F, n): A[f] <- its Cholesky factor
    L_f, B[f] <- W_f = L_f^{-1} B_f, r[f] <- z_f = L_f^{-1} r_f; then S (m, m) -= sum_f W_f^T W_f
    (both triangles) and s (m,) -= sum_f W_f^T z_f. Returns -1, or the first frame whose A is not
    positive definite (nothing after it done, S and s unchanged)."""
    cdef int F = A.shape[0], n = A.shape[1], m = B.shape[2], f, i, j, info = 0, total = F * n, one_step = 1
    cdef double one = 1.0, minus_one = -1.0
    cdef char lower = b'L', right = b'R', transpose = b'T', plain = b'N'
    if F == 0 or n == 0:
        return -1
    with nogil:
        for f in range(F):
            dpotrf(&lower, &n, &A[f, 0, 0], &n, &info)
            if info != 0:
                break
            if m > 0:
                dtrsm(&right, &lower, &transpose, &plain, &m, &n, &one, &A[f, 0, 0], &n, &B[f, 0, 0], &m)
            dtrsv(&lower, &plain, &plain, &n, &A[f, 0, 0], &n, &r[f, 0], &one_step)
        if info == 0 and m > 0:
            dsyrk(&lower, &plain, &m, &total, &minus_one, &B[0, 0, 0], &m, &one, &S[0, 0], &m)
            dgemv(&plain, &m, &total, &minus_one, &B[0, 0, 0], &m, &r[0, 0], &one_step, &one, &s[0], &one_step)
            for j in range(m):  # (the lower triangle, column-major, is S's upper one: copied down)
                for i in range(j + 1, m):
                    S[i, j] = S[j, i]
    return -1 if info == 0 else f


def back_substitute(double[:, :, ::1] L, double[:, :, ::1] W, double[:, ::1] z, double[::1] dy):
    """In place, per frame: z[f] <- L_f^{-T} (z_f - W_f dy), the frames' variables of the step, for
    the factors, W and z of :func:`eliminate`."""
    cdef int F = L.shape[0], n = L.shape[1], m = W.shape[2], f, one_step = 1
    cdef double one = 1.0, minus_one = -1.0
    cdef char lower = b'L', transpose = b'T', plain = b'N'
    if F == 0 or n == 0:
        return
    with nogil:
        for f in range(F):
            if m > 0:
                dgemv(&transpose, &m, &n, &minus_one, &W[f, 0, 0], &m, &dy[0], &one_step, &one, &z[f, 0], &one_step)
            dtrsv(&lower, &transpose, &plain, &n, &L[f, 0, 0], &n, &z[f, 0], &one_step)


def forward_substitute(double[:, :, ::1] L, double[:, :, ::1] W, double[:, ::1] r, double[::1] s):
    """In place, another right-hand side of the step :func:`eliminate` factored: per frame f,
    r[f] <- z_f = L_f^{-1} r_f; then s (m,) -= sum_f W_f^T z_f."""
    cdef int F = L.shape[0], n = L.shape[1], m = W.shape[2], f, total = F * n, one_step = 1
    cdef double one = 1.0, minus_one = -1.0
    cdef char lower = b'L', plain = b'N'
    if F == 0 or n == 0:
        return
    with nogil:
        for f in range(F):
            dtrsv(&lower, &plain, &plain, &n, &L[f, 0, 0], &n, &r[f, 0], &one_step)
        if m > 0:
            dgemv(&plain, &m, &total, &minus_one, &W[0, 0, 0], &m, &r[0, 0], &one_step, &one, &s[0], &one_step)


def solve_positive_definite(double[:, :, ::1] A, double[:, ::1] b, unsigned char[::1] failed):
    """In place, per frame f of A (F, n, n) symmetric, b (F, n): A[f] <- its Cholesky factor and
    b[f] <- A_f^{-1} b_f; failed[f] <- 1 (b[f] unchanged) where A_f is not positive definite."""
    cdef int F = A.shape[0], n = A.shape[1], f, info = 0, one_column = 1
    cdef char lower = b'L'
    if n == 0:
        return
    with nogil:
        for f in range(F):
            dpotrf(&lower, &n, &A[f, 0, 0], &n, &info)
            if info != 0:
                failed[f] = 1
                continue
            dpotrs(&lower, &n, &one_column, &A[f, 0, 0], &n, &b[f, 0], &n, &info)
