"""The result type both reconstruction methods return, so everything downstream treats them alike.

A :class:`Reconstruction` is one participant session: shared scales and marker offsets, one
:class:`RecordingFit` per recording (trajectory, per-frame diagnostics, convergence) and the
solver's :class:`SolverReport`; where the end-to-end fit refined the cameras, its
:class:`CameraFit`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from drakehand.base.options import check_choice
from drakehand.camera import CameraRig, rig_changes

# A recording's status and its severity (the meaning of each: drakehand.health).
SEVERITY = {"converged": 0, "iteration_limit_small_change": 1, "frames_flagged": 1, "implausible": 1,
            "not_converged": 2, "too_many_frames_flagged": 2, "reprojection_too_large": 2, "failed": 2}
SEVERITY_NAMES = ("ok", "warning", "failure")


def status_summary(recordings) -> str:
    """"converged", or how many recordings ended otherwise, by status."""
    counts: dict[str, int] = {}
    for r in recordings:
        if r.status != "converged":
            counts[r.status] = counts.get(r.status, 0) + 1
    if not counts:
        return "converged"
    return f"{sum(counts.values())} of {len(recordings)} recordings not converged (" + ", ".join(
        f"{n} {s}" for s, n in sorted(counts.items())) + ")"


def _frozen(array) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class SolverReport:
    """What a solver said: name, status text, iterations, final cost, wall time (s), converged."""

    solver: str
    status: str
    iterations: int
    final_cost: float
    seconds: float
    converged: bool
    message: str = ""


@dataclass(frozen=True)
class RecordingFit:
    """One recording's reconstruction.

    Attributes:
        name: recording label.
        times: (F,) s.
        coordinates: (F, n_coordinates) rad / m, NaN in frames that failed.
        coordinate_names: (n_coordinates,) labels, the model's.
        frame_ok: (F,) True where the frame is solved and trusted (see ``drakehand.health``).
        diagnostics: per-frame arrays, frames first ((F,) or (F, ...)), e.g.
            "reprojection_error_px", "n_observations", "frame_flags", "marker_error_mm",
            "iterations", "ik_converged", "person_instance" (F, C).
        status: "converged" or what happened instead (``drakehand.health``: a warning such as
            "iteration_limit_small_change" or "frames_flagged", or a failure).
        message: why, when the status is not "converged".
        held: coordinates the observed keypoints do not determine, held at their initial estimate
            (``drakehand.model.observability``): not measurements.
        warnings: one line per plausibility check the result fails (``drakehand.health``: a
            scale at its bound, a joint at a limit, frame-to-frame jumps, the other hand's
            chirality).
        coordinate_sd: (F, n_coordinates) standard deviations of the coordinates (rad / m) where
            the method estimates them (end-to-end: the Laplace approximation,
            ``drakehand.end_to_end.uncertainty``), 0 for held coordinates, NaN where not
            determined (a coordinate at a limit, a failed frame); None when not estimated.
    """

    name: str
    times: np.ndarray
    coordinates: np.ndarray
    coordinate_names: tuple[str, ...]
    frame_ok: np.ndarray
    diagnostics: Mapping[str, np.ndarray] = field(default_factory=dict)
    status: str = "converged"
    message: str = ""
    held: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    coordinate_sd: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "held", tuple(self.held))
        object.__setattr__(self, "warnings", tuple(str(w) for w in self.warnings))
        unknown = [n for n in self.held if n not in tuple(self.coordinate_names)]
        if unknown:
            raise ValueError(f"RecordingFit '{self.name}': held: {unknown} are not coordinates")
        check_choice(f"RecordingFit '{self.name}': status", self.status, SEVERITY)
        q = _frozen(self.coordinates)
        F = len(self.times)
        if q.shape != (F, len(self.coordinate_names)):
            raise ValueError(f"RecordingFit '{self.name}': coordinates: expected shape "
                             f"({F}, {len(self.coordinate_names)}), got {q.shape}")
        ok = np.array(self.frame_ok, dtype=bool)
        if ok.shape != (F,):
            raise ValueError(f"RecordingFit '{self.name}': frame_ok: expected shape ({F},), got {ok.shape}")
        ok.setflags(write=False)
        if self.coordinate_sd is not None:
            sd = _frozen(self.coordinate_sd)
            if sd.shape != q.shape:
                raise ValueError(f"RecordingFit '{self.name}': coordinate_sd: expected shape {q.shape}, got {sd.shape}")
            object.__setattr__(self, "coordinate_sd", sd)
        diagnostics = {}
        for key, value in dict(self.diagnostics).items():
            value = _frozen(value)
            if value.shape[:1] != (F,):
                raise ValueError(f"RecordingFit '{self.name}': diagnostics['{key}']: expected "
                                 f"{F} frames first, got {value.shape}")
            diagnostics[key] = value
        object.__setattr__(self, "times", _frozen(self.times))
        object.__setattr__(self, "coordinates", q)
        object.__setattr__(self, "coordinate_names", tuple(self.coordinate_names))
        object.__setattr__(self, "frame_ok", ok)
        object.__setattr__(self, "diagnostics", diagnostics)

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def converged(self) -> bool:
        """The solver met its tolerance and the result passed every health check."""
        return self.status == "converged"

    @property
    def severity(self) -> str:
        """"ok", "warning" or "failure"."""
        return SEVERITY_NAMES[SEVERITY[self.status]]

    def coordinate(self, name: str) -> np.ndarray:
        """(F,) one coordinate's trajectory."""
        return self.coordinates[:, self.coordinate_names.index(name)]


@dataclass(frozen=True)
class CameraFit:
    """The cameras as the end-to-end fit refined them (``EndToEndConfig.refine_cameras``, ``sync``).

    Attributes:
        given, refined: the calibration read and the one fitted (same camera order).
        time_offsets: recording -> (C,) frames (a camera's frame f shows the scene at recording
            frame f + d; zeros without ``sync``).
        time_offset_sd: recording -> (C,) their standard deviations given the body (frames).
        change_sd: (C, 3) standard deviations of each camera's change given the body: rotation
            (deg), centre (mm), focal length (%).
        reprojection_before_px, reprojection_after_px: (C,) each camera's median reprojection
            error of the session with the given calibration (the fit before refinement) and the
            refined one.
        moved: the cameras the refinement moved beyond ``HealthConfig.camera_change_sd`` of their
            prior standard deviations.
        rounds: refits of the body after the fit, each after a refinement of the cameras.
        moves: (C,) each camera's largest change in its prior's standard deviations.
    """

    given: CameraRig
    refined: CameraRig
    time_offsets: Mapping[str, np.ndarray]
    time_offset_sd: Mapping[str, np.ndarray]
    change_sd: np.ndarray
    reprojection_before_px: np.ndarray
    reprojection_after_px: np.ndarray
    moved: tuple[str, ...] = ()
    rounds: int = 0
    moves: np.ndarray | None = None

    @property
    def changes(self) -> np.ndarray:
        """(C, 3) each camera's change: rotation (deg), centre (mm), focal length (%)."""
        return rig_changes(self.given, self.refined)


@dataclass(frozen=True)
class Reconstruction:
    """A participant session reconstructed by one method.

    Attributes:
        method: "two_stage" or "end_to_end".
        participant: label.
        side: "right" or "left".
        scales: (6,) scale factors, in ``scale_group_names`` order.
        offsets: (n_markers, 3) marker offsets (m, body frames), in ``marker_names`` order.
        recordings: one fit per recording.
        report: the solver's report (for two-stage: a summary over frames and recordings).
        scale_sd: (6,) standard deviations of the scales, offset_sd: (n_markers, 3) of the offsets
            (m); NaN where not determined, 0 where held; None when the method does not estimate them.
        cameras: the refined cameras and time offsets, where the fit refined them (else None).
    """

    method: str
    participant: str
    side: str
    scale_group_names: tuple[str, ...]
    scales: np.ndarray
    marker_names: tuple[str, ...]
    offsets: np.ndarray
    recordings: tuple[RecordingFit, ...]
    report: SolverReport
    scale_sd: np.ndarray | None = None
    offset_sd: np.ndarray | None = None
    cameras: CameraFit | None = None

    def __post_init__(self):
        object.__setattr__(self, "scales", _frozen(self.scales))
        for name, shape in (("scale_sd", (len(self.scale_group_names),)),
                            ("offset_sd", (len(self.marker_names), 3))):
            value = getattr(self, name)
            if value is not None:
                value = _frozen(value)
                if value.shape != shape:
                    raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")
                object.__setattr__(self, name, value)
        object.__setattr__(self, "offsets", _frozen(self.offsets))
        object.__setattr__(self, "recordings", tuple(self.recordings))
        if self.scales.shape != (len(self.scale_group_names),):
            raise ValueError(f"scales: expected shape ({len(self.scale_group_names)},), got {self.scales.shape}")
        if self.offsets.shape != (len(self.marker_names), 3):
            raise ValueError(f"offsets: expected shape ({len(self.marker_names)}, 3), got {self.offsets.shape}")

    def recording(self, name: str) -> RecordingFit:
        for r in self.recordings:
            if r.name == name:
                return r
        raise ValueError(f"no recording '{name}' in this {self.method} result "
                         f"(has {[r.name for r in self.recordings]})")

    @property
    def converged(self) -> bool:
        """True when every recording converged."""
        return all(r.converged for r in self.recordings)

    @property
    def severity(self) -> str:
        """The worst of the recordings': "ok", "warning" or "failure"."""
        worst = max((SEVERITY[r.status] for r in self.recordings), default=2)
        return SEVERITY_NAMES[worst]
