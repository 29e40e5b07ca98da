"""Stand-ins of the paper's datasets in their *published* on-disk formats (issue 20).

Written file by file (pyarrow parquet, pyav mp4, JSON lines), not through LeRobot's writer, from
the schemas vendored in ``schemas/`` (copies of ``../shared/datasets/*.json`` with their sources):

* :func:`build_gr1_v20`: a RoboCasa-GR1 folder of GR00T's X-Embodiment-Sim set as GR00T publishes
  it: LeRobot v2.0, float64 44-D state and action, an ``ego_view`` h264 video, the prompt as an int64
  index into ``tasks.jsonl`` in ``annotation.human.coarse_action`` (named by ``meta/modality.json``),
  ``tasks.jsonl`` index 0 the empty string, every ``task_index`` 0, no ``frame_index`` column, video
  features with a ``video_info`` dict, ``fps`` a float and ``total_chunks`` 0 (GR00T's demo
  ``demo_data/gr1.PickNPlace/meta/info.json``).
* :func:`build_bridge_v20`: IPEC-COMMUNITY's Bridge: v2.0, four AV1 cameras ``image_0``..``image_3``
  256x256, 5 fps, float32 state 8 and action 7.
* :func:`build_fractal_v20`: IPEC-COMMUNITY's Fractal (RT-1): v2.0, one AV1 camera ``image`` 256x320,
  3 fps, state 8 and action 7.
* :func:`build_libero_v30`: ``HuggingFaceVLA/libero``: LeRobot v3.0 as LeRobot's own writer publishes
  it (PNG images ``image``/``image2`` 256x256 in the parquet files, float32 state 8 and action 7 with
  the published ``names``, 10 fps); written with ``LeRobotDataset.create``, the writer that made it.

Each builder takes ``codebase_version="v2.1"`` for the v2.1 variant (the same folder plus
``meta/episodes_stats.jsonl``), keeps the published image sizes unless ``height``/``width`` are
given, and is deterministic given its arguments. Videos are encoded with the published codec when
pyav has an encoder for it (h264: libx264/libopenh264; AV1: libsvtav1/libaom-av1), else mpeg4.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The vendored schema files (see ``schemas/README.md``).
SCHEMA_DIR = Path(__file__).with_name("schemas")
GR1_SCHEMA = "nvidia_gr1_unified_GR1ArmsAndWaistFourierHands_1000.json"
BRIDGE_SCHEMA = "IPEC-COMMUNITY_bridge_orig_lerobot.json"
FRACTAL_SCHEMA = "IPEC-COMMUNITY_fractal20220817_data_lerobot.json"

#: v2.x path templates (LeRobot's and GR00T's ``meta/info.json``).
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V2_CHUNKS_SIZE = 1000
SUPPORTED_VERSIONS = ("v2.0", "v2.1")

#: The GR1 annotation column holding the prompt, and the modality.json entry naming it.
GR1_TASK_COLUMN = "annotation.human.coarse_action"
GR1_DEFAULT_TASK = "unlocked_waist: pick the can from the counter and place it in the basket"
BRIDGE_DEFAULT_TASKS = ("put the spoon on the towel", "open the drawer")
FRACTAL_DEFAULT_TASKS = ("pick coke can", "move near the apple")

#: Published codec name -> pyav encoders to try, best first.
_ENCODERS = {"h264": ("libx264", "libopenh264"), "av1": ("libsvtav1", "libaom-av1")}
_FALLBACK_ENCODER = "mpeg4"


def load_schema(name: str) -> dict:
    """One vendored schema (``schemas/<name>``) as a dict."""
    return json.loads((SCHEMA_DIR / name).read_text())


# --------------------------------------------------------------------------- encoding


def pick_encoder(codec: str) -> str:
    """The first pyav encoder available for the published ``codec`` (mpeg4 where there is none)."""
    import av

    for name in _ENCODERS.get(codec, ()):
        try:
            av.codec.Codec(name, "w")
        except Exception:  # not built into this FFmpeg
            continue
        return name
    return _FALLBACK_ENCODER


def encode_mp4(path: Path, frames: np.ndarray, fps: int, codec: str) -> None:
    """Write ``frames`` (n, h, w, 3) uint8 as an mp4 at ``fps`` (pts = frame number), yuv420p."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    encoder = pick_encoder(codec)
    options = {}
    if encoder == "libsvtav1":
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config to stderr otherwise
        options = {"preset": "10"}
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(encoder, rate=int(fps), options=options)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "yuv420p"
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def synthetic_frames(rng: np.random.Generator, frames: int, height: int, width: int) -> np.ndarray:
    """A moving square over a colour gradient, (frames, h, w, 3) uint8 (compresses well, varies)."""
    y = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None]
    x = np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :]
    colour = rng.uniform(0.2, 0.8, size=3).astype(np.float32)
    ones = np.ones((height, width), dtype=np.float32)
    base = np.stack(
        [(y * colour[0] + x * (1 - colour[0])) * ones, x * colour[1] * ones, y * colour[2] * ones], -1
    )
    out = np.empty((frames, height, width, 3), dtype=np.uint8)
    side = max(4, min(height, width) // 6)
    for t in range(frames):
        image = base.copy()
        top = int((t * 7 + rng.integers(0, 3)) % max(1, height - side))
        left = int((t * 11 + rng.integers(0, 3)) % max(1, width - side))
        image[top : top + side, left : left + side] = 1.0 - colour
        out[t] = (image * 255).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- folder writer


@dataclass
class _Episode:
    """One episode's columns (name -> (frames, ...) array) and camera frames (key -> (n, h, w, 3))."""

    columns: dict[str, np.ndarray]
    videos: dict[str, np.ndarray]
    tasks: list[str]


@dataclass
class _Folder:
    """Everything a published v2.x folder holds, before it is written."""

    features: dict[str, dict]
    fps: float
    robot_type: str
    tasks: list[str]
    episodes: list[_Episode]
    codebase_version: str = "v2.0"
    video_info_key: str = "info"
    total_chunks: int | None = None
    modality: dict | None = None
    stats_quantiles: bool = False


def _arrow_type(dtype: str):
    import pyarrow as pa

    return {
        "float64": pa.float64(),
        "float32": pa.float32(),
        "int64": pa.int64(),
        "int32": pa.int32(),
        "bool": pa.bool_(),
    }[dtype]


def _episode_table(features: dict[str, dict], columns: dict[str, np.ndarray]):
    """A pyarrow table in the published layout: scalars as values, vectors as list<...>."""
    import pyarrow as pa

    arrays, names = [], []
    for key, ft in features.items():
        if ft["dtype"] in ("video", "image") or key not in columns:
            continue
        values = columns[key]
        value_type = _arrow_type(ft["dtype"])
        if tuple(ft["shape"]) == (1,):
            arrays.append(pa.array(values.reshape(-1), type=value_type))
        else:
            arrays.append(pa.array(list(values), type=pa.list_(value_type)))
        names.append(key)
    return pa.Table.from_arrays(arrays, names=names)


def _numeric_stats(values: np.ndarray, quantiles: bool) -> dict[str, list]:
    flat = values.reshape(values.shape[0], -1).astype(np.float64)
    stats = {
        "mean": flat.mean(0),
        "std": flat.std(0),
        "min": flat.min(0),
        "max": flat.max(0),
        "count": np.array([flat.shape[0]]),
    }
    if quantiles:
        stats["q01"] = np.quantile(flat, 0.01, axis=0)
        stats["q99"] = np.quantile(flat, 0.99, axis=0)
    return {k: v.tolist() for k, v in stats.items()}


def _image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel stats in [0, 1], shaped (3, 1, 1) like LeRobot's v2.x stats files."""
    flat = frames.reshape(-1, 3).astype(np.float64) / 255.0
    per_channel = {
        "mean": flat.mean(0),
        "std": flat.std(0),
        "min": flat.min(0),
        "max": flat.max(0),
    }
    stats = {k: v.reshape(3, 1, 1).tolist() for k, v in per_channel.items()}
    stats["count"] = [int(frames.shape[0])]
    return stats


def _episode_stats(folder: _Folder, episode: _Episode) -> dict[str, dict]:
    stats = {key: _numeric_stats(v, folder.stats_quantiles) for key, v in episode.columns.items()}
    stats.update({key: _image_stats(v) for key, v in episode.videos.items()})
    return stats


def _write_jsonl(path: Path, rows: Sequence[dict]) -> None:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))


def _write_folder(root: Path, folder: _Folder) -> Path:
    import pyarrow.parquet as pq

    if folder.codebase_version not in SUPPORTED_VERSIONS:
        raise ValueError(
            f"codebase_version must be one of {SUPPORTED_VERSIONS}, not {folder.codebase_version!r}"
        )
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists and is not empty; the stand-in builders write a new folder.")
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    video_keys = [k for k, ft in folder.features.items() if ft["dtype"] == "video"]
    codecs = {k: folder.features[k][folder.video_info_key]["video.codec"] for k in video_keys}

    total_frames = 0
    for index, episode in enumerate(folder.episodes):
        chunk = index // V2_CHUNKS_SIZE
        table = _episode_table(folder.features, episode.columns)
        path = root / V2_DATA_PATH.format(episode_chunk=chunk, episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for key in video_keys:
            video = root / V2_VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=index)
            encode_mp4(video, episode.videos[key], int(folder.fps), codecs[key])
        total_frames += table.num_rows

    num_episodes = len(folder.episodes)
    total_chunks = folder.total_chunks
    if total_chunks is None:
        total_chunks = (num_episodes + V2_CHUNKS_SIZE - 1) // V2_CHUNKS_SIZE
    info = {
        "codebase_version": folder.codebase_version,
        "robot_type": folder.robot_type,
        "total_episodes": num_episodes,
        "total_frames": total_frames,
        "total_tasks": len(folder.tasks),
        "total_videos": num_episodes * len(video_keys),
        "total_chunks": total_chunks,
        "chunks_size": V2_CHUNKS_SIZE,
        "fps": folder.fps,
        "splits": {"train": f"0:{num_episodes}"},
        "data_path": V2_DATA_PATH,
        "video_path": V2_VIDEO_PATH if video_keys else None,
        "features": folder.features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    _write_jsonl(meta / "tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(folder.tasks)])
    _write_jsonl(
        meta / "episodes.jsonl",
        [
            {"episode_index": i, "tasks": ep.tasks, "length": int(next(iter(ep.columns.values())).shape[0])}
            for i, ep in enumerate(folder.episodes)
        ],
    )
    per_episode = [_episode_stats(folder, ep) for ep in folder.episodes]
    (meta / "stats.json").write_text(json.dumps(_dataset_stats(folder), indent=4))
    if folder.codebase_version == "v2.1":
        _write_jsonl(
            meta / "episodes_stats.jsonl",
            [{"episode_index": i, "stats": stats} for i, stats in enumerate(per_episode)],
        )
    if folder.modality is not None:
        (meta / "modality.json").write_text(json.dumps(folder.modality, indent=4))
    return root


def _dataset_stats(folder: _Folder) -> dict[str, dict]:
    keys = folder.episodes[0].columns.keys()
    stats = {
        key: _numeric_stats(
            np.concatenate([ep.columns[key] for ep in folder.episodes]), folder.stats_quantiles
        )
        for key in keys
    }
    for key in folder.episodes[0].videos:
        stats[key] = _image_stats(np.concatenate([ep.videos[key] for ep in folder.episodes]))
    return stats


# --------------------------------------------------------------------------- schema helpers


def _features_from_schema(schema: dict, height: int | None, width: int | None, video_info_key: str) -> dict:
    """The schema's features (deep copy), video sizes overridden, video info under ``video_info_key``."""
    features = json.loads(json.dumps(schema["features"]))
    for ft in features.values():
        if ft["dtype"] != "video":
            continue
        h, w = height or ft["shape"][0], width or ft["shape"][1]
        ft["shape"] = [h, w, 3]
        info = ft.pop("info")
        info["video.height"], info["video.width"] = h, w
        ft[video_info_key] = info
    return features


def _walk(rng: np.random.Generator, frames: int, dim: int, scale: float = 0.05) -> np.ndarray:
    start = rng.uniform(-0.5, 0.5, size=dim)
    return start + np.cumsum(rng.normal(0.0, scale, size=(frames, dim)), axis=0)


def _tasks_per_episode(task: str | Sequence[str], episodes: int) -> list[str]:
    tasks = [task] if isinstance(task, str) else list(task)
    if not tasks:
        raise ValueError("task must be a string or a non-empty sequence of strings")
    return [tasks[e % len(tasks)] for e in range(episodes)]


def _lerobot_columns(frames: int, fps: float, episode: int, offset: int, task_index: int) -> dict:
    return {
        "timestamp": (np.arange(frames) / fps).astype(np.float32).reshape(-1, 1),
        "frame_index": np.arange(frames, dtype=np.int64).reshape(-1, 1),
        "episode_index": np.full((frames, 1), episode, dtype=np.int64),
        "index": (offset + np.arange(frames, dtype=np.int64)).reshape(-1, 1),
        "task_index": np.full((frames, 1), task_index, dtype=np.int64),
    }


def _oxe_folder(
    schema_name: str,
    root: Path,
    task: str | Sequence[str],
    episodes: int,
    frames: int,
    height: int | None,
    width: int | None,
    seed: int,
    codebase_version: str,
) -> Path:
    """Bridge and Fractal: IPEC-COMMUNITY's v2.0 layout (float32, ``task_index`` into tasks.jsonl)."""
    schema = load_schema(schema_name)
    features = _features_from_schema(schema, height, width, "info")
    fps = float(schema["fps"])
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    state_dim, action_dim = features["observation.state"]["shape"][0], features["action"]["shape"][0]
    episode_tasks = _tasks_per_episode(task, episodes)
    task_table = list(dict.fromkeys(episode_tasks))
    rng = np.random.default_rng(seed)
    out, offset = [], 0
    for e in range(episodes):
        state = _walk(rng, frames + 1, state_dim)
        action = state[1:, :action_dim] - state[:-1, :action_dim] + rng.normal(0, 0.01, (frames, action_dim))
        columns = {
            "observation.state": state[:-1].astype(np.float32),
            "action": action.astype(np.float32),
            **_lerobot_columns(frames, fps, e, offset, task_table.index(episode_tasks[e])),
        }
        videos = {k: synthetic_frames(rng, frames, *features[k]["shape"][:2]) for k in video_keys}
        out.append(_Episode(columns=columns, videos=videos, tasks=[episode_tasks[e]]))
        offset += frames
    folder = _Folder(
        features=features,
        fps=int(fps),
        robot_type=schema["robot_type"],
        tasks=task_table,
        episodes=out,
        codebase_version=codebase_version,
    )
    return _write_folder(root, folder)


# --------------------------------------------------------------------------- public builders


def gr1_modality() -> dict:
    """GR00T's ``meta/modality.json`` for GR1ArmsAndWaistFourierHands (start/end per part)."""
    slices = load_schema(GR1_SCHEMA)["modality_json"]["state"]
    parts = {name: {"start": a, "end": b} for name, (a, b) in slices.items()}
    return {
        "state": parts,
        "action": json.loads(json.dumps(parts)),
        "video": {"ego_view": {"original_key": "observation.images.ego_view"}},
        "annotation": {"human.coarse_action": {"original_key": GR1_TASK_COLUMN}},
    }


def build_gr1_v20(
    root: Path,
    task: str | Sequence[str] = GR1_DEFAULT_TASK,
    episodes: int = 2,
    frames: int = 10,
    height: int | None = None,
    width: int | None = None,
    seed: int = 0,
    codebase_version: str = "v2.0",
) -> Path:
    """A RoboCasa-GR1 folder as GR00T publishes it (see the module docstring); returns ``root``.

    ``task``: the prompt, or one per episode (cycled). ``tasks.jsonl`` is ``""`` at index 0, then the
    prompts; each frame's ``annotation.human.coarse_action`` is its prompt's index, ``task_index`` 0.
    The legs and neck (``left_leg``, ``neck``, ``right_leg``) stay 0, as in the published sets.
    """
    schema = load_schema(GR1_SCHEMA)
    features = _features_from_schema(schema, height, width, "video_info")
    for ft in features.values():  # GR00T's demo video_info carries these five keys
        if ft["dtype"] == "video":
            info = ft["video_info"]
            ft["video_info"] = {
                "video.fps": float(schema["fps"]),
                "video.codec": info["video.codec"],
                "video.pix_fmt": info["video.pix_fmt"],
                "video.is_depth_map": False,
                "has_audio": False,
            }
    features.pop("frame_index")  # absent from GR00T's demo info.json and parquet files
    fps = float(schema["fps"])
    dim = features["observation.state"]["shape"][0]
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    modality = gr1_modality()
    fixed = [
        i for part in ("left_leg", "neck", "right_leg") for i in range(*modality["state"][part].values())
    ]
    episode_tasks = _tasks_per_episode(task, episodes)
    task_table = ["", *dict.fromkeys(episode_tasks)]
    rng = np.random.default_rng(seed)
    out, offset = [], 0
    for e in range(episodes):
        state = _walk(rng, frames + 1, dim)
        state[:, fixed] = 0.0
        lerobot = _lerobot_columns(frames, fps, e, offset, task_index=0)
        done = np.zeros((frames, 1), dtype=bool)
        done[-1] = True
        columns = {
            "observation.state": state[:-1],
            "action": state[1:].copy(),
            "timestamp": lerobot["timestamp"].astype(np.float64),
            GR1_TASK_COLUMN: np.full((frames, 1), task_table.index(episode_tasks[e]), dtype=np.int64),
            "next.reward": done.astype(np.float64),
            "next.done": done,
            "episode_index": lerobot["episode_index"],
            "index": lerobot["index"],
            "task_index": lerobot["task_index"],
        }
        videos = {key: synthetic_frames(rng, frames, *features[key]["shape"][:2]) for key in video_keys}
        out.append(_Episode(columns=columns, videos=videos, tasks=[episode_tasks[e]]))
        offset += frames
    folder = _Folder(
        features=features,
        fps=fps,
        robot_type=schema["robot_type"],
        tasks=task_table,
        episodes=out,
        codebase_version=codebase_version,
        video_info_key="video_info",
        total_chunks=0,
        modality=modality,
        stats_quantiles=True,
    )
    return _write_folder(root, folder)


def build_bridge_v20(
    root: Path,
    task: str | Sequence[str] = BRIDGE_DEFAULT_TASKS,
    episodes: int = 2,
    frames: int = 10,
    height: int | None = None,
    width: int | None = None,
    seed: int = 0,
    codebase_version: str = "v2.0",
) -> Path:
    """IPEC-COMMUNITY's Bridge folder (four AV1 cameras ``image_0``..``image_3``, 5 fps); returns ``root``."""
    return _oxe_folder(BRIDGE_SCHEMA, root, task, episodes, frames, height, width, seed, codebase_version)


def build_fractal_v20(
    root: Path,
    task: str | Sequence[str] = FRACTAL_DEFAULT_TASKS,
    episodes: int = 2,
    frames: int = 10,
    height: int | None = None,
    width: int | None = None,
    seed: int = 0,
    codebase_version: str = "v2.0",
) -> Path:
    """IPEC-COMMUNITY's Fractal folder (one AV1 camera ``image`` 256x320, 3 fps); returns ``root``."""
    return _oxe_folder(FRACTAL_SCHEMA, root, task, episodes, frames, height, width, seed, codebase_version)


LIBERO_SCHEMA = "HuggingFaceVLA_libero.json"
LIBERO_DEFAULT_TASKS = (
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "put the bowl on the stove",
)


def build_libero_v30(
    root: Path,
    repo_id: str = "HuggingFaceVLA/libero",
    task: str | Sequence[str] = LIBERO_DEFAULT_TASKS,
    episodes: int = 2,
    frames: int = 10,
    seed: int = 0,
) -> Path:
    """``HuggingFaceVLA/libero`` (v3.0, images in parquet, the schema's keys, dtypes, shapes and
    names) written by LeRobot's ``LeRobotDataset.create``; returns ``root``."""
    from lerobot.datasets import LeRobotDataset

    schema = load_schema(LIBERO_SCHEMA)
    meta_keys = ("timestamp", "frame_index", "episode_index", "index", "task_index")
    features = {
        key: {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft["names"]}
        for key, ft in schema["features"].items()
        if key not in meta_keys
    }
    dataset = LeRobotDataset.create(
        repo_id,
        fps=int(schema["fps"]),
        root=root,
        robot_type=schema["robot_type"],
        features=features,
        use_videos=False,
    )
    rng = np.random.default_rng(seed)
    state_dim = features["observation.state"]["shape"][0]
    action_dim = features["action"]["shape"][0]
    cameras = [k for k, ft in features.items() if ft["dtype"] == "image"]
    for episode_task in _tasks_per_episode(task, episodes):
        state = _walk(rng, frames + 1, state_dim).astype(np.float32)
        pixels = {key: synthetic_frames(rng, frames, *features[key]["shape"][:2]) for key in cameras}
        for i in range(frames):
            frame = {key: pixels[key][i] for key in cameras}
            frame["observation.state"] = state[i]
            frame["action"] = state[i + 1, :action_dim].copy()
            frame["task"] = episode_task
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return Path(root)
