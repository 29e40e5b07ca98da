"""``python -m lerobot_layerroute.ablate``: the same as ``lerobot-layerroute-ablate``."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
