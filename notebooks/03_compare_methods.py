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
# # Comparing the methods on a synthetic study
#
# A small study (participants x tasks, with exact ground truth) is reconstructed by both methods;
# then the reference study's analysis: joint-angle differences between methods, deviation from
# full extension in the ASL "B" posture, PCK by task paradigm — with mixed-effects models — and,
# because the data are synthetic, the error of each method against the truth.

# %%
import os
from pathlib import Path

from drakehand import synthetic
from drakehand.end_to_end import fit_end_to_end
from drakehand.model import load_model
from drakehand.study import metrics, stats
from drakehand.two_stage import fit_two_stage

QUICK = os.environ.get("DRAKEHAND_QUICK") == "1"
model = load_model("right")
tasks = ("asl_b", "grasp_bottle") if QUICK else ("asl_b", "asl_o", "grasp_ball", "grasp_bottle", "drinking")
study = synthetic.make_study(model, n_participants=2 if QUICK else 4, tasks=tasks,
                             duration=3.0 if QUICK else 15.0, seed=7)
print(len(study.recordings), "recordings")

# %% [markdown]
# ## Both methods, per participant session

# %%
results = {"two_stage": {}, "end_to_end": {}}
for participant in study.participants:
    keypoints = {r.name: r.keypoints for r in study.recordings_of(participant.name)}
    two_stage = fit_two_stage(model, study.rig, keypoints, participant=participant.name)
    results["two_stage"][participant.name] = two_stage
    results["end_to_end"][participant.name] = fit_end_to_end(
        model, study.rig, keypoints, participant=participant.name, initial=two_stage)
for method, by_participant in results.items():
    converged = sum(f.converged for r in by_participant.values() for f in r.recordings)
    print(f"{method}: {converged} of {len(study.recordings)} recordings converged")
    for fit in (f for r in by_participant.values() for f in r.recordings if f.warnings):
        print(f"  {fit.name}: {fit.status}: {'; '.join(fit.warnings)}")

# %% [markdown]
# ## Metrics

# %%
import pandas as pd

entries = {r.name: r for r in study.recordings}
differences, errors, pck, extension = [], [], [], []
for participant in study.participants:
    keypoints = {r.name: r.keypoints for r in study.recordings_of(participant.name)}
    truth = {r.name: r.coordinates for r in study.recordings_of(participant.name)}
    hold = {r.name: r.posture_hold for r in study.recordings_of(participant.name)}
    tasks_of = {r.name: r.task for r in study.recordings_of(participant.name)}
    for by_participant in results.values():
        result = by_participant[participant.name]
        errors.append(metrics.errors_against_truth(model, result, truth))
        pck.append(metrics.pck_table(model, study.rig, result, keypoints))
        extension.append(metrics.extension_table(result, hold, tasks_of))
    differences.append(metrics.angle_differences(model, results["end_to_end"][participant.name],
                                                 results["two_stage"][participant.name]))
differences, errors = pd.concat(differences), pd.concat(errors)
extension = pd.concat(extension)
pck_recordings = metrics.pck_per_recording(pd.concat(pck))
pck_recordings["paradigm"] = pck_recordings["recording"].map(lambda n: entries[n].paradigm)
rotations = errors[errors["unit"] == "deg"]
mae = rotations.groupby("method")["mae"].mean().rename("mean absolute error vs truth (deg)")
print(mae)
# What to expect: the end-to-end fit fails on no recording and is the more accurate (a flat hand
# alone can leave fingers at a limit: a warning, listed above).
assert all(f.severity != "failure" for r in results["end_to_end"].values() for f in r.recordings)
assert mae["end_to_end"] < mae["two_stage"]

# %% [markdown]
# ## Mixed-effects statistics (random intercept per participant)

# %%
for model_result in (stats.joint_difference_model(differences), stats.extension_model(extension),
                     stats.pck_model(pck_recordings)):
    print(model_result.summary)

# %% [markdown]
# ## Figures, as in the reference study
# The same figures the study runner writes (`drakehand study run`): here through its report
# builder on a study written to disk.

# %%
from drakehand.study.runner import run_study
from drakehand.synthetic.files import write_synthetic_study

out = Path("out/notebooks/03_study")
manifest = write_synthetic_study(study, out / "inputs")
status = run_study(manifest, out / "results", jobs=2, progress=False)
print("report:", status["report"])
print(sorted(p.name for p in (out / "results" / "figures").glob("*.png")))
