# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""Compiled pieces of the structured LM's linearisation (``drakehand.end_to_end.lm_solver``)."""

from scipy.linalg.cython_blas cimport dgemm, dgemv
import numpy as np


def group_normal_terms(const double[:, :, :, ::1] AtA, const double[:, :, ::1] b, const long[::1] keys,
                       const double[:, :, :, ::1] J, const double[:, :, :, ::1] S, const long[::1] cols,
                       double[:, :, ::1] H, double[:, ::1] g, double[:, :, ::1] HS):
    """Per frame f, over a group's keypoints k (keys[k]: its index in AtA, b and S), with
    T_k = AtA[f, keys[k]] J[f, k] (3, n) made in cache and never stored: adds
    sum_k J_k^T T_k (n, n) into H[f][cols, cols] and sum_k J_k^T b[f, keys[k]] (n,) into g[f][cols],
    and sets HS[f] = sum_k T_k^T S[f, keys[k]] (n, G); J (F, Kg, 3, n), S (F, K, 3, G), cols (n,)
    the group's columns of H (F, n_q, n_q) and g (F, n_q). The products are dgemm / dgemv on the
    frame's stacked (3 Kg, n) rows."""
    cdef int F = J.shape[0], Kg = J.shape[1], n = J.shape[3], G = S.shape[3], rows = 3 * J.shape[1]
    cdef int f, k, a, i, j, s, key, step = 1
    cdef double one = 1.0, zero = 0.0, a0, a1, a2
    cdef char plain = b'N', transpose = b'T'
    cdef double[:, ::1] T = np.empty((max(rows, 1), max(n, 1)))
    cdef double[:, ::1] Sg = np.empty((max(rows, 1), max(G, 1)))
    cdef double[::1] e = np.empty(max(rows, 1))
    cdef double[:, ::1] Hf = np.empty((max(n, 1), max(n, 1)))
    cdef double[::1] gf = np.empty(max(n, 1))
    if F == 0 or n == 0 or Kg == 0:
        return
    with nogil:
        for f in range(F):
            for k in range(Kg):
                key = keys[k]
                for a in range(3):
                    a0, a1, a2 = AtA[f, key, a, 0], AtA[f, key, a, 1], AtA[f, key, a, 2]
                    for i in range(n):
                        T[3 * k + a, i] = a0 * J[f, k, 0, i] + a1 * J[f, k, 1, i] + a2 * J[f, k, 2, i]
                    for s in range(G):
                        Sg[3 * k + a, s] = S[f, key, a, s]
                    e[3 * k + a] = b[f, key, a]
            # (row-major (r, c) arrays are column-major (c, r) ones: J^T T is Jc Tc^T, Jc = J's memory)
            dgemm(&plain, &transpose, &n, &n, &rows, &one, &J[f, 0, 0, 0], &n, &T[0, 0], &n, &zero, &Hf[0, 0], &n)
            dgemv(&plain, &n, &rows, &one, &J[f, 0, 0, 0], &n, &e[0], &step, &zero, &gf[0], &step)
            for i in range(n):  # (Hf is symmetric: its memory read row-major)
                g[f, cols[i]] += gf[i]
                for j in range(n):
                    H[f, cols[i], cols[j]] += Hf[i, j]
            if G > 0:  # HS[f] row-major (n, G) = column-major (G, n) = Sg^T T
                dgemm(&plain, &transpose, &G, &n, &rows, &one, &Sg[0, 0], &G, &T[0, 0], &n, &zero, &HS[f, 0, 0], &G)


def add_offset_blocks(const double[:, :, :, ::1] AtA, const long[::1] keys, const double[:, :, :, ::1] J,
                      const double[:, :, :, ::1] R, const long[::1] sources, const long[::1] rows,
                      const long[::1] columns, double[:, :, ::1] H):
    """H[f, rows[i], columns[k] + b] += (J[f, k]^T AtA[f, keys[k]] R[f, keys[k]])[sources[i], b]:
    keypoint k's coordinate-offset block on J's columns ``sources`` (i < len(sources)), with AtA R
    (3 x 3) formed first (no AtA J stored); J (F, Kg, 3, n), AtA and R (F, K, 3, 3); keypoints with
    a negative ``columns`` entry skipped."""
    cdef Py_ssize_t F = J.shape[0], Kg = J.shape[1], n = sources.shape[0]
    cdef Py_ssize_t f, k, i, a, c, row, col, key, source
    cdef double m00, m01, m02, m10, m11, m12, m20, m21, m22, j0, j1, j2
    cdef double M[3][3]
    with nogil:
        for f in range(F):
            for k in range(Kg):
                col = columns[k]
                if col < 0:
                    continue
                key = keys[k]
                for a in range(3):
                    for c in range(3):
                        M[a][c] = (AtA[f, key, a, 0] * R[f, key, 0, c] + AtA[f, key, a, 1] * R[f, key, 1, c]
                                   + AtA[f, key, a, 2] * R[f, key, 2, c])
                m00, m01, m02 = M[0][0], M[0][1], M[0][2]
                m10, m11, m12 = M[1][0], M[1][1], M[1][2]
                m20, m21, m22 = M[2][0], M[2][1], M[2][2]
                for i in range(n):
                    row, source = rows[i], sources[i]
                    j0, j1, j2 = J[f, k, 0, source], J[f, k, 1, source], J[f, k, 2, source]
                    H[f, row, col] += j0 * m00 + j1 * m10 + j2 * m20
                    H[f, row, col + 1] += j0 * m01 + j1 * m11 + j2 * m21
                    H[f, row, col + 2] += j0 * m02 + j1 * m12 + j2 * m22


def shared_normal_terms(const double[:, :, :, ::1] AtA, const double[:, :, ::1] b, const double[:, :, :, ::1] S,
                        const double[:, :, :, ::1] R, double[:, ::1] H_ss, double[:, :, ::1] H_sd,
                        double[:, :, ::1] H_dd, double[::1] g_s, double[:, ::1] g_d):
    """The shared parameters' Gauss-Newton terms summed over frames f, per keypoint k (A = AtA[f, k]
    (3, 3), S = S[f, k] (3, G) d p / d scales, R = R[f, k] (3, 3) d p / d offset, e = b[f, k]), added
    in place: H_ss (G, G) += S^T A S, H_sd[k] (G, 3) += S^T A R, H_dd[k] (3, 3) += R^T A R,
    g_s (G,) += S^T e, g_d[k] (3,) += R^T e."""
    cdef Py_ssize_t F = S.shape[0], K = S.shape[1], G = S.shape[3]
    cdef Py_ssize_t f, k, a, c, s, t
    cdef double[:, ::1] AS = np.empty((3, max(G, 1)))
    cdef double AR[3][3]
    cdef double v
    with nogil:
        for f in range(F):
            for k in range(K):
                for a in range(3):
                    for s in range(G):
                        AS[a, s] = AtA[f, k, a, 0] * S[f, k, 0, s] + AtA[f, k, a, 1] * S[f, k, 1, s] + \
                            AtA[f, k, a, 2] * S[f, k, 2, s]
                    for c in range(3):
                        AR[a][c] = AtA[f, k, a, 0] * R[f, k, 0, c] + AtA[f, k, a, 1] * R[f, k, 1, c] + \
                            AtA[f, k, a, 2] * R[f, k, 2, c]
                for s in range(G):
                    for t in range(s, G):
                        H_ss[s, t] += S[f, k, 0, s] * AS[0, t] + S[f, k, 1, s] * AS[1, t] + S[f, k, 2, s] * AS[2, t]
                    for c in range(3):
                        H_sd[k, s, c] += S[f, k, 0, s] * AR[0][c] + S[f, k, 1, s] * AR[1][c] + S[f, k, 2, s] * AR[2][c]
                    g_s[s] += S[f, k, 0, s] * b[f, k, 0] + S[f, k, 1, s] * b[f, k, 1] + S[f, k, 2, s] * b[f, k, 2]
                for a in range(3):
                    for c in range(3):
                        H_dd[k, a, c] += R[f, k, 0, a] * AR[0][c] + R[f, k, 1, a] * AR[1][c] + R[f, k, 2, a] * AR[2][c]
                    g_d[k, a] += R[f, k, 0, a] * b[f, k, 0] + R[f, k, 1, a] * b[f, k, 1] + R[f, k, 2, a] * b[f, k, 2]
        for s in range(G):  # (the lower triangle of H_ss from the upper)
            for t in range(s):
                H_ss[s, t] = H_ss[t, s]
