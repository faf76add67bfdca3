"""The participant among the people in view, found across the calibrated views and in time.

Detectors return every person in view (an experimenter walking through, a second participant, a
reflection), in no stable order and with scores that say nothing of who is filmed.
:func:`associate` finds the participant in each camera and frame of an :class:`Instances2D`:

1. **Across views, per frame.** Each pair of cameras and pair of their instances that meets the
   epipolar constraint (on over half of their shared keypoints, within ``gate``) is a hypothesis:
   the keypoints triangulated from the two views (ray midpoints), reprojected into every camera
   (in the undistorted image plane); each camera's instance with over half of its keypoints
   within ``gate`` of the image diagonal of the reprojection (its median distance within it), the
   lowest mean distance of those, joins it. Hypotheses are taken greedily, most cameras first,
   then lowest error, each instance in one person at most: the frame's people, each triangulated
   (DLT) from all its views. Instance pairs a person of 3+ cameras already holds are not tried
   again (the same person, from another pair of its views).
2. **Across time.** People are linked frame to frame into tracks by the Hungarian assignment of
   each keypoint's move from where the track predicts it (its last sighting moved on at its last
   velocity), among the people within ``max_speed`` of a track's last position (plus 0.1 m);
   a track unseen for ``max_gap_s`` ends.
3. **The participant** is the track seen in the most camera-frames (tracks that follow one
   another within ``max_speed``, at most 0.5 m apart, joined first); a track with at least
   ``coverage_tie`` of that coverage is preferred where it stays nearer the point the cameras look
   at (the least-squares meeting point of their optical axes): cameras are aimed at the participant.
   Tracks are numbered in this order, track 0 the participant (``person="track:N"`` picks another).
4. **Single views.** Within the participant's track (seen, or in a gap between sightings), a camera
   left without an instance takes the one nearest the track's reprojection, below ``gate``, unless
   another person of that frame holds it. Frames where the participant is seen by no camera stay
   missing.

Scores are not used beyond ``min_confidence`` (which keypoints count): a bystander more confident
than the participant, or listed first, is still a bystander. Pose2Sim's single-person association
scores cross-view consistency by triangulation and reprojection in the same spirit (its
``reproj_error_threshold_association``, 20 px at 1088 x 1920, is 0.9 % of the diagonal).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment

from drakehand.camera import CameraRig
from drakehand.instances import ABSENT, Instances2D
from drakehand.keypoints import Keypoints2D
from drakehand.nan_median import nanmedian
from drakehand.result import Reconstruction

_TRACK = re.compile(r"track:(\d+)$")
MAX_LINK_M = 0.5  # m, the farthest a track may continue another after a gap


@dataclass(frozen=True)
class AssociationConfig:
    """How the participant is found.

    Attributes:
        min_confidence: keypoints with a lower score are not used to associate.
        gate: an instance joins a person where its median distance to the person's reprojection is
            below this fraction of the image diagonal (2 %: 44 px at 1088 x 1920, 51 px at
            2048 x 1536), as :class:`drakehand.health.HealthConfig`'s ``max_median_reprojection``.
        min_keypoints: keypoints two views (or a view and a person) must share to be compared.
        max_keypoints: the most-observed keypoints used (at most this many; all for hands).
        max_speed: m/s, how far a person may move between two sightings.
        max_gap_s: s, how long a track may go unseen before it ends.
        coverage_tie: tracks seen in at least this fraction of the most-seen track's camera-frames
            are told apart by their distance to the point the cameras look at.
        reside_hands: put two detected hands on the sides their 3D tracks support
            (:mod:`drakehand.hand_sides`) wherever a keypoint map has both hands; False keeps the
            detector's labels.
    """

    min_confidence: float = 0.2
    gate: float = 0.02
    min_keypoints: int = 3
    max_keypoints: int = 24
    max_speed: float = 3.0
    max_gap_s: float = 0.5
    coverage_tie: float = 0.8
    reside_hands: bool = True


@dataclass(frozen=True)
class Track:
    """One person followed in time: id (0 = the participant), first and last frame, the
    camera-frames it was seen in, its median position (m, world)."""

    id: int
    first: int
    last: int
    camera_frames: int
    position: np.ndarray


@dataclass(frozen=True)
class Association:
    """Who was chosen in each camera and frame.

    Attributes:
        choice: (C, F) the chosen instance (the files' order), ``ABSENT`` where none.
        counts: (C, F) people detected.
        tracks: the people followed (empty where the choice was not by association).
        rule: how the choice was made ("association", "track:N", "best", "index N", "single").
        hands: where a two-hand detector's hands were put on the sides their 3D tracks support
            (``drakehand.hand_sides``), or None.
    """

    choice: np.ndarray
    counts: np.ndarray
    tracks: tuple[Track, ...] = ()
    rule: str = "association"
    hands: object | None = None  # a drakehand.hand_sides.HandSides (which builds on this module)

    @property
    def other_people(self) -> np.ndarray:
        """(F,) detections of people other than the chosen one (a camera showing three people,
        one of them chosen, adds two)."""
        return (self.counts - (self.choice >= 0)).clip(0).sum(axis=0)

    @property
    def several(self) -> bool:
        """Some camera-frame held more than one person, or a detected hand changed sides."""
        return bool((self.counts > 1).any()) or (self.hands is not None and bool(self.hands.moved.any()))

    def diagnostics(self) -> dict[str, np.ndarray]:
        """Per-frame arrays for a :class:`drakehand.result.RecordingFit`: "person_instance" (F, C)
        the chosen instance (-1 none), "other_people" (F,) (:attr:`other_people`) and, where hands
        were re-sided, "hands_moved" (F,) the hands moved to the other side than their label."""
        out = {"person_instance": self.choice.T.astype(float), "other_people": self.other_people.astype(float)}
        if self.hands is not None:
            out["hands_moved"] = self.hands.moved.sum(axis=0).astype(float)
        return out

    def summary(self) -> str:
        """One line: frames with another person, how the participant was chosen."""
        frames = int((self.other_people > 0).sum())
        hands = f"; {self.hands.summary()}" if self.hands is not None and self.hands.moved.any() else ""
        if not frames:
            return "one person in view" + hands
        text = f"another person in view in {frames} of {self.choice.shape[1]} frames; participant by {self.rule}"
        if self.tracks:
            others = [t for t in self.tracks if t.id != 0]
            if others:
                near = min(float(np.linalg.norm(t.position - self.tracks[0].position)) for t in others)
                text += f" ({len(others)} other track{'s' if len(others) > 1 else ''}, the nearest {near:.2f} m away)"
        return text + hands


def person_choice(value, where: str = "person") -> int | str:
    """A ``person`` option checked: an index >= 0 (a string of digits too), "auto", "best" or
    "track:N"; anything else is a ValueError naming ``where``."""
    if isinstance(value, str) and value.isdigit():
        return int(value)
    if (isinstance(value, int) and not isinstance(value, bool) and value >= 0) or value in ("auto", "best") or (
            isinstance(value, str) and _TRACK.match(value)):
        return value
    raise ValueError(f"{where}: expected 'auto', 'best', 'track:N' or an index >= 0, got {value!r}")


def choose_person(instances: Instances2D, person: int | str = "auto", rig: CameraRig | None = None,
                  config: AssociationConfig = AssociationConfig(), where: str = "keypoints"
                  ) -> tuple[Keypoints2D, Association]:
    """The participant's keypoints and how they were chosen.

    ``person``: "auto" (the default: :func:`associate` wherever a camera-frame holds several people,
    else the only one), "track:N" (track N of the association), "best" (highest mean score per
    camera-frame) or an index into each camera-frame's instances (files' order).

    Raises:
        ValueError: naming ``where`` for an unknown ``person``, or "auto" / "track:N" with several
            people and no calibration (``rig``) or fewer than 2 cameras.
    """
    counts = instances.counts
    if person == "best":
        choice, rule, tracks = instances.best(), "best", ()
    elif isinstance(person, (int, np.integer)) and not isinstance(person, bool):
        choice, rule, tracks = instances.index(int(person)), f"index {int(person)}", ()
    elif person == "auto" or (isinstance(person, str) and _TRACK.match(person)):
        track = 0 if person == "auto" else int(_TRACK.match(person).group(1))
        if not (counts > 1).any() and track == 0:
            choice, rule, tracks = instances.index(0), "single", ()
        else:
            if rig is None or len(rig) < 2:
                several = int((counts > 1).sum())
                what = f"several people in {several} camera-frames" if several else f"person {person!r}"
                raise ValueError(f"{where}: {what}: associating the participant needs the calibration of 2+ "
                                 "cameras; or choose person = 'best' or an index")
            found = associate(instances, rig, config, track=track, where=where)
            choice, tracks = found.choice, found.tracks
            rule = "association" if person == "auto" else person
    else:
        raise ValueError(f"{where}: person: expected 'auto', 'best', 'track:N' or an index, got {person!r}")
    return instances.keypoints(choice), Association(choice, counts, tracks, rule)


def with_people(result: Reconstruction, people: Mapping[str, "Association"]) -> Reconstruction:
    """``result`` with each recording's choice of person in its diagnostics
    (:meth:`Association.diagnostics`); recordings without an association are left as they are."""
    fits = []
    for fit in result.recordings:
        found = people.get(fit.name)
        if found is not None and found.choice.shape[1] == fit.n_frames:
            fit = replace(fit, diagnostics={**fit.diagnostics, **found.diagnostics()})
        fits.append(fit)
    return replace(result, recordings=tuple(fits))


def associate(instances: Instances2D, rig: CameraRig, config: AssociationConfig = AssociationConfig(), *,
              track: int = 0, where: str = "keypoints") -> Association:
    """The participant (or track ``track``) in every camera and frame (module docstring);
    ``instances`` in the rig's camera order."""
    if len(rig) < 2:
        raise ValueError(f"{where}: associating the participant needs the calibration of 2+ cameras, got {len(rig)}")
    views, tracks = _tracks(instances, rig, config)
    if not tracks:
        raise ValueError(f"{where}: no person seen by 2+ cameras (with {config.min_keypoints}+ keypoints scored "
                         f">= {config.min_confidence:g} in each, agreeing within the gate)")
    if track >= len(tracks):
        raise ValueError(f"{where}: person: track {track} not found; the association found {len(tracks)} tracks")
    choice = _track_choice(views, tracks, track)
    summaries = tuple(Track(i, t.frames[0], t.frames[-1], t.coverage, t.position) for i, t in enumerate(tracks))
    return Association(choice, instances.counts, summaries, "association")


def track_choices(instances: Instances2D, rig: CameraRig, config: AssociationConfig = AssociationConfig()
                  ) -> tuple[tuple[Track, ...], np.ndarray]:
    """Every track of the association (steps 1-3 of the module docstring) and (T, C, F) the
    instance each holds in every camera-frame (single views filled, step 4), ``ABSENT`` elsewhere."""
    views, tracks = _tracks(instances, rig, config)
    summaries = tuple(Track(i, t.frames[0], t.frames[-1], t.coverage, t.position) for i, t in enumerate(tracks))
    choices = np.stack([_track_choice(views, tracks, k) for k in range(len(tracks))]) if tracks else np.zeros(
        (0,) + instances.data.shape[:2], int)
    return summaries, choices


# -------------------------------------------------------------------------------------------------


@dataclass
class _Person:
    """One frame's person: the instance of each camera (C,), ``ABSENT`` where not seen, and its
    keypoints (K, 3) m."""

    frame: int
    members: np.ndarray
    points: np.ndarray
    centre: np.ndarray  # (3,) the keypoints' median, m


@dataclass
class _Tracked:
    frames: list
    people: list

    def predicted(self, frame: int) -> np.ndarray:
        """(K, 3) where the track's keypoints are expected at ``frame``: the last sighting moved on
        at the velocity between the last two for at most 3 frames (the last sighting alone where
        there is one, or the two are more than 3 frames apart)."""
        last = self.people[-1].points
        if len(self.frames) < 2 or self.frames[-1] - self.frames[-2] > 3:
            return last
        step = (last - self.people[-2].points) / (self.frames[-1] - self.frames[-2])
        return last + np.where(np.isfinite(step), step, 0.0) * min(frame - self.frames[-1], 3)

    @property
    def coverage(self) -> int:
        return int(sum((p.members >= 0).sum() for p in self.people))

    @property
    def position(self) -> np.ndarray:
        return nanmedian(np.stack([p.centre for p in self.people]), 0)


class _Views:
    """The association's view of the instances: the keypoints used (pixels, normalised image
    coordinates, world rays) and each camera's gate in pixels and in normalised units."""

    def __init__(self, instances: Instances2D, rig: CameraRig, config: AssociationConfig):
        if tuple(instances.camera_names) != tuple(rig.names):
            raise ValueError(f"instances: cameras {list(instances.camera_names)} are not the rig's {list(rig.names)}")
        seen = (instances.data[..., 2] >= config.min_confidence).sum(axis=(0, 1, 2))
        keep = np.sort(np.argsort(-seen, kind="stable")[:config.max_keypoints])
        data = instances.data[:, :, :, keep]
        self.valid = data[..., 2] >= config.min_confidence  # (C, F, P, K)
        self.uv = np.where(self.valid[..., None], data[..., :2], np.nan)
        self.confidence = np.where(self.valid, data[..., 2], 0.0)
        self.xy = rig.undistort(self.uv)  # (C, F, P, K, 2) normalised
        self.homogeneous = np.concatenate([self.xy, np.ones(self.xy.shape[:-1] + (1,))], axis=-1)
        self.rays = np.stack([d @ camera.R_CW for d, camera in zip(self.homogeneous, rig)])  # (C, F, P, K, 3) world
        self.present = instances.present & self.valid.any(-1)
        self.gate_px = np.array([config.gate * np.hypot(*camera.image_size) for camera in rig])
        # the gate in normalised image units (pixels over the mean focal length)
        self.gate = self.gate_px / np.array([0.5 * (camera.K[0, 0] + camera.K[1, 1]) for camera in rig])
        self.rig, self.config = rig, config

    def errors(self, points: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How well each camera's instances match ``points`` (N, K, 3) of ``frames`` (N,) reprojected:
        (C, N, P) the share of the shared keypoints within the gate (above one half: the median
        distance is within it) and their mean distance, each capped at the gate, in gates; NaN where
        fewer than ``min_keypoints`` are shared. Distances in the undistorted image plane."""
        C = len(self.rig)
        share = np.full((C, len(frames), self.uv.shape[2]), np.nan)
        error = share.copy()
        for c, camera in enumerate(self.rig):
            p_C = points @ camera.R_CW.T + camera.p_CW
            with np.errstate(invalid="ignore", divide="ignore"):
                xy = np.where((p_C[..., 2:] > 1e-6), p_C[..., :2] / p_C[..., 2:], np.nan)
            diff = self.xy[c, frames] - xy[:, None]  # (N, P, K, 2)
            d2 = (diff[..., 0] ** 2 + diff[..., 1] ** 2) / self.gate[c] ** 2
            shared = np.isfinite(d2)
            n = shared.sum(-1)
            with np.errstate(invalid="ignore", divide="ignore"):
                within = (d2 < 1.0).sum(-1)
                capped = np.sqrt(np.minimum(np.nan_to_num(d2, nan=0.0), 1.0)).sum(-1)
                enough = n >= self.config.min_keypoints
                share[c] = np.where(enough, within / n, np.nan)
                error[c] = np.where(enough, capped / n, np.nan)
        return share, error

    def pairs(self, a: int, b: int, wanted: np.ndarray) -> np.ndarray:
        """(F, P, P) True where instance i of camera ``a`` and j of ``b`` meet the epipolar
        constraint on over half of their shared keypoints (within the gate of ``b``), among the
        ``wanted`` (F, P, P) ones."""
        A, B = self.rig[a], self.rig[b]
        R = B.R_CW @ A.R_CW.T
        t = B.p_CW - R @ A.p_CW
        E = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R
        out = np.zeros(wanted.shape, bool)
        for i, j in zip(*np.nonzero(wanted.any(0))):
            f = np.flatnonzero(wanted[:, i, j])
            lines = self.homogeneous[a, f, i] @ E.T  # (n, K, 3) epipolar lines in b
            with np.errstate(invalid="ignore", divide="ignore"):
                d = np.abs((lines * self.homogeneous[b, f, j]).sum(-1)) / np.hypot(lines[..., 0], lines[..., 1])
            d = d / self.gate[b]
            n = np.isfinite(d).sum(-1)
            out[f, i, j] = (n >= self.config.min_keypoints) & ((d < 1.0).sum(-1) * 2 > n)
        return out


def _midpoints(o1, d1, o2, d2) -> np.ndarray:
    """(..., 3) midpoints of the closest points of rays o1 + s d1 and o2 + t d2 (d: (..., 3));
    NaN where a ray is missing, nearly parallel to the other, or met behind its camera."""
    w = o1 - o2
    a, b, c = (d1 * d1).sum(-1), (d1 * d2).sum(-1), (d2 * d2).sum(-1)
    d, e = (d1 * w).sum(-1), (d2 * w).sum(-1)
    den = a * c - b * b
    ok = den > 1e-9 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (b * e - c * d) / den
        t = (a * e - b * d) / den
    points = 0.5 * (o1 + s[..., None] * d1 + o2 + t[..., None] * d2)
    return np.where((ok & (s > 0) & (t > 0))[..., None], points, np.nan)


def _joined(share: np.ndarray, error: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, N) each camera's instance that joins (over half its keypoints within the gate; the
    lowest error of those; among ``free`` (C, N, P) only), ``ABSENT`` where none, and its error."""
    fits = free & (share > 0.5)
    error = np.where(fits, error, np.inf)
    best = error.argmin(-1)
    lowest = np.take_along_axis(error, best[..., None], -1)[..., 0]
    return np.where(np.isfinite(lowest), best, ABSENT), lowest


def _frame_people(views: _Views) -> list[list[_Person]]:
    """Each frame's people (step 1 of the module docstring)."""
    rig = views.rig
    C, F, P = views.present.shape
    centres = rig.centers_W
    # every hypothesis at every frame it is made, camera pair by pair; a pair's instances that an
    # earlier hypothesis of 3+ cameras already holds are not tried again (the same person)
    explained = np.zeros((F, C, P), bool)
    found = []  # (frames, members (n, C), support, error)
    for a in range(C):
        for b in range(a + 1, C):
            wanted = views.present[a][:, :, None] & views.present[b][:, None, :] & ~(
                explained[:, a][:, :, None] & explained[:, b][:, None, :])
            if not wanted.any():
                continue
            f, i, j = np.nonzero(views.pairs(a, b, wanted))
            if not len(f):
                continue
            points = _midpoints(centres[a], views.rays[a, f, i], centres[b], views.rays[b, f, j])
            share, error = views.errors(points, f)  # (C, n, P)
            members, lowest = _joined(share, error, views.present[:, f])
            n = np.arange(len(f))
            ok = (members[a, n] == i) & (members[b, n] == j)
            members = np.where(ok[None], members, ABSENT).T  # (n, C)
            support = (members >= 0).sum(1)
            found.append((f, members, support, np.where(members >= 0, lowest.T, 0.0).sum(1) / np.maximum(support, 1)))
            rows, cols = np.nonzero((members >= 0) & (support >= 3)[:, None])
            explained[f[rows], cols, members[rows, cols]] = True
    out: list[list[_Person]] = [[] for _ in range(F)]
    if not found:
        return out
    frames, members, support, error = (np.concatenate(column) for column in zip(*found))
    keep = support >= 2
    frames, members, support, error = frames[keep], members[keep], support[keep], error[keep]
    order = np.lexsort((error, -support, frames))  # per frame: most cameras, then lowest error
    frames, members = frames[order], members[order]
    # greedy per frame, all frames at once: rank r of every frame in turn
    start = np.searchsorted(frames, frames, side="left")
    rank = np.arange(len(frames)) - start
    taken = np.zeros((F, C, P), bool)
    accepted = []
    cams = np.arange(C)
    for r in range(int(rank.max()) + 1 if len(rank) else 0):
        at = np.flatnonzero(rank == r)
        f, m = frames[at], members[at].copy()
        clash = (m >= 0) & taken[f[:, None], cams[None], np.maximum(m, 0)]
        m[clash] = ABSENT
        ok = (m >= 0).sum(1) >= 2
        f, m = f[ok], m[ok]
        rows, cols = np.nonzero(m >= 0)
        taken[f[rows], cols, m[rows, cols]] = True
        accepted += list(zip(f, m))
    if not accepted:
        return out
    accepted.sort(key=lambda fm: fm[0])
    points = _triangulate(views, np.array([f for f, _ in accepted]), np.stack([m for _, m in accepted]))
    middles = nanmedian(points, 1)
    for (f, m), p, centre in zip(accepted, points, middles):
        out[int(f)].append(_Person(int(f), m, p, centre))
    return out


def _triangulate(views: _Views, frames: np.ndarray, members: np.ndarray) -> np.ndarray:
    """(N, K, 3) the keypoints of people (frame (N,), members (N, C)) triangulated from their views."""
    c = np.arange(members.shape[1])[:, None]
    uv = views.uv[c, frames[None], np.maximum(members.T, 0)]  # (C, N, K, 2)
    weights = np.where((members.T >= 0)[..., None], views.confidence[c, frames[None], np.maximum(members.T, 0)], 0.0)
    return views.rig.triangulate_dlt(uv, weights)


def _tracks(instances: Instances2D, rig: CameraRig, config: AssociationConfig) -> tuple[_Views, list[_Tracked]]:
    """The people of every frame linked into tracks, in the order of the module docstring (step 3)."""
    views = _Views(instances, rig, config)
    per_frame = _frame_people(views)
    dt = 1.0 / instances.fps
    max_gap = max(1, int(round(config.max_gap_s * instances.fps)))
    active: list[_Tracked] = []
    done: list[_Tracked] = []
    for f, people in enumerate(per_frame):
        still = []
        for t in active:
            (still if f - t.frames[-1] <= max_gap else done).append(t)
        active = still
        if not people:
            continue
        if active:
            here = np.stack([p.centre for p in people])
            last = np.stack([t.people[-1].centre for t in active])
            gap = np.array([f - t.frames[-1] for t in active]) * dt
            reach = np.linalg.norm(last[:, None] - here[None], axis=-1)
            allowed = np.isfinite(reach) & (reach <= (config.max_speed * gap + 0.1)[:, None])
            if (allowed.sum(0) <= 1).all() and (allowed.sum(1) <= 1).all():  # no choice to make
                matched = {int(c): int(r) for r, c in zip(*np.nonzero(allowed))}
            else:
                # the cost: each keypoint's move from where the track predicts it (its last sighting
                # moved on at its last velocity), so that two people close together keep their identity
                predicted = np.stack([t.predicted(f) for t in active])  # (T, K, 3)
                points = np.stack([p.points for p in people])  # (N, K, 3)
                moves = np.linalg.norm(predicted[:, None] - points[None], axis=-1)  # (T, N, K)
                known = np.isfinite(moves)
                cost = np.where(known, moves, 0.0).sum(-1) / np.maximum(known.sum(-1), 1)
                cost = np.where(allowed & known.any(-1), cost, 1e6)
                rows, cols = linear_sum_assignment(cost)
                matched = {int(c): int(r) for r, c in zip(rows, cols) if allowed[r, c]}
        else:
            matched = {}
        for k, person in enumerate(people):
            if k in matched:
                t = active[matched[k]]
                t.frames.append(f)
                t.people.append(person)
            else:
                active.append(_Tracked([f], [person]))
    tracks = _chained(done + active, dt, config)
    if not tracks:
        return views, []
    coverage = np.array([t.coverage for t in tracks])
    look_at = _look_at_point(rig)
    distance = np.nan_to_num(np.array([np.linalg.norm(t.position - look_at) for t in tracks]), nan=np.inf)
    close = coverage >= config.coverage_tie * coverage.max()
    first = int(np.flatnonzero(close)[np.argmin(distance[close])])
    rest = sorted((i for i in range(len(tracks)) if i != first), key=lambda i: (-coverage[i], distance[i]))
    return views, [tracks[first]] + [tracks[i] for i in rest]


def _chained(tracks: list[_Tracked], dt: float, config: AssociationConfig) -> list[_Tracked]:
    """Tracks that follow one another joined: in order of their first frame, a track continues the
    chain that ends before it starts nearest its first sighting, within ``max_speed`` over the gap
    (plus 0.1 m) and at most ``MAX_LINK_M``: a person unseen by two cameras for a while is one
    person again when seen."""
    chains: list[_Tracked] = []
    for t in sorted(tracks, key=lambda t: t.frames[0]):
        best, nearest = None, np.inf
        for chain in chains:
            gap = t.frames[0] - chain.frames[-1]
            if gap <= 0:
                continue
            apart = float(np.linalg.norm(t.people[0].centre - chain.people[-1].centre))
            if apart <= min(config.max_speed * gap * dt + 0.1, MAX_LINK_M) and apart < nearest:
                best, nearest = chain, apart
        if best is None:
            chains.append(_Tracked(list(t.frames), list(t.people)))
        else:
            best.frames += t.frames
            best.people += t.people
    return chains


def _look_at_point(rig: CameraRig) -> np.ndarray:
    """(3,) the least-squares meeting point of the cameras' optical axes (m, world)."""
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for camera in rig:
        axis = camera.R_CW[2]  # the optical axis in world
        projector = np.eye(3) - np.outer(axis, axis)
        A += projector
        rhs += projector @ camera.center_W
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def _track_choice(views: _Views, tracks: list[_Tracked], track: int) -> np.ndarray:
    """(C, F) the instances of track ``track``, single views filled (step 4 of the module docstring)."""
    C, F, P = views.present.shape
    choice = np.full((C, F), ABSENT)
    chosen = tracks[track]
    held = np.zeros((C, F, P), bool)  # instances other people of the frame hold
    for t in tracks:
        if t is chosen:
            continue
        for f, person in zip(t.frames, t.people):
            cams = np.flatnonzero(person.members >= 0)
            held[cams, f, person.members[cams]] = True
    seen = np.array(chosen.frames)
    for f, person in zip(chosen.frames, chosen.people):
        choice[:, f] = person.members
    # the track's keypoints in every frame of its span: those of its nearest sighting
    span = np.arange(seen[0], seen[-1] + 1)
    nearest = np.abs(span[:, None] - seen[None]).argmin(axis=1)
    points = np.stack([chosen.people[k].points for k in nearest])  # (S, K, 3)
    share, error = views.errors(points, span)  # (C, S, P)
    lone = choice[:, span] == ABSENT
    best, _ = _joined(share, error, views.present[:, span] & ~held[:, span])
    fill = lone & (best >= 0)
    choice[:, span] = np.where(fill, best, choice[:, span])
    return choice
