"""Before and after: the end-to-end fit and its two-stage initialisation of this checkout against
another git revision of drakehand, side by side in one run.

Both versions solve the same synthetic recordings (made once, by this checkout), each case in a
fresh process (so first touches of memory and peak memory are the case's own), the versions
alternating repeat by repeat so that both see the machine in the same state. Cases:

- one 450-frame recording: the LM solve from the two-stage start, the first in its process, with
  its phases (linearisation, step solves, cost evaluations) and iterations;
- one 450-frame recording of both arms (the two-arm model): the same LM solve, and the whole
  ``fit_end_to_end`` from the same start;
- a session of N x 450-frame recordings: the two-stage initialisation with its phases
  (triangulation, IK starting poses, scaling, IK) and the whole ``fit_end_to_end`` from it with its
  phases (LM, Laplace standard deviations, the recordings' checks), and the process's peak memory.

The relative difference of the final costs tells whether the two reach the same optimum.
Prints a table and writes JSON.
Each row is the fastest of the repeats (each phase on its own).
With ``--workers N`` the session's per-recording steps (two-stage initialisation, the checks after
the fit) run in N processes in the versions that have the option (``TwoStageConfig.workers``,
``EndToEndConfig.workers``), one process in the others; peak memory is the largest process's.
Usage: python tools/bench_speed.py --before REV [--recordings 20 (0: no session)] [--repeats 3] [--workers 1]
       [--json out/bench/speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 450


# ------------------------------------------------------------------------------------------------
# the worker: one case, in the version on PYTHONPATH
def load_recordings(data: Path):
    from drakehand.camera import Camera, CameraRig
    from drakehand.keypoints import Keypoints2D

    z = np.load(data, allow_pickle=False)
    names = [str(n) for n in z["camera_names"]]
    rig = CameraRig(tuple(Camera(n, z["K"][i], z["distortion"][i], z["R_CW"][i], z["p_CW"][i],
                                 tuple(int(v) for v in z["image_size"][i])) for i, n in enumerate(names)))
    keypoint_names = tuple(str(n) for n in z["keypoint_names"])
    recordings = {str(n): Keypoints2D(z[f"data_{i}"], tuple(names), keypoint_names, float(z["fps"]))
                  for i, n in enumerate(z["recording_names"])}
    return rig, recordings


def filled_coordinates(q: np.ndarray) -> np.ndarray:
    """(F, n) coordinates with the failed (NaN) frames interpolated from the valid ones."""
    q = np.array(q, float)
    ok = np.isfinite(q).all(axis=1)
    frames = np.arange(len(q))
    for i in range(q.shape[1]):
        q[~ok, i] = np.interp(frames[~ok], frames[ok], q[ok, i])
    return q


def _timed(module, names: list, seconds: dict) -> None:
    """Wrap the module's functions of these names (those it has) to add up their seconds."""
    for name in names:
        if not hasattr(module, name):
            continue
        function = getattr(module, name)

        def wrapper(*args, _function=function, _name=name, **kwargs):
            t0 = time.perf_counter()
            try:
                return _function(*args, **kwargs)
            finally:
                seconds[_name] = seconds.get(_name, 0.0) + time.perf_counter() - t0

        setattr(module, name, wrapper)


def _with_workers(config_type, workers: int, **options):
    """The config with ``workers`` if this version has the option (else it runs in one process)."""
    if workers > 1 and "workers" in getattr(config_type, "__dataclass_fields__", {}):
        options["workers"] = workers
    return config_type(**options)


def worker(case: str, data: Path, n_recordings: int, workers: int = 1) -> dict:
    from threadpoolctl import threadpool_limits

    from drakehand.end_to_end.problem import EndToEndConfig
    from drakehand.model import load_model
    from drakehand.two_stage import TwoStageConfig, fit_two_stage

    rig, recordings = load_recordings(data)
    recordings = dict(list(recordings.items())[:n_recordings])
    model = load_model("both" if case == "two" else "right")
    init_config = _with_workers(TwoStageConfig, workers, uncertainty=False)  # what fit_end_to_end makes
    if case in ("one", "two"):
        from drakehand.end_to_end.lm_solver import solve_lm
        from drakehand.end_to_end.problem import EndToEndProblem

        init = fit_two_stage(model, rig, recordings, init_config)
        problem = EndToEndProblem(model, rig, recordings, EndToEndConfig())
        with threadpool_limits(limits=1):
            q0 = [filled_coordinates(r.coordinates) for r in init.recordings]
            out = solve_lm(problem, q0, init.scales, init.offsets)
        row = dict(seconds=out.seconds, iterations=out.iterations, final_cost=out.final_cost,
                   converged=bool(out.converged), phases=dict(out.timings), peak_mb=_peak_mb())
        if case == "two":  # what a user calls, from the same start
            from drakehand.end_to_end import fit_end_to_end

            t0 = time.perf_counter()
            fit_end_to_end(model, rig, recordings, EndToEndConfig(), initial=init)
            row["fit_seconds"] = time.perf_counter() - t0
        return row
    import drakehand.end_to_end.fit as fit
    import drakehand.two_stage.pipeline as pipeline

    init_phases: dict = {}
    _timed(pipeline, ["triangulate", "initial_pose", "initial_poses", "fit_scales", "solve_ik", "solve_ik_together"],
           init_phases)
    t0 = time.perf_counter()
    init = fit_two_stage(model, rig, recordings, init_config)
    init_seconds = time.perf_counter() - t0
    init_peak = _peak_mb()
    fit_phases: dict = {}
    outcomes = []
    solve = fit._SOLVE["lm"]

    def recorded(*args, **kwargs):
        outcomes.append(solve(*args, **kwargs))
        return outcomes[-1]

    fit._SOLVE["lm"] = recorded
    _timed(fit, ["laplace_covariance", "strong_correlations", "triangulate", "recording_fit"], fit_phases)
    t0 = time.perf_counter()
    result = fit.fit_end_to_end(model, rig, recordings, _with_workers(EndToEndConfig, workers), initial=init)
    fit_seconds = time.perf_counter() - t0
    lm = outcomes[-1]
    fit_phases = {"lm": lm.seconds, **{f"lm {k}": v for k, v in lm.timings.items()}, **fit_phases}
    return dict(init_seconds=init_seconds, init_phases=init_phases, init_peak_mb=init_peak, seconds=fit_seconds,
                iterations=lm.iterations, final_cost=lm.final_cost, converged=bool(result.report.converged),
                phases=fit_phases, peak_mb=_peak_mb(),
                init_checksum=float(np.nansum([np.nansum(r.coordinates) for r in init.recordings])))


def _peak_mb() -> float:
    """The largest resident size of this process or of any worker process it started."""
    return max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024


# ------------------------------------------------------------------------------------------------
# the driver
def make_data(path: Path, n_recordings: int) -> None:
    from drakehand import synthetic as syn
    from drakehand.model import load_model

    model = load_model()
    tasks = list(syn.TASKS)
    study = syn.make_study(model, n_participants=1, tasks=tasks,
                           recordings_per_task=int(np.ceil(n_recordings / len(tasks))), seed=12)
    recs = study.recordings[:n_recordings]
    cams = study.rig.cameras
    np.savez(path, camera_names=[c.name for c in cams], K=[c.K for c in cams],
             distortion=[c.distortion for c in cams], R_CW=[c.R_CW for c in cams], p_CW=[c.p_CW for c in cams],
             image_size=[c.image_size for c in cams], keypoint_names=list(recs[0].keypoints.keypoint_names),
             fps=recs[0].keypoints.fps, recording_names=[r.name for r in recs],
             **{f"data_{i}": r.keypoints.data for i, r in enumerate(recs)})


def make_two_arm_data(path: Path) -> None:
    """One 450-frame recording of both arms (the two-arm model's keypoints), as :func:`make_data` saves."""
    from drakehand import synthetic as syn
    from drakehand.model import load_model

    both = load_model("both")
    rig = syn.make_rig(seed=11)
    participant = syn.make_participant(both, "P01", seed=11)
    rec = syn.simulate_recording(both, rig, participant, "grasp_ball", duration=FRAMES / 30.0, seed=11)
    cams = rig.cameras
    np.savez(path, camera_names=[c.name for c in cams], K=[c.K for c in cams],
             distortion=[c.distortion for c in cams], R_CW=[c.R_CW for c in cams], p_CW=[c.p_CW for c in cams],
             image_size=[c.image_size for c in cams], keypoint_names=list(rec.keypoints.keypoint_names),
             fps=rec.keypoints.fps, recording_names=[rec.name], data_0=rec.keypoints.data)


def build_extensions(source: Path) -> None:
    """Build a checkout's compiled extensions in place, when it has any: the package built by pip
    (in its isolated build environment, as an installation builds it) and its extensions copied back."""
    if not any((source / "drakehand").rglob("*.pyx")):
        return
    with tempfile.TemporaryDirectory() as target:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", target, str(source)],
                       check=True, capture_output=True)
        for built in Path(target, "drakehand").rglob("*.so"):
            (source / built.relative_to(target)).write_bytes(built.read_bytes())


def run_worker(source: Path, case: str, data: Path, n_recordings: int, workers: int = 1) -> dict:
    env = {**os.environ, "PYTHONPATH": str(source)}
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", case, "--data", str(data),
                        "--recordings", str(n_recordings), "--workers", str(workers), "--worker-out", out.name],
                       env=env, check=True, cwd=source)
        return json.loads(Path(out.name).read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", help="the git revision to compare against (e.g. a release tag)")
    parser.add_argument("--recordings", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1,
                        help="worker processes of the session's per-recording steps (versions that have the option)")
    parser.add_argument("--json", default="out/bench/speed.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        Path(args.worker_out).write_text(json.dumps(worker(args.worker, Path(args.data), args.recordings,
                                                           args.workers)))
        return 0
    if not args.before:
        parser.error("--before REV is required")
    with tempfile.TemporaryDirectory() as scratch:
        before_dir = Path(scratch) / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(before_dir), args.before],
                       check=True, capture_output=True)
        try:
            build_extensions(before_dir)
            data, two_arm_data = Path(scratch) / "recordings.npz", Path(scratch) / "two_arms.npz"
            make_data(data, max(args.recordings, 1))
            make_two_arm_data(two_arm_data)
            versions = {f"before ({args.before})": before_dir, "after (this checkout)": ROOT}
            cases = [("one", 1, data), ("two", 1, two_arm_data)]
            if args.recordings:
                cases.append(("session", args.recordings, data))
            runs = {label: {case: [] for case, _, _ in cases} for label in versions}
            for repeat in range(args.repeats):
                for case, n, case_data in cases:
                    for label, source in versions.items():
                        print(f"repeat {repeat + 1}/{args.repeats}: {case}, {label} ...", flush=True)
                        runs[label][case].append(run_worker(source, case, case_data, n, args.workers))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(before_dir)],
                           check=False, capture_output=True)
    report(runs, args)
    return 0


def report(runs: dict, args) -> None:
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    (before, after) = runs
    print(f"\n{machine}; the fastest of {args.repeats} alternating runs per version, each in its own process; "
          f"--workers {args.workers}\n")
    lines = [("one recording x 450 frames: LM solve", "one", [("seconds",)]),
             ("  linearise", "one", [("phases", "linearize")]),
             ("  step solves", "one", [("phases", "linear_solve")]),
             ("  cost evaluations", "one", [("phases", "cost_evaluation")]),
             ("two arms x 450 frames: LM solve", "two", [("seconds",)]),
             ("  linearise", "two", [("phases", "linearize")]),
             ("  step solves", "two", [("phases", "linear_solve")]),
             ("  cost evaluations", "two", [("phases", "cost_evaluation")]),
             ("two arms x 450 frames: fit_end_to_end", "two", [("fit_seconds",)]),
             (f"session {args.recordings} x 450: initialisation", "session", [("init_seconds",)]),
             ("  triangulation", "session", [("init_phases", "triangulate")]),
             ("  IK starting poses", "session", [("init_phases", "initial_pose"), ("init_phases", "initial_poses")]),
             ("  scaling", "session", [("init_phases", "fit_scales")]),
             ("  IK", "session", [("init_phases", "solve_ik"), ("init_phases", "solve_ik_together")]),
             (f"session {args.recordings} x 450: fit_end_to_end", "session", [("seconds",)]),
             ("  LM", "session", [("phases", "lm")]),
             ("    linearise", "session", [("phases", "lm linearize")]),
             ("    step solves", "session", [("phases", "lm linear_solve")]),
             ("    cost evaluations", "session", [("phases", "lm cost_evaluation")]),
             ("  Laplace standard deviations", "session", [("phases", "laplace_covariance")]),
             ("  correlations named", "session", [("phases", "strong_correlations")]),
             ("  chirality triangulation", "session", [("phases", "triangulate")]),
             ("session peak memory (MB)", "session", [("peak_mb",)])]
    table = []
    print(f"{'':42} {'before':>9} {'after':>9} {'after/before':>12}")
    for label, case, paths in lines:
        if case not in runs[before]:
            continue
        # per version the least over its runs of the row's value (the sum of its paths present): on a
        # shared machine other work only ever adds time
        values = [float(np.min([sum(_get(row, path) for path in paths) for row in runs[version][case]]))
                  for version in (before, after)]
        table.append(dict(row=label, before=values[0], after=values[1]))
        ratio = values[1] / values[0] if values[0] else float("nan")
        print(f"{label:42} {values[0]:9.2f} {values[1]:9.2f} {ratio:12.2f}")
    costs = {}
    for case in runs[before]:
        b = runs[before][case][0]["final_cost"]
        a = runs[after][case][0]["final_cost"]
        costs[case] = abs(a - b) / b
        iterations = (runs[before][case][0]["iterations"], runs[after][case][0]["iterations"])
        print(f"{case}: LM iterations before / after {iterations[0]} / {iterations[1]}, relative final-cost "
              f"difference {costs[case]:.1e}")
    if args.workers > 1:
        print("(with worker processes, a per-recording phase counts only the share this process ran: the "
              "totals are wall time)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, before=args.before, repeats=args.repeats,
                                               workers=args.workers,
                                               recordings=args.recordings, table=table, cost_difference=costs,
                                               runs=runs), indent=2, default=float))
    print(f"wrote {args.json}")


def _get(row: dict, path: tuple) -> float:
    for k in path:
        if not isinstance(row, dict) or k not in row:
            return 0.0
        row = row[k]
    return float(row)


if __name__ == "__main__":
    sys.exit(main())
