"""MediaPipe Holistic (or Hands) on one video, run by the detector's own Python
(``drakehand.detect.environment``): ``python mediapipe_worker.py VIDEO OUT.npz [--solution hands]``.
It imports numpy, OpenCV and mediapipe only, never drakehand (which is not installed there).

Video mode (landmarks tracked from frame to frame), model complexity 1 (the one whose models ship in
the wheel), frames in file order. ``--solution hands``: MediaPipe Hands alone (for videos of hands
without a body; ``--max-hands``), each hand put on the person's side from MediaPipe's handedness,
which assumes a mirrored image (``--mirrored`` for one that is); a second hand called the same side
goes to the other slot (the fit's reading then puts every hand on the side its 3D track supports,
``drakehand.hand_sides``). Writes, per frame (F frames):
- ``keypoints2d`` (F, 75, 2) px: the 33 BlazePose landmarks, then the person's right hand's 21 and
  left hand's 21 (MediaPipe's hand order); NaN where not found;
- ``depth`` (F, 75): MediaPipe's relative depth of each landmark (image-width units);
- ``pose_visibility`` (F, 33): the pose landmarks' visibility scores (NaN with Hands);
- ``hand_score`` (F, 2): Hands' handedness score of the right and left hand (NaN with Holistic,
  which scores neither);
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
    parser.add_argument("--solution", choices=("holistic", "hands"), default="holistic")
    parser.add_argument("--max-hands", type=int, default=2)
    parser.add_argument("--mirrored", action="store_true")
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
    if args.solution == "holistic":
        solution = mp.solutions.holistic.Holistic(static_image_mode=False, model_complexity=1,
                                                  refine_face_landmarks=False)
    else:
        solution = mp.solutions.hands.Hands(static_image_mode=False, max_num_hands=args.max_hands,
                                            model_complexity=1, min_detection_confidence=0.5,
                                            min_tracking_confidence=0.5)
    with solution:
        while True:
            ok, image = capture.read()
            if not ok:
                break
            rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            rgb.flags.writeable = False
            result = solution.process(rgb)
            points = np.full((75, 3), np.nan)
            visibility = np.full(33, np.nan)
            world = np.full((33, 3), np.nan)
            score = np.full(2, np.nan)
            found = np.zeros(3, bool)
            if args.solution == "holistic":
                parts = [(result.pose_landmarks, 0), (result.right_hand_landmarks, 1), (result.left_hand_landmarks, 2)]
                if result.pose_world_landmarks is not None:
                    world[:] = [(p.x, p.y, p.z) for p in result.pose_world_landmarks.landmark]
            else:
                parts = []
                hands = sorted(zip(result.multi_hand_landmarks or [], result.multi_handedness or []),
                               key=lambda hand: -hand[1].classification[0].score)
                for landmarks, handedness in hands:
                    best = handedness.classification[0]
                    person_right = (best.label == "Left") != args.mirrored  # MediaPipe assumes a mirror
                    slot = 1 if person_right else 2
                    if found[slot]:  # two hands called one side: the other goes to the free slot (its
                        slot = 3 - slot  # side is then decided by the hands' 3D tracks, drakehand.hand_sides)
                    if not found[slot]:
                        parts.append((landmarks, slot))
                        found[slot] = True
                        score[slot - 1] = best.score
            for landmarks, part in parts:
                if landmarks is None:
                    continue
                found[part] = True
                values = np.array([(p.x, p.y, p.z) for p in landmarks.landmark])
                start = (0, 33, 54)[part]
                points[start:start + len(values)] = values
                if part == 0:
                    visibility[:] = [p.visibility for p in landmarks.landmark]
            frames.append((points, visibility, world, found, score))
            if len(frames) % args.progress_every == 0:
                print(f"progress {len(frames)} {expected}", file=sys.stderr, flush=True)
    capture.release()
    if not frames:
        print(f"error {args.video}: no frame could be read", file=sys.stderr, flush=True)
        return 2
    points = np.stack([f[0] for f in frames])
    np.savez_compressed(args.out, keypoints2d=points[..., :2] * scale, depth=points[..., 2],
                        pose_visibility=np.stack([f[1] for f in frames]), pose_world=np.stack([f[2] for f in frames]),
                        found=np.stack([f[3] for f in frames]), hand_score=np.stack([f[4] for f in frames]),
                        fps=np.array(fps), solution=np.array(args.solution),
                        video_size_wh=np.array([width, height]), mediapipe_version=np.array(mp.__version__))
    print(f"progress {len(frames)} {len(frames)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
