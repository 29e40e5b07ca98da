"""Multi-source training mixtures: ``--dataset.mixture=recipes/mixtures/NAME.yaml``.

A mixture file (YAML, parsed by draccus into :class:`MixtureConfig`) lists LeRobot datasets::

    name: simplerenv_bridge_rt1
    stats_merge: min_max                  # how a stats_group merges its sources' statistics
    sources:
      - repo_id: IPEC-COMMUNITY/bridge_orig_lerobot
        name: bridge                      # default: the last part of root, else of repo_id
        weight: 1.0                       # default 1: equal source probability
        cameras: [observation.images.image_0]   # keep list (source names), before renaming
        rename_map: {observation.images.image_0: observation.images.primary}
        stats_group: oxe_bridge           # default: the source's name
      - repo_id: IPEC-COMMUNITY/fractal20220817_data_lerobot
        name: fractal
        rename_map: {observation.images.image: observation.images.primary}
        episodes: [0, 1, 2]               # optional episode selection
        task_from: annotation.human.coarse_action   # optional: an int64 column indexing meta/tasks

``--dataset.root=DIR`` is then the base directory of the sources: a source without ``root``
is read from ``DIR/<repo_id>``, a relative ``root`` from ``DIR/<root>`` (without
``--dataset.root``: the LeRobot cache / the Hub, and ``root`` as given).

Per source, ``cameras`` keeps only the listed cameras (the source's own names, applied before
``rename_map``; the others are removed from the LeRobot dataset's features, so they are never
decoded and never join the mixture's cameras) and ``task_from`` names an int64 annotation
column whose values index ``meta/tasks``: its text becomes the frame's ``task`` (GR00T's
``annotation.human.coarse_action``, where ``task_index`` 0 is the empty string). Before
anything is built, every source passes :mod:`.dataset_checks` (v3.0 layout, the statistics the
policy's normalisation reads, readable data files, non-empty tasks).

**Statistics groups** (issue 21): the sources of one ``stats_group`` (default: the source's
name) share statistics, merged by ``stats_merge`` (:mod:`.mixture_stats`, StarVLA's rule by
default); the checkpoint keys them by group (``--policy.norm_source=GROUP``, StarVLA's
``unnorm_key``: ``oxe_bridge``, ``oxe_rt1``, ``gr1``). Sampling weights and
``data/share/<source>`` stay per source.

What the trainer gets (nothing here knows a policy type):

* :class:`MixtureMetadata` (``dataset.meta``): the *harmonised* features (every source's
  kept features after its ``rename_map``; state and action padded to one size where sources
  differ; the union of the cameras), each statistics group's statistics (``source_stats``)
  and features (``source_features``), keyed by ``source_names`` (the groups: the names the
  policy's normaliser keys statistics by). Features that cannot be mapped raise
  :class:`MixtureFeatureError` (source, key, both shapes) before any model is built.
* :class:`MixtureDataset`: frame ``i`` of the concatenated sources, renamed, normalised with
  its **own group's statistics** in the mode of the policy's ``normalization_mapping``
  (LeRobot's ``NormalizerProcessorStep``, one per source), padded, and tagged. Every item
  carries the batch keys of the mixture contract (read by the policies and by the trainer):

  ``source_index`` (int64)     index of the frame's statistics group in ``source_names``
  ``index`` (int64)            the frame's index *within its source* (LeRobot's own key)
  ``action_dim_mask`` (bool)   ``[max_action_dim]``: True on the source's real action dims
  ``<camera>_is_pad`` (bool)   for cameras some source lacks: True where the image is filler
  ``info.source_normalized``   True: the policy preprocessor's normaliser must not normalise again

* :class:`MixtureSampler`: each draw picks a source with its weight, then a frame of that
  source uniformly. The draws of global batch ``k`` of epoch ``e`` are a function of
  ``(seed, e, k)`` only; rank ``r`` takes the ``r``-th slice of every global batch, so
  rank streams are disjoint and every rank knows the global source counts without
  communicating (:meth:`MixtureSampler.source_counts`, logged as ``data/share/<source>``).
  An "epoch" is as many draws as the sources have usable frames.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from . import dataset_checks
from .data import SamplerPosition
from .errors import DatasetCheckError, DatasetUnavailableError, TrainerSetupError
from .mixture_stats import STATS_MERGE, merge_stats
from .seeding import derive_seed

if TYPE_CHECKING:
    from .config import TrainConfig

logger = logging.getLogger(__name__)

ACTION = "action"
OBS_STATE = "observation.state"
OBS_PREFIX = "observation."
#: Batch keys of the mixture contract (see the module docstring); the policies use the same names.
SOURCE_INDEX = "source_index"
ACTION_DIM_MASK = "action_dim_mask"
PAD_SUFFIX = "_is_pad"
INFO = "info"
SOURCE_NORMALIZED = "source_normalized"
#: Keys the policy preprocessor does not know (LeRobot's converters drop them): the trainer
#: re-attaches them to the preprocessed batch.
PASSTHROUGH_KEYS = (SOURCE_INDEX, ACTION_DIM_MASK)
#: LeRobot's bookkeeping columns (never policy features).
META_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CAMERA_DTYPES = ("image", "video")


class MixtureError(TrainerSetupError):
    """The mixture file is unreadable or describes an impossible mixture."""


class MixtureFeatureError(MixtureError):
    """A source's features cannot be mapped onto the policy's (named: source, key, shapes)."""


# --------------------------------------------------------------------------- the file
@dataclass
class MixtureSourceConfig:
    """One dataset of a mixture."""

    #: Hub id of the LeRobot dataset (also where the LeRobot cache keeps it).
    repo_id: str = ""
    #: Local directory of the dataset; relative: under ``--dataset.root``. Default:
    #: ``--dataset.root/<repo_id>`` when ``--dataset.root`` is given, else the LeRobot cache.
    root: str | None = None
    #: Name in logs (``data/share/<name>``) and errors; default: the last part of ``root``,
    #: else of ``repo_id``.
    name: str | None = None
    #: Relative sampling weight: the source is drawn with probability weight / sum of weights.
    weight: float = 1.0
    #: Cameras to keep (the source's own keys, before ``rename_map``); None: all. The others are
    #: never decoded.
    cameras: list[str] | None = None
    #: The source's feature names -> the policy's (e.g. its camera onto ``observation.images.primary``).
    rename_map: dict[str, str] = field(default_factory=dict)
    #: Episode indices to train on (None: all).
    episodes: list[int] | None = None
    #: An int64 column whose values index ``meta/tasks``: the frame's task text (None: ``task_index``).
    task_from: str | None = None
    #: The statistics this source is normalised with and the checkpoint keys
    #: (``--policy.norm_source``): sources of one group share merged statistics. Default: ``name``.
    stats_group: str | None = None
    revision: str | None = None


@dataclass
class MixtureConfig:
    """A ``--dataset.mixture`` file: the sources, an optional name and the statistics-group merge rule."""

    sources: list[MixtureSourceConfig] = field(default_factory=list)
    name: str | None = None
    #: How a ``stats_group``'s statistics are merged from its sources' (:mod:`.mixture_stats`):
    #: ``min_max`` (StarVLA's default), ``weighted_average`` (StarVLA's other) or ``frames``
    #: (LeRobot's ``aggregate_stats``).
    stats_merge: str = STATS_MERGE[0]


def load_mixture_config(path: str | Path) -> MixtureConfig:
    """Parse a mixture YAML file (draccus) and check it."""
    import draccus

    path = Path(path)
    if not path.is_file():
        raise MixtureError(f"--dataset.mixture={path}: no such file.")
    try:
        with open(path) as f:
            mixture = draccus.load(MixtureConfig, f)
    except Exception as e:  # draccus / YAML errors
        raise MixtureError(f"--dataset.mixture={path} is not a valid mixture file: {e}") from e
    if not mixture.sources:
        raise MixtureError(f"--dataset.mixture={path} lists no sources.")
    if mixture.stats_merge not in STATS_MERGE:
        raise MixtureError(
            f"--dataset.mixture={path}: stats_merge={mixture.stats_merge!r} is not one of {', '.join(STATS_MERGE)}."
        )
    for i, src in enumerate(mixture.sources):
        if not src.repo_id:
            raise MixtureError(f"--dataset.mixture={path}: source {i} has no repo_id.")
        if not (src.weight > 0 and math.isfinite(src.weight)):
            raise MixtureError(
                f"--dataset.mixture={path}: source {i} ({src.repo_id}) has weight {src.weight}."
            )
        if src.cameras is not None and (not src.cameras or len(set(src.cameras)) != len(src.cameras)):
            raise MixtureError(
                f"--dataset.mixture={path}: source {i} ({src.repo_id}) has cameras {src.cameras}; "
                "list each camera to keep once (omit `cameras:` to keep all)."
            )
    return mixture


@dataclass(frozen=True)
class ResolvedSource:
    """A source with its name, directory and sampling probability settled."""

    index: int
    name: str
    repo_id: str
    root: Path | None
    weight: float
    probability: float
    rename_map: dict[str, str]
    episodes: list[int] | None
    revision: str | None
    cameras: list[str] | None = None
    task_from: str | None = None
    #: The statistics group (``stats_group``, default ``name``).
    stats_group: str = ""

    @property
    def label(self) -> str:
        """How errors name the source."""
        return f"Mixture source {self.name!r} ({self.root or self.repo_id})"


def _default_name(src: MixtureSourceConfig) -> str:
    return Path(src.root).name if src.root else src.repo_id.rstrip("/").split("/")[-1]


def resolve_sources(mixture: MixtureConfig, base_root: str | Path | None) -> list[ResolvedSource]:
    """Names, directories and probabilities of the sources (no I/O)."""
    total = sum(s.weight for s in mixture.sources)
    out = []
    for i, src in enumerate(mixture.sources):
        name = src.name or _default_name(src)
        if not name or "/" in name:
            raise MixtureError(
                f"Mixture source {i} ({src.repo_id}): name {name!r} must be non-empty, without '/'."
            )
        group = name if src.stats_group is None else src.stats_group
        if not group or "/" in group:
            raise MixtureError(
                f"Mixture source {name!r}: stats_group {group!r} must be non-empty, without '/' "
                "(it keys the checkpoint's statistics)."
            )
        if src.root is not None:
            root = Path(src.root)
            if not root.is_absolute() and base_root is not None:
                root = Path(base_root) / root
        else:
            root = Path(base_root) / src.repo_id if base_root is not None else None
        out.append(
            ResolvedSource(
                index=i,
                name=name,
                repo_id=src.repo_id,
                root=root,
                weight=float(src.weight),
                probability=float(src.weight) / total,
                rename_map=dict(src.rename_map),
                episodes=None if src.episodes is None else list(src.episodes),
                revision=src.revision,
                cameras=None if src.cameras is None else list(src.cameras),
                task_from=src.task_from,
                stats_group=group,
            )
        )
    names = [s.name for s in out]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise MixtureError(
            f"Mixture sources share the name(s) {duplicates}; give each source its own `name:` "
            "(names key the sampling shares and, without stats_group, the statistics)."
        )
    return out


def load_source_metadata(src: ResolvedSource):
    """The source's ``LeRobotDatasetMetadata`` (downloads ``meta/`` unless offline); a local folder
    in another layout (v2.0 / v2.1) is :class:`~.errors.DatasetFormatError` with its conversion command."""
    from lerobot.datasets import LeRobotDatasetMetadata

    if src.root is not None:
        dataset_checks.check_format(src.label, src.root)
    try:
        return LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)
    except Exception as e:  # hub errors, FileNotFoundError, ... depending on the case
        where = f"root {src.root}" if src.root else "the LeRobot cache ($HF_LEROBOT_HOME)"
        raise DatasetUnavailableError(
            f"Mixture source {src.name!r} ({src.repo_id}) is not available ({where} holds no "
            f"meta/info.json for it{' and HF_HUB_OFFLINE=1 forbids downloading it' if _offline() else ''}). "
            f"({type(e).__name__}: {e})"
        ) from e


def _offline() -> bool:
    import os

    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in {"1", "true", "yes", "on"}


# --------------------------------------------------------------------- harmonisation
def _shape(ft: dict | None) -> tuple[int, ...] | None:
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
                shape = _shape(ft)
                if not _is_camera(ft) or len(shape) != 3 or shape[2] != _shape(first)[2]:
                    raise _unmappable(
                        sources[i].name,
                        key,
                        shape,
                        repr(first_name),
                        _shape(first),
                        "a camera needs (H, W, C) with the same C",
                    )
            cameras.append(key)
            if lacking:
                padded_cameras.append(key)
            out[key] = {
                "dtype": first["dtype"],
                "shape": _shape(first),
                "names": ["height", "width", "channels"],
            }
            for i, _ in have:
                keep[i].add(key)
            continue
        if key in limits:
            if lacking:
                missing = lacking[0]
                raise _unmappable(
                    missing, key, "(missing)", repr(first_name), _shape(first), "every source must have it"
                )
            dims = []
            for i, ft in have:
                shape = _shape(ft)
                if len(shape) != 1:
                    raise _unmappable(
                        sources[i].name, key, shape, repr(first_name), _shape(first), "it must be 1-D"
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
        shapes = {_shape(ft) for _, ft in have}
        if key.startswith(OBS_PREFIX):
            if lacking or len(shapes) > 1:
                i, ft = next(((i, ft) for i, ft in have if _shape(ft) != _shape(first)), (None, None))
                if i is None:
                    raise _unmappable(
                        lacking[0],
                        key,
                        "(missing)",
                        repr(first_name),
                        _shape(first),
                        "a policy input must be in every source",
                    )
                raise _unmappable(
                    sources[i].name,
                    key,
                    _shape(ft),
                    repr(first_name),
                    _shape(first),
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


# ----------------------------------------------------------------------- metadata
class MixtureMetadata:
    """``dataset.meta`` of a mixture: LeRobot's metadata surface over the harmonised features.

    ``features`` are the mixture's (what ``make_policy`` builds the policy from); ``stats``
    is empty (no one set of statistics fits every source). Statistics are keyed by
    ``source_names``, the **statistics groups** (each source's own name unless it names a
    ``stats_group``; what the policy's normaliser keys its statistics by and ``source_index``
    indexes): ``source_stats[group]`` under the policy's feature names (a group's sources'
    statistics merged by ``stats_merge``) and ``source_features[group]`` the group's own shapes.
    ``sampling_names`` / ``source_probabilities`` are per source (sampling, ``data/share``).
    ``fps``, ``robot_type`` and the episode fields are the first source's.
    """

    def __init__(
        self,
        sources: Sequence[ResolvedSource],
        metas: Sequence[Any],
        harmonised: Harmonised,
        *,
        mixture_name: str,
        mixture_path: str | None = None,
        stats_merge: str = STATS_MERGE[0],
    ) -> None:
        self.sources = list(sources)
        self.source_metas = list(metas)
        self.harmonised = harmonised
        self.mixture_name = mixture_name
        self.mixture_path = mixture_path
        self.stats_merge = stats_merge
        self.repo_id = f"mixture:{mixture_name}"
        self.root = None
        self.features = harmonised.features
        self.stats: dict[str, dict] = {}
        self.sampling_names = [s.name for s in self.sources]
        self.source_probabilities = [s.probability for s in self.sources]
        #: The statistics groups in order of first appearance, and each source's group index.
        self.source_names: list[str] = list(dict.fromkeys(s.stats_group for s in self.sources))
        self.group_index = [self.source_names.index(s.stats_group) for s in self.sources]
        self.groups = {g: [s for s in self.sources if s.stats_group == g] for g in self.source_names}
        own = dict(zip(self.sampling_names, harmonised.source_features, strict=True))
        self.source_features = {}
        self.source_stats = {}
        for group, members in self.groups.items():
            self.source_features[group] = _group_features(group, members, own)
            keep = set(self.source_features[group])
            member_stats = [renamed_stats(s, self.source_metas[s.index].stats, keep) for s in members]
            self.source_stats[group] = merge_stats(
                member_stats,
                [s.weight for s in members],
                [int(self.source_metas[s.index].total_frames) for s in members],
                stats_merge,
            )
        first = self.source_metas[0]
        self.fps = first.fps
        self.robot_type = getattr(first, "robot_type", None)
        self.info = {"fps": self.fps, "features": self.features, "robot_type": self.robot_type}

    def own_features(self, index: int) -> dict[str, dict]:
        """Source ``index``'s kept, renamed features (its native shapes)."""
        return self.harmonised.source_features[index]

    @property
    def camera_keys(self) -> list[str]:
        return list(self.harmonised.cameras)

    @property
    def image_keys(self) -> list[str]:
        return [k for k in self.harmonised.cameras if self.features[k]["dtype"] == "image"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k in self.harmonised.cameras if self.features[k]["dtype"] == "video"]

    @property
    def depth_keys(self) -> list[str]:
        return []

    @property
    def has_language_columns(self) -> bool:
        return any(getattr(m, "has_language_columns", False) for m in self.source_metas)

    @property
    def total_frames(self) -> int:
        return sum(int(m.total_frames) for m in self.source_metas)

    @property
    def total_episodes(self) -> int:
        return sum(int(m.total_episodes) for m in self.source_metas)


def build_mixture_metadata(cfg: TrainConfig) -> MixtureMetadata:
    """Resolve ``--dataset.mixture``, read every source's metadata and harmonise (no frames read).

    Raises :class:`DatasetUnavailableError` for a source that is not available and
    :class:`MixtureFeatureError` for one whose features cannot be mapped.
    """
    mixture = load_mixture_config(cfg.dataset.mixture)
    sources = resolve_sources(mixture, cfg.dataset.root)
    metas = [load_source_metadata(s) for s in sources]
    policy = cfg.policy
    visual = _visual_mode(policy)
    if visual not in (None, "IDENTITY"):
        raise MixtureError(
            f"A mixture normalises each frame with its source's statistics before batching; image "
            f"normalisation ({visual}) is not supported there. Use normalization_mapping VISUAL=IDENTITY."
        )
    harmonised = harmonise(
        sources,
        [m.features for m in metas],
        max_state_dim=getattr(policy, "max_state_dim", None),
        max_action_dim=getattr(policy, "max_action_dim", None),
    )
    norm_map = getattr(policy, "normalization_mapping", None) or {}
    for src, meta in zip(sources, metas, strict=True):
        kept = set(harmonised.source_features[src.index])
        native = {k: ft for k, ft in meta.features.items() if src.rename_map.get(k, k) in kept}
        dataset_checks.check_stats(src.label, Path(meta.root), meta.stats, native, norm_map)
    name = mixture.name or Path(cfg.dataset.mixture).stem
    return MixtureMetadata(
        sources,
        metas,
        harmonised,
        mixture_name=name,
        mixture_path=str(cfg.dataset.mixture),
        stats_merge=mixture.stats_merge,
    )


def _group_features(group: str, members: Sequence[ResolvedSource], own: dict[str, dict]) -> dict[str, dict]:
    """The features of a statistics group: its sources' (one space, or :class:`MixtureFeatureError`)."""
    first = members[0]
    ref = own[first.name]
    for src in members[1:]:
        feats = own[src.name]
        for key in sorted(set(ref) | set(feats)):
            a, b = _shape(ref.get(key)), _shape(feats.get(key))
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


def check_mixture_files(cfg: TrainConfig, meta: MixtureMetadata) -> None:
    """Every source's data files (and its kept cameras' videos, and its tasks) are readable:
    :class:`~.errors.DatasetCheckError` naming the source and the file. Sources read from the
    LeRobot cache while online are left to LeRobot's download."""
    for src, source_meta in zip(meta.sources, meta.source_metas, strict=True):
        if src.root is None and not _offline():
            continue
        files = dataset_checks.data_files(src.label, source_meta, src.episodes)
        videos = [
            k for k in source_meta.video_keys if src.rename_map.get(k, k) in meta.own_features(src.index)
        ]
        dataset_checks.check_videos(src.label, source_meta, src.episodes, videos)
        dataset_checks.check_tasks(src.label, source_meta, files, src.task_from)


def _visual_mode(policy: Any) -> str | None:
    mapping = getattr(policy, "normalization_mapping", None) or {}
    mode = mapping.get("VISUAL")
    return None if mode is None else str(getattr(mode, "value", mode))


def fix_policy_dims(policy: Any, meta: MixtureMetadata) -> None:
    """A policy config's unset ``max_action_dim`` / ``max_state_dim`` (None) take the mixture's
    sizes, so a checkpoint keeps its padded widths when evaluated on one source's env."""
    for attr, key in (("max_action_dim", ACTION), ("max_state_dim", OBS_STATE)):
        if key in meta.features and hasattr(policy, attr) and getattr(policy, attr) is None:
            setattr(policy, attr, int(meta.features[key]["shape"][0]))


# --------------------------------------------------------------------------- frames
def resize_with_pad(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``[C, H, W]`` image resized to fit ``height`` x ``width`` (aspect kept), zero padded (centred)."""
    _, h, w = image.shape
    if (h, w) == (height, width):
        return image
    scale = min(height / h, width / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    dtype = image.dtype
    resized = torch.nn.functional.interpolate(
        image[None].float(), size=(nh, nw), mode="bilinear", align_corners=False
    )[0]
    if dtype == torch.uint8:
        resized = resized.round().clamp(0, 255)
    out = torch.zeros((image.shape[0], height, width), dtype=torch.float32)
    top, left = (height - nh) // 2, (width - nw) // 2
    out[:, top : top + nh, left : left + nw] = resized
    return out.to(dtype)


def _as_dtype(image: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A camera frame as uint8 (0-255) or float32 ([0, 1])."""
    if image.dtype == dtype:
        return image
    if dtype == torch.uint8:
        return (image.float() * 255.0).round().clamp(0, 255).to(torch.uint8)
    return image.to(torch.float32) / 255.0 if image.dtype == torch.uint8 else image.to(dtype)


class SourceTransform:
    """Turns one source's item into a mixture item (rename, task, normalise with its group's
    statistics, pad, tag); picklable."""

    def __init__(self, meta: MixtureMetadata, index: int, norm_map: dict[str, Any]) -> None:
        from lerobot.processor import NormalizerProcessorStep
        from lerobot.utils.feature_utils import dataset_to_policy_features

        src = meta.sources[index]
        self.index = index
        self.name = src.name
        self.group = src.stats_group
        self.group_index = meta.group_index[index]
        self.rename_map = dict(src.rename_map)
        self.own = meta.own_features(index)
        #: ``task_from``: the column and ``task_index`` -> text (the frame's task).
        self.task_from = src.task_from
        self.task_texts = dataset_checks.task_texts(meta.source_metas[index]) if src.task_from else {}
        self.keep = set(self.own) | set(META_KEYS) | {"task"}
        self.vector_sizes = {k: int(meta.features[k]["shape"][0]) for k in meta.harmonised.padded_vectors}
        self.action_size = int(meta.features[ACTION]["shape"][0])
        self.own_action = int(self.own[ACTION]["shape"][0])
        self.cameras = {k: tuple(meta.features[k]["shape"]) for k in meta.harmonised.cameras}  # HWC
        #: Per camera the frames' dtype in the mixture (uint8 where every source decodes uint8).
        self.camera_dtypes = {k: torch.float32 for k in self.cameras}
        self.padded_cameras = list(meta.harmonised.padded_cameras)
        self.normalizer = NormalizerProcessorStep(
            features=dataset_to_policy_features(self.own),
            norm_map=dict(norm_map),
            stats=meta.source_stats[self.group],
        )

    def _rename(self, key: str) -> str:
        if key.endswith(PAD_SUFFIX):
            base = key[: -len(PAD_SUFFIX)]
            return self.rename_map.get(base, base) + PAD_SUFFIX
        return self.rename_map.get(key, key)

    def _task(self, item: dict[str, Any]) -> str:
        value = item.get(self.task_from)
        if value is None:
            raise DatasetCheckError(
                f"Mixture source {self.name!r}: its frames have no {self.task_from!r} column."
            )
        index = int(torch.as_tensor(value).reshape(-1)[0])
        text = self.task_texts.get(index)
        if not text:
            raise DatasetCheckError(
                f"Mixture source {self.name!r}: frame {int(item['index'])} has {self.task_from}={index}, "
                f"{'an empty task' if text == '' else 'not a task index of meta/tasks'}."
            )
        return text

    def __call__(self, item: dict[str, Any]) -> dict[str, Any]:
        from lerobot.lerobot_types import TransitionKey
        from lerobot.processor.converters import create_transition

        out: dict[str, Any] = {}
        if self.task_from is not None:
            out["task"] = self._task(item)
        for key, value in item.items():
            if key == "task" and self.task_from is not None:
                continue
            new = self._rename(key)
            base = new[: -len(PAD_SUFFIX)] if new.endswith(PAD_SUFFIX) else new
            if base in self.keep:
                out[new] = value
        observation = {k: v for k, v in out.items() if k.startswith(OBS_PREFIX) and k in self.own}
        transition = self.normalizer(create_transition(observation=observation, action=out.get(ACTION)))
        out.update(transition[TransitionKey.OBSERVATION] or {})
        if ACTION in out:
            out[ACTION] = transition[TransitionKey.ACTION]
        for key, size in self.vector_sizes.items():
            value = out[key]
            if value.shape[-1] < size:
                out[key] = torch.nn.functional.pad(value, (0, size - value.shape[-1]))
        mask = torch.zeros(self.action_size, dtype=torch.bool)
        mask[: self.own_action] = True
        for key, (height, width, channels) in self.cameras.items():
            dtype = self.camera_dtypes[key]
            if key in out:
                out[key] = resize_with_pad(_as_dtype(out[key], dtype), height, width)
            else:
                out[key] = torch.zeros((channels, height, width), dtype=dtype)
        for key in self.padded_cameras:
            out[key + PAD_SUFFIX] = torch.tensor(key not in self.own)
        out[ACTION_DIM_MASK] = mask
        out[SOURCE_INDEX] = torch.tensor(self.group_index, dtype=torch.int64)
        out[INFO] = {SOURCE_NORMALIZED: torch.tensor(True)}
        return out


def _without_rng_side_effects(fn, *args):
    """``fn(*args)`` leaving Python's, NumPy's and torch's global streams where they were."""
    import random

    py_state, np_state = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=[]):
            return fn(*args)
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)


class MixtureDataset(torch.utils.data.Dataset):
    """The sources' frames end to end (index ``offsets[s] + i`` is frame ``i`` of source ``s``),
    each returned as a normalised, padded, tagged mixture item (:class:`SourceTransform`)."""

    passthrough_keys = PASSTHROUGH_KEYS

    def __init__(self, meta: MixtureMetadata, datasets: Sequence[Any], norm_map: dict[str, Any]) -> None:
        self.meta = meta
        self.datasets = list(datasets)
        #: What ``source_index`` indexes: the statistics groups (``meta.source_names``).
        self.source_names = list(meta.source_names)
        #: The sources (sampling, ``data/share/<source>``).
        self.sampling_names = list(meta.sampling_names)
        self.transforms = [SourceTransform(meta, i, norm_map) for i in range(len(self.datasets))]
        lengths = [len(d) for d in self.datasets]
        self.offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self.episodes = None
        # Frames of one camera must batch: keep uint8 where every source decodes uint8 (videos),
        # else float32 in [0, 1] (image datasets); one frame per source tells.
        dtypes: dict[str, set] = {}
        for transform, source in zip(self.transforms, self.datasets, strict=True):
            if len(source) and transform.cameras:
                item = _without_rng_side_effects(source.__getitem__, 0)
                for key, value in item.items():
                    new = transform._rename(key)
                    if new in transform.cameras and isinstance(value, torch.Tensor):
                        dtypes.setdefault(new, set()).add(value.dtype)
        for transform in self.transforms:
            transform.camera_dtypes = {
                k: torch.uint8 if dtypes.get(k) == {torch.uint8} else torch.float32 for k in transform.cameras
            }

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def num_frames(self) -> int:
        return len(self)

    @property
    def num_episodes(self) -> int:
        return sum(int(getattr(d, "num_episodes", 0)) for d in self.datasets)

    def locate(self, index: int) -> tuple[int, int]:
        """``(source, index within the source dataset)`` of a mixture index."""
        source = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if not 0 <= source < len(self.datasets):
            raise IndexError(f"mixture index {index} is outside [0, {len(self)})")
        return source, int(index - self.offsets[source])

    def __getitem__(self, index: int) -> dict[str, Any]:
        source, local = self.locate(int(index))
        return self.transforms[source](self.datasets[source][local])


def drop_cameras(dataset: Any, cameras: Sequence[str]) -> None:
    """Remove ``cameras`` from a loaded ``LeRobotDataset``: out of its features (so its reader
    never decodes their videos) and, for image cameras, out of its frame table (never decoded)."""
    if not cameras:
        return
    info = dataset.meta.info
    images = [k for k in cameras if info.features[k]["dtype"] == "image"]
    info.features = {k: v for k, v in info.features.items() if k not in cameras}
    if images:
        from lerobot.datasets.io_utils import hf_transform_to_torch

        reader = dataset.reader
        reader.hf_dataset = reader.hf_dataset.remove_columns(images)
        reader.hf_dataset.set_transform(hf_transform_to_torch)


def build_mixture_dataset(cfg: TrainConfig) -> MixtureDataset:
    """The sources as LeRobot datasets (each with the policy's delta timestamps at its own fps)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.transforms import ImageTransforms

    meta = build_mixture_metadata(cfg)
    fix_policy_dims(cfg.policy, meta)
    image_transforms = (
        ImageTransforms(cfg.dataset.image_transforms) if cfg.dataset.image_transforms.enable else None
    )
    datasets = []
    for src, source_meta in zip(meta.sources, meta.source_metas, strict=True):
        dropped = dropped_cameras(src, source_meta.features)
        delta = resolve_delta_timestamps(cfg.trainable_config, source_meta)
        if delta is not None:
            delta = {k: v for k, v in delta.items() if k not in dropped}
        dataset = LeRobotDataset(
            src.repo_id,
            root=src.root,
            episodes=src.episodes,
            delta_timestamps=delta or None,
            image_transforms=image_transforms,
            revision=src.revision,
            video_backend=cfg.dataset.video_backend,
            return_uint8=True,
            depth_output_unit=cfg.dataset.depth_output_unit,
            tolerance_s=cfg.tolerance_s,
        )
        drop_cameras(dataset, dropped)
        datasets.append(dataset)
    norm_map = dict(getattr(cfg.policy, "normalization_mapping", {}) or {})
    dataset = MixtureDataset(meta, datasets, norm_map)
    logger.info(
        "Mixture %s: %s",
        meta.mixture_name,
        ", ".join(
            f"{s.name} p={s.probability:.3f} ({len(d)} frames)"
            for s, d in zip(meta.sources, datasets, strict=True)
        ),
    )
    return dataset


# --------------------------------------------------------------------------- sampling
class MixtureSampler(SamplerPosition):
    """Weighted source, then uniform frame; global batches sliced by rank; yields ``(epoch, index)``.

    The frames of a source are the ones LeRobot's ``EpisodeAwareSampler`` would use (its
    episode selection and the policy's ``drop_n_last_frames``).
    """

    def __init__(
        self,
        dataset: MixtureDataset,
        *,
        batch_size: int,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
        drop_n_last_frames: int = 0,
    ) -> None:
        from lerobot.datasets import EpisodeAwareSampler

        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is outside [0, {num_replicas}).")
        self.batch_size = batch_size
        self.num_replicas = num_replicas
        self.rank = rank
        self.seed = seed
        self.source_names = list(dataset.sampling_names)
        self.offsets = dataset.offsets
        self.frames = []
        for source in dataset.datasets:
            self.frames.append(
                EpisodeAwareSampler(
                    source.meta.episodes["dataset_from_index"],
                    source.meta.episodes["dataset_to_index"],
                    episode_indices_to_use=source.episodes,
                    drop_n_last_frames=drop_n_last_frames,
                    shuffle=False,
                    absolute_to_relative_idx=getattr(source, "absolute_to_relative_idx", None),
                )
            )
        self.usable = np.asarray([f._num_frames for f in self.frames], dtype=np.int64)
        self.probabilities = np.asarray(dataset.meta.source_probabilities, dtype=np.float64)
        self._cdf = np.cumsum(self.probabilities)
        self._cdf[-1] = 1.0
        self.draws_per_epoch = int(self.usable.sum())
        if self.batches_per_epoch == 0:
            raise TrainerSetupError(
                f"The mixture has {self.draws_per_epoch} usable frames, fewer than one global batch "
                f"(--batch_size={batch_size} x {num_replicas} process(es)). Lower --batch_size or use more data."
            )
        self._epoch = 0
        self._start_batch = 0

    @property
    def batches_per_epoch(self) -> int:
        return self.draws_per_epoch // (self.batch_size * self.num_replicas)

    def global_draws(self, epoch: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """Sources and positions (within the source's usable frames) of global batch ``batch``."""
        rng = np.random.Generator(np.random.PCG64(derive_seed(self.seed, epoch, batch, 0x313C)))
        n = self.batch_size * self.num_replicas
        sources = np.minimum(np.searchsorted(self._cdf, rng.random(n), side="right"), len(self._cdf) - 1)
        positions = np.minimum(
            np.floor(rng.random(n) * self.usable[sources]).astype(np.int64), self.usable[sources] - 1
        )
        return sources, positions

    def rank_indices(self, epoch: int, batch: int) -> list[int]:
        """This rank's mixture indices of global batch ``batch`` (its slice of the draws)."""
        sources, positions = self.global_draws(epoch, batch)
        lo = self.rank * self.batch_size
        return [
            int(self.offsets[s]) + int(self.frames[s]._frame_index(int(p)))
            for s, p in zip(
                sources[lo : lo + self.batch_size], positions[lo : lo + self.batch_size], strict=True
            )
        ]

    def source_counts(self, epoch: int, batch: int) -> list[int]:
        """Frames per source in global batch ``batch`` (every rank's), without communication."""
        sources, _ = self.global_draws(epoch, batch)
        return np.bincount(sources, minlength=len(self.source_names)).tolist()

    def fingerprint(self) -> dict[str, Any]:
        """What must match for an exact resume."""
        return {
            "sources": self.source_names,
            "probabilities": [round(float(p), 12) for p in self.probabilities],
            "usable_frames": self.usable.tolist(),
        }

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, start = self.next_epoch()
        for batch in range(start, self.batches_per_epoch):
            for index in self.rank_indices(epoch, batch):
                yield (epoch, index)

    def __len__(self) -> int:
        return self.batches_per_epoch * self.batch_size


# --------------------------------------------------------------------------- dry run
def model_spaces(policy: Any, harmonised: Harmonised, index: int) -> dict[str, Any]:
    """What reaches the model from source ``index``: its cameras (and the filler ones), the state
    and action sizes after every transform of the policy. Read through the policy config's
    generic surface: ``input_features`` / ``output_features`` set on a copy, LeRobot's
    ``validate_features()`` (what ``make_policy`` runs: it maps the action to the model's), then
    ``model_input_features`` where the config has it (the inputs after its observation
    transforms), else ``input_features``."""
    import copy

    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    own = harmonised.source_features[index]
    features = dataset_to_policy_features(
        {k: v for k, v in harmonised.features.items() if k not in META_KEYS}
    )
    config = copy.deepcopy(policy)
    config.input_features = {k: ft for k, ft in features.items() if ft.type is not FeatureType.ACTION}
    config.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    try:
        if hasattr(config, "validate_features"):  # LeRobot's hook make_policy calls (drops / maps spaces)
            config.validate_features()
        model_in = dict(getattr(config, "model_input_features", None) or config.input_features)
        model_out = dict(config.output_features)
    except Exception as e:  # a transform that does not fit the source's space
        return {"error": f"{type(e).__name__}: {e}"}

    def size(feats: dict[str, Any], key: str) -> list[int] | None:
        return list(feats[key].shape) if key in feats else None

    return {
        "cameras": [k for k in harmonised.cameras if k in own],
        "filler_cameras": [k for k in harmonised.cameras if k not in own],
        "state": {
            "source": list(_shape(own[OBS_STATE])) if OBS_STATE in own else None,
            "model": size(model_in, OBS_STATE),
        },
        "action": {"source": list(_shape(own[ACTION])), "model": size(model_out, ACTION)},
    }


def describe_mixture(cfg: TrainConfig) -> dict[str, Any]:
    """The resolved mixture for ``--dry-run``: sources (weights, cameras, task column, statistics
    group, frames, features, what reaches the model), statistics groups, normalisation."""
    mixture = load_mixture_config(cfg.dataset.mixture)
    sources = resolve_sources(mixture, cfg.dataset.root)
    report: dict[str, Any] = {
        "file": str(cfg.dataset.mixture),
        "name": mixture.name or Path(cfg.dataset.mixture).stem,
        "num_sources": len(sources),
        "sampling": "equal source probability"
        if len({s.weight for s in sources}) == 1
        else "weighted source probability",
        "sources": [],
    }
    metas: list[Any] = []
    for src in sources:
        entry: dict[str, Any] = {
            "name": src.name,
            "repo_id": src.repo_id,
            "root": None if src.root is None else str(src.root),
            "weight": src.weight,
            "probability": src.probability,
            "cameras": src.cameras,
            "rename_map": src.rename_map,
            "episodes": src.episodes,
            "task_from": src.task_from,
            "stats_group": src.stats_group,
        }
        try:
            meta = load_source_metadata(src)
        except TrainerSetupError as e:
            meta = None
            entry["frames"] = "unavailable offline" if _offline() else "unavailable"
            entry["features"] = "unavailable offline" if _offline() else "unavailable"
            if isinstance(e, DatasetCheckError):
                entry["error"] = str(e)
        else:
            entry["frames"] = int(meta.total_frames)
            entry["episodes_total"] = int(meta.total_episodes)
            try:
                entry["features"] = {
                    k: list(_shape(v)) for k, v in renamed_features(src, meta.features).items()
                }
            except MixtureFeatureError as e:
                entry["features"] = f"unmappable: {e}"
        metas.append(meta)
        report["sources"].append(entry)
    groups = list(dict.fromkeys(s.stats_group for s in sources))
    mapping = getattr(cfg.policy, "normalization_mapping", None) or {}
    report["normalization"] = {
        "per_source": True,
        "sources": groups,
        "stats_groups": {g: [s.name for s in sources if s.stats_group == g] for g in groups},
        "stats_merge": mixture.stats_merge,
        "modes": {str(k): str(getattr(v, "value", v)) for k, v in mapping.items()},
        "eval": "choose the statistics group with --policy.norm_source=NAME (lerobot-eval) / "
        "--norm-source NAME (lerobot-layerroute-serve), StarVLA's unnorm_key",
    }
    if all(m is not None for m in metas):
        try:
            h = harmonise(
                sources,
                [m.features for m in metas],
                max_state_dim=getattr(cfg.policy, "max_state_dim", None),
                max_action_dim=getattr(cfg.policy, "max_action_dim", None),
            )
        except MixtureFeatureError as e:
            report["features"] = f"unmappable: {e}"
        else:
            report["features"] = {k: list(_shape(v)) for k, v in h.features.items() if k not in META_KEYS}
            report["padded"] = {"vectors": h.padded_vectors, "cameras": h.padded_cameras}
            for src, entry in zip(sources, report["sources"], strict=True):
                entry["model_inputs"] = model_spaces(cfg.policy, h, src.index)
    else:
        report["features"] = "unavailable offline" if _offline() else "unavailable"
    return report
