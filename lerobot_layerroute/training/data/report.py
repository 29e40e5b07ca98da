"""The resolved mixture for ``--dry-run``: sources (weights, cameras, task column, statistics
group, frames, features, what reaches the model), statistics groups and normalisation."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from lerobot.utils.constants import ACTION, OBS_STATE

from ..errors import DatasetCheckError, TrainerSetupError
from .harmonise import META_KEYS, Harmonised, feature_shape, harmonise, renamed_features
from .paths import hub_offline, load_source_metadata, resolve_sources
from .spec import MixtureFeatureError, load_mixture_config

if TYPE_CHECKING:
    from ..config import TrainConfig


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
            "source": list(feature_shape(own[OBS_STATE])) if OBS_STATE in own else None,
            "model": size(model_in, OBS_STATE),
        },
        "action": {"source": list(feature_shape(own[ACTION])), "model": size(model_out, ACTION)},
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
            entry["frames"] = "unavailable offline" if hub_offline() else "unavailable"
            entry["features"] = "unavailable offline" if hub_offline() else "unavailable"
            if isinstance(e, DatasetCheckError):
                entry["error"] = str(e)
        else:
            entry["frames"] = int(meta.total_frames)
            entry["episodes_total"] = int(meta.total_episodes)
            try:
                entry["features"] = {
                    k: list(feature_shape(v)) for k, v in renamed_features(src, meta.features).items()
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
            report["features"] = {
                k: list(feature_shape(v)) for k, v in h.features.items() if k not in META_KEYS
            }
            report["padded"] = {"vectors": h.padded_vectors, "cameras": h.padded_cameras}
            for src, entry in zip(sources, report["sources"], strict=True):
                entry["model_inputs"] = model_spaces(cfg.policy, h, src.index)
    else:
        report["features"] = "unavailable offline" if hub_offline() else "unavailable"
    return report
