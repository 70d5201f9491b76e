"""``python -m ehvs_analysis.tuning``: every family tuned in turn into one tuning.json (see `study`)."""

import sys

from .study import main

if __name__ == "__main__":
    sys.exit(main())
