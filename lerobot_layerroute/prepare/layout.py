"""Which dataset layout a folder holds: LeRobot v2.0 / v2.1 (read), anything else (one clear error).

A v2.x folder (LeRobot's ``convert_dataset_v1_to_v2`` layout, also GR00T's) holds ``meta/info.json``
with ``codebase_version``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet file per
episode at ``data_path`` and one mp4 per episode and camera at ``video_path``; v2.1 adds
``meta/episodes_stats.jsonl``. GR00T adds ``meta/modality.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .errors import PrepareError

#: The versions this tool reads, and what LeRobot 0.6.1 reads.
SOURCE_VERSIONS = ("v2.0", "v2.1")
TARGET_VERSION = "v3.0"
INFO = "meta/info.json"
EPISODES = "meta/episodes.jsonl"
TASKS = "meta/tasks.jsonl"
MODALITY = "meta/modality.json"
VISUAL_DTYPES = ("video", "image")


@dataclass
class SourceLayout:
    """A readable v2.x folder: its info, episodes, tasks and (GR00T) modality file."""

    root: Path
    version: str
    info: dict
    episodes: list[dict]
    tasks: dict[int, str]
    modality: dict | None

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def chunks_size(self) -> int:
        return int(self.info.get("chunks_size") or 1000)

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") in VISUAL_DTYPES]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") == "video"]

    def data_file(self, episode_index: int) -> Path:
        chunk = episode_index // self.chunks_size
        return self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=episode_index)

    def video_file(self, key: str, episode_index: int) -> Path:
        chunk = episode_index // self.chunks_size
        relative = self.info["video_path"].format(
            episode_chunk=chunk, video_key=key, episode_index=episode_index
        )
        return self.root / relative

    def relative(self, path: Path) -> str:
        return str(path.relative_to(self.root))


def _read_json(root: Path, name: str) -> dict:
    path = root / name
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise PrepareError(f"{path} is not valid JSON ({e}).") from e


def _read_jsonl(root: Path, name: str) -> list[dict]:
    path = root / name
    if not path.is_file():
        raise PrepareError(f"{root}: a LeRobot v2.x folder has {name}; it is missing.")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise PrepareError(f"{path} line {number} is not valid JSON ({e}).") from e
    return rows


def _found(root: Path) -> str:
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())
    shown = ", ".join(entries[:12]) + (", ..." if len(entries) > 12 else "")
    return shown or "nothing (the folder is empty)"


def _no_info_error(root: Path) -> PrepareError:
    if (root / "meta_data").is_dir():
        what = "a LeRobot v1.x folder (meta_data/, no meta/info.json)"
    else:
        what = f"no {INFO}; it holds {_found(root)}"
    return PrepareError(
        f"--input_dir={root}: found {what}. lerobot-layerroute-prepare reads LeRobot "
        f"{' and '.join(SOURCE_VERSIONS)} dataset folders (meta/info.json, meta/episodes.jsonl, "
        "meta/tasks.jsonl, data/, videos/)."
    )


def _check_version(root: Path, info: dict) -> str:
    version = info.get("codebase_version")
    if version in SOURCE_VERSIONS:
        return version
    if version == TARGET_VERSION:
        raise PrepareError(
            f"--input_dir={root}: {INFO} says codebase_version 'v3.0': this folder is LeRobot v3.0 "
            "already; train on it directly (--dataset.root). lerobot-layerroute-prepare converts "
            f"{' and '.join(SOURCE_VERSIONS)} folders."
        )
    found = f"codebase_version {version!r}" if version is not None else "no codebase_version"
    raise PrepareError(
        f"--input_dir={root}: {INFO} has {found}; lerobot-layerroute-prepare reads "
        f"{' and '.join(SOURCE_VERSIONS)} (LeRobot 0.6.1 itself reads {TARGET_VERSION})."
    )


def _check_info(root: Path, info: dict, version: str) -> None:
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise PrepareError(f"{root / INFO} ({version}) has no {key!r} entry.")
    if "{episode_index" not in info["data_path"]:
        raise PrepareError(
            f"{root / INFO}: data_path {info['data_path']!r} has no {{episode_index}}: this is not the "
            f"one-file-per-episode layout of {version} (found {_found(root / 'data') if (root / 'data').is_dir() else 'no data/'})."
        )
    has_video = any(ft.get("dtype") == "video" for ft in info["features"].values())
    if has_video and not info.get("video_path"):
        raise PrepareError(f"{root / INFO} declares video features but no 'video_path'.")
    if not (root / "data").is_dir():
        raise PrepareError(
            f"--input_dir={root}: {version} keeps its episodes under data/; found {_found(root)}."
        )


def detect_layout(root: Path) -> SourceLayout:
    """Read a v2.0/v2.1 folder's meta files; any other version or layout raises :class:`PrepareError`."""
    root = Path(root)
    if not root.is_dir():
        raise PrepareError(f"--input_dir={root} is not a folder.")
    if not (root / INFO).is_file():
        raise _no_info_error(root)
    info = _read_json(root, INFO)
    version = _check_version(root, info)
    _check_info(root, info, version)
    episodes = sorted(_read_jsonl(root, EPISODES), key=lambda e: int(e["episode_index"]))
    if not episodes:
        raise PrepareError(f"{root / EPISODES} lists no episodes.")
    tasks = {int(row["task_index"]): str(row["task"]) for row in _read_jsonl(root, TASKS)}
    modality = _read_json(root, MODALITY) if (root / MODALITY).is_file() else None
    return SourceLayout(
        root=root, version=version, info=info, episodes=episodes, tasks=tasks, modality=modality
    )
