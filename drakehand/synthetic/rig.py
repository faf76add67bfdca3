"""A synthetic camera rig: cameras on a ring around and above a seated participant."""

from __future__ import annotations

import numpy as np

from drakehand.camera import Camera, CameraRig

WORKSPACE_CENTER_W = np.array([0.30, -0.22, 0.95])  # where the right hand works, m


def make_rig(n_cameras: int = 8, *, image_size: tuple[int, int] = (2048, 1536), seed: int = 0,
             target_W: np.ndarray = WORKSPACE_CENTER_W) -> CameraRig:
    """Cameras on a ring around and above a seated participant, aimed at the hand's workspace
    (2048x1536, focal length about 1700 px as with 6 mm lenses, mild radial distortion)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    cameras = []
    for i in range(n_cameras):
        azimuth = 2 * np.pi * i / n_cameras + rng.uniform(-0.15, 0.15) + np.pi / n_cameras
        radius = rng.uniform(1.2, 1.6)
        height = rng.uniform(1.6, 2.2)
        center = target_W + np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), 0.0])
        center[2] = height
        R_CW = _look_at(center, target_W + rng.normal(scale=0.05, size=3))
        f = 1700.0 * rng.uniform(0.95, 1.05)
        K = np.array([[f, 0.0, image_size[0] / 2 + rng.uniform(-20, 20)],
                      [0.0, f * rng.uniform(0.998, 1.002), image_size[1] / 2 + rng.uniform(-20, 20)],
                      [0.0, 0.0, 1.0]])
        distortion = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.05, 0.05),
                               rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0])
        cameras.append(Camera(name=f"cam_{i + 1}", K=K, distortion=distortion, R_CW=R_CW,
                              p_CW=-R_CW @ center, image_size=image_size))
    return CameraRig(tuple(cameras))


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_CW of an OpenCV camera at ``center`` looking at ``target`` with world z up in the image."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])
