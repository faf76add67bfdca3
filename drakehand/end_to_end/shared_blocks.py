"""The Hessian block between one recording's trajectory variables and the shared parameters
(scales, offsets), H_vy, stored by blocks of coordinates.

With two arms, a side's coordinates see only the scales and that side's markers' offsets: stored
whole (n, n_coordinates, n_shared), H_vy would be about 40 % zeros, and the largest array of a fit
would grow with the square of the model instead of linearly. :class:`SharedBlocks` keeps, per block
of coordinates, only the shared parameters the block's keypoints can see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def paired_runs(a: np.ndarray, b: np.ndarray) -> list:
    """[(slice of a's values, slice of b's values)]: the maximal runs in which the increasing index
    arrays a and b (k,) both step by one, as slices of the arrays they index."""
    a, b = np.asarray(a, np.intp), np.asarray(b, np.intp)
    if len(a) == 0:
        return []
    breaks = np.flatnonzero((np.diff(a) != 1) | (np.diff(b) != 1)) + 1
    starts, ends = np.r_[0, breaks], np.r_[breaks, len(a)]
    return [(slice(int(a[s]), int(a[s]) + int(e - s)), slice(int(b[s]), int(b[s]) + int(e - s)))
            for s, e in zip(starts, ends)]


def local_index(within: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(k,) the position of each of ``values`` in the sorted ``within``, -1 where absent."""
    within, values = np.asarray(within, np.intp), np.asarray(values, np.intp)
    at = np.searchsorted(within, values)
    inside = at < len(within)
    found = np.zeros(len(values), bool)
    found[inside] = within[at[inside]] == values[inside]
    return np.where(found, at, -1)


@dataclass
class SharedBlocks:
    """H(v, y) of n trajectory variables (each a vector of n_coordinates) with m shared parameters:
    block i is ``rows[i]`` (n, len(columns[i]), len(shared[i])), the entries of the coordinates
    ``columns[i]`` with the shared parameters ``shared[i]`` (sorted indices); the columns partition
    the coordinates, and every entry outside the blocks is zero. The blocks are C-ordered views of
    one flat ``buffer``, in order (where compiled code writes them: :meth:`row_starts`)."""

    columns: list
    shared: list
    rows: list
    n_shared: int
    buffer: np.ndarray

    @classmethod
    def zeros(cls, n: int, layout: list, n_shared: int) -> SharedBlocks:
        """Zero blocks of n variables for ``layout`` [(columns, shared)] (see :func:`layout_of`)."""
        sizes = [n * len(c) * len(s) for c, s in layout]
        buffer = np.zeros(sum(sizes))
        ends = np.cumsum(sizes)
        rows = [buffer[end - size:end].reshape(n, len(c), len(s)) for size, end, (c, s) in zip(sizes, ends, layout)]
        return cls([c for c, _ in layout], [s for _, s in layout], rows, n_shared, buffer)

    def row_starts(self, coordinates: np.ndarray):
        """Where each of ``coordinates`` (k,) is held in :attr:`buffer`: (row_start (k,), the index of
        its row of variable 0; frame_stride (k,), the step to the next variable's row; block (k,),
        the block that holds it); -1 for coordinates no block holds."""
        coordinates = np.asarray(coordinates, np.intp)
        row_start, frame_stride, block = (np.full(len(coordinates), -1, np.intp) for _ in range(3))
        offset = 0
        for i, (c, s, r) in enumerate(zip(self.columns, self.shared, self.rows)):
            at = local_index(c, coordinates)
            held = at >= 0
            row_start[held] = offset + at[held] * len(s)
            frame_stride[held] = len(c) * len(s)
            block[held] = i
            offset += r.size
        return row_start, frame_stride, block

    def shared_columns(self, shared: np.ndarray) -> np.ndarray:
        """(n_blocks, k): the position of each of the shared parameters ``shared`` (k,) in each
        block's columns, -1 where the block does not hold it."""
        return np.array([local_index(s, shared) for s in self.shared], np.intp).reshape(len(self.shared), -1)

    @property
    def n_coordinates(self) -> int:
        return sum(len(c) for c in self.columns)

    def fill(self, value: float) -> None:
        self.buffer.fill(value)

    def whole(self) -> np.ndarray:
        """The (n, n_coordinates, n_shared) array of a layout of one block over everything."""
        if len(self.rows) != 1 or self.rows[0].shape[1:] != (self.n_coordinates, self.n_shared):
            raise ValueError("SharedBlocks.whole: the layout has more than one block")
        return self.rows[0]

    def dense(self) -> np.ndarray:
        """(n, n_coordinates, n_shared): every entry (a new array)."""
        n = self.rows[0].shape[0] if self.rows else 0
        out = np.zeros((n, self.n_coordinates, self.n_shared))
        for c, s, r in zip(self.columns, self.shared, self.rows):
            out[:, c[:, None], s] = r
        return out

    def matvec(self, y: np.ndarray) -> np.ndarray:
        """H_vy y (n, n_coordinates) for y (n_shared,)."""
        n = self.rows[0].shape[0] if self.rows else 0
        out = np.empty((n, self.n_coordinates))
        for c, s, r in zip(self.columns, self.shared, self.rows):
            out[:, c] = r @ y[s]
        return out

    def rmatvec(self, d: np.ndarray) -> np.ndarray:
        """H_vy^T d (n_shared,) for d (n, n_coordinates)."""
        out = np.zeros(self.n_shared)
        for c, s, r in zip(self.columns, self.shared, self.rows):
            out[s] += np.take(d, c, axis=1).ravel() @ r.reshape(-1, len(s))
        return out

    def copy_into(self, out: np.ndarray, columns: np.ndarray, shared: np.ndarray, frames: slice = slice(None)) -> None:
        """out (n, len(columns), len(shared)) <- H(columns, shared) for sorted index arrays (slice
        copies of the blocks; zeros where no block holds an entry); of the variables ``frames`` only
        (out then has their number first)."""
        pieces = []  # per block: (its rows' and shared columns' positions in out and in the block)
        for c, s, r in zip(self.columns, self.shared, self.rows):
            _, to_c, from_c = np.intersect1d(columns, c, assume_unique=True, return_indices=True)
            _, to_s, from_s = np.intersect1d(shared, s, assume_unique=True, return_indices=True)
            pieces.append((r, to_c, from_c, to_s, from_s))
        if sum(len(p[1]) * len(p[3]) for p in pieces) < len(columns) * len(shared):
            out[...] = 0.0  # (the request spans blocks, or entries none holds)
        for r, to_c, from_c, to_s, from_s in pieces:
            for rows_out, rows_in in paired_runs(to_c, from_c):
                for cols_out, cols_in in paired_runs(to_s, from_s):
                    out[:, rows_out, cols_out] = r[frames, rows_in, cols_in]

    def take(self, columns: np.ndarray, shared: np.ndarray) -> np.ndarray:
        """H(columns, shared) (n, len(columns), len(shared)), a new array."""
        n = self.rows[0].shape[0] if self.rows else 0
        out = np.empty((n, len(columns), len(shared)))
        self.copy_into(out, np.asarray(columns, np.intp), np.asarray(shared, np.intp))
        return out


def layout_of(blocks: list, n_coordinates: int, n_shared: int) -> list:
    """[(columns, shared)] from coordinate blocks [(columns, ..., shared parameters its keypoints
    see)] (``lm_solver``'s step blocks); one block over everything when ``blocks`` is None."""
    if blocks is None:
        return [(np.arange(n_coordinates), np.arange(n_shared))]
    return [(np.asarray(c, np.intp), np.unique(np.asarray(s, np.intp))) for c, _, s in blocks]
