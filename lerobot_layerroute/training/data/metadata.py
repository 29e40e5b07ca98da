"""A mixture's metadata (``dataset.meta``): LeRobot's metadata surface over the harmonised features,
with every statistics group's statistics and features (no frames read)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lerobot.utils.constants import ACTION, OBS_STATE

from .checks import check_stats
from .harmonise import Harmonised, group_features, harmonise, renamed_stats
from .paths import ResolvedSource, load_source_metadata, resolve_sources
from .spec import MixtureError, load_mixture_config
from .stats import STATS_MERGE, merge_stats

if TYPE_CHECKING:
    from ..config import TrainConfig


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
            self.source_features[group] = group_features(group, members, own)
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
        check_stats(src.label, Path(meta.root), meta.stats, native, norm_map)
    name = mixture.name or Path(cfg.dataset.mixture).stem
    return MixtureMetadata(
        sources,
        metas,
        harmonised,
        mixture_name=name,
        mixture_path=str(cfg.dataset.mixture),
        stats_merge=mixture.stats_merge,
    )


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
