"""``python -m piezo_hil.cli``: the ``piezo-hil`` command."""

import sys

from piezo_hil.cli import main

sys.exit(main())
