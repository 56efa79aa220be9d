"""``python -m qcsane``: the ``qcsane`` command."""

import sys

from qcsane.cli import main

sys.exit(main())
