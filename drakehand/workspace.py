"""Arrays a hot loop keeps from one call to the next (e.g. an LM fit's linearisations), so that
their memory is reused: the process's own pages already, none to fault in afresh. A workspace is a
plain dict owned by the caller; what a call writes into it is valid until the next call with it."""

from __future__ import annotations

import numpy as np


def scratch(workspace: dict | None, key, shape: tuple, zero: bool = False, dtype=np.float64) -> np.ndarray:
    """An array of ``shape`` and ``dtype`` for temporary use: the workspace's under ``key`` when it
    has that shape and type, else a new one kept there (without a workspace: a new one); zeroed with
    ``zero`` (new ones always are)."""
    if workspace is None:
        return np.zeros(shape, dtype)
    a = workspace.get(key)
    if a is None or a.shape != shape or a.dtype != dtype:
        a = workspace[key] = np.zeros(shape, dtype)
    elif zero:
        a.fill(0.0)
    return a
