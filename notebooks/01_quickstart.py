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
# # Quickstart: a synthetic recording, the end-to-end fit, Meshcat, joint angles
#
# A recording of the ASL letter "B" is simulated with exact ground truth (8 cameras, realistic
# keypoint noise), reconstructed end to end (initialised by the two-stage method), shown in
# Meshcat and compared with the truth.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from drakehand import synthetic
from drakehand.end_to_end import fit_end_to_end
from drakehand.model import load_model
from drakehand.viz.meshcat_scene import show_reconstructions, start_meshcat

QUICK = os.environ.get("DRAKEHAND_QUICK") == "1"  # the tests run a shorter recording
OUT = Path("out/notebooks")
model = load_model("right")
rig = synthetic.make_rig(seed=0)
participant = synthetic.make_participant(model, "P01", seed=1)
# The letter O of the American Sign Language alphabet (fingers curved). A flat hand alone ("asl_b")
# would leave the finger angles confounded with the fingertip markers' offsets: drakehand then
# warns that fingers sit at their hyperextension limits; fit it with the participant's other tasks.
recording = synthetic.simulate_recording(model, rig, participant, "asl_o",
                                         duration=3.0 if QUICK else 15.0, repetitions=1 if QUICK else 3)
keypoints = recording.keypoints
print(keypoints.data.shape, "(cameras, frames, keypoints, u/v/confidence)")

# %% [markdown]
# ## Fit
# `fit_end_to_end` takes the keypoints of every recording of a participant (here one) and returns
# trajectories, scales, marker offsets, diagnostics and the solver's report.

# %%
result = fit_end_to_end(model, rig, {recording.name: keypoints})
print(result.report)
fit = result.recording(recording.name)
error = np.degrees(np.abs(fit.coordinates - recording.coordinates))
arm_and_hand = model.coordinates_in("arm", "wrist", *model.digit_groups)
print(f"status: {fit.status}; mean joint-angle error vs ground truth: {error[:, arm_and_hand].mean():.2f} deg")
# What to expect (checked when the tests run this notebook): the fit converged, within a few degrees.
assert fit.converged, fit.message
assert error[:, arm_and_hand].mean() < 4.0
print("scales:", dict(zip(model.scale_group_names, np.round(result.scales, 3))))
print("true scales:", dict(zip(model.scale_group_names, np.round(participant.scales, 3))))

# %% [markdown]
# ## Meshcat
# The fit (blue) and the ground truth (green), with the cameras; the recording plays with
# Meshcat's animation controls and is saved as a self-contained HTML file.

# %%
meshcat = start_meshcat()
show_reconstructions(model, [result], recording.name, truth=recording.coordinates,
                     true_scales=participant.scales, true_offsets=participant.offsets,
                     rig=rig, meshcat=meshcat, frame_step=2, html_path=OUT / "01_quickstart.html")
print("live scene:", meshcat.web_url(), "| offline:", OUT / "01_quickstart.html")

# %% [markdown]
# ## How sure is each angle
# Every coordinate has a standard deviation per frame (the Laplace approximation at the optimum).
# Against the truth, the 95 % intervals (+-1.96 sd) should contain it about 95 % of the time; the
# distal joints are the uncertain ones (a DIP angle trades exactly with its fingertip marker's
# offset), and the fit's report names what the keypoints leave to the priors.

# %%
sd = np.degrees(fit.coordinate_sd)
inside = error <= 1.96 * sd
for group in ("arm", "wrist", *model.digit_groups):
    columns = [i for i in model.coordinates_in(group) if model.coordinate_names[i] not in fit.held]
    known = np.isfinite(sd[:, columns]) & (sd[:, columns] > 0)
    print(f"{group:7} median sd {np.median(sd[:, columns][known]):5.1f} deg, "
          f"95 % intervals containing the truth: {inside[:, columns][known].mean():.0%}")
print(next((m for m in result.report.message.split("; ") if "left to the priors" in m), ""))

# %% [markdown]
# ## Joint angles, with their 95 % intervals

# %%
fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
for ax, name in zip(axes.ravel(), ["pro_sup", "elbow_flexion", "pip3_flex", "dip3_flex"]):
    i = model.coordinate_index(name)
    ax.plot(fit.times, np.degrees(fit.coordinates[:, i]), label="end-to-end")
    ax.fill_between(fit.times, np.degrees(fit.coordinates[:, i]) - 1.96 * sd[:, i],
                    np.degrees(fit.coordinates[:, i]) + 1.96 * sd[:, i], alpha=0.25, lw=0, label="95 % interval")
    ax.plot(fit.times, np.degrees(recording.coordinates[:, i]), "k--", lw=1, label="truth")
    ax.set_title(name)
    ax.set_ylabel("deg")
axes[0, 0].legend()
for ax in axes[1]:
    ax.set_xlabel("time (s)")
fig.tight_layout()
OUT.mkdir(parents=True, exist_ok=True)
fig.savefig(OUT / "01_angles.png", dpi=80)
