"""Write a synthetic study with exact ground truth to disk in the real input formats.

Usage: python tools/make_synthetic_study.py OUT [--participants 6] [--tasks all] [--recordings 2]
       [--duration 15] [--seed 0]
Then:  drakehand study run OUT/manifest.toml --out OUT/results --jobs 2
"""

from __future__ import annotations

import argparse
import sys

from drakehand import synthetic
from drakehand.model import load_model
from drakehand.synthetic.files import write_synthetic_study


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--participants", type=int, default=6)
    parser.add_argument("--tasks", nargs="+", default=list(synthetic.TASKS), choices=synthetic.ALL_TASKS,
                        help="tasks (bottle_cap, ball_pass and lock_and_key need --side both)")
    parser.add_argument("--recordings", type=int, default=1, help="recordings per task")
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--side", choices=("right", "left", "both"), default="right")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = load_model(args.side)
    study = synthetic.make_study(model, n_participants=args.participants, tasks=args.tasks,
                                 recordings_per_task=args.recordings, duration=args.duration,
                                 seed=args.seed)
    manifest = write_synthetic_study(study, args.out, name=f"synthetic study (seed {args.seed})")
    print(f"wrote {len(study.recordings)} recordings of {len(study.participants)} participants; "
          f"manifest {manifest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
