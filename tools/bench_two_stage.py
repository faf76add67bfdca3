"""Benchmark of the two-stage method: speed per stage and accuracy against synthetic ground truth,
plus robust triangulation on the shared real recordings (pose2sim_demo) when present.

Prints tables and writes JSON.
Usage: python tools/bench_two_stage.py [--json out/bench_two_stage.json] [--snopt-frames 450]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand import synthetic as syn
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_openpose
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.two_stage import TwoStageConfig, fit_two_stage
from drakehand.two_stage.filtering import filter_trajectories
from drakehand.two_stage.inverse_kinematics import IKConfig, solve_ik
from drakehand.two_stage.triangulation import triangulate

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def speed(model, snopt_frames: int) -> list[dict]:
    """Stage timings on one 450-frame, 8-camera object-task recording (default noise)."""
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(model, "P01", seed=0)
    rec = syn.simulate_recording(model, rig, participant, "grasp_ball", seed=1)
    kp = rec.keypoints
    F = kp.n_frames
    rows = []
    with threadpool_limits(limits=1):
        start = time.perf_counter()
        tri = triangulate(rig, kp)
        t_tri = time.perf_counter() - start
        start = time.perf_counter()
        targets = filter_trajectories(tri.points, kp.fps)
        t_filter = time.perf_counter() - start
        rows.append(dict(stage="triangulation (8 cameras, 28 keypoints)", frames=F, seconds=t_tri))
        rows.append(dict(stage="median filter + gap filling", frames=F, seconds=t_filter))
        for solver, frames in (("least_squares", F), ("snopt", min(snopt_frames, F))):
            sol = solve_ik(model, targets[:frames], kp.keypoint_names, participant.scales,
                           participant.offsets, IKConfig(solver=solver))
            rows.append(dict(stage=f"IK {solver}", frames=frames, seconds=sol.seconds,
                             failed_fraction=sol.failed_fraction,
                             mean_iterations=float(sol.iterations.mean()),
                             total_cost_m2=float(np.nansum(sol.cost))))
        per_frame = (t_tri + t_filter) / F
        for row in list(rows[2:]):
            rows.append(dict(stage=f"overall, {row['stage']}", frames=row["frames"],
                             seconds=row["seconds"] + per_frame * row["frames"]))
    for row in rows:
        row["frames_per_second"] = row["frames"] / row["seconds"]
    return rows


def accuracy(model) -> dict:
    """Two-stage (least squares IK, fitted scales) on every task of one synthetic participant."""
    study = syn.make_study(model, n_participants=1, tasks=syn.TASKS, seed=3)
    recordings = {r.name: r.keypoints for r in study.recordings}
    start = time.perf_counter()
    result = fit_two_stage(model, study.rig, recordings, TwoStageConfig(), participant="P01")
    seconds = time.perf_counter() - start
    per_task, per_joint = {}, []
    for fit, rec in zip(result.recordings, study.recordings):
        error = np.degrees(np.abs(fit.coordinates - rec.coordinates))
        per_task[rec.task] = dict(converged=fit.converged, frames_ok=float(fit.frame_ok.mean()),
                                  mae_deg_arm_hand=float(np.nanmean(error[:, 6:])),
                                  mae_deg_hand=float(np.nanmean(error[:, 13:])),
                                  median_reprojection_px=float(np.nanmedian(
                                      fit.diagnostics["reprojection_error_px"])))
        per_joint.append(np.nanmean(error, axis=0))
    joint_mae = dict(zip(model.coordinate_names, np.nanmean(per_joint, axis=0).tolist()))
    scale_error = dict(zip(model.scale_group_names,
                           (100 * (result.scales / study.participants[0].scales - 1)).tolist()))
    return dict(seconds=seconds, frames=sum(r.keypoints.n_frames for r in study.recordings),
                per_task=per_task, per_joint_mae_deg=joint_mae, scale_error_percent=scale_error,
                report=result.report.message)


def real_triangulation() -> list[dict]:
    """Robust triangulation vs plain confidence-weighted DLT on the pose2sim_demo recordings."""
    if not SHARED.is_dir():
        return []
    demo = SHARED / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
    body = read_openpose(
        {name: trial / "pose-associated" / f"cam{name[-2:]}_json" for name in rig.names}, fps=60,
        convention="openpose_body25b")
    holistic = np.load(demo / "derived" / "mediapipe_holistic_balancing.npz")
    xy = holistic["keypoints2d"][:, :, 33:54]  # right hand, 21 points, NaN = missing
    hands = Keypoints2D(np.concatenate([xy, np.isfinite(xy[..., :1]).astype(float)], -1),
                        rig.names, tuple(f"rh_{i}" for i in range(21)), float(holistic["fps"]))
    rows = []
    for label, kp in (("OpenPose BODY_25B body", body), ("MediaPipe right hand", hands)):
        for method in ("plain DLT", "drakehand robust"):
            start = time.perf_counter()
            repeats = 20
            for _ in range(repeats):
                if method == "plain DLT":
                    weights = kp.observed(0.25) * kp.confidence if label.startswith("OpenPose") else kp.observed() * 1.0
                    points = rig.triangulate_dlt(kp.uv, weights)
                else:
                    tri = triangulate(rig, kp) if label.startswith("OpenPose") else triangulate(
                        rig, kp, _config_without_confidence())
                    points = tri.points
            seconds = (time.perf_counter() - start) / repeats
            if method == "plain DLT":
                used = (weights > 0) & np.isfinite(points).all(-1)[None]
            else:
                used = tri.cameras_used
            error = np.linalg.norm(rig.project(np.nan_to_num(points)) - kp.uv, axis=-1)
            per_point = np.where(used, error, 0).sum(0) / np.maximum(used.sum(0), 1)
            per_point = per_point[used.sum(0) >= 2]
            rows.append(dict(data=label, method=method, frames=kp.n_frames,
                             frames_per_second=kp.n_frames / seconds,
                             points=int(per_point.size),
                             reprojection_median_px=float(np.median(per_point)),
                             reprojection_p90_px=float(np.percentile(per_point, 90))))
    return rows


def _config_without_confidence():
    from drakehand.two_stage.triangulation import TriangulationConfig
    return TriangulationConfig(min_confidence=0.0, weight_by_confidence=False)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="out/bench_two_stage.json")
    parser.add_argument("--snopt-frames", type=int, default=450)
    args = parser.parse_args()
    model = load_model("right")
    print(f"two-stage benchmark, {os.cpu_count()} cores, {platform.platform()}")
    rows = speed(model, args.snopt_frames)
    print(f"\n{'stage':48} {'frames':>6} {'s':>8} {'frames/s':>10}")
    for r in rows:
        print(f"{r['stage']:48} {r['frames']:>6} {r['seconds']:>8.3f} {r['frames_per_second']:>10.0f}")
    acc = accuracy(model)
    print(f"\naccuracy vs ground truth (11 tasks, {acc['frames']} frames, {acc['seconds']:.1f} s; {acc['report']})")
    print(f"{'task':14} {'conv':>5} {'ok':>6} {'MAE arm+hand':>13} {'MAE hand':>9} {'reproj px':>10}")
    for task, r in acc["per_task"].items():
        print(f"{task:14} {str(r['converged']):>5} {r['frames_ok']:>6.1%} {r['mae_deg_arm_hand']:>12.2f}° "
              f"{r['mae_deg_hand']:>8.2f}° {r['median_reprojection_px']:>10.2f}")
    print("per-joint MAE (deg): " + ", ".join(f"{k} {v:.1f}" for k, v in acc["per_joint_mae_deg"].items()))
    print("scale error (%): " + ", ".join(f"{k} {v:+.1f}" for k, v in acc["scale_error_percent"].items()))
    real = real_triangulation()
    if real:
        print("\nreal data (pose2sim_demo balancing trial, 4 cameras)")
        print(f"{'data':24} {'method':18} {'frames/s':>9} {'points':>7} {'median px':>10} {'p90 px':>8}")
        for r in real:
            print(f"{r['data']:24} {r['method']:18} {r['frames_per_second']:>9.0f} {r['points']:>7} "
                  f"{r['reprojection_median_px']:>10.1f} {r['reprojection_p90_px']:>8.1f}")
    else:
        print("\nreal data: ../shared/data absent, skipped")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory {peak:.0f} MB")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(benchmark="two_stage", cpu_count=os.cpu_count(),
                                   machine=platform.platform(), peak_memory_mb=peak, speed=rows,
                                   accuracy=acc, real_triangulation=real), indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
