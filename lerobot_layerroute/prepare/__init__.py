"""``lerobot-layerroute-prepare``: a published LeRobot v2.0/v2.1 dataset folder -> LeRobot v3.0, offline.

Issue 20: Bridge and Fractal (``IPEC-COMMUNITY/*_lerobot``) and the RoboCasa-GR1 folders of GR00T's
X-Embodiment-Sim set are v2.0; LeRobot 0.6.1 reads v3.0 only, its v2.1 -> v3.0 converter refuses v2.0
and its quantile script pushes to the Hub. One module per job:

* :mod:`.layout`: the version and layout check (v2.0/v2.1 in; anything else one clear error);
* :mod:`.scan`: every episode's files present and readable (``--skip_broken``);
* :mod:`.cameras`: ``--cameras``; :mod:`.tasks`: the task text (annotation column or ``task_index``);
* :mod:`.columns`: float64 -> float32, LeRobot's columns rebuilt; :mod:`.staging`: the v2.1 stage;
* :mod:`.episode_stats`: v2.0 -> v2.1's per-episode statistics (parquet and videos, pyav);
* :mod:`.convert`: LeRobot's own v2.1 -> v3.0 converter on local folders;
* :mod:`.quantiles`: the statistics pi0.5's quantile modes need, written locally;
* :mod:`.record`, :mod:`.summary`, :mod:`.pipeline`, :mod:`.cli`.
"""

from .config import PrepareConfig
from .errors import PrepareError
from .pipeline import prepare_dataset
from .summary import PrepareSummary

__all__ = ["PrepareConfig", "PrepareError", "PrepareSummary", "prepare_dataset"]
