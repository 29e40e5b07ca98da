"""Feature harmonisation: every source's (kept, renamed) features mapped onto one feature space.

The mixture's features are what the policy is built from: every source's kept features after
its ``cameras`` keep list and ``rename_map``; state and action padded to one size where the
sources differ; the union of the cameras (those some source lacks are flagged per frame,
:func:`~lerobot_layerroute.batch_contract.camera_pad_key`). Features that cannot be mapped
raise :class:`~.spec.MixtureFeatureError` (source, key, both shapes) before any model is built.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.utils.constants import ACTION, OBS_PREFIX, OBS_STATE

from .paths import ResolvedSource
from .spec import MixtureFeatureError

#: LeRobot's bookkeeping columns (never policy features).
META_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CAMERA_DTYPES = ("image", "video")


def feature_shape(ft: dict | None) -> tuple[int, ...] | None:
    return None if ft is None else tuple(int(d) for d in ft["shape"])


def _is_camera(ft: dict) -> bool:
    return ft.get("dtype") in CAMERA_DTYPES


def dropped_cameras(src: ResolvedSource, features: dict[str, dict]) -> list[str]:
    """The source's cameras its ``cameras:`` keep list leaves out (checked: the list names cameras)."""
    cameras = [k for k, ft in features.items() if _is_camera(ft)]
    if src.cameras is None:
        return []
    unknown = [k for k in src.cameras if k not in cameras]
    if unknown:
        raise MixtureFeatureError(
            f"{src.label}: cameras {unknown} are not cameras of the dataset (its cameras: "
            f"{', '.join(cameras) or 'none'}); `cameras:` lists the source's own keys, before rename_map."
        )
    return [k for k in cameras if k not in src.cameras]


def check_task_column(src: ResolvedSource, features: dict[str, dict]) -> None:
    """``task_from`` names an integer column of the source."""
    if src.task_from is None:
        return
    ft = features.get(src.task_from)
    if ft is None:
        others = [k for k in features if not k.startswith(OBS_PREFIX) and k != ACTION and k not in META_KEYS]
        raise MixtureFeatureError(
            f"{src.label}: task_from column {src.task_from!r} is not a column of the dataset (its other "
            f"columns: {', '.join(others) or 'none'}); remove task_from to use task_index."
        )
    if not str(ft.get("dtype", "")).startswith("int"):
        raise MixtureFeatureError(
            f"{src.label}: task_from column {src.task_from!r} is {ft.get('dtype')}; it must hold int64 "
            "indices into meta/tasks."
        )


def renamed_features(src: ResolvedSource, features: dict[str, dict]) -> dict[str, dict]:
    """The source's kept features under the policy's names (``cameras`` keep list, then ``rename_map``),
    bookkeeping columns and the ``task_from`` column left out."""
    dropped = set(dropped_cameras(src, features))
    check_task_column(src, features)
    unknown = sorted(k for k in src.rename_map if k not in features or k in dropped)
    if unknown:
        gone = sorted(k for k in unknown if k in dropped)
        raise MixtureFeatureError(
            f"Mixture source {src.name!r}: rename_map key(s) {unknown} are not features of "
            f"{src.repo_id} (its features: {', '.join(k for k in features if k not in META_KEYS)})"
            + (f"; {gone} are left out by its `cameras:` keep list." if gone else ".")
        )
    features = {k: v for k, v in features.items() if k not in dropped and k != src.task_from}
    out: dict[str, dict] = {}
    for key, ft in features.items():
        if key in META_KEYS:
            continue
        new = src.rename_map.get(key, key)
        if new in out:
            raise MixtureFeatureError(
                f"Mixture source {src.name!r}: two features map onto {new!r}; fix its rename_map."
            )
        out[new] = ft
    return out


def renamed_stats(src: ResolvedSource, stats: dict[str, dict] | None, keep: set[str]) -> dict[str, dict]:
    out = {}
    for key, value in (stats or {}).items():
        new = src.rename_map.get(key, key)
        if new in keep:
            out[new] = {k: np.asarray(v) for k, v in value.items()}
    return out


@dataclass
class Harmonised:
    """The mixture's feature space and how each source maps onto it."""

    #: LeRobot-style feature dicts of the mixture (what the policy is built from).
    features: dict[str, dict]
    #: Cameras in policy order; those some source lacks (they get ``<camera>_is_pad``).
    cameras: list[str]
    padded_cameras: list[str]
    #: Vector features padded because the sources differ: key -> padded size.
    padded_vectors: dict[str, int]
    #: Per source (mixture order): its renamed features that the mixture keeps (native shapes).
    source_features: list[dict[str, dict]]
    #: Per source: columns dropped (present in some sources only, never policy inputs).
    dropped: list[list[str]]


def _unmappable(
    name: str, key: str, shape: Any, other: str, other_shape: Any, why: str
) -> MixtureFeatureError:
    return MixtureFeatureError(
        f"Mixture source {name!r} cannot be mapped onto the policy's features: {key!r} has shape "
        f"{shape} in {name!r} but {other_shape} in {other} ({why}). Fix its rename_map or the "
        "policy's max_state_dim / max_action_dim."
    )


def harmonise(
    sources: Sequence[ResolvedSource],
    features: Sequence[dict[str, dict]],
    *,
    max_state_dim: int | None = None,
    max_action_dim: int | None = None,
) -> Harmonised:
    """Map every source's (renamed) features onto one feature space, or raise :class:`MixtureFeatureError`.

    * cameras: the union (first appearance order); a camera's (height, width) is its first
      source's (others are resized with padding), its channels must agree;
    * ``action`` (required) and ``observation.state``: 1-D; where the sources' sizes differ
      they are padded to ``max_*_dim`` (None: the largest source's); a source larger than
      ``max_*_dim`` is unmappable;
    * other ``observation.*`` features: the same shape in every source;
    * other columns: kept only if every source has them with one shape.
    """
    renamed = [renamed_features(s, f) for s, f in zip(sources, features, strict=True)]
    keys: list[str] = []
    for feats in renamed:
        keys.extend(k for k in feats if k not in keys)
    limits = {OBS_STATE: max_state_dim, ACTION: max_action_dim}
    out: dict[str, dict] = {}
    cameras, padded_cameras, padded_vectors = [], [], {}
    keep: list[set[str]] = [set() for _ in sources]
    dropped: list[list[str]] = [[] for _ in sources]
    for key in keys:
        have = [(i, f[key]) for i, f in enumerate(renamed) if key in f]
        first_i, first = have[0]
        first_name = sources[first_i].name
        lacking = [sources[i].name for i, f in enumerate(renamed) if key not in f]
        if any(_is_camera(ft) for _, ft in have):
            for i, ft in have:
                shape = feature_shape(ft)
                if not _is_camera(ft) or len(shape) != 3 or shape[2] != feature_shape(first)[2]:
                    raise _unmappable(
                        sources[i].name,
                        key,
                        shape,
                        repr(first_name),
                        feature_shape(first),
                        "a camera needs (H, W, C) with the same C",
                    )
            cameras.append(key)
            if lacking:
                padded_cameras.append(key)
            out[key] = {
                "dtype": first["dtype"],
                "shape": feature_shape(first),
                "names": ["height", "width", "channels"],
            }
            for i, _ in have:
                keep[i].add(key)
            continue
        if key in limits:
            if lacking:
                missing = lacking[0]
                raise _unmappable(
                    missing,
                    key,
                    "(missing)",
                    repr(first_name),
                    feature_shape(first),
                    "every source must have it",
                )
            dims = []
            for i, ft in have:
                shape = feature_shape(ft)
                if len(shape) != 1:
                    raise _unmappable(
                        sources[i].name, key, shape, repr(first_name), feature_shape(first), "it must be 1-D"
                    )
                dims.append(shape[0])
            # One size everywhere: nothing to pad (the policy checks its own limits, after any
            # observation transforms). Sizes that differ are padded to the policy's max_*_dim.
            limit = limits[key]
            target = dims[0]
            if len(set(dims)) > 1:
                target = limit if limit is not None else max(dims)
                attr = "policy.max_action_dim" if key == ACTION else "policy.max_state_dim"
                what = attr if limit is not None else "the mixture"
                for (i, _), d in zip(have, dims, strict=True):
                    if d > target:
                        raise _unmappable(
                            sources[i].name,
                            key,
                            (d,),
                            what,
                            (target,),
                            "larger than the size it is padded to",
                        )
                padded_vectors[key] = target
            names = have[0][1].get("names")
            if target != dims[0] or not isinstance(names, list) or len(names) != target:
                names = [f"{key}_{j}" for j in range(target)]
            out[key] = {"dtype": "float32", "shape": (target,), "names": names}
            for i, _ in have:
                keep[i].add(key)
            continue
        shapes = {feature_shape(ft) for _, ft in have}
        if key.startswith(OBS_PREFIX):
            if lacking or len(shapes) > 1:
                i, ft = next(
                    ((i, ft) for i, ft in have if feature_shape(ft) != feature_shape(first)), (None, None)
                )
                if i is None:
                    raise _unmappable(
                        lacking[0],
                        key,
                        "(missing)",
                        repr(first_name),
                        feature_shape(first),
                        "a policy input must be in every source",
                    )
                raise _unmappable(
                    sources[i].name,
                    key,
                    feature_shape(ft),
                    repr(first_name),
                    feature_shape(first),
                    "a policy input needs one shape",
                )
            out[key] = dict(first)
            for i, _ in have:
                keep[i].add(key)
            continue
        if lacking or len(shapes) > 1 or len({ft.get("dtype") for _, ft in have}) > 1:
            for i, _ in have:
                dropped[i].append(key)
            continue
        out[key] = dict(first)
        for i, _ in have:
            keep[i].add(key)
    if ACTION not in out:
        raise MixtureFeatureError(f"No mixture source has an {ACTION!r} feature.")
    # LeRobot's bookkeeping columns, as the first source declares them.
    for key in META_KEYS:
        if key in features[0]:
            out[key] = dict(features[0][key])
    source_features = [{k: v for k, v in f.items() if k in keep[i]} for i, f in enumerate(renamed)]
    return Harmonised(out, cameras, padded_cameras, padded_vectors, source_features, dropped)


def group_features(group: str, members: Sequence[ResolvedSource], own: dict[str, dict]) -> dict[str, dict]:
    """The features of a statistics group: its sources' (one space, or :class:`MixtureFeatureError`)."""
    first = members[0]
    ref = own[first.name]
    for src in members[1:]:
        feats = own[src.name]
        for key in sorted(set(ref) | set(feats)):
            a, b = feature_shape(ref.get(key)), feature_shape(feats.get(key))
            if a and b and _is_camera(ref[key]):  # frames are resized: only the camera set counts
                continue
            if a != b:
                raise MixtureFeatureError(
                    f"Mixture sources {first.name!r} and {src.name!r} share stats_group {group!r}, but "
                    f"{key!r} is {a or '(missing)'} in {first.name!r} and {b or '(missing)'} in {src.name!r}; "
                    "one group's statistics describe one space: fix their cameras / rename_map or give "
                    "them different stats_group."
                )
    return ref
