"""Render the model's parameter table into arm_hand_{right,left,both}.sdf and .osim (drakehand/model/data/).

Usage: python tools/generate_model.py [--check]
  --check  exit 1 (and write nothing) if the committed files differ from the table.
"""

from __future__ import annotations

import argparse
import sys

from drakehand.model.data_files import data_dir, parameter_table_path
from drakehand.model.opensim_model import to_osim
from drakehand.model.table import ModelTable


def rendered_models() -> dict[str, str]:
    right = ModelTable.from_toml(parameter_table_path())
    tables = {"right": right, "left": right.mirrored(), "both": right.bilateral_table()}
    rendered = {f"arm_hand_{variant}.sdf": table.to_sdformat() for variant, table in tables.items()}
    rendered.update({f"arm_hand_{variant}.osim": to_osim(table) for variant, table in tables.items()})
    return rendered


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
