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


def save_tiny_pi05_base(
    out_dir: Path,
    *,
    tokenizer_dir: Path,
    input_features: dict,
    output_features: dict,
    seed: int = 0,
) -> Path:
    """A LeRobot ``pi05`` checkpoint with the tiny preset's shapes: the stand-in of ``lerobot/pi05_base``.

    Written the way LeRobot writes one (``PI05Policy.save_pretrained`` of the base weights, LeRobot's
    own pi0.5 processors), so a pi05_layerroute run with ``--policy.preset=tiny`` and
    ``--policy.pretrained_path=out_dir`` (``PRETRAINED_PATH`` of the paper run scripts) loads it as
    its base exactly as it loads the real one. The processors' tokenizer is ``tokenizer_dir``
    (LeRobot's factory names PaliGemma's hub id, which offline cannot load).
    """
    import torch
    from lerobot.policies.pi05 import processor_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch

    from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import (
        PI05LayerRouteConfig,
    )
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    routed_cfg = PI05LayerRouteConfig(
        preset="tiny",
        tokenizer_name=str(tokenizer_dir),
        device="cpu",
        input_features=dict(input_features),
        output_features=dict(output_features),
    )
    torch.manual_seed(seed)
    base = PI05LayerRoutePolicy(routed_cfg)
    base.__class__ = PI05Policy  # the same base modules, run and saved by LeRobot's own classes
    base.model.__class__ = PI05Pytorch
    del base.model.layerroute
    base.config = PI05Config(
        device="cpu",
        input_features=dict(input_features),
        output_features=dict(output_features),
        chunk_size=routed_cfg.chunk_size,
        n_action_steps=routed_cfg.n_action_steps,
        image_resolution=routed_cfg.image_resolution,
    )
    out_dir = Path(out_dir)
    base.save_pretrained(out_dir)

    lerobot_tokenizer_step = processor_pi05.TokenizerProcessorStep

    def local_tokenizer_step(**kwargs):
        return lerobot_tokenizer_step(**{**kwargs, "tokenizer_name": str(tokenizer_dir)})

    processor_pi05.TokenizerProcessorStep = local_tokenizer_step
    try:
        preprocessor, postprocessor = processor_pi05.make_pi05_pre_post_processors(base.config)
    finally:
        processor_pi05.TokenizerProcessorStep = lerobot_tokenizer_step
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir
