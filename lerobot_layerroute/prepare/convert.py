"""LeRobot's own v2.1 -> v3.0 conversion (``lerobot.scripts.convert_dataset_v21_to_v30``), on local
folders only: its phase functions are called one by one with the stage as ``root`` and the new folder
as ``new_root``; its ``convert_dataset`` is not (it moves folders around ``root`` and may reach the Hub)."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

#: LeRobot warns that v2.1's ``total_chunks``/``total_videos`` are unknown to v3.0 each time it reads
#: the stage's info; the converter drops them itself.
_INFO_LOGGER = "lerobot.datasets.utils"


@contextlib.contextmanager
def _quiet_info_warnings():
    logger = logging.getLogger(_INFO_LOGGER)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def convert_stage(stage: Path, target: Path, data_file_size_in_mb: int, video_file_size_in_mb: int) -> None:
    """Write the v3.0 dataset of the v2.1 ``stage`` into ``target`` (info, tasks, data, videos, episodes, stats)."""
    from lerobot.scripts import convert_dataset_v21_to_v30 as v30

    target.mkdir(parents=True, exist_ok=True)
    with _quiet_info_warnings():
        v30.convert_info(stage, target, data_file_size_in_mb, video_file_size_in_mb)
        v30.convert_tasks(stage, target)
        episodes = v30.convert_data(stage, target, data_file_size_in_mb)
        videos = v30.convert_videos(stage, target, video_file_size_in_mb)
        v30.convert_episodes_metadata(stage, target, episodes, videos)
