"""Render the model's parameter table into arm_hand_{right,left,both}.sdf (drakehand/model/data/).

Usage: python tools/generate_model.py [--check]
  --check  exit 1 (and write nothing) if the committed files differ from the table.
"""

from __future__ import annotations

import argparse
import sys

from drakehand.model.data_files import data_dir, parameter_table_path
from drakehand.model.table import ModelTable


def rendered_models() -> dict[str, str]:
    right = ModelTable.from_toml(parameter_table_path())
    return {
        "arm_hand_right.sdf": right.to_sdformat(),
        "arm_hand_left.sdf": right.mirrored().to_sdformat(),
        "arm_hand_both.sdf": right.bilateral_table().to_sdformat(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args()
    stale = []
    for name, text in rendered_models().items():
        path = data_dir() / name
        current = path.read_text() if path.exists() else None
        if current != text:
            stale.append(name)
            if not args.check:
                path.write_text(text)
    if args.check and stale:
        print(f"out of date with the parameter table: {', '.join(stale)}", file=sys.stderr)
        return 1
    print("written: " + ", ".join(stale) if stale and not args.check else "models up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
