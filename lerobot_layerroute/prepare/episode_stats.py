"""Per-episode statistics, the ``meta/episodes_stats.jsonl`` that v2.1 adds to v2.0 (issue 20).

LeRobot 0.6.1 removed its v2.0 -> v2.1 converter; its v2.1 -> v3.0 converter needs these. They are
computed the way LeRobot computes them when it records (``compute_episode_stats``,
``get_feature_stats``: min, max, mean, std, count and the quantiles q01..q99): numeric columns over
every frame, cameras over LeRobot's frame sample (``sample_indices``), decoded with LeRobot's own
``decode_video_frames`` (pyav) and reduced per channel to [0, 1] like ``compute_episode_stats``.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .columns import column_array

#: Where v2.1 keeps them.
EPISODES_STATS = "meta/episodes_stats.jsonl"
#: Video frames are looked up within half a frame of ``frame_index / fps``.
TOLERANCE_FRAMES = 0.5
_NOT_NUMERIC = ("video", "image", "string", "language")


def numeric_stats(table, features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """Stats of every numeric column of one episode's (output) table."""
    from lerobot.datasets.compute_stats import compute_episode_stats

    data = {
        key: column_array(table, key)
        for key, ft in features.items()
        if ft["dtype"] not in _NOT_NUMERIC and key in table.column_names
    }
    return compute_episode_stats(data, {key: features[key] for key in data})


def _visual_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """(N, C, H, W) uint8 frames -> per-channel stats in [0, 1], shaped (C, 1, 1), as LeRobot does."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats

    frames = np.stack([auto_downsample_height_width(frame) for frame in frames])
    stats = get_feature_stats(frames, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def video_stats(path: Path, frame_index: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """Stats of one episode's video over LeRobot's frame sample, decoded with pyav."""
    from lerobot.datasets.compute_stats import sample_indices
    from lerobot.datasets.video_utils import decode_video_frames

    timestamps = [float(frame_index[i]) / fps for i in sample_indices(len(frame_index))]
    frames = decode_video_frames(
        path, timestamps, tolerance_s=TOLERANCE_FRAMES / fps, backend="pyav", return_uint8=True
    )
    return _visual_stats(frames.numpy())


def image_stats(table, key: str) -> dict[str, np.ndarray]:
    """Stats of a parquet image column (``{bytes, path}`` structs) over LeRobot's frame sample."""
    from lerobot.datasets.compute_stats import sample_indices
    from PIL import Image

    rows = table.column(key).to_pylist()
    images = []
    for i in sample_indices(len(rows)):
        with Image.open(io.BytesIO(rows[i]["bytes"])) as image:
            images.append(np.asarray(image.convert("RGB")).transpose(2, 0, 1))
    return _visual_stats(np.stack(images))


def write_episodes_stats(root: Path, per_episode: list[dict]) -> None:
    """``meta/episodes_stats.jsonl``: one ``{"episode_index", "stats"}`` line per episode."""
    from lerobot.datasets.utils import serialize_dict

    lines = [json.dumps({"episode_index": i, "stats": serialize_dict(s)}) for i, s in enumerate(per_episode)]
    (root / EPISODES_STATS).write_text("".join(line + "\n" for line in lines))
