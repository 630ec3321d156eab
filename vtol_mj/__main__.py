"""``python -m vtol_mj``: the command line (:mod:`vtol_mj.cli`)."""

import sys

from .cli import main

sys.exit(main())
