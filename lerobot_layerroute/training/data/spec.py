"""The mixture file (``--dataset.mixture=recipes/mixtures/NAME.yaml``): its schema and its checks.

A mixture file (YAML, parsed by draccus into :class:`MixtureConfig`) lists LeRobot datasets::

    name: simplerenv_bridge_rt1
    stats_merge: min_max                  # how a stats_group merges its sources' statistics
    sources:
      - repo_id: IPEC-COMMUNITY/bridge_orig_lerobot
        name: bridge                      # default: the last part of root, else of repo_id
        weight: 1.0                       # default 1: equal source probability
        cameras: [observation.images.image_0]   # keep list (source names), before renaming
        rename_map: {observation.images.image_0: observation.images.primary}
        stats_group: oxe_bridge           # default: the source's name
      - repo_id: IPEC-COMMUNITY/fractal20220817_data_lerobot
        name: fractal
        rename_map: {observation.images.image: observation.images.primary}
        episodes: [0, 1, 2]               # optional episode selection
        task_from: annotation.human.coarse_action   # optional: an int64 column indexing meta/tasks

Per source, ``cameras`` keeps only the listed cameras (the source's own names, applied before
``rename_map``; the others are removed from the LeRobot dataset's features, so they are never
decoded and never join the mixture's cameras) and ``task_from`` names an int64 annotation
column whose values index ``meta/tasks``: its text becomes the frame's ``task`` (GR00T's
``annotation.human.coarse_action``, where ``task_index`` 0 is the empty string).

**Statistics groups** (issue 21): the sources of one ``stats_group`` (default: the source's
name) share statistics, merged by ``stats_merge`` (:mod:`.stats`, StarVLA's rule by default);
the checkpoint keys them by group (``--policy.norm_source=GROUP``, StarVLA's ``unnorm_key``:
``oxe_bridge``, ``oxe_rt1``, ``gr1``). Sampling weights and ``data/share/<source>`` stay per
source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import TrainerSetupError
from .stats import STATS_MERGE

if TYPE_CHECKING:
    from ..config import TrainConfig


class MixtureError(TrainerSetupError):
    """The mixture file is unreadable or describes an impossible mixture."""


class MixtureFeatureError(MixtureError):
    """A source's features cannot be mapped onto the policy's (named: source, key, shapes)."""


# --------------------------------------------------------------------------- the file
@dataclass
class MixtureSourceConfig:
    """One dataset of a mixture."""

    #: Hub id of the LeRobot dataset (also where the LeRobot cache keeps it).
    repo_id: str = ""
    #: Local directory of the dataset; relative: under ``--dataset.root``. Default:
    #: ``--dataset.root/<repo_id>`` when ``--dataset.root`` is given, else the LeRobot cache.
    root: str | None = None
    #: Name in logs (``data/share/<name>``) and errors; default: the last part of ``root``,
    #: else of ``repo_id``.
    name: str | None = None
    #: Relative sampling weight: the source is drawn with probability weight / sum of weights.
    weight: float = 1.0
    #: Cameras to keep (the source's own keys, before ``rename_map``); None: all. The others are
    #: never decoded.
    cameras: list[str] | None = None
    #: The source's feature names -> the policy's (e.g. its camera onto ``observation.images.primary``).
    rename_map: dict[str, str] = field(default_factory=dict)
    #: Episode indices to train on (None: all).
    episodes: list[int] | None = None
    #: An int64 column whose values index ``meta/tasks``: the frame's task text (None: ``task_index``).
    task_from: str | None = None
    #: The statistics this source is normalised with and the checkpoint keys
    #: (``--policy.norm_source``): sources of one group share merged statistics. Default: ``name``.
    stats_group: str | None = None
    revision: str | None = None


@dataclass
class MixtureConfig:
    """A ``--dataset.mixture`` file: the sources, an optional name and the statistics-group merge rule."""

    sources: list[MixtureSourceConfig] = field(default_factory=list)
    name: str | None = None
    #: How a ``stats_group``'s statistics are merged from its sources' (:mod:`.stats`):
    #: ``min_max`` (StarVLA's default), ``weighted_average`` (StarVLA's other) or ``frames``
    #: (LeRobot's ``aggregate_stats``).
    stats_merge: str = STATS_MERGE[0]


def load_mixture_config(path: str | Path) -> MixtureConfig:
    """Parse a mixture YAML file (draccus) and check it."""
    import draccus

    path = Path(path)
    if not path.is_file():
        raise MixtureError(f"--dataset.mixture={path}: no such file.")
    try:
        with open(path) as f:
            mixture = draccus.load(MixtureConfig, f)
    except Exception as e:  # draccus / YAML errors
        raise MixtureError(f"--dataset.mixture={path} is not a valid mixture file: {e}") from e
    if not mixture.sources:
        raise MixtureError(f"--dataset.mixture={path} lists no sources.")
    if mixture.stats_merge not in STATS_MERGE:
        raise MixtureError(
            f"--dataset.mixture={path}: stats_merge={mixture.stats_merge!r} is not one of {', '.join(STATS_MERGE)}."
        )
    for i, src in enumerate(mixture.sources):
        if not src.repo_id:
            raise MixtureError(f"--dataset.mixture={path}: source {i} has no repo_id.")
        if not (src.weight > 0 and math.isfinite(src.weight)):
            raise MixtureError(
                f"--dataset.mixture={path}: source {i} ({src.repo_id}) has weight {src.weight}."
            )
        if src.cameras is not None and (not src.cameras or len(set(src.cameras)) != len(src.cameras)):
            raise MixtureError(
                f"--dataset.mixture={path}: source {i} ({src.repo_id}) has cameras {src.cameras}; "
                "list each camera to keep once (omit `cameras:` to keep all)."
            )
    return mixture


def is_mixture(cfg: TrainConfig) -> bool:
    """Whether the run trains on a ``--dataset.mixture``."""
    return getattr(cfg.dataset, "mixture", None) is not None
