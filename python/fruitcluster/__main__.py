"""``python -m fruitcluster``: the same as the ``fruitcluster`` command."""

import sys

from .cli import main

sys.exit(main())
