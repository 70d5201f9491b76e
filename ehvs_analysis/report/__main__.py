"""``python -m ehvs_analysis.report simulate|analyze|write``: the report pipeline's stages."""

import sys

from .pipeline import main

sys.exit(main())
