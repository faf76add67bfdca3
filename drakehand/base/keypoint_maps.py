"""The keypoint-map type: which keypoint of an input convention is which model marker.

A map is a data file ``<convention>.toml``: the convention's keypoint names in order
(``[convention].keypoints``) and, per arm side, ``model_marker = "input keypoint"`` (``[right]``,
``[left]``). Markers with no input keypoint are simply unobserved. The shipped maps are found by
name by :func:`drakehand.io.keypoint_maps.load_keypoint_map`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Mapping

from drakehand.base.options import check_choice
from drakehand.base.strict_toml import TableReader, load_toml

Side = Literal["right", "left"]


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

    def for_side(self, side: Side) -> Mapping[str, str]:
        """model marker -> input keypoint for ``side`` ("right" or "left")."""
        check_choice("side", side, Side)
        return self.right if side == "right" else self.left

    def for_model(self, model) -> dict[str, str]:
        """model marker -> input keypoint for every marker of ``model`` the map observes.

        A one-arm model takes its side's correspondence; the two-arm model takes each marker's
        side's correspondence of its one-arm name (``wrist_l`` <- ``[left].wrist``), and a shared
        thorax marker the keypoint both sides name.

        Args:
            model: an :class:`drakehand.model.ArmHandModel` (only its ``side``, ``marker_names``,
                ``marker_sides`` and ``marker_base_names`` are read: the type needs no model).

        Raises:
            ValueError: if two markers would take one input keypoint (a convention that names
                one arm only, such as paper28, used with the two-arm model), or the sides name
                different keypoints for a shared marker.
        """
        if model.side != "both":
            return {m: k for m, k in self.for_side(model.side).items() if m in model.marker_names}
        out: dict[str, str] = {}
        for name, side, base in zip(model.marker_names, model.marker_sides, model.marker_base_names):
            if side:
                source = self.for_side(side).get(base)
            else:
                right, left = self.right.get(base), self.left.get(base)
                if right is not None and left is not None and right != left:
                    raise ValueError(f"keypoint map '{self.name}': [right].{base} = '{right}' and "
                                     f"[left].{base} = '{left}' differ for the shared marker '{name}'")
                source = right if right is not None else left
            if source is not None:
                out[name] = source
        taken: dict[str, str] = {}
        for marker, source in out.items():
            if source in taken:
                raise ValueError(f"keypoint map '{self.name}': markers '{taken[source]}' and '{marker}' "
                                 f"would both take keypoint '{source}': it names one arm's keypoints "
                                 "only; for both arms use a convention naming each side's")
            taken[source] = marker
        return out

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
