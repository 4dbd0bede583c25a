"""``python -m hkmatch``: the same command line as ``hkmatch``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
