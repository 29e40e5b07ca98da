"""Check every episode's files before anything is written: present, readable, long enough.

A data file that is missing or does not read (a truncated download, a bad parquet footer), a frame
count that disagrees with ``meta/episodes.jsonl``, a video of a kept camera that is missing, does not
open or is shorter than its episode: the episode is broken. :func:`check_broken` makes that an error
naming every such file, or (``--skip_broken``) leaves them out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .errors import PrepareError
from .layout import SourceLayout

#: How much shorter than ``frames / fps`` a video may be (half a frame: container rounding).
VIDEO_SLACK_FRAMES = 0.5
MAX_LISTED = 10


@dataclass
class EpisodeFiles:
    """One readable episode: its source index, frame count, data file and kept cameras' videos."""

    source_index: int
    frames: int
    data: Path
    videos: dict[str, Path] = field(default_factory=dict)


@dataclass
class BrokenEpisode:
    source_index: int
    file: str
    reason: str

    def __str__(self) -> str:
        return f"episode {self.source_index}: {self.file}: {self.reason}"


def _read_data(path: Path, expected: int | None):
    """(the episode's table, None) or (None, what is wrong with its data file)."""
    import pyarrow.parquet as pq

    if not path.is_file():
        return None, "missing"
    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises ArrowInvalid, OSError, ... for a damaged file
        first_line = str(e).splitlines()[0] if str(e) else ""
        return None, f"unreadable ({type(e).__name__}: {first_line})"
    if table.num_rows == 0:
        return None, "holds no frames"
    if expected is not None and table.num_rows != expected:
        return None, f"holds {table.num_rows} frames, meta/episodes.jsonl says {expected}"
    return table, None


def _video_problem(path: Path, frames: int, fps: float) -> str | None:
    from lerobot.datasets.video_utils import get_video_duration_in_s

    if not path.is_file():
        return "missing"
    try:
        duration = get_video_duration_in_s(path)
    except Exception as e:  # av.error.InvalidDataError, IndexError (no video stream), ...
        return f"unreadable ({type(e).__name__}: {e})"
    needed = (frames - VIDEO_SLACK_FRAMES) / fps
    if duration < needed:
        return f"holds {duration:.3f} s of video, the episode's {frames} frames at {fps:g} fps need {frames / fps:.3f} s"
    return None


def scan_episode(layout: SourceLayout, episode: dict, cameras: list[str]):
    """(:class:`EpisodeFiles`, its data table), or (:class:`BrokenEpisode`, None) for the first problem."""
    index = int(episode["episode_index"])
    data = layout.data_file(index)
    expected = episode.get("length")
    table, problem = _read_data(data, int(expected) if expected is not None else None)
    if problem is not None:
        return BrokenEpisode(index, layout.relative(data), problem), None
    videos = {}
    for key in cameras:
        if layout.features[key]["dtype"] != "video":
            continue
        path = layout.video_file(key, index)
        problem = _video_problem(path, table.num_rows, layout.fps)
        if problem is not None:
            return BrokenEpisode(index, layout.relative(path), problem), None
        videos[key] = path
    return EpisodeFiles(source_index=index, frames=table.num_rows, data=data, videos=videos), table


def check_broken(layout: SourceLayout, broken: list[BrokenEpisode], kept: int, skip_broken: bool) -> None:
    """Raise for broken episodes unless ``skip_broken``; raise anyway when nothing is left."""
    if not broken:
        return
    listed = "\n  ".join(str(b) for b in broken[:MAX_LISTED])
    more = f"\n  ... and {len(broken) - MAX_LISTED} more" if len(broken) > MAX_LISTED else ""
    if not skip_broken:
        raise PrepareError(
            f"{layout.root}: {len(broken)} episode(s) have missing or unreadable files:\n  {listed}{more}\n"
            "Re-download them, or pass --skip_broken=true to leave these episodes out."
        )
    if kept == 0:
        raise PrepareError(
            f"{layout.root}: every episode is broken, nothing is left to prepare:\n  {listed}{more}"
        )
