"""``lerobot-layerroute-prepare --input_dir=SRC --output_dir=DST [--cameras=KEY,...] [--skip_broken=true]``.

Turns one published LeRobot v2.0 or v2.1 dataset folder into a LeRobot v3.0 folder that
``lerobot-train`` / ``lerobot-layerroute-train`` read with ``--dataset.root=DST``, offline: per-episode
statistics, LeRobot's own v2.1 -> v3.0 conversion, q01/q99 (and every statistic pi0.5 needs), float32,
the task text from the annotation column GR00T's ``meta/modality.json`` names. Flags:
:class:`~lerobot_layerroute.prepare.config.PrepareConfig`.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from .config import PrepareConfig
from .errors import PrepareError

PROG = "lerobot-layerroute-prepare"


def parse_config(argv: Sequence[str] | None = None) -> PrepareConfig:
    """Parse the flags (draccus); a bad flag exits with draccus's message."""
    import draccus

    args = list(sys.argv[1:] if argv is None else argv)
    try:
        return draccus.parse(PrepareConfig, args=args)
    except draccus.utils.ParsingError as e:
        raise SystemExit(f"{PROG}: {e}") from e


def main(argv: Sequence[str] | None = None) -> int:
    from lerobot_layerroute.logs import install_log_filters

    from .pipeline import prepare_dataset

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    install_log_filters()
    cfg = parse_config(argv)
    try:
        summary = prepare_dataset(cfg)
    except PrepareError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    print(f"[prepare] {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
