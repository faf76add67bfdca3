# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""Compiled pieces of the structured LM's linearisation (``drakehand.end_to_end.lm_solver``)."""

from scipy.linalg.cython_blas cimport dgemm, dgemv
import numpy as np


def group_normal_terms(const double[:, :, :, ::1] AtA, const double[:, :, ::1] b, const long[::1] keys,
                       const double[:, :, :, ::1] J, const double[:, :, :, ::1] S, const double[:, :, :, ::1] R,
                       const long[::1] cols, double[:, :, ::1] H, double[:, ::1] g, double[::1] Hvy,
                       const long[::1] row_start, const long[::1] frame_stride, const long[::1] row_block,
                       const long[::1] scales, const long[:, ::1] scale_at, const long[:, ::1] key_at):
    """Per frame f, over a group's keypoints k (keys[k]: its index in AtA, b, S and R), with
    T_k = AtA[f, keys[k]] J[f, k] (3, n) made in cache and never stored, adds in place:
    sum_k J_k^T T_k (n, n) into H[f][cols, cols] and sum_k J_k^T b[f, keys[k]] (n,) into g[f][cols];
    and into the coordinate-shared Hessian (the flat buffer ``Hvy`` of :class:`SharedBlocks`),
    for each of the group's coordinates i, held in block row_block[i] at row_start[i] +
    f frame_stride[i]: sum_k (T_k^T S[f, keys[k]])[i, s] at column scale_at[block, s] for the scale
    groups s in ``scales`` (those that move the group's keypoints: S is zero on the others), and
    (T_k^T R[f, keys[k]])[i, c] (= J^T AtA R: the offset block) at column key_at[block, k] + c
    (columns < 0: not held, skipped). J (F, Kg, 3, n), S (F, K, 3, G), R (F, K, 3, 3), cols (n,) the
    group's columns of H (F, n_q, n_q) and g (F, n_q). The products with J are dgemm / dgemv on
    the frame's stacked (3 Kg, n) rows; J is read once."""
    cdef int F = J.shape[0], Kg = J.shape[1], n = J.shape[3], G = scales.shape[0], rows = 3 * J.shape[1]
    cdef int f, k, a, i, j, s, key, step = 1
    cdef long base, block, column
    cdef double one = 1.0, zero = 0.0, a0, a1, a2, t0, t1, t2
    cdef double r00, r01, r02, r10, r11, r12, r20, r21, r22
    cdef char plain = b'N', transpose = b'T'
    cdef double[:, ::1] T = np.empty((max(rows, 1), max(n, 1)))
    cdef double[:, ::1] Sg = np.empty((max(rows, 1), max(G, 1)))
    cdef double[::1] e = np.empty(max(rows, 1))
    cdef double[:, ::1] Hf = np.empty((max(n, 1), max(n, 1)))
    cdef double[::1] gf = np.empty(max(n, 1))
    cdef double[:, ::1] HS = np.empty((max(n, 1), max(G, 1)))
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
                        Sg[3 * k + a, s] = S[f, key, a, scales[s]]
                    e[3 * k + a] = b[f, key, a]
            # (row-major (r, c) arrays are column-major (c, r) ones: J^T T is Jc Tc^T, Jc = J's memory)
            dgemm(&plain, &transpose, &n, &n, &rows, &one, &J[f, 0, 0, 0], &n, &T[0, 0], &n, &zero, &Hf[0, 0], &n)
            dgemv(&plain, &n, &rows, &one, &J[f, 0, 0, 0], &n, &e[0], &step, &zero, &gf[0], &step)
            for i in range(n):  # (Hf is symmetric: its memory read row-major)
                g[f, cols[i]] += gf[i]
                for j in range(n):
                    H[f, cols[i], cols[j]] += Hf[i, j]
            if G > 0:  # HS row-major (n, G) = column-major (G, n) = Sg^T T
                dgemm(&plain, &transpose, &G, &n, &rows, &one, &Sg[0, 0], &G, &T[0, 0], &n, &zero, &HS[0, 0], &G)
            for i in range(n):
                if row_start[i] < 0:
                    continue
                base, block = row_start[i] + f * frame_stride[i], row_block[i]
                for s in range(G):
                    column = scale_at[block, scales[s]]
                    if column >= 0:
                        Hvy[base + column] += HS[i, s]
            for k in range(Kg):
                key = keys[k]
                r00, r01, r02 = R[f, key, 0, 0], R[f, key, 0, 1], R[f, key, 0, 2]
                r10, r11, r12 = R[f, key, 1, 0], R[f, key, 1, 1], R[f, key, 1, 2]
                r20, r21, r22 = R[f, key, 2, 0], R[f, key, 2, 1], R[f, key, 2, 2]
                for i in range(n):
                    if row_start[i] < 0:
                        continue
                    column = key_at[row_block[i], k]
                    if column < 0:
                        continue
                    base = row_start[i] + f * frame_stride[i] + column
                    t0, t1, t2 = T[3 * k, i], T[3 * k + 1, i], T[3 * k + 2, i]
                    Hvy[base] += t0 * r00 + t1 * r10 + t2 * r20
                    Hvy[base + 1] += t0 * r01 + t1 * r11 + t2 * r21
                    Hvy[base + 2] += t0 * r02 + t1 * r12 + t2 * r22


def shared_normal_terms(const double[:, :, :, ::1] AtA, const double[:, :, ::1] b, const double[:, :, :, ::1] S,
                        const double[:, :, :, ::1] R, const long[::1] start, const long[::1] groups,
                        double[:, ::1] H_ss, double[:, :, ::1] H_sd, double[:, :, ::1] H_dd, double[::1] g_s,
                        double[:, ::1] g_d):
    """The shared parameters' Gauss-Newton terms summed over frames f, per keypoint k (A = AtA[f, k]
    (3, 3), S = S[f, k] (3, G) d p / d scales, R = R[f, k] (3, 3) d p / d offset, e = b[f, k]), added
    in place: H_ss (G, G, symmetric) += S^T A S, H_sd[k] (G, 3) += S^T A R, H_dd[k] (3, 3) += R^T A R,
    g_s (G,) += S^T e, g_d[k] (3,) += R^T e; S's columns visited only at keypoint k's scale groups
    groups[start[k]:start[k + 1]] (sorted: those that move it, S is zero on the others)."""
    cdef Py_ssize_t F = S.shape[0], K = S.shape[1], G = S.shape[3]
    cdef Py_ssize_t f, k, a, c, i, j, s, t, n_k
    cdef double[:, ::1] AS = np.empty((3, max(G, 1)))
    cdef double AR[3][3]
    with nogil:
        for f in range(F):
            for k in range(K):
                n_k = start[k + 1] - start[k]
                for a in range(3):
                    for i in range(n_k):
                        s = groups[start[k] + i]
                        AS[a, i] = AtA[f, k, a, 0] * S[f, k, 0, s] + AtA[f, k, a, 1] * S[f, k, 1, s] + \
                            AtA[f, k, a, 2] * S[f, k, 2, s]
                    for c in range(3):
                        AR[a][c] = AtA[f, k, a, 0] * R[f, k, 0, c] + AtA[f, k, a, 1] * R[f, k, 1, c] + \
                            AtA[f, k, a, 2] * R[f, k, 2, c]
                for i in range(n_k):
                    s = groups[start[k] + i]
                    for j in range(i, n_k):
                        t = groups[start[k] + j]
                        H_ss[s, t] += S[f, k, 0, s] * AS[0, j] + S[f, k, 1, s] * AS[1, j] + S[f, k, 2, s] * AS[2, j]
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
