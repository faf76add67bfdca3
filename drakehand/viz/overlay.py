"""Reprojected model markers and skeletons drawn on a camera's video frames (OpenCV), one colour
per method, written as MP4 and as PNG frames; on a blank canvas of the camera's size when there is
no video. Optionally the observed keypoints as small crosses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from drakehand.base.atomic_files import atomic_write, atomic_write_bytes
from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.reprojection import project_markers
from drakehand.result import Reconstruction

# BGR colours (OpenCV): end-to-end blue, two-stage orange, truth green, keypoints white
BGR = {"end_to_end": (180, 119, 31), "two_stage": (14, 127, 255), "truth": (44, 160, 44),
       "keypoints": (255, 255, 255)}

SKELETON = (
    ("sternum", "clavicle"), ("clavicle", "shoulder"), ("shoulder", "elbow_lateral"),
    ("shoulder", "elbow_medial"), ("elbow_lateral", "wrist_radial"), ("elbow_medial", "wrist_ulnar"),
    ("wrist_radial", "wrist"), ("wrist_ulnar", "wrist"),
    ("wrist", "thumb_cmc"), ("thumb_cmc", "thumb_mcp"), ("thumb_mcp", "thumb_ip"), ("thumb_ip", "thumb_tip"),
) + tuple(pair for f in ("index", "middle", "ring", "little") for pair in (
    ("wrist", f"{f}_mcp"), (f"{f}_mcp", f"{f}_pip"), (f"{f}_pip", f"{f}_dip"), (f"{f}_dip", f"{f}_tip")))


def model_skeleton(model: ArmHandModel) -> tuple[tuple[str, str], ...]:
    """:data:`SKELETON` (one-arm marker names) on every side of ``model``, in its marker names."""
    out = []
    for side in model.sides:
        for a, b in SKELETON:
            try:
                pair = (model.marker_name(side, a), model.marker_name(side, b))
            except ValueError:
                continue
            if pair not in out:
                out.append(pair)
    return tuple(out)


def draw_frame(image: np.ndarray, layers: Mapping[str, np.ndarray], marker_names: Sequence[str], *,
               keypoints: np.ndarray | None = None, thickness: int = 2,
               skeleton: Sequence[tuple[str, str]] = SKELETON) -> np.ndarray:
    """Draw on a copy of ``image`` (H, W, 3) uint8 BGR.

    Args:
        layers: label -> (K, 2) pixels of ``marker_names`` (NaN = not drawn); colour from BGR.
        keypoints: (K, 2) observed keypoints, drawn as crosses.
        skeleton: pairs of marker names joined by lines (default the one-arm model's; see
            :func:`model_skeleton`).
    """
    out = image.copy()
    index = {n: i for i, n in enumerate(marker_names)}
    for label, uv in layers.items():
        color = BGR.get(label, (200, 200, 200))
        for a, b in skeleton:
            if a in index and b in index:
                p, q = uv[index[a]], uv[index[b]]
                if np.isfinite(p).all() and np.isfinite(q).all():
                    cv2.line(out, _pt(p), _pt(q), color, thickness, cv2.LINE_AA)
        for p in uv:
            if np.isfinite(p).all():
                cv2.circle(out, _pt(p), thickness + 2, color, -1, cv2.LINE_AA)
    if keypoints is not None:
        for p in keypoints:
            if np.isfinite(p).all():
                cv2.drawMarker(out, _pt(p), BGR["keypoints"], cv2.MARKER_CROSS, 8, 1, cv2.LINE_AA)
    return out


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def write_overlay(layers: Mapping[str, np.ndarray], marker_names: Sequence[str],
                  image_size: tuple[int, int], out_mp4: str | Path, *, fps: float,
                  video: str | Path | None = None, keypoints: np.ndarray | None = None,
                  png_frames: Sequence[int] = (), png_folder: str | Path | None = None,
                  crop: tuple[int, int, int, int] | None = None,
                  skeleton: Sequence[tuple[str, str]] = SKELETON) -> dict:
    """Write an MP4 (and PNGs of ``png_frames``) of the overlays through all frames.

    Args:
        layers: label -> (F, K, 2) pixels per frame.
        image_size: (width, height) of the camera (the canvas when there is no video).
        video: the camera's video; frames beyond its end are drawn on a blank canvas.
        keypoints: (F, K, 2) observed keypoints.
        crop: (x, y, w, h) region of interest written instead of the whole frame.
        skeleton: pairs of marker names joined by lines (see :func:`draw_frame`).

    Returns:
        {"mp4": path, "png": [paths], "frames": n}
    """
    width, height = image_size
    n_frames = next(iter(layers.values())).shape[0]
    capture = cv2.VideoCapture(str(video)) if video is not None else None
    if capture is not None and not capture.isOpened():
        raise ValueError(f"{video}: cannot be opened as a video")
    x0, y0, w, h = crop or (0, 0, width, height)
    frames = []
    for f in range(n_frames):
        image = None
        if capture is not None:
            ok, image = capture.read()
            if not ok:
                image = None
            elif image.shape[1] != width or image.shape[0] != height:
                image = cv2.resize(image, (width, height))
        if image is None:
            image = np.full((height, width, 3), 40, np.uint8)
        drawn = draw_frame(image, {k: v[f] for k, v in layers.items()}, marker_names,
                           keypoints=None if keypoints is None else keypoints[f], skeleton=skeleton)
        frames.append(drawn[y0:y0 + h, x0:x0 + w])
    if capture is not None:
        capture.release()

    def write_video(path: Path):
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not writer.isOpened():
            raise ValueError(f"{out_mp4}: OpenCV cannot write MP4 video here")
        for frame in frames:
            writer.write(frame)
        writer.release()

    out_mp4 = Path(out_mp4)
    atomic_write(out_mp4.with_suffix(".mp4"), lambda p: _write_mp4(write_video, p))
    pngs = []
    folder = Path(png_folder) if png_folder is not None else out_mp4.parent
    for f in png_frames:
        ok, data = cv2.imencode(".png", frames[f])
        pngs.append(atomic_write_bytes(folder / f"{out_mp4.stem}_{f:05d}.png", data.tobytes()))
    return {"mp4": out_mp4.with_suffix(".mp4"), "png": pngs, "frames": n_frames}


def _write_mp4(write_video, temporary: Path) -> None:
    """OpenCV picks the container from the extension: write to <temp>.mp4, move onto <temp>."""
    with_suffix = temporary.with_name(temporary.name + ".mp4")
    write_video(with_suffix)
    with_suffix.replace(temporary)


def overlay_reconstructions(model: ArmHandModel, rig: CameraRig, camera: str,
                            results: Sequence[Reconstruction], recording: str, out_mp4: str | Path,
                            *, video: str | Path | None = None,
                            keypoints: Keypoints2D | None = None, png_frames: Sequence[int] = (),
                            crop=None) -> dict:
    """Overlay of reconstructions of one recording on one camera."""
    c = rig.index(camera)
    names = model.marker_names
    layers = {}
    for result in results:
        fit = result.recording(recording)
        layers[result.method] = project_markers(model, rig.subset([camera]), fit.coordinates,
                                                result.scales, result.offsets, names)[0]
    observed = None
    if keypoints is not None:
        observed = np.full((keypoints.n_frames, len(names), 2), np.nan)
        for k, name in enumerate(keypoints.keypoint_names):
            if name in names:
                uv = np.where(keypoints.observed(0.25)[c, :, k, None], keypoints.uv[c, :, k], np.nan)
                observed[:, names.index(name)] = uv
    fps = 1.0 / float(np.median(np.diff(results[0].recording(recording).times)))
    return write_overlay(layers, names, rig[camera].image_size, out_mp4, fps=fps, video=video,
                         keypoints=observed, png_frames=png_frames, crop=crop,
                         skeleton=model_skeleton(model))
