"""The compiled kernels' share of a whole ``fit_end_to_end``, one arm and two arms.

Each function of each compiled extension (``_camera_kernel``, ``_kinematics_kernel``,
``_hessian_kernel``, ``_block_cholesky``, ``_schur_kernel``) is wrapped to add up its seconds while a
user's whole call runs: ``fit_end_to_end`` on one synthetic 450-frame recording (its two-stage start
included), for the one-arm and the two-arm model. A hand-written kernel earns its complexity where it
takes at least 5 % of that whole (the package's rule for code added for speed); the table says which do.
Calls run in one thread (``threadpool_limits(1)``), each model once after a warm-up fit.

Usage: python tools/bench_kernels.py [--frames 450] [--json out/bench/kernels.json]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import time
from pathlib import Path

KERNELS = ("drakehand._camera_kernel", "drakehand.model._kinematics_kernel", "drakehand.end_to_end._hessian_kernel",
           "drakehand.end_to_end._block_cholesky", "drakehand.two_stage._schur_kernel")


def wrap_kernels(seconds: dict) -> list:
    """Replace every public function of each kernel module by one that adds up its seconds; returns
    [(module, name, original)] to put them back."""
    originals = []
    for name in KERNELS:
        module = importlib.import_module(name)
        for attribute in dir(module):
            function = getattr(module, attribute)
            if attribute.startswith("_") or not callable(function) or isinstance(function, type):
                continue
            key = f"{name.rsplit('.', 1)[1]}.{attribute}"

            def wrapper(*args, _function=function, _key=key, **kwargs):
                t0 = time.perf_counter()
                try:
                    return _function(*args, **kwargs)
                finally:
                    seconds[_key] = seconds.get(_key, 0.0) + time.perf_counter() - t0

            originals.append((module, attribute, function))
            setattr(module, attribute, wrapper)
    return originals


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=450)
    parser.add_argument("--json", default="out/bench/kernels.json")
    args = parser.parse_args()
    from threadpoolctl import threadpool_limits

    from drakehand import synthetic as syn
    from drakehand.end_to_end import fit_end_to_end
    from drakehand.model import load_model

    seconds_by_case, whole = {}, {}
    for case, side in (("one arm", "right"), ("two arms", "both")):
        model = load_model(side)
        rig = syn.make_rig(seed=11)
        participant = syn.make_participant(model, "P01", seed=11)
        rec = syn.simulate_recording(model, rig, participant, "grasp_ball", duration=args.frames / 30.0, seed=11)
        recordings = {rec.name: rec.keypoints}
        with threadpool_limits(limits=1):
            fit_end_to_end(model, rig, recordings)  # (warm-up: first touches, caches)
            seconds: dict = {}
            originals = wrap_kernels(seconds)
            t0 = time.perf_counter()
            fit_end_to_end(model, rig, recordings)
            whole[case] = time.perf_counter() - t0
            for module, attribute, function in originals:
                setattr(module, attribute, function)
        seconds_by_case[case] = seconds
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    keys = sorted({k for s in seconds_by_case.values() for k in s})
    print(f"\n{machine}; one fit_end_to_end per model ({args.frames} frames), one thread\n")
    print(f"{'kernel function':44} " + " ".join(f"{c + ' s':>12} {'share':>7}" for c in seconds_by_case))
    rows = []
    for key in keys:
        values = [seconds_by_case[c].get(key, 0.0) for c in seconds_by_case]
        shares = [v / whole[c] for v, c in zip(values, seconds_by_case)]
        rows.append(dict(kernel=key, seconds=dict(zip(seconds_by_case, values)), share=dict(zip(seconds_by_case,
                                                                                               shares))))
        print(f"{key:44} " + " ".join(f"{v:12.3f} {100 * s:6.1f}%" for v, s in zip(values, shares)))
    print(f"{'whole fit_end_to_end':44} " + " ".join(f"{whole[c]:12.3f} {100.0:6.1f}%" for c in seconds_by_case))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(machine=machine, frames=args.frames, whole_seconds=whole, rows=rows),
                                          indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
