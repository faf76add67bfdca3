"""How reliable each warning is: how often it fires on sound recordings (false alarms) and on planted
faults (hits), for both methods.

Sound recordings: synthetic participants (every task, ``--participants`` of them, the default
detection noise with dropouts, occlusions and label swaps, 3 mm keypoint offsets), each fitted as a
study fits a participant (all its recordings together). A false alarm is a warning on a recording
whose error against the truth is small: mean absolute error below 3 degrees over the rotations of
the trusted frames.

Faults, planted in one more participant's recordings (the same seed as the first sound one):

- ``wrong side``: a left arm's keypoints fitted with the right model;
- ``wrong unit``: the calibration's translations ten times too large (centimetres read as
  millimetres);
- ``camera turned 2 deg``: one camera's rotation off by 2 degrees about its vertical axis;
- ``camera names swapped``: two cameras' names exchanged in the calibration;
- ``camera 3 frames late``: one camera's detections 3 frames late (its first 3 frames missing);
- ``left/right labels swapped``: the detector's right and left labels exchanged in every camera and
  frame, on a two-arm participant (the same seed) doing the three bimanual tasks, fitted with the
  two-arm model.

A hit is a recording that ends with at least one warning, or is refused as bad input (a
``ValueError``, the command line's exit 2); per kind, the share of the faulty recordings that kind
fires on.

Prints a table (one row per warning kind: false alarms per method, then hits per fault and method)
and writes JSON.
Usage: python tools/bench_warnings.py [--participants 2] [--duration 15]
       [--json out/bench/warnings.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_camera_checks import with_camera  # (a rig with one camera replaced)

from drakehand import synthetic as syn
from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model

METHODS = ("two_stage", "end_to_end")
SOUND_MAE_DEG = 3.0


def kinds(warnings) -> set[str]:
    """The kinds of a recording's warning lines (the text before the first colon)."""
    return {line.split(":")[0].strip() for line in warnings}


def mae_deg(model, fit, truth: np.ndarray) -> float:
    """Mean absolute error (deg) over the rotations of the trusted frames (NaN: none trusted)."""
    rotations = ~model.is_translation
    ok = fit.frame_ok & np.isfinite(fit.coordinates).all(axis=1)
    if not ok.any():
        return float("nan")
    return float(np.degrees(np.abs(fit.coordinates[ok][:, rotations] - truth[ok][:, rotations]).mean()))


def fit_participant(model, rig: CameraRig, recordings: dict, participant: str) -> dict:
    """Both methods on one participant's recordings: {method: {recording: fit}}, or {method:
    "refused: <message>"} where the input was refused."""
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.two_stage import fit_two_stage

    out = {}
    for method, fit in (("two_stage", fit_two_stage), ("end_to_end", fit_end_to_end)):
        try:
            result = fit(model, rig, recordings, participant=participant)
        except ValueError as error:
            out[method] = f"refused: {error}"
            continue
        out[method] = {r.name: r for r in result.recordings}
    return out


def late(keypoints: Keypoints2D, camera: int, frames: int) -> Keypoints2D:
    """``camera``'s detections ``frames`` frames late (its first frames missing)."""
    data = keypoints.data.copy()
    data[camera, frames:] = keypoints.data[camera, :-frames]
    data[camera, :frames] = [np.nan, np.nan, 0.0]
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)


def labels_swapped(keypoints: Keypoints2D) -> Keypoints2D:
    """The detections with every ``*_r`` keypoint named ``*_l`` and the other way round."""
    twin = {"_r": "_l", "_l": "_r"}
    names = tuple(n[:-2] + twin[n[-2:]] if n[-2:] in twin else n for n in keypoints.keypoint_names)
    return Keypoints2D(keypoints.data, keypoints.camera_names, names, keypoints.fps)


def faults(rig: CameraRig, recordings: dict, left_recordings: dict) -> dict:
    """{fault: (rig, recordings)}: the planted faults of one participant's recordings."""
    from scipy.spatial.transform import Rotation

    c, camera, other = 2, rig.cameras[2], rig.cameras[3]
    turned = Rotation.from_euler("y", 2, degrees=True).as_matrix() @ camera.R_CW
    swapped = with_camera(with_camera(rig, c, replace(other, name=camera.name)), 3, replace(camera, name=other.name))
    tenfold = CameraRig(tuple(replace(cam, p_CW=10.0 * cam.p_CW) for cam in rig.cameras))
    return {"wrong side": (rig, left_recordings),
            "wrong unit": (tenfold, recordings),
            "camera turned 2 deg": (with_camera(rig, c, replace(camera, R_CW=turned)), recordings),
            "camera names swapped": (swapped, recordings),
            "camera 3 frames late": (rig, {name: late(kp, 0, 3) for name, kp in recordings.items()})}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--participants", type=int, default=2)
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per recording")
    parser.add_argument("--json", default="out/bench/warnings.json")
    args = parser.parse_args()
    began = time.perf_counter()
    model = load_model("right")
    study = syn.make_study(model, n_participants=args.participants, duration=args.duration, seed=0)
    sound = {m: Counter() for m in METHODS}  # kind -> sound recordings (MAE < 3 deg) warned
    every_sound = {m: Counter() for m in METHODS}  # kind -> recordings of the sound world warned, any error
    n_sound = Counter()
    examples = {m: {} for m in METHODS}
    errors = {m: [] for m in METHODS}
    for participant in study.participants:
        recordings = [r for r in study.recordings if r.participant == participant.name]
        fits = fit_participant(model, study.rig, {r.name: r.keypoints for r in recordings}, participant.name)
        for method in METHODS:
            if isinstance(fits[method], str):
                raise RuntimeError(f"a sound participant was refused: {fits[method]}")
            for rec in recordings:
                fit = fits[method][rec.name]
                error = mae_deg(model, fit, rec.coordinates)
                errors[method].append(error)
                every_sound[method]["any"] += bool(fit.warnings) or fit.status != "converged"
                every_sound[method].update(kinds(fit.warnings))
                if not error < SOUND_MAE_DEG:
                    continue
                n_sound[method] += 1
                sound[method]["any"] += bool(fit.warnings) or fit.status != "converged"
                for kind in kinds(fit.warnings):
                    sound[method][kind] += 1
                    examples[method].setdefault(kind, f"{rec.name}: {fit.warnings[0][:200]}")
        print(f"{participant.name}: sound fits done ({time.perf_counter() - began:.0f} s)", flush=True)
    first = [r for r in study.recordings if r.participant == study.participants[0].name]
    left = syn.make_study(load_model("left"), n_participants=1, duration=args.duration, seed=0, rig=study.rig)
    planted = faults(study.rig, {r.name: r.keypoints for r in first}, {r.name: r.keypoints for r in left.recordings})
    both = load_model("both")
    two_arms = syn.make_study(both, n_participants=1, tasks=syn.BIMANUAL_TASKS, duration=args.duration, seed=0,
                              rig=study.rig)
    planted = {fault: (model, rig, recordings) for fault, (rig, recordings) in planted.items()}
    planted["left/right labels swapped"] = (both, study.rig, {r.name: labels_swapped(r.keypoints)
                                                              for r in two_arms.recordings})
    hits = {}  # fault -> method -> {"any": n, kind: n, "refused": n, "recordings": n}
    for fault, (fault_model, rig, recordings) in planted.items():
        fits = fit_participant(fault_model, rig, recordings, "P01")
        hits[fault] = {}
        for method in METHODS:
            counts = Counter(recordings=len(recordings))
            if isinstance(fits[method], str):
                counts.update(refused=len(recordings), any=len(recordings))
                examples[method].setdefault(f"{fault} refused", fits[method][:200])
            else:
                for fit in fits[method].values():
                    warned = kinds(fit.warnings)
                    counts.update(warned)
                    counts["any"] += bool(warned) or fit.status != "converged"
            hits[fault][method] = dict(counts)
        print(f"{fault}: done ({time.perf_counter() - began:.0f} s)", flush=True)
    every = sorted(set().union(*(set(sound[m]) for m in METHODS),
                               *(set(h[m]) for h in hits.values() for m in METHODS)) - {"any", "recordings"})
    rows = []
    for kind in ["any"] + every:  # any: a recording with at least one warning (or refused)
        row = {"kind": kind}
        for method in METHODS:
            row[f"false_{method}"] = sound[method][kind] / max(n_sound[method], 1)
            row[f"all_{method}"] = every_sound[method][kind] / len(study.recordings)
            for fault in hits:
                h = hits[fault][method]
                row[f"{fault}|{method}"] = h.get(kind, 0) / h["recordings"]
        rows.append(row)
    print(f"\n{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{args.participants} sound participants x {len(syn.TASKS)} tasks, {args.duration:g} s each; "
          f"sound (MAE < {SOUND_MAE_DEG:g} deg): two-stage {n_sound['two_stage']}, end-to-end "
          f"{n_sound['end_to_end']} of {len(study.recordings)}")
    short = {"wrong side": "side", "wrong unit": "unit", "camera turned 2 deg": "turn2",
             "camera names swapped": "names", "camera 3 frames late": "late3", "left/right labels swapped": "lr-swap"}
    print("false: warned among the sound recordings under 3 deg; all: among every sound-world recording")
    header = f"{'kind':<24} {'false':>11} {'all':>11} " + " ".join(f"{short[f]:>11}" for f in hits)
    print(header + "\n" + " " * 25 + " ".join(f"{'2s / e2e':>11}" for _ in range(2 + len(hits))))
    for row in rows:
        cells = [f"{100 * row[f'{which}_two_stage']:>4.0f}/{100 * row[f'{which}_end_to_end']:<4.0f}%".rjust(11)
                 for which in ("false", "all")]
        print(f"{row['kind']:<24} {cells[0]} {cells[1]} "
              + " ".join(f"{100 * row[f'{f}|two_stage']:>4.0f}/{100 * row[f'{f}|end_to_end']:<4.0f}%".rjust(11)
                         for f in hits))
    out = {"machine": platform.machine(), "cores": os.cpu_count(), "participants": args.participants,
           "duration_s": args.duration, "sound_mae_deg": SOUND_MAE_DEG, "n_sound": dict(n_sound),
           "n_recordings": len(study.recordings), "sound_warned": {m: dict(sound[m]) for m in METHODS},
           "rows": rows, "hits": hits, "examples": examples,
           "mae_deg": {m: [float(e) for e in errors[m]] for m in METHODS},
           "seconds": time.perf_counter() - began}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json} ({time.perf_counter() - began:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
