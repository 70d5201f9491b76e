"""``python -m ehvs_analysis`` runs the ``ehvs`` command line."""

import sys

from .cli import main

sys.exit(main())
