"""Every person a detector returned in each camera and frame: the ``Instances2D`` schema.

Shape ``(n_cameras, n_frames, n_instances, n_keypoints, 3)`` as (u, v, confidence), pixels, in the
files' order: ``n_instances`` is the most people any camera-frame holds, and a camera-frame with
fewer has the rest absent (every keypoint missing: u = v = NaN, confidence 0). The order of the
instances is the detector's, which is not stable from frame to frame and says nothing of who is
who. One person is chosen per camera and frame (:meth:`Instances2D.keypoints`): by index, by the
highest mean score (:meth:`Instances2D.best`), or across views and time
(:func:`drakehand.association.associate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand.keypoints import Keypoints2D

ABSENT = -1  # a camera-frame where no instance is chosen


@dataclass(frozen=True)
class Instances2D:
    """All detected people of one recording.

    Attributes:
        data: (n_cameras, n_frames, n_instances, n_keypoints, 3) u, v (pixels), confidence.
        camera_names: (n_cameras,) labels.
        keypoint_names: (n_keypoints,) labels.
        fps: frames per second.
    """

    data: np.ndarray
    camera_names: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    fps: float

    def __post_init__(self):
        data = np.array(self.data, dtype=float)
        if data.ndim != 5 or data.shape[-1] != 3:
            raise ValueError(f"data: expected shape (n_cameras, n_frames, n_instances, n_keypoints, 3), got "
                             f"{data.shape}")
        cameras = tuple(map(str, self.camera_names))
        if len(cameras) != data.shape[0]:
            raise ValueError(f"camera_names: expected {data.shape[0]} names, got {len(cameras)}")
        if data.shape[2] == 0:
            raise ValueError("data: expected at least one instance slot, got 0")
        C, F, P, K = data.shape[:4]
        # the schema's checks (names, scores, missing keypoints) are the keypoints' own, on every instance
        flat = Keypoints2D(data.transpose(0, 2, 1, 3, 4).reshape(C * P, F, K, 3),
                           tuple(f"{c}#{p}" for c in cameras for p in range(P)), self.keypoint_names, self.fps)
        data = np.ascontiguousarray(flat.data.reshape(C, P, F, K, 3).transpose(0, 2, 1, 3, 4))
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "camera_names", cameras)
        object.__setattr__(self, "keypoint_names", flat.keypoint_names)
        object.__setattr__(self, "fps", flat.fps)

    @classmethod
    def of(cls, keypoints: Keypoints2D) -> "Instances2D":
        """One person per camera-frame (where anything is observed)."""
        return cls(keypoints.data[:, :, None], keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)

    @property
    def n_cameras(self) -> int:
        return self.data.shape[0]

    @property
    def n_frames(self) -> int:
        return self.data.shape[1]

    @property
    def present(self) -> np.ndarray:
        """(C, F, P) True where the instance has an observed keypoint."""
        return (self.data[..., 2] > 0).any(axis=-1)

    @property
    def counts(self) -> np.ndarray:
        """(C, F) people detected in each camera-frame."""
        return self.present.sum(axis=-1)

    def best(self) -> np.ndarray:
        """(C, F) the instance of highest mean score over all its keypoints (undetected ones count
        0), ``ABSENT`` where there is none; the first of equals."""
        score = np.where(self.present, self.data[..., 2].mean(axis=-1), -1.0)
        return np.where(self.present.any(axis=-1), score.argmax(axis=-1), ABSENT)

    def index(self, i: int) -> np.ndarray:
        """(C, F) the ``i``-th instance of each camera-frame (the files' order), ``ABSENT`` beyond."""
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0:
            raise ValueError(f"person: expected an index >= 0, got {i!r}")
        if i >= self.data.shape[2]:
            return np.full(self.data.shape[:2], ABSENT)
        return np.where(self.present[:, :, i], i, ABSENT)

    def keypoints(self, choice: np.ndarray) -> Keypoints2D:
        """The chosen instance of each camera-frame, (C, F) indices (``ABSENT``: missing), as keypoints."""
        choice = np.asarray(choice)
        if choice.shape != self.data.shape[:2]:
            raise ValueError(f"choice: expected shape {self.data.shape[:2]}, got {choice.shape}")
        c, f = np.indices(choice.shape)
        data = self.data[c, f, np.maximum(choice, 0)].copy()
        data[choice < 0] = [np.nan, np.nan, 0.0]
        return Keypoints2D(data, self.camera_names, self.keypoint_names, self.fps)

    def select(self, cameras) -> "Instances2D":
        """The instances of ``cameras`` (names), in that order."""
        index = [self.camera_names.index(c) for c in cameras]
        return Instances2D(self.data[index], tuple(cameras), self.keypoint_names, self.fps)

    def renamed(self, camera_names) -> "Instances2D":
        return Instances2D(self.data, tuple(camera_names), self.keypoint_names, self.fps)
