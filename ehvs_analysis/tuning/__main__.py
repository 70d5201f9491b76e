"""``python -m ehvs_analysis.tuning``: the report's tuning study (see `study`)."""

import sys

from .study import main

if __name__ == "__main__":
    sys.exit(main())
