"""Uncertainty of the end-to-end fit: the Laplace approximation at the optimum.

The objective f (the problem's cost: reprojection with its robust loss, smoothness, priors) is read
as the negative log posterior N f / (2 sigma^2) of Gaussian pixel noise of variance sigma^2 per
image coordinate (confidences as precision multipliers, N observations). Its Gauss-Newton Hessian
H (of f / 2, robust-loss weights included, the one the structured LM factors) gives the
covariance sigma^2 / N H^{-1}, with sigma^2 estimated from the fit: the data term's
sum w rho(|e|^2) over 2 N - p degrees of freedom (p free parameters).

The priors enter with the precision they claim, not the objective's weights: those are per
observation (the objective is a mean over keypoints), so read as information they would grow with
the data (on 60 frames the offset prior alone would claim about 1 mm), and the intervals of what
only the priors decide (the distal gauge, scales the keypoints barely see) missed the truth. So the
Hessian is that of the objective with the offset prior at the inverse of the offsets' spread
(``ParticipantPriors.offset_sd_m``, ``tip_across_sd_m`` across a fingertip's axis), the scale
prior at 1 / ``scale_sd``^2 and each ratio prior at 1 / its sd^2 (``EndToEndConfig.priors``), in
the units of the posterior; the estimate stays the fit's.

That estimate is a penalised one: the objective's priors, stronger than the declared ones, pull it
towards the prior mean, and the pull is part of its error. So the shared parameters' covariance
is the error's, averaged over participants drawn from the declared prior,
    C = S_o^{-1} (S_d + P_o P_d^{-1} P_o) S_o^{-1},   S_o = S_d + P_o
(S_d the data's Schur complement, P_o the objective's prior, P_d the declared one; C is the
posterior (S_d + P_d)^{-1} when P_o = P_d). On 24 synthetic participants (60 frames, pixel noise
only) the scales' 95 % intervals held the truth 83 % of the time without the pull's term (the
largest scales missed) and 95 % with it; the angles' 89-96 % per joint group and 95-99 %.

H is block-banded in the frames with a dense border of shared parameters (scales, offsets). The
covariance is computed in that structure: the frames are eliminated by the block Cholesky factor
of their banded part T = L L^T, leaving the Schur complement S of the shared parameters
(cov(shared) = C above); the frames' diagonal blocks are the diagonal blocks of T^{-1} (selected
inversion: Takahashi's backward recursion on L, never the dense inverse) plus W C W^T with
W = T^{-1} H_vy, and their covariance with the shared parameters -W C. The work is that of one
Gauss-Newton step plus a backward sweep over the frames.

Variables held by the problem (equal bounds, fixed scales or offsets) have standard deviation 0;
variables at a bound of their box have NaN (the Laplace approximation does not hold there), and
the others' are those of the Hessian with them free (not conditioned on the bound).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg import block_diag, cho_solve

from drakehand.end_to_end.block_tridiagonal import backward_in_chunks, selected_inverse_diagonal
from drakehand.end_to_end.linearization import linearize
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.shared_blocks import paired_runs
from drakehand.end_to_end.step_system import StepSystem
from drakehand.model.anthropometry import ratio_prior_rows
from drakehand.model.keypoint_placement import offset_covariances
from drakehand.nan_median import nanmedian

SHARE_CHUNK = 512  # frames of the cross-covariances whose explained shares are made at a time


@dataclass
class EndToEndUncertainty:
    """Covariance of an end-to-end fit.

    Attributes:
        coordinate_covariance: per recording (F, n_coordinates, n_coordinates), rad^2 (m^2 for
            translations), each frame's block (marginal over everything else).
        shared_covariance: (n_scale_groups + 3 n_markers,)^2 covariance of the scales and the
            offsets (row-major per marker), the order of ``np.r_[scales, offsets.ravel()]``.
        coordinate_shared_covariance: per recording (F, n_coordinates, n_scale_groups +
            3 n_markers), each frame's coordinates against the shared parameters.
        shared_posterior_covariance: the same parameters' posterior covariance (S_d + P_d)^{-1}:
            what the keypoints and the declared priors know, without the objective's pull.
        residual_variance_px2: sigma^2, the estimated pixel noise variance per image coordinate.
        degrees_of_freedom: 2 N - p.
        seconds: wall time of the computation.
        regularised: 0, or the relative damping added to a Hessian singular to working precision
            (its open directions then get a huge variance rather than an infinite one).
    """

    coordinate_covariance: list
    shared_covariance: np.ndarray
    coordinate_shared_covariance: list
    residual_variance_px2: float
    degrees_of_freedom: int
    seconds: float
    n_scale_groups: int
    shared_posterior_covariance: np.ndarray
    regularised: float = 0.0

    @property
    def coordinate_sd(self) -> list:
        """Per recording (F, n_coordinates) standard deviations (rad, or m for translations)."""
        return [np.sqrt(np.einsum("fii->fi", c)) for c in self.coordinate_covariance]

    @property
    def scale_sd(self) -> np.ndarray:
        """(n_scale_groups,) standard deviations of the scales."""
        return np.sqrt(np.diag(self.shared_covariance)[:self.n_scale_groups])

    @property
    def offset_sd(self) -> np.ndarray:
        """(n_markers, 3) standard deviations of the marker offsets (m)."""
        return np.sqrt(np.diag(self.shared_covariance)[self.n_scale_groups:]).reshape(-1, 3)


def laplace_covariance(problem: EndToEndProblem, outcome: SolverOutcome) -> EndToEndUncertainty:
    """The Laplace covariance at ``outcome``'s solution of ``problem`` (per-frame trajectories)."""
    start = time.perf_counter()
    if not all(b.is_per_frame for b in problem.bases):
        raise ValueError("uncertainty: the Laplace covariance needs per-frame trajectory variables "
                         "(trajectory 'per_frame')")
    model = problem.model
    G, M, n_q = model.n_scale_groups, model.n_markers, model.n_coordinates
    m = G + 3 * M
    V = [np.asarray(q, float) for q in outcome.q]
    y = np.r_[outcome.scales, np.ravel(outcome.offsets)]
    box = problem.bounds()
    lo_q, hi_q = box["q"]
    y_lo = np.r_[box["scales"][0], box["offsets"][0]]
    y_hi = np.r_[box["scales"][1], box["offsets"][1]]
    tol = 1e-9
    held_y = ~problem.fitted_shared
    at_bound_y = ~held_y & ((y <= y_lo + tol) | (y >= y_hi - tol))
    free_y = ~held_y  # a variable at a bound of its box stays free in the Hessian: held there, it
    # would close the directions it shares with others (the distal gauge, when a DIP angle
    # reaches its limit in some frames) and shrink their intervals to what the bound decides
    free_v, at_bound_v = [], []
    for r, v in enumerate(V):
        held = np.broadcast_to(problem.held[r], v.shape)
        at = ~held & ((v <= lo_q + tol) | (v >= hi_q - tol))
        free_v.append(~held)
        at_bound_v.append(at)
    # sigma^2 from the data term: sum w rho(|e|^2) = N * (reprojection cost)
    data = sum(problem.reprojection(r, v, outcome.scales, outcome.offsets, jacobians=False).cost()
               for r, v in enumerate(V))
    p = int(sum(f.sum() for f in free_v) + free_y.sum())
    dof = 2 * problem.n_observations - p
    if dof <= 0:
        raise ValueError(f"uncertainty: {p} free parameters for {problem.n_observations} keypoint "
                         "observations: the fit has no residual degrees of freedom")
    sigma2 = problem.n_observations * data / dof
    factor = sigma2 / problem.n_observations  # cov = sigma^2 / N H^{-1}

    # the priors at the precision they claim, in H's units (H = factor x the posterior's), in place of
    # the objective's per-observation weights (the Gauss-Newton Hessian of its prior residuals)
    A, _ = problem.scale_prior_rows()
    objective_prior = np.zeros((m, m))
    objective_prior[:G, :G] = A.T @ A
    objective_prior[G:, G:] = problem.offset_prior_matrix
    declared = factor * declared_prior_precision(problem)
    one_block = [(np.arange(n_q), np.zeros(0, int), np.arange(m))]

    def factored(damping: float) -> StepSystem:
        # (the factorisation keeps L^{-1} H_vy in place of H_vy: the linearisation is used up)
        lin = linearize(problem, V, y, G)
        lin.H_yy += declared - objective_prior
        system = StepSystem(lin, free_v, free_y, damping, one_block, keep_forward=True)
        lin.H_bands.clear()  # (factored: freed before the covariances are made)
        return system

    regularised = 0.0
    try:
        system = factored(0.0)
    except np.linalg.LinAlgError:  # H singular to working precision: directions the data and the
        # priors leave open get the variance of a tiny relative damping, huge (and flagged) not infinite
        regularised = 1e-9
        system = factored(regularised)
    active = system.active
    S_inv = _shared_error_covariance(system, declared[np.ix_(active, active)], objective_prior[np.ix_(active, active)])
    posterior = np.zeros((m, m))
    if system.S is not None:
        posterior[np.ix_(active, active)] = cho_solve(system.S, np.eye(len(active)))
    posterior[system.others, system.others] = 1.0 / system.diagonal_y[system.others]
    posterior *= factor

    shared = np.zeros((m, m))
    shared[np.ix_(active, active)] = S_inv
    others = system.others
    shared[others, others] = 1.0 / system.diagonal_y[others]
    shared *= factor
    nan_y = np.flatnonzero(at_bound_y)
    shared[nan_y, :] = shared[:, nan_y] = np.nan

    covariances, cross = [], []
    for chains, free, at in zip(system.factors, free_v, at_bound_v):
        c = chains[0]
        N, b = len(c.L), c.L[0].shape[0]
        Z = selected_inverse_diagonal(c.L, c.C)  # (N, b, b) diagonal blocks of T^{-1}
        per_frame = b // n_q
        blocks = np.stack([Z[:, a * n_q:(a + 1) * n_q, a * n_q:(a + 1) * n_q] for a in range(per_frame)], axis=1)
        blocks = blocks.reshape(N * per_frame, n_q, n_q)[:c.n]
        del Z
        vy = np.zeros((c.n, n_q, m))
        if len(active):
            runs = paired_runs(active, np.arange(len(active)))
            # W = T^{-1} H_vy a chunk of frames at a time (never whole: as large as H_vy); vy = W S^{-1}
            # on the active parameters' columns, a matrix product into each run of them
            for lo, hi, W in backward_in_chunks(c.L, c.C, system.shared_forward(c).reshape(N, b, -1)):
                frames = slice(lo * per_frame, min(hi * per_frame, c.n))
                if frames.stop <= frames.start:  # (padding blocks only)
                    continue
                W = W.reshape(-1, n_q, len(active))[:frames.stop - frames.start]
                W_rows, vy_rows = W.reshape(-1, len(active)), vy[frames].reshape(-1, m)
                for to, source in runs:
                    np.matmul(W_rows, S_inv[:, source], out=vy_rows[:, to])
                for to, source in runs:  # the shared parameters' share of each frame's block: W S^{-1} W^T
                    blocks[frames] += vy[frames, :, to] @ W[:, :, source].transpose(0, 2, 1)
            vy *= -factor
            vy *= free[:, :, None]
        del c
        chains.clear()  # (this recording's factors and L^{-1} H_vy freed: memory stays that of one fit)
        blocks *= free[:, :, None] & free[:, None, :]
        blocks *= factor
        rows, cols = np.nonzero(at)
        blocks[rows, cols, :] = np.nan
        blocks[rows, :, cols] = np.nan
        vy[rows, cols, :] = np.nan
        vy[:, :, nan_y] = np.nan
        covariances.append(blocks)
        cross.append(vy)
    posterior[nan_y, :] = posterior[:, nan_y] = np.nan
    return EndToEndUncertainty(covariances, shared, cross, float(sigma2), int(dof), time.perf_counter() - start, G,
                               posterior, regularised)


def _shared_error_covariance(system: StepSystem, declared: np.ndarray, objective: np.ndarray) -> np.ndarray:
    """(a, a) covariance of the active shared parameters' error, in H's units: a penalised
    estimate's, averaged over participants drawn from the declared prior,
        C = S_o^{-1} (S_d + P_o P_d^{-1} P_o) S_o^{-1},   S_o = S_d + P_o,
    with S_d the data's Schur complement (frames eliminated), P_o the objective's prior and P_d the
    declared one (``declared``, ``objective``: (a, a)). The objective's prior pulls the estimate
    towards the prior mean harder than the declared spread allows; the pull is part of the error.
    When P_o = P_d, C is the posterior covariance (S_d + P_d)^{-1}."""
    if system.S is None:
        return np.zeros((0, 0))
    c, lower = system.S
    L = np.tril(c) if lower else np.triu(c).T
    S_declared = L @ L.T  # S_d + P_d (+ the damping of a singular Hessian)
    S_objective = S_declared - declared + objective
    middle = S_declared - declared + objective @ np.linalg.pinv(declared, hermitian=True) @ objective
    X = np.linalg.solve(S_objective, middle)
    C = np.linalg.solve(S_objective, X.T)
    return 0.5 * (C + C.T)


def declared_prior_precision(problem: EndToEndProblem) -> np.ndarray:
    """(n_scale_groups + 3 n_markers,)^2 the precision the problem's priors claim, for the
    priors its objective has: the offsets the inverse of their spread (``offset_sd_m`` per
    component, ``tip_across_sd_m`` across a fingertip's axis:
    ``drakehand.model.keypoint_placement``), the scales 1 / ``scale_sd``^2 plus each ratio
    prior's rows by its own standard deviation (``EndToEndConfig.priors``)."""
    model, c = problem.model, problem.config
    G = model.n_scale_groups
    m = G + 3 * model.n_markers
    precision = np.zeros((m, m))
    if c.scale_prior_weight_px2:
        precision[:G, :G] += np.eye(G) / c.priors.scale_sd**2
    if c.ratio_prior_weight and c.priors.ratio_sd:
        ratio_A, _ = ratio_prior_rows(model, c.priors.ratio_sd)
        precision[:G, :G] += ratio_A.T @ ratio_A
    if c.offset_prior_weight_px2_per_m2:
        blocks = np.linalg.inv(offset_covariances(model.table, c.priors.offset_sd_m, c.priors.tip_across_sd_m))
        precision[G:, G:] = block_diag(*blocks)
    return precision


def strong_correlations(uncertainty: EndToEndUncertainty, coordinate_names, scale_group_names, marker_names,
                        *, threshold: float = 0.9) -> list[str]:
    """The parameters the fit cannot tell apart, by name, strongest first:

    - pairs of shared parameters whose correlation is at least ``threshold`` in magnitude
      ("scale[hand] vs offset[wrist][2]: +0.93");
    - coordinates whose uncertainty the shared parameters explain: the squared multiple
      correlation R^2 = c^T C_yy^{-1} c / var(q) of the coordinate with all shared parameters (c
      their covariance), median over the frames, at least ``threshold``^2, with the three shared
      parameters that explain most of it ("dip2_flex vs offset[index_tip][1], offset[index_pip][1],
      offset[index_dip][1]: R^2 0.97"): the distal gauge between a DIP angle and the offsets of the
      markers around it.
    """
    names = [f"scale[{g}]" for g in scale_group_names] + [f"offset[{m}][{i}]" for m in marker_names for i in range(3)]
    found = []
    C = uncertainty.shared_covariance
    sd = np.sqrt(np.diag(C))
    known = np.isfinite(sd) & (sd > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = C / np.outer(sd, sd)
    rows, cols = np.triu_indices(len(names), 1)
    with np.errstate(invalid="ignore"):
        pairs = np.flatnonzero(known[rows] & known[cols] & (np.abs(R[rows, cols]) >= threshold))
    for i, j in zip(rows[pairs], cols[pairs]):
        found.append((abs(R[i, j]), f"{names[i]} vs {names[j]}: {R[i, j]:+.2f}"))
    if not known.any():  # (every shared parameter held: none explains a coordinate)
        return [text for _, text in sorted(found, key=lambda t: -t[0])]
    P = np.linalg.pinv(C[np.ix_(known, known)], hermitian=True)
    shared_names = [n for n, k in zip(names, known) if k]
    def shares(vy: np.ndarray, lo: int, hi: int, coordinates=slice(None)) -> np.ndarray:
        """Frames lo..hi: each shared parameter's share of the explained variance of ``coordinates``
        (hi - lo, n, k), c P c for c = cov(q, y) (a chunk at a time: never an (F, n_q, k) temporary)."""
        c = np.nan_to_num(vy[lo:hi, coordinates][:, :, known], copy=False)  # (the gather's own copy)
        part = (c.reshape(-1, len(P)) @ P).reshape(c.shape)  # (one matrix product)
        part *= c
        return part

    for blocks, vy in zip(uncertainty.coordinate_covariance, uncertainty.coordinate_shared_covariance):
        F = len(vy)
        chunks = [(lo, min(F, lo + SHARE_CHUNK)) for lo in range(0, F, SHARE_CHUNK)]
        explained = np.empty(vy.shape[:2])
        for lo, hi in chunks:
            explained[lo:hi] = shares(vy, lo, hi).sum(axis=2)
        var = np.einsum("fii->fi", blocks)
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)  # held coordinates: 0 / 0 in every frame
            r2 = nanmedian(np.where(var > 0, explained / var, np.nan), axis=0)  # (n_q,)
            strong = np.flatnonzero(np.nan_to_num(r2) >= threshold**2)
            # (the shares' medians only of the coordinates named: a sort of (F, n_strong, k), not (F, n_q, k))
            named = np.empty((F, len(strong), len(P)))
            for lo, hi in chunks:
                named[lo:hi] = np.where((var[lo:hi, strong] > 0)[..., None], shares(vy, lo, hi, strong), np.nan)
            share = nanmedian(named, axis=0)
        for i, share_i in zip(strong, share):
            top = np.argsort(-share_i)[:3]
            found.append((np.sqrt(r2[i]), f"{coordinate_names[i]} vs " + ", ".join(shared_names[j] for j in top)
                          + f": R^2 {r2[i]:.2f}"))
    return [text for _, text in sorted(found, key=lambda t: -t[0])]


def prior_dominated_directions(uncertainty: EndToEndUncertainty, problem: EndToEndProblem, *,
                               threshold: float = 0.5, components: int = 3) -> list[tuple[float, str]]:
    """The directions of the scales and the observed markers' offsets the keypoints leave to the
    priors, by name, most prior-dominated first: the generalised eigenvectors v of the
    posterior covariance C (``shared_posterior_covariance``) against the priors' covariance P
    (C v = lambda P v) with lambda >= ``threshold``,
    lambda the fraction of the prior's variance left after the data (1: the keypoints say
    nothing about it). Each is named by its largest components in units of the prior's standard
    deviation: (0.99, "offset[index_tip][1] +0.97, offset[index_dip][1] -0.21").

    The priors are those the standard deviations use (:func:`declared_prior_precision`).
    """
    model = problem.model
    G = model.n_scale_groups
    names = [f"scale[{g}]" for g in model.scale_group_names] + [
        f"offset[{m}][{i}]" for m in model.marker_names for i in range(3)]
    precision = declared_prior_precision(problem)
    C = uncertainty.shared_posterior_covariance
    observed = np.zeros(len(names), bool)
    observed[:G] = True
    observed[(G + 3 * np.asarray(problem.marker_index)[:, None] + np.arange(3)).ravel()] = True
    keep = observed & problem.fitted_shared & np.isfinite(np.diag(C)) & (np.diag(C) > 0)
    keep &= np.diag(precision) > 0
    keep = np.flatnonzero(keep)
    if not len(keep):
        return []
    L = np.linalg.cholesky(precision[np.ix_(keep, keep)])
    fraction, U = np.linalg.eigh(L.T @ C[np.ix_(keep, keep)] @ L)
    prior_sd = np.sqrt(np.diag(np.linalg.inv(precision[np.ix_(keep, keep)])))
    found = []
    for k in np.argsort(-fraction):
        if fraction[k] < threshold:
            break
        v = np.linalg.solve(L.T, U[:, k]) / prior_sd  # the direction in units of the prior's sd
        v /= np.abs(v).max()
        top = np.argsort(-np.abs(v))[:components]
        found.append((float(fraction[k]), ", ".join(f"{names[keep[j]]} {v[j]:+.2f}" for j in top
                                                    if abs(v[j]) >= 0.1)))
    return found
