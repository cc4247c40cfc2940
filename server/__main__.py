"""``python -m server`` is ``hrn``."""

import sys

from server.cli import main

sys.exit(main())
