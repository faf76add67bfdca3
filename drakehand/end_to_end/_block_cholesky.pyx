# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled loops of the structured LM's step (``drakehand.end_to_end.block_tridiagonal``,
``drakehand.end_to_end.step_system``): the block tri-diagonal Cholesky recursion and its
substitutions (SciPy's BLAS / LAPACK through ``scipy.linalg.cython_blas`` / ``cython_lapack``, called
from C in double or float32), and the per-frame decoupling solves (LAPACK per frame). Every (b, b)
block is stored as a C-ordered (N, b, b) array's slice read column-major, i.e. each block's
transpose in memory."""

from cython cimport floating
from scipy.linalg.cython_blas cimport dgemm, dgemv, dsyrk, dtrsm, dtrsv, sgemm, sgemv, ssyrk, strsm, strsv
import numpy as np

from scipy.linalg.cython_lapack cimport dpotrf, dpotrs, spotrf


def factor(floating[:, :, ::1] D, floating[:, :, ::1] E):
    """In place: D[i] (column-major) <- L_i, E[i] (column-major, E_i) <- C_i = E_i L_{i-1}^{-T},
    with L_i L_i^T = D_i - C_i C_i^T (its strict upper triangle zeroed), in D's precision (double or
    float32). Returns (-1, 0), or the first block that is not positive definite and potrf's info."""
    cdef int N = D.shape[0], b = D.shape[1], info = 0, i = 0, r, c
    cdef floating one = 1.0, minus_one = -1.0
    cdef char lower = b'L', right = b'R', transpose = b'T', plain = b'N'
    if N == 0 or b == 0:
        return -1, 0
    with nogil:
        for i in range(N):
            if i > 0:
                _trsm(&right, &lower, &transpose, &plain, &b, &b, &one, &D[i - 1, 0, 0], &b, &E[i, 0, 0], &b)
                _syrk(&lower, &plain, &b, &b, &minus_one, &E[i, 0, 0], &b, &one, &D[i, 0, 0], &b)
            _potrf(&lower, &b, &D[i, 0, 0], &b, &info)
            if info != 0:
                break
            for c in range(b):  # (element (r, c) of the column-major block is D[i, c, r])
                for r in range(c):
                    D[i, c, r] = 0.0
    if info == 0:
        return -1, 0
    return i, info


cdef inline void _potrf(char *uplo, int *n, floating *a, int *lda, int *info) noexcept nogil:
    if floating is double:
        dpotrf(uplo, n, a, lda, info)
    else:
        spotrf(uplo, n, a, lda, info)


cdef inline void _syrk(char *uplo, char *trans, int *n, int *k, floating *alpha, floating *a, int *lda,
                       floating *beta, floating *c, int *ldc) noexcept nogil:
    if floating is double:
        dsyrk(uplo, trans, n, k, alpha, a, lda, beta, c, ldc)
    else:
        ssyrk(uplo, trans, n, k, alpha, a, lda, beta, c, ldc)


cdef inline void _gemv(char *trans, int *m, int *n, floating *alpha, floating *a, int *lda, floating *x,
                       int *incx, floating *beta, floating *y, int *incy) noexcept nogil:
    if floating is double:
        dgemv(trans, m, n, alpha, a, lda, x, incx, beta, y, incy)
    else:
        sgemv(trans, m, n, alpha, a, lda, x, incx, beta, y, incy)


cdef inline void _trsv(char *uplo, char *trans, char *diag, int *n, floating *a, int *lda, floating *x,
                       int *incx) noexcept nogil:
    if floating is double:
        dtrsv(uplo, trans, diag, n, a, lda, x, incx)
    else:
        strsv(uplo, trans, diag, n, a, lda, x, incx)


cdef inline void _gemm(char *transa, char *transb, int *m, int *n, int *k, floating *alpha, floating *a, int *lda,
                       floating *b, int *ldb, floating *beta, floating *c, int *ldc) noexcept nogil:
    if floating is double:
        dgemm(transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)
    else:
        sgemm(transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)


cdef inline void _trsm(char *side, char *uplo, char *transa, char *diag, int *m, int *n, floating *alpha,
                       floating *a, int *lda, floating *b, int *ldb) noexcept nogil:
    if floating is double:
        dtrsm(side, uplo, transa, diag, m, n, alpha, a, lda, b, ldb)
    else:
        strsm(side, uplo, transa, diag, m, n, alpha, a, lda, b, ldb)


def forward(floating[:, :, ::1] D, floating[:, :, ::1] E, floating[:, :, ::1] Y):
    """In place: Y (N, b, k) <- L^{-1} Y for the factor of :func:`factor` (Y in its precision); each Y[i]
    (C-ordered (b, k)) is Y_i^T column-major: Y_i^T <- (Y_i^T - Y_{i-1}^T C_i^T) L_i^{-T}."""
    cdef int N = Y.shape[0], b = Y.shape[1], k = Y.shape[2], i
    cdef floating one = 1.0, minus_one = -1.0
    cdef char lower = b'L', right = b'R', transpose = b'T', plain = b'N'
    if N == 0 or b == 0 or k == 0:
        return
    cdef int step = 1
    with nogil:
        if k == 1:  # one right-hand side: y_i <- L_i^{-1} (y_i - C_i y_{i-1}) by level-2 BLAS (gemv, trsv:
            # far less call overhead than level 3 on one column)
            for i in range(N):
                if i > 0:
                    _gemv(&plain, &b, &b, &minus_one, &E[i, 0, 0], &b, &Y[i - 1, 0, 0], &step, &one,
                          &Y[i, 0, 0], &step)
                _trsv(&lower, &plain, &plain, &b, &D[i, 0, 0], &b, &Y[i, 0, 0], &step)
        else:
            for i in range(N):
                if i > 0:
                    _gemm(&plain, &transpose, &k, &b, &b, &minus_one, &Y[i - 1, 0, 0], &k, &E[i, 0, 0], &b, &one,
                          &Y[i, 0, 0], &k)
                _trsm(&right, &lower, &transpose, &plain, &k, &b, &one, &D[i, 0, 0], &b, &Y[i, 0, 0], &k)


def backward(floating[:, :, ::1] D, floating[:, :, ::1] E, floating[:, :, ::1] X):
    """In place: X (N, b, k) <- L^{-T} X for the factor of :func:`factor` (X in its precision): X_i^T <- (X_i^T - X_{i+1}^T C_{i+1}) L_i^{-1}, from the last block."""
    cdef int N = X.shape[0], b = X.shape[1], k = X.shape[2], i
    cdef floating one = 1.0, minus_one = -1.0
    cdef char lower = b'L', right = b'R', plain = b'N'
    if N == 0 or b == 0 or k == 0:
        return
    cdef char transpose = b'T'
    cdef int step = 1
    with nogil:
        if k == 1:  # one right-hand side: x_i <- L_i^{-T} (x_i - C_{i+1}^T x_{i+1}) (gemv, trsv)
            for i in range(N - 1, -1, -1):
                if i < N - 1:
                    _gemv(&transpose, &b, &b, &minus_one, &E[i + 1, 0, 0], &b, &X[i + 1, 0, 0], &step, &one,
                          &X[i, 0, 0], &step)
                _trsv(&lower, &transpose, &plain, &b, &D[i, 0, 0], &b, &X[i, 0, 0], &step)
        else:
            for i in range(N - 1, -1, -1):
                if i < N - 1:
                    _gemm(&plain, &plain, &k, &b, &b, &minus_one, &X[i + 1, 0, 0], &k, &E[i + 1, 0, 0], &b, &one,
                          &X[i, 0, 0], &k)
                _trsm(&right, &lower, &plain, &plain, &k, &b, &one, &D[i, 0, 0], &b, &X[i, 0, 0], &k)


def decoupling(const double[:, :, ::1] H, const long[::1] cols, const long[::1] seen, const double[:, ::1] diagonal,
               const unsigned char[:, ::1] free, double[:, :, ::1] M, double[:, :, ::1] GtM, unsigned char[::1] failed):
    """Per frame f: M[f] (|cols|, |seen|) = G_ll^{-1} G_lt with G_ll = H[f][cols, cols] (rows and
    columns of held ``cols`` zeroed) + diag(diagonal[f]) and G_lt = H[f][cols, seen] (held rows and
    columns zeroed; ``free`` (F, n_q)), by LAPACK's potrf / potrs, and GtM[f] (|seen|, |seen|) =
    G_lt^T M[f]; failed[f] <- 1 where G_ll is not positive definite (M[f] and GtM[f] then unset)."""
    cdef int F = H.shape[0], nl = cols.shape[0], nt = seen.shape[0], f, i, j, l, info = 0
    cdef char lower = b'L'
    cdef double v
    cdef double[::1] G = np.empty(max(nl * nl, 1))
    cdef double[::1] B = np.empty(max(nl * nt, 1))
    cdef double[::1] Glt = np.empty(max(nl * nt, 1))
    cdef unsigned char[::1] kept_l = np.empty(max(nl, 1), np.uint8)  # the frame's free coordinates
    cdef unsigned char[::1] kept_t = np.empty(max(nt, 1), np.uint8)
    if nl == 0 or nt == 0:
        return
    with nogil:
        for f in range(F):
            for i in range(nl):
                kept_l[i] = free[f, cols[i]]
            for j in range(nt):
                kept_t[j] = free[f, seen[j]]
            # (column-major: element (i, j) at i + j nl; potrf and potrs read the lower triangle only,
            # here read along H's rows)
            for i in range(nl):
                for j in range(i + 1):
                    G[i + j * nl] = H[f, cols[i], cols[j]] if kept_l[i] and kept_l[j] else 0.0
                G[i + i * nl] += diagonal[f, i]
                for j in range(nt):
                    B[i + j * nl] = H[f, cols[i], seen[j]] if kept_l[i] and kept_t[j] else 0.0
                    Glt[i + j * nl] = B[i + j * nl]
            dpotrf(&lower, &nl, &G[0], &nl, &info)
            if info != 0:
                failed[f] = 1
                continue
            dpotrs(&lower, &nl, &nt, &G[0], &nl, &B[0], &nl, &info)
            for i in range(nl):
                for j in range(nt):
                    M[f, i, j] = B[i + j * nl]
            for i in range(nt):
                for j in range(nt):
                    v = 0.0
                    for l in range(nl):
                        v = v + Glt[l + i * nl] * B[l + j * nl]
                    GtM[f, i, j] = v
