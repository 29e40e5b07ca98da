"""``prepare_dataset``: one LeRobot v2.0/v2.1 folder -> a LeRobot v3.0 folder, offline (issue 20).

Phases (a progress bar each): check every episode's files and tasks; write the v2.1 stage (kept
episodes renumbered, float32, kept cameras, LeRobot's columns rebuilt, the task from the annotation
column); per-episode video statistics; LeRobot's own v2.1 -> v3.0 conversion; the dataset's
statistics with every quantile pi0.5 needs. The result is built next to ``output_dir`` and moved
into place only when complete; nothing is pushed anywhere.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .cameras import select_cameras
from .columns import FeaturePlan, plan_features, rewrite_table
from .config import PrepareConfig
from .convert import convert_stage
from .episode_stats import image_stats, numeric_stats, video_stats, write_episodes_stats
from .errors import PrepareError
from .layout import SourceLayout, detect_layout
from .quantiles import write_dataset_stats
from .record import make_record, read_record, same_preparation, source_fingerprint, write_record
from .scan import BrokenEpisode, EpisodeFiles, check_broken, scan_episode
from .staging import video_features, write_episode, write_meta
from .summary import PrepareSummary
from .tasks import TaskSource, TaskTable, annotation_ids, build_task_table, choose_task_source, frame_task_ids

logger = logging.getLogger(__name__)
WORK_SUFFIX = ".prepare-tmp"


def _check_paths(source: Path, target: Path) -> None:
    if source == target or source in target.parents or target in source.parents:
        raise PrepareError(
            f"--output_dir={target} and --input_dir={source} overlap; write the v3.0 copy to a folder of its own."
        )
    if target.exists() and not target.is_dir():
        raise PrepareError(f"--output_dir={target} is a file, not a folder.")


def _check_target(target: Path, overwrite: bool, record: dict | None) -> None:
    if overwrite or not target.is_dir() or not any(target.iterdir()):
        return
    why = (
        f"it was prepared from {record.get('source')} with other flags, or that source has changed"
        if record is not None
        else "it is not a folder this command prepared"
    )
    raise PrepareError(f"--output_dir={target} is not empty ({why}); pass --overwrite=true to replace it.")


def _check_episodes(
    layout: SourceLayout, cameras: list[str], source: TaskSource
) -> tuple[list[EpisodeFiles], list[BrokenEpisode], set[int]]:
    """Phase 1: every episode's files and tasks; the source task indices the kept frames use."""
    kept, broken, used = [], [], set()
    for episode in tqdm(layout.episodes, desc="check episodes", unit="episode"):
        found, table = scan_episode(layout, episode, cameras)
        if isinstance(found, BrokenEpisode):
            broken.append(found)
            continue
        relative = layout.relative(found.data)
        used.update(np.unique(frame_task_ids(layout, table, episode, source, relative)).tolist())
        for ids in annotation_ids(layout, table, source).values():
            used.update(np.unique(ids).tolist())
        kept.append(found)
    return kept, broken, used


def _stage_episodes(
    layout: SourceLayout,
    kept: list[EpisodeFiles],
    cameras: list[str],
    source: TaskSource,
    table_map: TaskTable,
    stage: Path,
) -> tuple[FeaturePlan, list[dict], list[dict], set[int]]:
    """Phase 2: the stage's data files (and linked videos), episodes.jsonl rows and numeric stats."""
    import pyarrow.parquet as pq

    by_index = {int(e["episode_index"]): e for e in layout.episodes}
    plan: FeaturePlan | None = None
    rows, stats, used, offset = [], [], set(), 0
    for new_index, files in enumerate(tqdm(kept, desc="write v2.1 stage", unit="episode")):
        table = pq.read_table(files.data)
        relative = layout.relative(files.data)
        if plan is None:
            plan = plan_features(layout.features, cameras, table, relative)
        episode = by_index[files.source_index]
        task_index = table_map.remap(frame_task_ids(layout, table, episode, source, relative))
        annotations = {c: table_map.remap(ids) for c, ids in annotation_ids(layout, table, source).items()}
        out = rewrite_table(
            table,
            plan,
            episode_index=new_index,
            offset=offset,
            fps=layout.fps,
            task_index=task_index,
            annotations=annotations,
            data_file=relative,
        )
        write_episode(stage, new_index, out, files.videos)
        order = list(dict.fromkeys(task_index.tolist()))
        used.update(order)
        rows.append(
            {
                "episode_index": new_index,
                "tasks": [table_map.strings[i] for i in order],
                "length": out.num_rows,
            }
        )
        episode_stats = numeric_stats(out, plan.features)
        for key, ft in plan.features.items():
            if ft["dtype"] == "image":
                episode_stats[key] = image_stats(out, key)
        stats.append(episode_stats)
        offset += out.num_rows
    assert plan is not None  # check_broken leaves at least one episode
    return plan, rows, stats, used


def _video_stats(layout: SourceLayout, kept: list[EpisodeFiles], rows: list[dict], stats: list[dict]) -> None:
    """Phase 3: each kept camera's per-episode stats, decoded from its video (pyav)."""
    jobs = [(i, key, path) for i, files in enumerate(kept) for key, path in files.videos.items()]
    if not jobs:
        return
    for i, key, path in tqdm(jobs, desc="decode videos for stats", unit="video"):
        stats[i][key] = video_stats(path, np.arange(rows[i]["length"]), layout.fps)


def _describe(meta, plan: FeaturePlan) -> tuple[dict[str, str], dict[str, str]]:
    cameras, dtypes = {}, {}
    for key, ft in meta.features.items():
        if ft["dtype"] == "video":
            info = ft.get("info") or {}
            cameras[key] = (
                f"{info.get('video.height')}x{info.get('video.width')} {info.get('video.codec')} video"
            )
        elif ft["dtype"] == "image":
            cameras[key] = f"{ft['shape'][0]}x{ft['shape'][1]} image"
        else:
            dtypes[key] = f"{ft['dtype']}{list(ft['shape'])}"
    return cameras, dtypes


def _build(cfg: PrepareConfig, layout: SourceLayout, cameras: list[str], work: Path) -> PrepareSummary:
    from lerobot.datasets import LeRobotDatasetMetadata

    stage, out = work / "v2.1", work / "v3.0"
    source = choose_task_source(layout, cfg.task_from)
    kept, broken, used = _check_episodes(layout, cameras, source)
    check_broken(layout, broken, len(kept), cfg.skip_broken)
    table_map = build_task_table(layout, used)
    plan, rows, stats, prompts = _stage_episodes(layout, kept, cameras, source, table_map, stage)
    video_features(plan, kept[0].videos)
    write_meta(stage, layout, plan, table_map.strings, rows)
    _video_stats(layout, kept, rows, stats)
    write_episodes_stats(stage, stats)
    logger.info("LeRobot's v2.1 -> v3.0 conversion of the stage")
    convert_stage(stage, out, cfg.data_file_size_in_mb, cfg.video_file_size_in_mb)
    write_dataset_stats(out, plan.features)
    meta = LeRobotDatasetMetadata(f"local/{cfg.output_path.name}", root=out)
    cameras_out, dtypes = _describe(meta, plan)
    return PrepareSummary(
        input_dir=str(layout.root),
        output_dir=str(cfg.output_path),
        source_version=layout.version,
        episodes=meta.total_episodes,
        frames=meta.total_frames,
        cameras=cameras_out,
        dtypes=dtypes,
        task_source=str(source),
        tasks=len(prompts),
        task_table=len(table_map.strings),
        dropped_cameras=[k for k in layout.camera_keys if k not in cameras],
        cast_to_float32=plan.cast,
        rebuilt_columns=plan.rebuilt,
        added_columns=plan.added,
        dropped_columns=[k for k in plan.dropped if k not in layout.camera_keys],
        skipped=[str(b) for b in broken],
    )


def prepare_dataset(cfg: PrepareConfig) -> PrepareSummary:
    """Prepare ``cfg.input_dir`` into ``cfg.output_dir``; :class:`PrepareError` names what is wrong."""
    start = time.monotonic()
    source, target = cfg.input_path, cfg.output_path
    _check_paths(source, target)
    layout = detect_layout(source)
    cameras = select_cameras(layout, cfg.camera_list())
    options = {**cfg.options(), "cameras": cameras}  # resolved: `image_0` and its full key are one choice
    fingerprint = source_fingerprint(source)
    record = read_record(target) if target.is_dir() else None
    if not cfg.overwrite and same_preparation(record, source, options, fingerprint):
        return PrepareSummary.from_dict(record["summary"], up_to_date=True)
    _check_target(target, cfg.overwrite, record)
    work = target.parent / f".{target.name}{WORK_SUFFIX}"
    if work.exists():
        shutil.rmtree(work)
    try:
        summary = _build(cfg, layout, cameras, work)
        built = work / "v3.0"
        write_record(built, make_record(source, options, fingerprint, summary.to_dict()))
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        built.rename(target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary.seconds = time.monotonic() - start
    return summary
