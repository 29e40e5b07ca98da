"""``python -m lerobot_layerroute.prepare``: the same as ``lerobot-layerroute-prepare``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
