"""The damped Gauss-Newton step of the structured LM (:mod:`~drakehand.end_to_end.lm_solver`), and
the factorisation the Laplace covariance (:mod:`~drakehand.end_to_end.uncertainty`) reads.

Each recording's trajectory variables are eliminated by the block Cholesky factor T = L L^T of
their banded block (:mod:`~drakehand.end_to_end.block_tridiagonal`), leaving the Schur complement
of the shared parameters the keypoints see, S = H_yy - sum (L^{-1} H_vy)^T (L^{-1} H_vy); the others
(unobserved markers' offsets) only have their diagonal prior.

With one coordinate block (one arm) that is the step, in double. With several (two arms: the
thorax, the right arm, the left arm; ``blocks`` from :func:`~drakehand.end_to_end.linearization.
step_blocks`), each arm's keypoints couple its coordinates l to the thorax's t in every frame, so one
chain of all the coordinates would be factored (five times the work of one arm). Instead, per frame
and arm, l = l' - M t with M = (G_ll + damping)^{-1} G_lt from the keypoints' Gram G, which removes
that coupling exactly; what is left between t and l' is the arm's smoothness term, whose cross blocks
are dropped (its diagonal blocks kept: positive semi-definite). That system P factors as one chain per
block: the thorax's is small and carries every shared parameter, each arm's only its own side's. It
preconditions conjugate gradients on the exact system, stopped by the Nash-Sofer test on the quadratic
model (Ceres' truncated Newton rule).

Precision: the decoupled chains are assembled and factored in float32, the precision their
half-solves read (half the memory traffic of double). Where float32 does not factor a block or S,
:func:`solve_step` makes the whole step again in double. Each step is accepted by the exact cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from drakehand.end_to_end import _block_cholesky
from drakehand.end_to_end.block_tridiagonal import (
    backward,
    factor,
    factor_and_forward,
    forward,
    forward_in_chunks,
    grouped_blocks,
    padded_length,
    take_columns,
    take_rows_columns,
)
from drakehand.end_to_end.linearization import Linearization
from drakehand.end_to_end.shared_blocks import SharedBlocks
from drakehand.workspace import scratch

Precision = Literal["float32", "float64"]
FORWARD_CHUNK = 256  # blocks of an exact chain's L^{-1} H_vy made at a time


def solve_step(lin: Linearization, free_v: list, free_y: np.ndarray, damping: float, blocks: list,
               workspace: dict | None = None) -> tuple:
    """The damped Gauss-Newton step on the free variables: dV (per recording (n, n_q)), dy (m,),
    and the decrease -(g^T d + d^T H d / 2) the undamped model promises for it (from the solve's own
    quantities, :meth:`StepSystem.model_decrease`: no pass over the Hessian).

    Args:
        free_v: per recording (n, n_q) the variables the step may move.   free_y: (m,) likewise.
        damping: relative to the Hessian's diagonal.
        blocks: [(columns, first-block columns its keypoints see, shared parameters (indices into
            y) its keypoints see)]; the first block sees every shared parameter.
        workspace: arrays of an earlier step of the same problem (a dict kept by the caller), whose
            storage the factorisation reuses instead of fresh memory.
    """
    try:
        system = StepSystem(lin, free_v, free_y, damping, blocks, workspace, precision="float32")
    except np.linalg.LinAlgError:  # (float32's rounding where a block or S is nearly singular)
        if not is_decoupled(lin, blocks):
            raise
        system = StepSystem(lin, free_v, free_y, damping, blocks, workspace, precision="float64")
    if system.decoupled:
        x, damped = system.conjugate_gradients()
    else:  # P = A: the damped model's decrease at its minimiser is b^T x / 2
        x = system.preconditioned_rhs()
        damped = 0.5 * float(system.b @ x)
    dV, dy = system.unpack(x)
    return dV, dy, system.model_decrease(damped, dV, dy)


def is_decoupled(lin: Linearization, blocks: list) -> bool:
    """Whether the step is made by decoupled chains and conjugate gradients (several coordinate
    blocks whose keypoints see another block's coordinates, per-frame variables): else one exact
    chain per recording."""
    return all(lin.per_frame) and any(len(seen) for _, seen, _ in blocks)


@dataclass
class Chain:
    """One coordinate block's (transformed) trajectory in one recording, factored: T = L L^T
    (block lower bi-diagonal L_i, C_i: (N, b, b), in the system's precision), Yb = L^{-1} b_v
    (N, b, 1), and Y1 = L^{-1} H_vy (npad * len(cols), len(ys)) on the shared parameters it couples
    to (``ys``, indices into the active ones). A recording's single exact chain does not keep Y1
    (it is as large as H_vy) unless asked to: it keeps H_vy and its free variables (n, len(cols)),
    and forward-substitutes H_vy w when it needs it."""

    L: np.ndarray
    C: np.ndarray
    Y1: np.ndarray | None
    Yb: np.ndarray
    cols: np.ndarray
    ys: np.ndarray
    n: int
    npad: int
    H_vy: SharedBlocks | None = None
    free: np.ndarray | None = None


class StepSystem:
    """The damped normal equations A x = b of a Gauss-Newton step over the free trajectory
    variables of every recording and the coupled free shared parameters, in the variables
    x' = W^{-1} x (each decoupled block's l = l' - M t; x' packed flat: the recordings' (n, n_q)
    variables, then the active shared ones), with the preconditioner P (W^T A W without the
    smoothness couplings between blocks; P = A for one chain per recording) factored block by block.

    Attributes:
        decoupled: the step is made by conjugate gradients on decoupled chains.
        factors: per recording its chains (:class:`Chain`), the first block's first.
        active: (a,) the free shared parameters the keypoints see.   others: the other free ones.
        S: cho_factor of the Schur complement on the active ones (None without any), in double.
        b: (x' size,) the right-hand side; b_y: (a,) the Schur right-hand side -g_y - sum Y1^T Yb.
        diagonal_y: (m,) H_yy's damped diagonal.
    """

    def __init__(self, lin: Linearization, free_v: list, free_y: np.ndarray, damping: float, blocks: list,
                 workspace: dict | None = None, keep_forward: bool = False, precision: Precision = "float32"):
        """``keep_forward``: the exact chains keep Y1 = L^{-1} H_vy, and each recording's H_vy is
        released (``lin.H_vy[r] = None``) once its chain has it (memory stays that of H_vy), its
        bands (``lin.H_bands[r]`` emptied) once factored.
        ``precision``: the decoupled chains' (an exact chain is double).

        Raises:
            np.linalg.LinAlgError: a block or S is not positive definite in that precision.
        """
        self.lin, self.free_v, self.m = lin, free_v, lin.H_yy.shape[0]
        n_q = lin.g_vars[0].shape[1] if lin.g_vars else 0
        if not all(lin.per_frame):  # (B-spline variables couple across frames: one block)
            blocks = [(np.arange(n_q), np.zeros(0, int), np.arange(self.m))]
        self.decoupled = is_decoupled(lin, blocks)
        if self.decoupled and lin.dense_off_bands:
            raise ValueError("decoupled step blocks need per-frame variables coupled across frames only by the "
                             "smoothness (extra terms take one exact block)")
        dtype = np.float32 if self.decoupled and precision == "float32" else np.float64
        self.diagonal_y = np.diag(lin.H_yy) + damping * np.clip(np.diag(lin.H_yy), 1e-6, 1e32)
        self.active = active = np.flatnonzero(lin.coupled_y & free_y)
        self.others = np.flatnonzero(free_y & ~lin.coupled_y)
        S = lin.H_yy[np.ix_(active, active)].copy()
        S[np.diag_indices(len(active))] = self.diagonal_y[active]
        self.damping_y = self.diagonal_y[active] - np.diag(lin.H_yy)[active]
        self.b_y = -lin.g_y[active]
        self.factors, self.diagonal_v, self.transforms, self.couplings, b_v = [], [], [], [], []
        decoupled = [i for i, (_, seen, _) in enumerate(blocks) if i > 0 and len(seen)]
        seen_y = [np.arange(len(active)) if i == 0 else np.flatnonzero(np.isin(active, y_seen))
                  for i, (_, _, y_seen) in enumerate(blocks)]  # (into the active ones)
        for r, (Hb, g, Hvy, free, smooth) in enumerate(zip(lin.H_bands, lin.g_vars, lin.H_vy, free_v,
                                                           lin.smoothness_diagonal)):
            n = g.shape[0]
            lam = damping * np.clip(np.einsum("nii->ni", Hb[0]), 1e-6, 1e32)
            self.diagonal_v.append(lam)
            decouplings = [decoupling(Hb[0], smooth, lam, free, *blocks[i][:2]) for i in decoupled]
            transforms = [(blocks[i][0], blocks[i][1], M) for i, (M, _) in zip(decoupled, decouplings)]
            self.transforms.append(transforms)
            self.couplings.append([])  # per decoupled block: (columns, seen, M, smoothness bands)
            b_v.append(self.transform(np.where(free, -g, 0.0), transforms, transpose=True))
            whole = self.decoupled or keep_forward  # (else one exact chain, its L^{-1} H_vy made chunk by chunk)
            bandwidth = len(Hb) - 1
            B_blocks = (self._right_hand_sides(r, blocks, seen_y, b_v[-1], Hvy, n, bandwidth, dtype, workspace)
                        if self.decoupled else [None] * len(blocks))  # (the first block's bands change them)
            chains = []
            for index, ((cols, _, _), ys) in enumerate(zip(blocks, seen_y)):
                if index == 0 and decoupled:
                    bands = self._first_block_bands(r, Hb, smooth, free, blocks, decoupled, transforms,
                                                    decouplings, B_blocks, seen_y)
                else:
                    bands = [take_columns(take_columns(h, cols), cols, axis=2) for h in Hb]
                own_bands = not lin.dense_off_bands and not (index == 0 and decoupled)  # (theirs: diagonal)
                D, E, npad = grouped_blocks(bands, free[:, cols], lam[:, cols],
                                            None if workspace is None else (workspace, (r, index)),
                                            diagonal_off_bands=own_bands, dtype=dtype)
                del bands
                if keep_forward and not self.decoupled and len(blocks) == 1:  # (one chain: its bands are in
                    # D and E now, freed before the right-hand sides, as large as H_vy, are made)
                    Hb.clear()
                if B_blocks[index] is None and whole:
                    B_blocks = self._right_hand_sides(r, blocks, seen_y, b_v[-1], Hvy, n, bandwidth, dtype,
                                                      workspace)
                B = B_blocks[index]
                held = ~free[:, cols]
                if held.any() and whole:  # (usually few: their rows zeroed in place)
                    B[:n, :, 1:][held] = 0.0
                N, k = D.shape[0], 1 + len(ys)
                if whole:
                    L, C, Y = factor_and_forward(D, E, B.reshape(N, -1, k), overwrite=True)
                    Y = Y.reshape(npad * len(cols), k)
                    product = Y.T @ Y  # (numpy's syrk: with the column L^{-1} b_v, the Schur right-hand side's too)
                    Yb = np.ascontiguousarray(Y[:, :1]).reshape(N, -1, 1)
                else:
                    L, C = factor(D, E)
                    product, Yb = self._forward_products(L, C, b_v[-1], Hvy, cols, ys, free[:, cols], n)
                S[np.ix_(ys, ys)] -= product[1:, 1:]
                self.b_y[ys] -= product[1:, 0]
                if whole:
                    chains.append(Chain(L, C, Y[:, 1:], Yb, cols, ys, n, npad))
                else:
                    chains.append(Chain(L, C, None, Yb, cols, ys, n, npad, Hvy, free[:, cols]))
                del B
            self.factors.append(chains)
            if keep_forward:
                del Hvy
                lin.H_vy[r] = None
        self.S = cho_factor(S) if len(active) else None
        self.b = self.pack(b_v, -lin.g_y[active])

    def _right_hand_sides(self, r: int, blocks: list, seen_y: list, b_v: np.ndarray, Hvy: SharedBlocks, n: int,
                          bandwidth: int, dtype, workspace: dict | None) -> list:
        """Each block's right-hand sides (npad, |cols|, 1 + |ys|): b_v and its rows of H_vy on the
        active shared parameters it sees (the others are zero: a block's keypoints see only those);
        the factorisation makes L^{-1} B in B's place (decoupled chains: one per recording; else one
        for all recordings)."""
        npad = padded_length(n, bandwidth)
        out = []
        for index, ((cols, _, _), ys) in enumerate(zip(blocks, seen_y)):
            B = scratch(workspace, (r if self.decoupled else -1, index, "B"), (npad, len(cols), 1 + len(ys)),
                        dtype=dtype)
            B[n:] = 0.0
            B[:n, :, 0] = b_v[:, cols]
            Hvy.copy_into(B[:n, :, 1:], cols, self.active[ys])  # (slice copies of its blocks)
            out.append(B)
        return out

    def _forward_products(self, L: np.ndarray, C: np.ndarray, b_v: np.ndarray, Hvy: SharedBlocks, cols: np.ndarray,
                          ys: np.ndarray, free: np.ndarray, n: int) -> tuple:
        """(Y^T Y (k, k), Yb = L^{-1} b_v (N, b, 1)) of an exact chain, Y = L^{-1} [b_v, H_vy on the
        active ``ys``] (npad, len(cols), k) made FORWARD_CHUNK blocks at a time (``forward_in_chunks``:
        never whole, as large as H_vy); ``free`` (n, len(cols))."""
        N, b = L.shape[:2]
        per_block, k = b // len(cols), 1 + len(ys)
        product, Yb = np.zeros((k, k)), np.empty((N, b, 1))
        shared = self.active[ys]
        buffer = np.empty((min(N, FORWARD_CHUNK) * per_block, len(cols), k))  # (one for every chunk)

        def right_hand_sides(lo: int, hi: int) -> np.ndarray:
            frames = slice(lo * per_block, min(hi * per_block, n))
            B = buffer[:(hi - lo) * per_block]
            B.fill(0.0)
            if frames.stop > frames.start:
                inside = B[:frames.stop - frames.start]
                inside[:, :, 0] = b_v[frames, cols]
                Hvy.copy_into(inside[:, :, 1:], cols, shared, frames)
                inside[:, :, 1:][~free[frames]] = 0.0
            return B.reshape(hi - lo, b, k)

        for lo, hi, Y in forward_in_chunks(L, C, right_hand_sides, FORWARD_CHUNK):
            rows = Y.reshape(-1, k)
            product += rows.T @ rows
            Yb[lo:hi] = Y[:, :, :1]
        return product, Yb

    def _first_block_bands(self, r: int, Hb: list, smooth: np.ndarray, free: np.ndarray, blocks: list,
                           decoupled: list, transforms: list, decouplings: list, B_blocks: list,
                           seen_y: list) -> list:
        """The first block's bands after the decoupled blocks' change of variables (copies): each
        block's G_lt^T M off its diagonal band and M^T (its smoothness) M on; the thorax rows of the
        right-hand sides t - M^T l (in B_blocks[0]); the smoothness couplings P leaves out
        (``self.couplings[r]``)."""
        first = blocks[0][0]
        n = Hb[0].shape[0]
        bands = [take_rows_columns(h, first, first) for h in Hb]
        for b, (cols_b, seen, M_b), (_, GtM) in zip(decoupled, transforms, decouplings):
            at = np.searchsorted(first, seen)
            Mt = M_b.transpose(0, 2, 1)
            bands[0][:, at[:, None], at] -= GtM
            smoothness = np.zeros((len(bands), n, len(cols_b)))  # [d, f]: frames f, f + d
            for d, h in enumerate(bands):  # M^T (the arm's smoothness) M
                s_d = smooth[:, cols_b] if d == 0 else np.einsum("nii->ni", Hb[d])[:, cols_b]
                h[:, at[:, None], at] += (Mt[:n - d] * s_d[:, None, :]) @ M_b[d:]
                smoothness[d, :n - d] = s_d * free[:n - d, cols_b] * free[d:, cols_b]
            self.couplings[r].append((np.asarray(cols_b, np.intp), np.asarray(seen, np.intp), M_b, smoothness))
            # the thorax rows of the shared right-hand sides: t - M^T l (a batched product per frame, in
            # the right-hand sides' precision)
            B_blocks[0][:n, at[:, None], 1 + seen_y[b]] -= Mt.astype(B_blocks[b].dtype) @ B_blocks[b][:n, :, 1:]
        return bands

    def shared_forward(self, c: Chain) -> np.ndarray:
        """Y1 = L^{-1} H_vy (npad * len(cols), len(ys)) of a chain, made now where it did not keep it."""
        if c.Y1 is not None:
            return c.Y1
        B = np.zeros((c.npad, len(c.cols), len(c.ys)))
        B[:c.n] = c.H_vy.take(c.cols, self.active[c.ys]) * c.free[:, :, None]
        return forward(c.L, c.C, B.reshape(len(c.L), -1, len(c.ys)), True).reshape(B.shape[0] * B.shape[1], -1)

    @staticmethod
    def transform(v: np.ndarray, transforms: list, transpose: bool = False) -> np.ndarray:
        """W v' (each decoupled block's l = l' - M t), or W^T v (t - M^T l) with ``transpose``."""
        out = v.copy()
        for cols, seen, M in transforms:
            if transpose:
                out[:, seen] -= np.einsum("nlt,nl->nt", M, v[:, cols])
            else:
                out[:, cols] -= np.einsum("nlt,nt->nl", M, v[:, seen])
        return out

    def pack(self, v: list, y: np.ndarray) -> np.ndarray:
        """x' packed flat from per recording (n, n_q) and the active shared (a,)."""
        return np.concatenate([a.ravel() for a in v] + [y])

    def split(self, x: np.ndarray) -> tuple:
        """(per recording (n, n_q) views, the active shared (a,)) of a packed x'."""
        v, at = [], 0
        for g in self.lin.g_vars:
            v.append(x[at:at + g.size].reshape(g.shape))
            at += g.size
        return v, x[at:]

    def unpack(self, x: np.ndarray) -> tuple:
        """(dV, dy) in the original variables."""
        v, y_active = self.split(x)
        dy = np.zeros(self.m)
        dy[self.active] = y_active
        dy[self.others] = -self.lin.g_y[self.others] / self.diagonal_y[self.others]
        return [np.where(f, self.transform(d, t), 0.0) for f, d, t in zip(self.free_v, v, self.transforms)], dy

    def back_substitute(self, forward_v: list, w: np.ndarray) -> np.ndarray:
        """x' packed: the shared step w (a,) and each chain's L^{-T} (L^{-1} r_v - Y1 w), given its
        L^{-1} r_v (N, b, 1) (``forward_v`` per recording, per chain), in the chains' precision."""
        v = []
        for chains, fw, g in zip(self.factors, forward_v, self.lin.g_vars):
            out = np.zeros(g.shape)
            for c, Yr in zip(chains, fw):
                if c.Y1 is not None:
                    Z = Yr - (c.Y1 @ w[c.ys].astype(c.Y1.dtype)).reshape(Yr.shape)
                else:  # L^{-1} (b - H_vy w), H_vy w forward-substituted now
                    w_full = np.zeros(self.m)
                    w_full[self.active[c.ys]] = w[c.ys]
                    Hw = np.zeros((c.npad, len(c.cols)))
                    Hw[:c.n] = c.H_vy.matvec(w_full)[:, c.cols] * c.free
                    Z = Yr - forward(c.L, c.C, Hw.reshape(len(c.L), -1, 1), True)
                out[:, c.cols] = backward(c.L, c.C, Z, overwrite=True).reshape(c.npad, len(c.cols))[:c.n]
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
        """P^{-1} b, from the right-hand side carried through the factorisation (A^{-1} b for exact chains)."""
        w = cho_solve(self.S, self.b_y) if self.S is not None else self.b_y
        return self.back_substitute([[c.Yb for c in chains] for chains in self.factors], w)

    def _schur_triangular(self, v: np.ndarray, transpose: bool) -> np.ndarray:
        """L_S^{-1} v, or L_S^{-T} v with ``transpose``, for S = L_S L_S^T."""
        if self.S is None:
            return v
        c, lower = self.S
        return solve_triangular(c, v, lower=lower, trans=int(transpose == lower), check_finite=False)

    def half_forward(self, r: np.ndarray) -> np.ndarray:
        """L_P^{-1} r (P = L_P L_P^T, L_P = [[L, 0], [Y1^T, L_S]]), packed chain by chain, by the
        chains' factors and Y1 in their precision (L_S in double)."""
        r_v, b_y = self.split(r)
        b_y = b_y.copy()
        out = []
        for chains, rv in zip(self.factors, r_v):
            for c in chains:
                padded = np.zeros((c.npad, len(c.cols)), c.L.dtype)
                padded[:c.n] = rv[:, c.cols]
                Yr = forward(c.L, c.C, padded.reshape(len(c.L), -1, 1), True)
                b_y[c.ys] -= c.Y1.T @ Yr.ravel()
                out.append(Yr.ravel())
        return np.concatenate(out + [self._schur_triangular(b_y, False)])

    def half_backward(self, u: np.ndarray) -> np.ndarray:
        """L_P^{-T} u (x' packed) for u packed as :meth:`half_forward` makes it."""
        forward_v, at = [], 0
        for chains in self.factors:
            fw = []
            for c in chains:
                size = c.npad * len(c.cols)
                fw.append(u[at:at + size].reshape(len(c.L), -1, 1).astype(c.L.dtype))
                at += size
            forward_v.append(fw)
        return self.back_substitute(forward_v, self._schur_triangular(u[at:], True))

    def couple(self, x: np.ndarray) -> np.ndarray:
        """(W^T A W - P) x': the smoothness cross blocks between the thorax t and each decoupled
        arm l' that P leaves out, Delta(t_f, l'_g) = -M_f^T S_fg (S_fg the arm's diagonal smoothness
        block between frames f and g, |f - g| <= bandwidth)."""
        x_v, x_y = self.split(x)
        out_v = []
        for xv, couplings in zip(x_v, self.couplings):
            out = np.zeros_like(xv)
            n = len(xv)
            for cols, seen, M, smoothness in couplings:  # smoothness[d, f]: frames f and f + d
                x_l, m = xv[:, cols], np.einsum("flt,ft->fl", M, xv[:, seen])  # l' and M t per frame
                z, dl = smoothness[0] * x_l, smoothness[0] * m  # S l' and S (M t), band by band
                for d in range(1, len(smoothness)):
                    s_d = smoothness[d, :n - d]
                    z[:n - d] += s_d * x_l[d:]
                    z[d:] += s_d * x_l[:n - d]
                    dl[:n - d] += s_d * m[d:]
                    dl[d:] += s_d * m[:n - d]
                out[:, cols] -= dl
                out[:, seen] -= np.einsum("flt,fl->ft", M, z)
            out_v.append(out)
        return self.pack(out_v, np.zeros_like(x_y))

    def conjugate_gradients(self, eta: float = 1e-1, max_iterations: int = 50) -> tuple:
        """(x', Q at x') from conjugate gradients split-preconditioned by P, from x' = 0, on
        L_P^{-1} (W^T A W) L_P^{-T} = I + L_P^{-1} (W^T A W - P) L_P^{-T}: each iteration two
        triangular half-solves and :meth:`couple`, no product with the Hessian. Stopped when
        i (Q_i - Q_{i-1}) / Q_i < eta for the model decrease Q = b^T x - x^T A x / 2.

        With float32 chains the system solved is W^T A W + (L~ L~^T - P), L~ the float32 factor (and
        S's): a perturbation of P of the order of float32's backward error, far below the truncation
        eta allows. The right-hand side L_P^{-1} b is the factorisation's own forward substitution of b
        (Yb, and b_y from the same product as S), and x' = L_P^{-T} u is gathered from the iterations'
        own half-solves of their search directions: no half-solve beyond the iterations'."""
        if not self.decoupled:
            raise ValueError("conjugate_gradients: the step system has exact chains (its step is preconditioned_rhs)")
        b = np.concatenate([c.Yb.ravel() for chains in self.factors for c in chains]
                           + [self._schur_triangular(self.b_y, False)])

        def multiply(p):  # (I + L_P^{-1} Delta L_P^{-T}) p, and L_P^{-T} p
            back = self.half_backward(p)
            return p + self.half_forward(self.couple(back)), back

        return mapped_conjugate_gradients(multiply, b, eta, max_iterations)


def mapped_conjugate_gradients(multiply, b: np.ndarray, eta: float, max_iterations: int) -> tuple:
    """Conjugate gradients for A u = b from u = 0, ``multiply``: p -> (A p, T p) for a linear map T,
    stopped by the Nash-Sofer test on the quadratic model Q = b^T u - u^T A u / 2 (Ceres' truncated
    Newton rule): i (Q_i - Q_{i-1}) / Q_i < eta. Returns (T u, Q at u), T u gathered from the
    directions' images (no further product with T)."""
    u, r = np.zeros_like(b), b.copy()
    image = None
    p, rz, Q = r.copy(), float(r @ r), 0.0
    for i in range(1, max_iterations + 1):
        Ap, Tp = multiply(p)
        curvature = float(p @ Ap)
        if curvature <= 0 or rz <= 0:
            break
        alpha = rz / curvature
        u += alpha * p
        image = alpha * Tp if image is None else image + alpha * Tp
        r -= alpha * Ap
        Q_new = 0.5 * float(b @ u + r @ u)
        stop = Q_new <= 0 or i * (Q_new - Q) / Q_new < eta
        Q = Q_new
        if stop:
            break
        rz_new = float(r @ r)
        p = r + (rz_new / rz) * p
        rz = rz_new
    if image is None:  # (no step taken: u = 0)
        image = np.zeros_like(multiply(np.zeros_like(b))[1])
    return image, Q


def decoupling(H0: np.ndarray, smooth: np.ndarray, lam: np.ndarray, free: np.ndarray, cols: np.ndarray,
               seen: np.ndarray) -> tuple:
    """M (n, |cols|, |seen|) = (G_ll + damping)^{-1} G_lt per frame, G the keypoints' Gram (the
    diagonal band H0 (n, n_q, n_q) without the smoothness diagonal), l the block's free
    coordinates, t the first-block coordinates ``seen`` (held ones: rows / columns of zeros); and
    G_lt^T M (n, |seen|, |seen|). LAPACK's Cholesky solve per frame (compiled loop), LU where
    G_ll + damping is not numerically positive definite."""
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
        G_ll = take_rows_columns(H0[lu], cols, cols) * fl[lu][:, :, None] * fl[lu][:, None, :]
        G_ll[:, np.arange(len(cols)), np.arange(len(cols))] += diagonal[lu]
        G_lt = take_rows_columns(H0[lu], cols, seen) * fl[lu][:, :, None] * ft[:, None, :]
        M[lu] = np.linalg.solve(G_ll, G_lt)
        GtM[lu] = G_lt.transpose(0, 2, 1) @ M[lu]
    return M, GtM
