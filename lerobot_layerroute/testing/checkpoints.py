"""Untrained checkpoints for tests and the demo (built as ``lerobot-train`` builds a policy)."""

from __future__ import annotations

from pathlib import Path


def save_initial_checkpoint(
    out_dir: Path,
    *,
    dataset_root: Path,
    repo_id: str,
    tokenizer_dir: Path,
    seed: int = 1000,
    policy_type: str = "pi05_layerroute",
    **config: object,
) -> Path:
    """Write an *untrained* tiny checkpoint of ``policy_type`` for the dataset at ``dataset_root``.

    The policy is built as ``lerobot-train`` builds it (``make_policy`` with the dataset's
    metadata after ``set_seed(seed)``), with processors holding the dataset's normalisation
    statistics, and saved like a ``pretrained_model`` directory, so ``lerobot-eval
    --policy.path=out_dir`` evaluates the policy before any training step. ``config`` holds
    extra config fields (``chunk_size``, ``max_state_dim``, ...); ``tokenizer_dir`` is the
    ``tokenizer_name`` (for ``starvla_layerroute``: a tiny Qwen-VL processor directory).
    """
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed

    from lerobot_layerroute.plugin import register_plugins

    register_plugins()

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    config_cls = PreTrainedConfig.get_choice_class(policy_type)
    cfg = config_cls(
        preset="tiny", tokenizer_name=str(tokenizer_dir), device="cpu", push_to_hub=False, **config
    )
    set_seed(seed)
    policy = make_policy(cfg, ds_meta=meta)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    out_dir = Path(out_dir)
    policy.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir
