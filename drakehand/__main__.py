"""``python -m drakehand`` and the ``drakehand`` command: the command line (``drakehand.cli``).

Ctrl-C while the command line's modules load is noted and answered once they have loaded (exit
130, no traceback): a module interrupted in its import (Drake's compiled ones log it) is not left
half-initialised.
"""

import signal
import sys
import threading


def run() -> int:
    """The ``drakehand`` command (the console script's entry point)."""
    noted = []
    deferred = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, lambda *_: noted.append(True)) if deferred else None
    try:
        from drakehand.cli import main
    finally:
        if deferred:
            signal.signal(signal.SIGINT, previous)
    if noted:
        print("drakehand: interrupted", file=sys.stderr)
        return 130
    return main()


if __name__ == "__main__":  # not when a spawned worker process (dask, multiprocessing) imports it
    sys.exit(run())
