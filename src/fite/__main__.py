"""``python -m fite``: the same as the ``fite`` command."""

import sys

from fite.cli import main

sys.exit(main())
