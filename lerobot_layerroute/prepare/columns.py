"""The output's columns: float64 stored as float32, kept cameras only, LeRobot's own columns rebuilt.

LeRobot needs ``timestamp``, ``frame_index``, ``episode_index``, ``index`` and ``task_index`` in
every frame (``DEFAULT_FEATURES``). They are rebuilt when the source lacks them (GR00T's demo has no
``frame_index``): ``frame_index`` from the position in the episode, ``timestamp`` from it and the fps;
``episode_index`` and ``index`` are always renumbered (episodes may be left out) and ``task_index``
always comes from the task source (:mod:`.tasks`). Any other feature ``meta/info.json`` declares and a
data file lacks cannot be rebuilt: an error naming the column and the file. A numeric column a data
file holds and ``meta/info.json`` does not declare is declared; any other undeclared column is dropped.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from lerobot.utils.constants import DEFAULT_FEATURES

from .errors import PrepareError
from .layout import VISUAL_DTYPES

FLOAT64, FLOAT32 = "float64", "float32"
#: Arrow value types -> LeRobot dtype names, for columns meta/info.json does not declare.
_DTYPE_NAMES = {"double": FLOAT32, "float": FLOAT32, "int64": "int64", "int32": "int32", "bool": "bool"}


@dataclass
class FeaturePlan:
    """The output features (``meta/info.json`` of the v2.1 stage) and what changed on the way."""

    features: dict[str, dict]
    cast: list[str] = field(default_factory=list)
    rebuilt: list[str] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    @property
    def data_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] != "video"]


def _arrow_float32(arrow_type):
    """``arrow_type`` with every float64 leaf made float32 (list sizes kept)."""
    import pyarrow as pa

    if pa.types.is_float64(arrow_type):
        return pa.float32()
    if pa.types.is_fixed_size_list(arrow_type):
        return pa.list_(_arrow_float32(arrow_type.value_type), arrow_type.list_size)
    if pa.types.is_list(arrow_type) or pa.types.is_large_list(arrow_type):
        return pa.list_(_arrow_float32(arrow_type.value_type))
    return arrow_type


def _infer_feature(column) -> dict | None:
    """A feature for an undeclared numeric column (scalar or fixed-length vector), else None."""
    arrow_type = column.type
    shape = [1]
    if _is_list(arrow_type):
        lengths = set(column.combine_chunks().value_lengths().to_pylist()) if len(column) else set()
        if len(lengths) != 1:
            return None
        shape, arrow_type = [lengths.pop()], arrow_type.value_type
    name = _DTYPE_NAMES.get(str(arrow_type))
    return None if name is None else {"dtype": name, "shape": shape, "names": None}


def plan_features(source_features: dict[str, dict], cameras: list[str], table, data_file: str) -> FeaturePlan:
    """The output features from the source's and the first data file's columns."""
    plan = FeaturePlan(features={})
    for key, ft in source_features.items():
        if ft.get("dtype") in VISUAL_DTYPES:
            if key in cameras:
                plan.features[key] = copy.deepcopy(ft)
            else:
                plan.dropped.append(key)
        elif key in DEFAULT_FEATURES:
            plan.features[key] = {**copy.deepcopy(DEFAULT_FEATURES[key]), "shape": [1]}
            if ft.get("dtype") == FLOAT64:
                plan.cast.append(key)
        elif key not in table.column_names:
            raise PrepareError(
                f"{data_file} has no column {key!r}, which meta/info.json declares; LeRobot needs every "
                "declared feature in every frame and it cannot be rebuilt. Fix the data files or the "
                "feature list in meta/info.json."
            )
        else:
            out = copy.deepcopy(ft)
            out["shape"] = list(out["shape"])
            if out["dtype"] == FLOAT64:
                out["dtype"] = FLOAT32
                plan.cast.append(key)
            plan.features[key] = out
    for column in table.column_names:
        if column in source_features:
            continue
        inferred = _infer_feature(table.column(column))
        if inferred is None:
            plan.dropped.append(column)
        elif column not in DEFAULT_FEATURES:
            plan.features[column] = inferred
            plan.added.append(column)
    for key, ft in DEFAULT_FEATURES.items():
        if key not in plan.features:
            plan.features[key] = {**copy.deepcopy(ft), "shape": [1]}
        if key not in table.column_names:
            plan.rebuilt.append(key)
    return plan


def rewrite_table(
    table,
    plan: FeaturePlan,
    *,
    episode_index: int,
    offset: int,
    fps: float,
    task_index: np.ndarray,
    annotations: dict[str, np.ndarray],
    data_file: str,
):
    """One episode's output table: the plan's columns in its order, float32, LeRobot's columns rebuilt."""
    import pyarrow as pa

    n = table.num_rows
    frame_index = (
        np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False)).reshape(-1).astype(np.int64)
        if "frame_index" in table.column_names
        else np.arange(n, dtype=np.int64)
    )
    rebuilt = {
        "frame_index": pa.array(frame_index, pa.int64()),
        "episode_index": pa.array(np.full(n, episode_index, dtype=np.int64)),
        "index": pa.array(offset + np.arange(n, dtype=np.int64)),
        "task_index": pa.array(task_index.astype(np.int64)),
    }
    if "timestamp" not in table.column_names:
        rebuilt["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
    arrays, names = [], []
    for key in plan.data_keys:
        if key in rebuilt:
            array = rebuilt[key]
        elif key in annotations:
            array = pa.array(annotations[key].astype(np.int64))
        elif key not in table.column_names:
            raise PrepareError(
                f"{data_file} has no column {key!r} (the episode before it has); it cannot be rebuilt."
            )
        else:
            column = table.column(key)
            array = column.cast(_arrow_float32(column.type)).combine_chunks()
        arrays.append(array)
        names.append(key)
    return pa.Table.from_arrays(arrays, names=names)


def _is_list(arrow_type) -> bool:
    import pyarrow as pa

    return (
        pa.types.is_list(arrow_type)
        or pa.types.is_fixed_size_list(arrow_type)
        or pa.types.is_large_list(arrow_type)
    )


def column_array(table, key: str) -> np.ndarray:
    """A numeric column as a (frames,) array (scalars) or (frames, values) array (vectors, flattened)."""
    column = table.column(key).combine_chunks()
    values = column
    while _is_list(values.type):
        values = values.flatten()
    flat = np.asarray(values.to_numpy(zero_copy_only=False))
    return flat.reshape(len(column), -1) if _is_list(column.type) else flat.reshape(len(column))
