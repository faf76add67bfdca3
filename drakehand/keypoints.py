"""2D keypoints from several cameras: the ``Keypoints2D`` schema every reader returns.

Shape ``(n_cameras, n_frames, n_keypoints, 3)`` as (u, v, confidence), pixels. A missing keypoint
has u = v = NaN and confidence 0 (both forms are accepted on input and normalised). Confidences are
detector scores in [0, ``MAX_CONFIDENCE``]: detectors give scores a little above 1 (heatmap and
SimCC heads, OpenPose), which the methods count as 1 (:meth:`Keypoints2D.screened`); anything
larger is an error. Readers and writers of keypoint files are in :mod:`drakehand.io.keypoint_files`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pandas as pd

from drakehand.base.keypoint_maps import KeypointMap

if TYPE_CHECKING:  # only read (marker names, side; image sizes), never imported at run time
    from drakehand.camera import CameraRig
    from drakehand.model import ArmHandModel

MAX_CONFIDENCE = 10.0  # no detector gives scores near this: a larger value is a misread file
OUTSIDE_IMAGE_MARGIN = 0.1  # keypoints further than this fraction of the image size outside are rejected


@dataclass(frozen=True)
class Keypoints2D:
    """Keypoints of one recording from all cameras.

    Attributes:
        data: (n_cameras, n_frames, n_keypoints, 3) u, v (pixels), confidence.
        camera_names: (n_cameras,) labels, matching a CameraRig's order.
        keypoint_names: (n_keypoints,) labels.
        fps: frames per second.
    """

    data: np.ndarray
    camera_names: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    fps: float

    def __post_init__(self):
        data = np.array(self.data, dtype=float)  # a copy: the dataclass owns its array
        if data.ndim != 4 or data.shape[-1] != 3:
            raise ValueError(f"data: expected shape (n_cameras, n_frames, n_keypoints, 3), got "
                             f"{data.shape}")
        cameras, keypoints = tuple(map(str, self.camera_names)), tuple(map(str, self.keypoint_names))
        if len(cameras) != data.shape[0]:
            raise ValueError(f"camera_names: expected {data.shape[0]} names, got {len(cameras)}")
        if len(keypoints) != data.shape[2]:
            raise ValueError(f"keypoint_names: expected {data.shape[2]} names, got {len(keypoints)}")
        for label, names in (("camera_names", cameras), ("keypoint_names", keypoints)):
            if len(set(names)) != len(names):
                raise ValueError(f"{label}: names must be unique, got {list(names)}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps: expected a positive number, got {self.fps}")
        if data.shape[1] == 0:
            raise ValueError("data: expected at least one frame, got 0")
        conf = data[..., 2]
        if np.any(np.isnan(conf)):
            conf[np.isnan(conf)] = 0.0
        bad = (conf < 0) | (conf > MAX_CONFIDENCE) | ~np.isfinite(conf)
        if np.any(bad):
            c, f, k = (int(i[0]) for i in np.nonzero(bad))
            raise ValueError(f"confidence: expected scores in [0, {MAX_CONFIDENCE:g}], got {float(conf[c, f, k])!r} "
                             f"(camera '{cameras[c]}', frame {f}, keypoint '{keypoints[k]}'; "
                             f"{int(bad.sum())} such values)")
        missing = (conf <= 0) | ~np.isfinite(data[..., :2]).all(axis=-1)
        data[missing, :2] = np.nan
        data[missing, 2] = 0.0
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "camera_names", cameras)
        object.__setattr__(self, "keypoint_names", keypoints)
        object.__setattr__(self, "fps", float(self.fps))

    # ------------------------------------------------------------------------------------------
    @property
    def n_cameras(self) -> int:
        return self.data.shape[0]

    @property
    def n_frames(self) -> int:
        return self.data.shape[1]

    @property
    def n_keypoints(self) -> int:
        return self.data.shape[2]

    @property
    def uv(self) -> np.ndarray:
        """(C, F, K, 2) pixels, NaN where missing."""
        return self.data[..., :2]

    @property
    def confidence(self) -> np.ndarray:
        """(C, F, K) confidences, 0 where missing."""
        return self.data[..., 2]

    @property
    def times(self) -> np.ndarray:
        """(F,) seconds from the first frame."""
        return np.arange(self.n_frames) / self.fps

    def screened(self, rig: "CameraRig", *, margin: float = OUTSIDE_IMAGE_MARGIN
                 ) -> tuple["Keypoints2D", dict[str, np.ndarray]]:
        """The keypoints a method may use, with per-frame counts of what was set aside.

        Keypoints outside their camera's image by more than ``margin`` times its width or height
        are rejected (a detection at 1e6 px is no detection); scores above 1 count as 1.

        Args:
            rig: the cameras, in this object's camera order (their image sizes are used).

        Returns:
            the screened keypoints and (F,) counts over cameras and keypoints:
            "n_rejected_outside_image" and "n_confidence_clipped".
        """
        if tuple(rig.names) != self.camera_names:
            raise ValueError(f"keypoints cameras {list(self.camera_names)} differ from the rig's "
                             f"{list(rig.names)}")
        size = np.array([camera.image_size for camera in rig], float)[:, None, None, :]  # (C,1,1,2)
        uv = self.uv
        with np.errstate(invalid="ignore"):
            outside = ((uv < -margin * size) | (uv > (1 + margin) * size)).any(axis=-1)
        outside &= self.observed()
        clipped = self.confidence > 1.0
        data = self.data.copy()
        data[outside] = [np.nan, np.nan, 0.0]
        data[..., 2] = np.minimum(data[..., 2], 1.0)
        counts = {"n_rejected_outside_image": outside.sum(axis=(0, 2)).astype(float),
                  "n_confidence_clipped": (clipped & ~outside).sum(axis=(0, 2)).astype(float)}
        return Keypoints2D(data, self.camera_names, self.keypoint_names, self.fps), counts

    def check_usable(self, rig: "CameraRig", min_confidence: float, name: str) -> None:
        """Refuse keypoints no method can use, naming the likely cause: none observed, every one in
        [0, 1] (normalised coordinates, as MediaPipe writes them), none with confidence
        >= ``min_confidence``, or such keypoints in fewer than two cameras.

        Raises:
            ValueError: ``"recording '<name>': ..."``.
        """
        uv = self.uv
        seen = self.observed() & np.isfinite(uv).all(axis=-1)  # (C, F, K)
        if not seen.any():
            raise ValueError(f"recording '{name}': no keypoint observed in any camera or frame")
        points = uv[seen]
        if points.min() >= -0.01 and points.max() <= 1.01 and min(min(c.image_size) for c in rig) > 2:
            width, height = rig.cameras[0].image_size
            raise ValueError(f"recording '{name}': every keypoint lies in [0, 1]: normalised coordinates (as "
                             f"MediaPipe writes them)? Keypoints are read in pixels of the calibrated images "
                             f"({width}x{height} for '{rig.names[0]}'): multiply u by the width and v by the height")
        usable = self.observed(min_confidence) & seen
        if not usable.any():
            raise ValueError(f"recording '{name}': no keypoint has confidence >= {min_confidence:g} (the highest is "
                             f"{self.confidence[seen].max():.3g}): the detector's scores on another scale? "
                             "(min_confidence of [two_stage.triangulation] and [end_to_end])")
        cameras = [rig.names[c] for c in range(len(rig)) if usable[c].any()]
        if len(cameras) < 2:
            raise ValueError(f"recording '{name}': only camera '{cameras[0]}' has keypoints with confidence >= "
                             f"{min_confidence:g}: triangulating a point, or fixing its depth, needs two cameras")

    def observed(self, min_confidence: float = 0.0) -> np.ndarray:
        """(C, F, K) True where a keypoint is present with confidence >= min_confidence."""
        return (self.confidence > 0) & (self.confidence >= min_confidence)

    def with_min_confidence(self, min_confidence: float) -> "Keypoints2D":
        """A copy where keypoints with confidence below ``min_confidence`` are missing."""
        data = self.data.copy()
        data[~self.observed(min_confidence)] = [np.nan, np.nan, 0.0]
        return Keypoints2D(data, self.camera_names, self.keypoint_names, self.fps)

    def select(self, *, cameras: Sequence[str] | None = None,
               keypoints: Sequence[str] | None = None,
               frames: slice | Sequence[int] | None = None) -> "Keypoints2D":
        """A subset by camera names, keypoint names and frame indices (in the given order)."""
        ci = _positions(self.camera_names, cameras, "camera")
        ki = _positions(self.keypoint_names, keypoints, "keypoint")
        fi = np.arange(self.n_frames)[frames] if frames is not None else np.arange(self.n_frames)
        data = self.data[ci][:, fi][:, :, ki]
        return Keypoints2D(data, tuple(self.camera_names[i] for i in ci),
                           tuple(self.keypoint_names[i] for i in ki), self.fps)

    def to_markers(self, model: "ArmHandModel", keypoint_map: KeypointMap) -> "Keypoints2D":
        """Rename and reorder into the model's markers: (C, F, model.n_markers, 3).

        The map's correspondence for the model's side is used (:meth:`KeypointMap.for_model`), so
        a left-arm model takes the left arm's keypoints and the two-arm model both sides'. Markers
        without an input keypoint in the map (or absent from these keypoints) are missing. A shipped
        map by name: ``to_markers(model, load_keypoint_map("coco_wholebody133"))``
        (:func:`drakehand.io.keypoint_maps.load_keypoint_map`).

        Raises:
            TypeError: if ``keypoint_map`` is not a :class:`KeypointMap` (e.g. a convention's name).
            ValueError: if none of the map's input keypoints for that side are present.
        """
        if not isinstance(keypoint_map, KeypointMap):
            raise TypeError(f"to_markers: expected a KeypointMap, got {type(keypoint_map).__name__} "
                            f"{keypoint_map!r} (a shipped map by name: load_keypoint_map({keypoint_map!r}))")
        kmap = keypoint_map
        mapping = kmap.for_model(model)
        index = {n: i for i, n in enumerate(self.keypoint_names)}
        marker_names = model.marker_names
        out = np.full((self.n_cameras, self.n_frames, len(marker_names), 3), np.nan)
        out[..., 2] = 0.0
        found = 0
        for m, marker in enumerate(marker_names):
            source = mapping.get(marker)
            if source is not None and source in index:
                out[:, :, m] = self.data[:, :, index[source]]
                found += 1
        if found == 0:
            raise ValueError(f"keypoint map '{kmap.name}' ({model.side}): none of its input "
                             f"keypoints are in these keypoints {list(self.keypoint_names[:6])}...")
        return Keypoints2D(out, self.camera_names, tuple(marker_names), self.fps)

    @classmethod
    def merge_observations(cls, *parts: "Keypoints2D") -> "Keypoints2D":
        """Combine keypoints of the same cameras, frames and names (e.g. body and hand detectors
        mapped onto model markers): each keypoint comes from the first part that observed it."""
        first = parts[0]
        for other in parts[1:]:
            if (other.camera_names, other.keypoint_names) != (first.camera_names, first.keypoint_names) \
                    or other.n_frames != first.n_frames or other.fps != first.fps:
                raise ValueError("merge_observations: parts must share cameras, keypoint names, "
                                 "frame count and fps")
        data = first.data.copy()
        for other in parts[1:]:
            fill = ~(data[..., 2] > 0) & other.observed()
            data[fill] = other.data[fill]
        return cls(data, first.camera_names, first.keypoint_names, first.fps)

    def to_dataframe(self) -> pd.DataFrame:
        """Tidy table: one row per observed (camera, frame, keypoint)."""
        c, f, k = np.nonzero(self.observed())
        return pd.DataFrame({
            "camera": np.array(self.camera_names)[c], "frame": f,
            "keypoint": np.array(self.keypoint_names)[k],
            "u": self.data[c, f, k, 0], "v": self.data[c, f, k, 1],
            "confidence": self.data[c, f, k, 2]})


# -------------------------------------------------------------------------------------------------
def _positions(names: tuple[str, ...], wanted, kind: str) -> np.ndarray:
    if wanted is None:
        return np.arange(len(names))
    lookup = {n: i for i, n in enumerate(names)}
    missing = [w for w in wanted if w not in lookup]
    if missing:
        raise ValueError(f"unknown {kind}(s) {missing}; have {list(names)}")
    return np.array([lookup[w] for w in wanted], int)

