"""Labels that become file and folder names (participants, recordings) must stay inside the output
folder: no separators, no ``..``, nothing absolute, no control characters."""

from __future__ import annotations

import re

_UNSAFE = re.compile(r"[/\\:\x00-\x1f\x7f]")


def check_file_name(name: str, what: str) -> str:
    """Return ``name`` if it can be used as one file or folder name.

    Raises:
        ValueError: naming ``what`` (e.g. "[[recordings]] #3 ('x').name") and what was expected.
    """
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{what}: expected a non-empty name, got {name!r}")
    if name in (".", "..") or name.startswith(".") or _UNSAFE.search(name) or name != name.strip():
        raise ValueError(f"{what}: expected a name usable as a file name (no '/', '\\\\', ':', leading "
                         f"'.', surrounding spaces or control characters), got {name!r}")
    return name
