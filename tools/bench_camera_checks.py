"""How often the camera checks (``drakehand.health.camera_warnings``) fire on sound recordings (false
alarms) and on planted faults (hits: the check that names the faulty camera).

Sound recordings: synthetic studies (every task, several seeds; the default detection noise, with
dropouts, occlusions and swaps) and, where ``../shared/data`` is present, the real recordings
(Pose2Sim's demo with its OpenPose body and MediaPipe hand keypoints, handpose3d's two cameras).
Faults planted in each synthetic recording, on one camera: its calibrated image size halved (the
calibration of another resolution), no detections at all, and recorded at twice the others' frame
rate (its detections over twice the frames).

Prints a table and writes JSON.
Usage: python tools/bench_camera_checks.py [--seeds 4] [--json out/bench/camera_checks.json]
"""

from __future__ import annotations

import argparse
import json
import platform
from dataclasses import replace
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.camera import CameraRig
from drakehand.health import CameraCoverage, camera_warnings
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
CHECKS = ("camera_outside_image", "camera_empty", "frame_rate")


def fired(rig: CameraRig, keypoints: Keypoints2D) -> list[tuple[str, str]]:
    """(check, camera) of every camera warning."""
    out = []
    for line in camera_warnings(CameraCoverage.of(rig, keypoints)):
        check = line.split(":")[0]
        out.append((check, line.split("'")[1]))
    return out


def half_size(rig: CameraRig, keypoints: Keypoints2D):
    first = rig.cameras[0]
    camera = replace(first, image_size=(first.image_size[0] // 2, first.image_size[1] // 2))
    return CameraRig((camera, *rig.cameras[1:])), keypoints


def empty(rig: CameraRig, keypoints: Keypoints2D):
    data = keypoints.data.copy()
    data[0] = [np.nan, np.nan, 0.0]
    return rig, Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)


def double_rate(rig: CameraRig, keypoints: Keypoints2D):
    """Camera 0 at twice the frame rate: each of its frames twice (nearest in time), over 2F frames."""
    C, F, K, _ = keypoints.data.shape
    data = np.full((C, 2 * F, K, 3), np.nan)
    data[..., 2] = 0.0
    data[1:, :F] = keypoints.data[1:]
    data[0] = np.repeat(keypoints.data[0], 2, axis=0)
    return rig, Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)


FAULTS = {"camera_outside_image": half_size, "camera_empty": empty, "frame_rate": double_rate}


def real_recordings(model):
    if not SHARED.is_dir():
        return {}
    import bench_real

    out = {}
    rig, kp = bench_real.pose2sim(SHARED, model, 10_000)
    out["pose2sim_demo (OpenPose + MediaPipe, 4 cameras)"] = (rig, kp)
    rig, kp = bench_real.handpose3d(SHARED, model, 10_000)
    out["handpose3d_2cam (MediaPipe, 2 cameras)"] = (rig, kp)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--json", default="out/bench/camera_checks.json")
    args = parser.parse_args()
    model = load_model("right")
    sound = {}
    tasks = tuple(t for t in syn.ALL_TASKS if t not in syn.BIMANUAL_TASKS)
    for seed in range(args.seeds):
        study = syn.make_study(model, n_participants=1, tasks=tasks, duration=5.0, seed=100 + seed)
        for rec in study.recordings:
            sound[f"synthetic {rec.name} seed {seed}"] = (study.rig, rec.keypoints)
    real = real_recordings(model)
    rows = []
    for world, recordings in (("synthetic", sound), ("real", real)):
        alarms = {name: fired(rig, kp) for name, (rig, kp) in recordings.items()}
        rows.append({"world": world, "case": "sound", "recordings": len(recordings),
                     "fired": sum(bool(a) for a in alarms.values()),
                     "examples": [f"{n}: {a}" for n, a in alarms.items() if a][:5]})
    for check, plant in FAULTS.items():
        hits, others = 0, 0
        for rig, kp in sound.values():
            found = fired(*plant(rig, kp))
            hits += (check, rig.names[0]) in found
            others += any(f != (check, rig.names[0]) for f in found)
        rows.append({"world": "synthetic", "case": f"fault: {check}", "recordings": len(sound), "fired": hits,
                     "other_warnings": others})
    print(f"camera checks; {platform.machine()}, {len(sound)} synthetic and {len(real)} real recordings\n")
    print(f"{'world':10} {'case':32} {'recordings':>10} {'fired (sound) / hit (fault)':>28} {'other warnings':>15}")
    for r in rows:
        other = r.get("other_warnings", "")
        print(f"{r['world']:10} {r['case']:32} {r['recordings']:>10} {r['fired']:>28} {other:>15}")
        for example in r.get("examples", []):
            print(f"    {example}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"machine": platform.machine(), "rows": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
