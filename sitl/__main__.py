"""``python -m sitl ARGS...``: the same as ``gcs-formation sitl ARGS...``."""

import sys

from sitl.launcher import main

sys.exit(main())
