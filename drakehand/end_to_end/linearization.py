"""The Gauss-Newton model of an :class:`EndToEndProblem` at a point (the linearisation the
structured LM of :mod:`~drakehand.end_to_end.lm_solver` steps from, and the uncertainty's Hessian).

In the trajectory variables V (per recording (n, n_coordinates): a coordinate vector per frame, or
B-spline control points) and the shared y (n_scale_groups + 3 n_markers: the scales, then the
offsets marker by marker), H and g are those of half the objective:

- per recording the banded blocks H(v_i, v_{i+d}), d = 0..bandwidth (the smoothness's second
  differences and the spline's support), the gradient, and H(v, y) in :class:`SharedBlocks`;
- H(y, y) and g(y) over all recordings, with the scale and offset priors;
- terms added by a caller (:class:`ExtraTerms`: a program's costs and constraint penalties) as
  their local quadratic models (:class:`TermModel`, :class:`FrameTermModels`).

The reprojection term's per-frame blocks are written by one compiled pass per column group
(``_hessian_kernel``); the kinematics of all frames is evaluated in one batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drakehand.end_to_end import _hessian_kernel
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.shared_blocks import SharedBlocks, layout_of

FRAME_CHUNK = 256  # frames linearised at a time: bounded temporaries; each frame's sums as in one batch


@dataclass
class Linearization:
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


def step_blocks(problem: EndToEndProblem) -> list:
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
    return layout_of(None if whole else step_blocks(problem), model.n_coordinates, m)

def objective_gradient(problem: EndToEndProblem, V: list, y: np.ndarray, terms: ExtraTerms | None = None):
    """The objective's gradient (the problem's plus ``terms``'): per recording (n, n_coordinates)
    on the trajectory variables V, and (n_scale_groups + 3 n_markers,) on the shared y; then the
    diagonal of its Gauss-Newton Hessian in the same layout."""
    lin = linearize(problem, V, y, problem.model.n_scale_groups, terms)
    return ([2.0 * g for g in lin.g_vars], 2.0 * lin.g_y, [2.0 * np.einsum("nii->ni", Hb[0]) for Hb in lin.H_bands],
            2.0 * np.diag(lin.H_yy))


def objective(problem: EndToEndProblem, V, y, G, terms=None) -> float:
    cost = problem.cost(V, y[:G], y[G:].reshape(-1, 3))
    return cost if terms is None else cost + terms.cost(V, y)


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


def frame_terms(problem: EndToEndProblem, r: int, q: np.ndarray, y: np.ndarray, G: int, layout: list, out=None,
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
    if out is None:
        H_f, Hqy = np.zeros((F, n_q, n_q)), SharedBlocks.zeros(F, layout, m)
    else:  # (memory of the process's own already: no fresh pages to fault in and clear)
        H_f, Hqy = out
        H_f.fill(0.0)
        Hqy.fill(0.0)
    g_f = np.zeros((F, n_q))
    scale_at = Hqy.shared_columns(np.arange(G))
    start, groups = problem.keypoint_scale_groups  # (each keypoint's scale groups: the kernels visit only those)
    K = len(problem.keypoint_names)
    if (start.shape != (K + 1,) or start[-1] != len(groups)
            or (len(groups) and not 0 <= groups.min() <= groups.max() < G)):
        raise ValueError(f"keypoint_scale_groups: {start.shape} starts and {groups.shape} groups for {K} keypoints "
                         f"and {G} scale groups")
    H_yy = np.zeros((m, m))
    g_y = np.zeros(m)
    H_ss, SR, RAR = np.zeros((G, G)), np.zeros((K, G, 3)), np.zeros((K, 3, 3))  # (K, G, 3): S^T A R per keypoint
    gs_y, gd_y = np.zeros(G), np.zeros((K, 3))
    for lo in range(0, F, FRAME_CHUNK):  # the kinematics' temporaries (~90 kB a frame), a chunk at a time
        chunk = slice(lo, min(F, lo + FRAME_CHUNK))
        # per keypoint, summed over cameras: w rho' J^T J (B, K, 3, 3) and w rho' J^T e (B, K, 3)
        _, AtA, b, kin = problem.normal_terms(r, q[chunk], scales, offsets, workspace, frames=chunk)
        dq, ds, R = kin.d_coordinates, np.ascontiguousarray(kin.d_scales), np.ascontiguousarray(kin.d_offsets)
        for (keys, cols), dq_g in zip(problem.column_groups, dq):  # each side's keypoints on the columns
            # that move them, dq_g (B, Kg, 3, ng) (None: all keypoints / all columns); into H_qy: their
            # scales and each keypoint's offset block dq^T AtA R (where the coordinate's block holds them)
            keys = np.arange(K) if keys is None else keys
            cols = np.arange(n_q) if cols is None else cols
            visited = np.unique(np.concatenate([groups[start[k]:start[k + 1]] for k in keys]
                                               + [np.zeros(0, np.intp)]))
            add_group_normal_terms(AtA, b, keys, np.ascontiguousarray(dq_g), ds, R, cols, H_f[chunk], g_f[chunk],
                                    Hqy, scale_at, Hqy.shared_columns(G + 3 * marker[keys]), visited,
                                    first_frame=lo)
        _hessian_kernel.shared_normal_terms(AtA, b, ds, R, start, groups, H_ss, SR, RAR, gs_y, gd_y)  # (adds)
    H_yy[:G, :G] = H_ss
    g_y[:G] = gs_y
    for k, mk in enumerate(marker):
        cols = slice(G + 3 * mk, G + 3 * mk + 3)
        H_yy[:G, cols] += SR[k]
        H_yy[cols, :G] += SR[k].T
        H_yy[cols, cols] += RAR[k]
        g_y[cols] += gd_y[k]
    return H_f, g_f, Hqy, H_yy, g_y


def add_group_normal_terms(AtA: np.ndarray, b: np.ndarray, keys: np.ndarray, J: np.ndarray, S: np.ndarray,
                            R_WB: np.ndarray, cols: np.ndarray, H: np.ndarray, g: np.ndarray, H_vy: SharedBlocks,
                            scale_at: np.ndarray, key_at: np.ndarray, scales: np.ndarray | None = None,
                            first_frame: int = 0) -> None:
    """One column group's Gauss-Newton blocks per frame, added in place (compiled, J read once, no
    (F, Kg, 3, n) temporary): H[f][cols, cols] += J^T AtA J and g[f][cols] += J^T b summed over the
    group's keypoints; into H_vy the coordinates' rows with the scales, J^T AtA S, and with each
    keypoint's offsets, J^T AtA R_WB (where the coordinate's block holds them). ``scales``: the
    scale groups that move the group's keypoints, the only ones visited (default all; S must be zero
    on the others). ``first_frame``: the variable of H_vy the F frames start at (H and g are theirs).

    Args:
        AtA: (F, K, 3, 3) w rho' J_p^T J_p per keypoint.   b: (F, K, 3) w rho' J_p^T e.
        keys: (Kg,) the group's keypoints.   J: (F, Kg, 3, n) their d p / d coordinates.
        S: (F, K, 3, G) d p / d scales.   R_WB: (F, K, 3, 3) d p / d offset.
        cols: (n,) the group's coordinates.   H: (F, n_q, n_q).   g: (F, n_q).
        H_vy: (at least first_frame + F variables).   scale_at: (n_blocks, G) each scale's column in each block (-1: not
        held).   key_at: (n_blocks, Kg) each keypoint's first offset column in each block (-1).
    """
    F, Kg, _, n = J.shape
    K, G, n_q = AtA.shape[1], S.shape[3], H.shape[1]
    keys, cols = np.asarray(keys, np.intp), np.asarray(cols, np.intp)
    scales = np.arange(G) if scales is None else np.ascontiguousarray(scales, np.intp)
    row_start, frame_stride, block = H_vy.row_starts(cols)
    row_start = np.where(row_start >= 0, row_start + first_frame * frame_stride, row_start)
    B = len(H_vy.rows)
    if (AtA.shape != (F, K, 3, 3) or b.shape != (F, K, 3) or S.shape != (F, K, 3, G) or R_WB.shape != (F, K, 3, 3)
            or keys.shape != (Kg,) or cols.shape != (n,) or H.shape != (F, n_q, n_q) or g.shape != (F, n_q)
            or (B and H_vy.rows[0].shape[0] < first_frame + F) or first_frame < 0
            or scale_at.shape != (B, G) or key_at.shape != (B, Kg)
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


def linearize(problem: EndToEndProblem, V, y, G, terms=None, reuse: Linearization | None = None) -> Linearization:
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
        H_f, g_f, Hqy, Hyy_r, gy_r = frame_terms(problem, r, basis.evaluate(v), y, G, layout,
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
    A, b = problem.scale_prior_rows()  # scales: A s - b; offsets: R d (problem.offset_prior_root)
    H_yy[:G, :G] += A.T @ A
    g_y[:G] += A.T @ (A @ y[:G] - b)
    H_yy[G:, G:] += problem.offset_prior_matrix
    g_y[G:] += problem.offset_prior_matrix @ y[G:]
    coupled_y = np.zeros(m, bool)
    coupled_y[:G] = True
    for mk in problem.marker_index:
        coupled_y[G + 3 * mk:G + 3 * mk + 3] = True
    lin = Linearization(bands, g_vars, H_vy, H_yy, g_y, coupled_y, smooth, per_frame, not all(per_frame),
                         workspace)
    if terms is not None:
        for term in terms.linearize(V, y):
            _add_term(lin, term)
    return lin


def _add_frame_terms(lin: Linearization, term: FrameTermModels) -> None:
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


def _add_term(lin: Linearization, term: TermModel) -> None:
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


def hessian_product(lin: Linearization, steps, step_y):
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


def predicted_decrease(lin: Linearization, steps, step_y) -> float:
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
