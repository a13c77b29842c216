"""``python -m avln ...``: the ``avln`` command without the console script (e.g. from a source checkout)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
