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
# touches the ball's surface while it is held — and solve with SNOPT, warm-started from the fit.

# %%
import os

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue

from drakehand import synthetic
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program, hold_shared_parameters, solve_program
from drakehand.model import load_model

QUICK = os.environ.get("DRAKEHAND_QUICK") == "1"
model = load_model("right")
rig = synthetic.make_rig(seed=0)
participant = synthetic.make_participant(model, "P01", seed=1)
full = synthetic.simulate_recording(model, rig, participant, "grasp_ball", seed=3)
held = np.nonzero(full.object.held)[0]
frames = held[:8] if QUICK else held[:20]  # a short stretch while the ball is held
keypoints = full.keypoints.select(frames=frames)
print(f"{len(frames)} frames while the ball is held")

# %% [markdown]
# ## The problem and its default solution
# Scales and offsets are held at the participant's values to keep the program small.

# %%
config = EndToEndConfig(fit_scales=False, fit_offsets=False)
problem = EndToEndProblem(model, rig, {"ball": keypoints}, config)
q0 = full.coordinates[frames] + np.radians(2) * np.random.default_rng(0).normal(size=(len(frames), 34))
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
# distance(index_tip, ball centre) = ball radius, in every frame of the stretch. The constraint
# returns its gradient analytically from drakehand's kinematics. (The synthetic ball rests against
# the palm and the simulated grasp does not wrap the fingertips around it, so the constraint has
# work to do: the cost below shows how far the keypoints disagree with a fingertip contact.)

# %%
center = full.object.p_WO[frames]
radius = full.object.shape.radius


def on_ball(f):
    def constraint(x):
        ad = x.dtype == object
        q = ExtractValue(x).ravel() if ad else np.asarray(x, float)
        kin = model.marker_kinematics(q, participant.scales, participant.offsets, markers=["index_tip"])
        d = kin.positions[0, 0] - center[f]
        distance = np.linalg.norm(d)
        if not ad:
            return np.array([distance])
        gradient = (d / distance) @ kin.d_coordinates[0, 0]
        return np.array([AutoDiffXd(distance, gradient @ ExtractGradient(x))])
    return constraint


for f in range(len(frames)):
    prog.AddConstraint(on_ball(f), [radius], [radius], program.q[0][f])
program.set_initial_guess(lm.q, lm.scales, lm.offsets)
result, seconds = solve_program(program, solver="snopt", max_iterations=300)
q, scales, offsets = program.solution(result)
print(f"SNOPT: {result.get_solution_result()} in {seconds:.1f} s")

# %% [markdown]
# ## Compare

# %%
tips = model.marker_kinematics(q[0], scales, offsets, markers=["index_tip"], with_jacobians=False).positions[:, 0]
before = model.marker_kinematics(lm.q[0], scales, offsets, markers=["index_tip"], with_jacobians=False).positions[:, 0]
gap_after = 1e3 * (np.linalg.norm(tips - center, axis=1) - radius)
gap_before = 1e3 * (np.linalg.norm(before - center, axis=1) - radius)
print("fingertip-to-surface gap (mm), unconstrained fit:", np.round(gap_before, 1))
print("fingertip-to-surface gap (mm), with the constraint:", np.round(gap_after, 4))
print(f"cost: unconstrained {lm.final_cost:.4f}, constrained {problem.cost(q, scales, offsets):.4f}")
assert np.abs(gap_after).max() < 1e-3
