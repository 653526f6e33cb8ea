"""``python -m mi_bezier``: the ``mi-bezier`` command line (see :mod:`mi_bezier.cli`)."""

import sys

from .cli import main

sys.exit(main())
