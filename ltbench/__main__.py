"""``python -m ltbench`` (and ``torchrun -m ltbench train ...``): the command line."""

import sys

from ltbench.cli.main import main

sys.exit(main())
