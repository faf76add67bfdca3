"""The ``drakehand`` command line. Each subcommand only composes library calls.

Errors in the user's input are reported as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence


def _demo(args: argparse.Namespace) -> int:
    """Build the model, simulate a small synthetic study, write it in the real input formats and
    print what it holds, with a consistency check of the cameras against the ground truth."""
    import numpy as np

    from drakehand import synthetic
    from drakehand.calibration_io import write_calibration
    from drakehand.model import load_model

    start = time.perf_counter()
    out = Path(args.out)
    model = load_model(args.side)
    print(f"model: {model.sdf_path.name}, {model.n_coordinates} coordinates, "
          f"{model.plant.num_positions()} plant positions (coupled joints included), "
          f"{model.n_markers} markers, {len(model.scale_group_names)} scale groups")
    study = synthetic.make_study(model, n_participants=args.participants, tasks=args.tasks,
                                 duration=args.duration, seed=args.seed)
    rig = study.rig
    write_calibration(rig, out / "calibration.toml", unit="m")
    print(f"rig: {len(rig)} cameras {rig[0].image_size[0]}x{rig[0].image_size[1]}, "
          f"median {np.median([c.K[0, 0] for c in rig]):.0f} px focal length -> {out / 'calibration.toml'}")
    header = (f"{'recording':22} {'paradigm':8} {'frames':>6} {'observed':>9} {'conf>=0.25':>10} "
              f"{'occluded':>9} {'outliers':>9} {'DLT err mm':>10}")
    print(header)
    print("-" * len(header))
    for rec in study.recordings:
        kp = rec.keypoints
        rec.keypoints.to_npz(out / "keypoints" / f"{rec.name}.npz")
        # Triangulate the exact projections: recovers the ground truth if the cameras are right.
        names = kp.keypoint_names
        truth = rec.markers_W[:, model.marker_index(names)]
        points = rig.triangulate_dlt(rec.clean_uv)
        error_mm = 1e3 * np.nanmax(np.linalg.norm(points - truth, axis=-1))
        print(f"{rec.name:22} {rec.paradigm:8} {kp.n_frames:>6} {kp.observed().mean():>9.1%} "
              f"{kp.observed(0.25).mean():>10.1%} {rec.occluded.mean():>9.1%} "
              f"{rec.outlier.mean():>9.1%} {error_mm:>10.2g}")
    print(f"keypoints: {out / 'keypoints'} ({len(study.recordings)} .npz files)")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from drakehand import __version__
    from drakehand.synthetic import TASKS

    parser = argparse.ArgumentParser(
        prog="drakehand",
        description="Biomechanics-aware multi-view markerless motion capture of the arm and hand.")
    parser.add_argument("--version", action="version", version=f"drakehand {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = commands.add_parser("demo", help="run the pipeline on a small built-in synthetic study",
                               description=_demo.__doc__)
    demo.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    demo.add_argument("--participants", type=int, default=2, help="synthetic participants (2)")
    demo.add_argument("--tasks", nargs="+", default=["asl_b", "asl_o", "grasp_ball", "grasp_bottle"],
                      choices=TASKS, metavar="TASK", help=f"tasks, from {', '.join(TASKS)}")
    demo.add_argument("--duration", type=float, default=15.0, help="seconds per recording (15)")
    demo.add_argument("--side", choices=("right", "left"), default="right")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(run=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"drakehand {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"drakehand {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
