"""How often the keypoint-order check (``drakehand.io.convention_check``) refuses sound recordings
(false alarms) and recordings read with the neighbouring convention (hits).

Sound: synthetic two-arm recordings written as a whole-body detector writes them
(``drakehand.synthetic.whole_body``: several tasks and seeds, the default detection noise) in each
OpenPose convention, read with the right convention by the right-arm, left-arm and two-arm models;
and, where ``../shared/data`` is present, Pose2Sim's demo (OpenPose BODY_25B, both trials) read as
BODY_25B (with and without hands). Planted: the same read with the neighbouring convention
(BODY_25B as BODY_25 and back). Each reading's bone misfit is listed.

Prints a table and writes JSON.
Usage: python tools/bench_convention_check.py [--seeds 3] [--json out/bench/convention_check.json]
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.io.calibration import read_calibration
from drakehand.io.convention_check import check_convention, convention_fit, neighbouring_conventions
from drakehand.io.keypoint_files import read_openpose
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.synthetic.whole_body import whole_body_keypoints

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
CONVENTIONS = ("openpose_body25", "openpose_body25b", "openpose_body25_hands", "openpose_body25b_hands")
NEIGHBOUR = {"openpose_body25": "openpose_body25b", "openpose_body25b": "openpose_body25",
             "openpose_body25_hands": "openpose_body25b_hands", "openpose_body25b_hands": "openpose_body25_hands"}
TASKS = ("grasp_ball", "asl_b", "drinking", "ball_pass")


def reading(models, rig, raw: Keypoints2D, truth: str, read_as: str, source: str) -> list[dict]:
    """One row per model: the misfits of both readings and whether the check refused ``read_as``."""
    rows = []
    kmap = load_keypoint_map(read_as)
    keypoints = Keypoints2D(raw.data, raw.camera_names, kmap.keypoints, raw.fps)
    for side, model in models.items():
        columns = None
        for other in neighbouring_conventions(kmap):
            columns = np.array([a != b for a, b in zip(kmap.keypoints, other.keypoints)])
        given = convention_fit(model, rig, keypoints, kmap, columns)
        other = convention_fit(model, rig, keypoints, load_keypoint_map(NEIGHBOUR[read_as]), columns)
        try:
            check_convention(model, rig, keypoints, kmap, source)
            refused = False
        except ValueError:
            refused = True
        rows.append({"source": source, "model": side, "truth": truth, "read_as": read_as,
                     "sound": truth == read_as, "refused": refused, "misfit": given.misfit,
                     "neighbour_misfit": other.misfit, "bones": given.bones})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--json", default="out/bench/convention_check.json")
    args = parser.parse_args()
    models = {side: load_model(side) for side in ("right", "left", "both")}
    rows = []
    for seed in range(args.seeds):
        rig = syn.make_rig(seed=seed)
        participant = syn.make_participant(models["both"], "P01", seed=seed + 1)
        for task in TASKS:
            for truth in CONVENTIONS:
                rec = syn.simulate_recording(models["both"], rig, participant, task, duration=8.0,
                                             repetitions=1, seed=seed + 2, keypoint_convention=truth)
                raw = whole_body_keypoints(models["both"], rig, rec, truth, seed=seed)
                for read_as in (truth, NEIGHBOUR[truth]):
                    rows += reading(models, rig, raw, truth, read_as, f"synthetic seed {seed} {task}")
    if SHARED.is_dir():
        demo = SHARED / "pose2sim_demo"
        rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
        for trial in ("S00_P00_T00_StaticTrial", "S00_P00_T01_BalancingTrial"):
            folder = demo / "S00_P00_SingleParticipant" / trial / "pose-associated"
            raw = read_openpose({n: folder / f"cam{n[-2:]}_json" for n in rig.names}, fps=60,
                                convention="openpose_body25b")
            for read_as in ("openpose_body25b", "openpose_body25"):
                rows += reading(models, rig, raw, "openpose_body25b", read_as, f"pose2sim {trial}")
    print(f"{platform.machine()}, {platform.python_version()}\n")
    print(f"{'world':<10} {'reading':<8} {'readings':>8} {'refused':>8} {'misfit min':>10} {'median':>7} {'max':>6}")
    summary = []
    for world in ("synthetic", "pose2sim"):
        for sound in (True, False):
            chosen = [r for r in rows if r["source"].startswith(world) and r["sound"] == sound]
            if not chosen:
                continue
            misfit = np.array([r["misfit"] for r in chosen])
            measured = misfit[np.isfinite(misfit)]
            line = {"world": world, "sound": sound, "readings": len(chosen),
                    "refused": sum(r["refused"] for r in chosen), "unmeasured": int(np.sum(~np.isfinite(misfit))),
                    "misfit_min": float(measured.min()), "misfit_median": float(np.median(measured)),
                    "misfit_max": float(measured.max())}
            summary.append(line)
            print(f"{world:<10} {'sound' if sound else 'planted':<8} {line['readings']:>8} {line['refused']:>8} "
                  f"{line['misfit_min']:>10.3f} {line['misfit_median']:>7.3f} {line['misfit_max']:>6.3f}")
    out = ROOT / args.json
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": platform.machine(), "summary": summary, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
