"""Independent work on groups of recordings spread over forked worker processes.

:func:`forked_map` runs ``function(group)`` for each group: the first in this process, each other
in a child process started by fork (POSIX), which inherits the model, the rig and the arrays as
they are (a Drake plant cannot be pickled) and sends its result back, pickled, through a pipe. A
child's exception is raised here. Where fork is not available, or this process may not start
children (a daemonic worker process, such as dask's), the groups run here one after another, with
a warning. The functions must not depend on the order the groups run in: the results are those of
running them one after another. A child is a copy of this process as it is, so fork where only
this thread runs work (not beside a Meshcat server or a dask client busy in other threads of the
same process: set ``workers = 1`` there).
"""

from __future__ import annotations

import multiprocessing
import traceback
import warnings
from collections.abc import Callable, Sequence

import numpy as np


def forked_map(function: Callable, groups: Sequence) -> list:
    """[function(group) for group in groups], each group after the first in a forked child."""
    groups = list(groups)
    reason = _why_not_fork() if len(groups) > 1 else None
    if reason is not None:
        warnings.warn(f"worker processes: {reason}; the {len(groups)} groups run in this process", stacklevel=2)
    if len(groups) < 2 or reason is not None:
        return [function(group) for group in groups]
    context = multiprocessing.get_context("fork")
    children = []
    try:
        for group in groups[1:]:
            receive, send = context.Pipe(duplex=False)
            child = context.Process(target=_run_child, args=(function, group, send), daemon=True)
            child.start()
            send.close()
            children.append((child, receive))
        results = [function(groups[0])]
        for child, receive in children:
            try:
                status, payload = receive.recv()
            except EOFError:
                child.join()
                raise RuntimeError(f"a worker process stopped (exit code {child.exitcode}) before sending "
                                   "its result") from None
            child.join()
            if status == "error":
                raise payload
            results.append(payload)
        return results
    finally:
        for child, receive in children:
            receive.close()
            if child.is_alive():
                child.terminate()
                child.join()


def map_in_groups(function: Callable, items: Sequence, workers: int, sizes: Sequence[float] | None = None) -> list:
    """The items' results in order, ``function(group)`` giving those of a group: the items split
    into ``workers`` contiguous groups of about equal total size (:func:`split_evenly`), run by
    :func:`forked_map`."""
    return [result for part in forked_map(function, split_evenly(items, workers, sizes)) for result in part]


def _why_not_fork() -> str | None:
    if "fork" not in multiprocessing.get_all_start_methods():
        return "this platform cannot fork"
    if multiprocessing.current_process().daemon:
        return "this is a daemonic process, which may not start processes"
    return None


def _run_child(function: Callable, group, send) -> None:
    try:
        send.send(("ok", function(group)))
    except BaseException as error:  # noqa: BLE001 - any failure is the parent's to raise
        try:
            send.send(("error", error))
        except Exception:  # noqa: BLE001 - an exception that cannot be pickled: its text
            send.send(("error", RuntimeError(f"in a worker process:\n{traceback.format_exc()}")))
    finally:
        send.close()


def split_evenly(items: Sequence, n_groups: int, sizes: Sequence[float] | None = None) -> list[list]:
    """Items in at most n_groups non-empty contiguous groups of about equal total size (``sizes``
    per item, e.g. frames; default 1 each)."""
    items = list(items)
    n = max(1, min(n_groups, len(items)))
    sizes = np.ones(len(items)) if sizes is None else np.asarray(sizes, float)
    ends = np.cumsum(sizes)
    # cut where the cumulative size comes nearest to each k / n of the total, every group non-empty
    cuts = [0]
    for k in range(1, n):
        target = ends[-1] * k / n
        at = int(np.searchsorted(ends, target))  # ends[at] >= target: cut after item at, or before it
        at = at if at > 0 and target - ends[at - 1] < ends[at] - target else at + 1
        cuts.append(min(max(at, cuts[-1] + 1), len(items) - (n - k)))
    cuts.append(len(items))
    return [items[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
