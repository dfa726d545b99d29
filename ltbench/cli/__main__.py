"""``python -m ltbench.cli``: the ``ltbench`` command line."""

import sys

from ltbench.cli.main import main

sys.exit(main())
