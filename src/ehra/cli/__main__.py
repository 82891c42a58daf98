"""``python -m ehra.cli ARGS``: the ``ehra`` command."""

import sys

from . import main

sys.exit(main())
