"""MediaPipe Holistic on one video, run by the detector's own Python (``drakehand.detect.environment``):
``python mediapipe_worker.py VIDEO OUT.npz``. It imports numpy, OpenCV and mediapipe only, never
drakehand (which is not installed there).

Video mode (landmarks tracked from frame to frame), model complexity 1 (the one whose models ship in
the wheel), frames in file order. Writes, per frame (F frames):
- ``keypoints2d`` (F, 75, 2) px: the 33 BlazePose landmarks, then the person's right hand's 21 and
  left hand's 21 (MediaPipe's hand order); NaN where not found;
- ``depth`` (F, 75): MediaPipe's relative depth of each landmark (image-width units);
- ``pose_visibility`` (F, 33): the pose landmarks' visibility scores (hands have none);
- ``found`` (F, 3) bool: pose, right hand, left hand detected in the frame;
- ``pose_world`` (F, 33, 3) m: the pose in MediaPipe's hip-centred metric frame;
- ``fps``, ``video_size_wh``, ``mediapipe_version``.
Progress on stderr as ``progress <frames done> <frames expected>`` lines.
"""

import argparse
import sys

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("video")
    parser.add_argument("out")
    parser.add_argument("--progress-every", type=int, default=10)
    args = parser.parse_args()
    import cv2
    import mediapipe as mp

    capture = cv2.VideoCapture(args.video)
    if not capture.isOpened():
        print(f"error {args.video}: not a video OpenCV can read", file=sys.stderr, flush=True)
        return 2
    fps = capture.get(cv2.CAP_PROP_FPS)
    expected = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    scale = np.array([width, height], float)
    frames = []
    with mp.solutions.holistic.Holistic(static_image_mode=False, model_complexity=1,
                                        refine_face_landmarks=False) as holistic:
        while True:
            ok, image = capture.read()
            if not ok:
                break
            rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            rgb.flags.writeable = False
            result = holistic.process(rgb)
            points = np.full((75, 3), np.nan)
            visibility = np.full(33, np.nan)
            world = np.full((33, 3), np.nan)
            found = np.zeros(3, bool)
            for k, (landmarks, start) in enumerate(((result.pose_landmarks, 0), (result.right_hand_landmarks, 33),
                                                    (result.left_hand_landmarks, 54))):
                if landmarks is None:
                    continue
                found[k] = True
                values = np.array([(p.x, p.y, p.z) for p in landmarks.landmark])
                points[start:start + len(values)] = values
                if k == 0:
                    visibility[:] = [p.visibility for p in landmarks.landmark]
            if result.pose_world_landmarks is not None:
                world[:] = [(p.x, p.y, p.z) for p in result.pose_world_landmarks.landmark]
            frames.append((points, visibility, world, found))
            if len(frames) % args.progress_every == 0:
                print(f"progress {len(frames)} {expected}", file=sys.stderr, flush=True)
    capture.release()
    if not frames:
        print(f"error {args.video}: no frame could be read", file=sys.stderr, flush=True)
        return 2
    points = np.stack([f[0] for f in frames])
    np.savez_compressed(args.out, keypoints2d=points[..., :2] * scale, depth=points[..., 2],
                        pose_visibility=np.stack([f[1] for f in frames]), pose_world=np.stack([f[2] for f in frames]),
                        found=np.stack([f[3] for f in frames]), fps=np.array(fps),
                        video_size_wh=np.array([width, height]), mediapipe_version=np.array(mp.__version__))
    print(f"progress {len(frames)} {len(frames)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
