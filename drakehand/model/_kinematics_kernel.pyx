# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled loops of ``ArmHandModel.marker_kinematics``'s Jacobians (see there)."""


def add_joint_columns(const double[:, :, ::1] axes, const double[:, :, ::1] origins,
                      const double[:, :, ::1] positions, const long[::1] joints, const long[::1] columns,
                      const double[:, ::1] weight, double[:, :, :, ::1] d_q) -> None:
    """d_q[f, m, :, columns[i]] += weight[m, i] (a x (p_m - o)) with a = axes[f, joints[i]],
    o = origins[f, joints[i]] and p_m = positions[f, m]: revolute joints' terms of d p / d q
    (F, M, 3, n_columns) (weight: 1 where the joint moves the marker, the coupling coefficient for
    a coupled joint, 0 where it does not move it)."""
    cdef Py_ssize_t F = positions.shape[0], M = positions.shape[1], n = joints.shape[0]
    cdef Py_ssize_t f, m, i, j, col
    cdef double ax, ay, az, rx, ry, rz, s, px, py, pz
    with nogil:
        for f in range(F):
            for m in range(M):
                px, py, pz = positions[f, m, 0], positions[f, m, 1], positions[f, m, 2]
                for i in range(n):
                    s = weight[m, i]
                    if s == 0.0:
                        continue
                    j = joints[i]
                    col = columns[i]
                    ax, ay, az = axes[f, j, 0], axes[f, j, 1], axes[f, j, 2]
                    rx, ry, rz = px - origins[f, j, 0], py - origins[f, j, 1], pz - origins[f, j, 2]
                    d_q[f, m, 0, col] += s * (ay * rz - az * ry)
                    d_q[f, m, 1, col] += s * (az * rx - ax * rz)
                    d_q[f, m, 2, col] += s * (ax * ry - ay * rx)


def add_scale_columns(const double[:, :, ::1] lever, const long[::1] start, const long[::1] joints,
                      const long[::1] groups, double[:, :, :, ::1] d_s) -> None:
    """d_s[f, m, :, groups[e]] += lever[f, joints[e]] for the entries e = start[m] .. start[m+1]-1
    of marker m (its ancestor joints and their scale groups): the joint locations' terms of
    d p / d s (F, M, 3, n_groups)."""
    cdef Py_ssize_t F = lever.shape[0], M = start.shape[0] - 1
    cdef Py_ssize_t f, m, e, j, g
    with nogil:
        for f in range(F):
            for m in range(M):
                for e in range(start[m], start[m + 1]):
                    j = joints[e]
                    g = groups[e]
                    d_s[f, m, 0, g] += lever[f, j, 0]
                    d_s[f, m, 1, g] += lever[f, j, 1]
                    d_s[f, m, 2, g] += lever[f, j, 2]
