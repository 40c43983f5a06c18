"""``python -m tsm_sim.study``: the ``tsm-study`` command line."""

import sys

from .cli import main

sys.exit(main())
