"""Benchmark of the two-arm model against one arm, on the same keypoints: end-to-end fit time of a
450-frame recording (target: two arms in at most 2.2 x one arm's time), the LM solve from the same
two-stage start (the median ratio over blocks of four fits one, two, two, one, in which a drift of the
machine's speed cancels) and the whole ``fit_end_to_end`` (median of alternating repeats), memory against frames
(150, 300, 450: linear), accuracy per side against ground truth, both methods, and one iteration's
phases (linearisation, step, cost) each timed alone at the fit's final point (the fastest of
alternating repeats: the arithmetic's ratio, with the machine's interference between phases left out).

The two-arm recording is one synthetic recording of the two-arm model; the one-arm fits take its
right side's keypoints (with the shared thorax keypoints), renamed to the right-arm model's markers,
so both models see exactly the same detections of the right arm.

Prints tables and writes JSON.
Usage: python tools/bench_two_arms.py [--json out/bench/two_arms.json] [--task grasp_ball] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand import synthetic as syn
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.linearization import linearize, objective, step_blocks
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.step_system import solve_step
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.two_stage import fit_two_stage


def right_side_of(both, keypoints: Keypoints2D) -> Keypoints2D:
    """The right arm's and the thorax's keypoints, named as the right-arm model's markers."""
    keep = [i for i, n in enumerate(keypoints.keypoint_names)
            if both.marker_sides[both.marker_index(n)] in ("right", "")]
    names = tuple(both.marker_base_names[both.marker_index(keypoints.keypoint_names[i])] for i in keep)
    return Keypoints2D(keypoints.data[:, :, keep], keypoints.camera_names, names, keypoints.fps)


def right_truth(both, right, q: np.ndarray) -> np.ndarray:
    return q[:, [both.coordinate_index(both.coordinate_name("right", n)) for n in right.coordinate_names]]


def errors_per_side(model, q_fit: np.ndarray, q_true: np.ndarray) -> dict:
    """Mean absolute error (deg) per side over the arm + hand coordinates, frames both solved."""
    ok = np.isfinite(q_fit).all(axis=1)
    error = np.degrees(np.abs(q_fit[ok] - q_true[ok]))
    out = {}
    for side in model.sides:
        columns = [i for i, s in enumerate(model.coordinate_sides) if s == side]
        arm = [i for i in columns if model.coordinate_group_of[i] in model.side_groups(side, ["arm", "wrist"])]
        hand = [i for i in columns if i not in arm]
        out[side] = {"all": float(error[:, columns].mean()), "arm": float(error[:, arm].mean()),
                     "hand": float(error[:, hand].mean())}
    return out


def initial_fit(model, rig, keypoints: Keypoints2D, name: str) -> dict:
    """The two-stage start of the end-to-end fit (timed)."""
    recordings = {name: keypoints}
    start = time.perf_counter()
    init = fit_two_stage(model, rig, recordings)
    q0 = [np.where(np.isfinite(r.coordinates), r.coordinates, np.nanmedian(r.coordinates, axis=0))
          for r in init.recordings]
    return dict(init=init, q0=q0, recordings=recordings, init_seconds=time.perf_counter() - start)


def timed_fit(model, rig, start: dict):
    problem = EndToEndProblem(model, rig, start["recordings"], EndToEndConfig())
    with threadpool_limits(limits=1):
        return solve_lm(problem, start["q0"], start["init"].scales, start["init"].offsets)


def iteration_phases(runs: dict, rig, starts: dict, outcomes: dict, repeats: int = 7) -> dict:
    """Per model, the fastest of ``repeats`` alternating timings (s) of one LM iteration's phases at
    its fit's final point: the linearisation (into the earlier one's arrays, as the fit does), a step
    (with a kept workspace) and a cost evaluation."""
    cases = {}
    for label, (model, _, _) in runs.items():
        problem = EndToEndProblem(model, rig, starts[label]["recordings"], EndToEndConfig())
        out = outcomes[label]
        V, y, G = [np.asarray(q) for q in out.q], np.r_[out.scales, out.offsets.ravel()], model.n_scale_groups
        lin = linearize(problem, V, y, G)
        free_v = [np.ones(g.shape, bool) for g in lin.g_vars]
        cases[label] = dict(problem=problem, V=V, y=y, G=G, lin=lin, free_v=free_v, workspace={},
                            blocks=step_blocks(problem), free_y=np.ones(lin.g_y.size, bool))
    best = {label: dict.fromkeys(("linearize", "step", "cost"), np.inf) for label in runs}
    with threadpool_limits(limits=1):
        for _ in range(repeats):
            for label, c in cases.items():
                t0 = time.perf_counter()
                c["lin"] = linearize(c["problem"], c["V"], c["y"], c["G"], None, c["lin"])
                t1 = time.perf_counter()
                solve_step(c["lin"], c["free_v"], c["free_y"], 1e-4, c["blocks"], c["workspace"])
                t2 = time.perf_counter()
                objective(c["problem"], c["V"], c["y"], c["G"])
                t3 = time.perf_counter()
                for key, seconds in (("linearize", t1 - t0), ("step", t2 - t1), ("cost", t3 - t2)):
                    best[label][key] = min(best[label][key], seconds)
    return best


def memory_of_fit(model, rig, keypoints: Keypoints2D, q0, scales, offsets, iterations: int = 3) -> float:
    """Peak traced memory (MB) of building the problem and a few LM iterations."""
    tracemalloc.start()
    problem = EndToEndProblem(model, rig, {"r": keypoints}, EndToEndConfig(max_iterations=iterations))
    with threadpool_limits(limits=1):
        solve_lm(problem, [q0], scales, offsets)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return peak


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="out/bench/two_arms.json")
    parser.add_argument("--task", default="grasp_ball")
    parser.add_argument("--repeats", type=int, default=3, help="fits of each model, alternating (median)")
    args = parser.parse_args()
    both, right = load_model("both"), load_model("right")
    rig = syn.make_rig(seed=11)
    participant = syn.make_participant(both, "P01", seed=11)
    rec = syn.simulate_recording(both, rig, participant, args.task, duration=15.0, seed=11)
    frames = rec.keypoints.n_frames
    one = right_side_of(both, rec.keypoints)
    runs = {"one arm (right)": (right, one, right_truth(both, right, rec.coordinates)),
            "two arms": (both, rec.keypoints, rec.coordinates)}
    starts = {label: initial_fit(model, rig, keypoints, rec.name) for label, (model, keypoints, _) in runs.items()}
    seconds = {label: [] for label in runs}
    whole = {label: [] for label in runs}
    outcomes = {}
    labels = list(runs)
    block_ratios = []  # per block of four fits one, two, two, one: a drift of the machine's speed cancels
    for _ in range(args.repeats):
        block = {label: 0.0 for label in labels}
        for label in labels + labels[::-1]:
            outcomes[label] = timed_fit(runs[label][0], rig, starts[label])
            seconds[label].append(outcomes[label].seconds)
            block[label] += outcomes[label].seconds
        block_ratios.append(block["two arms"] / block["one arm (right)"])
    for _ in range(args.repeats):  # what a user calls: two-stage start, swap undo, LM, checks (alternating)
        for label, (model, _, _) in runs.items():
            t0 = time.perf_counter()
            fit_end_to_end(model, rig, starts[label]["recordings"])
            whole[label].append(time.perf_counter() - t0)
    rows = {}
    for label, (model, keypoints, truth) in runs.items():
        out, init = outcomes[label], starts[label]["init"]
        q_e2e, q_two = out.q[0], init.recordings[0].coordinates
        median = float(np.median(seconds[label]))
        rows[label] = dict(
            coordinates=model.n_coordinates, keypoints=keypoints.n_keypoints, frames=frames,
            init_seconds=starts[label]["init_seconds"], seconds=median, seconds_all=seconds[label],
            whole_fit_seconds=float(np.median(whole[label])), whole_fit_seconds_all=whole[label],
            iterations=out.iterations, seconds_per_iteration=median / max(out.iterations, 1),
            converged=bool(out.converged), message=out.message, timings=out.timings,
            accuracy={"end_to_end": errors_per_side(model, q_e2e, truth),
                      "two_stage": errors_per_side(model, q_two, truth)},
            _start=(q_e2e, out.scales, out.offsets))
    ratio = float(np.median(block_ratios))
    ratio_of_medians = rows["two arms"]["seconds"] / rows["one arm (right)"]["seconds"]
    ratio_per_iteration = ratio * rows["one arm (right)"]["iterations"] / rows["two arms"]["iterations"]
    fastest = min(seconds["two arms"]) / min(seconds["one arm (right)"])  # (the fits the machine disturbed least)
    whole_ratio = rows["two arms"]["whole_fit_seconds"] / rows["one arm (right)"]["whole_fit_seconds"]

    phases = iteration_phases(runs, rig, starts, outcomes)
    memory = []
    q_full, scales, offsets = rows["two arms"].pop("_start")
    rows["one arm (right)"].pop("_start")
    for n in (150, 300, 450):
        kp = rec.keypoints.select(frames=slice(0, n))
        memory.append(dict(frames=n, peak_mb=memory_of_fit(both, rig, kp, q_full[:n], scales, offsets)))

    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"two arms vs one arm, {args.task}, {frames} frames, 8 cameras; {machine}\n")
    print(f"{'model':16} {'coords':>6} {'kp':>4} {'init s':>7} {'fit s':>7} {'its':>4} {'s/it':>6}  "
          f"{'e2e R':>6} {'e2e L':>6} {'2st R':>6} {'2st L':>6}  (MAE deg, arm + hand)")
    for label, r in rows.items():
        acc = r["accuracy"]
        cells = [f"{acc[m].get(s, {}).get('all', float('nan')):6.2f}" for m in ("end_to_end", "two_stage")
                 for s in ("right", "left")]
        print(f"{label:16} {r['coordinates']:6d} {r['keypoints']:4d} {r['init_seconds']:7.1f} {r['seconds']:7.1f} "
              f"{r['iterations']:4d} {r['seconds_per_iteration']:6.2f}  " + " ".join(cells))
    print(f"\ntwo arms / one arm: fit time {ratio:.2f} x (median over {args.repeats} blocks of four fits one, two, "
          f"two, one: {', '.join(f'{x:.2f}' for x in block_ratios)}), per iteration {ratio_per_iteration:.2f} x "
          f"(target <= 2.2 x)")
    print(f"  ratio of the median fits: {ratio_of_medians:.2f} x ({2 * args.repeats} fits each)")
    print(f"  fastest fit of each: {min(seconds['two arms']):.2f} s / {min(seconds['one arm (right)']):.2f} s = "
          f"{fastest:.2f} x")
    print(f"whole fit_end_to_end (two-stage start, swap undo, LM, checks): {whole_ratio:.2f} x, " + ", ".join(
        f"{label} {r['whole_fit_seconds']:.1f} s" for label, r in rows.items()))
    for label, r in rows.items():
        print(f"  {label}: {', '.join(f'{t:.2f}' for t in r['seconds_all'])} s; " + ", ".join(
            f"{k} {v:.2f} s" for k, v in r["timings"].items()) + f" (last fit); {r['message']}")
    one_it, two_it = (sum(phases[label].values()) for label in ("one arm (right)", "two arms"))
    print("one iteration's phases alone at the fit's end (fastest of 7 alternating): " + ", ".join(
        f"{k} {phases['two arms'][k] * 1e3:.0f} / {phases['one arm (right)'][k] * 1e3:.0f} ms = "
        f"{phases['two arms'][k] / phases['one arm (right)'][k]:.2f} x" for k in phases["two arms"])
          + f"; the iteration {two_it / one_it:.2f} x")
    print("memory of the two-arm fit (tracemalloc peak): " + ", ".join(
        f"{m['frames']} frames {m['peak_mb']:.0f} MB" for m in memory))
    per_frame = [m["peak_mb"] / m["frames"] for m in memory]
    print(f"  per frame {', '.join(f'{v:.2f}' for v in per_frame)} MB")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, task=args.task, runs=rows, ratio=ratio,
                                               ratio_per_iteration=ratio_per_iteration, block_ratios=block_ratios,
                                               ratio_of_medians=ratio_of_medians,
                                               ratio_of_fastest=fastest,
                                               whole_fit_ratio=whole_ratio,
                                               iteration_phases_alone=phases,
                                               iteration_ratio_alone=two_it / one_it,
                                               memory=memory),
                                          indent=2, default=float))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
