"""Calibrated pinhole cameras with OpenCV distortion: projection (+ Jacobian), undistortion, rays,
and linear (DLT) triangulation.

Conventions: ``X_CW`` maps world to camera (``p_C = R_CW p_W + p_CW``, the OpenCV / anipose
``rotation`` and ``translation``); distortion ``(k1, k2, p1, p2, k3)``; pixels with the origin at the
centre of the top-left pixel, as OpenCV. Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from drakehand import _camera_kernel


@dataclass(frozen=True)
class Camera:
    """One calibrated camera.

    Attributes:
        name: camera label.
        K: (3, 3) intrinsic matrix (pixels).
        distortion: (5,) k1, k2, p1, p2, k3.
        R_CW: (3, 3) rotation world -> camera.
        p_CW: (3,) translation world -> camera (m): p_C = R_CW @ p_W + p_CW.
        image_size: (width, height) in pixels.
    """

    name: str
    K: np.ndarray
    distortion: np.ndarray
    R_CW: np.ndarray
    p_CW: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self):
        K = np.asarray(self.K, float)
        dist = np.asarray(self.distortion, float).ravel()
        R = np.asarray(self.R_CW, float)
        p = np.asarray(self.p_CW, float).ravel()
        where = f"camera '{self.name}'"
        if K.shape != (3, 3) or not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{where}: K: expected a 3x3 intrinsic matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] "
                             f"with fx, fy > 0, got {K.tolist()}")
        if K[0, 1] != 0:
            raise ValueError(f"{where}: K: skew K[0,1] = {K[0, 1]} is not supported (OpenCV's "
                             "projection and undistortion ignore it); expected 0")
        if dist.shape == (4,):
            dist = np.r_[dist, 0.0]
        if dist.shape != (5,):
            raise ValueError(f"{where}: distortion: expected 4 or 5 values (k1, k2, p1, p2[, k3]), "
                             f"got {dist.size}")
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"{where}: R_CW: expected a 3x3 rotation matrix, got {R.tolist()}")
        if p.shape != (3,):
            raise ValueError(f"{where}: p_CW: expected 3 values, got {p.size}")
        size = tuple(int(v) for v in self.image_size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"{where}: image_size: expected (width, height) > 0, got {self.image_size}")
        for name, value in (("K", K), ("distortion", dist), ("R_CW", R), ("p_CW", p)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "image_size", size)

    # ------------------------------------------------------------------------------------------
    @property
    def center_W(self) -> np.ndarray:
        """(3,) camera centre in world, m."""
        return -self.R_CW.T @ self.p_CW

    @property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4) K [R | t] (pixels; distortion not included)."""
        return self.K @ np.c_[self.R_CW, self.p_CW]

    def points_in_camera(self, p_W: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) camera-frame points (m)."""
        p_W = np.asarray(p_W, float)
        return (p_W.reshape(-1, 3) @ self.R_CW.T).reshape(p_W.shape) + self.p_CW

    def project(self, p_W: np.ndarray) -> np.ndarray:
        """(..., 3) world points (m) -> (..., 2) pixels, equal to ``cv2.projectPoints``.

        Points at or behind the camera plane (z <= 0) are projected as OpenCV does; use
        :meth:`in_front` to exclude them.
        """
        return self._project(self._check_points(p_W), jacobian=False)[0]

    def project_with_jacobian(self, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) and their Jacobian d uv / d p_W (..., 2, 3) in pixels per metre."""
        return self._project(self._check_points(p_W), jacobian=True)

    def in_front(self, p_W: np.ndarray, min_depth: float = 1e-6) -> np.ndarray:
        """(...,) True where the point is in front of the camera (depth > min_depth, m)."""
        return self.points_in_camera(p_W)[..., 2] > min_depth

    def _check_points(self, p_W) -> np.ndarray:
        p_W = np.asarray(p_W, float)
        if p_W.shape[-1:] != (3,):
            raise ValueError(f"p_W: expected shape (..., 3), got {p_W.shape}")
        return p_W

    def _project(self, p_W: np.ndarray, jacobian: bool):
        # (products with the 3x3 rotation as one (N, 3) @ (3, 3) product: far faster than a batch)
        p_C = (p_W.reshape(-1, 3) @ self.R_CW.T).reshape(p_W.shape) + self.p_CW
        inv_z = 1.0 / p_C[..., 2]
        xy = p_C[..., :2] * inv_z[..., None]
        distorted, J_d = _distort(xy, self.distortion)
        K = self.K
        u = K[0, 0] * distorted[..., 0] + K[0, 2]
        v = K[1, 1] * distorted[..., 1] + K[1, 2]
        uv = np.stack([u, v], axis=-1)
        if not jacobian:
            return uv, None
        # d uv / d xy = diag(fx, fy) @ J_d;  d xy / d p_C = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
        J_xy = J_d * np.array([K[0, 0], K[1, 1]])[:, None]
        J_C = np.empty(p_C.shape[:-1] + (2, 3))
        J_C[..., :, 0] = J_xy[..., :, 0] * inv_z[..., None]
        J_C[..., :, 1] = J_xy[..., :, 1] * inv_z[..., None]
        J_C[..., :, 2] = -(J_xy[..., :, 0] * xy[..., 0:1] + J_xy[..., :, 1] * xy[..., 1:2]) * inv_z[
            ..., None]
        return uv, (J_C.reshape(-1, 3) @ self.R_CW).reshape(J_C.shape)

    # ------------------------------------------------------------------------------------------
    def undistort(self, uv: np.ndarray, *, tolerance: float = 1e-12, max_iterations: int = 30
                  ) -> np.ndarray:
        """(..., 2) distorted pixels -> (..., 2) normalised image coordinates (x/z, y/z).

        Inverts the distortion by Newton's method on the exact distortion Jacobian, started at the
        distorted coordinates. NaN inputs stay NaN; points where the distortion cannot be inverted
        (beyond its fold, far outside the image) become NaN rather than a wrong value.
        """
        uv = np.asarray(uv, float)
        if uv.shape[-1:] != (2,):
            raise ValueError(f"uv: expected shape (..., 2), got {uv.shape}")
        K = self.K
        target = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1]], -1).reshape(-1, 2)
        xy = target.copy()  # (Newton per point, compiled)
        _camera_kernel.undistort_points(target, np.ascontiguousarray(self.distortion, float), tolerance,
                                        max_iterations, xy)
        return xy.reshape(uv.shape)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays through pixels (..., 2): origin (3,), the camera centre, and unit directions (..., 3)."""
        xy = self.undistort(uv)
        d_C = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d_W = d_C @ self.R_CW  # R_WC @ d_C for row vectors
        return self.center_W, d_W / np.linalg.norm(d_W, axis=-1, keepdims=True)


def _distort(xy: np.ndarray, distortion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV distortion of normalised coordinates (..., 2) and its Jacobian (..., 2, 2)."""
    k1, k2, p1, p2, k3 = distortion
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    J = np.empty(xy.shape[:-1] + (2, 2))
    J[..., 0, 0] = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    J[..., 0, 1] = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 1, 0] = J[..., 0, 1]
    J[..., 1, 1] = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    return np.stack([xd, yd], axis=-1), J


@dataclass(frozen=True)
class CameraRig:
    """Cameras in a fixed, explicit order (the order of the keypoint arrays' first axis)."""

    cameras: tuple[Camera, ...]
    names: tuple[str, ...] = field(init=False)

    def __post_init__(self):
        cameras = tuple(self.cameras)
        if not cameras:
            raise ValueError("CameraRig: expected at least one camera")
        names = tuple(c.name for c in cameras)
        if len(set(names)) != len(names):
            raise ValueError(f"CameraRig: camera names must be unique, got {list(names)}")
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "names", names)

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            return self.cameras[self.index(key)]
        return self.cameras[key]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown camera '{name}'; the rig has {list(self.names)}") from None

    def subset(self, names: Sequence[str]) -> "CameraRig":
        return CameraRig(tuple(self[n] for n in names))

    def project(self, p_W: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (n_cameras, ..., 2) pixels."""
        return np.stack([c.project(p_W) for c in self.cameras])

    def project_with_jacobian(self, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n_cameras, ..., 2) pixels and (n_cameras, ..., 2, 3) d uv / d p_W."""
        pairs = [c.project_with_jacobian(p_W) for c in self.cameras]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def in_front(self, p_W: np.ndarray) -> np.ndarray:
        """(n_cameras, ...) True where the point is in front of each camera."""
        return np.stack([c.in_front(p_W) for c in self.cameras])

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """(n_cameras, ..., 2) pixels -> normalised coordinates, camera by camera."""
        uv = np.asarray(uv, float)
        if uv.shape[0] != len(self):
            raise ValueError(f"uv: expected {len(self)} cameras on the first axis, got {uv.shape[0]}")
        return np.stack([c.undistort(x) for c, x in zip(self.cameras, uv)])

    @property
    def centers_W(self) -> np.ndarray:
        """(n_cameras, 3) camera centres in world, m."""
        return np.stack([c.center_W for c in self.cameras])

    def triangulate_dlt(self, uv: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """Linear (DLT) triangulation of points seen by several cameras.

        Args:
            uv: (n_cameras, ..., 2) pixels; NaN = not seen.
            weights: (n_cameras, ...) non-negative weights (e.g. confidences); 0 = not used.

        Returns:
            (..., 3) world points (m); NaN where fewer than 2 cameras have weight > 0.
        """
        uv = np.asarray(uv, float)
        C = len(self)
        if uv.shape[0] != C or uv.shape[-1] != 2:
            raise ValueError(f"uv: expected shape ({C}, ..., 2), got {uv.shape}")
        batch = uv.shape[1:-1]
        w = np.ones(uv.shape[:-1]) if weights is None else np.asarray(weights, float)
        if w.shape != uv.shape[:-1]:
            raise ValueError(f"weights: expected shape {uv.shape[:-1]}, got {w.shape}")
        xy = self.undistort(uv).reshape(C, -1, 2)
        w = np.where(np.isfinite(xy).all(axis=-1), w.reshape(C, -1), 0.0)
        w = np.clip(w, 0.0, None)
        xy = np.nan_to_num(xy)
        P = np.stack([np.c_[c.R_CW, c.p_CW] for c in self.cameras])  # (C, 3, 4) normalised
        # The smallest eigenvector of A^T A (the last right singular vector of A), A the rows
        # w (x P3 - P1) and w (y P3 - P2) of every camera (compiled, per point)
        X = np.empty((xy.shape[1], 4))
        _camera_kernel.dlt_nullvectors(np.ascontiguousarray(P, float), np.ascontiguousarray(xy, float),
                                       np.ascontiguousarray(w, float), X)
        enough = ((w > 0).sum(axis=0) >= 2) & (np.abs(X[:, 3]) > 1e-15)
        points = np.full((X.shape[0], 3), np.nan)
        points[enough] = X[enough, :3] / X[enough, 3:4]
        return points.reshape(batch + (3,))


def rig_changes(given: CameraRig, refined: CameraRig) -> np.ndarray:
    """(C, 3) each camera's change from ``given`` to ``refined`` (same order): rotation angle (deg),
    centre displacement (mm) and focal length fx (%)."""
    out = []
    for a, b in zip(given, refined):
        cosine = np.clip((np.trace(b.R_CW @ a.R_CW.T) - 1.0) / 2.0, -1.0, 1.0)
        out.append([np.degrees(np.arccos(cosine)), 1e3 * np.linalg.norm(b.center_W - a.center_W),
                    100.0 * (b.K[0, 0] / a.K[0, 0] - 1.0)])
    return np.array(out, float).reshape(len(given), 3)
