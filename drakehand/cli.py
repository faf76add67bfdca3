"""The ``drakehand`` command line. Each subcommand only composes library calls.

Exit status (also in ``drakehand --help``): 0 every recording converged; 3 finished with warnings
(e.g. an iteration limit on a plateau, flagged frames); 1 a failure (a recording did not converge, or
failed); 2 bad input (one line on stderr naming the file and the field, before any fit).
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

from drakehand.base.ctrl_c import ctrl_c_deferred

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT, EXIT_WARNINGS = 0, 1, 2, 3
EXIT_STATUS_HELP = ("exit status: 0 every recording converged; 3 finished with warnings (see each "
                    "recording's status); 1 a recording did not converge or a fit failed; 2 bad input "
                    "(nothing was fitted)")
_EXIT_OF_SEVERITY = {"ok": EXIT_OK, "warning": EXIT_WARNINGS, "failure": EXIT_FAILURE}


def _demo(args: argparse.Namespace) -> int:
    """Write a small synthetic study with exact ground truth to disk in the real input formats
    (anipose calibration, MMPose predictions, manifest), run the study runner on it (both methods,
    metrics, statistics, figures, HTML report) and print a summary."""
    from drakehand import synthetic
    from drakehand.base.atomic_files import check_writable_folder
    from drakehand.model import load_model
    from drakehand.study.runner import run_study

    start = time.perf_counter()
    out = check_writable_folder(args.out)
    model = load_model(args.side)
    print(f"model: {model.sdf_path.name}, {model.n_coordinates} coordinates, "
          f"{model.plant.num_positions()} plant positions (coupled joints included), "
          f"{model.n_markers} markers, {len(model.scale_group_names)} scale groups")
    study = synthetic.make_study(model, n_participants=args.participants, tasks=args.tasks,
                                 duration=args.duration, seed=args.seed)
    manifest = synthetic.write_synthetic_study(study, out / "study", name="drakehand demo")
    print(f"synthetic study: {len(study.participants)} participants x {len(args.tasks)} tasks, "
          f"{len(study.rig)} cameras; inputs and ground truth in {out / 'study'}")
    status = run_study(manifest, out / "results", jobs=args.jobs, progress=False,
                       report=args.participants >= 1)
    _print_study_summary(model, out / "results", status)
    print(f"report: {status.get('report')}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return _EXIT_OF_SEVERITY[status["severity"]]


def _print_study_summary(model, results: Path | str, status: dict) -> None:
    """Per recording and method: status, PCK @ 10 px, median reprojection error and, when the
    study has ground truth, the mean absolute joint-angle error of the arm and hand."""
    import pandas as pd

    for participant, info in status["participants"].items():
        for method in ("two_stage", "end_to_end"):
            state = info.get(method, {})
            if state.get("state") == "failed":
                print(f"{participant} {method}: FAILED: {state.get('reason')}")
        for failure in info.get("failures", []):
            print(f"{participant} {failure['recording']}: not read: {failure['reason']}")

    def table(name):
        path = f"{str(results).rstrip('/')}/tables/{name}.csv"  # a path, or a URL pandas reads through fsspec
        try:
            return pd.read_csv(path)
        except (FileNotFoundError, pd.errors.EmptyDataError):
            return pd.DataFrame()

    convergence, pck, reprojection = table("convergence"), table("pck"), table("reprojection")
    if convergence.empty:
        return
    state = convergence.set_index(["recording", "method"])["status"]
    columns = {}
    if not pck.empty:
        p = pck.groupby(["recording", "method"])[["n_correct", "n_total"]].sum()
        columns["PCK"] = (100 * p["n_correct"] / p["n_total"]).map(lambda v: f"{v:5.1f}%")
    if not reprojection.empty:
        columns["px"] = reprojection.set_index(["recording", "method"])["median_px"].map(lambda v: f"{v:5.1f}")
    errors = table("errors_vs_truth")
    if not errors.empty:
        errors = errors[(errors["group"] != model.base_group) & ~errors["held"]]
        sides = [s for s in model.sides if "side" in errors and (errors["side"] == s).any()]
        for side in sides if len(sides) > 1 else [None]:
            rows = errors if side is None else errors[errors["side"] == side]
            columns["MAE" if side is None else f"MAE {side[0].upper()}"] = rows.groupby(
                ["recording", "method"])["mae"].mean().map(lambda v: f"{v:5.1f}°")
    names = list(columns)
    print("\nper recording: status, PCK @ 10 px, median reprojection error (px)"
          + (", mean absolute joint-angle error against ground truth (arm + hand)" if "MAE" in names
             else ", mean absolute joint-angle error against ground truth per arm (R, L: arm + hand)"
             if "MAE R" in names else ""))
    header = f"{'recording':22} | " + " | ".join(
        f"{label:>24} " + " ".join(f"{n:>6}" for n in names) for label in ("two-stage", "end-to-end"))
    print(header)
    print("-" * len(header))
    for recording in dict.fromkeys(convergence["recording"]):
        cells = [f"{recording:22}"]
        for method in ("two_stage", "end_to_end"):
            key = (recording, method)
            word = state.get(key, "missing")
            cells.append(f"{word:>24} " + " ".join(f"{columns[n].get(key, '-'):>6}" for n in names))
        print(" | ".join(cells))
    coverage = table("coverage")
    if not coverage.empty:  # with ground truth: how often each method's 95 % intervals hold it
        pooled = []
        for method, label in (("two_stage", "two-stage"), ("end_to_end", "end-to-end")):
            rows = coverage[coverage["method"] == method]
            if not rows.empty:
                share = float((rows["coverage_95"] * rows["n"]).sum() / rows["n"].sum())
                pooled.append(f"{label} {100 * share:.0f} % (groups {100 * rows['coverage_95'].min():.0f}-"
                              f"{100 * rows['coverage_95'].max():.0f} %)")
        print("\n95 % intervals of the joint angles containing the truth (tables/coverage.csv): "
              + ", ".join(pooled))
    if "warnings" in convergence:
        warned = convergence[convergence["warnings"].fillna("").astype(str) != ""]
        if not warned.empty:
            print("\nplausibility warnings (the result is there, but check it):")
            for row in warned.itertuples():
                print(f"  {row.recording} {row.method}: {row.warnings}")


def _study(args: argparse.Namespace) -> int:
    """Run a study manifest (both methods, cached and resumable) or rebuild its report."""
    from drakehand.model import load_model
    from drakehand.study.manifest import StudyManifest
    from drakehand.study.runner import run_study

    if args.study_command == "run":
        status = run_study(args.manifest, args.out, jobs=args.jobs, progress=not args.no_progress,
                           engine=args.engine, scheduler=args.scheduler)
        model = load_model(StudyManifest.from_toml(args.manifest).side)
        _print_study_summary(model, args.out, status)
        print(f"report: {status.get('report')}")
        return _EXIT_OF_SEVERITY[status["severity"]]
    from drakehand.study.report import build_report
    print(f"report: {build_report(StudyManifest.from_toml(args.manifest), args.out)}")
    return EXIT_OK


def _detect(args: argparse.Namespace) -> int:
    """MediaPipe Holistic (or Hands) on each camera's synchronised video (frames matched by index, --offset
    per camera), offline, in the detector's own environment (created from the package registry on
    first use, or with --setup): writes OUT/keypoints.npz for fit, two-stage and study run
    (--keypoint-map mediapipe_holistic75) and each camera's whole output OUT/<camera>.<solution>.npz."""
    from drakehand.detect.environment import detector_python
    from drakehand.detect.videos import detect_videos

    if args.setup:
        print(f"detector environment: {detector_python(args.detector_env).parent.parent}")
        if not args.videos:
            return EXIT_OK
    if not args.videos:
        raise ValueError("videos: expected at least one video (or --setup alone)")
    offsets = {}
    for pair in args.offset or []:
        camera, _, frames = pair.partition("=")
        try:
            offsets[camera] = int(frames)
        except ValueError:
            raise ValueError(f"--offset {pair}: expected CAMERA=FRAMES (an integer)") from None
    if args.calibration is not None and args.unit is None:
        raise ValueError("--unit: expected m or mm with --calibration (the calibration's translations)")
    cameras = None
    if args.cameras is not None:
        cameras = [name.strip() for name in args.cameras.split(",")]
        if len(cameras) != len(args.videos) or len(set(cameras)) != len(cameras) or not all(cameras):
            raise ValueError(f"--cameras {args.cameras}: expected {len(args.videos)} distinct names, one per video")
    path = detect_videos(args.videos, args.out, camera_names=cameras, offsets=offsets, environment=args.detector_env,
                         solution=args.solution, max_hands=args.max_hands, mirrored=args.mirrored,
                         progress=not args.no_progress, jobs=args.jobs)
    print(f"keypoints: {path} (--keypoint-map mediapipe_holistic75)")
    if args.calibration is not None:
        from drakehand.io.calibration import read_calibration
        from drakehand.io.keypoint_files import read_recording
        from drakehand.model import load_model
        from drakehand.two_stage.triangulation import triangulate

        rig = read_calibration(args.calibration, unit=args.unit)
        markers = read_recording(load_model("both"), rig, path, keypoint_map="mediapipe_holistic75")
        medians = triangulate(rig, markers).median_error_by_camera()
        print("the views through the calibration, median reprojection after triangulation: "
              + ", ".join(f"{name} {error:.1f} px" for name, error in medians.items()))
    return EXIT_OK


def _calibration(args: argparse.Namespace) -> int:
    """Convert a calibration into the anipose TOML, in metres, that every command reads: from the
    plain text of OpenCV stereo-calibration scripts (a folder of c<i>.dat and rot_trans_c<i>.dat,
    e.g. handpose3d's camera_parameters), which states neither the image size nor the length unit,
    or from an anipose / Pose2Sim TOML in another unit."""
    from drakehand.io.calibration import read_calibration, read_text_calibration, rig_spread_m, write_calibration

    source = Path(args.source)
    if source.is_dir():
        if args.metres_per_unit is None or args.image_size is None:
            raise ValueError(f"{source}: a plain-text calibration states neither its unit nor its image size: "
                             "expected --metres-per-unit and --image-size WxH")
        width, _, height = args.image_size.partition("x")
        try:
            size = (int(width), int(height))
        except ValueError:
            raise ValueError(f"--image-size {args.image_size}: expected WIDTHxHEIGHT in pixels (720x720)") from None
        rig = read_text_calibration(source, metres_per_unit=args.metres_per_unit, image_size=size,
                                    force_unit=args.force_unit)
    else:
        if args.unit is None:
            raise ValueError("--unit: expected m or mm for a TOML calibration (its translations)")
        rig = read_calibration(source, unit=args.unit, force_unit=args.force_unit)
    write_calibration(rig, args.out, unit="m")
    print(f"calibration: {args.out} ({len(rig)} cameras {', '.join(rig.names)}, a median "
          f"{rig_spread_m(rig):.3f} m apart; --unit m)")
    return EXIT_OK


def _compare(args: argparse.Namespace) -> int:
    """Mean absolute joint-angle difference between two saved reconstructions, per joint."""
    from drakehand.io.results_files import read_reconstruction_json
    from drakehand.model import load_model
    from drakehand.study.metrics import angle_differences

    a, b = read_reconstruction_json(args.first), read_reconstruction_json(args.second)
    if a.side != b.side:
        raise ValueError(f"{args.first} is a {a.side} arm, {args.second} a {b.side} arm")
    table = angle_differences(load_model(a.side), a, b)
    if table.empty:
        raise ValueError("the two reconstructions share no recording")
    by_joint = table.groupby("joint", sort=False)["abs_diff"].mean()
    print(f"{a.method} vs {b.method}, {table['recording'].nunique()} recordings "
          "(deg; translations in m)")
    for joint, value in by_joint.items():
        print(f"{joint:16} {value:8.3f}")
    if args.csv:
        from drakehand.base.atomic_files import atomic_write_text
        atomic_write_text(args.csv, table.to_csv(index=False))
        print(f"table: {args.csv}")
    return 0


def _load_inputs(args: argparse.Namespace, min_confidence: float):
    """Calibration, model and keypoints (mapped onto model markers) from the command line, each
    recording usable at ``min_confidence`` (``Keypoints2D.check_usable``: the highest threshold a
    method reads at; usable there, usable at every lower one)."""
    from drakehand.association import person_choice
    from drakehand.io.calibration import read_calibration
    from drakehand.io.keypoint_files import keypoint_placement, keypoint_sources, read_participant
    from drakehand.model import load_model

    rig = read_calibration(args.calibration, unit=args.unit, force_unit=args.force_unit)
    model = load_model(args.side, placement=keypoint_placement(args.keypoints, args.keypoint_map))
    recordings, people = {}, {}
    camera_names = _pairs(args.camera_names, "--camera-names")
    for spec in args.keypoints:
        path = keypoint_sources(spec)[0][0]
        name = path.stem if path.is_file() else path.name
        if name in recordings:
            raise ValueError(f"--keypoints: two recordings are named '{name}' (from {spec})")
        recordings[name], people[name] = read_participant(
            model, rig, spec, fps=args.fps, keypoint_map=args.keypoint_map, align=args.align,
            camera_names=camera_names, person=person_choice(args.person, "--person"))
        recordings[name].check_usable(rig, min_confidence, name)
    return rig, model, recordings, people



class _FailedAfterWork(Exception):
    """An error once the fit began: exit 1 (work was done and lost), whatever its type."""


@contextmanager
def _work():
    """Inside, every error but Ctrl-C and a closed pipe is a failure after work (``_FailedAfterWork``)."""
    try:
        yield
    except (KeyboardInterrupt, BrokenPipeError):
        raise
    except Exception as error:  # noqa: BLE001 - told apart from bad input by where it happened, not its type
        raise _FailedAfterWork(error) from error


def _check_out_apart(args: argparse.Namespace, method: str) -> None:
    """Refuse an ``--out`` inside a keypoint folder, or whose ``method`` folder holds an input."""
    from drakehand.base.locations import check_output_apart
    from drakehand.io.keypoint_files import keypoint_sources

    inputs = {f"--keypoints {spec}": path for spec in args.keypoints for path, _ in keypoint_sources(spec)}
    check_output_apart(args.out, {**inputs, "--calibration": args.calibration}, (method,))


def _pairs(text: str | None, option: str) -> dict[str, str]:
    """'a=b,c=d' -> {'a': 'b', 'c': 'd'}."""
    if not text:
        return {}
    pairs = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"{option}: expected FOUND=CALIBRATED pairs separated by commas, got {item!r}")
        pairs[key.strip()] = value.strip()
    return pairs


def _write_outputs(model, result, out: Path) -> None:
    from drakehand.io.results_files import write_reconstruction_outputs

    write_reconstruction_outputs(model, result, out)


def _print_result(result, people=None) -> int:
    """Print what the method did (and, from ``people``, where others were in view); returns the
    exit status of its worst recording."""
    import numpy as np

    print(f"{result.method} ({result.report.solver}): {result.report.status} in "
          f"{result.report.seconds:.1f} s, {result.report.iterations} iterations")
    print("scales: " + ", ".join(f"{g} {s:.3f}" for g, s in zip(result.scale_group_names, result.scales)))
    print(f"{'recording':28} {'status':>24} {'frames ok':>9} {'reproj px (median)':>19} {'rejected':>8}")
    for fit in result.recordings:
        error = fit.diagnostics["reprojection_error_px"]
        median = np.nanmedian(error) if np.isfinite(error).any() else np.nan
        rejected = int(fit.diagnostics.get("n_rejected_outside_image", np.zeros(1)).sum())
        print(f"{fit.name:28} {fit.status:>24} {fit.frame_ok.mean():>9.1%} {median:>19.2f} {rejected:>8}")
        if fit.message:
            print(f"  {fit.message}")
        if people and fit.name in people and people[fit.name].several:
            print(f"  {people[fit.name].summary()}")
    return _EXIT_OF_SEVERITY[result.severity]


def _print_cameras(cameras) -> None:
    """Each camera's change by the refinement and its median reprojection before and after."""
    import numpy as np

    print(f"{'camera':12} {'rotation deg':>12} {'centre mm':>10} {'focal %':>8} {'offset frames':>13} "
          f"{'reproj px given':>15} {'refined':>8}")
    offsets = np.median(np.stack(list(cameras.time_offsets.values())), axis=0)
    for c, name in enumerate(cameras.given.names):
        rotation, centre, focal = cameras.changes[c]
        print(f"{name:12} {rotation:>12.2f} {centre:>10.1f} {focal:>+8.2f} {offsets[c]:>+13.2f} "
              f"{cameras.reprojection_before_px[c]:>15.2f} {cameras.reprojection_after_px[c]:>8.2f}"
              + ("  moved beyond its prior" if name in cameras.moved else ""))
    print("refined calibration: refined_calibration.toml (metres, with time_offset_frames), cameras.csv")


def _two_stage(args: argparse.Namespace) -> int:
    """Triangulate, filter, scale and solve inverse kinematics per frame."""
    from dataclasses import replace

    from drakehand.association import with_people
    from drakehand.base.atomic_files import check_writable_folder
    from drakehand.study.methods_config import load_methods_config
    from drakehand.two_stage import fit_two_stage

    _check_out_apart(args, "two_stage")
    out = check_writable_folder(args.out)
    methods = load_methods_config(args.config)
    config = methods.two_stage
    if args.solver:
        config = replace(config, ik=replace(config.ik, solver=args.solver))
    rig, model, recordings, people = _load_inputs(args, config.triangulation.min_confidence)
    with _work():
        result = with_people(fit_two_stage(model, rig, recordings, config, participant=args.participant,
                                           health=methods.health), people)
        _write_outputs(model, result, out)
    code = _print_result(result, people)
    print(f"outputs: {out / result.method}")
    return code


def _fit(args: argparse.Namespace) -> int:
    """Fit trajectories, scales and marker offsets end to end to the 2D keypoints."""
    from dataclasses import replace

    from drakehand.association import with_people
    from drakehand.base.atomic_files import check_writable_folder
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.study.methods_config import load_methods_config

    _check_out_apart(args, "end_to_end")
    out = check_writable_folder(args.out)
    methods = load_methods_config(args.config)
    config = methods.end_to_end if not args.solver else replace(methods.end_to_end, solver=args.solver)
    if args.refine_cameras:
        config = replace(config, refine_cameras=True)
    if args.sync:
        config = replace(config, sync=args.sync)
    if config.solver == "ceres":  # an optional extra: without it, say how to install it before reading inputs
        import drakehand.end_to_end.ceres_lowering  # noqa: F401
    usable_at = max(config.min_confidence, methods.two_stage.triangulation.min_confidence)  # (the start's too)
    rig, model, recordings, people = _load_inputs(args, usable_at)
    with _work():
        result = with_people(fit_end_to_end(model, rig, recordings, config, participant=args.participant,
                                            two_stage_config=methods.two_stage, health=methods.health), people)
        _write_outputs(model, result, out)
    code = _print_result(result, people)
    if result.cameras is not None:
        _print_cameras(result.cameras)
    print(f"outputs: {out / result.method}")
    return code


def _add_input_arguments(parser: argparse.ArgumentParser) -> None:
    from drakehand.io.keypoint_files import ALIGNMENTS
    from drakehand.io.keypoint_maps import available_keypoint_maps

    parser.add_argument("--calibration", required=True, help="anipose / Pose2Sim calibration TOML")
    parser.add_argument("--unit", required=True, choices=("m", "mm"),
                        help="length unit of the calibration's translations")
    parser.add_argument("--force-unit", action="store_true",
                        help="accept a rig whose size is implausible for --unit (normally an error)")
    parser.add_argument("--keypoints", required=True, nargs="+", metavar="PATH",
                        help="one per recording: .npz, .csv (long format: camera, frame, keypoint or id, "
                             "x, y[, confidence]), or a folder of per-camera OpenPose folders / MMPose .json "
                             "files; PATH@MAP+PATH@MAP merges several detectors' outputs of one recording, "
                             "each with its keypoint map")
    parser.add_argument("--fps", type=float, help="frame rate (for CSV, OpenPose, MMPose inputs)")
    parser.add_argument("--align", choices=ALIGNMENTS, default=ALIGNMENTS[0],
                        help="synchronise cameras by equal frame numbers (frame_id, default) or count "
                             "each camera from its first frame (first_frame)")
    parser.add_argument("--keypoint-map", metavar="NAME|PATH",
                        help="the keypoints' convention, a shipped name (" + ", ".join(available_keypoint_maps())
                             + ") or a map .toml file")
    parser.add_argument("--camera-names", metavar="FOUND=CALIBRATED,...",
                        help="pair keypoint camera names with calibrated ones where the automatic rule "
                             "(equal names, or equal once case, '_json' and leading zeros are dropped: "
                             "cam01_json = cam_01) does not")
    parser.add_argument("--person", default="auto", metavar="auto|best|track:N|INDEX",
                        help="who is the participant where the files hold several people: auto (default: "
                             "associated across the calibrated views and in time), track:N (another track "
                             "of that association), best (highest mean score per camera-frame) or an index "
                             "into each frame's people")
    parser.add_argument("--side", choices=("right", "left", "both"), default="right",
                        help="the arm fitted, or both on one thorax (default right)")
    parser.add_argument("--participant", default="participant")
    parser.add_argument("--config", help="methods TOML ([two_stage.*], [end_to_end])")
    parser.add_argument("--out", default="out/results", help="output folder (default out/results)")


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import version

    from drakehand.end_to_end.problem import SOLVERS as END_TO_END_SOLVERS
    from drakehand.end_to_end.problem import SYNCS
    from drakehand.synthetic.tasks import ALL_TASKS
    from drakehand.two_stage.inverse_kinematics import SOLVERS as IK_SOLVERS

    parser = argparse.ArgumentParser(
        prog="drakehand",
        description="Biomechanics-aware multi-view markerless motion capture of the arm and hand.",
        epilog=EXIT_STATUS_HELP)
    parser.add_argument("--version", action="version", version=f"drakehand {version('drakehand')}")
    parser.add_argument("--traceback", action="store_true",
                        help="on an unexpected error, print the full traceback (for a bug report)")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = commands.add_parser("demo", help="run the pipeline on a small built-in synthetic study",
                               description=_demo.__doc__, epilog=EXIT_STATUS_HELP)
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--participants", type=int, default=2, help="synthetic participants (2)")
    demo.add_argument("--tasks", nargs="+", default=["asl_b", "asl_o", "grasp_ball", "grasp_bottle"],
                      choices=ALL_TASKS, metavar="TASK",
                      help=f"tasks, from {', '.join(ALL_TASKS)} (the last three need --side both)")
    demo.add_argument("--duration", type=float, default=15.0, help="seconds per recording (15)")
    demo.add_argument("--side", choices=("right", "left", "both"), default="right",
                      help="the arm, or both arms on one thorax (default right)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--jobs", type=int, default=2, help="parallel processes (2)")
    demo.set_defaults(run=_demo)

    study = commands.add_parser("study", help="run a study manifest or rebuild its report",
                                description=_study.__doc__)
    study_commands = study.add_subparsers(dest="study_command", required=True, metavar="ACTION")
    run = study_commands.add_parser("run", help="run both methods on every recording, then report",
                                    epilog=EXIT_STATUS_HELP)
    run.add_argument("manifest", help="study manifest TOML (see drakehand.study)")
    run.add_argument("--out", default="out/study", help="results folder (default out/study)")
    run.add_argument("--jobs", type=int, default=1,
                     help="parallel processes (local) or LocalCluster workers (dask), one task each (default 1)")
    run.add_argument("--engine", choices=("local", "dask"), default="local",
                     help="where the tasks run: local processes, or dask.distributed (the 'cluster' extra)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="with --engine dask: a running scheduler (e.g. tcp://host:8786) instead of a LocalCluster")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    report = study_commands.add_parser("report", help="rebuild tables, statistics, figures, HTML")
    report.add_argument("manifest")
    report.add_argument("--out", default="out/study")
    study.set_defaults(run=_study)

    detect = commands.add_parser("detect", help="keypoints from videos (MediaPipe Holistic, offline)",
                                 description=_detect.__doc__)
    detect.add_argument("videos", nargs="*", help="one video per camera, named after its camera (cam01.mp4)")
    detect.add_argument("--out", default="out/keypoints", help="output folder (default out/keypoints)")
    detect.add_argument("--cameras", metavar="NAME,...",
                        help="the cameras' names, in the order of the videos (default the videos' file names)")
    detect.add_argument("--offset", action="append", metavar="CAMERA=FRAMES",
                        help="recording frame f is frame f + FRAMES of this camera's video (repeat per camera)")
    detect.add_argument("--detector-env", metavar="PATH",
                        help="the detector's environment (default $DRAKEHAND_DETECTOR_ENV or "
                             "~/.cache/drakehand/detector-mediapipe-0.10.21)")
    detect.add_argument("--solution", choices=("holistic", "hands"), default="holistic",
                        help="MediaPipe Holistic (body and hands, default) or Hands alone (videos of hands "
                             "without a body)")
    detect.add_argument("--max-hands", type=int, default=2, help="with --solution hands: at most this many (2)")
    detect.add_argument("--mirrored", action="store_true",
                        help="with --solution hands: the videos are mirror images (selfie view)")
    detect.add_argument("--calibration", help="also say how well the views agree through this calibration "
                                              "(median reprojection per camera after triangulation)")
    detect.add_argument("--unit", choices=("m", "mm"), help="of the calibration's translations")
    detect.add_argument("--jobs", type=int, help="cameras detected at once (default one per core)")
    detect.add_argument("--setup", action="store_true", help="create the detector's environment now")
    detect.add_argument("--no-progress", action="store_true", help="no progress bar")
    detect.set_defaults(run=_detect)

    calibration = commands.add_parser("calibration", help="camera calibrations", description=_calibration.__doc__)
    calibration_commands = calibration.add_subparsers(dest="calibration_command", required=True, metavar="ACTION")
    convert = calibration_commands.add_parser("convert", help="to the anipose TOML in metres",
                                              description=_calibration.__doc__, epilog=EXIT_STATUS_HELP)
    convert.add_argument("source", help="a folder of c<i>.dat + rot_trans_c<i>.dat, or a calibration TOML")
    convert.add_argument("--out", required=True, help="the TOML to write")
    convert.add_argument("--metres-per-unit", type=float, metavar="M",
                         help="plain text: the length of one unit of its translations (e.g. the board's square) in m")
    convert.add_argument("--image-size", metavar="WxH", help="plain text: every camera's image size in pixels")
    convert.add_argument("--unit", choices=("m", "mm"), help="TOML: the unit of its translations")
    convert.add_argument("--force-unit", action="store_true", help="accept a rig of an implausible size")
    calibration.set_defaults(run=_calibration)

    compare = commands.add_parser("compare", help="joint-angle differences of two reconstructions",
                                  description=_compare.__doc__)
    compare.add_argument("first", help="reconstruction.json")
    compare.add_argument("second", help="reconstruction.json")
    compare.add_argument("--csv", help="also write the per recording x joint table here")
    compare.set_defaults(run=_compare)

    two_stage = commands.add_parser("two-stage", help="two-stage reconstruction (triangulation + IK)",
                                    description=_two_stage.__doc__, epilog=EXIT_STATUS_HELP)
    _add_input_arguments(two_stage)
    two_stage.add_argument("--solver", choices=IK_SOLVERS,
                           help=f"IK solver (default from the config: {IK_SOLVERS[0]})")
    two_stage.set_defaults(run=_two_stage)

    fit = commands.add_parser("fit", help="end-to-end fit to the 2D keypoints",
                              description=_fit.__doc__, epilog=EXIT_STATUS_HELP)
    _add_input_arguments(fit)
    fit.add_argument("--solver", choices=END_TO_END_SOLVERS,
                     help=f"solver (default from the config: {END_TO_END_SOLVERS[0]}; ceres needs "
                          "pip install 'drakehand[ceres]')")
    fit.add_argument("--refine-cameras", action="store_true",
                     help="also fit each camera's pose and focal length about the calibration "
                          "([end_to_end] refine_cameras); writes refined_calibration.toml")
    fit.add_argument("--sync", choices=SYNCS,
                     help="'auto': estimate each camera's time offset, whole frames then a fraction "
                          "([end_to_end] sync; default from the config: none)")
    fit.set_defaults(run=_fit)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:  # the parser imports the options' choices (numpy, Drake): Ctrl-C there waits for the imports
        with ctrl_c_deferred() as interrupted:
            parser = build_parser()
        if interrupted:
            raise KeyboardInterrupt
        args = parser.parse_args(argv)
    except (KeyboardInterrupt, ImportError) as error:
        if not _was_interrupted(error):
            raise
        print("drakehand: interrupted", file=sys.stderr)
        return 130
    with warnings.catch_warnings():  # warnings as one line each, restored on return
        warnings.showwarning = lambda message, *_, **__: print(
            f"drakehand {args.command}: warning: {message}", file=sys.stderr)
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        code = args.run(args)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler below
        return code
    except _FailedAfterWork as failed:
        error = failed.__cause__
        if _was_interrupted(error):
            print(f"drakehand {args.command}: interrupted", file=sys.stderr)
            return 130
        if args.traceback:
            traceback.print_exception(error)
        print(f"drakehand {args.command}: failed: {type(error).__name__}: {error} (rerun with --traceback for "
              "the details)", file=sys.stderr)
        return EXIT_FAILURE
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as error:
        print(f"drakehand {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"drakehand {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output was piped into a command that stopped reading (e.g. head)
        _silence_stdout()
        return EXIT_OK
    except Exception as error:  # noqa: BLE001 - one line, not a traceback, unless asked for
        if _was_interrupted(error):
            print(f"drakehand {args.command}: interrupted", file=sys.stderr)
            return 130
        if args.traceback:
            traceback.print_exc()
        print(f"drakehand {args.command}: failed: {type(error).__name__}: {error} (rerun with "
              "--traceback for the details)", file=sys.stderr)
        return EXIT_FAILURE


def _was_interrupted(error: BaseException | None) -> bool:
    """Ctrl-C, also where a compiled module's initialisation turned it into an ImportError caused by it
    (pybind11's "initialization failed", as pydrake's modules do)."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False


def _silence_stdout() -> None:
    """After a broken pipe, send what Python still flushes at exit to /dev/null."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
