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
# The same problem the default solver minimises is available as a `MathematicalProgram`: named
# decision variables, one analytic-gradient cost per frame, quadratic smoothness and priors,
# bounding boxes for the joint limits. Here we add a constraint of our own — the index fingertip
# touches the ball's surface in every frame the ball is held — and solve the program as we left it
# with solver "al" (an augmented Lagrangian around the structured Levenberg-Marquardt, which reads
# the program back), then compare with the unconstrained fit.

# %%
import os

import numpy as np

from drakehand import synthetic
from drakehand.end_to_end.frame_constraints import add_marker_distance
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program, hold_shared_parameters
from drakehand.end_to_end.program_solver import solve_augmented_lagrangian
from drakehand.model import load_model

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
# ## The problem and its default solution
# Scales and offsets are held at the participant's values (a calibrated participant).

# %%
config = EndToEndConfig(fit_scales=False, fit_offsets=False)
problem = EndToEndProblem(model, rig, {"ball": keypoints}, config)
q0 = full.coordinates[frames] + np.radians(2) * np.random.default_rng(0).normal(size=(len(frames), model.n_coordinates))
lm = solve_lm(problem, [q0], participant.scales, participant.offsets)
print(f"LM: cost {lm.final_cost:.4f} in {lm.iterations} iterations, {lm.seconds:.2f} s")

# %% [markdown]
# ## Inspect the program

# %%
program = build_program(problem)
hold_shared_parameters(program, participant.scales, participant.offsets, hold_scales=True,
                       hold_offsets=True)
prog = program.prog
print(prog.num_vars(), "decision variables, e.g.", program.q[0][0][10], program.scales[4])
print(len(prog.GetAllCosts()), "costs, e.g.", [c.evaluator().get_description() for c in prog.GetAllCosts()[:2]])
print(len(prog.bounding_box_constraints()), "bounding-box constraints (joint limits, held parameters)")

# %% [markdown]
# ## A constraint of our own: fingertip on the ball
# distance(index_tip, ball centre) = ball radius in every frame the ball is held. A frame
# constraint is written once for all those frames: the program gets one ordinary Drake binding per
# frame (SNOPT and IPOPT would see them like any other), and solver "al" evaluates them in one
# batch. (The synthetic ball rests against the palm and the simulated grasp does not wrap the
# fingertips around it, so the constraint has work to do: the cost below shows how far the
# keypoints disagree with a fingertip contact.) Any constraint added with Drake's own
# `prog.AddConstraint` is taken as well.

# %%
center = full.object.p_WO[frames][held]
radius = full.object.shape.radius
add_marker_distance(program, "index_tip", points=center, frames=held, lower=radius, upper=radius, name="on ball")
print(len(prog.GetAllConstraints()) - len(prog.bounding_box_constraints()), "constraint bindings added")
program.set_initial_guess(lm.q, lm.scales, lm.offsets)
result = solve_augmented_lagrangian(program)
print(f"al: {result.get_solution_result()}, {result.outcome.message}")
print(f"  {result.outcome.seconds:.1f} s, {result.outcome.iterations} LM iterations, "
      f"{result.outer_iterations} multiplier updates; KKT: " + ", ".join(f"{k} {v:.1e}" for k, v in result.kkt.items()))
assert result.is_success()

# %% [markdown]
# ## Compare

# %%
q = result.outcome.q[0]
tips = model.marker_kinematics(q[held], participant.scales, participant.offsets, markers=["index_tip"],
                               with_jacobians=False).positions[:, 0]
before = model.marker_kinematics(lm.q[0][held], participant.scales, participant.offsets, markers=["index_tip"],
                                 with_jacobians=False).positions[:, 0]
gap_after = 1e3 * (np.linalg.norm(tips - center, axis=1) - radius)
gap_before = 1e3 * (np.linalg.norm(before - center, axis=1) - radius)
print(f"fingertip-to-surface gap (mm), unconstrained fit: median {np.median(np.abs(gap_before)):.1f}, "
      f"max {np.abs(gap_before).max():.1f}")
print(f"fingertip-to-surface gap (mm), with the constraint: max {np.abs(gap_after).max():.1e}")
change = np.degrees(np.abs(q - lm.q[0]))[held]
largest = np.argsort(change.mean(axis=0))[::-1][:5]
print("largest mean joint-angle changes in the held frames (deg):",
      ", ".join(f"{model.coordinate_names[i]} {change[:, i].mean():.2f}" for i in largest))
constrained = problem.cost([q], participant.scales, participant.offsets)
print(f"reprojection cost paid: unconstrained {lm.final_cost:.4f}, constrained {constrained:.4f}")
assert np.abs(gap_after).max() < 1e-3
