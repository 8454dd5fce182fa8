"""``python -m pipeline.cli``: the ``whip`` command."""

import sys

from pipeline.cli import main

sys.exit(main())
