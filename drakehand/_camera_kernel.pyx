# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled passes of ``drakehand.camera_kernels`` (see there)."""

from libc.math cimport log1p, sqrt


cdef inline bint _image_point(const double[:, :, ::1] R, const double[:, ::1] t, const double[:, ::1] distortion,
                              Py_ssize_t c, double px, double py, double pz, double min_depth,
                              double* out) noexcept nogil:
    """Camera c's view of the world point p: out = [x, y, 1 / z, r^2, radial factor, x_d, y_d]
    (normalised, then distorted coordinates); False (out untouched) when p is not more than
    min_depth in front of it (or not finite)."""
    cdef double zc = R[c, 2, 0] * px + R[c, 2, 1] * py + R[c, 2, 2] * pz + t[c, 2]
    if not zc > min_depth:
        return False
    cdef double inv_z = 1.0 / zc
    cdef double x = (R[c, 0, 0] * px + R[c, 0, 1] * py + R[c, 0, 2] * pz + t[c, 0]) * inv_z
    cdef double y = (R[c, 1, 0] * px + R[c, 1, 1] * py + R[c, 1, 2] * pz + t[c, 1]) * inv_z
    cdef double k1 = distortion[c, 0], k2 = distortion[c, 1], p1 = distortion[c, 2], p2 = distortion[c, 3]
    cdef double k3 = distortion[c, 4]
    cdef double r2 = x * x + y * y
    cdef double radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    out[0], out[1], out[2], out[3], out[4] = x, y, inv_z, r2, radial
    out[5] = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    out[6] = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return True


def reprojection_pass(const double[:, :, ::1] p_W, const double[:, :, :, :] uv,
                      const double[:, :, ::1] weight, const double[:, :, ::1] R, const double[:, ::1] t,
                      const double[:, ::1] intrinsics, const double[:, ::1] distortion, int loss, double delta,
                      double min_depth, bint with_terms, double[:, :, :, ::1] JtJ, double[:, :, ::1] Jte) -> float:
    """sum w rho over the used observations; with_terms: per keypoint sum_c w rho' J^T J into JtJ
    (F, K, 3, 3) and sum_c w rho' J^T e into Jte (F, K, 3). loss: 0 huber, 1 cauchy, 2 none."""
    cdef Py_ssize_t C = weight.shape[0], F = weight.shape[1], K = weight.shape[2]
    cdef Py_ssize_t f, k, c
    cdef double d2 = delta * delta, total = 0.0
    cdef double px, py, pz, w, inv_z, x, y, r2, radial, xd, yd, ex, ey, s, rho, drho, root
    cdef double k1, k2, p1, p2, k3, fx, fy, d_radial, j00, j01, j10, j11
    cdef double c00, c01, c02, c10, c11, c12, u0, u1, u2, v0, v1, v2, g
    cdef double a00, a01, a02, a11, a12, a22, b0, b1, b2
    cdef double view[7]
    with nogil:
        for f in range(F):
            for k in range(K):
                px, py, pz = p_W[f, k, 0], p_W[f, k, 1], p_W[f, k, 2]
                a00 = a01 = a02 = a11 = a12 = a22 = 0.0
                b0 = b1 = b2 = 0.0
                for c in range(C):
                    w = weight[c, f, k]
                    if not w > 0.0:
                        continue
                    if not _image_point(R, t, distortion, c, px, py, pz, min_depth, view):
                        continue
                    x, y, inv_z, r2, radial, xd, yd = view[0], view[1], view[2], view[3], view[4], view[5], view[6]
                    k1, k2, p1, p2, k3 = (distortion[c, 0], distortion[c, 1], distortion[c, 2], distortion[c, 3],
                                          distortion[c, 4])
                    fx, fy = intrinsics[c, 0], intrinsics[c, 1]
                    ex = fx * xd + intrinsics[c, 2] - uv[c, f, k, 0]
                    ey = fy * yd + intrinsics[c, 3] - uv[c, f, k, 1]
                    s = ex * ex + ey * ey
                    if loss == 0:  # huber
                        if s <= d2:
                            rho, drho = s, 1.0
                        else:
                            root = sqrt(s)
                            rho, drho = 2.0 * delta * root - d2, delta / root
                    elif loss == 1:  # cauchy
                        rho, drho = d2 * log1p(s / d2), 1.0 / (1.0 + s / d2)
                    else:
                        rho, drho = s, 1.0
                    total += w * rho
                    if not with_terms:
                        continue
                    # J = diag(fx, fy) J_distortion [[1/z, 0, -x/z], [0, 1/z, -y/z]] R_CW
                    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
                    j00 = fx * (radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x)
                    j01 = fx * (2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y)
                    j10 = fy * (2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y)
                    j11 = fy * (radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x)
                    c00, c01, c02 = j00 * inv_z, j01 * inv_z, -(j00 * x + j01 * y) * inv_z
                    c10, c11, c12 = j10 * inv_z, j11 * inv_z, -(j10 * x + j11 * y) * inv_z
                    u0 = c00 * R[c, 0, 0] + c01 * R[c, 1, 0] + c02 * R[c, 2, 0]
                    u1 = c00 * R[c, 0, 1] + c01 * R[c, 1, 1] + c02 * R[c, 2, 1]
                    u2 = c00 * R[c, 0, 2] + c01 * R[c, 1, 2] + c02 * R[c, 2, 2]
                    v0 = c10 * R[c, 0, 0] + c11 * R[c, 1, 0] + c12 * R[c, 2, 0]
                    v1 = c10 * R[c, 0, 1] + c11 * R[c, 1, 1] + c12 * R[c, 2, 1]
                    v2 = c10 * R[c, 0, 2] + c11 * R[c, 1, 2] + c12 * R[c, 2, 2]
                    g = w * drho
                    a00 += g * (u0 * u0 + v0 * v0)
                    a01 += g * (u0 * u1 + v0 * v1)
                    a02 += g * (u0 * u2 + v0 * v2)
                    a11 += g * (u1 * u1 + v1 * v1)
                    a12 += g * (u1 * u2 + v1 * v2)
                    a22 += g * (u2 * u2 + v2 * v2)
                    b0 += g * (u0 * ex + v0 * ey)
                    b1 += g * (u1 * ex + v1 * ey)
                    b2 += g * (u2 * ex + v2 * ey)
                if with_terms:
                    JtJ[f, k, 0, 0] = a00
                    JtJ[f, k, 0, 1] = a01
                    JtJ[f, k, 0, 2] = a02
                    JtJ[f, k, 1, 0] = a01
                    JtJ[f, k, 1, 1] = a11
                    JtJ[f, k, 1, 2] = a12
                    JtJ[f, k, 2, 0] = a02
                    JtJ[f, k, 2, 1] = a12
                    JtJ[f, k, 2, 2] = a22
                    Jte[f, k, 0] = b0
                    Jte[f, k, 1] = b1
                    Jte[f, k, 2] = b2
    return total



def view_errors(const double[:, :, ::1] p_W, const double[:, :, :, :] uv, const double[:, :, ::1] R,
                const double[:, ::1] t, const double[:, ::1] intrinsics, const double[:, ::1] distortion,
                double min_depth, double[:, :, ::1] out) -> None:
    """out[c, f, k] = |project_c(p_W[f, k]) - uv[c, f, k]| (px), NaN where not finite or behind."""
    cdef Py_ssize_t C = out.shape[0], F = out.shape[1], K = out.shape[2]
    cdef Py_ssize_t f, k, c
    cdef double ex, ey
    cdef double view[7]
    cdef double nan = float("nan")
    with nogil:
        for c in range(C):
            for f in range(F):
                for k in range(K):
                    if not _image_point(R, t, distortion, c, p_W[f, k, 0], p_W[f, k, 1], p_W[f, k, 2], min_depth, view):
                        out[c, f, k] = nan
                        continue
                    ex = intrinsics[c, 0] * view[5] + intrinsics[c, 2] - uv[c, f, k, 0]
                    ey = intrinsics[c, 1] * view[6] + intrinsics[c, 3] - uv[c, f, k, 1]
                    out[c, f, k] = sqrt(ex * ex + ey * ey)


def undistort_points(const double[:, ::1] target, const double[::1] distortion, double tolerance,
                     int max_iterations, double[:, ::1] xy):
    """Per point, Newton's method on OpenCV's distortion (k1, k2, p1, p2, k3) from xy (N, 2), in
    place, to the distorted normalised ``target`` (N, 2): until both coordinates' errors are below
    ``tolerance`` or ``max_iterations`` steps. NaN where the point is not inverted: its distortion
    more than 1e-9 from the target or the distortion's Jacobian not positive there (beyond its
    fold), and for NaN input."""
    cdef Py_ssize_t N = target.shape[0], i
    cdef int iteration
    cdef double k1 = distortion[0], k2 = distortion[1], p1 = distortion[2], p2 = distortion[3], k3 = distortion[4]
    cdef double x, y, r2, radial, d_radial, ex, ey, j00, j01, j11, det
    cdef double nan = float("nan")
    with nogil:
        for i in range(N):
            x, y = xy[i, 0], xy[i, 1]
            iteration = 0
            while True:
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[i, 0]
                ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[i, 1]
                d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
                j00 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
                j01 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
                j11 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
                det = j00 * j11 - j01 * j01
                if iteration == max_iterations or not (ex >= tolerance or ex <= -tolerance or ey >= tolerance
                                                        or ey <= -tolerance):
                    break  # (converged, out of iterations, or NaN)
                x, y = x - (j11 * ex - j01 * ey) / det, y - (-j01 * ex + j00 * ey) / det
                iteration += 1
            if not (-1e-9 <= ex <= 1e-9 and -1e-9 <= ey <= 1e-9 and det > 0):
                x, y = nan, nan
            xy[i, 0], xy[i, 1] = x, y


def dlt_nullvectors(const double[:, :, ::1] P, const double[:, :, ::1] xy, const double[:, ::1] w,
                    double[:, ::1] X):
    """Per point n, X[n] (4,): the unit eigenvector of the smallest eigenvalue of A^T A, A the
    weighted DLT rows w (x P_3 - P_1), w (y P_3 - P_2) of every camera c (P (C, 3, 4) normalised
    projections, xy (C, N, 2) undistorted, w (C, N)); by cyclic Jacobi rotations on the 4 x 4
    matrix (exact to rounding; a LAPACK call per 4 x 4 matrix costs more than the whole rotation)."""
    cdef Py_ssize_t C = P.shape[0], N = xy.shape[1], n, c, i, j, p, q, sweep, smallest
    cdef double a[4][4]
    cdef double v[4][4]
    cdef double rx[4]
    cdef double ry[4]
    cdef double off, scale, theta, t, cs, sn, tau, apq, app, aqq, h, g
    with nogil:
        for n in range(N):
            for i in range(4):
                for j in range(4):
                    a[i][j] = 0.0
                    v[i][j] = 1.0 if i == j else 0.0
            for c in range(C):
                if not w[c, n] > 0:
                    continue
                for j in range(4):
                    rx[j] = w[c, n] * (xy[c, n, 0] * P[c, 2, j] - P[c, 0, j])
                    ry[j] = w[c, n] * (xy[c, n, 1] * P[c, 2, j] - P[c, 1, j])
                for i in range(4):
                    for j in range(4):
                        a[i][j] += rx[i] * rx[j] + ry[i] * ry[j]
            scale = a[0][0] + a[1][1] + a[2][2] + a[3][3]
            for sweep in range(50):
                off = 0.0
                for p in range(3):
                    for q in range(p + 1, 4):
                        off += a[p][q] * a[p][q]
                if not off > 1e-36 * scale * scale:  # (diagonal to rounding; also when all zero)
                    break
                for p in range(3):
                    for q in range(p + 1, 4):
                        apq = a[p][q]
                        if apq == 0.0:
                            continue
                        app, aqq = a[p][p], a[q][q]
                        theta = (aqq - app) / (2.0 * apq)
                        t = 1.0 / (abs(theta) + sqrt(theta * theta + 1.0))
                        if theta < 0:
                            t = -t
                        cs = 1.0 / sqrt(t * t + 1.0)
                        sn = t * cs
                        tau = sn / (1.0 + cs)
                        a[p][p] = app - t * apq
                        a[q][q] = aqq + t * apq
                        a[p][q] = a[q][p] = 0.0
                        for i in range(4):
                            if i != p and i != q:
                                g, h = a[i][p], a[i][q]
                                a[i][p] = a[p][i] = g - sn * (h + tau * g)
                                a[i][q] = a[q][i] = h + sn * (g - tau * h)
                        for i in range(4):
                            g, h = v[i][p], v[i][q]
                            v[i][p] = g - sn * (h + tau * g)
                            v[i][q] = h + sn * (g - tau * h)
            smallest = 0
            for i in range(1, 4):
                if a[i][i] < a[smallest][smallest]:
                    smallest = i
            for i in range(4):
                X[n, i] = v[i][smallest]
