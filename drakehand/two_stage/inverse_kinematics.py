"""Per-frame inverse kinematics: model markers to 3D targets, inside the joint limits.

Two solvers of the same problem,
    min_q  sum_m w_m |p_m(q) - t_m|^2   s.t.  joint limits (and the coupling A q + b),
one frame at a time:

- ``"snopt"`` / ``"ipopt"``: Drake's ``InverseKinematics`` with ``AddPositionCost`` per observed
  marker (targets are world-fixed frames whose poses are Context parameters, so one program serves
  every frame), ``with_joint_limits=True``, linear equalities for the coupled joints, warm-started
  from the previous frame;
- ``"least_squares"``: the same residuals solved by bounded Levenberg-Marquardt on all frames of a
  chunk at once (vectorised kinematics), each chunk warm-started from the previous one;
- ``"opensim"``: OpenSim's ``InverseKinematicsTool`` on the same model rendered as ``.osim``
  (:mod:`drakehand.two_stage.opensim_ik`, the ``opensim`` extra).

A frame fails when too few markers are observed, the solver reports failure, or the RMS marker
error exceeds a limit; failures are marked, never filled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal, Mapping, NamedTuple, Sequence, get_args

import numpy as np

from drakehand.base.options import check_choices
from drakehand.model import ArmHandModel
from drakehand.model.anthropometry import DIP_PIP_RATIO, dip_pip_pairs
from drakehand.model.observability import required_markers
from drakehand.two_stage import block_least_squares as bls

IKSolver = Literal["least_squares", "snopt", "ipopt", "opensim"]
SOLVERS = get_args(IKSolver)
_COST_SCALE = 1e6  # Drake costs in mm^2 (m^2 * 1e6) keep SNOPT's tolerances meaningful


@dataclass(frozen=True)
class IKConfig:
    """Attributes:
        solver: "least_squares" (fast default), "snopt" or "ipopt" (Drake InverseKinematics), or
            "opensim" (OpenSim's InverseKinematicsTool, the ``opensim`` extra).
        marker_weights: weight per marker name (default 1).
        lock_thorax_after_frames: hold the thorax pose (the model's floating base) fixed after this
            many frames (the reference study locked it to make OpenSim IK converge); None = never.
        min_markers: a frame with fewer observed markers fails.
        max_rms_error_mm: a frame whose RMS marker error exceeds this fails.
        chunk_frames: frames solved together by "least_squares" from one warm start.
        max_iterations: per frame (LM iterations or SNOPT major iterations).
        tolerance: LM function/step tolerance; SNOPT major optimality tolerance.
        continuity_weight: "least_squares" only: the weight, m^2 per rad^2, of a second pass's pull
            of every rotation towards the centred median of the first pass's solution over
            ``continuity_window`` frames (0: no second pass). The default, 1 mm^2 per (4 deg)^2,
            is felt by rotations that barely move their markers (a finger's last joint whose two
            markers nearly coincide), whose per-frame optimum the detection noise makes jump; a
            rotation that moves a marker by centimetres is left to its markers. On a paper-sized
            synthetic study (132 recordings) it leaves 21 recordings with jumps > 60 deg (52
            without) and lowers the two-stage error from 3.01 to 2.59 deg; on exact targets it moves
            a finger by up to 1.7 deg where a grasp turns (``tools/bench_jumps.py``).
        continuity_window: odd number of frames of that median.
        robust_scale_m: in that second pass, a marker whose target lies farther than this from it
            at the median pose pulls with Huber's weight (this over the distance): a target that a
            wrong view put centimetres off no longer turns the finger (0, the default: every marker
            its full weight). At 5 mm: 18 of 132 recordings of the paper-sized study with jumps
            (21 without), error 2.55 deg (2.59), no time added; not enough to be the default
            (``tools/bench_jumps.py --robust``).
        dip_pip_weight: in that second pass, the weight (m^2 per rad^2) of each finger's DIP flexion
            pulled towards 2/3 of its PIP flexion (the DIP-PIP coupling of natural flexion: Rijpkema
            & Girard, SIGGRAPH 1991; Hahn et al., Clin Biomech 1995), felt where the finger's markers
            leave the DIP open (0: off). The default, 1 mm^2 per (5.7 deg)^2: on the paper-sized
            study 15 of 132 recordings with jumps (21 without), error 2.41 deg (2.59); 4e-4 gives 11
            and 2.45 deg (``tools/bench_jumps.py --dip-pip``). Those numbers are of the synthetic
            world whose keyframes could meet (5 of its recordings' truth jumps > 60 deg); with the
            keyframes 0.2 s apart (the synthetic default since), 2 of 132 recordings have one.
    """

    solver: IKSolver = "least_squares"
    marker_weights: Mapping[str, float] = field(default_factory=dict)
    lock_thorax_after_frames: int | None = None
    min_markers: int = 8
    max_rms_error_mm: float = 25.0
    chunk_frames: int = 32
    max_iterations: int = 100
    tolerance: float = 1e-8
    continuity_weight: float = 1e-6 / np.radians(4.0) ** 2
    continuity_window: int = 9
    robust_scale_m: float = 0.0
    dip_pip_weight: float = 1e-6 / np.radians(5.7) ** 2

    def __post_init__(self):
        check_choices(self)
        if any(w < 0 for w in self.marker_weights.values()):
            raise ValueError("marker_weights: expected weights >= 0")
        if self.chunk_frames < 1:
            raise ValueError(f"chunk_frames: expected >= 1, got {self.chunk_frames}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if self.min_markers < 0:
            raise ValueError(f"min_markers: expected >= 0, got {self.min_markers}")
        if not self.max_rms_error_mm > 0:
            raise ValueError(f"max_rms_error_mm: expected > 0, got {self.max_rms_error_mm}")
        if not 0 < self.tolerance < 1:
            raise ValueError(f"tolerance: expected in (0, 1), got {self.tolerance}")
        if not (np.isfinite(self.continuity_weight) and self.continuity_weight >= 0):
            raise ValueError(f"continuity_weight: expected a finite number >= 0, got {self.continuity_weight}")
        if not (np.isfinite(self.dip_pip_weight) and self.dip_pip_weight >= 0):
            raise ValueError(f"dip_pip_weight: expected a finite number >= 0, got {self.dip_pip_weight}")
        if not (np.isfinite(self.robust_scale_m) and self.robust_scale_m >= 0):
            raise ValueError(f"robust_scale_m: expected a finite number >= 0, got {self.robust_scale_m}")
        if self.continuity_window < 1 or self.continuity_window % 2 == 0:
            raise ValueError(f"continuity_window: expected an odd number >= 1, got {self.continuity_window}")
        if self.lock_thorax_after_frames is not None and self.lock_thorax_after_frames < 0:
            raise ValueError(f"lock_thorax_after_frames: expected >= 0, got {self.lock_thorax_after_frames}")


@dataclass(frozen=True)
class IKSolution:
    """Per-frame IK results. q: (F, n_coordinates) (NaN where failed); the rest (F,).
    ``solver_success``: the solver returned a pose; ``converged``: it met its tolerance within
    ``max_iterations`` (the poses of frames that reached the limit are kept when their marker
    error passes, ``ok``); with the continuity pass, ``iterations`` counts both passes (each has
    ``max_iterations``) and ``converged`` is the second's, ``cost`` includes its pull."""

    q: np.ndarray
    ok: np.ndarray
    cost: np.ndarray
    rms_error_mm: np.ndarray
    n_markers: np.ndarray
    iterations: np.ndarray
    solver_success: np.ndarray
    seconds: float
    solver: str
    converged: np.ndarray

    @property
    def failed_fraction(self) -> float:
        return float(1.0 - self.ok.mean()) if self.ok.size else 1.0


def marker_weight_vector(model: ArmHandModel, marker_names: Sequence[str],
                         weights: Mapping[str, float]) -> np.ndarray:
    unknown = set(weights) - set(model.marker_names)
    if unknown:
        raise ValueError(f"marker_weights: unknown markers {sorted(unknown)}")
    return np.array([float(weights.get(m, 1.0)) for m in marker_names])


def solve_ik(model: ArmHandModel, targets_W: np.ndarray, marker_names: Sequence[str],
             scales: np.ndarray, offsets: np.ndarray, config: IKConfig = IKConfig(), *,
             q_start: np.ndarray | None = None, held: np.ndarray | None = None) -> IKSolution:
    """Solve IK for every frame of (F, M, 3) targets (m, NaN = missing) named ``marker_names``.

    Args:
        q_start: (n_coordinates,) initial guess for the first frame; default
            :func:`initial_pose`.
        held: (n_coordinates,) True for coordinates held at ``q_start``'s value in every frame.

    A frame fails with fewer than ``config.min_markers`` observed markers, or 80 % of the markers
    observed at all when that is fewer (``required_markers``).
    """
    return solve_ik_together(model, [targets_W], marker_names, scales, offsets, config, q_starts=[q_start],
                             held=[held])[0]


def solve_ik_together(model: ArmHandModel, targets_W: Sequence[np.ndarray], marker_names: Sequence[str],
                      scales: np.ndarray, offsets: np.ndarray, config: IKConfig = IKConfig(), *,
                      q_starts: Sequence[np.ndarray | None], held: Sequence[np.ndarray | None]) -> list[IKSolution]:
    """:func:`solve_ik` of several recordings of one participant (the same scales, offsets and
    markers): per recording its (F_r, M, 3) targets, starting pose (or None) and held coordinates
    (or None). The results are those of one recording at a time; "least_squares" solves the
    recordings' chunks together, each LM iteration's kinematics in one batch (its seconds are
    shared among the recordings by frames)."""
    marker_names = tuple(marker_names)
    weights = marker_weight_vector(model, marker_names, config.marker_weights)
    frames = [_ik_frames(model, np.asarray(t, float), marker_names, weights, config) for t in targets_W]
    starts = list(q_starts)
    missing = [r for r, q in enumerate(starts) if q is None]
    for r, q in zip(missing, initial_poses(model, [frames[r].targets[frames[r].first] for r in missing],
                                           marker_names, scales, offsets, weights)):
        starts[r] = q
    held = [np.zeros(model.n_coordinates, bool) if h is None else np.asarray(h, bool) for h in held]
    start = time.perf_counter()
    if config.solver == "least_squares":
        solved = _solve_least_squares(model, [f.targets for f in frames], marker_names, weights, scales, offsets,
                                      config, starts, [f.first for f in frames], held,
                                      [f.observed.sum(axis=1) >= f.min_markers for f in frames])
    else:
        if config.solver == "opensim":
            from drakehand.two_stage.opensim_ik import solve_opensim

            solved = [solve_opensim(model, f.targets, marker_names, weights, scales, offsets, q_start=q, held=h,
                                    lock_after=config.lock_thorax_after_frames, first=f.first,
                                    tolerance=config.tolerance)
                      for f, q, h in zip(frames, starts, held)]
        else:
            solved = [_solve_drake(model, f.targets, marker_names, weights, scales, offsets, config, q, f.first, h)
                      for f, q, h in zip(frames, starts, held)]
        solved = [(*out, out[3]) for out in solved]  # (converged: their success, their own convergence test)
    seconds = time.perf_counter() - start
    total = max(sum(len(f.targets) for f in frames), 1)
    return [_solution(model, f, marker_names, scales, offsets, config, *out, seconds * len(f.targets) / total)
            for f, out in zip(frames, solved)]


class _IKFrames(NamedTuple):
    """A recording's checked (F, M, 3) targets, (F, M) observed markers, the markers a frame needs
    and the first frame that has them."""

    targets: np.ndarray
    observed: np.ndarray
    min_markers: int
    first: int


def _ik_frames(model: ArmHandModel, targets_W: np.ndarray, marker_names: tuple, weights: np.ndarray,
               config: IKConfig) -> _IKFrames:
    if targets_W.ndim != 3 or targets_W.shape[1:] != (len(marker_names), 3):
        raise ValueError(f"targets_W: expected shape (n_frames, {len(marker_names)}, 3), got "
                         f"{targets_W.shape}")
    observed = np.isfinite(targets_W).all(axis=-1) & (weights > 0)
    min_markers = required_markers(int(observed.any(axis=0).sum()), config.min_markers)
    enough = observed.sum(axis=1) >= min_markers
    return _IKFrames(targets_W, observed, min_markers, int(np.argmax(enough)) if enough.any() else 0)


def _solution(model, frames: _IKFrames, marker_names, scales, offsets, config, q, cost, iterations, success,
              converged, seconds) -> IKSolution:
    """The IKSolution of solved frames: the marker errors, and failures marked (NaN)."""
    targets_W, observed, min_markers = frames.targets, frames.observed, frames.min_markers
    positions = model.marker_kinematics(np.nan_to_num(q), scales, offsets, markers=marker_names,
                                        with_jacobians=False).positions
    squared = np.where(observed, np.sum((positions - np.nan_to_num(targets_W)) ** 2, axis=-1), 0.0)
    n = observed.sum(axis=1)
    rms = 1e3 * np.sqrt(squared.sum(axis=1) / np.maximum(n, 1))
    ok = success & (n >= min_markers) & (rms <= config.max_rms_error_mm)
    q = np.where(ok[:, None], q, np.nan)
    return IKSolution(q, ok, cost, rms, n, iterations, success, seconds, config.solver, converged)


# -------------------------------------------------------------------------------------------------
# Initial pose
# -------------------------------------------------------------------------------------------------
_START_POSTURES_DEG = (
    {},
    dict(elv_angle=60, shoulder_elv=20, elbow_flexion=90, pro_sup=-50),
    dict(elv_angle=80, shoulder_elv=35, elbow_flexion=60, pro_sup=0),
    dict(elv_angle=70, shoulder_elv=25, elbow_flexion=120, pro_sup=60),
    dict(elv_angle=20, shoulder_elv=40, elbow_flexion=30, pro_sup=-30),
)


def initial_pose(model: ArmHandModel, targets_W: np.ndarray, marker_names: Sequence[str],
                 scales: np.ndarray, offsets: np.ndarray, weights: np.ndarray | None = None, *,
                 neutral: np.ndarray | None = None) -> np.ndarray:
    """(n_coordinates,) a starting pose for one frame of (M, 3) targets without a prior solution.

    The thorax is placed by a rigid (Kabsch) fit of the model's markers in each of a few arm
    postures to the targets, each start is refined by bounded least squares, and the best is kept.
    ``neutral``: (n_coordinates,) True for coordinates kept at their neutral value (0, or the nearest
    limit), e.g. those the targets do not determine.
    """
    return initial_poses(model, [targets_W], marker_names, scales, offsets, weights, neutral=[neutral])[0]


def initial_poses(model: ArmHandModel, targets_W: Sequence[np.ndarray], marker_names: Sequence[str],
                  scales: np.ndarray, offsets: np.ndarray, weights: np.ndarray | None = None, *,
                  neutral: Sequence[np.ndarray | None] | None = None) -> list[np.ndarray]:
    """:func:`initial_pose` of several frames' (M, 3) targets (e.g. one per recording), each with its
    ``neutral`` mask (or None); every start of every frame refined in one batch (the starts are
    independent: the same poses as one frame at a time)."""
    weights = np.ones(len(marker_names)) if weights is None else weights
    neutral = [None] * len(targets_W) if neutral is None else list(neutral)
    out = [model.neutral_coordinates() for _ in targets_W]
    postures = []  # (P, n_coordinates) the arm postures, the thorax at the origin
    for posture in _START_POSTURES_DEG:
        q = model.neutral_coordinates()
        for side in model.sides:  # one-arm names: the same posture on every arm
            for name, value in posture.items():
                q[model.coordinate_index(model.coordinate_name(side, name))] = np.radians(value)
        postures.append(np.clip(q, model.lower_limits, model.upper_limits))
    posture_points = model.marker_kinematics(np.array(postures), scales, offsets, markers=marker_names,
                                             with_jacobians=False).positions  # (P, M, 3)
    starts, lower, upper, targets, owner = [], [], [], [], []
    for i, (target, keep) in enumerate(zip(targets_W, neutral)):
        target = np.asarray(target, float)
        observed = np.isfinite(target).all(axis=1)
        if observed.sum() < 3:
            continue
        lo, hi = model.lower_limits.copy(), model.upper_limits.copy()
        if keep is not None:
            lo[keep] = hi[keep] = model.neutral_coordinates()[keep]
        for posture, model_points in zip(postures, posture_points):
            R, t = _kabsch(model_points[observed], target[observed])
            q = posture.copy()
            q[_base_index(model)] = np.r_[t, _rpy_from_matrix(R)]
            starts.append(np.clip(q, lo, hi))  # (lo, hi: inside the limits)
            lower.append(lo)
            upper.append(hi)
            targets.append(target)
            owner.append(i)
    if not starts:
        return out
    residuals = marker_residuals(model, np.array(targets), marker_names, weights, scales, offsets)
    result = bls.solve(residuals, np.array(starts), np.array(lower), np.array(upper),
                       options=bls.LMOptions(max_iterations=200))
    owner = np.array(owner)
    for i in np.unique(owner):
        rows = np.flatnonzero(owner == i)
        out[i] = result.x[rows[int(np.argmin(result.cost[rows]))]]
    return out


def _base_index(model: ArmHandModel) -> np.ndarray:
    """(6,) the floating base's coordinates: translations x, y, z, then roll, pitch, yaw."""
    return np.r_[model.base_translation_index, model.base_rotation_index]


def _kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R @ source_i + t - target_i| (the model's thorax starts at the origin,
    unrotated, so R, t is the thorax pose)."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    H = (source - cs).T @ (target - ct)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, ct - R @ cs


def _rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """Roll-pitch-yaw with R = Rz(y) Ry(p) Rx(r) (pitch in [-pi/2, pi/2])."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


# -------------------------------------------------------------------------------------------------
# Least squares (batched bounded LM)
# -------------------------------------------------------------------------------------------------
def marker_residuals(model, targets, marker_names, weights, scales, offsets):
    """Residual function for block_least_squares: sqrt(w) (p(q) - t), zero for missing markers;
    ``weights`` (M,) per marker or (F, M) per frame and marker."""
    observed = np.isfinite(targets).all(axis=-1)
    sqrt_w = np.sqrt(weights) * observed  # (F, M)
    clean_targets = np.nan_to_num(targets)

    def residuals(x, y, frames):
        kin = model.marker_kinematics(x, scales, offsets, markers=marker_names, parameter_jacobians=False)
        w = sqrt_w[frames]
        r = (kin.positions - clean_targets[frames]) * w[..., None]
        J = kin.d_coordinates  # (this call's own array: weighted in place)
        J *= w[..., None, None]
        B = x.shape[0]
        return r.reshape(B, -1), J.reshape(B, -1, model.n_coordinates), None

    return residuals


def _chunks(F: int, first: int, lock: int | None, size: int) -> list[tuple[np.ndarray, bool]]:
    """Frames in solving order, in chunks of at most ``size``: forward from the first
    well-observed frame (no chunk straddles the start of the thorax lock), then backward to frame 0.
    The flag marks the chunk that restarts from the first frame's solution (the backward pass)."""
    forward = np.arange(first, F)
    runs = [forward] if lock is None else [forward[:lock], forward[lock:]]
    out = []
    for run in runs + [np.arange(first - 1, -1, -1)]:
        if run.size:
            for k, chunk in enumerate(np.array_split(run, int(np.ceil(run.size / size)))):
                out.append((chunk, k == 0 and run[0] < first))
    return out


def _locked(chunk: np.ndarray, first: int, lock: int | None) -> bool:
    return lock is not None and (chunk[0] < first or chunk[0] - first >= lock)


def _solve_least_squares(model, targets, marker_names, weights, scales, offsets, config, q_starts, firsts,
                         held, usable) -> list:
    """Per recording (its (F_r, M, 3) targets, start, first frame, held coordinates and (F_r,) frames
    with enough markers) the (q, cost, iterations, success) of its chunks (``_chunks``), each
    warm-started from the one before; the recordings' k-th chunks are solved together in one batch
    (rows independent); and per frame whether it met the tolerance within the iterations. Then the
    continuity pass (:func:`_continuity_pass`) when ``config.continuity_weight`` > 0."""
    options = bls.LMOptions(max_iterations=config.max_iterations,
                            function_tolerance=config.tolerance, step_tolerance=config.tolerance)
    thorax = _base_index(model)
    lock = config.lock_thorax_after_frames
    plans = [_chunks(t.shape[0], first, lock, config.chunk_frames) for t, first in zip(targets, firsts)]
    out = [(np.full((t.shape[0], model.n_coordinates), np.nan), np.full(t.shape[0], np.nan),
            np.zeros(t.shape[0], int), np.zeros(t.shape[0], bool), np.zeros(t.shape[0], bool)) for t in targets]
    guess = list(q_starts)
    locked = [None] * len(targets)  # per recording: the thorax coordinates once its lock starts
    fixed = [np.broadcast_to(h, (t.shape[0], model.n_coordinates)).copy() for t, h in zip(targets, held)]
    # (per recording (F, n): the coordinates held in the frame, for the continuity pass)
    for k in range(max(map(len, plans), default=0)):
        rows = [r for r, plan in enumerate(plans) if k < len(plan)]
        x0, lower, upper = [], [], []
        for r in rows:
            chunk, restart = plans[r][k]
            guess[r] = out[r][0][firsts[r]] if restart else guess[r]
            lo = np.tile(model.lower_limits, (len(chunk), 1))
            hi = np.tile(model.upper_limits, (len(chunk), 1))
            lo[:, held[r]] = hi[:, held[r]] = q_starts[r][held[r]]
            if _locked(chunk, firsts[r], lock):
                locked[r] = guess[r][thorax].copy() if locked[r] is None else locked[r]
                lo[:, thorax] = hi[:, thorax] = locked[r]
                fixed[r][np.ix_(chunk, thorax)] = True
            x0.append(np.tile(guess[r], (len(chunk), 1)))
            lower.append(lo)
            upper.append(hi)
        residuals = marker_residuals(model, np.concatenate([targets[r][plans[r][k][0]] for r in rows]),
                                      marker_names, weights, scales, offsets)
        result = bls.solve(residuals, np.concatenate(x0), np.concatenate(lower), np.concatenate(upper),
                           options=options)
        at = 0
        for r in rows:
            chunk = plans[r][k][0]
            q, cost, iterations, success, converged = out[r]
            part = slice(at, at + len(chunk))
            q[chunk], cost[chunk] = result.x[part], result.cost[part]
            iterations[chunk], success[chunk], converged[chunk] = result.iterations[part], True, result.converged[part]
            guess[r] = result.x[part][-1]
            at += len(chunk)
    pull = continuity_pull(model, config)
    if pull is not None:
        _continuity_pass(model, targets, marker_names, weights, scales, offsets, config, options, out, fixed, usable,
                         pull)
    return [(q, 2.0 * cost, iterations, success, converged) for q, cost, iterations, success, converged in out]


CONTINUITY_BATCH = 1024  # frames of the continuity pass solved in one batch


def continuity_pull(model: ArmHandModel, config: IKConfig) -> np.ndarray | None:
    """(n_coordinates,) the continuity pass's weights (m^2 per rad^2: the rotations'), or None where
    no pass is made (another solver than "least_squares", or weight 0)."""
    if config.solver != "least_squares" or config.continuity_weight <= 0:
        return None
    return np.where(model.is_translation, 0.0, config.continuity_weight)


def _dip_pip_rows(model: ArmHandModel, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The DIP-PIP prior's rows sqrt(weight) (q_dip - DIP_PIP_RATIO q_pip), one per finger
    (``drakehand.model.anthropometry.dip_pip_pairs``), as :func:`_with_linear_rows` takes them:
    (columns (k, 2), coefficients (k, 2))."""
    dip, pip = dip_pip_pairs(model)
    root = np.sqrt(weight)
    return np.c_[dip, pip], np.tile([root, -root * DIP_PIP_RATIO], (len(dip), 1))


def _continuity_pass(model, targets, marker_names, weights, scales, offsets, config, options, out, fixed,
                     usable, pull) -> None:
    """The second pass (``IKConfig.continuity_weight``): every frame solved again from its first-pass
    pose with its rotations pulled towards their centred median over ``continuity_window`` frames of
    the first pass (of its ``usable`` frames, per recording (F,): those with enough markers), and
    the DIP-PIP prior's rows (:func:`_dip_pip_rows`); ``fixed`` (per recording (F, n)) the
    coordinates held there (at their first-pass values).
    Updates ``out`` (per recording (q, cost, iterations, success, converged)) in place: the pose,
    the cost (markers and pull), the iterations of both passes, the second's convergence; ``pull``
    (n,) :func:`continuity_pull`'s weights."""
    from drakehand.two_stage.filtering import median_filter_nan

    q1 = np.concatenate([o[0] for o in out])
    reference = np.concatenate([median_filter_nan(np.where(ok[:, None], o[0], np.nan), config.continuity_window)
                                for o, ok in zip(out, usable)])
    reference = np.where(np.isfinite(reference), reference, q1)
    all_targets = np.concatenate(targets)
    held = np.concatenate(fixed)
    lower = np.where(held, q1, model.lower_limits)
    upper = np.where(held, q1, model.upper_limits)
    if config.robust_scale_m > 0:  # Huber's weights at the distances from the reference pose
        kin = model.marker_kinematics(reference, scales, offsets, markers=marker_names, with_jacobians=False)
        distance = np.linalg.norm(kin.positions - np.nan_to_num(all_targets), axis=-1)  # (F, M)
        weights = weights[None] * np.minimum(1.0, config.robust_scale_m / np.maximum(distance, 1e-12))
    pulled = np.flatnonzero(pull > 0)  # the pull's rows sqrt(w) q at the median, the prior's at 0
    columns, coefficients = np.c_[pulled, pulled], np.c_[np.sqrt(pull[pulled]), np.zeros(len(pulled))]
    row_targets = np.sqrt(pull[pulled]) * reference[:, pulled]  # (F, k)
    if config.dip_pip_weight > 0:
        prior_columns, prior_coefficients = _dip_pip_rows(model, config.dip_pip_weight)
        columns, coefficients = np.vstack([columns, prior_columns]), np.vstack([coefficients, prior_coefficients])
        row_targets = np.hstack([row_targets, np.zeros((len(q1), len(prior_columns)))])
    residuals = _with_linear_rows(marker_residuals(model, all_targets, marker_names, weights, scales, offsets),
                                  columns, coefficients, row_targets, model.n_coordinates)
    q, cost = q1.copy(), np.zeros(len(q1))
    iterations, converged = np.zeros(len(q1), int), np.zeros(len(q1), bool)
    for start in range(0, len(q1), CONTINUITY_BATCH):
        part = slice(start, start + CONTINUITY_BATCH)
        result = bls.solve(_rows_from(residuals, start), q1[part], lower[part], upper[part], options=options)
        q[part], cost[part], iterations[part], converged[part] = (result.x, result.cost, result.iterations,
                                                                  result.converged)
    at = 0
    for q_r, cost_r, iterations_r, _, converged_r in out:
        own = slice(at, at + len(q_r))
        q_r[:], cost_r[:], converged_r[:] = q[own], cost[own], converged[own]
        iterations_r += iterations[own]
        at += len(q_r)


def _rows_from(residuals, start: int):
    """``residuals`` of all frames, called with a batch's rows (frames ``start`` + row)."""
    return lambda x, y, rows: residuals(x, y, start + np.asarray(rows))


def _with_linear_rows(markers, columns: np.ndarray, coefficients: np.ndarray, targets: np.ndarray,
                      n_coordinates: int):
    """The marker residuals with k rows appended, each c_0 q[j_0] + c_1 q[j_1] - target (``columns``
    (k, 2) the j's, ``coefficients`` (k, 2) the c's, ``targets`` (F, k)), made element by element
    (each frame's value the same whatever frames are solved with it)."""
    k = len(columns)
    c0, c1 = coefficients[:, 0], coefficients[:, 1]
    j0, j1 = columns[:, 0], columns[:, 1]
    jacobian = np.zeros((k, n_coordinates))
    np.add.at(jacobian, (np.arange(k), j0), c0)
    np.add.at(jacobian, (np.arange(k), j1), c1)

    def residuals(x, y, frames):
        r, J, shared = markers(x, y, frames)
        value = c0 * x[:, j0] + c1 * x[:, j1] - targets[frames]
        J_rows = np.broadcast_to(jacobian, (x.shape[0], k, x.shape[1]))
        return np.concatenate([r, value], axis=1), np.concatenate([J, J_rows], axis=1), shared

    return residuals


# -------------------------------------------------------------------------------------------------
# Drake InverseKinematics (SNOPT / IPOPT)
# -------------------------------------------------------------------------------------------------
class DrakeMarkerIK:
    """Drake ``InverseKinematics`` programs for marker targets, one per set of observed markers
    (built on first use), sharing one plant Context that carries the scales, offsets and targets."""

    def __init__(self, model: ArmHandModel, marker_names: Sequence[str], weights: np.ndarray,
                 scales: np.ndarray, offsets: np.ndarray, *, solver: str = "snopt",
                 max_iterations: int = 100, tolerance: float = 1e-8, held: Mapping[int, float] | None = None):
        from pydrake.solvers import IpoptSolver, SnoptSolver, SolverOptions

        self.model = model
        self.marker_index = model.marker_index(list(marker_names))
        self.weights = np.asarray(weights, float)
        self.context = model.create_context(scales=scales, offsets=offsets)
        self._solver = SnoptSolver() if solver == "snopt" else IpoptSolver()
        if not self._solver.available():
            raise ValueError(f"solver '{solver}' is not available in this Drake build")
        self._options = SolverOptions()
        if solver == "snopt":
            # Tuned on synthetic 28-marker frames (tools/bench_two_stage.py): with the variable
            # scaling below these roughly halve SNOPT's evaluations at the same optimum.
            sid = SnoptSolver().solver_id()
            self._options.SetOption(sid, "Major iterations limit", int(max_iterations) * 10)
            self._options.SetOption(sid, "Major optimality tolerance", float(max(tolerance, 1e-10) ** 0.5 / 10))
            self._options.SetOption(sid, "Major feasibility tolerance", 1e-8)
            self._options.SetOption(sid, "Linesearch tolerance", 0.5)
            self._options.SetOption(sid, "Hessian updates", 5)
        else:
            sid = IpoptSolver().solver_id()
            self._options.SetOption(sid, "max_iter", int(max_iterations) * 10)
            self._options.SetOption(sid, "tol", float(max(tolerance, 1e-10) ** 0.5))
            self._options.SetOption(sid, "print_level", 0)
        self._programs: dict = {}
        self._variable_scaling: np.ndarray | None = None
        self._coupled_rows = [j for j in range(model.plant.num_positions())
                              if not np.any(model.coordinate_position_index == j)]
        self._thorax_positions = model.coordinate_position_index[_base_index(model)]
        self._held = dict(held or {})  # coordinate index -> value, for every frame

    def _program(self, observed: np.ndarray):
        key = observed.tobytes()
        if key in self._programs:
            return self._programs[key]
        from pydrake.multibody.inverse_kinematics import InverseKinematics

        model, plant = self.model, self.model.plant
        ik = InverseKinematics(plant, self.context, with_joint_limits=True)
        for local in np.nonzero(observed)[0]:
            m = self.marker_index[local]
            ik.AddPositionCost(model.target_frames[m], np.zeros(3), model.marker_frames[m], np.zeros(3),
                               _COST_SCALE * self.weights[local] * np.eye(3))
        prog = ik.get_mutable_prog()
        q = ik.q()
        A, b = model.coupling_matrix, model.coupling_offset
        own = model.coordinate_position_index
        for row in self._coupled_rows:
            (cols,) = np.nonzero(A[row])
            # q_row - sum_i A[row, i] q_own(i) = b_row
            variables = [q[row]] + [q[own[i]] for i in cols]
            prog.AddLinearEqualityConstraint(np.r_[1.0, -A[row, cols]][None, :], [b[row]], variables)
        if self._variable_scaling is not None:
            for variable, scale in zip(q, self._variable_scaling):
                prog.SetVariableScaling(variable, float(scale))
        thorax = prog.AddBoundingBoxConstraint(
            plant.GetPositionLowerLimits()[self._thorax_positions],
            plant.GetPositionUpperLimits()[self._thorax_positions], q[self._thorax_positions])
        for index, value in self._held.items():
            prog.AddBoundingBoxConstraint(value, value, q[own[index]])
        entry = (ik, prog, thorax)
        self._programs[key] = entry
        return entry

    def set_variable_scaling(self, q_reference: np.ndarray) -> None:
        """Scale each plant position by 1/sqrt of its diagonal of J^T J (J: weighted marker
        Jacobian at ``q_reference``), so a unit step moves the markers alike in every variable;
        SNOPT's quasi-Newton needs far fewer evaluations on the scaled problem."""
        from pydrake.multibody.tree import JacobianWrtVariable

        model, plant = self.model, self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, model.plant_positions_from_coordinates(q_reference))
        world = plant.world_frame()
        diagonal = np.zeros(plant.num_positions())
        for local, m in enumerate(self.marker_index):
            J = plant.CalcJacobianTranslationalVelocity(context, JacobianWrtVariable.kQDot,
                                                        model.marker_frames[m], np.zeros(3), world, world)
            diagonal += self.weights[local] * (J**2).sum(axis=0)
        scaling = 1.0 / np.sqrt(np.maximum(diagonal, 1e-12 * diagonal.max()))
        self._variable_scaling = scaling / scaling.max()
        for ik, prog, _ in self._programs.values():
            for variable, scale in zip(ik.q(), self._variable_scaling):
                prog.SetVariableScaling(variable, float(scale))

    def solve_frame(self, targets_W: np.ndarray, observed: np.ndarray, q_guess: np.ndarray,
                    thorax_fixed: np.ndarray | None = None) -> tuple[np.ndarray, bool, float, int]:
        """One frame: (M, 3) targets, (M,) observed mask, (n_coordinates,) guess -> (q, success,
        cost (m^2), iterations)."""
        model, plant = self.model, self.model.plant
        full = np.full((model.n_markers, 3), np.nan)
        full[self.marker_index] = targets_W
        model.set_targets(self.context, full)
        ik, prog, thorax = self._program(observed)
        if thorax_fixed is not None:
            value = thorax_fixed[_base_index(model)]
            thorax.evaluator().set_bounds(value, value)
        else:
            thorax.evaluator().set_bounds(plant.GetPositionLowerLimits()[self._thorax_positions],
                                          plant.GetPositionUpperLimits()[self._thorax_positions])
        guess = model.plant_positions_from_coordinates(q_guess)
        result = self._solver.Solve(prog, guess, self._options)
        q_plant = result.GetSolution(ik.q())
        q = q_plant[model.coordinate_position_index] - model.coupling_offset[model.coordinate_position_index]
        details = result.get_solver_details()
        iterations = int(getattr(details, "iterations", 0) or 0) if details is not None else 0
        return q, bool(result.is_success()), float(result.get_optimal_cost()) / _COST_SCALE, iterations


def _solve_drake(model, targets, marker_names, weights, scales, offsets, config, q_start, first, held):
    F = targets.shape[0]
    solver = DrakeMarkerIK(model, marker_names, weights, scales, offsets, solver=config.solver,
                           max_iterations=config.max_iterations, tolerance=config.tolerance,
                           held={int(i): float(q_start[i]) for i in np.flatnonzero(held)})
    solver.set_variable_scaling(q_start)
    observed = np.isfinite(targets).all(axis=-1) & (weights > 0)
    q = np.full((F, model.n_coordinates), np.nan)
    cost = np.full(F, np.nan)
    iterations = np.zeros(F, int)
    success = np.zeros(F, bool)
    guess, locked = q_start, None
    for chunk, restart in _chunks(F, first, config.lock_thorax_after_frames, 1):
        (f,) = chunk
        guess = q[first] if restart else guess
        if observed[f].sum() == 0:
            continue
        if _locked(chunk, first, config.lock_thorax_after_frames):
            locked = guess.copy() if locked is None else locked
        q[f], success[f], cost[f], iterations[f] = solver.solve_frame(targets[f], observed[f], guess, locked)
        if success[f]:
            guess = q[f]
    return q, cost, iterations, success
