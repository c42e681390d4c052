"""``python -m marl_lookahead`` runs the console script."""

import sys

from marl_lookahead.cli import main

sys.exit(main())
