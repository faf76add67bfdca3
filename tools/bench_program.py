"""Benchmark of the end-to-end MathematicalProgram with and without a user constraint: the
structured LM (no constraints), solver "al" (augmented Lagrangian around the LM, reading the
program) and SNOPT / IPOPT on the same program, on 50- and 450-frame recordings.

Constraints, in every frame the ball is held (frame constraints, equalities per frame): "contact"
(the index fingertip at its true distance from the ball's centre: a known object pose and contact),
"aperture" (the thumb-index tip distance at its true value: a measured grip aperture), and
"on_surface" (the fingertip on the ball's surface, which the synthetic grasp never reaches: 5 cm or
more from the truth, so the constraint fights the detections).
Per run: wall time, iterations (SNOPT / IPOPT: objective evaluations), final cost relative to the
best of its row group, the largest violation (m, from the model's kinematics), the status and the
peak memory (the process so far; SNOPT / IPOPT: their own process). All start from the two-stage
fit; SNOPT and IPOPT run in a forked process stopped ``--time-limit`` + 30 s after it started
(IPOPT stops itself at ``--time-limit``, ``max_wall_time``; SNOPT's "Time limit" is accepted
and not honoured).
``--options-frames N`` adds the measured effect of each SNOPT / IPOPT setting on the unconstrained
N-frame program, one setting added at a time: the reprojection cost per frame or in runs of 16
frames, SNOPT's variable scaling from the Gauss-Newton diagonal and its dense quasi-Newton Hessian,
IPOPT's quasi-Newton (its initial matrix and memory, ``program_solver.IPOPT_QUASI_NEWTON``).
Prints a table and writes JSON.
Usage: python tools/bench_program.py [--frames 50 450] [--time-limit 90]
       [--options-frames 50] [--json out/bench/program.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand import synthetic as syn
from drakehand.end_to_end.frame_constraints import add_marker_distance
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program
from drakehand.end_to_end.program_solver import solve_program
from drakehand.model import load_model
from drakehand.two_stage import fit_two_stage


def truth_tips(model, participant, rec, frames) -> np.ndarray:
    """(len(frames), 2, 3) true index and thumb tip positions."""
    return model.marker_kinematics(rec.coordinates[frames], participant.scales, participant.offsets,
                                   markers=["index_tip", "thumb_tip"], with_jacobians=False).positions


def targets(model, participant, rec, kind: str, frames) -> np.ndarray:
    """Per frame, the distance the constraint asks for (m)."""
    truth = truth_tips(model, participant, rec, frames)
    if kind == "contact":
        return np.linalg.norm(truth[:, 0] - rec.object.p_WO[frames], axis=1)
    if kind == "on_surface":
        return np.full(len(frames), rec.object.shape.radius)
    return np.linalg.norm(truth[:, 0] - truth[:, 1], axis=1)


def constrain(program, model, participant, rec, kind: str, frames: np.ndarray) -> None:
    d = targets(model, participant, rec, kind, frames)
    if kind in ("contact", "on_surface"):
        add_marker_distance(program, "index_tip", points=rec.object.p_WO[frames], frames=frames, lower=d, upper=d,
                            name=kind)
    else:
        add_marker_distance(program, "index_tip", other="thumb_tip", frames=frames, lower=d, upper=d, name=kind)


def violation(model, participant, rec, kind: str, frames, q, scales, offsets) -> float:
    if kind == "none":
        return 0.0
    p = model.marker_kinematics(q[frames], scales, offsets, markers=["index_tip", "thumb_tip"],
                                with_jacobians=False).positions
    d = targets(model, participant, rec, kind, frames)
    other = p[:, 1] if kind == "aperture" else rec.object.p_WO[frames]
    return float(np.abs(np.linalg.norm(p[:, 0] - other, axis=1) - d).max())


#: IPOPT's own defaults of what ``program_solver.IPOPT_QUASI_NEWTON`` sets
IPOPT_OWN = {"limited_memory_initialization": "scalar1", "limited_memory_max_history": 6}

#: the settings compared by --options-frames: (solver, label, frames per cost, scaling, dense Hessian, options)
SETTINGS = [
    ("snopt", "per-frame costs, no scaling, limited-memory Hessian", 1, False, False, {}),
    ("snopt", "+ variable scaling", 1, True, False, {}),
    ("snopt", "+ dense Hessian", 1, True, True, {}),
    ("snopt", "+ runs of 16 frames (the default)", 16, True, True, {}),
    ("ipopt", "per-frame costs, IPOPT's own quasi-Newton (scalar1, 6 pairs)", 1, False, None, IPOPT_OWN),
    ("ipopt", "+ runs of 16 frames", 16, False, None, IPOPT_OWN),
    ("ipopt", "+ scalar2 initialisation, 50 pairs (the default)", 16, False, None, {}),
]


KINDS = ("none", "contact", "aperture", "on_surface")


def count_evaluations(program) -> list:
    """Add a zero cost that counts the objective's evaluations (it changes neither the objective
    nor its gradient); returns the counter [n]."""
    count = [0]

    def zero(x):
        count[0] += 1
        return 0.0 * x[0]
    program.prog.AddCost(zero, vars=program.scales[:1])
    return count


def run_program_solver(program, solver: str, args, scaling: bool = True, dense_hessian: bool | None = None,
                       options: dict | None = None, max_iterations: int | None = None):
    """(q, scales, offsets, evaluations, status, peak MB) of SNOPT / IPOPT on the program, solved in
    a forked process stopped after ``--time-limit`` s (SNOPT accepts a "Time limit" option and does
    not honour it): a run stopped there returns its start and the status "stopped at the time limit"."""
    options = dict(options or {})
    if solver == "ipopt":
        options["max_wall_time"] = float(args.time_limit)
    limit = max_iterations or args.max_iterations
    receive, send = multiprocessing.get_context("fork").Pipe(duplex=False)

    def solve():
        count = count_evaluations(program)
        result = solve_program(program, solver=solver, max_iterations=limit, scaling=scaling,
                               dense_hessian=dense_hessian, options=options)
        send.send((program.solution(result), f"{count[0]} evaluations", result.get_solution_result(),
                   resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))

    child = multiprocessing.get_context("fork").Process(target=solve)
    child.start()
    if receive.poll(args.time_limit + 30):  # IPOPT's own limit first; a margin for its last iteration
        (q, scales, offsets), evaluations, status, peak = receive.recv()
        child.join()
        return q, scales, offsets, evaluations, status, peak
    child.terminate()
    child.join()
    guess = program.prog.GetInitialGuess
    return ([guess(v) for v in program.q], guess(program.scales), guess(program.offsets),
            "-", f"stopped at the time limit ({args.time_limit + 30:.0f} s)",
            resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)


#: a row's solution counts as feasible (for the best cost of its group) within this violation (m)
FEASIBLE_M = 1e-6


def with_cost_relative_to_best(group: list) -> list:
    """The rows of one group with their final cost relative to the group's lowest among the rows
    that satisfy the constraint (violation <= ``FEASIBLE_M``)."""
    best = min((g["final_cost"] for g in group if g["violation_m"] <= FEASIBLE_M),
               default=min(g["final_cost"] for g in group))
    return [dict(g, cost_relative_to_best=(g["final_cost"] - best) / best) for g in group]


def save(path: str, machine: str, rows: list) -> None:
    """The rows so far as JSON (after every run: an interrupted benchmark keeps what it measured)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(dict(machine=machine, rows=rows), indent=2, default=str))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[50, 450])
    parser.add_argument("--program-solvers-up-to", type=int, default=450,
                        help="run SNOPT and IPOPT on recordings of at most this many frames")
    parser.add_argument("--max-iterations", type=int, default=100000, help="SNOPT major / IPOPT iterations")
    parser.add_argument("--time-limit", type=float, default=90.0,
                        help="SNOPT / IPOPT time limit (s; IPOPT's max_wall_time, then 30 s more for either)")
    parser.add_argument("--options-frames", type=int, default=0,
                        help="measure each SNOPT / IPOPT setting on the unconstrained program of this many frames")
    parser.add_argument("--options-iterations", type=int, default=300,
                        help="SNOPT major / IPOPT iterations of each setting measured by --options-frames")
    parser.add_argument("--constraints", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--json", default="out/bench/program.json")
    args = parser.parse_args()
    model = load_model("right")
    rig = syn.make_rig(seed=11)
    participant = syn.make_participant(model, "P01", seed=11)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    rows = []
    for n in ([args.options_frames] if args.options_frames else []) + list(args.frames):
        options_study = bool(args.options_frames) and not rows
        rec = syn.simulate_recording(model, rig, participant, "grasp_ball", duration=n / 30, seed=11)
        init = fit_two_stage(model, rig, {rec.name: rec.keypoints})
        r = init.recordings[0]
        q0 = [np.where(np.isfinite(r.coordinates), r.coordinates, np.nanmedian(r.coordinates, axis=0))]
        problem = EndToEndProblem(model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
        held = np.flatnonzero(rec.object.held)
        if options_study:
            group = []
            for solver, label, frames_per_cost, scaling, dense, options in [("lm", "reference", 0, 0, 0, 0)] + SETTINGS:
                with threadpool_limits(limits=1):
                    start = time.perf_counter()
                    if solver == "lm":
                        out = solve_lm(problem, q0, init.scales, init.offsets)
                        q, scales, offsets, iterations, status = out.q, out.scales, out.offsets, out.iterations, \
                            out.status
                    else:
                        program = build_program(problem, start=(q0, init.scales, init.offsets),
                                                     frames_per_cost=frames_per_cost)
                        q, scales, offsets, iterations, status, peak = run_program_solver(
                            program, solver, args, scaling, dense, options, args.options_iterations)
                    seconds = time.perf_counter() - start
                if solver == "lm":
                    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                group.append(dict(frames=n, constraint="none", constrained_frames=0, solver=solver, setting=label,
                                  seconds=seconds, iterations=iterations,
                                  final_cost=float(problem.cost(q, scales, offsets)), violation_m=0.0,
                                  status=status, peak_mb=peak))
                print(f"  {n} frames, {solver} {label}: {seconds:.1f} s, {status}", flush=True)
                save(args.json, machine, rows + group)
            rows += with_cost_relative_to_best(group)
            continue
        solvers = ["lm", "al"] + (["snopt", "ipopt"] if n <= args.program_solvers_up_to else [])
        for kind in args.constraints:
            group = []
            for solver in solvers:
                if solver == "lm" and kind != "none":
                    continue
                with threadpool_limits(limits=1):
                    start = time.perf_counter()
                    if solver == "lm":
                        out = solve_lm(problem, q0, init.scales, init.offsets)
                        q, scales, offsets = out.q, out.scales, out.offsets
                        iterations, status, cost = out.iterations, out.status, out.final_cost
                    else:
                        program = build_program(problem, start=(q0, init.scales, init.offsets))
                        if kind != "none":
                            constrain(program, model, participant, rec, kind, held)
                        if solver == "al":
                            result = solve_program(program, "al")
                            o = result.outcome
                            q, scales, offsets = o.q, o.scales, o.offsets
                            iterations = f"{o.iterations} ({result.outer_iterations} outer)"
                            status, cost = o.status, o.final_cost
                        else:
                            q, scales, offsets, iterations, status, peak = run_program_solver(program, solver, args)
                            cost = problem.cost(q, scales, offsets)
                    seconds = time.perf_counter() - start
                if solver in ("lm", "al"):
                    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MB, the process so far
                row = dict(frames=n, constraint=kind, constrained_frames=0 if kind == "none" else len(held),
                           solver=solver, setting="", seconds=seconds, iterations=iterations, final_cost=float(cost),
                           violation_m=violation(model, participant, rec, kind, held, q[0], scales,
                                                                 offsets), status=status,
                           peak_mb=peak)
                group.append(row)
                print(f"  {n} frames, {kind}, {solver}: {seconds:.1f} s, {status}", flush=True)
                save(args.json, machine, rows + group)
            rows += with_cost_relative_to_best(group)
    print(f"\nthe end-to-end program, grasp_ball, 8 cameras, right arm; {machine}\n")
    print(f"{'frames':>6} {'constraint':10} {'solver':6} {'time s':>8} {'iterations':>16} {'cost':>11} "
          f"{'rel. best':>9} {'violation m':>11} {'max RSS MB':>10}  status  setting")
    for r in rows:
        print(f"{r['frames']:6d} {r['constraint']:10} {r['solver']:6} {r['seconds']:8.1f} {str(r['iterations']):>16} "
              f"{r['final_cost']:11.6f} {r['cost_relative_to_best']:9.1e} {r['violation_m']:11.1e} "
              f"{r['peak_mb']:10.0f}  {r['status']}  {r['setting']}")
    for n in args.frames:
        base = [r for r in rows if r["frames"] == n and r["solver"] == "lm" and not r["setting"]]
        for r in rows:
            if r["frames"] == n and r["solver"] != "lm" and not r["setting"] and base:
                target = {"al": "10" if r["constraint"] == "on_surface" else "3"}.get(r["solver"], "30")
                print(f"{n} frames, {r['constraint']}: {r['solver']} {r['seconds'] / base[0]['seconds']:.1f} x the "
                      f"unconstrained LM (target <= {target} x), {r['status']}")
    save(args.json, machine, rows)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
