# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled loops of ``ArmHandModel``'s forward kinematics and marker Jacobians (see there)."""

from libc.math cimport cos, sin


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


def forward(const double[:, ::1] qp, const double[::1] scales, const long[::1] kind, const long[::1] parent,
            const long[::1] child, const long[::1] group, const double[:, :, ::1] R_PF, const double[:, ::1] p_PF,
            const double[:, ::1] axis, const long[::1] q_start, double[:, :, :, ::1] R_W, double[:, :, ::1] p_W,
            double[:, :, ::1] axes, double[:, :, ::1] origins, double[:, :, ::1] lever) -> None:
    """Forward kinematics of a tree of revolute (kind 0) and roll-pitch-yaw floating (kind 1)
    joints in parent-before-child order, for every frame of the plant positions qp (F, P).

    Joint j connects body parent[j] to child[j] (body 0 the world) through its frame R_PF[j],
    p_PF[j] on the parent, scaled by scales[group[j]] (no scaling for group -1); a revolute joint
    turns by qp[f, q_start[j]] about axis[j] (unit, in its frame); a floating one has roll, pitch,
    yaw at q_start[j] .. + 2 (R = Rz Ry Rx, Drake's RollPitchYaw) and the translation after them.
    Writes R_W (B, F, 3, 3), p_W (B, F, 3) per body and per joint (F, J, 3) its world axis (0 for
    floating joints), origin (the child's position for floating joints) and unscaled lever
    R_WP p_PF (0 for group -1)."""
    cdef Py_ssize_t F = qp.shape[0], J = kind.shape[0]
    cdef Py_ssize_t f, j, a, b, c, P, Ch, q
    cdef double A[3][3]
    cdef double Rj[3][3]
    cdef double lev[3]
    cdef double o[3]
    cdef double s, omc, ax, ay, az, scale, cr, sr, cp, sp, cy, sy, acc
    with nogil:
        for f in range(F):
            for a in range(3):
                for b in range(3):
                    R_W[0, f, a, b] = 1.0 if a == b else 0.0
                p_W[0, f, a] = 0.0
            for j in range(J):
                P = parent[j]
                Ch = child[j]
                q = q_start[j]
                scale = scales[group[j]] if group[j] >= 0 else 1.0
                for a in range(3):  # A = R_WP R_PF, lev = R_WP p_PF
                    for b in range(3):
                        acc = 0.0
                        for c in range(3):
                            acc = acc + R_W[P, f, a, c] * R_PF[j, c, b]
                        A[a][b] = acc
                    lev[a] = R_W[P, f, a, 0] * p_PF[j, 0] + R_W[P, f, a, 1] * p_PF[j, 1] + R_W[P, f, a, 2] * p_PF[j, 2]
                    o[a] = p_W[P, f, a] + scale * lev[a]
                    lever[f, j, a] = lev[a] if group[j] >= 0 else 0.0
                if kind[j] == 0:  # Rodrigues: I + sin K + (1 - cos) K^2, K = [axis]x
                    s = sin(qp[f, q])
                    omc = 1.0 - cos(qp[f, q])
                    ax, ay, az = axis[j, 0], axis[j, 1], axis[j, 2]
                    Rj[0][0] = 1.0 + omc * (-ay * ay - az * az)
                    Rj[0][1] = -s * az + omc * ax * ay
                    Rj[0][2] = s * ay + omc * ax * az
                    Rj[1][0] = s * az + omc * ax * ay
                    Rj[1][1] = 1.0 + omc * (-ax * ax - az * az)
                    Rj[1][2] = -s * ax + omc * ay * az
                    Rj[2][0] = -s * ay + omc * ax * az
                    Rj[2][1] = s * ax + omc * ay * az
                    Rj[2][2] = 1.0 + omc * (-ax * ax - ay * ay)
                    for a in range(3):
                        axes[f, j, a] = A[a][0] * ax + A[a][1] * ay + A[a][2] * az
                        origins[f, j, a] = o[a]
                        p_W[Ch, f, a] = o[a]
                else:  # roll-pitch-yaw, then the translation in the joint's frame
                    cr, sr = cos(qp[f, q]), sin(qp[f, q])
                    cp, sp = cos(qp[f, q + 1]), sin(qp[f, q + 1])
                    cy, sy = cos(qp[f, q + 2]), sin(qp[f, q + 2])
                    Rj[0][0] = cy * cp
                    Rj[0][1] = cy * sp * sr - sy * cr
                    Rj[0][2] = cy * sp * cr + sy * sr
                    Rj[1][0] = sy * cp
                    Rj[1][1] = sy * sp * sr + cy * cr
                    Rj[1][2] = sy * sp * cr - cy * sr
                    Rj[2][0] = -sp
                    Rj[2][1] = cp * sr
                    Rj[2][2] = cp * cr
                    for a in range(3):
                        axes[f, j, a] = 0.0
                        p_W[Ch, f, a] = o[a] + A[a][0] * qp[f, q + 3] + A[a][1] * qp[f, q + 4] + A[a][2] * qp[f, q + 5]
                        origins[f, j, a] = p_W[Ch, f, a]
                for a in range(3):
                    for b in range(3):
                        R_W[Ch, f, a, b] = A[a][0] * Rj[0][b] + A[a][1] * Rj[1][b] + A[a][2] * Rj[2][b]


def marker_positions(const double[:, :, :, ::1] R_W, const double[:, :, ::1] p_W, const long[::1] bodies,
                     const double[:, ::1] p_BM, double[:, :, ::1] out) -> None:
    """out[f, m] = p_W[bodies[m], f] + R_W[bodies[m], f] @ p_BM[m]: markers (F, M, 3) on their bodies."""
    cdef Py_ssize_t F = out.shape[0], M = out.shape[1]
    cdef Py_ssize_t f, m, b, a
    with nogil:
        for f in range(F):
            for m in range(M):
                b = bodies[m]
                for a in range(3):
                    out[f, m, a] = (p_W[b, f, a] + R_W[b, f, a, 0] * p_BM[m, 0] + R_W[b, f, a, 1] * p_BM[m, 1]
                                    + R_W[b, f, a, 2] * p_BM[m, 2])
