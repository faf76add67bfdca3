"""Why the end-to-end LM needs its iterations: along its steps, the curvature of the objective
against the Gauss-Newton model's.

One synthetic 450-frame recording, solved from the two-stage start. After k iterations (k from
--after), at the point the solver reached: the cost's excess over the converged optimum (a solve to
a 1e-13 tolerance), the next damped Gauss-Newton step d at the solver's damping, and along d the
curvature of the objective, d^T H d from central differences of the exact gradient, against the
model's d^T H_GN d. A ratio near 1: the model is right along the step and the iterations converge
fast; well above 1: the residuals' second derivatives (large residuals) carry curvature the model
does not see, and the iterations converge linearly along d. Also per step the coordinates that
move most. Prints a table and writes JSON.
Usage: python tools/bench_curvature.py [--after 1 2 4 8] [--seed 12] [--json out/bench/curvature.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import numpy as np
from bench_speed import filled_coordinates  # (this folder: the same start as that benchmark's)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--after", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--json", default="out/bench/curvature.json")
    args = parser.parse_args()
    from threadpoolctl import threadpool_limits

    from drakehand import synthetic as syn
    from drakehand.end_to_end import linearization as lin_
    from drakehand.end_to_end import lm_solver as lm
    from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
    from drakehand.end_to_end.step_system import solve_step
    from drakehand.model import load_model
    from drakehand.two_stage import TwoStageConfig, fit_two_stage

    model = load_model()
    study = syn.make_study(model, n_participants=1, tasks=(syn.TASKS[0],), seed=args.seed)
    recording = study.recordings[0]
    recordings = {recording.name: recording.keypoints}
    init = fit_two_stage(model, study.rig, recordings, TwoStageConfig(uncertainty=False))
    problem = EndToEndProblem(model, study.rig, recordings, EndToEndConfig())
    q0 = [filled_coordinates(r.coordinates) for r in init.recordings]
    G = model.n_scale_groups
    rows = []
    with threadpool_limits(limits=1):
        optimum = lm.solve_lm(problem, q0, init.scales, init.offsets, function_tolerance=1e-13)
        default = lm.solve_lm(problem, q0, init.scales, init.offsets)
        for k in args.after:
            short = EndToEndProblem(model, study.rig, recordings, EndToEndConfig(max_iterations=k))
            out = lm.solve_lm(short, q0, init.scales, init.offsets)
            V, y = [np.asarray(out.q[0], float)], np.r_[out.scales, np.ravel(out.offsets)]
            lin = lin_.linearize(short, V, y, G)
            free_v = [np.ones(V[0].shape, bool)]
            free_y = short.fitted_shared.copy()
            dV, dy, _ = solve_step(lin, free_v, free_y, out.details["damping"], lin_.step_blocks(short))
            d = np.r_[dV[0].ravel(), dy]
            Hv, Hy = lin_.hessian_product(lin, dV, dy)
            model_curvature = float(d @ np.r_[Hv[0].ravel(), Hy])
            h = 1e-3
            plus = lin_.linearize(short, [V[0] + h * dV[0]], y + h * dy, G)
            minus = lin_.linearize(short, [V[0] - h * dV[0]], y - h * dy, G)
            difference = (np.r_[plus.g_vars[0].ravel(), plus.g_y] - np.r_[minus.g_vars[0].ravel(), minus.g_y]) / (2 * h)
            curvature = float(d @ difference)
            per_coordinate = np.sqrt((dV[0] ** 2).sum(axis=0))
            top = [model.coordinate_names[i] for i in np.argsort(per_coordinate)[::-1][:4]]
            excess = (out.final_cost - optimum.final_cost) / optimum.final_cost
            rows.append(dict(iterations=out.iterations, excess=excess,
                             step_norm=float(np.linalg.norm(d)), model_curvature=model_curvature,
                             curvature=curvature, ratio=curvature / model_curvature, moves_most=top))
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"\n{machine}; recording {recording.name}: {recording.keypoints.n_frames} frames, "
          f"{recording.keypoints.n_cameras} cameras; the default solve: {default.iterations} iterations, "
          f"excess {(default.final_cost - optimum.final_cost) / optimum.final_cost:.1e}; optimum after "
          f"{optimum.iterations}\n")
    print(f"{'after':>5} {'excess':>9} {'|d|':>8} {'dHd exact':>10} {'dHd GN':>10} {'ratio':>6}  moves most")
    for r in rows:
        print(f"{r['iterations']:5d} {r['excess']:9.1e} {r['step_norm']:8.3f} {r['curvature']:10.3e} "
              f"{r['model_curvature']:10.3e} {r['ratio']:6.2f}  {', '.join(r['moves_most'])}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, recording=recording.name,
                                               default_iterations=default.iterations,
                                               optimum_iterations=optimum.iterations, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
