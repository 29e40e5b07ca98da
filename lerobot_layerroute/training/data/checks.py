"""Pre-flight checks of a training dataset's folder, run before anything is built (issue 20).

Every source of a mixture (and a local ``--dataset.repo_id`` / ``--dataset.root`` dataset) is
held to one standard, each failure an error naming the source and the file:

* **format**: ``meta/info.json`` must say LeRobot v3.x; a v2.0 / v2.1 folder (the published
  Bridge, Fractal and RoboCasa-GR1 sets) gets the command that converts it
  (:data:`PREPARE_COMMAND`), any other version what was found;
* **statistics**: every feature the policy normalises (its ``normalization_mapping``) needs the
  statistics its mode reads (:data:`MODE_STATS`) in ``meta/stats.json``; a missing file would
  otherwise train that source un-normalised, silently;
* **files**: every data file the selected episodes need exists and its parquet footer reads
  (a truncated file fails here, not later in a ``DatasetGenerationError`` naming no source), the
  files hold the frames ``meta/info.json`` counts, and the kept cameras' video files exist;
* **tasks**: every frame's task (``task_index``, or a source's ``task_from`` annotation column)
  indexes a non-empty task text in ``meta/tasks``.

Nothing here knows a policy type: the normalisation modes come from the config's LeRobot field.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetCheckError, DatasetFormatError

#: The converter of published v2.x folders (``lerobot_layerroute.prepare``).
PREPARE_COMMAND = "lerobot-layerroute-prepare --input_dir={src} --output_dir={dst}"
#: The layouts LeRobot 0.6.1 reads, and those the prepare command converts.
READABLE_PREFIX = "v3."
CONVERTIBLE = ("v2.0", "v2.1")
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
TASK_INDEX = "task_index"
#: Statistics each LeRobot normalisation mode reads (``NormalizerProcessorStep``).
MODE_STATS: dict[str, tuple[str, ...]] = {
    "MEAN_STD": ("mean", "std"),
    "MIN_MAX": ("min", "max"),
    "QUANTILES": ("q01", "q99"),
    "QUANTILE10": ("q10", "q90"),
    "IDENTITY": (),
}


def prepare_hint(root: Path) -> str:
    return PREPARE_COMMAND.format(src=root, dst=f"{root}_v30")


def codebase_version(root: Path) -> str | None:
    """``codebase_version`` of ``root/meta/info.json``; None without the file."""
    path = root / INFO_FILE
    if not path.is_file():
        return None
    try:
        return str(json.loads(path.read_text()).get("codebase_version", "(none)"))
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetFormatError(f"{path} is unreadable ({type(e).__name__}: {e}).") from e


def check_format(label: str, root: Path) -> None:
    """A folder LeRobot 0.6.1 reads (v3.x), or :class:`DatasetFormatError` naming what was found."""
    version = codebase_version(root)
    if version is None:
        if root.is_dir():
            raise DatasetFormatError(
                f"{label}: {root} exists but holds no {INFO_FILE}; it is not a LeRobot dataset folder "
                f"(a published dataset converts with {prepare_hint(root)})."
            )
        return
    if version.startswith(READABLE_PREFIX):
        return
    if version in CONVERTIBLE:
        raise DatasetFormatError(
            f"{label}: {root} is a LeRobot {version} dataset ({root / INFO_FILE} codebase_version); "
            f"LeRobot 0.6.1 reads v3.0. Convert it once, offline: {prepare_hint(root)} "
            "and point the source's root (or --dataset.root) at the output folder."
        )
    raise DatasetFormatError(
        f"{label}: {root / INFO_FILE} says codebase_version {version!r}; LeRobot 0.6.1 reads v3.0 and "
        f"lerobot-layerroute-prepare converts {' and '.join(CONVERTIBLE)} only."
    )


def _mode_name(mode: Any) -> str:
    return str(getattr(mode, "value", mode)).upper()


def check_stats(
    label: str,
    root: Path,
    stats: Mapping[str, Mapping[str, Any]] | None,
    features: Mapping[str, Mapping[str, Any]],
    norm_map: Mapping[Any, Any],
) -> None:
    """Every feature of ``features`` (the file's names) that ``norm_map`` normalises has the
    statistics its mode reads, or :class:`DatasetCheckError` naming the file, the features and
    the missing statistics."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    modes = {_mode_name(k): _mode_name(v) for k, v in norm_map.items()}
    typed = dataset_to_policy_features(dict(features))
    needed = {
        key: (modes.get(ft.type.value, "IDENTITY"), MODE_STATS.get(modes.get(ft.type.value, "IDENTITY"), ()))
        for key, ft in typed.items()
    }
    needed = {k: v for k, v in needed.items() if v[1]}
    if not needed:
        return
    path = root / STATS_FILE
    if stats is None:
        what = ", ".join(f"{k} ({mode})" for k, (mode, _) in needed.items())
        raise DatasetCheckError(
            f"{label}: {path} is missing, and the policy normalises {what}; without statistics this "
            f"source would train un-normalised. Compute them with {prepare_hint(root)}."
        )
    lines = []
    for key, (mode, names) in needed.items():
        have = stats.get(key) or {}
        missing = [s for s in names if s not in have]
        if missing:
            lines.append(f"{key}: no {'/'.join(missing)} ({mode} normalisation reads {'/'.join(names)})")
    if lines:
        raise DatasetCheckError(
            f"{label}: {path} lacks statistics the policy's normalization_mapping needs:\n  "
            + "\n  ".join(lines)
            + f"\nRecompute them with {prepare_hint(root)}."
        )


def _episode_files(meta: Any, episodes: Sequence[int] | None, prefix: str, template: str, **fmt: str):
    """``{relative path: episodes}`` of one file kind (data, or one camera's videos)."""
    table = meta.episodes
    chunks, files = table[f"{prefix}/chunk_index"], table[f"{prefix}/file_index"]
    selected = None if episodes is None else {int(e) for e in episodes}
    out: dict[str, list[int]] = {}
    for ep, chunk, file in zip(table["episode_index"], chunks, files, strict=True):
        if selected is None or int(ep) in selected:
            rel = template.format(chunk_index=int(chunk), file_index=int(file), **fmt)
            out.setdefault(rel, []).append(int(ep))
    return out


def _where(episodes: list[int]) -> str:
    shown = ", ".join(str(e) for e in episodes[:5])
    return f"episode{'s' if len(episodes) > 1 else ''} {shown}{', ...' if len(episodes) > 5 else ''}"


def data_files(label: str, meta: Any, episodes: Sequence[int] | None) -> list[Path]:
    """The data files the selected episodes need, each checked to exist and to open as parquet;
    all of them together must hold the frames ``meta/info.json`` counts (no selection)."""
    import pyarrow.parquet as pq

    root = Path(meta.root)
    paths, rows = [], 0
    for rel, eps in sorted(_episode_files(meta, episodes, "data", meta.data_path).items()):
        path = root / rel
        if not path.is_file():
            raise DatasetCheckError(
                f"{label}: data file {path} is missing ({_where(eps)} are in it). Re-download or re-prepare "
                f"the dataset ({prepare_hint(root)} reports broken episodes), or leave those episodes out "
                "with the source's `episodes:`."
            )
        try:
            rows += pq.ParquetFile(path).metadata.num_rows
        except Exception as e:  # pyarrow raises ArrowInvalid / OSError for a truncated or foreign file
            raise DatasetCheckError(
                f"{label}: data file {path} is unreadable ({type(e).__name__}: {e}); {_where(eps)} are in "
                "it. Re-download or re-prepare the dataset, or leave those episodes out with `episodes:`."
            ) from e
        paths.append(path)
    total = int(meta.total_frames)
    if episodes is None and rows != total:
        raise DatasetCheckError(
            f"{label}: the data files under {root / 'data'} hold {rows} frames, {root / INFO_FILE} counts "
            f"{total}; the folder is incomplete or was modified. Re-download or re-prepare it."
        )
    return paths


def check_videos(label: str, meta: Any, episodes: Sequence[int] | None, video_keys: Iterable[str]) -> None:
    """The video files of the kept cameras exist (not decoded)."""
    root = Path(meta.root)
    for key in video_keys:
        files = _episode_files(meta, episodes, f"videos/{key}", meta.video_path, video_key=key)
        for rel, eps in sorted(files.items()):
            if not (root / rel).is_file():
                raise DatasetCheckError(
                    f"{label}: video file {root / rel} of camera {key} is missing ({_where(eps)}). Re-download "
                    "the dataset, or drop the camera with the source's `cameras:` keep list."
                )


def task_texts(meta: Any) -> dict[int, str]:
    """``task_index`` -> task text of ``meta/tasks``."""
    tasks = getattr(meta, "tasks", None)
    if tasks is None:
        return {}
    return {int(row[TASK_INDEX]): str(text) for text, row in tasks.iterrows()}


def check_tasks(label: str, meta: Any, files: Sequence[Path], column: str | None) -> None:
    """Every frame's task (``column``, default ``task_index``) names a non-empty task text."""
    import pyarrow.parquet as pq

    column = column or TASK_INDEX
    texts = task_texts(meta)
    hint = (
        "GR00T-style folders keep the prompt in an annotation column (meta/modality.json): prepare "
        f"the folder with {prepare_hint(Path(meta.root))} (it writes the annotation's text as the task), "
        "or give the source `task_from: <annotation column>`."
    )
    for path in files:
        try:
            table = pq.read_table(path, columns=[column])
        except Exception as e:  # a column or page pyarrow cannot read
            raise DatasetCheckError(
                f"{label}: column {column!r} of data file {path} is unreadable ({type(e).__name__}: {e})."
            ) from e
        values = np.asarray(table.column(column).to_pylist(), dtype=object).reshape(-1)
        if values.size != table.num_rows:
            raise DatasetCheckError(
                f"{label}: column {column!r} of {path} holds {values.size} values for {table.num_rows} "
                "frames; a task column holds one task index per frame."
            )
        unknown = sorted({int(v) for v in values if int(v) not in texts})
        if unknown:
            raise DatasetCheckError(
                f"{label}: column {column!r} of {path} holds task index(es) {unknown[:5]} that "
                f"meta/tasks does not list (it has {len(texts)} tasks)."
            )
        empty = sorted({int(v) for v in values if not texts[int(v)].strip()})
        if empty:
            raise DatasetCheckError(
                f"{label}: frames of {path} use task index {empty[0]} (column {column!r}), whose text in "
                f"meta/tasks is empty: they would train on an empty prompt. {hint}"
            )
