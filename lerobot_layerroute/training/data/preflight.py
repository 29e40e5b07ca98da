"""The data pre-flight (training and ``--dry-run``), run before anything is built.

* :func:`check_dataset_available`: a mixture's sources are checked always: their metadata is
  read, their features harmonised and every source held to :mod:`.checks` (v3.0 layout,
  statistics for what the policy normalises, readable data files, existing videos of the kept
  cameras, non-empty tasks). One ``--dataset.repo_id`` dataset gets the same checks when it is
  on disk (``--dataset.root`` or the LeRobot cache); offline it must be.
* :func:`check_resume_data`: a checkpoint's data state against the configured data (issue 22,
  item 10): resuming with another mixture is refused here, with the loader's own error
  (:func:`~.loader.check_resume_sources`), before the dataset or the policy is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import DatasetUnavailableError
from .checks import INFO_FILE, check_format, check_stats, check_tasks, check_videos, data_files
from .loader import check_resume_sources
from .metadata import MixtureMetadata, build_mixture_metadata
from .paths import hub_offline
from .sampler import metadata_fingerprint
from .spec import is_mixture

if TYPE_CHECKING:
    from ..config import TrainConfig


def check_mixture_files(cfg: TrainConfig, meta: MixtureMetadata) -> None:
    """Every source's data files (and its kept cameras' videos, and its tasks) are readable:
    :class:`~..errors.DatasetCheckError` naming the source and the file. Sources read from the
    LeRobot cache while online are left to LeRobot's download."""
    for src, source_meta in zip(meta.sources, meta.source_metas, strict=True):
        if src.root is None and not hub_offline():
            continue
        files = data_files(src.label, source_meta, src.episodes)
        videos = [
            k for k in source_meta.video_keys if src.rename_map.get(k, k) in meta.own_features(src.index)
        ]
        check_videos(src.label, source_meta, src.episodes, videos)
        check_tasks(src.label, source_meta, files, src.task_from)


def check_dataset_available(cfg: TrainConfig) -> None:
    """The pre-flight of the data (see the module docstring)."""
    if is_mixture(cfg):
        check_mixture_files(cfg, build_mixture_metadata(cfg))
        return
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.utils.constants import HF_LEROBOT_HOME

    repo_id = cfg.dataset.repo_id
    root = Path(cfg.dataset.root) if cfg.dataset.root else Path(HF_LEROBOT_HOME) / repo_id
    label = f"Dataset --dataset.repo_id={repo_id} ({root})"
    if cfg.dataset.root or (root / INFO_FILE).is_file():
        check_format(label, root)
    local = (root / INFO_FILE).is_file()
    if not local and not hub_offline():
        return  # LeRobot downloads it
    try:
        meta = LeRobotDatasetMetadata(repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    except Exception as e:  # LeRobot raises hub errors, FileNotFoundError, ... depending on the case
        where = (
            f"--dataset.root={cfg.dataset.root}"
            if cfg.dataset.root
            else "the LeRobot cache ($HF_LEROBOT_HOME)"
        )
        raise DatasetUnavailableError(
            f"Dataset --dataset.repo_id={repo_id} is not available locally ({where} holds no "
            f"meta/info.json for it) and HF_HUB_OFFLINE=1 forbids downloading it. Point "
            f"--dataset.root at a local copy, or unset HF_HUB_OFFLINE. ({type(e).__name__}: {e})"
        ) from e
    norm_map = getattr(cfg.policy, "normalization_mapping", None) or {}
    check_stats(label, Path(meta.root), meta.stats, meta.features, norm_map)
    if cfg.dataset.root or hub_offline():  # what LeRobot would not download
        files = data_files(label, meta, cfg.dataset.episodes)
        check_videos(label, meta, cfg.dataset.episodes, meta.video_keys)
        check_tasks(label, meta, files, None)


def check_resume_data(cfg: TrainConfig, saved: dict[str, Any] | None) -> None:
    """A checkpoint's data state (``trainer_state.json``'s ``data``: the loader's
    ``state_dict``) against the configured data, from metadata alone: a mixture must be the
    one the checkpoint drew from (the sources, their probabilities and usable frames)."""
    if not is_mixture(cfg):
        return
    now = metadata_fingerprint(build_mixture_metadata(cfg), getattr(cfg.policy, "drop_n_last_frames", 0))
    check_resume_sources((saved or {}).get("sources"), now)
