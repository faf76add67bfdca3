"""Jumps between consecutive frames in the two-stage method, with and without the IK's continuity
pass (``IKConfig.continuity_weight``), on a paper-sized synthetic study.

The study: 6 participants x 11 tasks x 2 recordings of 15 s (450 frames at 30 fps), the default
detection noise (dropouts, occlusions, label swaps) and 3 mm keypoint offsets; each participant
fitted as a study fits one (all its recordings together). Per variant: the recordings with a
``frame_jump`` (a rotation changing by more than 60 degrees between consecutive trusted frames),
those with a false jump (such a change where the truth changes by less than 30 degrees), the
jumps per coordinate, the recordings ``implausible``, the mean error against the truth (deg,
rotations of the trusted frames) and the time.

Prints a table and writes JSON.
``--weights``: continuity weights, each with the IK's other defaults. With ``--robust`` scales
(m), the last weight again with the continuity pass's Huber weights at each
(``IKConfig.robust_scale_m``); with ``--dip-pip`` weights, with the DIP-PIP coupling prior at each
(``IKConfig.dip_pip_weight``). ``--min-keyframe-gap`` (s, comma-separated): the worlds, each run
with every variant (``drakehand.synthetic.tasks.task_coordinates``; 0: the world where
keyframes may meet and the truth itself jumps, 0.2 the default).

Usage: python tools/bench_jumps.py [--participants 6] [--weights 0,default] [--robust 0.01,0.02]
       [--dip-pip 0,4e-4] [--min-keyframe-gap 0,0.2] [--json out/bench/jumps.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.health import HealthConfig, frame_jumps, trusted_steps
from drakehand.model import load_model
from drakehand.synthetic.tasks import MIN_KEYFRAME_GAP_S
from drakehand.two_stage import TwoStageConfig, fit_two_stage
from drakehand.two_stage.inverse_kinematics import IKConfig

FALSE_JUMP_TRUTH_DEG = 30.0  # a jump is false where the truth changes by less than this


def false_jumps(model, fit, truth: np.ndarray) -> int:
    """Changes of a rotation (not held) by more than the health check's 60 deg between consecutive
    trusted frames where the truth (F, n) changes by less than ``FALSE_JUMP_TRUTH_DEG``."""
    _, fitted = trusted_steps(model, fit)
    _, true = trusted_steps(model, fit, truth)
    return int(((fitted > np.radians(HealthConfig().max_jump_deg)) & (true < np.radians(FALSE_JUMP_TRUTH_DEG))).sum())


def run(model, study, weight: float, robust: float, dip_pip: float) -> dict:
    """The two-stage method on every participant at one continuity weight, robust scale (m) and
    DIP-PIP weight."""
    config = TwoStageConfig(ik=IKConfig(continuity_weight=weight, robust_scale_m=robust, dip_pip_weight=dip_pip))
    rotations = ~model.is_translation
    with_jumps, with_false, truth_jumps, implausible, jumps, errors = 0, 0, 0, 0, Counter(), []
    began = time.perf_counter()
    for participant in study.participants:
        recordings = {r.name: r for r in study.recordings if r.participant == participant.name}
        result = fit_two_stage(model, study.rig, {n: r.keypoints for n, r in recordings.items()}, config,
                               participant=participant.name)
        for fit in result.recordings:
            found = frame_jumps(model, fit)
            truth = recordings[fit.name].coordinates
            with_jumps += bool(found)
            with_false += bool(found) and false_jumps(model, fit, truth) > 0
            truth_jumps += bool(np.abs(np.diff(truth[:, rotations], axis=0)).max()
                                > np.radians(HealthConfig().max_jump_deg))
            jumps.update(found)
            implausible += fit.status == "implausible"
            ok = fit.frame_ok & np.isfinite(fit.coordinates).all(axis=1)
            errors.append(float(np.degrees(np.abs(fit.coordinates[ok][:, rotations] - truth[ok][:, rotations]).mean())))
    return {"weight": weight, "robust_scale_m": robust, "dip_pip_weight": dip_pip,
            "recordings": len(study.recordings), "with_jumps": with_jumps,
            "with_false_jumps": with_false, "truth_with_jumps": truth_jumps,
            "implausible": implausible, "jumps": dict(jumps.most_common()), "mae_deg": float(np.mean(errors)),
            "seconds": time.perf_counter() - began}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--participants", type=int, default=6)
    parser.add_argument("--weights", default="0,default", help="continuity weights, m^2 per rad^2")
    parser.add_argument("--robust", default="0", help="robust scales of the continuity pass, m (IKConfig."
                        "robust_scale_m), each with the last weight")
    parser.add_argument("--dip-pip", default="", help="DIP-PIP weights of the continuity pass, m^2 per rad^2 "
                        "(IKConfig.dip_pip_weight), each with the last weight")
    parser.add_argument("--min-keyframe-gap", default=f"0,{MIN_KEYFRAME_GAP_S}",
                        help="the worlds' keyframe spacing, s (0: keyframes may meet)")
    parser.add_argument("--json", default="out/bench/jumps.json")
    args = parser.parse_args()
    model = load_model("right")
    weights = [IKConfig().continuity_weight if w == "default" else float(w) for w in args.weights.split(",")]
    robust = [IKConfig().robust_scale_m if r == "default" else float(r) for r in args.robust.split(",")]
    dip_pip = IKConfig().dip_pip_weight
    variants = ([(w, 0.0, dip_pip) for w in weights] + [(weights[-1], r, dip_pip) for r in robust if r > 0]
                + [(weights[-1], 0.0, float(d)) for d in args.dip_pip.split(",") if d])
    rows = []
    for gap in (float(g) for g in args.min_keyframe_gap.split(",")):
        study = syn.make_study(model, n_participants=args.participants, recordings_per_task=2, duration=15.0,
                               seed=0, min_keyframe_gap_s=gap)
        for weight, scale, dip_pip in variants:
            rows.append({"min_keyframe_gap_s": gap, **run(model, study, weight, scale, dip_pip)})
            print(f"gap {gap:g} s, weight {weight:.3g}, robust {scale:g} m, dip-pip {dip_pip:g}: done in "
                  f"{rows[-1]['seconds']:.0f} s", flush=True)
    print(f"\n{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{args.participants} participants x {len(syn.TASKS)} tasks x 2 recordings of 450 frames\n")
    print(f"{'gap s':>5} {'truth jumps':>11} {'weight m2/rad2':>14} {'robust m':>8} {'dip-pip':>8} {'with jumps':>11} "
          f"{'false':>5} {'implausible':>11} "
          f"{'MAE deg':>8} {'s':>5}  "
          "jumps by coordinate")
    for r in rows:
        print(f"{r['min_keyframe_gap_s']:>5g} {r['truth_with_jumps']:>11} "
              f"{r['weight']:>14.3g} {r['robust_scale_m']:>8g} {r['dip_pip_weight']:>8.3g} "
              f"{r['with_jumps']:>5} / {r['recordings']:<3} {r['with_false_jumps']:>5} "
              f"{r['implausible']:>11} "
              f"{r['mae_deg']:>8.2f} {r['seconds']:>5.0f}  "
              + ", ".join(f"{k} {v}" for k, v in list(r["jumps"].items())[:6]))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"machine": platform.machine(), "cores": os.cpu_count(), "rows": rows},
                                          indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
