"""Benchmark: marker positions + full Jacobians (coordinates, scales, offsets) of 28 markers.

Compares drakehand's batched evaluator with the per-frame Drake calls it replaces (SetPositions,
CalcPointsPositions and CalcJacobianTranslationalVelocity(kQDot) per marker; Drake has no scale or
offset Jacobian, so that row computes less). Prints a table and writes JSON.

Usage: python tools/bench_kinematics.py [--json out/bench_kinematics.json] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable
from threadpoolctl import threadpool_limits

from drakehand.model import load_model

PAPER_MARKERS = 28


def random_batch(model, n_frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lower_limits, model.upper_limits, size=(n_frames, model.n_coordinates))
    q[:, :3] = rng.normal(scale=0.5, size=(n_frames, 3))
    q[:, 3:6] = rng.uniform(-1.2, 1.2, size=(n_frames, 3))
    return q, rng.uniform(0.9, 1.1, 6), rng.normal(scale=0.005, size=(model.n_markers, 3))


def time_call(fun, repeats: int) -> float:
    fun()  # warm up (builds cached index tables)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fun()
        best = min(best, time.perf_counter() - start)
    return best


def bench_batched(model, markers, n_frames, repeats, with_jacobians=True):
    q, s, d = random_batch(model, n_frames)
    seconds = time_call(
        lambda: model.marker_kinematics(q, s, d, markers=markers, with_jacobians=with_jacobians),
        repeats)
    return seconds


def bench_drake_per_frame(model, markers, n_frames, repeats):
    plant = model.plant
    q, s, d = random_batch(model, n_frames)
    context = model.create_context(q[0], s, d)
    frames = [model.marker_frames[i] for i in model.marker_index(markers)]
    positions = model.plant_positions_from_coordinates(q)
    world = plant.world_frame()
    zero = np.zeros(3)

    def run():
        for f in range(n_frames):
            plant.SetPositions(context, positions[f])
            for frame in frames:
                plant.CalcPointsPositions(context, frame, zero.reshape(3, 1), world)
                J = plant.CalcJacobianTranslationalVelocity(
                    context, JacobianWrtVariable.kQDot, frame, zero, world, world)
                J @ model.coupling_matrix

    return time_call(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default="out/bench_kinematics.json")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    model = load_model("right")
    markers = list(model.marker_names[:PAPER_MARKERS])
    rows = []
    for blas_threads in (None, 1):
        with threadpool_limits(limits=blas_threads):
            for n_frames in (1, 30, 450, 4500):
                for jac in (True, False):
                    seconds = bench_batched(model, markers, n_frames, args.repeats, jac)
                    rows.append(dict(
                        method="drakehand batched",
                        outputs="positions + d/dq, d/ds, d/doffsets" if jac else "positions",
                        blas_threads=blas_threads or "default",
                        frames_per_call=n_frames, seconds_per_call=seconds,
                        frames_per_second=n_frames / seconds))
    seconds = bench_drake_per_frame(model, markers, 450, max(1, args.repeats // 2))
    rows.append(dict(method="Drake per frame (pybind)", outputs="positions + d/dq only",
                     blas_threads="default", frames_per_call=450, seconds_per_call=seconds,
                     frames_per_second=450 / seconds))

    header = f"{'method':26} {'outputs':36} {'BLAS':>8} {'frames':>7} {'ms/call':>9} {'frames/s':>10}"
    print(f"kinematics of {len(markers)} markers, {model.n_coordinates} coordinates, "
          f"{len(model.scale_group_names)} scales, {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['method']:26} {r['outputs']:36} {str(r['blas_threads']):>8} "
              f"{r['frames_per_call']:>7} {1e3 * r['seconds_per_call']:>9.3f} "
              f"{r['frames_per_second']:>10.0f}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory: {peak_mb:.0f} MB")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(
        benchmark="kinematics", markers=len(markers), cpu_count=os.cpu_count(),
        machine=platform.platform(), peak_memory_mb=peak_mb, rows=rows), indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
