"""OpenSim IK, Drake IK (SNOPT) and the least-squares IK side by side, on the same markers.

    python tools/bench_opensim.py [--shared ../shared/data] [--out out/bench/opensim.json] [--quick]
                                  [--lock-thorax-after N]

Per recording, the two-stage method's first stages run once (screening, triangulation, filter,
the starting pose and the coordinates the markers cannot determine) and the participant's scaling;
then each IK back end solves the same filtered targets, at the same scales and marker offsets, from
the same start, with the same weights, limits, couplings, held coordinates and thorax lock (none by
default, as the method's default; ``--lock-thorax-after 10`` as the reference study's OpenSim IK):
``solve_ik`` with only ``IKConfig.solver`` (and, for OpenSim, the accuracy) changed. OpenSim's
InverseKinematicsTool works on the scaled model rendered as ``.osim``, at its default accuracy
(1e-5, ``IKConfig``'s default tolerance) and at its tightest useful one (1e-6).

Recordings: a synthetic 8-camera object task (ground truth), and the shared real ones when present
(``pose2sim``: 4 cameras, body and right hand; ``handpose3d``: 2 webcams, a hand alone).

Per recording and back end: frames/s (solving only), frames solved, marker RMS median and p90
(mm), the per-frame cost against the least-squares IK's (median ratio), the joint-angle difference
to the least-squares IK per coordinate group (median |difference|, deg; translations in mm), and,
for the synthetic recording, the error against the truth per group (mean |error|, deg).

Prints tables and writes JSON with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.model import load_model
from drakehand.two_stage import TwoStageConfig
from drakehand.two_stage.inverse_kinematics import IKConfig, solve_ik
from drakehand.two_stage.opensim_ik import opensim_accuracy
from drakehand.two_stage.pipeline import prepare_recording, scale_participant

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_real  # noqa: E402  (the shared recordings, read as tools/bench_real.py reads them)

# label -> (solver, IKConfig.tolerance)
BACK_ENDS = {"least_squares": ("least_squares", 1e-8), "snopt": ("snopt", 1e-8),
             "opensim": ("opensim", 1e-8), "opensim 1e-6": ("opensim", 1e-10)}


def side_by_side(model, rig, keypoints, name: str, truth: np.ndarray | None = None,
                 lock_after: int | None = None) -> list[dict]:
    config = TwoStageConfig(ik=IKConfig(lock_thorax_after_frames=lock_after))
    prepared = prepare_recording(model, rig, keypoints, config)
    scaling = scale_participant(model, {name: prepared}, config)
    names = prepared.keypoints.keypoint_names
    solutions = {}
    for label, (solver, tolerance) in BACK_ENDS.items():
        solutions[label] = solve_ik(model, prepared.targets, names, scaling.scales, scaling.offsets,
                                    IKConfig(solver=solver, tolerance=tolerance, lock_thorax_after_frames=lock_after,
                                             continuity_weight=0.0),  # (the markers alone: one optimum)
                                    q_start=prepared.start, held=prepared.held)
    reference = solutions["least_squares"]
    rows = []
    for solver, solution in solutions.items():
        both = solution.ok & reference.ok
        difference = np.abs(solution.q[both] - reference.q[both])
        row = dict(recording=name, solver=solver, frames=int(len(solution.q)),
                   frames_per_second=len(solution.q) / solution.seconds, seconds=solution.seconds,
                   frames_ok=float(solution.ok.mean()),
                   marker_rms_median_mm=float(np.nanmedian(solution.rms_error_mm[solution.ok])),
                   marker_rms_p90_mm=float(np.nanpercentile(solution.rms_error_mm[solution.ok], 90)),
                   cost_ratio_to_least_squares=float(np.median(solution.cost[both] / reference.cost[both])),
                   difference_to_least_squares=_by_group(model, difference),
                   largest_difference=_largest(model, difference))
        if truth is not None:
            row["error_vs_truth"] = _by_group(model, np.abs(solution.q - truth)[solution.ok], np.mean)
        rows.append(row)
    return rows


def _by_group(model, values: np.ndarray, statistic=np.median) -> dict:
    """Per coordinate group: the statistic over frames and coordinates, deg (translations mm)."""
    out = {}
    for group, names in model.coordinate_groups.items():
        index = model.coordinate_index(list(names))
        scale = np.where(model.is_translation[index], 1e3, np.degrees(1.0))
        out[group] = float(statistic(values[:, index] * scale)) if len(values) else float("nan")
    return out


def _largest(model, values: np.ndarray) -> str:
    if not len(values):
        return ""
    median = np.median(values, axis=0) * np.where(model.is_translation, 1e3, np.degrees(1.0))
    i = int(np.argmax(np.where(model.is_translation, 0.0, median)))
    return f"{model.coordinate_names[i]} {median[i]:.2f} deg"


def synthetic_recording(model, frames: int):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(model, "P01", seed=0)
    rec = syn.simulate_recording(model, rig, participant, "grasp_ball", seed=1)
    keypoints = rec.keypoints.select(frames=slice(0, frames))
    return rig, keypoints, rec.coordinates[:frames]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path("out/bench/opensim.json"))
    parser.add_argument("--quick", action="store_true", help="fewer frames (60 per recording)")
    parser.add_argument("--lock-thorax-after", type=int, default=None, metavar="N",
                        help="hold the thorax after N frames, in every back end (default never)")
    args = parser.parse_args()
    lock = args.lock_thorax_after
    right = load_model("right")
    frames = 60 if args.quick else 300
    rig, kp, truth = synthetic_recording(right, frames)
    rows = side_by_side(right, rig, kp, "synthetic grasp_ball", truth, lock)
    if args.shared.is_dir():
        rig, kp = bench_real.pose2sim(args.shared, right, 60 if args.quick else 100)
        rows += side_by_side(right, rig, kp, "pose2sim", lock_after=lock)
        rig, kp = bench_real.handpose3d(args.shared, right, 60 if args.quick else 378)
        rows += side_by_side(right, rig, kp, "handpose3d", lock_after=lock)
    else:
        print(f"(no shared recordings at {args.shared}: synthetic only)")
    groups = list(right.coordinate_groups)
    print("\nIK back ends on the same targets (" + ("thorax never locked" if lock is None else
          f"thorax locked after {lock} frames") + "; OpenSim accuracy "
          f"{opensim_accuracy(BACK_ENDS['opensim'][1]):g}, 'opensim 1e-6' at {opensim_accuracy(1e-10):g})")
    print(f"{'recording':22} {'solver':14} {'frames/s':>9} {'ok':>5} {'RMS mm':>7} {'p90':>6} {'cost/LS':>8}  "
          + " ".join(f"{g[:7]:>7}" for g in groups) + "  largest")
    for row in rows:
        d = row["difference_to_least_squares"]
        print(f"{row['recording']:22} {row['solver']:14} {row['frames_per_second']:9.1f} {row['frames_ok']:5.2f} "
              f"{row['marker_rms_median_mm']:7.2f} {row['marker_rms_p90_mm']:6.2f} "
              f"{row['cost_ratio_to_least_squares']:8.4f}  " + " ".join(f"{d[g]:7.2f}" for g in groups)
              + f"  {row['largest_difference']}")
    truth_rows = [r for r in rows if "error_vs_truth" in r]
    if truth_rows:
        print("\nerror against the synthetic truth, mean |error| per group (deg; thorax translations mm)")
        print(f"{'solver':14} " + " ".join(f"{g[:7]:>7}" for g in groups))
        for row in truth_rows:
            print(f"{row['solver']:14} " + " ".join(f"{row['error_vs_truth'][g]:7.2f}" for g in groups))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    machine = dict(platform=platform.platform(), processor=platform.processor(), cores=os.cpu_count(),
                   python=platform.python_version())
    args.out.write_text(json.dumps(dict(machine=machine, lock_thorax_after_frames=lock,
                                        back_ends={k: dict(solver=v[0], tolerance=v[1]) for k, v in BACK_ENDS.items()},
                                        rows=rows), indent=2))
    print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
