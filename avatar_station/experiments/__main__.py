"""``python -m avatar_station.experiments``: the same as ``mmt-experiment``."""

import sys

from avatar_station.experiments.cli import main

sys.exit(main())
