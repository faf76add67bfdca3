"""Both methods on every shared real recording, and triangulation against aniposelib.

    python tools/bench_real.py [--shared ../shared/data] [--out out/bench/real.json] [--quick]
                               [--aniposelib] [--no-placement]

Recordings (``../shared/data/README.md``):

- ``pose2sim``: the Pose2Sim demo's balancing trial, 4 cameras, OpenPose BODY_25B body and the
  derived MediaPipe Holistic right hand, merged onto the model's markers; ``pose2sim_both``: the same
  with both hands, fitted with the two-arm model;
- ``handpose3d``: 2 webcams, MediaPipe hand keypoints only (no confidences), calibration in board
  units (declared 4.2 cm each);
- ``glove_mocap``: real 3D marker trajectories of a right hand and arm (Qualisys glove), seen by 4
  virtual cameras placed around the hand (``drakehand.synthetic.make_rig``), projected, with
  detector-like noise (2 px, dropouts, rare finger swaps); both methods are scored against the
  mocap markers in mm.

Per recording and method: status, frames trusted, reprojection median / p90 over every observation
and PCK@10 px, triangulation's own reprojection (over the views it kept and over every observed
view) and the fraction of views it kept, scales, segment lengths against adult ranges, joints at
limits, frame-to-frame jumps, time. With ``--aniposelib`` (installed beside drakehand, see below):
aniposelib's DLT and RANSAC triangulation on the same observations, with the same metrics, and on
a synthetic 4-camera recording against 3D truth.

aniposelib 0.8.0 depends on opencv-contrib-python, which would sit beside drakehand's
opencv-python-headless in one environment; install it without its dependencies:
``pip install --no-deps aniposelib==0.8.0 toml && pip install jax==0.10.2 jaxlib==0.10.2 numba``.

The detector recordings are fitted with the model their keypoint maps place
(``load_model(side, placement=...)``: where OpenPose's and MediaPipe's points sit on the model);
``--no-placement`` fits them with the points on the model's own markers, as before placements.

Prints a table and writes JSON with the machine and timings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from drakehand import synthetic
from drakehand.base.keypoint_maps import KeypointPlacement
from drakehand.end_to_end import fit_end_to_end
from drakehand.health import HealthConfig, frame_jumps, limit_fractions
from drakehand.io.calibration import read_calibration, read_text_calibration
from drakehand.io.keypoint_files import read_openpose
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.model.anthropometry import adult_length_range
from drakehand.model.bones import rigid_bones
from drakehand.model.reprojection import REPORTED_MIN_CONFIDENCE, reprojection_errors
from drakehand.two_stage import fit_two_stage
from drakehand.two_stage.triangulation import TriangulationConfig, triangulate

HAND21 = tuple(["wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"]
               + [f"{f}_{j}" for f in ("index_finger", "middle_finger", "ring_finger", "pinky")
                  for j in ("mcp", "pip", "dip", "tip")])
HANDPOSE3D_UNIT_M = 0.042  # one board unit (the README: 4-4.5 cm)
# Segments reported (bones of drakehand.model.bones), as a user would name them.
SEGMENTS = {"upper_arm": "shoulder-elbow", "forearm": "elbow-wrist_center", "hand": "wrist-middle_mcp",
            "middle_proximal_phalanx": "middle_mcp-middle_pip", "index_middle_phalanx": "index_pip-index_dip"}
# The glove's markers on the model's (drakehand.model markers; the fitted offsets, up to 3 cm, take
# up where a glove marker sits on the skin above the model's point: 1-2 cm dorsal).
GLOVE_MAP = {"thumb_mcp": "thumb_middle", "thumb_tip": "thumb_tip", "index_pip": "index_middle",
             "index_tip": "index_tip", "middle_pip": "middle_middle", "middle_tip": "middle_tip",
             "ring_pip": "ring_middle", "ring_tip": "ring_tip", "little_pip": "little_middle",
             "little_tip": "little_tip", "middle_mcp": "hand_top", "thumb_cmc": "hand_left",
             "wrist": "hand_right", "elbow_lateral": "right_elbow", "shoulder": "right_shoulder"}


# ------------------------------------------------------------------------------------------------
def pose2sim(shared: Path, model, frames: int, *, both_hands: bool = False):
    """The Pose2Sim demo: OpenPose BODY_25B for the body and the derived MediaPipe Holistic right
    hand (``both_hands``: both, for the two-arm model; the Holistic pose landmarks left out)."""
    demo = shared / "pose2sim_demo"
    rig = read_calibration(demo / "S00_Calibration" / "Calib_qualisys.toml", unit="m")
    trial = demo / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
    body = read_openpose({name: trial / "pose-associated" / f"cam{name[-2:]}_json" for name in rig.names},
                         fps=60, convention="openpose_body25b")
    holistic = np.load(demo / "derived" / "mediapipe_holistic_balancing.npz")
    if both_hands:
        kmap = load_keypoint_map("mediapipe_holistic75")
        xy = holistic["keypoints2d"].copy()
        xy[:, :, :33] = np.nan  # the hands only
        names = kmap.keypoints
    else:
        kmap = load_keypoint_map("hand21")
        xy = holistic["keypoints2d"][:, :, 33:54]  # the right hand, hand21 order; NaN = missing
        names = HAND21
    hand = Keypoints2D(np.concatenate([xy, np.isfinite(xy[..., :1]).astype(float)], -1), rig.names, names,
                       float(holistic["fps"]))
    markers = Keypoints2D.merge_observations(body.to_markers(model, load_keypoint_map("openpose_body25b")),
                                             hand.to_markers(model, kmap))
    return rig, markers.select(frames=slice(0, frames))


def handpose3d(shared: Path, model, frames: int):
    data = np.load(shared / "handpose3d_2cam" / "derived" / "mediapipe_hands_2d.npz")
    rig = read_text_calibration(shared / "handpose3d_2cam" / "camera_parameters", metres_per_unit=HANDPOSE3D_UNIT_M,
                                image_size=tuple(int(v) for v in data["image_size_wh"][0]))
    xy = data["keypoints2d"][:, :frames]
    kp = Keypoints2D(np.concatenate([xy, np.isfinite(xy[..., :1]).astype(float)], -1), rig.names, HAND21,
                     float(data["fps"]))
    return rig, kp.to_markers(model, load_keypoint_map("hand21"))


def glove_mocap(shared: Path, model, frames: int, seed: int = 0):
    """Virtual cameras around the real hand; returns rig, keypoints and the mocap markers on the
    model's (F, n_markers, 3) m (NaN where not mapped or not recorded)."""
    data = np.load(shared / "hand_glove_mocap" / "derived" / "markers.npz", allow_pickle=True)
    names = [str(n) for n in data["marker_names"]]
    step = 4  # 100 Hz -> 25 Hz
    points = data["markers_mm"][: frames * step: step] / 1000.0
    mapped = np.full((len(points), model.n_markers, 3), np.nan)
    for marker, glove in GLOVE_MAP.items():
        mapped[:, model.marker_names.index(marker)] = points[:, names.index(glove)]
    hand = mapped[:, [model.marker_names.index(m) for m in ("middle_mcp", "middle_tip")]]
    rig = synthetic.make_rig(4, image_size=(1920, 1080), seed=seed, target_W=np.nanmedian(hand.reshape(-1, 3), 0))
    noise = synthetic.KeypointNoise(pixel_sigma=2.0, hand_swap_probability=0.0, finger_swap_probability=0.005,
                                    dropout_probability=0.02)
    occluded = np.zeros((len(rig), len(points), model.n_markers), bool)
    kp, _, _ = synthetic.simulate_detections(rig, np.nan_to_num(mapped), model.marker_names, occluded, noise,
                                             np.random.default_rng(seed), mirror_W=np.nan_to_num(mapped), fps=25.0)
    data = kp.data.copy()
    data[:, ~np.isfinite(mapped).all(axis=-1)] = [np.nan, np.nan, 0.0]  # not on the glove or not recorded
    return rig, Keypoints2D(data, kp.camera_names, kp.keypoint_names, kp.fps), mapped


# ------------------------------------------------------------------------------------------------
def limb_markers(model) -> np.ndarray:
    """(n_markers,) True for markers not on the floating base (the thorax, which has no spine: hips
    and shoulders of a bending trunk cannot all fit it)."""
    base = next(s.name for s in model.table.segments if s.parent == "world")
    return np.array([m.body != base for m in model.table.markers])


def triangulation_metrics(rig, kp, config=TriangulationConfig(), model=None):
    t0 = time.perf_counter()
    tri = triangulate(rig, kp, config)
    seconds = time.perf_counter() - t0
    observed = kp.observed(REPORTED_MIN_CONFIDENCE) & np.isfinite(tri.points).all(-1)[None]
    every = tri.camera_error_px[observed & np.isfinite(tri.camera_error_px)]
    limbs = tri.camera_error_px[observed & np.isfinite(tri.camera_error_px)
                                & (limb_markers(model)[None, None] if model is not None else True)]
    kept = tri.camera_error_px[tri.cameras_used]
    return tri, dict(kept_median_px=_q(kept, 50), kept_p90_px=_q(kept, 90), every_view_median_px=_q(every, 50),
                     every_view_p90_px=_q(every, 90), views_kept=float(tri.fraction_of_views_kept),
                     limb_every_view_p90_px=_q(limbs, 90),
                     points=int(np.isfinite(tri.points).all(-1).sum()), seconds=seconds,
                     threshold_px_median=float(np.median(tri.threshold_px)))


def fit_metrics(model, rig, kp, result, seconds, truth=None, triangulated=None):
    """``triangulated``: (C, F, K) the observations whose point triangulation reconstructed: the
    reprojection over them is also given, comparable with the triangulation's own."""
    fit = result.recordings[0]
    errors = reprojection_errors(model, rig, fit.coordinates, result.scales, result.offsets, kp,
                                 min_confidence=REPORTED_MIN_CONFIDENCE)
    values = errors[np.isfinite(errors)]
    same = errors[triangulated & np.isfinite(errors)] if triangulated is not None else np.array([])
    limbs = errors[(triangulated & limb_markers(model)[None, None]) & np.isfinite(errors)] if (
        triangulated is not None) else np.array([])
    bones = {b.name: b for b in rigid_bones(model)}
    held_groups = {g for g, s in zip(model.scale_group_names, result.scales) if s == 1.0}
    lengths = {}
    for label, name in SEGMENTS.items():
        bone = bones.get(name)
        if bone is None or bone.group in held_groups:  # (the two-arm model's bones are per side)
            continue
        length = bone.length_m * result.scales[model.scale_group_names.index(bone.group)]
        low, high = adult_length_range(model, bone.group, bone.length_m)
        lengths[label] = dict(m=round(float(length), 4), adult_range_m=[round(low, 4), round(high, 4)],
                              inside=bool(low <= length <= high))
    at_limit = {n: round(v, 3) for n, (v, _) in limit_fractions(model, fit, HealthConfig()).items()
                if v > HealthConfig().limit_fraction}
    out = dict(status=fit.status, frames=fit.n_frames, frames_trusted=float(fit.frame_ok.mean()),
               reprojection_median_px=_q(values, 50), reprojection_p90_px=_q(values, 90),
               pck10=float((values <= 10).mean()) if values.size else float("nan"),
               triangulated_views_median_px=_q(same, 50), triangulated_views_p90_px=_q(same, 90),
               limb_triangulated_views_p90_px=_q(limbs, 90),
               scales=dict(zip(model.scale_group_names, np.round(result.scales, 3).tolist())),
               segments=lengths, joints_at_limit=at_limit, jumps=frame_jumps(model, fit),
               warnings=list(fit.warnings), held=list(fit.held), seconds=seconds)
    if fit.coordinate_sd is not None:  # median standard deviation per joint group (deg), trusted frames
        sd = np.degrees(np.where(fit.frame_ok[:, None], fit.coordinate_sd, np.nan))
        out["median_sd_deg"] = {}
        for group in model.coordinate_groups:
            columns = [i for i in model.coordinates_in(group) if not model.is_translation[i]
                       and model.coordinate_names[i] not in fit.held]
            values = sd[:, columns][np.isfinite(sd[:, columns])]
            if values.size:
                out["median_sd_deg"][group] = round(float(np.median(values)), 2)
    if truth is not None:
        positions = model.marker_kinematics(np.nan_to_num(fit.coordinates), result.scales, result.offsets,
                                            with_jacobians=False).positions
        error = 1e3 * np.linalg.norm(positions - truth, axis=-1)
        error[~fit.frame_ok] = np.nan
        ok = np.isfinite(error)
        out["marker_error_mm"] = dict(median=_q(error[ok], 50), p90=_q(error[ok], 90), per_marker={
            model.marker_names[k]: round(_q(error[:, k][ok[:, k]], 50), 1) for k in np.flatnonzero(ok.any(0))})
    return out


def both_methods(model, rig, kp, name, truth=None):
    tri = triangulate(rig, kp)
    triangulated = kp.observed(REPORTED_MIN_CONFIDENCE) & np.isfinite(tri.points).all(-1)[None]
    rows = []
    t0 = time.perf_counter()
    two_stage = fit_two_stage(model, rig, {name: kp}, participant=name)
    t1 = time.perf_counter()
    end_to_end = fit_end_to_end(model, rig, {name: kp}, participant=name, initial=two_stage)
    t2 = time.perf_counter()
    for method, result, seconds in (("two_stage", two_stage, t1 - t0), ("end_to_end", end_to_end, t2 - t1)):
        rows.append(dict(recording=name, method=method,
                         **fit_metrics(model, rig, kp, result, seconds, truth, triangulated)))
    return rows


# ------------------------------------------------------------------------------------------------
def aniposelib_metrics(rig, kp, truth=None, ransac_points: int | None = None):
    """aniposelib's DLT and RANSAC on the same observations (confidence >= 0.25), scored like
    drakehand's: reprojection over every observed view and over the views RANSAC kept."""
    import cv2
    from aniposelib.cameras import Camera as AniposeCamera
    from aniposelib.cameras import CameraGroup

    group = CameraGroup([AniposeCamera(matrix=c.K, dist=c.distortion, size=c.image_size, name=c.name,
                                       rvec=cv2.Rodrigues(c.R_CW)[0].ravel(), tvec=c.p_CW) for c in rig])
    observed = kp.observed(0.25)
    uv = np.where(observed[..., None], kp.uv, np.nan).reshape(len(rig), -1, 2)
    seen = np.isfinite(uv).all(-1).sum(axis=0) >= 2  # aniposelib needs two views per point
    uv = uv[:, seen]
    if truth is not None:
        truth = truth.reshape(-1, 3)[seen]
    if ransac_points is not None:
        uv_ransac = uv[:, :ransac_points]
    rows = {}
    t0 = time.perf_counter()
    dlt = group.triangulate(uv)
    rows["aniposelib DLT"] = (dlt, time.perf_counter() - t0, None)
    t0 = time.perf_counter()
    ransac, picked, _, _ = group.triangulate_ransac(uv if ransac_points is None else uv_ransac)
    rows["aniposelib RANSAC"] = (ransac, time.perf_counter() - t0, picked[..., 0])
    out = {}
    for label, (points, seconds, kept) in rows.items():
        n = len(points)
        projected = rig.project(np.nan_to_num(points))
        error = np.linalg.norm(projected - uv[:, :n], axis=-1)
        error[~np.isfinite(uv[:, :n]).all(-1) | ~np.isfinite(points).all(-1)[None]] = np.nan
        every = error[np.isfinite(error)]
        row = dict(every_view_median_px=_q(every, 50), every_view_p90_px=_q(every, 90),
                   points=int(np.isfinite(points).all(-1).sum()), seconds=seconds, frames_points=n)
        if kept is not None:
            used = np.asarray(kept, bool)  # (C, N): the views RANSAC's best subset kept
            kept_errors = error[used & np.isfinite(error)]
            row.update(kept_median_px=_q(kept_errors, 50), kept_p90_px=_q(kept_errors, 90),
                       views_kept=float(used[np.isfinite(error)].mean()))
        if truth is not None:
            e = 1e3 * np.linalg.norm(points - truth[:n], axis=-1)
            row.update(error_median_mm=_q(e[np.isfinite(e)], 50), error_p90_mm=_q(e[np.isfinite(e)], 90))
        out[label] = row
    return out


def triangulation_comparison(model, rig, kp, name, with_aniposelib, truth=None):
    rows = []
    for label, config in (("drakehand (adaptive)", TriangulationConfig()),
                          ("drakehand (fixed 15 px)", TriangulationConfig(adaptive_threshold=False))):
        tri, metrics = triangulation_metrics(rig, kp, config)
        if truth is not None:
            e = 1e3 * np.linalg.norm(tri.points - truth, axis=-1)
            metrics.update(error_median_mm=_q(e[np.isfinite(e)], 50), error_p90_mm=_q(e[np.isfinite(e)], 90))
        rows.append(dict(recording=name, method=label, **metrics))
    if with_aniposelib:
        subset = None if len(rig) <= 4 else 400  # RANSAC over 8 cameras: minutes per thousand points
        for label, metrics in aniposelib_metrics(rig, kp, truth, subset).items():
            rows.append(dict(recording=name, method=label, **metrics))
    return rows


def _q(values, percentile) -> float:
    values = np.asarray(values, float)
    return float(np.percentile(values, percentile)) if values.size else float("nan")


# ------------------------------------------------------------------------------------------------
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shared", default="../shared/data")
    parser.add_argument("--out", default="out/bench/real.json")
    parser.add_argument("--quick", action="store_true", help="fewer frames")
    parser.add_argument("--aniposelib", action="store_true", help="also triangulate with aniposelib")
    parser.add_argument("--no-placement", action="store_true",
                        help="the detectors' points on the model's markers (ignore the maps' placements)")
    args = parser.parse_args()
    shared = Path(args.shared)
    if not shared.is_dir():
        print(f"no shared recordings at {shared.resolve()}")
        return 1
    model = load_model("right")

    def placed(*maps, side="right"):
        placement = KeypointPlacement({})
        for name in maps:
            placement = placement.merged(load_keypoint_map(name).placement)
        return load_model(side, placement=None if args.no_placement else placement)

    fits, triangulations = [], []
    rig, kp = pose2sim(shared, placed("openpose_body25b", "hand21"), 40 if args.quick else 100)
    triangulations += triangulation_comparison(model, rig, kp, "pose2sim", args.aniposelib)
    fits += both_methods(placed("openpose_body25b", "hand21"), rig, kp, "pose2sim")
    both = placed("openpose_body25b", "mediapipe_holistic75", side="both")
    rig, kp = pose2sim(shared, both, 40 if args.quick else 100, both_hands=True)
    fits += both_methods(both, rig, kp, "pose2sim_both")
    rig, kp = handpose3d(shared, placed("hand21"), 100 if args.quick else 378)
    triangulations += triangulation_comparison(model, rig, kp, "handpose3d", args.aniposelib)
    fits += both_methods(placed("hand21"), rig, kp, "handpose3d")
    rig, kp, truth = glove_mocap(shared, model, 150 if args.quick else 600)
    triangulations += triangulation_comparison(model, rig, kp, "glove_mocap", args.aniposelib, truth)
    fits += both_methods(model, rig, kp, "glove_mocap", truth)
    # Synthetic 4-camera recording: triangulation against 3D truth.
    participant = synthetic.make_participant(model, "P01", seed=1)
    synthetic_rig = synthetic.make_rig(4, seed=0)
    rec = synthetic.simulate_recording(model, synthetic_rig, participant, "grasp_bottle",
                                       duration=4.0 if args.quick else 10.0, seed=2)
    truth = rec.markers_W[:, model.marker_index(rec.keypoints.keypoint_names)]
    triangulations += triangulation_comparison(model, synthetic_rig, rec.keypoints, "synthetic 4 cams",
                                               args.aniposelib, truth)

    print(f"\nfits (machine: {os.cpu_count()} cores, {platform.platform()})")
    print(f"{'recording':12} {'method':11} {'status':24} {'trusted':>7} {'med px':>7} {'p90 px':>7} {'PCK10':>6} "
          f"{'marker mm':>9} {'at limit':>8} {'jumps':>5} {'s':>6}")
    for r in fits:
        marker = r.get("marker_error_mm", {}).get("median", float("nan"))
        print(f"{r['recording']:12} {r['method']:11} {r['status']:24} {r['frames_trusted']:7.0%} "
              f"{r['reprojection_median_px']:7.1f} {r['reprojection_p90_px']:7.1f} {r['pck10']:6.0%} {marker:9.1f} "
              f"{len(r['joints_at_limit']):8d} {sum(r['jumps'].values()):5d} {r['seconds']:6.1f}")
        print(f"{'':25}over the triangulated views: median {r['triangulated_views_median_px']:.1f} px, "
              f"p90 {r['triangulated_views_p90_px']:.1f} px; scales {r['scales']}")
        if "median_sd_deg" in r:
            print(f"{'':25}median standard deviation (deg): " + ", ".join(
                f"{g} {v:.1f}" for g, v in r["median_sd_deg"].items()))
        print(f"{'':25}segments " + ", ".join(f"{k} {v['m'] * 100:.1f} cm{'' if v['inside'] else ' (outside)'}"
                                            for k, v in r["segments"].items()))
        print(f"{'':25}warnings: " + ("; ".join(w[:110] for w in r["warnings"]) or "none"))
    print("\ntriangulation: reprojection over the views kept and over every observed view")
    print(f"{'recording':17} {'method':24} {'kept med':>8} {'kept p90':>8} {'all med':>8} {'all p90':>8} "
          f"{'kept':>6} {'3D med mm':>9} {'3D p90':>7} {'s':>7}")
    for r in triangulations:
        print(f"{r['recording']:17} {r['method']:24} {r.get('kept_median_px', float('nan')):8.1f} "
              f"{r.get('kept_p90_px', float('nan')):8.1f} {r['every_view_median_px']:8.1f} "
              f"{r['every_view_p90_px']:8.1f} {r.get('views_kept', float('nan')):6.0%} "
              f"{r.get('error_median_mm', float('nan')):9.2f} {r.get('error_p90_mm', float('nan')):7.2f} "
              f"{r['seconds']:7.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(benchmark="real", quick=args.quick, placement=not args.no_placement,
                                   cpu_count=os.cpu_count(),
                                   machine=platform.platform(), fits=fits, triangulation=triangulations),
                              indent=2, default=float))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
