"""How often the camera checks (``drakehand.health.camera_warnings``) fire on sound recordings (false
alarms) and on planted faults (hits: the check that names the faulty camera).

Sound recordings: synthetic studies (every task, several seeds; the default detection noise, with
dropouts, occlusions and swaps) and, where ``../shared/data`` is present, the real recordings
(Pose2Sim's demo with its OpenPose body and MediaPipe hand keypoints, handpose3d's two cameras).
Faults planted in each synthetic recording, on one camera: its calibrated image size halved (the
calibration of another resolution), no detections at all, and recorded at twice the others' frame
rate (its detections over twice the frames).

After the fits (both methods; ``--fits N`` recordings of one seed, 0: none): the check of a camera
reprojected far worse than the others (``camera_reprojection_warnings``) on the same sound recordings
and on one camera's calibration made wrong: turned by 3 degrees, its rotation transposed, moved to
the world origin, and its name swapped with the next camera's (hit: the camera, or the pair, named
with the cause where the check gives one).

Prints tables and writes JSON.
Usage: python tools/bench_camera_checks.py [--seeds 4] [--fits 11] [--json out/bench/camera_checks.json]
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


def with_camera(rig: CameraRig, c: int, camera) -> CameraRig:
    cameras = list(rig.cameras)
    cameras[c] = camera
    return CameraRig(tuple(cameras))


def calibration_faults(rig: CameraRig) -> dict:
    """Camera 2's calibration made wrong: {name: (rig, what a hit names)}."""
    from scipy.spatial.transform import Rotation

    c, camera, other = 2, rig.cameras[2], rig.cameras[3]
    turned = Rotation.from_euler("y", 3, degrees=True).as_matrix() @ camera.R_CW
    swapped = with_camera(with_camera(rig, c, replace(other, name=camera.name)), 3, replace(camera, name=other.name))
    return {"turned 3 deg": (with_camera(rig, c, replace(camera, R_CW=turned)), f"camera '{camera.name}'"),
            "rotation transposed": (with_camera(rig, c, replace(camera, R_CW=camera.R_CW.T)), "transposed"),
            "at the origin": (with_camera(rig, c, replace(camera, p_CW=np.zeros(3))), "behind it"),
            "names swapped": (swapped, f"cameras '{camera.name}' and '{other.name}'")}


def reprojection_lines(model, rig, keypoints) -> dict[str, list[str]]:
    """Both methods' camera_reprojection warnings of one recording: {method: lines}."""
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.two_stage import TwoStageConfig, fit_two_stage

    start = fit_two_stage(model, rig, {"r": keypoints}, TwoStageConfig(uncertainty=False))
    fit = fit_end_to_end(model, rig, {"r": keypoints}, initial=start)
    return {result.method: [w for w in result.recordings[0].warnings if w.startswith("camera_reprojection")]
            for result in (start, fit)}


def fit_rows(model, sound: dict, real: dict, n: int) -> list[dict]:
    rows = []
    chosen = dict(list(sound.items())[:n])
    for world, recordings in (("synthetic", chosen), ("real", real)):
        fired = {"two_stage": 0, "end_to_end": 0}
        examples = []
        for name, (rig, kp) in recordings.items():
            for method, lines in reprojection_lines(model, rig, kp).items():
                fired[method] += bool(lines)
                examples += [f"{name} {method}: {line}" for line in lines]
        rows.append({"world": world, "case": "sound", "recordings": len(recordings), **fired, "examples": examples[:4]})
    for fault in calibration_faults(next(iter(chosen.values()))[0]):
        hits = {"two_stage": 0, "end_to_end": 0}
        for rig, kp in chosen.values():
            faulty, named = calibration_faults(rig)[fault]
            for method, lines in reprojection_lines(model, faulty, kp).items():
                hits[method] += any(named in line for line in lines)
        rows.append({"world": "synthetic", "case": f"fault: {fault}", "recordings": len(chosen), **hits})
    return rows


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
    parser.add_argument("--fits", type=int, default=11)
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
    after = fit_rows(model, sound, real, args.fits) if args.fits else []
    if after:
        print("\nafter the fits: recordings with a camera_reprojection warning (sound) / naming the fault (fault)")
        print(f"{'world':10} {'case':32} {'recordings':>10} {'two-stage':>10} {'end-to-end':>11}")
        for r in after:
            print(f"{r['world']:10} {r['case']:32} {r['recordings']:>10} {r['two_stage']:>10} {r['end_to_end']:>11}")
            for example in r.get("examples", []):
                print(f"    {example}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"machine": platform.machine(), "rows": rows, "after_fits": after},
                                          indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
