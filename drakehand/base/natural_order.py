"""Natural ordering of labels: embedded numbers compare as numbers (cam_2 before cam_10)."""

from __future__ import annotations

import re


def natural_key(text: str) -> list:
    """Sort key: ``sorted(names, key=natural_key)`` puts cam_2 before cam_10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]
