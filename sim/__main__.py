"""``python -m sim`` is the ``safesec`` command line (:mod:`sim.program.cli`)."""

import sys

from sim.program.cli import main

sys.exit(main())
