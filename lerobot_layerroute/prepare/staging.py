"""The v2.1 stage: the kept episodes, renumbered from 0, in the exact layout LeRobot's v2.1 -> v3.0
converter reads (``meta/info.json`` v2.1, ``tasks.jsonl``, ``episodes.jsonl``, ``episodes_stats.jsonl``,
one parquet file per episode, one mp4 per episode and kept camera, hard-linked where possible)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from .columns import FeaturePlan
from .layout import SourceLayout

STAGE_VERSION = "v2.1"
#: LeRobot's v2.x path templates (``convert_dataset_v21_to_v30`` globs ``data/*/*.parquet``).
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
CHUNKS_SIZE = 1000


def _chunk(index: int) -> int:
    return index // CHUNKS_SIZE


def data_path(stage: Path, index: int) -> Path:
    return stage / DATA_PATH.format(episode_chunk=_chunk(index), episode_index=index)


def video_path(stage: Path, key: str, index: int) -> Path:
    return stage / VIDEO_PATH.format(episode_chunk=_chunk(index), video_key=key, episode_index=index)


def _link_or_copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:  # another file system, or links not allowed
        shutil.copyfile(source, target)


def write_episode(stage: Path, index: int, table, videos: dict[str, Path]) -> None:
    """One kept episode's parquet file (written) and videos (linked) under its new index."""
    import pyarrow.parquet as pq

    path = data_path(stage, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    for key, source in videos.items():
        _link_or_copy(source, video_path(stage, key, index))


def video_features(plan: FeaturePlan, first_videos: dict[str, Path]) -> None:
    """Give each kept video feature LeRobot's ``info`` dict (GR00T writes ``video_info``), the values
    read from its first file winning over the published ones."""
    from lerobot.datasets.video_utils import get_video_info

    for key, path in first_videos.items():
        ft = plan.features[key]
        published = {**(ft.pop("video_info", None) or {}), **(ft.get("info") or {})}
        ft["info"] = {**published, **get_video_info(path)}
        ft["shape"] = [ft["info"]["video.height"], ft["info"]["video.width"], ft["shape"][-1]]


def write_meta(
    stage: Path,
    layout: SourceLayout,
    plan: FeaturePlan,
    tasks: list[str],
    episodes: list[dict],
) -> None:
    """``meta/info.json`` (v2.1), ``meta/tasks.jsonl`` and ``meta/episodes.jsonl`` of the stage."""
    meta = stage / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    videos = [k for k, ft in plan.features.items() if ft["dtype"] == "video"]
    fps = layout.fps
    info = {
        "codebase_version": STAGE_VERSION,
        "robot_type": layout.info.get("robot_type"),
        "total_episodes": len(episodes),
        "total_frames": sum(e["length"] for e in episodes),
        "total_tasks": len(tasks),
        "total_videos": len(episodes) * len(videos),
        "total_chunks": _chunk(len(episodes) - 1) + 1,
        "chunks_size": CHUNKS_SIZE,
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": plan.features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
    )
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
