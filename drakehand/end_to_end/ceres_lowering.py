"""Lowering of :class:`EndToEndProblem` to Ceres (pyceres): Levenberg-Marquardt with sparse normal
Cholesky (SuiteSparse), exact box bounds, and the robust loss per keypoint observation.

Layout: one residual block per frame (its reprojection residuals, plus its second difference for
interior frames) over the parameter blocks q_{f-1}, q_f, q_{f+1}, scales and offsets; one block for
the priors. The kinematics of all frames is evaluated in one batch per evaluation point: a first
residual block that reads every parameter block (a zero residual with a zero Jacobian, invisible to
the linear algebra because the Jacobian's sparsity is taken from its values, ``dynamic_sparsity``)
computes and caches the batch; each frame block then assembles its residuals and Jacobian from the
cache. A frame block checks that the cache was computed at its own parameter values and recomputes
its frame otherwise, so the result never depends on the evaluation order.

Ceres is an optional extra (``pip install 'drakehand[ceres]'``), a cross-check of the default
solver: this module is the only one that imports pyceres, and nothing of the package imports this
module until solver "ceres" is asked for (``fit_end_to_end``, ``drakehand fit --solver ceres``);
without pyceres, importing it raises the ValueError :data:`CERES_NOT_INSTALLED`.
"""

from __future__ import annotations

import time

import numpy as np

from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem, ReprojectionBatch

CERES_NOT_INSTALLED = "solver 'ceres': the pyceres package is not installed (pip install 'drakehand[ceres]')"

try:
    import pyceres
except ModuleNotFoundError as error:
    if error.name != "pyceres":  # pyceres is there but something it needs is not: not this message
        raise
    raise ValueError(CERES_NOT_INSTALLED) from None


class _Cache:
    """Batched reprojection results (square-root form) at the current evaluation point."""

    def __init__(self, problem: EndToEndProblem):
        self.problem = problem
        self.q: list[np.ndarray | None] = [None] * len(problem.recordings)
        self.scales = None
        self.offsets = None
        self.batches: list[ReprojectionBatch | None] = [None] * len(problem.recordings)
        self.with_jacobians = False
        self.misses = 0

    def compute(self, q_blocks, scales, offsets, with_jacobians: bool) -> None:
        self.scales = np.array(scales)
        self.offsets = np.array(offsets).reshape(-1, 3)
        self.with_jacobians = with_jacobians
        for r, blocks in enumerate(q_blocks):
            q = np.array(blocks)
            self.q[r] = q
            self.batches[r] = _SqrtBatch(self.problem.reprojection(
                r, q, self.scales, self.offsets, jacobians=with_jacobians))

    def frame(self, r: int, f: int, q_f, scales, offsets, with_jacobians: bool) -> tuple[ReprojectionBatch, int]:
        """The batch holding frame f of recording r at these values (and the row within it)."""
        cached = self.q[r]
        if (cached is not None and (self.with_jacobians or not with_jacobians)
                and np.array_equal(cached[f], q_f) and np.array_equal(self.scales, scales)
                and np.array_equal(self.offsets.ravel(), offsets)):
            return self.batches[r], f
        self.misses += 1
        batch = self.problem.reprojection(r, np.array(q_f)[None], np.array(scales),
                                          np.array(offsets).reshape(-1, 3), np.array([f]),
                                          jacobians=with_jacobians)
        return _SqrtBatch(batch), 0


class _SqrtBatch:
    """A reprojection batch in the square-root form r~ with d r~ / d p = A, with per-frame
    Jacobian assembly."""

    def __init__(self, batch: ReprojectionBatch):
        self.residuals, self.A = batch.sqrt_form()
        self.dp_dq, self.dp_ds, self.R_WB = batch.dp_dq, batch.dp_ds, batch.R_WB

    def jacobian_q(self, b: int) -> np.ndarray:
        return np.einsum("ckab,kbn->ckan", self.A[b], self.dp_dq[b])

    def jacobian_scales(self, b: int) -> np.ndarray:
        return np.einsum("ckab,kbn->ckan", self.A[b], self.dp_ds[b])

    def jacobian_offsets(self, b: int) -> np.ndarray:
        return np.einsum("ckab,kbn->ckan", self.A[b], self.R_WB[b])


class _TriggerCost(pyceres.CostFunction):
    """Reads every parameter block and fills the cache; contributes nothing to the problem."""

    def __init__(self, cache: _Cache, frames_per_recording: list[int], n_coordinates: int,
                 n_scales: int, n_offsets: int):
        super().__init__()
        self.cache = cache
        self.splits = np.cumsum(frames_per_recording)[:-1]
        self.set_num_residuals(1)
        self.set_parameter_block_sizes([n_coordinates] * int(sum(frames_per_recording))
                                       + [n_scales, n_offsets])

    def Evaluate(self, parameters, residuals, jacobians):
        q_blocks = np.split(np.asarray(parameters[:-2]), self.splits)
        self.cache.compute(q_blocks, parameters[-2], parameters[-1], jacobians is not None)
        residuals[0] = 0.0
        if jacobians is not None:
            for j in jacobians:
                if j.ctypes.data:
                    j[:] = 0.0
        return True


class _FrameCost(pyceres.CostFunction):
    """Reprojection (and smoothness) residuals of one frame."""

    def __init__(self, cache: _Cache, problem: EndToEndProblem, r: int, f: int, n_frames: int):
        super().__init__()
        self.cache, self.r, self.f = cache, r, f
        self.C, self.K = problem.n_cameras, len(problem.keypoint_names)
        self.n_reprojection = 2 * self.C * self.K
        self.smooth = 0 < f < n_frames - 1
        self.smooth_w = problem.smoothness_weight_vector()
        self.marker_index = problem.marker_index
        self.n_offsets = 3 * problem.model.n_markers
        self.n_q, self.G = problem.model.n_coordinates, problem.model.n_scale_groups
        n_res = self.n_reprojection + (self.n_q if self.smooth else 0)
        self.set_num_residuals(n_res)
        self.q_slots = [f - 1, f, f + 1] if self.smooth else [f]
        self.set_parameter_block_sizes([self.n_q] * len(self.q_slots) + [self.G, self.n_offsets])
        self.own = 1 if self.smooth else 0  # which q block is q_f
        self.n_res = n_res

    def Evaluate(self, parameters, residuals, jacobians):
        q_f = parameters[self.own]
        scales, offsets = parameters[-2], parameters[-1]
        batch, b = self.cache.frame(self.r, self.f, q_f, scales, offsets, jacobians is not None)
        R = self.n_reprojection
        residuals[:R] = batch.residuals[b].ravel()
        if self.smooth:
            residuals[R:] = self.smooth_w * (parameters[0] - 2.0 * q_f + parameters[2])
        if jacobians is None:
            return True
        n_q = len(self.q_slots)
        for k in range(n_q):
            if not jacobians[k].ctypes.data:
                continue
            J = jacobians[k].reshape(self.n_res, self.n_q)
            if k == self.own:
                J[:R] = batch.jacobian_q(b).reshape(R, self.n_q)
            else:
                J[:R] = 0.0
            if self.smooth:
                J[R:] = np.diag(self.smooth_w * (-2.0 if k == self.own else 1.0))
        if jacobians[n_q].ctypes.data:
            J = jacobians[n_q].reshape(self.n_res, self.G)
            J[:R] = batch.jacobian_scales(b).reshape(R, self.G)
            J[R:] = 0.0
        if jacobians[n_q + 1].ctypes.data:
            J = jacobians[n_q + 1].reshape(self.n_res, self.n_offsets)
            J[:] = 0.0
            block = batch.jacobian_offsets(b)  # (C, K, 2, 3)
            view = J[:R].reshape(self.C, self.K, 2, -1, 3)
            view[:, np.arange(self.K), :, self.marker_index, :] = block.transpose(1, 0, 2, 3)
        return True


class _PriorCost(pyceres.CostFunction):
    def __init__(self, problem: EndToEndProblem):
        super().__init__()
        self.problem = problem
        self.n_offsets = 3 * problem.model.n_markers
        self.G = problem.model.n_scale_groups
        self.A, _ = problem.scale_prior_rows()
        self.P = len(self.A)
        self.set_num_residuals(self.P + self.n_offsets)
        self.set_parameter_block_sizes([self.G, self.n_offsets])
        self.offset_root = problem.offset_prior_root()

    def Evaluate(self, parameters, residuals, jacobians):
        residuals[:] = self.problem.prior_residuals(parameters[0], parameters[1])
        if jacobians is not None:
            G, P, n = self.G, self.P, self.P + self.n_offsets
            if jacobians[0].ctypes.data:
                J = jacobians[0].reshape(n, G)
                J[:] = 0.0
                J[:P] = self.A
            if jacobians[1].ctypes.data:
                J = jacobians[1].reshape(n, self.n_offsets)
                J[:] = 0.0
                J[P:] = self.offset_root
        return True


def solve_with_ceres(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                     offsets0: np.ndarray, *, verbose: bool = False) -> SolverOutcome:
    """Solve from q0 (per recording (F, n_coordinates)), scales0 (n_scale_groups,) and offsets0
    (n_markers, 3)."""
    config = problem.config
    bounds = problem.bounds()
    q_blocks = [[np.array(np.clip(row, *bounds["q"]), dtype=float) for row in q] for q in q0]
    scales = np.array(np.clip(scales0, *bounds["scales"]), dtype=float)
    offsets = np.array(np.clip(np.ravel(offsets0), *bounds["offsets"]), dtype=float)
    cache = _Cache(problem)
    ceres_problem = pyceres.Problem()
    frames = [len(q) for q in q_blocks]
    all_q = [b for blocks in q_blocks for b in blocks]
    # Keep Python references to every cost function for the lifetime of the solve.
    n_q = problem.model.n_coordinates
    costs = [_TriggerCost(cache, frames, n_q, scales.size, offsets.size)]
    ceres_problem.add_residual_block(costs[0], None, all_q + [scales, offsets])
    for r, blocks in enumerate(q_blocks):
        for f in range(len(blocks)):
            cost = _FrameCost(cache, problem, r, f, len(blocks))
            costs.append(cost)
            ceres_problem.add_residual_block(cost, None, [blocks[s] for s in cost.q_slots] + [scales, offsets])
    prior = _PriorCost(problem)
    costs.append(prior)
    ceres_problem.add_residual_block(prior, None, [scales, offsets])
    lo, hi = bounds["q"]
    for block in all_q:
        for i in range(n_q):
            ceres_problem.set_parameter_lower_bound(block, i, lo[i])
            ceres_problem.set_parameter_upper_bound(block, i, hi[i])
    for array, key in ((scales, "scales"), (offsets, "offsets")):
        lo_b, hi_b = bounds[key]
        for i in range(array.size):
            ceres_problem.set_parameter_lower_bound(array, i, lo_b[i])
            ceres_problem.set_parameter_upper_bound(array, i, hi_b[i])
    manifolds = []  # kept alive with the problem
    for r, blocks in enumerate(q_blocks):
        held = np.flatnonzero(problem.held[r]).tolist()
        if held:
            for block in blocks:
                manifolds.append(pyceres.SubsetManifold(n_q, held))
                ceres_problem.set_manifold(block, manifolds[-1])
    if not config.fit_scales or problem.held_scales.all():
        ceres_problem.set_parameter_block_constant(scales)
    elif problem.held_scales.any():
        manifolds.append(pyceres.SubsetManifold(scales.size, np.flatnonzero(problem.held_scales).tolist()))
        ceres_problem.set_manifold(scales, manifolds[-1])
    if not config.fit_offsets:
        ceres_problem.set_parameter_block_constant(offsets)
    options = pyceres.SolverOptions()
    options.linear_solver_type = pyceres.LinearSolverType.SPARSE_NORMAL_CHOLESKY
    options.sparse_linear_algebra_library_type = pyceres.SparseLinearAlgebraLibraryType.SUITE_SPARSE
    options.dynamic_sparsity = True
    options.num_threads = 1
    options.max_num_iterations = config.max_iterations
    options.function_tolerance = config.function_tolerance
    options.gradient_tolerance = 1e-12
    options.parameter_tolerance = 1e-10
    options.minimizer_progress_to_stdout = verbose
    summary = pyceres.SolverSummary()
    start = time.perf_counter()
    pyceres.solve(options, ceres_problem, summary)
    seconds = time.perf_counter() - start
    termination = str(summary.termination_type).split(".")[-1]
    converged = termination == "CONVERGENCE"
    return SolverOutcome(
        solver="ceres", q=[np.array(blocks) for blocks in q_blocks], scales=scales.copy(),
        offsets=offsets.reshape(-1, 3).copy(), converged=converged, status=termination,
        iterations=int(summary.num_successful_steps + summary.num_unsuccessful_steps),
        initial_cost=2.0 * summary.initial_cost, final_cost=2.0 * summary.final_cost,
        seconds=seconds, message=summary.message, details={"cache_misses": cache.misses},
        timings={"residual_evaluation": summary.residual_evaluation_time_in_seconds,
                 "jacobian_evaluation": summary.jacobian_evaluation_time_in_seconds,
                 "linear_solver": summary.linear_solver_time_in_seconds,
                 "preprocessor": summary.preprocessor_time_in_seconds,
                 "minimizer": summary.minimizer_time_in_seconds})
