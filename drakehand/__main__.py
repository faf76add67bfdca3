"""``python -m drakehand`` and the ``drakehand`` command: the command line (``drakehand.cli``).

Ctrl-C while the command line's modules load is noted and answered once they have loaded (exit
130, no traceback): a module interrupted in its import (Drake's compiled ones log it) is not left
half-initialised.
"""

import sys

from drakehand.base.ctrl_c import ctrl_c_deferred


def run() -> int:
    """The ``drakehand`` command (the console script's entry point)."""
    with ctrl_c_deferred() as interrupted:
        from drakehand.cli import main
    if interrupted:
        print("drakehand: interrupted", file=sys.stderr)
        return 130
    return main()


if __name__ == "__main__":  # not when a spawned worker process (dask, multiprocessing) imports it
    sys.exit(run())
