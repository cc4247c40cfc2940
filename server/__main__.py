"""``python -m server`` is ``hrn``."""

import sys

from server.cli import main

# Guarded: a worker process (multiprocessing's forkserver) imports the main module again.
if __name__ == "__main__":
    sys.exit(main())
