"""``python -m inertial_gateway``: the command line (`cli.main`)."""

import sys

from .cli import main

sys.exit(main())
