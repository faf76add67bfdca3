"""Benchmark of the study runner's engines: one synthetic study run by the local engine (1 and 2
processes) and by dask.distributed (a LocalCluster of 1 and 2 single-threaded workers), side by
side, each into a fresh folder; the results must be identical.

Prints wall time per engine, the tasks' mean time (two-stage, end-to-end, tables) and peak memory
(from status.json) and the bytes written per recording, and writes JSON. With more dask workers
than participants the two-stage steps run apart (drakehand.study.engines): try --participants 1.
Usage: python tools/bench_study.py [--participants 4] [--tasks asl_b grasp_ball] [--duration 15]
       [--json out/bench/study.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drakehand import synthetic as syn
from drakehand.io.results_files import read_reconstruction_json
from drakehand.model import load_model
from drakehand.study.engines import TASKS
from drakehand.study.runner import run_study
from drakehand.synthetic.files import write_synthetic_study

ENGINES = (("local", 1), ("local", 2), ("dask", 1), ("dask", 2))


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def identical(a: Path, b: Path, participants) -> bool:
    for p in participants:
        for m in ("two_stage", "end_to_end"):
            x = read_reconstruction_json(a / p / m / "reconstruction.json")
            y = read_reconstruction_json(b / p / m / "reconstruction.json")
            if not all(np.array_equal(r.coordinates, s.coordinates, equal_nan=True)
                       for r, s in zip(x.recordings, y.recordings)):
                return False
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=4)
    parser.add_argument("--tasks", nargs="+", default=["asl_b", "grasp_ball"])
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--json", default="out/bench/study.json")
    args = parser.parse_args()
    model = load_model("right")
    root = Path(tempfile.mkdtemp(prefix="bench_study_"))
    study = syn.make_study(model, n_participants=args.participants, tasks=tuple(args.tasks),
                           duration=args.duration, seed=5)
    manifest = write_synthetic_study(study, root / "inputs")
    participants = [p.name for p in study.participants]
    frames = int(round(args.duration * 30))
    print(f"study runner benchmark, {os.cpu_count()} cores, {platform.platform()}: {args.participants} participants "
          f"x {len(args.tasks)} recordings x {frames} frames, 8 cameras")
    rows = []
    for engine, jobs in ENGINES:
        out = root / f"{engine}_{jobs}"
        start = time.perf_counter()
        status = run_study(manifest, out, engine=engine, jobs=jobs, progress=False, report=False)
        wall = time.perf_counter() - start
        records = {m: [status["participants"][p][m] for p in participants] for m in TASKS}
        per_recording = folder_bytes(out) / (args.participants * len(args.tasks))
        rows.append(dict(
            engine=engine, workers=jobs, wall_s=wall,
            task_s={m: float(np.mean([r["seconds"] for r in v])) for m, v in records.items()},
            task_peak_mb={m: float(np.max([r["peak_memory_mb"] for r in v])) for m, v in records.items()},
            all_done=all(r["state"] == "done" for v in records.values() for r in v),
            bytes_per_recording=per_recording,
            status_json_bytes=(out / "status.json").stat().st_size,
            identical_to_local_1=identical(root / "local_1", out, participants)))
    print(f"\n{'engine':8} {'workers':>7} {'wall s':>7} {'two-stage s':>11} {'end-to-end s':>12} {'tables s':>8} "
          f"{'peak MB':>8} {'KB/recording':>12} {'identical':>9}")
    for r in rows:
        print(f"{r['engine']:8} {r['workers']:>7} {r['wall_s']:>7.1f} {r['task_s']['two_stage']:>11.1f} "
              f"{r['task_s']['end_to_end']:>12.1f} {r['task_s']['tables']:>8.1f} "
              f"{max(r['task_peak_mb'].values()):>8.0f} "
              f"{r['bytes_per_recording'] / 1e3:>12.0f} {str(r['identical_to_local_1'] and r['all_done']):>9}")
    out_json = Path(args.json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(dict(benchmark="study", cpu_count=os.cpu_count(), machine=platform.platform(),
                                        participants=args.participants, tasks=args.tasks, frames=frames,
                                        rows=rows), indent=2))
    shutil.rmtree(root, ignore_errors=True)
    print(f"wrote {out_json}")
    return 0 if all(r["identical_to_local_1"] and r["all_done"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
