"""The shipped keypoint maps, by name: one data file ``<convention>.toml`` each in the package's
data (:mod:`drakehand.model.data_files`); the map type is :class:`drakehand.base.keypoint_maps.KeypointMap`.
"""

from __future__ import annotations

from pathlib import Path

from drakehand.base.keypoint_maps import KeypointMap
from drakehand.model.data_files import keypoint_maps_dir


def available_keypoint_maps() -> tuple[str, ...]:
    """Names of the shipped conventions."""
    return tuple(sorted(p.stem for p in keypoint_maps_dir().glob("*.toml")))


def load_keypoint_map(name_or_path: str | Path) -> KeypointMap:
    """A shipped convention by name (see :func:`available_keypoint_maps`) or a map file's path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = keypoint_maps_dir() / f"{name_or_path}.toml"
        if not path.exists():
            raise ValueError(f"unknown keypoint convention '{name_or_path}'; available: "
                             f"{list(available_keypoint_maps())} (or pass a .toml path)")
    return KeypointMap.from_toml(path)
