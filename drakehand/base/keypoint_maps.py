"""The keypoint-map type: which keypoint of an input convention is which model marker.

A map is a data file ``<convention>.toml``: the convention's keypoint names in order
(``[convention].keypoints``) and, per arm side, ``model_marker = "input keypoint"`` (``[right]``,
``[left]``). Markers with no input keypoint are simply unobserved. The shipped maps are found by
name by :func:`drakehand.io.keypoint_maps.load_keypoint_map`.

A map may also say where its detector's points sit on the model (``[placement]``; a user's map in
the same format)::

    [placement]
    sources = ["where the numbers come from"]
    spread_m = 0.005                 # optional: every mapped marker without an entry of its own
    tip_across_spread_m = 0.001      # optional: a fingertip's spread across its finger's axis
    [placement.markers]              # model marker (one-arm name) = its detector point's placement
    shoulder = { offset_m = [0.0, 0.02, -0.01], spread_m = [0.01, 0.01, 0.01] }

``offset_m`` (m) is the detector's point from the model's marker and ``spread_m`` (m) its standard
deviation between people, per axis, in the marker's body frame of the right-arm model (x anterior,
y left, z up, as ``arm_hand_parameters.toml``); the left arm takes the mirror image. The model
applies them with :func:`drakehand.model.keypoint_placement.placed_table`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Mapping

from drakehand.base.options import check_choice
from drakehand.base.strict_toml import TableReader, load_toml

Side = Literal["right", "left"]


@dataclass(frozen=True)
class MarkerPlacement:
    """One marker's detector point: ``offset_m`` (3,) m from the model's marker, ``spread_m`` (3,) m
    per axis or None (the map's ``spread_m``, else the fits' priors), in the right-arm model's body
    frame."""

    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spread_m: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class KeypointPlacement:
    """Where a convention's points sit on the model (``[placement]`` of a map file).

    Attributes:
        markers: one-arm model marker name -> its point's placement.
        spread_m: spread per component (m) of every mapped marker without its own ``spread_m``
            (None: the fits' priors, ``ParticipantPriors.offset_sd_m``).
        tip_across_spread_m: with ``spread_m``, a fingertip's spread across its finger's axis (m;
            None: the priors' ``tip_across_sd_m``).
        observed: the one-arm marker names the map observes (either side): those ``spread_m``
            applies to.
        sources: where the numbers come from.
    """

    markers: Mapping[str, MarkerPlacement]
    spread_m: float | None = None
    tip_across_spread_m: float | None = None
    observed: tuple[str, ...] = ()
    sources: tuple[str, ...] = ()

    @property
    def is_empty(self) -> bool:
        """True when the placement changes nothing (no entries, no spread)."""
        return not self.markers and self.spread_m is None

    def merged(self, other: "KeypointPlacement") -> "KeypointPlacement":
        """This placement, and ``other``'s for the markers this one does not observe (the parts of a
        recording read with several maps: each marker from the first part's map that observes it)."""
        if other.is_empty:
            return self
        if self.is_empty:
            return replace(other, observed=tuple(dict.fromkeys(self.observed + other.observed)))
        if (self.spread_m, self.tip_across_spread_m) != (other.spread_m, other.tip_across_spread_m) and \
                set(other.observed) - set(self.observed):
            raise ValueError(f"keypoint maps declare different spreads ({self.spread_m} m, {other.spread_m} m) "
                             "for the parts of one recording: give every marker's spread_m instead")
        markers = dict(self.markers)
        for name, placement in other.markers.items():
            if name not in self.observed:
                markers[name] = placement
        return KeypointPlacement(markers, self.spread_m if self.spread_m is not None else other.spread_m,
                                 self.tip_across_spread_m if self.tip_across_spread_m is not None
                                 else other.tip_across_spread_m,
                                 tuple(dict.fromkeys(self.observed + other.observed)),
                                 tuple(dict.fromkeys(self.sources + other.sources)))


@dataclass(frozen=True)
class KeypointMap:
    """An input convention and its correspondence to model markers.

    Attributes:
        name: convention name (e.g. "coco_wholebody133").
        description: one line.
        keypoints: input keypoint names in the convention's order.
        right, left: model marker -> input keypoint name, per arm side.
        placement: where the detector's points sit on the model (empty: on the model's markers).
    """

    name: str
    description: str
    keypoints: tuple[str, ...]
    right: Mapping[str, str]
    left: Mapping[str, str]
    placement: KeypointPlacement = KeypointPlacement({})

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
        observed = tuple(dict.fromkeys([*sides["right"], *sides["left"]]))
        placement = _read_placement(root.table("placement", required=False), observed, path)
        root.finish()
        return cls(name, description, keypoints, sides["right"], sides["left"], placement)


def _read_placement(t: TableReader, observed: tuple[str, ...], path: Path) -> KeypointPlacement:
    sources = tuple(t.str_list("sources", default=[]))
    spread = t.float("spread_m", default=None)
    tip_across = t.float("tip_across_spread_m", default=None)
    for key, value in (("spread_m", spread), ("tip_across_spread_m", tip_across)):
        if value is not None and not value > 0:
            raise ValueError(f"{path}: [placement].{key}: expected > 0 m, got {value}")
    if tip_across is not None and spread is None:
        raise ValueError(f"{path}: [placement].tip_across_spread_m: only with [placement].spread_m")
    entries = t.table("markers", required=False)
    markers = {}
    for name in entries.keys():
        if name not in observed:
            raise ValueError(f"{path}: [placement.markers].{name}: not a marker this map observes "
                             f"(its [right] / [left] name {sorted(observed)})")
        e = entries.table(name)
        offset = e.vector("offset_m", 3, required=False) or (0.0, 0.0, 0.0)
        marker_spread = e.vector("spread_m", 3, required=False)
        if marker_spread is not None and not all(v > 0 for v in marker_spread):
            raise ValueError(f"{path}: [placement.markers].{name}.spread_m: expected 3 numbers > 0 m, got "
                             f"{list(marker_spread)}")
        if max(abs(v) for v in offset) > 0.1:
            raise ValueError(f"{path}: [placement.markers].{name}.offset_m: {list(offset)} m is more than "
                             "10 cm from the model's marker: metres expected")
        e.finish()
        markers[name] = MarkerPlacement(offset, marker_spread)
    entries.finish()
    t.finish()
    return KeypointPlacement(markers, spread, tip_across, observed, sources)
