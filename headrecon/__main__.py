"""``python -m headrecon``: the same as the ``headrecon`` command."""

import sys

from .cli.main import main

sys.exit(main())
