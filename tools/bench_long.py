"""Long recordings: time and peak memory of both methods against the number of frames.

One synthetic recording per length (the right-arm model, 8 cameras, 30 fps, task ``asl_b`` repeated,
the default detection noise), each length in a fresh process (its peak memory its own). Per length:
the two-stage method (with its uncertainty) and its status; the end-to-end fit from its own start as
``drakehand fit`` runs it (the two-stage start without uncertainty, the LM, the Laplace standard
deviations, the checks) with its phases, its status; and the process's peak resident memory, and
its rise over the peak before the fits (the synthetic data, Python and Drake: "fits MB").
A cost linear in frames shows as a constant time and memory per frame.

Prints a table and writes JSON.
Usage: python tools/bench_long.py [--frames 450,2000,5000,10000] [--json out/bench/long.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def peak_mb() -> float:
    """The process's peak resident memory (MB, Linux VmHWM)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def worker(frames: int, out: Path) -> None:
    from drakehand import synthetic as syn
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.model import load_model
    from drakehand.two_stage import fit_two_stage

    model = load_model("right")
    study = syn.make_study(model, n_participants=1, tasks=("asl_b",), duration=frames / 30.0, seed=4)
    rec = study.recordings[0]
    keypoints = rec.keypoints.select(frames=slice(0, frames))
    made = peak_mb()
    t0 = time.perf_counter()
    two_stage = fit_two_stage(model, study.rig, {rec.name: keypoints})
    t1 = time.perf_counter()
    end_to_end = fit_end_to_end(model, study.rig, {rec.name: keypoints})
    t2 = time.perf_counter()
    report = end_to_end.report
    row = {"frames": keypoints.n_frames, "two_stage_s": t1 - t0, "two_stage_status": two_stage.recordings[0].status,
           "two_stage_message": two_stage.recordings[0].message[:300],
           "end_to_end_s": t2 - t1, "end_to_end_status": end_to_end.recordings[0].status,
           "end_to_end_message": end_to_end.recordings[0].message[:300], "iterations": report.iterations,
           "end_to_end_message_all": report.message[:600],
           "peak_mb": peak_mb(), "data_peak_mb": made}
    out.write_text(json.dumps(row))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", default="450,2000,5000,10000")
    parser.add_argument("--json", default="out/bench/long.json")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, Path(args.worker_out))
        return 0
    rows = []
    for frames in (int(f) for f in args.frames.split(",")):
        with tempfile.NamedTemporaryFile(suffix=".json") as out:
            subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(frames),
                            "--worker-out", out.name], check=True, env={**os.environ})
            rows.append(json.loads(Path(out.name).read_text()))
        r = rows[-1]
        print(f"{r['frames']} frames: two-stage {r['two_stage_s']:.1f} s {r['two_stage_status']}, end-to-end "
              f"{r['end_to_end_s']:.1f} s {r['end_to_end_status']}, peak {r['peak_mb']:.0f} MB", flush=True)
    print(f"\n{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          "one process per length\n")
    print(f"{'frames':>7} {'two-stage s':>11} {'ms/frame':>8} {'status':>24} {'end-to-end s':>12} {'ms/frame':>8} "
          f"{'its':>4} {'status':>24} {'peak MB':>8} {'fits MB':>8} {'MB/frame':>8}")
    for r in rows:
        print(f"{r['frames']:>7} {r['two_stage_s']:>11.1f} {1000 * r['two_stage_s'] / r['frames']:>8.2f} "
              f"{r['two_stage_status']:>24} {r['end_to_end_s']:>12.1f} {1000 * r['end_to_end_s'] / r['frames']:>8.2f} "
              f"{r['iterations']:>4} {r['end_to_end_status']:>24} {r['peak_mb']:>8.0f} "
              f"{r['peak_mb'] - r['data_peak_mb']:>8.0f} {(r['peak_mb'] - r['data_peak_mb']) / r['frames']:>8.3f}")
    for r in rows:
        for method in ("two_stage", "end_to_end"):
            if r[f"{method}_status"] != "converged":
                print(f"  {r['frames']} {method}: {r[f'{method}_message']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"machine": platform.machine(), "cores": os.cpu_count(), "rows": rows},
                                          indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
