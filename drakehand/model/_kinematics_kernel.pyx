# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled loop of ``ArmHandModel._coordinate_jacobian`` (see there)."""


def revolute_columns(const double[:, :, ::1] axes, const double[:, :, ::1] origins,
                     const double[:, :, ::1] positions, const long[::1] joints, const long[::1] columns,
                     const double[:, ::1] mask, double[:, :, :, ::1] d_q) -> None:
    """d_q[f, m, :, columns[i]] = mask[m, i] (a x (p_m - o)), a = axes[f, joints[i]] and
    o = origins[f, joints[i]], p_m = positions[f, m]: the revolute joints' columns of d p / d q
    (F, M, 3, n_columns); entries with mask 0 are left as they are."""
    cdef Py_ssize_t F = positions.shape[0], M = positions.shape[1], n = joints.shape[0]
    cdef Py_ssize_t f, m, i, j, col
    cdef double ax, ay, az, rx, ry, rz, s
    with nogil:
        for f in range(F):
            for i in range(n):
                j = joints[i]
                col = columns[i]
                ax, ay, az = axes[f, j, 0], axes[f, j, 1], axes[f, j, 2]
                for m in range(M):
                    s = mask[m, i]
                    if s == 0.0:
                        continue
                    rx = positions[f, m, 0] - origins[f, j, 0]
                    ry = positions[f, m, 1] - origins[f, j, 1]
                    rz = positions[f, m, 2] - origins[f, j, 2]
                    d_q[f, m, 0, col] = s * (ay * rz - az * ry)
                    d_q[f, m, 1, col] = s * (az * rx - ax * rz)
                    d_q[f, m, 2, col] = s * (ax * ry - ay * rx)
