"""Benchmark of the end-to-end fit: one 450-frame recording, a 20-recording session, solvers side
by side on the same 50-frame program, accuracy against ground truth (with the two-stage method),
and the distal joints' accuracy in two worlds of fingertip keypoint placement.

Prints tables and writes JSON.
Usage: python tools/bench_end_to_end.py [--json out/bench_end_to_end.json] [--quick]
  --quick: a 4-recording session instead of 20 (for a fast look).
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
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.ceres_lowering import solve_with_ceres
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program
from drakehand.end_to_end.program_solver import solve_program
from drakehand.model import load_model
from drakehand.two_stage import TwoStageConfig, fit_two_stage

INIT = TwoStageConfig(uncertainty=False)  # the two-stage initialisation as fit_end_to_end makes it


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def single_recording(model) -> dict:
    study = syn.make_study(model, n_participants=1, tasks=("grasp_ball",), seed=11)
    recordings = {r.name: r.keypoints for r in study.recordings}
    start = time.perf_counter()
    init = fit_two_stage(model, study.rig, recordings, INIT)
    t_init = time.perf_counter() - start
    problem = EndToEndProblem(model, study.rig, recordings, EndToEndConfig())
    with threadpool_limits(limits=1):
        out = solve_lm(problem, [r.coordinates for r in init.recordings], init.scales, init.offsets)
        # the same fit again in this process: its first one also pays for first touches of memory
        again = solve_lm(problem, [r.coordinates for r in init.recordings], init.scales, init.offsets)
    return dict(case="1 recording x 450 frames", solver="lm", frames=450,
                init_seconds=t_init, seconds=out.seconds, iterations=out.iterations,
                final_cost=out.final_cost, converged=out.converged, timings=out.timings,
                per_iteration=out.details["per_iteration"], repeat_seconds=again.seconds,
                repeat_timings=again.timings, repeat_per_iteration=again.details["per_iteration"],
                peak_memory_mb=peak_mb())


def session(model, n_recordings: int) -> tuple[dict, dict]:
    tasks = list(syn.TASKS)
    per_task = int(np.ceil(n_recordings / len(tasks)))
    study = syn.make_study(model, n_participants=1, tasks=tasks, recordings_per_task=per_task, seed=12)
    recs = study.recordings[:n_recordings]
    recordings = {r.name: r.keypoints for r in recs}
    start = time.perf_counter()
    init = fit_two_stage(model, study.rig, recordings, INIT)
    t_init = time.perf_counter() - start
    start = time.perf_counter()
    result = fit_end_to_end(model, study.rig, recordings, initial=init)
    t_fit = time.perf_counter() - start
    row = dict(case=f"session {len(recs)} recordings x 450 frames", solver="lm",
               frames=sum(r.keypoints.n_frames for r in recs), init_seconds=t_init, seconds=t_fit,
               iterations=result.report.iterations, final_cost=result.report.final_cost,
               converged=result.converged, peak_memory_mb=peak_mb())
    participant = study.participants[0]
    accuracy = {}
    for method, res in (("two_stage", init), ("end_to_end", result)):
        errors = np.concatenate([np.degrees(np.abs(f.coordinates - r.coordinates))
                                 for f, r in zip(res.recordings, recs)])
        per_task = {}
        for f, r in zip(res.recordings, recs):
            e = np.degrees(np.abs(f.coordinates - r.coordinates))[:, 6:]
            per_task.setdefault(r.task, []).append(float(np.nanmean(e)))
        accuracy[method] = dict(
            per_joint_mae_deg=dict(zip(model.coordinate_names, np.nanmean(errors, axis=0).tolist())),
            per_task_mae_deg={k: float(np.mean(v)) for k, v in per_task.items()},
            mean_mae_deg_arm_hand=float(np.nanmean(errors[:, 6:])),
            scale_error_percent=dict(zip(model.scale_group_names,
                                         (100 * (res.scales / participant.scales - 1)).tolist())),
            converged_recordings=int(sum(f.converged for f in res.recordings)))
    return row, accuracy


def solvers_side_by_side(model, frames: int = 50, snopt_iterations: int = 300) -> list[dict]:
    rig = syn.make_rig(seed=13)
    participant = syn.make_participant(model, "P01", seed=13)
    rec = syn.simulate_recording(model, rig, participant, "asl_b", duration=frames / 30,
                                 repetitions=1, seed=13)
    problem = EndToEndProblem(model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    init = fit_two_stage(model, rig, {rec.name: rec.keypoints})
    q0, s0, d0 = [init.recordings[0].coordinates], init.scales, init.offsets
    rows = []
    with threadpool_limits(limits=1):
        lm = solve_lm(problem, q0, s0, d0)
        rows.append(dict(solver="lm (drakehand)", seconds=lm.seconds, iterations=lm.iterations,
                         final_cost=lm.final_cost, converged=lm.converged, status=lm.status))
        ceres = solve_with_ceres(problem, q0, s0, d0)
        rows.append(dict(solver="ceres (pyceres)", seconds=ceres.seconds, iterations=ceres.iterations,
                         final_cost=ceres.final_cost, converged=ceres.converged, status=ceres.status))
        program = build_program(problem)
        program.set_initial_guess(q0, s0, d0)
        result = solve_program(program, solver="snopt", max_iterations=snopt_iterations)
        seconds = result.outcome.seconds
        cost = problem.cost(*program.solution(result))
        rows.append(dict(solver=f"snopt (Drake, {snopt_iterations} major its max)", seconds=seconds,
                         iterations=-1, final_cost=cost, converged=bool(result.is_success()),
                         status=str(result.get_solution_result()).split(".")[-1]))
    best = min(r["final_cost"] for r in rows)
    for r in rows:
        r["cost_ratio_to_best"] = r["final_cost"] / best
        r["frames"] = frames
    return rows


def trajectory_choice(model) -> list[dict]:
    """Per-frame coordinates vs cubic B-splines (knot every k frames) on the same two recordings
    (realistic noise, outliers, occlusion), from the same two-stage start."""
    study = syn.make_study(model, n_participants=1, tasks=("asl_o", "grasp_bottle"), duration=8.0,
                           seed=14)
    recordings = {r.name: r.keypoints for r in study.recordings}
    init = fit_two_stage(model, study.rig, recordings)
    q0 = [r.coordinates for r in init.recordings]
    rows = []
    with threadpool_limits(limits=1):
        for trajectory, spacing in (("per_frame", 1), ("bspline", 2), ("bspline", 3), ("bspline", 5)):
            config = EndToEndConfig(trajectory=trajectory, knot_spacing_frames=spacing)
            problem = EndToEndProblem(model, study.rig, recordings, config)
            out = solve_lm(problem, q0, init.scales, init.offsets)
            errors = np.concatenate([np.degrees(np.abs(q - r.coordinates))[:, 6:]
                                     for q, r in zip(out.q, study.recordings)])
            rows.append(dict(trajectory=trajectory if trajectory == "per_frame" else f"bspline k={spacing}",
                             variables=int(sum(b.n_variables for b in problem.bases)),
                             seconds=out.seconds, iterations=out.iterations,
                             converged=out.converged, mae_deg=float(np.nanmean(errors))))
    return rows


def distal_gauge(model, n_participants: int = 4, tip_across_sd=(0.003, 0.001)) -> list[dict]:
    """Mean error of the distal joints (DIP, thumb IP) against the other arm and hand joints, per
    participant and method, in two synthetic worlds: fingertip keypoints spread across the
    finger's axis as much as every other keypoint (3 mm), and by the 1 mm the fits' priors declare
    (``drakehand.model.keypoint_placement``). Two 10 s recordings per participant (asl_b,
    grasp_ball), realistic noise, outliers and occlusion."""
    distal = [model.coordinate_names.index(c) for c in model.table.distal_coordinates]
    others = [i for i in range(6, model.n_coordinates) if i not in distal]
    rows = []
    for across in tip_across_sd:
        for p in range(n_participants):
            study = syn.make_study(model, n_participants=1, tasks=("asl_b", "grasp_ball"), duration=10.0,
                                   seed=40 + p, tip_across_sd=across)
            recordings = {r.name: r.keypoints for r in study.recordings}
            init = fit_two_stage(model, study.rig, recordings)
            result = fit_end_to_end(model, study.rig, recordings, initial=init)
            for method, res in (("two_stage", init), ("end_to_end", result)):
                errors = np.concatenate([np.degrees(np.abs(f.coordinates - r.coordinates))
                                         for f, r in zip(res.recordings, study.recordings)])
                mae = np.nanmean(errors, axis=0)
                rows.append(dict(tip_across_sd_mm=1000 * across, participant=p + 1, method=method,
                                 distal_mae_deg={model.coordinate_names[i]: float(mae[i]) for i in distal},
                                 distal_mean_deg=float(np.mean(mae[distal])),
                                 other_mean_deg=float(np.mean(mae[others]))))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="out/bench_end_to_end.json")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    model = load_model("right")
    print(f"end-to-end benchmark, {os.cpu_count()} cores, {platform.platform()}")
    rows = [single_recording(model)]
    session_row, accuracy = session(model, 4 if args.quick else 20)
    rows.append(session_row)
    print(f"\n{'case':36} {'init s':>7} {'fit s':>7} {'its':>4} {'cost':>10} {'conv':>5} {'peak MB':>8}")
    for r in rows:
        print(f"{r['case']:36} {r['init_seconds']:>7.1f} {r['seconds']:>7.1f} {r['iterations']:>4} "
              f"{r['final_cost']:>10.4f} {str(r['converged']):>5} {r['peak_memory_mb']:>8.0f}")
    first = rows[0]
    for label, key in (("", ""), (" again (the same fit, in the same process)", "repeat_")):
        print(f"time in the 450-frame fit{label}: {first[key + 'seconds']:.2f} s; "
              + ", ".join(f"{k} {v:.2f} s" for k, v in first[key + "timings"].items()))
    print("\nper iteration of the 450-frame fit, first and again (0: the start; seconds, and calls)")
    print(f"{'it':>3} {'linearize':>10} {'solve':>8} {'solves':>6} {'cost':>8} {'evals':>6}   "
          f"{'linearize':>10} {'solve':>8} {'cost':>8}")
    for k, (it, re) in enumerate(zip(first["per_iteration"], first["repeat_per_iteration"])):
        print(f"{k:>3} {it['linearize']:>10.3f} {it['linear_solve']:>8.3f} {it['linear_solve_calls']:>6} "
              f"{it['cost_evaluation']:>8.3f} {it['cost_evaluation_calls']:>6}   {re['linearize']:>10.3f} "
              f"{re['linear_solve']:>8.3f} {re['cost_evaluation']:>8.3f}")
    side = solvers_side_by_side(model)
    print("\nsame 50-frame program (scales and offsets free), from the two-stage start")
    print(f"{'solver':38} {'s':>8} {'its':>5} {'final cost':>12} {'x best':>8} {'status':>16}")
    for r in side:
        print(f"{r['solver']:38} {r['seconds']:>8.2f} {r['iterations']:>5} {r['final_cost']:>12.6f} "
              f"{r['cost_ratio_to_best']:>8.4f} {r['status']:>16}")
    choice = trajectory_choice(model)
    print("\ntrajectory parameterisation (2 recordings x 240 frames, same two-stage start)")
    print(f"{'trajectory':16} {'variables':>9} {'s':>7} {'its':>4} {'conv':>5} {'MAE arm+hand':>13}")
    for r in choice:
        print(f"{r['trajectory']:16} {r['variables']:>9} {r['seconds']:>7.2f} {r['iterations']:>4} "
              f"{str(r['converged']):>5} {r['mae_deg']:>12.2f}°")
    print(f"\naccuracy vs ground truth, session of {session_row['frames'] // 450} recordings")
    names = model.coordinate_names
    print(f"{'coordinate':14} {'two-stage':>10} {'end-to-end':>11}")
    for n in names:
        print(f"{n:14} {accuracy['two_stage']['per_joint_mae_deg'][n]:>9.2f}° "
              f"{accuracy['end_to_end']['per_joint_mae_deg'][n]:>10.2f}°")
    for method in ("two_stage", "end_to_end"):
        a = accuracy[method]
        print(f"{method}: mean {a['mean_mae_deg_arm_hand']:.2f}° (arm + hand), converged "
              f"{a['converged_recordings']}, scale error % " + ", ".join(
                  f"{k} {v:+.1f}" for k, v in a["scale_error_percent"].items()))
        print("  per task: " + ", ".join(f"{k} {v:.1f}°" for k, v in a["per_task_mae_deg"].items()))
    gauge = distal_gauge(model, 2 if args.quick else 4)
    print("\ndistal joints (DIP, thumb IP) against the other arm + hand joints, mean error per participant")
    print(f"{'tip across':>10} {'P':>2} {'method':11} {'distal':>7} {'others':>7}  per distal joint")
    for r in gauge:
        print(f"{r['tip_across_sd_mm']:>7.0f} mm {r['participant']:>2} {r['method']:11} {r['distal_mean_deg']:>6.2f}° "
              f"{r['other_mean_deg']:>6.2f}°  " + " ".join(f"{k} {v:.1f}" for k, v in r["distal_mae_deg"].items()))
    for across in sorted({r["tip_across_sd_mm"] for r in gauge}, reverse=True):
        for method in ("two_stage", "end_to_end"):
            chosen = [r for r in gauge if r["tip_across_sd_mm"] == across and r["method"] == method]
            print(f"{across:>7.0f} mm all {method:11} {np.mean([r['distal_mean_deg'] for r in chosen]):>6.2f}° "
                  f"{np.mean([r['other_mean_deg'] for r in chosen]):>6.2f}°")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(benchmark="end_to_end", cpu_count=os.cpu_count(),
                                   machine=platform.platform(), rows=rows, solvers=side,
                                   trajectory_choice=choice, distal_gauge=gauge,
                                   accuracy=accuracy, peak_memory_mb=peak_mb()), indent=2))
    print(f"\npeak memory {peak_mb():.0f} MB\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
