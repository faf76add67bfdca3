"""Benchmark of the end-to-end fit's standard deviations (the Laplace approximation): the time they
add to the fit, and how often their 95 % intervals contain the truth.

Time: on a --frames recording (grasp_ball, 8 cameras, right arm), the whole ``fit_end_to_end``
(two-stage start included, without standard deviations), the structured-LM solve alone from the
two-stage start, and ``laplace_covariance`` at its optimum, --repeats times; medians. Target: at
most 20 % of the fit.
Coverage: per seed a participant, a rig and a --coverage-frames recording of asl_l with Gaussian
pixel noise only (no outliers, swaps or dropouts; occluded keypoints keep their low confidence),
fitted by the structured LM from the truth; then the same with the default (realistic) noise.
Per joint group (and the scales): the fraction of |estimate - truth| <= 1.96 sd, and the
spread of the standardised errors (1 when calibrated).
With --offset-sd S (m, default 0.003): the participants' keypoints sit S per component from the
model's markers (1 mm across a fingertip's axis); the coverage is then given twice, fitted with the
priors' 3 mm and with the spread declared as a keypoint map's ``[placement] spread_m = S`` would
(``load_model(placement=...)``). --no-timing skips the timing.
Prints tables and writes JSON.
Usage: python tools/bench_uncertainty.py [--frames 450] [--repeats 3] [--seeds 8] [--coverage-frames 60]
       [--offset-sd 0.003] [--no-timing] [--json out/bench/uncertainty.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand import synthetic as syn
from drakehand.base.keypoint_maps import KeypointPlacement
from drakehand.end_to_end import EndToEndConfig, fit_end_to_end
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.uncertainty import laplace_covariance
from drakehand.model import load_model
from drakehand.two_stage import fit_two_stage

NOISE_ONLY = syn.KeypointNoise(pixel_sigma=2.0, confidence_sd=0.0, occluded_displacement_probability=0.0,
                               finger_swap_probability=0.0, hand_swap_probability=0.0, dropout_probability=0.0)


def timing(model, frames: int, repeats: int) -> dict:
    rig = syn.make_rig(seed=11)
    participant = syn.make_participant(model, "P01", seed=11)
    rec = syn.simulate_recording(model, rig, participant, "grasp_ball", duration=frames / 30, seed=11)
    keypoints = {rec.name: rec.keypoints}
    init = fit_two_stage(model, rig, keypoints)
    coordinates = init.recordings[0].coordinates
    q0 = [np.where(np.isfinite(coordinates), coordinates, np.nanmedian(coordinates, axis=0))]
    problem = EndToEndProblem(model, rig, keypoints, EndToEndConfig())
    fit, lm, cov = [], [], []
    for _ in range(repeats):
        start = time.perf_counter()
        fit_end_to_end(model, rig, keypoints, EndToEndConfig(uncertainty=False))
        fit.append(time.perf_counter() - start)
        with threadpool_limits(limits=1):
            start = time.perf_counter()
            outcome = solve_lm(problem, q0, init.scales, init.offsets)
            lm.append(time.perf_counter() - start)
            cov.append(laplace_covariance(problem, outcome).seconds)
    out = dict(frames=frames, repeats=repeats, fit_s=float(np.median(fit)), lm_s=float(np.median(lm)),
               covariance_s=float(np.median(cov)))
    out["covariance_over_fit"] = out["covariance_s"] / out["fit_s"]
    out["covariance_over_lm"] = out["covariance_s"] / out["lm_s"]
    return out


def coverage(model, seeds: int, frames: int, noise: syn.KeypointNoise, offset_sd: float = 0.003,
             fit_model=None) -> dict:
    """``model`` makes the recordings (offsets ``offset_sd`` per component), ``fit_model`` (default
    ``model``) fits them."""
    fit_model = fit_model or model
    groups = {g: model.coordinates_in(g) for g in model.coordinate_groups}
    inside = {g: [] for g in [*groups, "scales"]}
    z = {g: [] for g in [*groups, "scales"]}
    for seed in range(seeds):
        rig = syn.make_rig(seed=100 + seed)
        participant = syn.make_participant(model, "P01", seed=100 + seed, offset_sd=offset_sd)
        rec = syn.simulate_recording(model, rig, participant, "asl_l", duration=frames / 30, repetitions=1,
                                     noise=noise, seed=100 + seed)
        problem = EndToEndProblem(fit_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
        with threadpool_limits(limits=1):
            outcome = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
            uncertainty = laplace_covariance(problem, outcome)
        sd = uncertainty.coordinate_sd[0]
        standardised = (outcome.q[0] - rec.coordinates) / sd
        for g, columns in groups.items():
            values = standardised[:, columns]
            values = values[np.isfinite(values) & (sd[:, columns] > 0)]
            z[g] += values.tolist()
        values = (outcome.scales - participant.scales) / uncertainty.scale_sd
        z["scales"] += values[np.isfinite(values) & (uncertainty.scale_sd > 0)].tolist()
    for g in z:
        inside[g] = float(np.mean(np.abs(z[g]) <= 1.96)) if z[g] else float("nan")
    return {g: dict(coverage_95=inside[g], z_sd=float(np.std(z[g])) if z[g] else float("nan"), n=len(z[g]))
            for g in z}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=450)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--coverage-frames", type=int, default=60)
    parser.add_argument("--offset-sd", type=float, default=0.003)
    parser.add_argument("--no-timing", action="store_true")
    parser.add_argument("--json", default="out/bench/uncertainty.json")
    args = parser.parse_args()
    model = load_model("right")
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"\nstandard deviations of the end-to-end fit; {machine}\n")
    times = None
    if not args.no_timing:
        times = timing(model, args.frames, args.repeats)
        print(f"{args.frames} frames: fit_end_to_end {times['fit_s']:.2f} s, its structured-LM solve alone "
              f"{times['lm_s']:.2f} s; covariance {times['covariance_s']:.3f} s = "
              f"{100 * times['covariance_over_fit']:.1f} % of the fit (target <= 20 %), "
              f"{100 * times['covariance_over_lm']:.1f} % of the LM solve")
    fits = [("", model)]
    if args.offset_sd != 0.003:
        declared = load_model("right", placement=KeypointPlacement({}, spread_m=args.offset_sd,
                                                                   observed=model.marker_names))
        fits = [(f", offsets {1e3 * args.offset_sd:g} mm, priors' 3 mm", model),
                (f", offsets {1e3 * args.offset_sd:g} mm, spread declared", declared)]
    cover = {}
    for (label, noise), (declaration, fit_model) in [(n, f) for n in (
            ("pixel noise only", NOISE_ONLY), ("default noise (outliers, occlusion)", syn.KeypointNoise()))
            for f in fits]:
        label += declaration
        cover[label] = coverage(model, args.seeds, args.coverage_frames, noise, args.offset_sd, fit_model)
        print(f"\ncoverage of the 95 % intervals, {label}; {args.seeds} seeds x {args.coverage_frames} frames")
        print(f"{'group':10} {'coverage':>9} {'sd of z':>8} {'n':>7}")
        for g, row in cover[label].items():
            print(f"{g:10} {row['coverage_95']:9.3f} {row['z_sd']:8.2f} {row['n']:7d}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, timing=times, coverage=cover), indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
