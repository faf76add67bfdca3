"""Instructions of the end-to-end LM solve, this checkout against another git revision, counted by
valgrind's callgrind: a count repeats for the same code and inputs whatever else the machine does, so
a ratio between two versions holds where wall times on a shared 2-core machine drift by 10-30 %.

Both versions solve the same problems from the same start (made once, by this checkout): one
450-frame recording of one arm and one of both arms, the start the two-stage method's. Each count is
the difference of two runs under callgrind: the imports, the problem and its start with the solve,
minus the same without the solve.

Needs valgrind (Debian's package). Prints a table and writes JSON. Takes about 45 minutes on this
2-core machine (four runs under callgrind per version).
Usage: python tools/bench_instructions.py --before REV [--json out/bench/instructions.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from bench_speed import ROOT, build_extensions, filled_coordinates, make_data, make_two_arm_data

CASES = {"one arm": ("right", "recordings.npz"), "two arms": ("both", "two_arms.npz")}


def worker(case: str, data: Path, start: Path, solve: bool) -> None:
    """The problem of ``case`` and its start, solved when ``solve`` (run under callgrind)."""
    from bench_speed import load_recordings
    from threadpoolctl import threadpool_limits

    from drakehand.end_to_end.lm_solver import solve_lm
    from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
    from drakehand.model import load_model

    rig, recordings = load_recordings(data)
    recordings = dict(list(recordings.items())[:1])
    model = load_model(CASES[case][0])
    z = np.load(start)
    problem = EndToEndProblem(model, rig, recordings, EndToEndConfig())
    if solve:
        with threadpool_limits(limits=1):
            out = solve_lm(problem, [z["q0"]], z["scales"], z["offsets"])
        print(f"final cost {out.final_cost!r} iterations {out.iterations}")


def make_start(case: str, data: Path, path: Path) -> None:
    """The two-stage start of ``case``'s recording, by this checkout."""
    from bench_speed import load_recordings

    from drakehand.model import load_model
    from drakehand.two_stage import TwoStageConfig, fit_two_stage

    rig, recordings = load_recordings(data)
    recordings = dict(list(recordings.items())[:1])
    init = fit_two_stage(load_model(CASES[case][0]), rig, recordings, TwoStageConfig(uncertainty=False))
    np.savez(path, q0=filled_coordinates(init.recordings[0].coordinates), scales=init.scales, offsets=init.offsets)


def instructions(source: Path, case: str, data: Path, start: Path, solve: bool) -> tuple[int, str]:
    """(instructions, the worker's output) of one run under callgrind, with ``source`` on the path."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(source), str(Path(__file__).parent)]),
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as scratch:
        out_file = Path(scratch) / "callgrind.out"
        run = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_file}",
                              sys.executable, str(Path(__file__).resolve()), "--worker", case, "--data", str(data),
                              "--start", str(start)] + (["--solve"] if solve else []),
                             env=env, cwd=source, capture_output=True, text=True, check=True)
        total = re.search(r"^summary:\s+(\d+)", out_file.read_text(), re.MULTILINE)
        return int(total.group(1)), run.stdout.strip()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", help="the git revision to compare against")
    parser.add_argument("--json", default="out/bench/instructions.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    parser.add_argument("--start", help=argparse.SUPPRESS)
    parser.add_argument("--solve", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, Path(args.data), Path(args.start), args.solve)
        return 0
    if not args.before:
        parser.error("--before REV is required")
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        before_dir = scratch / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(before_dir), args.before],
                       check=True, capture_output=True)
        try:
            build_extensions(before_dir)
            make_data(scratch / "recordings.npz", 1)
            make_two_arm_data(scratch / "two_arms.npz")
            versions = {f"before ({args.before})": before_dir, "after (this checkout)": ROOT}
            for case, (_, name) in CASES.items():
                data, start = scratch / name, scratch / f"start_{name}"
                make_start(case, data, start)
                row = {"case": case}
                for label, source in versions.items():
                    print(f"{case}, {label} ...", flush=True)
                    with_solve, output = instructions(source, case, data, start, True)
                    without, _ = instructions(source, case, data, start, False)
                    row[label] = {"instructions": with_solve - without, "output": output}
                rows.append(row)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(before_dir)],
                           check=False, capture_output=True)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    before, after = versions
    print(f"\n{machine}; instructions of the LM solve (callgrind), the same start in both versions\n")
    print(f"{'':12} {'before':>16} {'after':>16} {'after/before':>13}")
    for row in rows:
        b, a = row[before]["instructions"], row[after]["instructions"]
        print(f"{row['case']:12} {b:16,d} {a:16,d} {a / b:13.3f}")
        print(f"{'':12} before: {row[before]['output']}; after: {row[after]['output']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, before=args.before, rows=rows), indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
