"""``python -m drakehand``: the command line."""

import sys

from drakehand.cli import main

if __name__ == "__main__":  # not when a spawned worker process (dask, multiprocessing) imports it
    sys.exit(main())
