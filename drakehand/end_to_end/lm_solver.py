"""Structured Levenberg-Marquardt for :class:`EndToEndProblem` (the default solver).

The same residuals as the Ceres and MathematicalProgram lowerings, solved with the structure of
the problem in mind:

- the Gauss-Newton model uses Ceres' treatment of robust losses (for Huber and Cauchy, whose
  rho'' <= 0, the residuals and Jacobians are scaled by sqrt(rho')), and the exact robust cost
  decides whether a step is accepted;
- the Hessian of a recording's trajectory variables (a coordinate vector per frame, or B-spline
  control points) is block banded (coupled by the second differences and by the spline's support);
  grouping the variables makes it block tri-diagonal, factorised by a block Cholesky recursion with
  dense LAPACK calls;
- the shared scales and offsets are solved by a Schur complement over all recordings;
- with two arms, each arm's coupling to the thorax is removed per frame by a change of variables,
  so the step factors one chain per block (the thorax, each arm), in float32, instead of one of all
  the coordinates, and preconditions conjugate gradients on the exact system (:func:`_solve_step`);
- bounds are exact: variables at a bound whose gradient points outward are held for the step, and
  steps are projected onto the box; when the projection leaves no predicted decrease, the
  variables it clipped are moved to their bounds and held, and the others solved again.

The kinematics of all frames is evaluated in one batch per linearisation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.linalg.lapack import dtrtrs

from drakehand.end_to_end import _block_cholesky, _hessian_kernel
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.shared_blocks import SharedBlocks, layout_of
from drakehand.workspace import scratch


@dataclass
class _Linearization:
    """Normal-equation pieces at the current point (H, g of 0.5 * objective) in the trajectory
    variables: per recording the banded blocks Hb[d][i] = H(v_i, v_{i+d}), d = 0..bandwidth."""

    H_bands: list  # per recording: list of (n - d, n_q, n_q), n_q coordinates per variable
    g_vars: list  # per recording (n, n_q), reprojection + smoothness
    H_vy: list  # per recording H(v, y): SharedBlocks of n variables (a block per coordinate block for
    # per-frame variables without extra terms, else one block of (n, n_q, m))
    H_yy: np.ndarray  # (m, m)
    g_y: np.ndarray  # (m,)
    coupled_y: np.ndarray  # (m,) True for the shared parameters the keypoints see (scales, the
    # observed markers' offsets); the others only have their diagonal prior
    smoothness_diagonal: list  # per recording (n, n_q): the smoothness term's part of diag(H_bands[0])
    per_frame: list  # per recording: True when the variables are the frames' coordinates
    dense_off_bands: bool = False  # the bands d >= 1 have more than their diagonal (B-splines, terms
    # across frames); per-frame coordinates alone couple frames only by the smoothness: diagonal blocks
    workspace: dict = field(default_factory=dict)  # the temporaries of making it, reused by the
    # next linearisation made in its arrays (``drakehand.workspace``)


def solve_lm(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
             offsets0: np.ndarray, *, hold_coordinates: np.ndarray | None = None,
             terms: ExtraTerms | None = None, bounds: Bounds | None = None,
             function_tolerance: float | None = None, initial_damping: float = 1e-4,
             verbose: bool = False) -> SolverOutcome:
    """Solve from q0 (per recording (F, n_coordinates)), scales0 (n_scale_groups,) and offsets0
    (n_markers, 3).

    Args:
        hold_coordinates: indices of coordinates kept at their initial values in every recording
            (e.g. the hand while the arm is placed, in a coarse-to-fine start), on top of the
            problem's own ``held`` coordinates and ``held_scales``.
        terms: more terms of the objective (e.g. a program's user costs and constraint penalties,
            ``program_solver``); per-frame variables only.
        bounds: the box of every variable instead of the problem's (limits, held coordinates and
            the config's fixed scales / offsets); equal bounds hold a variable.
        function_tolerance: instead of the config's.
        initial_damping: the first step's damping, relative to the Hessian's diagonal (a solve
            continuing from an earlier one's point starts from that one's final damping,
            ``details["damping"]``).

    ``details["per_iteration"]``: the profile, per iteration (the first entry: the start), of the
    seconds spent linearising, solving for steps and evaluating the cost, and how many times each ran.

    Returns:
        the outcome; ``q`` are the coordinates of every frame (for B-splines: the curve).
    """
    config, model = problem.config, problem.model
    tolerance = config.function_tolerance if function_tolerance is None else function_tolerance
    start = time.perf_counter()
    G, M = len(model.scale_group_names), model.n_markers
    n_q = model.n_coordinates
    if terms is None:
        blocks = _step_blocks(problem)
    else:  # the terms may couple any coordinates of a frame: one exact block
        if not all(b.is_per_frame for b in problem.bases):
            raise ValueError("extra terms need per-frame trajectory variables (trajectory 'per_frame')")
        blocks = [(np.arange(n_q), np.zeros(0, int), np.arange(G + 3 * M))]
    if bounds is None:
        box = problem.bounds()
        lo_q, hi_q = box["q"]
        V = [np.clip(basis.fit(np.clip(np.asarray(q, float), lo_q, hi_q)), lo_q, hi_q)
             for basis, q in zip(problem.bases, q0)]
        v_lo = [np.broadcast_to(lo_q, v.shape).copy() for v in V]
        v_hi = [np.broadcast_to(hi_q, v.shape).copy() for v in V]
        for r, (v, lo, hi) in enumerate(zip(V, v_lo, v_hi)):
            held = problem.held[r].copy()
            if hold_coordinates is not None and len(hold_coordinates):
                held[np.asarray(hold_coordinates)] = True
            lo[:, held] = hi[:, held] = v[:, held]
        y_lo = np.r_[box["scales"][0], box["offsets"][0]]
        y_hi = np.r_[box["scales"][1], box["offsets"][1]]
        y_free_base = problem.fitted_shared
        y = np.where(y_free_base, np.clip(np.r_[scales0, np.ravel(offsets0)], y_lo, y_hi),
                     np.r_[scales0, np.ravel(offsets0)])
    else:
        v_lo = [np.array(a, float) for a in bounds.v_lower]
        v_hi = [np.array(a, float) for a in bounds.v_upper]
        y_lo, y_hi = np.asarray(bounds.y_lower, float), np.asarray(bounds.y_upper, float)
        V = [np.clip(basis.fit(np.asarray(q, float)), lo, hi)
             for basis, q, lo, hi in zip(problem.bases, q0, v_lo, v_hi)]
        if hold_coordinates is not None and len(hold_coordinates):
            for v, lo, hi in zip(V, v_lo, v_hi):
                lo[:, hold_coordinates] = hi[:, hold_coordinates] = v[:, hold_coordinates]
        y_free_base = y_lo < y_hi
        y = np.clip(np.r_[scales0, np.ravel(offsets0)], y_lo, y_hi)

    timings = {"linearize": 0.0, "linear_solve": 0.0, "cost_evaluation": 0.0}
    # per iteration (0: the start) the seconds of each phase and how often it ran; an iteration's
    # linearisation is the one at its accepted point, for the next step
    def profile_entry() -> dict:
        return {**dict.fromkeys(timings, 0.0), **{f"{k}_calls": 0 for k in timings}}

    profile = [profile_entry()]

    def timed(key, fun, *args):
        t0 = time.perf_counter()
        out = fun(*args)
        seconds = time.perf_counter() - t0
        timings[key] += seconds
        profile[-1][key] += seconds
        profile[-1][f"{key}_calls"] += 1
        return out

    cost = timed("cost_evaluation", _objective, problem, V, y, G, terms)
    initial = cost
    history = [cost]
    damping, nu = initial_damping, 2.0
    status, message, converged = "NO_CONVERGENCE", "iteration limit reached", False
    iterations = 0
    lin = timed("linearize", _linearize, problem, V, y, G, terms)
    workspace = {}  # the step factorisation's arrays, reused from step to step
    for iterations in range(1, config.max_iterations + 1):
        profile.append(profile_entry())
        free_v = [_free(v, g, lo, hi) for v, g, lo, hi in zip(V, lin.g_vars, v_lo, v_hi)]
        free_y = y_free_base & _free(y, lin.g_y, y_lo, y_hi)
        gradient_norm = max(max(np.abs(np.where(f, g, 0)).max(initial=0) for f, g in zip(free_v, lin.g_vars)),
                            np.abs(np.where(free_y, lin.g_y, 0)).max(initial=0))
        if gradient_norm < 1e-12:
            status, message, converged = "CONVERGENCE", "gradient tolerance reached", True
            break
        first_attempt, decrement, refinements = True, None, 0
        shifted, to_bound_v, to_bound_y = lin, [np.zeros_like(v) for v in V], np.zeros_like(y)
        free_v0, free_y0 = free_v, free_y
        while True:
            dV, dy, decrease = timed("linear_solve", _solve_step, shifted, free_v, free_y, damping, blocks,
                                     workspace)
            own_model = shifted is lin  # (the solve's model decrease is then this step's, before projection)
            dV = [d + b for d, b in zip(dV, to_bound_v)]
            dy = dy + to_bound_y
            V_new = [np.clip(v + d, lo, hi) for v, d, lo, hi in zip(V, dV, v_lo, v_hi)]
            y_new = np.where(y_free_base, np.clip(y + dy, y_lo, y_hi), y)
            steps = [vn - v for vn, v in zip(V_new, V)]
            step_y = y_new - y
            projected = not (all(np.array_equal(vn, v + d) for vn, v, d in zip(V_new, V, dV))
                             and np.array_equal(y_new, np.where(y_free_base, y + dy, y)))
            newton = None
            if first_attempt and damping <= 1e-2:  # the Newton decrement test: the (nearly undamped)
                # Gauss-Newton model promises less than the tolerance for the step before projection
                newton = 2.0 * (decrease if own_model else _predicted_decrease(lin, dV, dy))
                if 0.0 <= newton < tolerance * cost:
                    decrement = newton / max(cost, 1e-300)
                    break
            # (a step the box did not clip is the one the decrement was computed for)
            predicted = 2.0 * _predicted_decrease(lin, steps, step_y) if projected or not own_model else 2.0 * decrease
            first_attempt = False
            if predicted <= 0 and refinements < 3:  # the projection spoiled the step: the variables
                # it clipped go to their bounds and are held, the others solved again for the model
                # there (g + H d_bound), at the same damping (an active-set refinement)
                clipped_v = [f & ((v + d < lo) | (v + d > hi)) for f, v, d, lo, hi in zip(free_v, V, dV, v_lo, v_hi)]
                clipped_y = free_y & y_free_base & ((y + dy < y_lo) | (y + dy > y_hi))
                if any(c.any() for c in clipped_v) or clipped_y.any():
                    to_bound_v = [b + np.where(c, s_ - b, 0.0) for b, c, s_ in zip(to_bound_v, clipped_v, steps)]
                    to_bound_y = to_bound_y + np.where(clipped_y, step_y - to_bound_y, 0.0)
                    free_v = [f & ~c for f, c in zip(free_v, clipped_v)]
                    free_y = free_y & ~clipped_y
                    Hd_v, Hd_y = _hessian_product(lin, to_bound_v, to_bound_y)
                    shifted = replace(lin, g_vars=[g + h for g, h in zip(lin.g_vars, Hd_v)], g_y=lin.g_y + Hd_y)
                    refinements += 1
                    continue
            if terms is not None:  # the terms' second-order correction of the step (its model's
                # decrease is still the one the ratio is measured against)
                corrected = terms.correct_step(V, y, V_new, y_new, lin.H_bands, free_v)
                if corrected is not None:
                    V_new = [np.clip(v, lo, hi) for v, lo, hi in zip(corrected, v_lo, v_hi)]
            new_cost = timed("cost_evaluation", _objective, problem, V_new, y_new, G, terms)
            ratio = (cost - new_cost) / predicted if predicted > 0 else -1.0
            if verbose:
                print(f"{iterations:4d} cost {cost:.8e} -> {new_cost:.8e} ratio {ratio:+.3f} "
                      f"damping {damping:.2e}")
            if ratio > 1e-3:
                relative = (cost - new_cost) / max(cost, 1e-300)
                step_size = max(max(np.abs(s).max(initial=0) for s in steps), np.abs(step_y).max(initial=0))
                V, y, cost = V_new, y_new, new_cost
                history.append(cost)
                damping *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                nu = 2.0
                break
            damping *= nu
            nu *= 2.0
            if refinements:  # a larger damping shortens the step: start again from the free set
                free_v, free_y, shifted = free_v0, free_y0, lin
                to_bound_v, to_bound_y = [np.zeros_like(v) for v in V], np.zeros_like(y)
            if damping > 1e16:
                relative, step_size = 0.0, 0.0
                break
        if decrement is not None:
            status, message, converged = "CONVERGENCE", (
                f"function tolerance reached (predicted decrease / cost = {decrement:.2e})"), True
            break
        if damping > 1e16:
            status, message, converged = "CONVERGENCE", "no further decrease possible (damping limit)", True
            break
        if relative < tolerance:
            status, message, converged = "CONVERGENCE", (
                f"function tolerance reached (|cost change| / cost = {relative:.2e})"), True
            break
        if step_size < 1e-12:
            status, message, converged = "CONVERGENCE", "parameter tolerance reached", True
            break
        shifted = None  # (lin's arrays become the next one's: the largest of the fit)
        lin = timed("linearize", _linearize, problem, V, y, G, terms, lin)
    q = [problem.coordinates(r, v) for r, v in enumerate(V)]
    return SolverOutcome("lm", q, y[:G].copy(), y[G:].reshape(M, 3).copy(), converged, status,
                         iterations, initial, cost, time.perf_counter() - start, message, history,
                         timings, {"damping": damping, "per_iteration": profile})


@dataclass(frozen=True)
class Bounds:
    """The box of the variables in the solver's layout: per recording (n, n_coordinates) lower
    and upper trajectory bounds, and (n_scale_groups + 3 n_markers,) shared bounds (scales, then
    the offsets marker by marker)."""

    v_lower: list
    v_upper: list
    y_lower: np.ndarray
    y_upper: np.ndarray


@dataclass(frozen=True)
class VariableRefs:
    """Where k variables live: recording (k,) (-1 for shared), frame (k,) (-1 for shared) and
    index (k,) (the coordinate, or the shared index: scale group, or G + 3 marker + axis)."""

    recording: np.ndarray
    frame: np.ndarray
    index: np.ndarray


@dataclass(frozen=True)
class TermModel:
    """A term's local quadratic model at its k variables: gradient (k,) and positive
    semi-definite Hessian (k, k) of its contribution to the objective."""

    at: VariableRefs
    gradient: np.ndarray
    hessian: np.ndarray


@dataclass(frozen=True)
class FrameTermModels:
    """One term's local quadratic models in B frames of a recording, its k variables laid out
    alike in each: ``at`` the refs of the first frame's (its coordinates all in that frame),
    ``frames`` (B,) the frames, gradient (B, k), positive semi-definite hessian (B, k, k)."""

    at: VariableRefs
    frames: np.ndarray
    gradient: np.ndarray
    hessian: np.ndarray


class ExtraTerms:
    """Terms added to the objective: ``cost(V, y)`` and ``linearize(V, y)`` -> [TermModel] at
    per-recording trajectory variables V and shared y (see :func:`solve_lm`)."""

    def cost(self, V: list, y: np.ndarray) -> float:
        raise NotImplementedError

    def linearize(self, V: list, y: np.ndarray) -> list:
        """[TermModel or FrameTermModels] at (V, y)."""
        raise NotImplementedError

    def correct_step(self, V: list, y: np.ndarray, V_new: list, y_new: np.ndarray, H_frames: list,
                     free: list) -> list | None:
        """A correction of the trajectory variables V_new of a step from (V, y) to (V_new,
        y_new) (e.g. back onto what the model linearised), or None; ``H_frames`` per recording
        the banded blocks of the Gauss-Newton Hessian at (V, y), ``free`` per recording (n, n_q)
        the variables the step may move."""
        return None


# -------------------------------------------------------------------------------------------------
def _step_blocks(problem: EndToEndProblem) -> list:
    """The problem's coordinate blocks with the shared parameters (indices into y: the scales,
    then the offsets of the markers its keypoints show) each block's keypoints see."""
    G = problem.model.n_scale_groups
    return [(cols, seen, np.r_[np.arange(G), (G + 3 * problem.marker_index[keys][:, None] + np.arange(3)).ravel()])
            for cols, seen, keys in problem.coordinate_blocks]


def shared_layout(problem: EndToEndProblem, r: int, terms=None) -> list:
    """The blocks [(coordinates, shared parameters)] recording r's H_vy is stored in
    (:class:`SharedBlocks`): the step's coordinate blocks with the shared parameters their keypoints
    see; one block of everything for B-spline variables or with extra terms (which may couple any)."""
    model = problem.model
    m = model.n_scale_groups + 3 * model.n_markers
    whole = terms is not None or not problem.bases[r].is_per_frame
    return layout_of(None if whole else _step_blocks(problem), model.n_coordinates, m)


def objective_gradient(problem: EndToEndProblem, V: list, y: np.ndarray, terms: ExtraTerms | None = None):
    """The objective's gradient (the problem's plus ``terms``'): per recording (n, n_coordinates)
    on the trajectory variables V, and (n_scale_groups + 3 n_markers,) on the shared y; then the
    diagonal of its Gauss-Newton Hessian in the same layout."""
    lin = _linearize(problem, V, y, problem.model.n_scale_groups, terms)
    return ([2.0 * g for g in lin.g_vars], 2.0 * lin.g_y, [2.0 * np.einsum("nii->ni", Hb[0]) for Hb in lin.H_bands],
            2.0 * np.diag(lin.H_yy))


def _objective(problem: EndToEndProblem, V, y, G, terms=None) -> float:
    cost = problem.cost(V, y[:G], y[G:].reshape(-1, 3))
    return cost if terms is None else cost + terms.cost(V, y)


def _free(v, g, lo, hi, tolerance=1e-12):
    return ~(((v <= lo + tolerance) & (g > 0)) | ((v >= hi - tolerance) & (g < 0)) | (lo >= hi))


def _second_difference_gram(n: int) -> np.ndarray:
    """The three diagonals (3, n) of D2^T D2 for the (n-2, n) second-difference matrix D2:
    row 0 the diagonal, row k the k-th off-diagonal (entry i couples i and i + k)."""
    out = np.zeros((3, n))
    c = np.array([1.0, -2.0, 1.0])
    for a in range(3):  # residual i (v_i - 2 v_{i+1} + v_{i+2}) adds c_a c_b at (i + a, i + b)
        out[0, a:n - 2 + a] += c[a] ** 2
        for b in range(a + 1, 3):
            out[b - a, a:n - 2 + a] += c[a] * c[b]
    return out


def _frame_terms(problem: EndToEndProblem, r: int, q: np.ndarray, y: np.ndarray, G: int, layout: list, out=None,
                 workspace: dict | None = None):
    """Per-frame Gauss-Newton pieces of the reprojection term: H_f (F, n_q, n_q), g_f (F, n_q),
    H_qy (:class:`SharedBlocks` of F frames in ``layout``), and the recording's contributions to
    H_yy (m, m) and g_y (m,); ``out``: (H_f, H_qy) of an earlier linearisation to write them into
    (their storage reused); ``workspace``: where the temporaries are made (``drakehand.workspace``)."""
    M, n_q = problem.model.n_markers, problem.model.n_coordinates
    m = G + 3 * M
    scales, offsets = y[:G], y[G:].reshape(M, 3)
    marker = problem.marker_index
    F = q.shape[0]
    # per keypoint, summed over cameras: w rho' J^T J (F, K, 3, 3) and w rho' J^T e (F, K, 3)
    _, AtA, b, kin = problem.normal_terms(r, q, scales, offsets, workspace)
    dq, ds, R = kin.d_coordinates, np.ascontiguousarray(kin.d_scales), np.ascontiguousarray(kin.d_offsets)
    if out is None:
        H_f, Hqy = np.zeros((F, n_q, n_q)), SharedBlocks.zeros(F, layout, m)
    else:  # (memory of the process's own already: no fresh pages to fault in and clear)
        H_f, Hqy = out
        H_f.fill(0.0)
        Hqy.fill(0.0)
    g_f = np.zeros((F, n_q))
    scale_at = Hqy.shared_columns(np.arange(G))
    start, groups = problem.keypoint_scale_groups  # (each keypoint's scale groups: the kernels visit only those)
    K = AtA.shape[1]
    if (start.shape != (K + 1,) or start[-1] != len(groups)
            or (len(groups) and not 0 <= groups.min() <= groups.max() < G)):
        raise ValueError(f"keypoint_scale_groups: {start.shape} starts and {groups.shape} groups for {K} keypoints "
                         f"and {G} scale groups")
    for (keys, cols), dq_g in zip(problem.column_groups, dq):  # each side's keypoints on the columns
        # that move them, dq_g (F, Kg, 3, ng) (None: all keypoints / all columns); into H_qy: their
        # scales and each keypoint's offset block dq^T AtA R (where the coordinate's block holds them)
        keys = np.arange(AtA.shape[1]) if keys is None else keys
        cols = np.arange(n_q) if cols is None else cols
        scales = np.unique(np.concatenate([groups[start[k]:start[k + 1]] for k in keys] + [np.zeros(0, np.intp)]))
        _add_group_normal_terms(AtA, b, keys, np.ascontiguousarray(dq_g), ds, R, cols, H_f, g_f, Hqy,
                                scale_at, Hqy.shared_columns(G + 3 * marker[keys]), scales)
    H_yy = np.zeros((m, m))
    g_y = np.zeros(m)
    H_ss, SR, RAR = np.zeros((G, G)), np.zeros((K, G, 3)), np.zeros((K, 3, 3))  # (K, G, 3): S^T A R per keypoint
    gs_y, gd_y = np.zeros(G), np.zeros((K, 3))
    _hessian_kernel.shared_normal_terms(AtA, b, ds, R, start, groups, H_ss, SR, RAR, gs_y, gd_y)
    H_yy[:G, :G] = H_ss
    g_y[:G] = gs_y
    for k, mk in enumerate(marker):
        cols = slice(G + 3 * mk, G + 3 * mk + 3)
        H_yy[:G, cols] += SR[k]
        H_yy[cols, :G] += SR[k].T
        H_yy[cols, cols] += RAR[k]
        g_y[cols] += gd_y[k]
    return H_f, g_f, Hqy, H_yy, g_y


def _add_group_normal_terms(AtA: np.ndarray, b: np.ndarray, keys: np.ndarray, J: np.ndarray, S: np.ndarray,
                            R_WB: np.ndarray, cols: np.ndarray, H: np.ndarray, g: np.ndarray, H_vy: SharedBlocks,
                            scale_at: np.ndarray, key_at: np.ndarray, scales: np.ndarray | None = None) -> None:
    """One column group's Gauss-Newton blocks per frame, added in place (compiled, J read once, no
    (F, Kg, 3, n) temporary): H[f][cols, cols] += J^T AtA J and g[f][cols] += J^T b summed over the
    group's keypoints; into H_vy the coordinates' rows with the scales, J^T AtA S, and with each
    keypoint's offsets, J^T AtA R_WB (where the coordinate's block holds them). ``scales``: the
    scale groups that move the group's keypoints, the only ones visited (default all; S must be zero
    on the others).

    Args:
        AtA: (F, K, 3, 3) w rho' J_p^T J_p per keypoint.   b: (F, K, 3) w rho' J_p^T e.
        keys: (Kg,) the group's keypoints.   J: (F, Kg, 3, n) their d p / d coordinates.
        S: (F, K, 3, G) d p / d scales.   R_WB: (F, K, 3, 3) d p / d offset.
        cols: (n,) the group's coordinates.   H: (F, n_q, n_q).   g: (F, n_q).
        H_vy: (F variables).   scale_at: (n_blocks, G) each scale's column in each block (-1: not
        held).   key_at: (n_blocks, Kg) each keypoint's first offset column in each block (-1).
    """
    F, Kg, _, n = J.shape
    K, G, n_q = AtA.shape[1], S.shape[3], H.shape[1]
    keys, cols = np.asarray(keys, np.intp), np.asarray(cols, np.intp)
    scales = np.arange(G) if scales is None else np.ascontiguousarray(scales, np.intp)
    row_start, frame_stride, block = H_vy.row_starts(cols)
    B = len(H_vy.rows)
    if (AtA.shape != (F, K, 3, 3) or b.shape != (F, K, 3) or S.shape != (F, K, 3, G) or R_WB.shape != (F, K, 3, 3)
            or keys.shape != (Kg,) or cols.shape != (n,) or H.shape != (F, n_q, n_q) or g.shape != (F, n_q)
            or (B and H_vy.rows[0].shape[0] != F) or scale_at.shape != (B, G) or key_at.shape != (B, Kg)
            or (Kg and not 0 <= keys.min() <= keys.max() < K) or (n and not 0 <= cols.min() <= cols.max() < n_q)
            or scales.ndim != 1 or (len(scales) and not 0 <= scales.min() <= scales.max() < G)
            or any(not (-1 <= a.min() and a.max() + width <= r.shape[2]) for a, width, r in
                   [(scale_at[i], 1, H_vy.rows[i]) for i in range(B) if G]
                   + [(key_at[i], 3, H_vy.rows[i]) for i in range(B) if Kg])):
        raise ValueError(f"group_normal_terms: AtA {AtA.shape}, b {b.shape}, keys {keys.shape}, J {J.shape}, "
                         f"S {S.shape}, R_WB {R_WB.shape}, cols {cols.shape}, H {H.shape}, g {g.shape}, "
                         f"scales {scales.shape}, scale_at {scale_at.shape} and key_at {key_at.shape} do not match")
    _hessian_kernel.group_normal_terms(np.ascontiguousarray(AtA, float), np.ascontiguousarray(b, float),
                                       np.ascontiguousarray(keys), np.ascontiguousarray(J, float),
                                       np.ascontiguousarray(S, float), np.ascontiguousarray(R_WB, float),
                                       np.ascontiguousarray(cols), H, g, H_vy.buffer, row_start, frame_stride,
                                       block, scales, np.ascontiguousarray(scale_at, np.intp),
                                       np.ascontiguousarray(key_at, np.intp))


def _linearize(problem: EndToEndProblem, V, y, G, terms=None, reuse: _Linearization | None = None) -> _Linearization:
    """The linearisation at (V, y); ``reuse``: an earlier one, no longer needed, whose large
    per-frame arrays (per-frame variables) are overwritten instead of allocated anew."""
    M, n_q = problem.model.n_markers, problem.model.n_coordinates
    m = G + 3 * M
    bands, g_vars, H_vy, smooth, per_frame = [], [], [], [], []
    H_yy = np.zeros((m, m))
    g_y = np.zeros(m)
    workspace = {} if reuse is None else reuse.workspace  # (one for all recordings: one's temporaries)
    for r, v in enumerate(V):
        basis = problem.bases[r]
        n, bw = basis.n_variables, basis.bandwidth
        layout = shared_layout(problem, r, terms)
        old = None
        if reuse is not None and basis.is_per_frame:
            old = reuse.H_bands[r]
            for h in old[1:]:  # (without terms across frames only their diagonals were written)
                if reuse.dense_off_bands:
                    h.fill(0.0)
                else:
                    np.einsum("nii->ni", h)[...] = 0.0
        H_f, g_f, Hqy, Hyy_r, gy_r = _frame_terms(problem, r, basis.evaluate(v), y, G, layout,
                                                  None if old is None else (old[0], reuse.H_vy[r]), workspace)
        H_yy += Hyy_r
        g_y += gy_r
        Hb = [np.zeros((max(n - d, 0), n_q, n_q)) for d in range(bw + 1)] if old is None else old
        idx, wts = basis.index, basis.weight
        per_frame.append(basis.is_per_frame)
        if per_frame[-1]:  # per frame: the identity
            Hb[0], g, Hvy = H_f, g_f, Hqy
        else:
            g = np.zeros((n, n_q))
            Hvy = SharedBlocks.zeros(n, layout, m)
            for j1 in range(idx.shape[1]):
                np.add.at(g, idx[:, j1], wts[:, j1, None] * g_f)
                np.add.at(Hvy.whole(), idx[:, j1], wts[:, j1, None, None] * Hqy.whole())
                for j2 in range(j1, idx.shape[1]):  # consecutive support: block (a, a + j2 - j1)
                    np.add.at(Hb[j2 - j1], idx[:, j1], (wts[:, j1] * wts[:, j2])[:, None, None] * H_f)
        smooth.append(np.zeros((n, n_q)))
        if n > 2:  # smoothness on the variables: D2^T W^2 D2
            w = problem.smoothness_weight_vector(r)
            P = _second_difference_gram(n)
            smooth[-1] = P[0][:, None] * w**2
            for d in range(3):
                Hb[d][:, np.arange(n_q), np.arange(n_q)] += P[d][:n - d, None] * w**2
            e = w * (v[:-2] - 2.0 * v[1:-1] + v[2:])
            g[:-2] += w * e
            g[1:-1] -= 2.0 * w * e
            g[2:] += w * e
        bands.append(Hb)
        g_vars.append(g)
        H_vy.append(Hvy)
    c = problem.config
    A, b = problem.scale_prior_rows()  # scales: A s - b; offsets: sqrt(w) d
    H_yy[:G, :G] += A.T @ A
    g_y[:G] += A.T @ (A @ y[:G] - b)
    H_yy[np.arange(G, m), np.arange(G, m)] += c.offset_prior_weight
    g_y[G:] += c.offset_prior_weight * y[G:]
    coupled_y = np.zeros(m, bool)
    coupled_y[:G] = True
    for mk in problem.marker_index:
        coupled_y[G + 3 * mk:G + 3 * mk + 3] = True
    lin = _Linearization(bands, g_vars, H_vy, H_yy, g_y, coupled_y, smooth, per_frame, not all(per_frame),
                         workspace)
    if terms is not None:
        for term in terms.linearize(V, y):
            _add_term(lin, term)
    return lin


def _add_frame_terms(lin: _Linearization, term: FrameTermModels) -> None:
    """Add the models of one term in many frames (as :func:`_add_term`, in one batch)."""
    at = term.at
    shared = at.recording < 0
    q, s = np.flatnonzero(~shared), np.flatnonzero(shared)
    ys = at.index[s]
    g, H = 0.5 * term.gradient, 0.5 * term.hessian
    frames = np.asarray(term.frames, int)
    if len(q):
        r, cols = int(at.recording[q[0]]), at.index[q]
        np.add.at(lin.g_vars[r], (frames[:, None], cols[None, :]), g[:, q])
        np.add.at(lin.H_bands[r][0], (frames[:, None, None], cols[None, :, None], cols[None, None, :]),
                  H[:, q][:, :, q])
        if len(ys):
            np.add.at(lin.H_vy[r].whole(), (frames[:, None, None], cols[None, :, None], ys[None, None, :]),
                      H[:, q][:, :, s])
    if len(ys):
        np.add.at(lin.g_y, ys, g[:, s].sum(axis=0))
        np.add.at(lin.H_yy, (ys[:, None], ys[None, :]), H[:, s][:, :, s].sum(axis=0))
        lin.coupled_y[ys] = True


def _add_term(lin: _Linearization, term: TermModel) -> None:
    """Add a term's gradient and Hessian (of the objective; the linearisation holds half of it)
    at its variables: frames' coordinates of one recording within the bandwidth, shared ones."""
    if isinstance(term, FrameTermModels):
        _add_frame_terms(lin, term)
        return
    at = term.at
    shared = at.recording < 0
    q = np.flatnonzero(~shared)
    ys = at.index[shared]
    g, H = 0.5 * term.gradient, 0.5 * term.hessian
    if len(q):
        r = int(at.recording[q[0]])
        frames, cols = at.frame[q], at.index[q]
        Hb, gv, Hvy = lin.H_bands[r], lin.g_vars[r], lin.H_vy[r]
        np.add.at(gv, (frames, cols), g[q])
        f1, f2 = np.meshgrid(frames, frames, indexing="ij")
        c1, c2 = np.meshgrid(cols, cols, indexing="ij")
        Hqq = H[np.ix_(q, q)]
        for d in range(len(Hb)):
            pick = f2 - f1 == d  # block (f, f + d) of the band; d = 0 takes both orders
            np.add.at(Hb[d], (f1[pick], c1[pick], c2[pick]), Hqq[pick])
            lin.dense_off_bands |= d > 0 and bool(pick.any())
        if len(ys):
            np.add.at(Hvy.whole(), (frames[:, None], cols[:, None], ys[None, :]), H[np.ix_(q, np.flatnonzero(shared))])
    if len(ys):
        s = np.flatnonzero(shared)
        np.add.at(lin.g_y, ys, g[s])
        np.add.at(lin.H_yy, (ys[:, None], ys[None, :]), H[np.ix_(s, s)])
        lin.coupled_y[ys] = True


def _grouped_blocks(Hb: list, free: np.ndarray, diagonal: np.ndarray, workspace: tuple | None = None,
                    diagonal_off_bands: bool = False, dtype=np.float64):
    """Block tri-diagonal form of the banded variable Hessian with groups of ``bandwidth``
    variables, ``diagonal`` (n, n_q) added to its diagonal (the damping): D (N, b, b), E (N, b, b)
    (E[k] couples group k with k - 1; each E[k] Fortran-ordered, as the factorisation reads it)
    and the padded length; padding variables are held (identity). ``workspace``: (dict, key) of
    :func:`drakehand.workspace.scratch` for D and E. ``diagonal_off_bands``: the bands d >= 1 are
    diagonal blocks (per-frame coordinates coupled only by the smoothness): only their diagonals
    are read. ``dtype``: D's and E's (float32 for a factorisation in single precision)."""
    bw = len(Hb) - 1
    n, n_q = Hb[0].shape[:2]
    size = bw
    npad = _padded_length(n, size)
    N = npad // size
    b = size * n_q
    store, key = (None, None) if workspace is None else workspace
    # (the factor's blocks L_i and C_i are made in D's and E's places)
    D = scratch(store, (key, "D"), (N, b, b), zero=True, dtype=dtype)
    E_t = scratch(store, (key, "E"), (N, b, b), zero=True, dtype=dtype)  # E_t[k] = E[k]^T
    D_blocks = D.reshape(N, size, n_q, size, n_q)  # [k, a, :, c, :]: variables k*size + a, k*size + c
    E_t_blocks = E_t.reshape(N, size, n_q, size, n_q)
    at = np.arange(n_q)

    def place(blocks, k, a, c, rows, d):  # blocks[k, a, :, c, :] = rows (only the diagonal of d >= 1 ones)
        if d and diagonal_off_bands:
            blocks[k, a, at, c, at] = np.einsum("nii->ni", rows)
        else:
            blocks[k, a, :, c, :] = rows

    for a in range(size):
        for c in range(size):
            d = c - a
            if d >= 0:  # rows k*size + a of band d (fewer than N at the end: padding stays zero)
                rows = Hb[d][a::size]
                place(D_blocks, slice(0, len(rows)), a, c, rows, d)
            else:
                rows = Hb[-d][c::size]
                place(D_blocks, slice(0, len(rows)), a, c, rows.transpose(0, 2, 1), -d)
            d = size + a - c  # E[k] row k*size + a, column (k-1)*size + c: band d at row (k-1)*size + c
            if d <= bw:
                rows = Hb[d][c::size][:N - 1]
                place(E_t_blocks, slice(1, 1 + len(rows)), c, a, rows, d)
    padded = np.zeros((npad, n_q))
    padded[:n] = diagonal
    D[:, np.arange(b), np.arange(b)] += padded.reshape(N, b)
    E = E_t.transpose(0, 2, 1)
    fr = np.zeros((npad, n_q), bool)
    fr[:n] = free
    fixed = ~fr.reshape(N, b)
    if fixed.any():  # held variables' rows and columns zeroed (usually few), a unit diagonal
        D[fixed] = 0.0
        D.transpose(0, 2, 1)[fixed] = 0.0
        D[:, np.arange(b), np.arange(b)] += fixed
        E[fixed] = 0.0
        E[1:].transpose(0, 2, 1)[fixed[:-1]] = 0.0
    return D, E, npad


def _padded_length(n: int, group: int) -> int:
    """n variables padded to whole groups of ``group`` (the grouped blocks' length)."""
    return -(-n // group) * group


def _block_cholesky_forward(D: np.ndarray, E: np.ndarray, B: np.ndarray, overwrite: bool = False,
                            single: tuple | None = None):
    """Factor the SPD block tri-diagonal T = L L^T (L block lower bi-diagonal: diagonal blocks
    L_i, sub-diagonal C_i) and forward-substitute Y = L^{-1} B (N, b, k). Returns (L, C, Y), L and C
    (N, b, b) (C_0 unused), in D's precision (double; or float32, with E and B float32 too).
    ``single``: float32 arrays (N, b, b), (N, b, b), (N, b, k) filled with a double factor's L and C
    as :func:`_block_cholesky.forward` reads them and Y (rounded block by block).

    D (N, b, b) C-ordered and E (N, b, b), each E[i] Fortran-ordered (``E.transpose(0, 2, 1)``
    C-ordered, as :func:`_grouped_blocks` makes it), are overwritten: L_i made in D_i's place, C_i
    in E_i's; B too with ``overwrite``. The recursion is level-3 BLAS throughout (C_i by trsm,
    D_i - C_i C_i^T by syrk, L_i by potrf), looped in compiled code (``_block_cholesky``)."""
    D_memory, E_memory = _column_major_blocks(D.transpose(0, 2, 1)), _column_major_blocks(E)
    L_single, C_single, Y_single = (None, None, None) if single is None else single
    failed, info = _block_cholesky.factor(D_memory, E_memory, L_single, C_single)
    if failed >= 0:
        raise np.linalg.LinAlgError(f"block {failed}: matrix not positive definite (potrf info {info})")
    L, C = D_memory.transpose(0, 2, 1), E_memory.transpose(0, 2, 1)
    return L, C, _block_forward(L, C, B, overwrite, Y_single)


def _column_major_blocks(M: np.ndarray) -> np.ndarray:
    """The C-ordered (N, b, b) array whose slices, read column-major, are the blocks M[i]: M's
    own memory when each M[i] is Fortran-ordered (no copy), else a copy."""
    return np.ascontiguousarray(M.transpose(0, 2, 1))


def _block_forward(L: np.ndarray, C: np.ndarray, B: np.ndarray, overwrite: bool = False,
                   single: np.ndarray | None = None) -> np.ndarray:
    """Y = L^{-1} B (N, b, k) for the factor of :func:`_block_cholesky_forward` (in B's place
    with ``overwrite`` when B is C-contiguous; ``single`` (N, b, k) float32 <- Y)."""
    Y = B if overwrite and B.flags.c_contiguous else np.array(B, order="C", dtype=L.dtype)
    _block_cholesky.forward(_column_major_blocks(L), _column_major_blocks(C), Y, single)
    return Y


def _block_cholesky_backward(L: np.ndarray, C: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X = L^{-T} Y (N, b, k) for the factor of :func:`_block_cholesky_forward`."""
    X = np.array(Y, order="C", dtype=float)
    _block_cholesky.backward(_column_major_blocks(L), _column_major_blocks(C), X)
    return X


def _trsolve(L: np.ndarray, B: np.ndarray, trans: int = 0) -> np.ndarray:
    x, info = dtrtrs(L, B, lower=1, trans=trans)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (trtrs info {info})")
    return x


def _solve_step(lin: _Linearization, free_v, free_y, damping, blocks, workspace: dict | None = None):
    """The damped Gauss-Newton step on the free variables, dV (per recording (n, n_q)), dy (m,),
    and the decrease -(g^T d + d^T H d / 2) the undamped model promises for it (from the solve's own
    quantities, :meth:`_StepSystem.model_decrease`: no pass over the Hessian).

    Each recording's variables are eliminated by the block Cholesky factor T = L L^T of their
    banded block, leaving the Schur complement of the shared parameters the keypoints see,
    S = H_yy - sum (L^{-1} H_vy)^T (L^{-1} H_vy) (a symmetric rank-k update); the others
    (unobserved markers' offsets) only have their diagonal prior.

    With one coordinate block (one arm) that is the step. With several (two arms: the thorax, the
    right arm, the left arm; ``blocks`` from :attr:`EndToEndProblem.coordinate_blocks`), each arm's
    keypoints couple its coordinates l to the thorax's t in every frame, so one chain of all the
    coordinates would be factored (five times the work of one arm). Instead, per frame and arm,
    l = l' - M t with M = (G_ll + damping)^{-1} G_lt from the keypoints' Gram G, which removes that
    coupling exactly; what is left between t and l' is the arm's smoothness term, whose cross
    blocks are dropped (its diagonal blocks kept: positive semi-definite). That system factors as
    one chain per block: the thorax's is small and carries every shared parameter, each arm's only
    its own side's. It preconditions conjugate gradients on the exact system, stopped by the
    Nash-Sofer test on the quadratic model (Ceres' truncated Newton rule). The chains are assembled
    and factored in float32, the precision their half-solves read (:meth:`_StepSystem.conjugate_gradients`):
    half the memory traffic of double and its copies; where float32 does not factor a block or S,
    in double with float32 copies.

    Args:
        blocks: [(columns, first-block columns its keypoints see, shared parameters (indices into
            y) its keypoints see)]; the first block sees every shared parameter.
        workspace: arrays of an earlier step of the same problem (a dict kept by the caller), whose
            storage the factorisation reuses instead of fresh memory.
    """
    try:  # (decoupled chains factored in float32, the precision the conjugate gradients read)
        system = _StepSystem(lin, free_v, free_y, damping, blocks, workspace, single_factors=True)
    except np.linalg.LinAlgError:  # (float32's rounding where a block or S is nearly singular: double)
        system = _StepSystem(lin, free_v, free_y, damping, blocks, workspace)
    if system.decoupled:
        x, damped = system.conjugate_gradients(with_decrease=True)
    else:  # P = A: the damped model's decrease at its minimiser is b^T x / 2
        x = system.preconditioned_rhs()
        damped = 0.5 * float(system.b @ x)
    dV, dy = system.unpack(x)
    return dV, dy, system.model_decrease(damped, dV, dy)


@dataclass
class _Chain:
    """One coordinate block's (transformed) trajectory in one recording, factored: T = L L^T
    (block lower bi-diagonal L_i, C_i), Y1 = L^{-1} H_vy on the shared parameters it couples to
    (``ys``, indices into the active ones), Yb = L^{-1} b_v. Without the decoupling (one chain per
    recording) Y1 is not kept (it is as large as H_vy): the solve forward-substitutes H_vy w instead."""

    L: list
    C: list
    Y1: np.ndarray | None  # (npad * len(cols), len(ys)), or None when not kept (see H_vy)
    Yb: np.ndarray  # (N, b, 1)
    cols: np.ndarray
    ys: np.ndarray
    n: int
    npad: int
    H_vy: SharedBlocks | None = None  # without Y1: the recording's H_vy and the chain's free
    free: np.ndarray | None = None  # variables (n, len(cols)), to forward-substitute H_vy w instead
    single: tuple | None = None  # (L, C) in float32 as the kernel reads them, and Y1 (the decoupled
    # chains': the conjugate gradients' half-solves read these; copies, or the float32 factor itself)


class _StepSystem:
    """The damped normal equations A x = b of a Gauss-Newton step over the free trajectory
    variables of every recording and the coupled free shared parameters, in the variables
    x' = W^{-1} x of :func:`_solve_step` (x' packed flat), with the preconditioner P (W^T A W
    without the smoothness couplings between blocks) factored block by block."""

    def __init__(self, lin: _Linearization, free_v, free_y, damping: float, blocks, workspace: dict | None = None,
                 keep_forward: bool = False, single_factors: bool = False):
        """``keep_forward``: every chain keeps Y1 = L^{-1} H_vy, and each recording's H_vy is
        released (``lin.H_vy[r] = None``) once its chains have it (memory stays that of H_vy).
        ``single_factors``: decoupled chains (split conjugate gradients) are assembled and factored
        in float32 only, the precision their half-solves read (no double factor: the conjugate
        gradients then run ``single`` only); np.linalg.LinAlgError where float32 does not factor
        a block or S."""
        self.lin, self.free_v, self.m = lin, free_v, lin.H_yy.shape[0]
        n_q = lin.g_vars[0].shape[1] if lin.g_vars else 0
        if not all(lin.per_frame):  # (B-spline variables couple across frames: one block)
            blocks = [(np.arange(n_q), np.zeros(0, int), np.arange(self.m))]
        self.decoupled = any(len(seen) for _, seen, _ in blocks)
        self.single_factors = single_factors and self.decoupled and not lin.dense_off_bands
        precision = np.float32 if self.single_factors else np.float64
        self.diagonal_y = np.diag(lin.H_yy) + damping * np.clip(np.diag(lin.H_yy), 1e-6, 1e32)
        self.active = active = np.flatnonzero(lin.coupled_y & free_y)
        self.others = np.flatnonzero(free_y & ~lin.coupled_y)
        S = self._damped_shared_block()
        self.damping_y = self.diagonal_y[active] - np.diag(lin.H_yy)[active]
        b_y = -lin.g_y[active]  # the Schur right-hand side, -g_y - sum Y1^T Yb (:attr:`b_y`)
        b_y_single, forward_b = b_y.copy(), []  # (the float32 half-solves' L~_P^{-1} b: see below)
        self.factors, self.diagonal_v, self.transforms, self.couplings, b_v = [], [], [], [], []
        decoupled = [i for i, (_, seen, _) in enumerate(blocks) if i > 0 and len(seen)]
        seen_y = [np.arange(len(active)) if i == 0 else np.flatnonzero(np.isin(active, y_seen))
                  for i, (_, _, y_seen) in enumerate(blocks)]  # (into the active ones)
        first = blocks[0][0]
        for r_index, (Hb, g, Hvy, free, smooth) in enumerate(zip(lin.H_bands, lin.g_vars, lin.H_vy, free_v,
                                                                 lin.smoothness_diagonal)):
            n = g.shape[0]
            lam = damping * np.clip(np.einsum("nii->ni", Hb[0]), 1e-6, 1e32)
            self.diagonal_v.append(lam)
            decouplings = [_decoupling(Hb[0], smooth, lam, free, *blocks[i][:2]) for i in decoupled]
            transforms = [(blocks[i][0], blocks[i][1], M) for i, (M, _) in zip(decoupled, decouplings)]
            self.transforms.append(transforms)
            self.couplings.append([])  # per decoupled block: (columns, seen, M, smoothness bands)
            b_v.append(self.transform(np.where(free, -g, 0.0), transforms, transpose=True))
            # each block's right-hand sides: -g and its rows of H_vy on the active shared
            # parameters it sees (the others are zero: a block's keypoints see only those)
            B_blocks = []
            npad = _padded_length(n, len(Hb) - 1)
            for index, ((cols, _, _), ys) in enumerate(zip(blocks, seen_y)):
                # (decoupled chains keep L^{-1} B in B's place: one per recording; else one for all)
                B = scratch(workspace, (r_index if self.decoupled else -1, index, "B"),
                             (npad, len(cols), 1 + len(ys)), dtype=precision)
                B[n:] = 0.0
                B[:n, :, 0] = b_v[-1][:, cols]
                Hvy.copy_into(B[:n, :, 1:], cols, active[ys])  # (slice copies of its blocks)
                B_blocks.append(B)
            chains = []
            for index, ((cols, _, _), ys) in enumerate(zip(blocks, seen_y)):
                B = B_blocks[index]
                H_vy_c = B[:n, :, 1:]
                if index == 0 and decoupled:  # (this block's bands are changed: copies)
                    bands = [_take2(h, cols, cols) for h in Hb]
                    for b, (cols_b, seen, M_b), (_, GtM) in zip(decoupled, transforms, decouplings):
                        at = np.searchsorted(first, seen)
                        Mt = M_b.transpose(0, 2, 1)
                        bands[0][:, at[:, None], at] -= GtM
                        smoothness = np.zeros((len(bands), n, len(cols_b)))  # [d, f]: frames f, f + d
                        for d, h in enumerate(bands):  # M^T (the arm's smoothness) M
                            s_d = smooth[:, cols_b] if d == 0 else np.einsum("nii->ni", Hb[d])[:, cols_b]
                            h[:, at[:, None], at] += (Mt[:n - d] * s_d[:, None, :]) @ M_b[d:]
                            smoothness[d, :n - d] = s_d * free[:n - d, cols_b] * free[d:, cols_b]
                        self.couplings[r_index].append((np.asarray(cols_b, np.intp), np.asarray(seen, np.intp),
                                                        M_b, smoothness))
                        # the thorax rows of H_vy: t - M^T l (compiled: a dgemm per frame)
                        _block_cholesky.subtract_transformed_rows(M_b, B_blocks[b], B, np.asarray(at, np.intp),
                                                                  np.asarray(1 + seen_y[b], np.intp))
                else:
                    bands = [_columns(_columns(h, cols), cols, axis=2) for h in Hb]
                held = ~free[:, cols]
                if held.any():  # (usually few: their rows zeroed in place)
                    H_vy_c[held] = 0.0
                own_bands = not lin.dense_off_bands and not (index == 0 and decoupled)  # (theirs: diagonal)
                D, E, npad = _grouped_blocks(bands, free[:, cols], lam[:, cols],
                                             None if workspace is None else (workspace, (r_index, index)),
                                             diagonal_off_bands=own_bands, dtype=precision)
                N, k = D.shape[0], 1 + len(ys)
                single = None
                if self.decoupled and not lin.dense_off_bands and not self.single_factors:  # (the split
                    # iterations' float32 copies of the double factor)
                    single = tuple(scratch(workspace, (r_index, index, name), shape, dtype=np.float32)
                                   for name, shape in (("L", D.shape), ("C", D.shape), ("Y", (N, D.shape[1], k))))
                L, C, Y = _block_cholesky_forward(D, E, B.reshape(N, -1, k), overwrite=True, single=single)
                Y1 = Y.reshape(npad * len(cols), k)[:, 1:]
                # (the split iterations' Y in float32: the factorisation's own, or its copy)
                Y_single = Y if self.single_factors else None if single is None else single[2]
                if Y_single is None:
                    S[np.ix_(ys, ys)] -= Y1.T @ Y1  # (numpy's syrk for a product with its transpose)
                else:  # (the split iterations' S from the float32 Y: half the memory traffic; with its
                    # column L^{-1} b_v, the same product gives the Schur right-hand side's Y1^T Yb)
                    Y_single = Y_single.reshape(npad * len(cols), k)
                    product = Y_single.T @ Y_single
                    S[np.ix_(ys, ys)] -= product[1:, 1:]
                    b_y_single[ys] -= product[1:, 0]
                    forward_b.append(Y_single[:, 0])
                if not self.decoupled:  # (the decoupled chains keep Y1 and Yb: made when asked for, b_y)
                    b_y[ys] -= Y1.T @ Y.reshape(npad * len(cols), k)[:, 0]
                if self.decoupled or keep_forward:  # (preconditioned conjugate gradients use Y1)
                    if self.single_factors:  # (the factor is float32 itself: read as the kernel reads it)
                        single = (L.transpose(0, 2, 1), C.transpose(0, 2, 1))
                    chains.append(_Chain(L, C, Y1, np.ascontiguousarray(Y[..., :1]), cols, ys, n, npad,
                                         single=None if single is None else single[:2] + (Y_single[:, 1:],)))
                else:
                    chains.append(_Chain(L, C, None, np.ascontiguousarray(Y[..., :1]), cols, ys, n, npad,
                                         Hvy, free[:, cols]))
                del B, Y, Y1
            self.factors.append(chains)
            if keep_forward:
                del Hvy
                lin.H_vy[r_index] = None
        self._S, self.S_single = None, None  # the Schur complement's factor (:attr:`S`), and the one of
        # the split iterations' float32 half-solves (from the rounded Y1)
        if len(active):
            if any(c.single is not None for chains in self.factors for c in chains):
                try:
                    self.S_single = cho_factor(S)
                except np.linalg.LinAlgError:  # (float32's rounding where S is nearly singular)
                    self.S_single = self.S
            else:
                self._S = cho_factor(S)
        self._b_y = None if self.decoupled else b_y
        # L~_P^{-1} b of the float32 half-solves, from the factorisation's own forward substitution
        # of b_v (in float32 with Y1) and its product with Y1: no further half-solve
        self.forward_b_single = None if not forward_b else (forward_b, b_y_single)
        self.b = self.pack(b_v, -lin.g_y[active])

    def _damped_shared_block(self) -> np.ndarray:
        """H_yy on the active shared parameters with the damped diagonal (a new array)."""
        S = self.lin.H_yy[np.ix_(self.active, self.active)].copy()
        S[np.diag_indices(len(self.active))] = self.diagonal_y[self.active]
        return S

    @property
    def S(self):
        """cho_factor of the Schur complement S = H_yy - sum Y1^T Y1 on the active shared parameters
        (None without any), in double precision (made on first use when the chains are float32's)."""
        if self._S is None and len(self.active):
            S = self._damped_shared_block()
            for chains in self.factors:
                for c in chains:
                    S[np.ix_(c.ys, c.ys)] -= c.Y1.T @ c.Y1
            self._S = cho_factor(S)
        return self._S

    @property
    def b_y(self) -> np.ndarray:
        """The Schur right-hand side -g_y - sum Y1^T L^{-1} b_v on the active shared parameters (the
        split conjugate gradients do not need it: made on first use for decoupled chains)."""
        if self._b_y is None:
            self._b_y = -self.lin.g_y[self.active]
            for chains in self.factors:
                for c in chains:
                    self._b_y[c.ys] -= c.Y1.T @ c.Yb.ravel()
        return self._b_y

    def shared_forward(self, c: _Chain) -> np.ndarray:
        """Y1 = L^{-1} H_vy (npad * len(cols), len(ys)) of a chain that did not keep it."""
        if c.Y1 is not None:
            return c.Y1
        B = np.zeros((c.npad, len(c.cols), len(c.ys)))
        B[:c.n] = c.H_vy.take(c.cols, self.active[c.ys]) * c.free[:, :, None]
        return _block_forward(c.L, c.C, B.reshape(len(c.L), -1, len(c.ys)), True).reshape(B.shape[0] * B.shape[1], -1)

    @staticmethod
    def transform(v: np.ndarray, transforms, transpose: bool = False) -> np.ndarray:
        """W v' (each decoupled block's l = l' - M t), or W^T v (t - M^T l) with ``transpose``."""
        out = v.copy()
        for cols, seen, M in transforms:
            if transpose:
                out[:, seen] -= np.einsum("nlt,nl->nt", M, v[:, cols])
            else:
                out[:, cols] -= np.einsum("nlt,nt->nl", M, v[:, seen])
        return out

    def pack(self, v: list, y: np.ndarray) -> np.ndarray:
        return np.concatenate([a.ravel() for a in v] + [y])

    def split(self, x: np.ndarray):
        v, at = [], 0
        for g in self.lin.g_vars:
            v.append(x[at:at + g.size].reshape(g.shape))
            at += g.size
        return v, x[at:]

    def unpack(self, x: np.ndarray):
        """(dV, dy) in the original variables."""
        v, y_active = self.split(x)
        dy = np.zeros(self.m)
        dy[self.active] = y_active
        dy[self.others] = -self.lin.g_y[self.others] / self.diagonal_y[self.others]
        return [np.where(f, self.transform(d, t), 0.0) for f, d, t in zip(self.free_v, v, self.transforms)], dy

    def _solve_reduced(self, forward: list, b_y: np.ndarray) -> np.ndarray:
        """P^{-1} r given each chain's forward substitution L^{-1} r_v (N, b, 1) and the Schur
        right-hand side b_y = r_y - sum Y1^T L^{-1} r_v."""
        return self._back_substitute(forward, cho_solve(self.S, b_y) if self.S is not None else b_y)

    def _back_substitute(self, forward: list, w: np.ndarray, single: bool = False) -> np.ndarray:
        """x' packed: the shared step w and each chain's L^{-T} (L^{-1} r_v - Y1 w) (with ``single``,
        by the float32 copies of L, C and Y1)."""
        v = []
        for chains, fw, g in zip(self.factors, forward, self.lin.g_vars):
            out = np.zeros(g.shape)
            for c, Yr in zip(chains, fw):
                if single:
                    L, C, Y1 = c.single
                    Z = Yr.astype(np.float32) - (Y1 @ w[c.ys].astype(np.float32)).reshape(Yr.shape)
                    _block_cholesky.backward(L, C, Z)
                    out[:, c.cols] = Z.reshape(c.npad, len(c.cols))[:c.n]
                    continue
                if c.Y1 is not None:
                    Z = Yr - (c.Y1 @ w[c.ys]).reshape(Yr.shape)
                else:  # L^{-1} (b - H_vy w), H_vy w forward-substituted now
                    w_full = np.zeros(self.m)
                    w_full[self.active[c.ys]] = w[c.ys]
                    Hw = np.zeros((c.npad, len(c.cols)))
                    Hw[:c.n] = c.H_vy.matvec(w_full)[:, c.cols] * c.free
                    Z = Yr - _block_forward(c.L, c.C, Hw.reshape(len(c.L), -1, 1), True)
                out[:, c.cols] = _block_cholesky_backward(c.L, c.C, Z).reshape(c.npad, len(c.cols))[:c.n]
            v.append(out)
        return self.pack(v, w)

    def model_decrease(self, damped: float, dV: list, dy: np.ndarray) -> float:
        """The undamped model's decrease -(g^T d + d^T H d / 2) for the step (dV, dy) (:meth:`unpack`'s)
        given the damped system's b^T x - x^T A x / 2 at it, ``damped``: that plus the damping's
        d^T D d / 2, plus the uncoupled shared parameters' own (their diagonal, exactly)."""
        total = damped + 0.5 * float(np.dot(self.damping_y, np.square(dy[self.active])))
        for lam, d in zip(self.diagonal_v, dV):
            total += 0.5 * float(np.vdot(lam, d * d))
        o = self.others
        if len(o):
            total -= float(self.lin.g_y[o] @ dy[o] + 0.5 * np.diag(self.lin.H_yy)[o] @ np.square(dy[o]))
        return total

    def preconditioned_rhs(self) -> np.ndarray:
        """P^{-1} b, from the right-hand side carried through the factorisation."""
        return self._solve_reduced([[c.Yb for c in chains] for chains in self.factors], self.b_y)

    def _forward_chains(self, r: np.ndarray, single: bool = False):
        """Each chain's L^{-1} r_v (N, b, 1) and the Schur right-hand side r_y - sum Y1^T L^{-1} r_v
        (with ``single``, by the float32 copies of L, C and Y1: L^{-1} r_v in float32)."""
        r_v, b_y = self.split(r)
        b_y = b_y.copy()
        forward = []
        for chains, rv in zip(self.factors, r_v):
            fw = []
            for c in chains:
                padded = np.zeros((c.npad, len(c.cols)), np.float32 if single else float)
                padded[:c.n] = rv[:, c.cols]
                if single:
                    L, C, Y1 = c.single
                    Yr = padded.reshape(len(c.L), -1, 1)
                    _block_cholesky.forward(L, C, Yr)
                else:
                    Yr, Y1 = _block_forward(c.L, c.C, padded.reshape(len(c.L), -1, 1), True), c.Y1
                b_y[c.ys] -= Y1.T @ Yr.ravel()
                fw.append(Yr)
            forward.append(fw)
        return forward, b_y

    def apply_preconditioner(self, r: np.ndarray) -> np.ndarray:
        """P^{-1} r."""
        return self._solve_reduced(*self._forward_chains(r))

    def _schur_triangular(self, v: np.ndarray, transpose: bool, single: bool = False) -> np.ndarray:
        """L_S^{-1} v, or L_S^{-T} v with ``transpose``, for S = L_S L_S^T (``single``: the factor of
        the float32 half-solves' S, where there is one)."""
        factor = self.S_single if single and self.S_single is not None else self.S
        if factor is None:
            return v
        c, lower = factor
        return solve_triangular(c, v, lower=lower, trans=int(transpose == lower), check_finite=False)

    def half_forward(self, r: np.ndarray, single: bool = False) -> np.ndarray:
        """L_P^{-1} r (P = L_P L_P^T, L_P = [[L, 0], [Y1^T, L_S]]), packed chain by chain; with
        ``single``, the chains' L^{-1} and Y1 in float32 (L_S, in double, of their S)."""
        forward, b_y = self._forward_chains(r, single)
        return np.concatenate([Yr.ravel() for fw in forward for Yr in fw]
                              + [self._schur_triangular(b_y, False, single)])

    def forward_rhs_single(self) -> np.ndarray:
        """L_P^{-1} b for the float32 half-solves (decoupled chains): the factorisation's own L^{-1} b_v
        and Y1^T L^{-1} b_v in float32, no half-solve."""
        forward_b, b_y = self.forward_b_single
        return np.concatenate(forward_b + [self._schur_triangular(b_y, False, True)])

    def half_backward(self, u: np.ndarray, single: bool = False) -> np.ndarray:
        """L_P^{-T} u (x' packed) for u packed as :meth:`half_forward` makes it (``single``: as there)."""
        forward, at = [], 0
        for chains in self.factors:
            fw = []
            for c in chains:
                size = c.npad * len(c.cols)
                fw.append(u[at:at + size].reshape(len(c.L), -1, 1))
                at += size
            forward.append(fw)
        return self._back_substitute(forward, self._schur_triangular(u[at:], True, single), single)

    def couple(self, x: np.ndarray) -> np.ndarray:
        """(W^T A W - P) x': the smoothness cross blocks between the thorax t and each decoupled
        arm l' that P leaves out, Delta(t_f, l'_g) = -M_f^T S_fg (S_fg the arm's diagonal smoothness
        block between frames f and g, |f - g| <= bandwidth)."""
        x_v, x_y = self.split(x)
        out_v = []
        for xv, couplings in zip(x_v, self.couplings):
            out = np.zeros_like(xv)
            for cols, seen, M, smoothness in couplings:  # (compiled: one pass over the frames)
                _block_cholesky.couple(np.ascontiguousarray(xv), cols, seen, M, smoothness, out)
            out_v.append(out)
        return self.pack(out_v, np.zeros_like(x_y))

    def multiply(self, x: np.ndarray) -> np.ndarray:
        """W^T A W x' (A the damped Hessian on the free variables)."""
        x_v, x_y = self.split(x)
        y_full = np.zeros(self.m)
        y_full[self.active] = x_y
        xs = [np.where(free, self.transform(xv, t), 0.0) for free, xv, t in zip(self.free_v, x_v, self.transforms)]
        Hx_v, Hx_y = _hessian_product(self.lin, xs, y_full)
        out_v = [self.transform(np.where(free, h + lam * xv, 0.0), t, transpose=True)
                 for free, h, lam, xv, t in zip(self.free_v, Hx_v, self.diagonal_v, xs, self.transforms)]
        return self.pack(out_v, Hx_y[self.active] + self.damping_y * x_y)

    def conjugate_gradients(self, eta: float = 1e-1, max_iterations: int = 50, single: bool = True,
                            with_decrease: bool = False):
        """x' from conjugate gradients preconditioned by P, from x' = 0, stopped when
        i (Q_i - Q_{i-1}) / Q_i < eta for the model decrease Q = b^T x - x^T A x / 2
        (``with_decrease``: (x', Q at x')).

        Without cross-frame terms beyond the smoothness they run split-preconditioned, on
        L_P^{-1} (W^T A W) L_P^{-T} = I + L_P^{-1} (W^T A W - P) L_P^{-T}: each iteration two
        triangular half-solves and :meth:`couple`, no product with the Hessian (the same iterates
        as the preconditioned form, which runs otherwise).

        ``single``: the half-solves read the chains' factors and Y1 in float32: the factorisation's own
        (``single_factors``) or float32 copies of the double one. They are bound by memory traffic,
        which this halves (the Schur complement S of P is made from the float32 Y1 too). The system
        solved is then W^T A W + (L~ L~^T - P), L~ the float32 factor (and S's): a perturbation of
        P of the order of float32's rounding (times the blocks' size for a float32 factorisation, its
        backward error), far below the truncation eta allows (each step is accepted by the exact cost).
        Their right-hand side L_P^{-1} b is the factorisation's own forward substitution of b, in
        Y1's precision (:meth:`forward_rhs_single`),
        and x' = L~_P^{-T} u is gathered from the iterations' own half-solves of their search
        directions: no half-solve beyond the iterations'."""
        if self.lin.dense_off_bands:
            x, Q = _conjugate_gradients(self.multiply, self.b, self.apply_preconditioner, eta, max_iterations)
            return (x, Q) if with_decrease else x
        if self.single_factors and not single:
            raise ValueError("conjugate_gradients: the step system was factored in float32 (single_factors): "
                             "its half-solves are single only")
        if single:
            b = self.forward_rhs_single()
        else:
            b = np.concatenate([c.Yb.ravel() for chains in self.factors for c in chains]
                               + [self._schur_triangular(self.b_y, False)])  # L_P^{-1} b

        def multiply(p):  # (I + L_P^{-1} Delta L_P^{-T}) p, and L_P^{-T} p
            back = self.half_backward(p, single)
            return p + self.half_forward(self.couple(back), single), back

        if single:  # x' = L_P^{-T} u gathered from the directions' half-solves (float32's rounding either way)
            x, Q = _conjugate_gradients(multiply, b, None, eta, max_iterations, mapped=True)
        else:
            u, Q = _conjugate_gradients(lambda p: multiply(p)[0], b, None, eta, max_iterations)
            x = self.half_backward(u)
        return (x, Q) if with_decrease else x


def _conjugate_gradients(multiply, b: np.ndarray, precondition, eta: float, max_iterations: int,
                         mapped: bool = False) -> tuple:
    """(Preconditioned) conjugate gradients for A x = b from x = 0 (``multiply``: x -> A x;
    ``precondition``: r -> M^{-1} r, or None), stopped by the Nash-Sofer test on the quadratic
    model Q = b^T x - x^T A x / 2 (Ceres' truncated Newton rule): i (Q_i - Q_{i-1}) / Q_i < eta.

    Returns (x, Q at x); with ``mapped``, ``multiply`` gives (A p, T p) for a linear map T and
    T x is returned instead of x (gathered from the directions' images: no further T x)."""
    x, r = np.zeros_like(b), b.copy()
    image = None
    z = r if precondition is None else precondition(r)
    p, rz, Q = z.copy(), float(r @ z), 0.0
    for i in range(1, max_iterations + 1):
        Ap = multiply(p)
        if mapped:
            Ap, Tp = Ap
        curvature = float(p @ Ap)
        if curvature <= 0 or rz <= 0:
            break
        alpha = rz / curvature
        x += alpha * p
        if mapped:
            image = alpha * Tp if image is None else image + alpha * Tp
        r -= alpha * Ap
        Q_new = 0.5 * float(b @ x + r @ x)
        stop = Q_new <= 0 or i * (Q_new - Q) / Q_new < eta
        Q = Q_new
        if stop:
            break
        z = r if precondition is None else precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    if mapped and image is None:  # (no step taken: x = 0)
        image = np.zeros_like(multiply(np.zeros_like(b))[1])
    return (image if mapped else x), Q


def _columns(a: np.ndarray, index: np.ndarray, axis: int = 1) -> np.ndarray:
    """a's entries ``index`` (sorted) along ``axis``: a view when they are consecutive, else a copy."""
    if len(index) and index[-1] - index[0] == len(index) - 1:
        return a[(slice(None),) * axis + (slice(int(index[0]), int(index[-1]) + 1),)]
    return np.take(a, index, axis=axis)


def _take2(a: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """a[:, rows][:, :, cols] for a (n, r, c) (two takes: faster than one fancy index)."""
    return np.take(np.take(a, rows, axis=1), cols, axis=2)


def _diagonal_matrices(d: np.ndarray) -> np.ndarray:
    """(n, k) -> (n, k, k) diagonal matrices."""
    out = np.zeros(d.shape + d.shape[-1:])
    out[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = d
    return out


def _decoupling(H0: np.ndarray, smooth: np.ndarray, lam: np.ndarray, free: np.ndarray, cols: np.ndarray,
                seen: np.ndarray) -> tuple:
    """M (n, |cols|, |seen|) = (G_ll + damping)^{-1} G_lt per frame, G the keypoints' Gram (the
    diagonal band H0 (n, n_q, n_q) without the smoothness diagonal), l the block's free
    coordinates, t the first-block coordinates ``seen`` (held ones: rows / columns of zeros); and
    G_lt^T M (n, |seen|, |seen|). A Cholesky solve per frame (compiled), LU where G_ll + damping is
    not numerically positive definite."""
    fl = free[:, cols]
    diagonal = np.ascontiguousarray((lam[:, cols] - smooth[:, cols]) * fl + ~fl, dtype=float)
    cols, seen = np.ascontiguousarray(cols, np.intp), np.ascontiguousarray(seen, np.intp)
    M = np.zeros((len(H0), len(cols), len(seen)))
    GtM = np.zeros((len(H0), len(seen), len(seen)))
    failed = np.zeros(len(H0), np.uint8)
    _block_cholesky.decoupling(np.ascontiguousarray(H0, float), cols, seen, diagonal,
                               np.ascontiguousarray(free, np.uint8), M, GtM, failed)
    if failed.any():
        lu = failed.astype(bool)
        ft = free[lu][:, seen]
        G_ll = _take2(H0[lu], cols, cols) * fl[lu][:, :, None] * fl[lu][:, None, :] + _diagonal_matrices(diagonal[lu])
        G_lt = _take2(H0[lu], cols, seen) * fl[lu][:, :, None] * ft[:, None, :]
        M[lu] = np.linalg.solve(G_ll, G_lt)
        GtM[lu] = G_lt.transpose(0, 2, 1) @ M[lu]
    return M, GtM


def _hessian_product(lin: _Linearization, steps, step_y):
    """H d (undamped) for trajectory steps (per recording (n, n_q)) and shared step_y (m,)."""
    out_v, out_y = [], lin.H_yy @ step_y
    for Hb, Hvy, d in zip(lin.H_bands, lin.H_vy, steps):
        out = (Hb[0] @ d[..., None])[..., 0] + Hvy.matvec(step_y)
        for k in range(1, len(Hb)):
            if lin.dense_off_bands:
                out[:-k] += (Hb[k] @ d[k:, :, None])[..., 0]
                out[k:] += (Hb[k].transpose(0, 2, 1) @ d[:-k, :, None])[..., 0]
            else:  # (diagonal blocks: the same products, element by element)
                diagonal = np.einsum("nii->ni", Hb[k])
                out[:-k] += diagonal * d[k:]
                out[k:] += diagonal * d[:-k]
        out_v.append(out)
        out_y = out_y + Hvy.rmatvec(d)
    return out_v, out_y


def _predicted_decrease(lin: _Linearization, steps, step_y) -> float:
    """-(g^T d + 0.5 d^T H d) of the undamped model for the (projected) step: per recording
    g_v.d_v + d_v^T H_vv d_v / 2 + d_v^T H_vy d_y, one pass over each H_vy, and g_y.d_y + d_y^T H_yy d_y / 2."""
    total = float(step_y @ (lin.g_y + 0.5 * (lin.H_yy @ step_y)))
    for Hb, Hvy, g, d in zip(lin.H_bands, lin.H_vy, lin.g_vars, steps):
        quadratic = (Hb[0] @ d[..., None])[..., 0]  # (the diagonal blocks' half, and H_vy d_y whole)
        quadratic *= 0.5
        quadratic += Hvy.matvec(step_y)
        total += float(np.sum(d * (g + quadratic)))
        for k in range(1, len(Hb)):  # block (f, f + k) and its transpose: d_f^T H_k d_{f+k} once
            if lin.dense_off_bands:
                total += float(np.sum(d[:-k] * (Hb[k] @ d[k:, :, None])[..., 0]))
            else:
                total += float(np.sum(np.einsum("nii->ni", Hb[k]) * d[:-k] * d[k:]))
    return -total
