# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The end-to-end fit as a Drake `MathematicalProgram`
#
# The problem the default solver minimises is available as a `MathematicalProgram`: named
# decision variables, one analytic-gradient cost per run of frames, quadratic smoothness and
# priors, bounding boxes for the joint limits. Three names from `drakehand` do the work:
# `build_program`, `add_marker_distance` (a constraint written once for many frames) and
# `solve_program` ("lm" without constraints, "al", "snopt", "ipopt"), whose result reads like
# Drake's `MathematicalProgramResult`. Here we add a constraint of our own (the index fingertip
# touches the ball's surface in every frame the ball is held), solve it with solver "al" over the
# whole recording, and then solve one small constrained program with "al", SNOPT and IPOPT and
# compare them.

# %%
import os

import numpy as np

from drakehand import (
    EndToEndConfig,
    EndToEndProblem,
    add_marker_distance,
    build_program,
    load_model,
    solve_program,
    synthetic,
)

QUICK = os.environ.get("DRAKEHAND_QUICK") == "1"
model = load_model("right")
rig = synthetic.make_rig(seed=0)
participant = synthetic.make_participant(model, "P01", seed=1)
full = synthetic.simulate_recording(model, rig, participant, "grasp_ball", seed=3)
frames = np.arange(60) if QUICK else np.arange(full.keypoints.n_frames)  # the whole recording
keypoints = full.keypoints.select(frames=frames)
held = np.flatnonzero(full.object.held[frames])
print(f"{len(frames)} frames, the ball held in {len(held)}")

# %% [markdown]
# ## The problem, its program and the unconstrained solution
# Scales and offsets are held at the participant's values (a calibrated participant): with
# `start=`, `build_program` fixes what the config does not fit at the start, which is also the
# initial guess.

# %%
config = EndToEndConfig(fit_scales=False, fit_offsets=False)
problem = EndToEndProblem(model, rig, {"ball": keypoints}, config)
q0 = full.coordinates[frames] + np.radians(2) * np.random.default_rng(0).normal(size=(len(frames), model.n_coordinates))
start = ([q0], participant.scales, participant.offsets)
program = build_program(problem, start=start)
prog = program.prog
print(prog.num_vars(), "decision variables, e.g.", program.q[0][0][10], program.scales[4])
print(len(prog.GetAllCosts()), "costs, e.g.", [c.evaluator().get_description() for c in prog.GetAllCosts()[:2]])
print(len(prog.bounding_box_constraints()), "bounding-box constraints (joint limits, held parameters)")
lm = solve_program(program, "lm")
print(f"lm: {lm.get_solution_result()}, cost {lm.get_optimal_cost():.4f} in {lm.outcome.iterations} iterations, "
      f"{lm.outcome.seconds:.2f} s")
assert lm.is_success()

# %% [markdown]
# ## A constraint of our own: fingertip on the ball
# distance(index_tip, ball centre) = ball radius in every frame the ball is held. A frame
# constraint is written once for all those frames: the program gets one ordinary Drake binding per
# frame (SNOPT and IPOPT see them like any other), and solver "al" evaluates them in one batch.
# (The synthetic ball rests against the palm and the simulated grasp does not wrap the fingertips
# around it, so the constraint has work to do.) Any constraint added with Drake's own
# `prog.AddConstraint` is taken as well.

# %%
center = full.object.p_WO[frames][held]
radius = full.object.shape.radius
add_marker_distance(program, "index_tip", points=center, frames=held, lower=radius, upper=radius, name="on ball")
print(len(prog.GetAllConstraints()) - len(prog.bounding_box_constraints()), "constraint bindings added")
program.set_initial_guess(lm.outcome.q, lm.outcome.scales, lm.outcome.offsets)
result = solve_program(program, "al")
print(f"al: {result.get_solution_result()}, {result.outcome.message}")
print(f"  {result.outcome.seconds:.1f} s, {result.outcome.iterations} LM iterations, "
      f"{result.outer_iterations} multiplier updates; KKT: " + ", ".join(f"{k} {v:.1e}" for k, v in result.kkt.items()))
assert result.is_success()

# %% [markdown]
# ## What the constraint changed

# %%
q = result.GetSolution(program.q[0])
tip = lambda q: model.marker_kinematics(q, participant.scales, participant.offsets,  # noqa: E731
                                        markers=["index_tip"], with_jacobians=False).positions[:, 0]
gap_after = 1e3 * (np.linalg.norm(tip(q[held]) - center, axis=1) - radius)
gap_before = 1e3 * (np.linalg.norm(tip(lm.outcome.q[0][held]) - center, axis=1) - radius)
print(f"fingertip-to-surface gap (mm), unconstrained fit: median {np.median(np.abs(gap_before)):.1f}, "
      f"max {np.abs(gap_before).max():.1f}")
print(f"fingertip-to-surface gap (mm), with the constraint: max {np.abs(gap_after).max():.1e}")
change = np.degrees(np.abs(q - lm.outcome.q[0]))[held]
largest = np.argsort(change.mean(axis=0))[::-1][:5]
print("largest mean joint-angle changes in the held frames (deg):",
      ", ".join(f"{model.coordinate_names[i]} {change[:, i].mean():.2f}" for i in largest))
constrained = problem.cost([q], participant.scales, participant.offsets)
print(f"reprojection cost paid: unconstrained {lm.get_optimal_cost():.4f}, constrained {constrained:.4f}")
assert np.abs(gap_after).max() < 1e-3

# %% [markdown]
# ## The same kind of program with "al", SNOPT and IPOPT
# SNOPT and IPOPT see the program as Drake hands it to them: quasi-Newton Hessians (Drake gives
# neither an exact one) over every free variable. That is fast on small programs and slow on a
# whole recording (see `tools/bench_program.py` and the README's table), so they are compared here
# on 4 held frames with the arm and the index finger free and the rest held at the start: a
# contact of the fingertip with the ball and, as an inequality, a thumb-index aperture at least
# 3 mm below the one of the constrained fit above. Three different methods (an augmented
# Lagrangian, an active-set SQP, an interior point) should reach one optimum with the same
# multipliers.

# %%
window = held[:4]
small = EndToEndProblem(model, rig, {"ball": keypoints.select(frames=window)}, config)
free = model.coordinate_index(["elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup", "deviation",
                               "flexion", "mcp2_flex", "mcp2_abd", "pip2_flex", "dip2_flex"])
fixed = np.setdiff1d(np.arange(model.n_coordinates), free)
q_small = q0[window]
tips = model.marker_kinematics(q[window], participant.scales, participant.offsets, markers=["index_tip", "thumb_tip"],
                               with_jacobians=False).positions
widest = np.linalg.norm(tips[:, 0] - tips[:, 1], axis=1) - 0.003
results = {}
for solver in ("al", "snopt", "ipopt"):
    p = build_program(small, start=([q_small], participant.scales, participant.offsets))
    p.prog.AddBoundingBoxConstraint(q_small[:, fixed].ravel(), q_small[:, fixed].ravel(), p.q[0][:, fixed].ravel())
    add_marker_distance(p, "index_tip", points=center[:4], lower=radius, upper=radius, name="on ball")
    add_marker_distance(p, "index_tip", other="thumb_tip", lower=0.0, upper=widest, name="aperture")
    results[solver] = solve_program(p, solver, constraint_tolerance=1e-10)
best = min(r.get_optimal_cost() for r in results.values())
reference = np.concatenate(results["snopt"].multipliers)
print(f"{'solver':6} {'seconds':>7} {'status':28} {'cost - best':>12} {'violation m':>11} "
      f"{'max |multiplier - SNOPT|':>24}")
for solver, r in results.items():
    seconds = r.outcome.seconds
    difference = np.abs(np.concatenate(r.multipliers) - reference).max()
    print(f"{solver:6} {seconds:7.1f} {r.get_solution_result():28} {(r.get_optimal_cost() - best) / best:12.1e} "
          f"{r.kkt['primal']:11.1e} {difference:24.2e}")
print("multipliers (SNOPT; contact rows, then aperture rows, 0 where inactive):", np.round(reference, 2))
assert all(r.is_success() and (r.get_optimal_cost() - best) / best < 1e-6 for r in results.values())
