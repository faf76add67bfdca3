"""Ctrl-C noted instead of raised while a block runs: a compiled module (pydrake) interrupted in
its initialisation logs the interruption as a failure of its own and is left half-initialised.
Only the standard library is imported here (the command line defers Ctrl-C before anything heavy
has loaded)."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def ctrl_c_deferred() -> Iterator[list]:
    """Inside, Ctrl-C appends True to the list yielded instead of raising; in the main thread only
    (elsewhere Python delivers no signal, and the list stays empty)."""
    noted: list = []
    if threading.current_thread() is not threading.main_thread():
        yield noted
        return
    previous = signal.signal(signal.SIGINT, lambda *_: noted.append(True))
    try:
        yield noted
    finally:
        signal.signal(signal.SIGINT, previous)
