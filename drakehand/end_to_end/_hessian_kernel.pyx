# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""A compiled piece of the structured LM's linearisation (``drakehand.end_to_end.lm_solver``)."""


def add_offset_columns(const double[:, :, :, ::1] T, const double[:, :, :, ::1] R, const long[::1] rows,
                       const long[::1] columns, double[:, :, ::1] H):
    """H[f, rows[i], columns[k] + b] += sum_a T[f, k, a, i] R[f, k, a, b]: the coordinate-offset
    block dq^T (w rho' J^T J) R_WB of keypoint k, from T (F, K, 3, n) = (w rho' J^T J) dq and
    R (F, K, 3, 3) = d p / d offset, into H (F, n_rows, n_columns)."""
    cdef Py_ssize_t F = T.shape[0], K = T.shape[1], n = T.shape[3]
    cdef Py_ssize_t f, k, i, row, col
    cdef double t0, t1, t2, r00, r01, r02, r10, r11, r12, r20, r21, r22
    with nogil:
        for f in range(F):
            for k in range(K):
                col = columns[k]
                r00, r01, r02 = R[f, k, 0, 0], R[f, k, 0, 1], R[f, k, 0, 2]  # (in registers, not
                r10, r11, r12 = R[f, k, 1, 0], R[f, k, 1, 1], R[f, k, 1, 2]  # re-read after each store)
                r20, r21, r22 = R[f, k, 2, 0], R[f, k, 2, 1], R[f, k, 2, 2]
                for i in range(n):
                    row = rows[i]
                    t0, t1, t2 = T[f, k, 0, i], T[f, k, 1, i], T[f, k, 2, i]
                    H[f, row, col] += t0 * r00 + t1 * r10 + t2 * r20
                    H[f, row, col + 1] += t0 * r01 + t1 * r11 + t2 * r21
                    H[f, row, col + 2] += t0 * r02 + t1 * r12 + t2 * r22
