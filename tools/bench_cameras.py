"""Cameras refined inside the end-to-end fit, and cameras that were not synchronised.

    python tools/bench_cameras.py [--duration 15] [--tasks asl_b grasp_ball key_pinch drinking]
                                  [--shared ../shared/data] [--json out/bench/cameras.json] [--quick]

A synthetic participant (8 cameras, ``drakehand.synthetic.make_rig``; the default detection noise
with dropouts, occlusion and label swaps; 3 mm keypoint offsets; 30 fps) is simulated at 300 fps, so
a camera can be late by a fraction of a frame: camera c's frame f is the simulation's frame 10 (f - d)
for an offset d (its frame f shows the scene at f + d; "late" is d < 0). Per case, all recordings of
the participant fitted together, end to end:

- ``true``: the true calibration and synchronised cameras (every case's reference);
- ``faulty``: the case's calibration and offsets, as a user would fit them (``refine_cameras`` and
  ``sync`` off);
- ``refined``: the same with ``refine_cameras = true`` and ``sync = "auto"``.

Cases: the issue's combination (cam_2 turned 1.5 deg about its centre, cam_4 moved 15 mm, cam_6's
focal length 1.5 % off, cam_8 3 frames late); the correct calibration; one camera turned 0.5 / 1 /
2 deg, moved 5 / 10 / 20 mm, focal 1 / 2 % off; every camera off (each in a random direction) by
1 deg, by 10 mm, by 1 %; one camera 0.3 / 0.5 / 2 / 5 frames late. The ``focal`` rows are also fitted
with ``refine_focal_length``.

Per case: the mean absolute error of the rotations (deg, trusted frames) with the true calibration,
the faulty and the refined one; the faulty camera's errors after refinement (rotation deg, centre mm,
focal %) and its time offset's error (frames, against the other cameras' median: the clock is
theirs); how many cameras the refinement named beyond their priors; the warnings of the faulty fit
(``camera_disagrees``: which cameras it names); and the time of the faulty and the refined fit, in
the same run.

On the shared recordings (Pose2Sim demo, 4 cameras; handpose3d, 2 webcams): each camera's median
reprojection before and after, what the refinement changed, and the two methods' agreement (mean
absolute difference of the rotations, deg) with the given calibration and with the refined one
(the two-stage method then reads the refined cameras and the aligned keypoints).

Prints tables and writes JSON with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from drakehand import synthetic as syn
from drakehand.camera import Camera, CameraRig, rig_changes
from drakehand.end_to_end import EndToEndConfig, fit_end_to_end
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model

FACTOR = 10  # simulated frames per recorded frame
TASKS = ("asl_b", "grasp_ball", "key_pinch", "drinking")


def mae_deg(model, result, truth: dict) -> float:
    """Mean absolute error (deg) of the rotations over the trusted frames of every recording."""
    rotations = ~model.is_translation
    errors = []
    for fit in result.recordings:
        ok = fit.frame_ok & np.isfinite(fit.coordinates).all(axis=1)
        errors.append(np.degrees(np.abs(fit.coordinates[ok][:, rotations] - truth[fit.name][ok][:, rotations])))
    return float(np.concatenate(errors).mean())


def world(model, tasks, duration: float, seed: int = 3):
    """The 8-camera rig and per recording the 300-fps simulation (keypoints, coordinates)."""
    rig = syn.make_rig(8, seed=seed)
    participant = syn.make_participant(model, "P01", seed=seed * 1000)
    recordings = {}
    for t, task in enumerate(tasks):
        rec = syn.simulate_recording(model, rig, participant, task, name=f"P01_{task}", duration=duration,
                                     fps=30.0 * FACTOR,
                                     seed=int(np.random.SeedSequence([seed, t]).generate_state(1)[0]))
        recordings[rec.name] = rec
    return rig, recordings


def recorded(recordings: dict, offsets: np.ndarray) -> tuple[dict, dict]:
    """The 30-fps keypoints with camera c's frame f at simulated frame FACTOR (f + offsets[c]) (NaN,
    confidence 0 outside the simulation), and the true coordinates at the recorded frames."""
    keypoints, truth = {}, {}
    for name, rec in recordings.items():
        n = (rec.keypoints.n_frames - 1) // FACTOR + 1 - int(np.ceil(np.abs(offsets).max(initial=0)))
        frames = np.arange(n) * FACTOR
        data = np.empty((rec.keypoints.n_cameras, n) + rec.keypoints.data.shape[2:])
        for c, d in enumerate(offsets):
            source = frames + int(round(FACTOR * d))
            inside = (source >= 0) & (source < rec.keypoints.n_frames)
            data[c] = np.nan
            data[c, :, :, 2] = 0.0
            data[c, inside] = rec.keypoints.data[c, source[inside]]
        keypoints[name] = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30.0)
        truth[name] = rec.coordinates[frames]
    return keypoints, truth


def turned(camera: Camera, degrees: float, axis) -> Camera:
    """The camera turned about its own centre."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix() @ camera.R_CW
    return Camera(camera.name, camera.K, camera.distortion, R, -R @ camera.center_W, camera.image_size)


def moved(camera: Camera, metres: float, direction) -> Camera:
    centre = camera.center_W + metres * np.asarray(direction, float) / np.linalg.norm(direction)
    return Camera(camera.name, camera.K, camera.distortion, camera.R_CW, -camera.R_CW @ centre, camera.image_size)


def refocused(camera: Camera, fraction: float) -> Camera:
    K = camera.K.copy()
    K[0, 0] *= 1 + fraction
    K[1, 1] *= 1 + fraction
    return Camera(camera.name, K, camera.distortion, camera.R_CW, camera.p_CW, camera.image_size)


def cases(rig: CameraRig, quick: bool) -> list:
    """(label, faulty rig, offsets (C,), the faulty cameras' indices, refine_focal_length)."""
    rng = np.random.default_rng(11)
    C = len(rig)
    zero = np.zeros(C)

    def one(index, camera):
        cams = list(rig.cameras)
        cams[index] = camera
        return CameraRig(tuple(cams))

    combined = list(rig.cameras)
    combined[1] = turned(combined[1], 1.5, [0, 1, 0])
    combined[3] = moved(combined[3], 0.015, combined[3].R_CW[0])  # along the camera's x axis
    combined[5] = refocused(combined[5], 0.015)
    late = zero.copy()
    late[7] = -3.0
    out = [("issue: 1.5 deg + 15 mm + 1.5 % + 3 frames late", CameraRig(tuple(combined)), late, [1, 3, 5, 7], False),
           ("correct calibration", rig, zero, [], False)]
    if quick:
        return out
    for degrees in (0.5, 1.0, 2.0):
        out.append((f"one camera turned {degrees:g} deg", one(2, turned(rig[2], degrees, [1, 0.3, 0])), zero, [2],
                    False))
    for mm in (5, 10, 20):
        out.append((f"one camera moved {mm} mm", one(2, moved(rig[2], mm / 1000, [1, 1, 0])), zero, [2], False))
    for percent in (1, 2):
        faulty = one(2, refocused(rig[2], percent / 100))
        out.append((f"one focal {percent} % off", faulty, zero, [2], False))
        out.append((f"one focal {percent} % off, focal refined", faulty, zero, [2], True))
    out.append(("every camera turned 1 deg", CameraRig(tuple(turned(c, 1.0, rng.normal(size=3)) for c in rig)), zero,
                list(range(C)), False))
    out.append(("every camera moved 10 mm", CameraRig(tuple(moved(c, 0.01, rng.normal(size=3)) for c in rig)), zero,
                list(range(C)), False))
    out.append(("every focal 1 % off", CameraRig(tuple(refocused(c, 0.01 * rng.choice([-1, 1])) for c in rig)), zero,
                list(range(C)), True))
    for frames in (0.3, 0.5, 2.0, 5.0):
        offsets = zero.copy()
        offsets[4] = -frames
        out.append((f"one camera {frames:g} frames late", rig, offsets, [4], False))
    return out


def run_case(model, rig_true, simulation, label, rig, offsets, faulty_cameras, focal, true_mae) -> dict:
    keypoints, truth = recorded(simulation, offsets)
    began = time.perf_counter()
    plain = fit_end_to_end(model, rig, keypoints, participant="P01")
    plain_s = time.perf_counter() - began
    began = time.perf_counter()
    refined = fit_end_to_end(model, rig, keypoints, EndToEndConfig(refine_cameras=True, sync="auto",
                                                                    refine_focal_length=focal), participant="P01")
    refined_s = time.perf_counter() - began
    cameras = refined.cameras
    error = rig_changes(rig_true, cameras.refined)
    named = sorted({w.split("'")[1] for f in plain.recordings for w in f.warnings if w.startswith("camera_disagrees")})
    time_errors = []
    for d in cameras.time_offsets.values():
        for c in range(len(rig)):
            others = np.median(np.delete(d, c))
            time_errors.append(abs((d[c] - others) - (offsets[c] - np.median(np.delete(offsets, c)))))
    row = {"case": label, "mae_true_deg": true_mae, "mae_faulty_deg": mae_deg(model, plain, truth),
           "mae_refined_deg": mae_deg(model, refined, truth),
           "faulty_rotation_error_deg": float(max((error[c, 0] for c in faulty_cameras), default=np.nan)),
           "faulty_centre_error_mm": float(max((error[c, 1] for c in faulty_cameras), default=np.nan)),
           "faulty_focal_error_percent": float(max((abs(error[c, 2]) for c in faulty_cameras), default=np.nan)),
           "rotation_error_max_deg": float(error[:, 0].max()), "centre_error_max_mm": float(error[:, 1].max()),
           "time_offset_error_max_frames": float(max(time_errors)), "named_beyond_prior": list(cameras.moved),
           "faulty_fit_names": named, "faulty_fit_status": sorted({f.status for f in plain.recordings}),
           "refined_status": sorted({f.status for f in refined.recordings}),
           "seconds_faulty": plain_s, "seconds_refined": refined_s, "time_ratio": refined_s / plain_s,
           "camera_errors_deg_mm_percent": np.round(error, 3).tolist(), "refined_message": refined.report.message}
    print(f"{label:48} {row['mae_true_deg']:6.3f} {row['mae_faulty_deg']:7.3f} {row['mae_refined_deg']:8.3f} "
          f"{row['faulty_rotation_error_deg']:8.3f} {row['faulty_centre_error_mm']:7.1f} "
          f"{row['faulty_focal_error_percent']:7.2f} {row['time_offset_error_max_frames']:6.2f} "
          f"{plain_s:6.1f} {refined_s:6.1f} {row['time_ratio']:5.2f}  {','.join(cameras.moved) or '-':14} "
          f"{','.join(named) or '-'}", flush=True)
    return row


def agreement(a, b, rotations: np.ndarray) -> float:
    """Mean absolute difference (deg) of two reconstructions' rotations over the frames both trust."""
    fa, fb = a.recordings[0], b.recordings[0]
    ok = fa.frame_ok & fb.frame_ok
    return float(np.degrees(np.nanmean(np.abs(fa.coordinates[ok][:, rotations] - fb.coordinates[ok][:, rotations]))))


def real_recordings(shared: Path) -> list:
    """Both methods on the Pose2Sim demo and handpose3d, with the given and the refined calibration."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_real import handpose3d, pose2sim  # (the loaders of the real-data benchmark)

    from drakehand.base.keypoint_maps import KeypointPlacement
    from drakehand.end_to_end.time_offsets import shifted
    from drakehand.io.keypoint_maps import load_keypoint_map
    from drakehand.two_stage import fit_two_stage

    def placed(*maps):
        placement = KeypointPlacement({})
        for name in maps:
            placement = placement.merged(load_keypoint_map(name).placement)
        return load_model("right", placement=placement)

    rows = []
    pose2sim_model, hand_model = placed("openpose_body25b", "hand21"), placed("hand21")
    for name, model, (rig, kp) in (("pose2sim", pose2sim_model, pose2sim(shared, pose2sim_model, 100)),
                                   ("handpose3d", hand_model, handpose3d(shared, hand_model, 378))):
        recordings = {name: kp}
        given = fit_end_to_end(model, rig, recordings)
        refined = fit_end_to_end(model, rig, recordings, EndToEndConfig(refine_cameras=True, sync="auto"))
        cameras = refined.cameras
        aligned = {name: shifted(kp, cameras.time_offsets[name])}
        two_given = fit_two_stage(model, rig, recordings)
        two_refined = fit_two_stage(model, cameras.refined, aligned)

        rotations = ~model.is_translation
        row = {"recording": name, "cameras": list(rig.names),
               "changes_deg_mm": np.round(cameras.changes[:, :2], 3).tolist(),
               "time_offsets_frames": np.round(cameras.time_offsets[name], 2).tolist(),
               "reprojection_given_px": np.round(cameras.reprojection_before_px, 2).tolist(),
               "reprojection_refined_px": np.round(cameras.reprojection_after_px, 2).tolist(),
               "moved": list(cameras.moved), "agreement_given_deg": agreement(given, two_given, rotations),
               "agreement_refined_deg": agreement(refined, two_refined, rotations),
               "status_given": given.recordings[0].status, "status_refined": refined.recordings[0].status,
               "warnings_given": list(given.recordings[0].warnings)}
        print(f"{name}: cameras {row['cameras']}\n  change (deg, mm) {row['changes_deg_mm']}\n"
              f"  time offsets {row['time_offsets_frames']}\n"
              f"  median reprojection given {row['reprojection_given_px']}"
              f" -> refined {row['reprojection_refined_px']} px\n"
              f"  methods' agreement {row['agreement_given_deg']:.2f} -> {row['agreement_refined_deg']:.2f} deg; "
              f"status {row['status_given']} -> {row['status_refined']}; beyond priors: {row['moved']}", flush=True)
        rows.append(row)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--shared", default="../shared/data")
    parser.add_argument("--json", default="out/bench/cameras.json")
    parser.add_argument("--quick", action="store_true", help="the issue's case and the correct calibration only")
    args = parser.parse_args()
    model = load_model("right")
    rig, simulation = world(model, args.tasks, args.duration)
    keypoints, truth = recorded(simulation, np.zeros(len(rig)))
    began = time.perf_counter()
    true_fit = fit_end_to_end(model, rig, keypoints, participant="P01")
    true_s = time.perf_counter() - began
    true_mae = mae_deg(model, true_fit, truth)
    print(f"{len(simulation)} recordings of {args.duration:g} s at 30 fps, 8 cameras; true calibration: "
          f"MAE {true_mae:.3f} deg in {true_s:.1f} s")
    print(f"{'case':48} {'true':>6} {'faulty':>7} {'refined':>8} {'rot err':>8} {'cen mm':>7} {'focal%':>7} "
          f"{'t err':>6} {'s':>6} {'s ref':>6} {'ratio':>5}  {'beyond prior':14} faulty fit names")
    rows = [run_case(model, rig, simulation, *case, true_mae) for case in cases(rig, args.quick)]
    real = real_recordings(Path(args.shared)) if Path(args.shared).is_dir() and not args.quick else []
    total = sum(r["seconds_refined"] for r in rows) / sum(r["seconds_faulty"] for r in rows)
    print(f"time, all cases: refined / faulty {total:.2f}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                           "python": platform.python_version()},
                               "command": " ".join(sys.argv), "duration_s": args.duration, "tasks": args.tasks,
                               "true_mae_deg": true_mae, "true_seconds": true_s, "cases": rows, "real": real,
                               "time_ratio_all_cases": total}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
