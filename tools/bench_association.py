"""Several people in view: the participant associated across views and time, against the truth.

    python tools/bench_association.py [--duration 15] [--shared ../shared/data]
                                      [--json out/bench/association.json] [--quick]

A synthetic participant (8 cameras, ``drakehand.synthetic.make_rig``; the default detection noise;
30 fps; task "drinking"; the right-arm model, the two-arm one for OpenPose files) detected as MMPose
COCO-WholeBody (133 keypoints) or OpenPose BODY_25B files, written once with the participant alone
and once with bystanders (``drakehand.synthetic.bystanders``) listed in the case's order. Cases: a
bystander standing 0.8 m beside (high scores: random order, bystander first, alternating; low
scores), 0.6 m beside in OpenPose files, listed first; crossing in front at 1 m/s (hiding the
participant where nearer a camera); entering for the middle half; two bystanders (standing and
crossing).

Per case, each file read as ``drakehand fit`` reads it (``read_participant``, ``person="auto"``;
and with ``person="best"`` and ``0``, the choices before association):

- agreement: the share of camera-frames whose chosen keypoints are the participant's (all its
  observed keypoints, to 1e-3 px), a camera-frame without the participant counted right when
  nothing is chosen;
- the end-to-end and two-stage fits with the bystanders against the same fits of the participant
  alone: mean absolute difference of the rotations (deg, frames both trust), median reprojection
  (px) of each, status;
- time: the association alone, and the two-stage fit (the issue's budget: 10 %).

On the shared Pose2Sim demo (``--shared``): the raw OpenPose detections (``pose/``, 1-3 people)
read with the association against Pose2Sim's own (``pose-associated/``): the share of the
camera-frames where Pose2Sim kept a person in which the same person is chosen, each other
camera-frame listed, the association time, and the two-stage fit's time on the associated files
(medians of 3 runs, after a first association).

Prints tables and writes JSON with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.association import associate
from drakehand.end_to_end import fit_end_to_end
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import match_camera_names, read_instances, read_participant, read_recording
from drakehand.model import load_model
from drakehand.synthetic.bystanders import (
    bystander_keypoints,
    bystander_points_W,
    hide,
    occluded_by,
    write_mmpose_people,
    write_openpose_people,
)
from drakehand.synthetic.whole_body import whole_body_keypoints, whole_body_points_W
from drakehand.two_stage import fit_two_stage

MMPOSE, OPENPOSE = "coco_wholebody133", "openpose_body25b"
# label, files, bystanders [(scenario, distance, score)], order
CASES = (
    ("standing 0.8 m, high scores, random order", MMPOSE, [("still", 0.8, "high")], "random"),
    ("standing 0.8 m, high scores, listed first", MMPOSE, [("still", 0.8, "high")], "bystander_first"),
    ("standing 0.8 m, high scores, first in half the frames", MMPOSE, [("still", 0.8, "high")], "alternating"),
    ("standing 0.8 m, low scores, random order", MMPOSE, [("still", 0.8, "low")], "random"),
    ("standing 0.6 m, OpenPose, listed first", OPENPOSE, [("still", -0.6, "high")], "bystander_first"),
    ("crossing in front at 1 m/s, random order", MMPOSE, [("crossing", 0.5, "high")], "random"),
    ("entering and leaving, random order", MMPOSE, [("entering", 0.8, "high")], "random"),
    ("two: standing 0.8 m and crossing, random", MMPOSE, [("still", 0.8, "high"), ("crossing", 0.5, "high")],
     "random"),
)
QUICK = (0, 5)
REPEATS = 3  # the Pose2Sim demo's timings: the median of this many runs (its fit takes under a second)


def rotations(model) -> np.ndarray:
    return np.array([not n.endswith(("_tx", "_ty", "_tz")) for n in model.coordinate_names])


def difference_deg(model, a, b) -> float:
    """Mean absolute difference (deg) of two reconstructions' rotations over the frames both trust."""
    fa, fb = a.recordings[0], b.recordings[0]
    ok = fa.frame_ok & fb.frame_ok
    return float(np.degrees(np.nanmean(np.abs(fa.coordinates[ok][:, rotations(model)]
                                              - fb.coordinates[ok][:, rotations(model)]))))


def median_px(result) -> float:
    return float(np.nanmedian(result.recordings[0].diagnostics["reprojection_error_px"]))


def agreement(chosen, truth) -> float:
    """Share of camera-frames where ``chosen`` holds exactly ``truth``'s observations (or nothing where
    it has none)."""
    seen_t, seen_c = truth.observed(), chosen.observed()
    same_set = (seen_t == seen_c).all(-1)
    close = np.where(seen_t, np.linalg.norm(np.nan_to_num(chosen.uv - truth.uv), axis=-1), 0.0).max(-1) < 1e-3
    return float((same_set & close).mean())


def simulate(model, rig, duration: float, convention: str, bystanders, seed: int = 0):
    participant = syn.make_participant(model, "P01", 1)
    recording = syn.simulate_recording(model, rig, participant, "drinking", duration=duration, seed=2,
                                       keypoint_convention=convention)
    alone = whole_body_keypoints(model, rig, recording, convention)
    others, hidden = [], np.zeros(alone.data.shape[:3], bool)
    participant_W = whole_body_points_W(model, recording.markers_W, convention)
    for k, (scenario, distance, score) in enumerate(bystanders):
        other = bystander_keypoints(model, rig, recording, convention, scenario, distance=distance, seed=seed + k,
                                    score=score)
        if scenario == "crossing":
            other_W = bystander_points_W(model, recording, convention, scenario, distance=distance, seed=seed + k)
            hidden |= occluded_by(alone, other, rig, participant_W, other_W)
        others.append(other)
    return hide(alone, hidden), others, float(hidden.mean())


def run_case(model, rig, duration: float, label: str, convention: str, bystanders, order: str, folder: Path) -> dict:
    alone, others, hidden = simulate(model, rig, duration, convention, bystanders)
    write = write_mmpose_people if convention == MMPOSE else write_openpose_people
    single, several = folder / "alone", folder / "with_others"
    write([alone], single)
    write([alone] + others, several, order=order, seed=1)
    read = {"fps": alone.fps, "keypoint_map": convention}
    kp_alone, _ = read_participant(model, rig, single, **read)
    chosen = {}
    for person in ("auto", "best", 0):
        chosen[person] = read_participant(model, rig, several, person=person, **read)
    instances = read_instances(several, fps=alone.fps, convention=convention)
    names = match_camera_names(instances.camera_names, rig.names)
    instances = instances.renamed([names[c] for c in instances.camera_names]).select(rig.names)
    began = time.perf_counter()
    associate(instances, rig)
    association_s = time.perf_counter() - began
    raw_alone = read_instances(single, fps=alone.fps, convention=convention)
    truth = raw_alone.renamed([names[c] for c in raw_alone.camera_names]).select(rig.names).keypoints(
        np.zeros(raw_alone.data.shape[:2], int))
    raw = {p: instances.keypoints(chosen[p][1].choice) for p in chosen}
    kp_auto, found = chosen["auto"]
    began = time.perf_counter()
    two_alone = fit_two_stage(model, rig, {"r": kp_alone}, participant="P01")
    two_stage_s = time.perf_counter() - began
    two_auto = fit_two_stage(model, rig, {"r": kp_auto}, participant="P01")
    e2e_alone = fit_end_to_end(model, rig, {"r": kp_alone}, participant="P01")
    e2e_auto = fit_end_to_end(model, rig, {"r": kp_auto}, participant="P01")
    e2e_best = fit_end_to_end(model, rig, {"r": chosen["best"][0]}, participant="P01")
    row = {"case": label, "files": "MMPose" if convention == MMPOSE else "OpenPose", "order": order,
           "bystanders": [list(b) for b in bystanders], "participant_hidden_fraction": hidden,
           "agreement": {str(p): agreement(raw[p], truth) for p in raw},
           "frames_with_others": int((found.other_people > 0).sum()), "tracks": len(found.tracks),
           "e2e_difference_deg": difference_deg(model, e2e_auto, e2e_alone),
           "e2e_best_difference_deg": difference_deg(model, e2e_best, e2e_alone),
           "e2e_median_px": [median_px(e2e_alone), median_px(e2e_auto)],
           "e2e_status": [e2e_alone.recordings[0].status, e2e_auto.recordings[0].status,
                          e2e_best.recordings[0].status],
           "two_stage_difference_deg": difference_deg(model, two_auto, two_alone),
           "two_stage_median_px": [median_px(two_alone), median_px(two_auto)],
           "association_s": association_s, "two_stage_s": two_stage_s,
           "association_share_of_two_stage": association_s / two_stage_s}
    a = row["agreement"]
    print(f"{label:52} {a['auto']:7.2%} {a['best']:7.2%} {a['0']:7.2%} {row['e2e_difference_deg']:7.3f} "
          f"{row['e2e_median_px'][0]:6.2f} {row['e2e_median_px'][1]:6.2f} {row['e2e_best_difference_deg']:7.2f} "
          f"{row['two_stage_difference_deg']:7.3f} {association_s:6.2f} {two_stage_s:6.2f} "
          f"{row['association_share_of_two_stage']:6.1%}  {e2e_auto.recordings[0].status}", flush=True)
    return row


def pose2sim(shared: Path) -> dict:
    """The raw OpenPose detections of the Pose2Sim demo against Pose2Sim's association."""
    demo = shared / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"

    def read(folder):
        found = read_instances(trial / folder, fps=60, convention=OPENPOSE)
        names = match_camera_names(found.camera_names, rig.names)
        return found.renamed([names[c] for c in found.camera_names]).select(rig.names)

    raw, kept = read("pose"), read("pose-associated")
    found = associate(raw, rig)  # (once before timing: the first call in a process loads what it uses)
    seconds = []
    for _ in range(REPEATS):
        began = time.perf_counter()
        associate(raw, rig)
        seconds.append(time.perf_counter() - began)
    seconds = float(np.median(seconds))
    agree, total, other = 0, 0, []
    for c in range(raw.n_cameras):
        for f in range(raw.n_frames):
            reference = np.nan_to_num(kept.data[c, f, 0])
            same = [p for p in range(raw.data.shape[2]) if raw.present[c, f, p]
                    and np.allclose(np.nan_to_num(raw.data[c, f, p]), reference)]
            if not (kept.data[c, f, 0, :, 2] > 0).any():
                other.append({"camera": rig.names[c], "frame": f, "pose2sim": "none",
                              "chosen": int(found.choice[c, f]), "people": int(raw.counts[c, f])})
                continue
            total += 1
            if found.choice[c, f] in same:
                agree += 1
            else:
                other.append({"camera": rig.names[c], "frame": f, "pose2sim": same, "chosen": int(found.choice[c, f]),
                              "people": int(raw.counts[c, f])})
    model = load_model("right")
    keypoints = read_recording(model, rig, trial / "pose-associated", fps=60, keypoint_map=OPENPOSE)
    times = []
    for _ in range(REPEATS):
        began = time.perf_counter()
        fit_two_stage(model, rig, {"balancing": keypoints}, participant="P00")
        times.append(time.perf_counter() - began)
    two_stage_s = float(np.median(times))
    row = {"camera_frames_pose2sim_kept": total, "agree": agree, "agreement": agree / max(total, 1),
           "other_camera_frames": other, "people_per_camera_frame": np.bincount(raw.counts.ravel()).tolist(),
           "tracks": [{"id": t.id, "frames": [t.first, t.last], "camera_frames": t.camera_frames,
                       "position_m": np.round(t.position, 3).tolist()} for t in found.tracks],
           "association_s": seconds, "two_stage_s": two_stage_s, "share": seconds / two_stage_s}
    print(f"Pose2Sim demo, raw OpenPose (4 cameras, 100 frames, {row['people_per_camera_frame']} camera-frames "
          f"with 0/1/2/3 people): {agree} of {total} camera-frames agree with Pose2Sim's association "
          f"({row['agreement']:.2%}); association {seconds:.2f} s, two-stage fit {two_stage_s:.2f} s "
          f"({row['share']:.1%})")
    for entry in other:
        print(f"  {entry}")
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--shared", default="../shared/data")
    parser.add_argument("--json", default="out/bench/association.json")
    parser.add_argument("--quick", action="store_true", help="two cases, no shared recordings")
    args = parser.parse_args()
    models = {MMPOSE: load_model("right"), OPENPOSE: load_model("both")}  # (BODY_25B's legs hang off both hips)
    rig = syn.make_rig(8, seed=0)
    real = pose2sim(Path(args.shared)) if Path(args.shared).is_dir() and not args.quick else None
    print(f"{args.duration:g} s at 30 fps, 8 cameras; agreement with association / best score / first listed; "
          "end-to-end: rotations' difference to the fit of the participant alone (deg), median reprojection "
          "alone / with others (px), the difference with 'best'; two-stage difference; seconds")
    print(f"{'case':52} {'auto':>7} {'best':>7} {'first':>7} {'e2e':>7} {'px':>6} {'px':>6} {'best':>7} "
          f"{'2-stage':>7} {'assoc':>6} {'2st s':>6} {'share':>6}  status")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for i, case in enumerate(CASES):
            if args.quick and i not in QUICK:
                continue
            rows.append(run_case(models[case[1]], rig, args.duration, *case, Path(folder) / f"case_{i}"))
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                           "python": platform.python_version()},
                               "command": " ".join(sys.argv), "duration_s": args.duration, "cases": rows,
                               "pose2sim": real}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
