"""``python -m qcsane.reference --env ID ...``: train the reference QC_SANE (the parser lives in the CLI package)."""

import sys

from qcsane.cli.reference import main

sys.exit(main())
