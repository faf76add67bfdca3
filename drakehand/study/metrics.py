"""Metrics of reconstructions as tidy pandas tables (one row per recording x joint / keypoint).

Conventions: angles in degrees in every table, translations in metres; joint tables carry the
coordinate's ``group``, ``side`` ("right", "left"; "" for the thorax) and ``unit`` from the model,
and ``held`` where a fit held the coordinate
(the keypoints do not determine it). PCK counts keypoints with confidence strictly
above ``min_confidence`` (the reference study: > 0.5) and calls a reprojected marker correct when
its distance to the keypoint is at most ``threshold_px`` (10 px); a frame the method did not
reconstruct counts as a miss.
"""

from __future__ import annotations

import warnings
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.reprojection import reprojection_errors
from drakehand.result import Reconstruction, RecordingFit

JOINT_LEVELS = {  # the reference study's ASL-B extension analysis: the four fingers
    "distal IP": ("dip2_flex", "dip3_flex", "dip4_flex", "dip5_flex"),
    "proximal IP": ("pip2_flex", "pip3_flex", "pip4_flex", "pip5_flex"),
    "MCP": ("mcp2_flex", "mcp3_flex", "mcp4_flex", "mcp5_flex"),
}


def _joint_columns(model: ArmHandModel, i: int, *fits: RecordingFit) -> dict:
    """The columns that describe coordinate i in every joint table; ``held``: a fit held it (the
    keypoints do not determine it: not a measurement)."""
    name = model.coordinate_names[i]
    return dict(joint=name, group=model.coordinate_group_of[i], side=model.coordinate_sides[i],
                unit=model.coordinate_units[i], held=any(name in fit.held for fit in fits))


def _check_coordinates(model: ArmHandModel, result: Reconstruction) -> None:
    for fit in result.recordings:
        if fit.coordinate_names != model.coordinate_names:
            raise ValueError(f"{result.method} result, recording '{fit.name}': its coordinates are "
                             f"not the model's ({len(fit.coordinate_names)} vs "
                             f"{model.n_coordinates}); load the model it was fitted with")


def pck_table(model: ArmHandModel, rig: CameraRig, result: Reconstruction,
              keypoints: Mapping[str, Keypoints2D], *, threshold_px: float = 10.0,
              min_confidence: float = 0.5) -> pd.DataFrame:
    """PCK per recording, camera and keypoint: columns recording, method, camera, keypoint,
    n_total, n_correct, pck (percent, NaN without keypoints)."""
    rows = []
    for fit in result.recordings:
        kp = keypoints[fit.name]
        errors = reprojection_errors(model, rig, fit.coordinates, result.scales, result.offsets, kp)
        counted = kp.confidence > min_confidence
        correct = counted & (errors <= threshold_px)  # NaN (failed frame) is not correct
        total = counted.sum(axis=1)
        hits = correct.sum(axis=1)
        for c, camera in enumerate(kp.camera_names):
            for k, name in enumerate(kp.keypoint_names):
                rows.append((fit.name, result.method, result.participant, camera, name,
                             int(total[c, k]), int(hits[c, k])))
    table = pd.DataFrame(rows, columns=["recording", "method", "participant", "camera", "keypoint",
                                        "n_total", "n_correct"])
    with np.errstate(invalid="ignore", divide="ignore"):
        table["pck"] = 100.0 * table["n_correct"] / table["n_total"].where(table["n_total"] > 0)
    return table


def pck_per_recording(table: pd.DataFrame) -> pd.DataFrame:
    """Pooled PCK per recording and method from :func:`pck_table` (sum of hits / sum of totals)."""
    grouped = table.groupby(["recording", "method", "participant"], as_index=False)[
        ["n_total", "n_correct"]].sum()
    grouped["pck"] = 100.0 * grouped["n_correct"] / grouped["n_total"].where(grouped["n_total"] > 0)
    return grouped


def reprojection_table(model: ArmHandModel, rig: CameraRig, result: Reconstruction,
                       keypoints: Mapping[str, Keypoints2D], *, min_confidence: float = 0.25
                       ) -> pd.DataFrame:
    """Reprojection error statistics (px) per recording: mean, median, p90, n."""
    rows = []
    for fit in result.recordings:
        errors = reprojection_errors(model, rig, fit.coordinates, result.scales, result.offsets,
                                     keypoints[fit.name], min_confidence=min_confidence)
        e = errors[np.isfinite(errors)]
        rows.append(dict(recording=fit.name, method=result.method, participant=result.participant,
                         n=int(e.size), mean_px=float(e.mean()) if e.size else np.nan,
                         median_px=float(np.median(e)) if e.size else np.nan,
                         p90_px=float(np.percentile(e, 90)) if e.size else np.nan))
    return pd.DataFrame(rows)


def angle_differences(model: ArmHandModel, a: Reconstruction, b: Reconstruction) -> pd.DataFrame:
    """Absolute mean difference between two reconstructions per recording and joint (deg; m for
    translations), over frames both solved: recording, participant, joint, group, unit, abs_diff,
    abs_diff_sd, n. ``abs_diff_sd``: the standard deviation of that mean, from the fits' standard
    deviations (the two methods' errors independent, a fit's errors fully correlated between frames:
    sqrt(mean sd_a^2 + mean sd_b^2) with each mean over the frames, an upper bound; NaN where
    either has none). Recordings only one of them has are left out."""
    _check_coordinates(model, a)
    _check_coordinates(model, b)
    rows = []
    names = {r.name for r in b.recordings}
    for fit_a in a.recordings:
        if fit_a.name not in names:
            continue
        fit_b = b.recording(fit_a.name)
        both = fit_a.frame_ok & fit_b.frame_ok & np.isfinite(fit_a.coordinates).all(1) & np.isfinite(
            fit_b.coordinates).all(1)
        diff = np.abs(model.to_display_units(fit_a.coordinates[both])
                      - model.to_display_units(fit_b.coordinates[both]))
        sd = np.hypot(_mean_sd(model, fit_a, both), _mean_sd(model, fit_b, both))
        for i in range(model.n_coordinates):
            rows.append(dict(recording=fit_a.name, participant=a.participant,
                             **_joint_columns(model, i, fit_a, fit_b),
                             abs_diff=float(diff[:, i].mean()) if both.any() else np.nan,
                             abs_diff_sd=float(sd[i]), n=int(both.sum())))
    return pd.DataFrame(rows)


def _mean_sd(model: ArmHandModel, fit, frames: np.ndarray) -> np.ndarray:
    """(n_coordinates,) mean standard deviation over ``frames`` (display units); NaN without."""
    if fit.coordinate_sd is None or not frames.any():
        return np.full(model.n_coordinates, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a coordinate without sd in every frame
        return np.nanmean(np.abs(model.to_display_units(np.asarray(fit.coordinate_sd)[frames])), axis=0)


def errors_against_truth(model: ArmHandModel, result: Reconstruction,
                         truth: Mapping[str, np.ndarray]) -> pd.DataFrame:
    """Per recording and joint: MAE and RMSE (deg; m for translations) against true coordinates
    (name -> (F, n_coordinates) rad / m), over frames the method solved; where the fit has
    standard deviations, their median (``median_sd``, the same units) and the fraction of the
    frames with one whose 95 % interval contains the truth (``coverage_95``; NaN without)."""
    _check_coordinates(model, result)
    rows = []
    for fit in result.recordings:
        if fit.name not in truth:
            continue
        ok = fit.frame_ok & np.isfinite(fit.coordinates).all(1)
        error = (model.to_display_units(fit.coordinates[ok])
                 - model.to_display_units(np.asarray(truth[fit.name])[ok]))
        sd = (np.full_like(error, np.nan) if fit.coordinate_sd is None
              else np.abs(model.to_display_units(np.asarray(fit.coordinate_sd)[ok])))
        for i in range(model.n_coordinates):
            e = error[:, i]
            known = np.isfinite(sd[:, i]) & (sd[:, i] > 0)
            rows.append(dict(recording=fit.name, method=result.method, participant=result.participant,
                             **_joint_columns(model, i, fit),
                             mae=float(np.abs(e).mean()) if e.size else np.nan,
                             rmse=float(np.sqrt(np.mean(e**2))) if e.size else np.nan,
                             median_sd=float(np.median(sd[known, i])) if known.any() else np.nan,
                             coverage_95=float(np.mean(np.abs(e[known]) <= 1.96 * sd[known, i]))
                             if known.any() else np.nan,
                             n_with_sd=int(known.sum())))
    return pd.DataFrame(rows)


def coverage_by_group(errors: pd.DataFrame) -> pd.DataFrame:
    """Per method and joint group (rotations the fits did not hold): the fraction of frames whose
    95 % interval contains the true angle, over every recording of ``errors_against_truth``, and
    the median standard deviation (deg)."""
    if errors.empty or "coverage_95" not in errors:
        return pd.DataFrame()
    e = errors[(errors["unit"] == "deg") & ~errors["held"].astype(bool) & (errors["n_with_sd"] > 0)]
    if e.empty:
        return pd.DataFrame()
    e = e.assign(inside=e["coverage_95"] * e["n_with_sd"])
    out = e.groupby(["method", "group"], as_index=False).agg(inside=("inside", "sum"), n=("n_with_sd", "sum"),
                                                             median_sd_deg=("median_sd", "median"))
    out["coverage_95"] = out["inside"] / out["n"]
    return out[["method", "group", "coverage_95", "median_sd_deg", "n"]]


def marker_errors_against_truth(model: ArmHandModel, result: Reconstruction,
                                truth_markers: Mapping[str, np.ndarray], marker_names: Sequence[str]
                                ) -> pd.DataFrame:
    """Per recording and marker: mean 3D error (mm) of the fitted model's markers against true
    marker positions (name -> (F, M, 3) m, columns ``marker_names``)."""
    rows = []
    for fit in result.recordings:
        if fit.name not in truth_markers:
            continue
        ok = fit.frame_ok & np.isfinite(fit.coordinates).all(1)
        if not ok.any():
            continue
        p = model.marker_kinematics(fit.coordinates[ok], result.scales, result.offsets,
                                    markers=marker_names, with_jacobians=False).positions
        error = 1e3 * np.linalg.norm(p - np.asarray(truth_markers[fit.name])[ok], axis=-1)
        for m, name in enumerate(marker_names):
            rows.append(dict(recording=fit.name, method=result.method, participant=result.participant,
                             marker=name, error_mm=float(error[:, m].mean())))
    return pd.DataFrame(rows)


def scale_errors(result: Reconstruction, true_scales: np.ndarray) -> pd.DataFrame:
    """Per scale group: fitted, true and error (percent)."""
    return pd.DataFrame(dict(method=result.method, participant=result.participant,
                             group=list(result.scale_group_names), fitted=result.scales,
                             true=np.asarray(true_scales),
                             error_percent=100.0 * (result.scales / np.asarray(true_scales) - 1)))


def extension_table(result: Reconstruction, hold_frames: Mapping[str, np.ndarray],
                    tasks: Mapping[str, str], task: str = "asl_b", *,
                    model: ArmHandModel | None = None) -> pd.DataFrame:
    """Deviation from full extension (flexion, deg) of DIP/PIP/MCP-level joints while the posture
    of ``task`` is held: recording, participant, method, joint, level, side, flexion (mean over
    hold), flexion_sd (its standard deviation from the fit's, the frames' errors fully correlated:
    the mean sd over the hold, an upper bound; NaN without). ``model``: the model fitted (needed for
    the two-arm one: the joints of the side that forms the posture, its first)."""
    side = model.sides[0] if model is not None else ""
    rows = []
    for fit in result.recordings:
        if tasks.get(fit.name) != task or fit.name not in hold_frames:
            continue
        hold = np.asarray(hold_frames[fit.name], bool) & fit.frame_ok
        if not hold.any():
            continue
        for level, joints in JOINT_LEVELS.items():
            for one_arm in joints:
                joint = model.coordinate_name(side, one_arm) if model is not None else one_arm
                column = fit.coordinate_names.index(joint)
                value = np.degrees(fit.coordinates[hold, column])
                sd = np.nan
                if fit.coordinate_sd is not None:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)  # no sd in any held frame
                        sd = float(np.nanmean(np.degrees(np.asarray(fit.coordinate_sd)[hold, column])))
                rows.append(dict(recording=fit.name, participant=result.participant,
                                 method=result.method, joint=joint, level=level, side=side,
                                 flexion=float(np.nanmean(value)), flexion_sd=sd))
    return pd.DataFrame(rows)


def limit_proximity_table(model: ArmHandModel, result: Reconstruction, margin_deg: float = 2.0
                          ) -> pd.DataFrame:
    """Fraction of solved frames where each joint (the floating base left out: its limits are not
    anatomical) is within ``margin_deg`` of a limit."""
    _check_coordinates(model, result)
    rows = []
    margin = np.radians(margin_deg)
    base = set(model.coordinates_in(model.base_group))
    for fit in result.recordings:
        ok = fit.frame_ok & np.isfinite(fit.coordinates).all(1)
        for i in range(model.n_coordinates):
            if i in base:
                continue
            q = fit.coordinates[ok, i]
            near = (q <= model.lower_limits[i] + margin) | (q >= model.upper_limits[i] - margin)
            rows.append(dict(recording=fit.name, method=result.method, participant=result.participant,
                             **_joint_columns(model, i, fit),
                             near_limit_fraction=float(near.mean()) if q.size else np.nan))
    return pd.DataFrame(rows)


def smoothness_table(model: ArmHandModel, result: Reconstruction) -> pd.DataFrame:
    """RMS jerk (deg/s^3) per recording and rotational joint, over runs of solved frames."""
    _check_coordinates(model, result)
    rows = []
    for fit in result.recordings:
        dt = float(np.median(np.diff(fit.times))) if fit.n_frames > 1 else 1.0
        q = np.degrees(fit.coordinates)
        jerk = np.diff(q, n=3, axis=0) / dt**3
        ok = np.convolve(fit.frame_ok.astype(int), np.ones(4, int), "valid") == 4
        for i in np.nonzero(~model.is_translation)[0]:
            j = jerk[ok[:len(jerk)], i]
            rows.append(dict(recording=fit.name, method=result.method, participant=result.participant,
                             **_joint_columns(model, i, fit),
                             rms_jerk=float(np.sqrt(np.mean(j**2))) if j.size else np.nan))
    return pd.DataFrame(rows)


def convergence_table(results: Sequence[Reconstruction]) -> pd.DataFrame:
    """Which recordings each method solved: recording, participant, method, converged, status,
    severity, frames_ok (fraction), frames_with_others (frames where a camera showed another person
    than the participant; NaN where not known, e.g. a two-stage result of recordings prepared
    apart), warnings (plausibility checks failed, "; "-separated),
    message."""
    rows = []
    for result in results:
        for fit in result.recordings:
            others = fit.diagnostics.get("other_people")
            rows.append(dict(recording=fit.name, participant=result.participant, method=result.method,
                             converged=bool(fit.converged), status=fit.status, severity=fit.severity,
                             frames_ok=float(fit.frame_ok.mean()),
                             frames_with_others=float((others > 0).sum()) if others is not None else np.nan,
                             warnings="; ".join(fit.warnings), message=fit.message))
    return pd.DataFrame(rows)
