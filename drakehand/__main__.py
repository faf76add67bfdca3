"""``python -m drakehand``: the command line."""

import sys

from drakehand.cli import main

sys.exit(main())
