"""Configuration of ``starvla_layerroute``: StarVLA-pi (Qwen-VL + action DiT) with LayerRoute.

Defaults follow the paper (§4.3, §5.1, App. Table 8): Qwen3-VL-4B, a 36-block DiT at the
VLM width, six cached VLM states after layers [5, 11, 17, 23, 29, 35], reread states
retained after the odd blocks, AdamW (0.9, 0.95), eps 1e-8, weight decay 1e-8, clip 1.0,
VLM lr 2.5e-5, action + routing lr 1e-4, 5K warmup then cosine decay to 1e-7.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION

from lerobot_layerroute.policies.action_transforms import build_action_transforms, resolve_action_features
from lerobot_layerroute.policies.common import lookup_preset
from lerobot_layerroute.policies.lr_schedules import ScaledWarmupCosineSchedulerConfig
from lerobot_layerroute.policies.observation_transforms import (
    check_observation_transforms,
    model_input_features,
    without_state,
)
from lerobot_layerroute.routing import RoutingConfig

from .presets import STARVLA_PRESETS, StarVLABackboneSpec

#: Parameter groups and their learning rates (paper: VLM 2.5e-5, action and routing 1e-4).
DEFAULT_GROUP_LRS: dict[str, float] = {"vlm": 2.5e-5, "action": 1e-4, "routing": 1e-4}
#: Parameter groups of ``get_optim_params``.
PARAMETER_GROUPS = tuple(DEFAULT_GROUP_LRS)


@PreTrainedConfig.register_subclass("starvla_layerroute")
@dataclass
class StarVLALayerRouteConfig(PreTrainedConfig):
    #: ``full``: Qwen3-VL-4B + 36-block DiT. ``tiny``: random-initialised miniature Qwen3-VL
    #: and DiT of the same architecture (CPU, no download).
    preset: str = "full"
    #: VLM hub id or local directory (Qwen3-VL, Qwen2.5-VL or another VLM with the same interface).
    vlm_name_or_path: str = "Qwen/Qwen3-VL-4B-Instruct"
    #: Processor/tokenizer hub id or directory; None: ``vlm_name_or_path``'s.
    tokenizer_name: str | None = None
    #: Load the VLM's pretrained weights when the policy is built from scratch.
    load_vlm_weights: bool = True
    #: Router / reread switches, route rule and memory layers (None takes the preset's).
    routing: RoutingConfig = field(default_factory=RoutingConfig)

    n_obs_steps: int = 1
    chunk_size: int = 16
    n_action_steps: int = 16
    #: Images are resized to this before the VLM processor; None: the preset's size
    #: (StarVLA trains at 224, the ``full`` preset's).
    image_resolution: tuple[int, int] | None = None
    num_inference_steps: int = 4
    #: Flow-matching time ``t = s (1 - u)``, ``u ~ Beta(alpha, beta)`` (GR00T/StarVLA).
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    #: QwenPI repeats every sample with fresh noise this many times per step.
    repeated_diffusion_steps: int = 2
    #: DiT width; None follows the VLM width (QwenPI), otherwise the VLM states are projected.
    dit_width: int | None = None
    #: Width of the action head's action vector: a narrower dataset action is zero-padded to it
    #: and its padded dimensions add no loss; predictions are cut back to the dataset's size.
    #: None: the dataset's action size (a mixture sets it to its padded action size).
    max_action_dim: int | None = None
    #: Largest state a mixture pads its sources' states to where they differ; None: the
    #: largest source's (a mixture sets it).
    max_state_dim: int | None = None
    #: Evaluation of a multi-source checkpoint (``--dataset.mixture``): the source whose
    #: statistics normalise observations and un-normalise actions
    #: (``lerobot-eval --policy.norm_source=NAME``; StarVLA calls this the ``unnorm_key``). A
    #: checkpoint trained on several sources refuses to run without it; a single-dataset
    #: checkpoint needs none (see :mod:`lerobot_layerroute.policies.normalization`).
    norm_source: str | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    #: Registered processor steps (``ProcessorStepRegistry`` names) the preprocessor applies to
    #: the observation right after normalisation, in order: e.g. RoboCasa-GR1's
    #: ``[layerroute_state_select, layerroute_joint_sincos]`` (29 joints -> 58 sines/cosines; see
    #: :mod:`lerobot_layerroute.policies.observation_transforms`). Set by the mixture / dataset
    #: config file (``--policy.observation_transforms``), never by code.
    observation_transforms: list[str] = field(default_factory=list)
    #: Constructor arguments of those steps by registry name, e.g.
    #: ``{"layerroute_joint_sincos": {"groups": [7, 7, 6, 6, 3]}}``.
    observation_transform_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: Whether the policy takes the robot state. False (the SimplerEnv paper runs: StarVLA's
    #: SimplerEnv models take no state and its SimplerEnv client sends none, issue 21):
    #: ``observation.state`` is left out of ``input_features`` (the saved config has none, a
    #: server serves frames without it) and the action head has no state encoder.
    use_state: bool = True
    #: Registered action steps (see :mod:`lerobot_layerroute.policies.action_transforms`) that map
    #: the dataset's action to the model's, e.g. RoboCasa-GR1's ``[layerroute_action_select]``
    #: (29 of the 44 GR1 dimensions, in StarVLA's evaluator order); ``output_features["action"]``
    #: is then the model's (29-D) and the postprocessor returns those 29 values un-normalised.
    action_transforms: list[str] = field(default_factory=list)
    #: Constructor arguments of those steps by registry name, e.g. ``{"layerroute_action_select":
    #: {"slices": [[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]}}`` (``dim``, the dataset's
    #: action width, is recorded at training).
    action_transform_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: With ``action_transforms``: the postprocessor returns the full (dataset-width) action,
    #: the unselected dimensions set to ``action_fill_value``, for envs that want the full vector.
    full_action_output: bool = False
    action_fill_value: float = 0.0

    #: Learning rates by parameter group (``vlm``, ``action``, ``routing``); groups not named
    #: keep the paper's (:data:`DEFAULT_GROUP_LRS`), e.g. ``{"routing": 3e-4}``.
    optimizer_group_lrs: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_GROUP_LRS))
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-8
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 5_000
    #: Training length the warmup is specified for; shorter runs scale the warmup down.
    scheduler_reference_steps: int = 30_000
    scheduler_min_lr: float = 1e-7

    #: Inference: prepare each router site's plan (keys folded into the query projection,
    #: or the fixed alpha and mixture) once per observation for every denoising step.
    inference_cache: bool = True
    #: Inference: ``torch.compile`` the DiT velocity of each denoising step (static shapes);
    #: the VLM stays eager. ``compile_mode`` is passed to ``torch.compile``.
    compile_denoise_step: bool = False
    #: Inference: ``torch.compile`` the whole sampling after the processor (the VLM pass, the
    #: router caches and the denoising loop; static shapes) with ``compile_mode`` (issue 23);
    #: it supersedes ``compile_denoise_step``.
    compile_sampling: bool = False
    compile_mode: str = "default"
    #: With ``dit_width`` != the VLM width, project the cached VLM states to the DiT width.
    project_vlm: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        spec = self.backbone_spec
        if self.image_resolution is None:
            self.image_resolution = (spec.image_size, spec.image_size)
        self.image_resolution = tuple(self.image_resolution)
        unknown = sorted(set(self.optimizer_group_lrs) - set(PARAMETER_GROUPS))
        if unknown:
            raise ValueError(
                f"policy.optimizer_group_lrs has unknown group(s) {unknown}; the groups are "
                f"{list(PARAMETER_GROUPS)}."
            )
        check_observation_transforms(
            self.observation_transforms,
            self.observation_transform_args,
            self.normalization_mapping,
            use_state=self.use_state,
        )
        build_action_transforms(self.action_transforms, self.action_transform_args)  # checked early
        self.input_features = without_state(self.input_features, self.use_state)
        resolve_action_features(self)
        self.routing.with_defaults(spec.vlm_layers, spec.action_memory_layers)
        # The VLM depth is checked when the VLM is built (any VLM id may be configured).
        self.routing.validate_layers(vlm_depth=None, action_depth=spec.action_depth)
        if self.dit_width is not None and self.dit_width < 1:
            raise ValueError(
                f"policy.dit_width must be positive (or None to follow the VLM), got {self.dit_width}."
            )
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})."
            )

    @property
    def backbone_spec(self) -> StarVLABackboneSpec:
        return lookup_preset(STARVLA_PRESETS, self.preset)

    def group_learning_rates(self) -> dict[str, float]:
        """The learning rate of every parameter group: the paper's unless overridden."""
        return {**DEFAULT_GROUP_LRS, **self.optimizer_group_lrs}

    @property
    def model_input_features(self) -> dict[str, PolicyFeature]:
        """``input_features`` after the ``observation_transforms``: what the network receives."""
        return model_input_features(
            self.input_features, self.observation_transforms, self.observation_transform_args
        )

    @property
    def processor_name(self) -> str:
        return self.vlm_name_or_path if self.tokenizer_name is None else self.tokenizer_name

    def validate_features(self) -> None:
        self.input_features = without_state(self.input_features, self.use_state)
        resolve_action_features(self)  # the dataset's action -> the model's (policy.action_transforms)
        if not self.image_features:
            raise ValueError("starvla_layerroute needs at least one camera (a VISUAL input feature).")
        if ACTION not in self.output_features:
            raise ValueError("starvla_layerroute needs an 'action' output feature.")
        if self.output_features[ACTION].type is not FeatureType.ACTION:
            raise ValueError("The 'action' feature must be of type ACTION.")
        action = self.output_features[ACTION].shape[0]
        if self.max_action_dim is not None and action > self.max_action_dim:
            raise ValueError(
                f"The action dimension {action} is larger than policy.max_action_dim={self.max_action_dim}; "
                "raise policy.max_action_dim (or leave it unset)."
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.group_learning_rates()["action"],
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> ScaledWarmupCosineSchedulerConfig:
        """5K warmup, then every group decays by a half cosine to 1e-7 over the run."""
        return ScaledWarmupCosineSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            reference_steps=self.scheduler_reference_steps,
            min_lr=self.scheduler_min_lr,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
