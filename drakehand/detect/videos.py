"""Each camera's video through MediaPipe Holistic (in the detector's own environment), then one
recording's keypoints in the package's format.

Synchronisation: frames are matched by index. Recording frame ``f`` is frame ``f + offset`` of a
camera's video (``offsets``: a positive offset skips that camera's first frames, a negative one
starts it later). The recording is as long as the longest camera's. Frames a camera does not have
are missing there (NaN), never filled.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Mapping, Sequence, get_args

import numpy as np

from drakehand.base.options import check_choice
from drakehand.detect.environment import detector_python
from drakehand.io.keypoint_files import DEFAULT_CONFIDENCE, write_npz
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D

CONVENTION = "mediapipe_holistic75"  # the keypoint map of what is written
WORKER = Path(__file__).with_name("mediapipe_worker.py")
N_POSE = 33
Solution = Literal["holistic", "hands"]
SOLUTIONS = get_args(Solution)


@dataclass(frozen=True)
class CameraDetections:
    """One camera's detector output (F frames): ``keypoints2d`` (F, 75, 2) px (NaN: not found),
    ``pose_visibility`` (F, 33), ``found`` (F, 3) pose / right hand / left hand, ``fps``, the raw
    file it was read from, and ``hand_score`` (F, 2) the right and left hands' scores (NaN where
    the detector gives none)."""

    camera: str
    keypoints2d: np.ndarray
    pose_visibility: np.ndarray
    found: np.ndarray
    fps: float
    raw: Path | None
    hand_score: np.ndarray | None = None


def detect_videos(videos: Sequence[str | Path], out: str | Path, *, camera_names: Sequence[str] | None = None,
                  offsets: Mapping[str, int] | None = None, environment: str | Path | None = None,
                  solution: Solution = "holistic", max_hands: int = 2, mirrored: bool = False,
                  progress: bool = True, jobs: int | None = None) -> Path:
    """MediaPipe Holistic (``solution`` "hands": MediaPipe Hands alone, for videos of hands without
    a body, at most ``max_hands``, each put on the person's side from its handedness, a second hand
    called the same side on the other; ``mirrored``: the videos are mirror images) on each camera's
    video; writes ``<out>/keypoints.npz`` (the package's .npz, keypoints named as in the
    ``mediapipe_holistic75`` map: read it with that keypoint map) and each camera's whole output as
    ``<out>/<camera>.<solution>.npz``. Returns the keypoints path.

    Confidence: a pose landmark's visibility score; a hand landmark's is its hand's handedness
    score with Hands, ``DEFAULT_CONFIDENCE`` with Holistic (which scores neither hand landmarks nor
    hands) where the hand was found.
    ``camera_names``: default the videos' file names without extension. ``environment``: the
    detector's environment (``drakehand.detect.environment``; created when missing). ``jobs``:
    cameras detected at once, each in its own detector process (default: one per core, at most
    one per video; 2 on 2 cores take 0.64 of the time of one after the other).

    Raises:
        ValueError: naming the video for one that cannot be read, or whose frame rate differs.
    """
    videos = [Path(v) for v in videos]
    names = list(camera_names) if camera_names is not None else [v.stem for v in videos]
    if len(names) != len(videos) or len(set(names)) != len(names):
        raise ValueError(f"camera_names: expected {len(videos)} distinct names, got {names}")
    unknown = sorted(set(offsets or {}) - set(names))
    if unknown:
        raise ValueError(f"offsets: cameras {unknown} are not among {names}")
    for video in videos:
        if not video.is_file():
            raise ValueError(f"{video}: no such video file")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_choice("solution", solution, Solution)
    jobs = min(len(videos), os.cpu_count() or 1) if jobs is None else jobs
    if jobs < 1:
        raise ValueError(f"jobs: expected >= 1, got {jobs}")
    python = detector_python(environment)

    def one(k: int) -> CameraDetections:
        return detect_video(python, videos[k], names[k], out / f"{names[k]}.{solution}.npz", progress,
                            solution=solution, max_hands=max_hands, mirrored=mirrored, position=k)

    with ThreadPoolExecutor(max_workers=jobs) as pool:  # threads waiting on detector processes
        detections = list(pool.map(one, range(len(videos))))
    keypoints = combine_cameras(detections, offsets or {})
    return write_npz(keypoints, out / "keypoints.npz")


def combine_cameras(detections: Sequence[CameraDetections], offsets: Mapping[str, int]) -> Keypoints2D:
    """The cameras' detections as one recording, frames matched by index with ``offsets`` (see the
    module's docstring): (n_cameras, n_frames, 75, 3) u, v px and confidence, NaN where missing."""
    rates = {round(d.fps, 3) for d in detections}
    if len(rates) != 1:
        raise ValueError("videos: frame rates differ (" + ", ".join(f"{d.raw}: {d.fps:g}" for d in detections)
                         + "); the cameras must be synchronised at one rate")
    shifted = []
    for d in detections:
        offset = int(offsets.get(d.camera, 0))
        uv, confidence = d.keypoints2d, np.full(d.keypoints2d.shape[:2], np.nan)
        confidence[:, :N_POSE] = d.pose_visibility
        scores = d.hand_score if d.hand_score is not None else np.full((len(uv), 2), np.nan)
        scores = np.where(np.isfinite(scores), scores, DEFAULT_CONFIDENCE)
        confidence[:, N_POSE:N_POSE + 21] = scores[:, :1]
        confidence[:, N_POSE + 21:] = scores[:, 1:]
        frame = np.concatenate([uv, confidence[..., None]], axis=-1)
        frame[~np.isfinite(uv).all(axis=-1)] = np.nan
        shifted.append(frame[offset:] if offset >= 0 else
                       np.concatenate([np.full((-offset, *frame.shape[1:]), np.nan), frame]))
    n_frames = max(len(s) for s in shifted)
    if n_frames == 0:
        raise ValueError("offsets: leave no frame of any camera")
    data = np.full((len(shifted), n_frames, *shifted[0].shape[1:]), np.nan)
    for c, s in enumerate(shifted):
        data[c, :len(s)] = s
    names = load_keypoint_map(CONVENTION).keypoints
    return Keypoints2D(data, tuple(d.camera for d in detections), tuple(names), float(detections[0].fps))


def read_camera_detections(path: str | Path, camera: str) -> CameraDetections:
    """A camera's detector output as the worker wrote it (``mediapipe_worker.py``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            return CameraDetections(camera, f["keypoints2d"], f["pose_visibility"], f["found"], float(f["fps"]), path,
                                    f["hand_score"] if "hand_score" in f.files else None)
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{path}: not a detector output file ({error})") from None


def detect_video(python: Path, video: Path, camera: str, raw: Path, progress: bool = True, *,
                 solution: Solution = "holistic", max_hands: int = 2, mirrored: bool = False,
                 position: int = 0) -> CameraDetections:
    """MediaPipe Holistic or Hands (see ``detect_videos``) on one video by the detector
    environment's ``python`` (``mediapipe_worker.py``), its progress shown as a bar (on line
    ``position`` of the terminal, for cameras detected at once), its whole output written to
    ``raw`` (atomically)."""
    from tqdm import tqdm

    environment = {**os.environ, "GLOG_minloglevel": "2", "TF_CPP_MIN_LOG_LEVEL": "2"}
    with tempfile.TemporaryDirectory(dir=raw.parent) as folder:
        partial = Path(folder) / raw.name
        command = [str(python), str(WORKER), str(video), str(partial), "--solution", solution,
                   "--max-hands", str(max_hands)] + (["--mirrored"] if mirrored else [])
        worker = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                                  env=environment)
        bar, errors = None, []
        for line in worker.stderr:
            words = line.split()
            if words[:1] == ["progress"] and len(words) == 3:
                if bar is None:
                    bar = tqdm(total=max(int(words[2]), 1), desc=camera, unit="frame", disable=not progress,
                               position=position)
                bar.update(int(words[1]) - bar.n)
            elif words[:1] == ["error"]:
                errors.append(line.strip()[len("error "):])
            elif line.strip():
                errors.append(line.strip())
        if bar is not None:
            bar.close()
        if worker.wait() != 0 or not partial.exists():
            reason = next((e for e in errors if e.startswith(str(video))), errors[-1] if errors else "no output")
            raise ValueError(f"{video}: the detector failed: {reason}")
        os.replace(partial, raw)
    return read_camera_detections(raw, camera)
