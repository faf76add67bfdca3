"""Keypoint maps: which keypoint of an input convention is which model marker.

A map is a data file ``<convention>.toml`` (shipped ones in the package's data, see
:mod:`drakehand.model.data_files`, or any path): the convention's keypoint
names in order (``[convention].keypoints``) and, per arm side, ``model_marker = "input keypoint"``
(``[right]``, ``[left]``). Markers with no input keypoint are simply unobserved.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from drakehand.io.strict_toml import TableReader, load_toml
from drakehand.model.data_files import keypoint_maps_dir


@dataclass(frozen=True)
class KeypointMap:
    """An input convention and its correspondence to model markers.

    Attributes:
        name: convention name (e.g. "coco_wholebody133").
        description: one line.
        keypoints: input keypoint names in the convention's order.
        right, left: model marker -> input keypoint name, per arm side.
    """

    name: str
    description: str
    keypoints: tuple[str, ...]
    right: Mapping[str, str]
    left: Mapping[str, str]

    def for_side(self, side: str) -> Mapping[str, str]:
        """model marker -> input keypoint for ``side`` ("right" or "left")."""
        if side not in ("right", "left"):
            raise ValueError(f"side: expected 'right' or 'left', got {side!r}")
        return self.right if side == "right" else self.left

    @classmethod
    def from_toml(cls, path: str | Path) -> "KeypointMap":
        """Read a map file; raises ValueError naming the file and field on any inconsistency."""
        path = Path(path)
        root = TableReader(load_toml(path), str(path))
        convention = root.table("convention")
        name = convention.str("name")
        description = convention.str("description")
        keypoints = tuple(convention.str_list("keypoints"))
        convention.finish()
        if len(set(keypoints)) != len(keypoints):
            raise ValueError(f"{path}: [convention].keypoints: duplicate names")
        sides = {}
        for side in ("right", "left"):
            t = root.table(side)
            mapping = {marker: t.str(marker) for marker in t.keys()}
            t.finish()
            unknown = sorted(set(mapping.values()) - set(keypoints))
            if unknown:
                raise ValueError(f"{path}: [{side}]: input keypoints {unknown} are not in "
                                 "[convention].keypoints")
            sides[side] = mapping
        root.finish()
        return cls(name, description, keypoints, sides["right"], sides["left"])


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
