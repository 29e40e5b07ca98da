"""Configuration of ``pi05_layerroute``: LeRobot's pi0.5 with the LayerRoute interface.

Every field of LeRobot's ``PI05Config`` keeps its meaning; this class adds the preset,
the tokenizer location, the routing switches and the paper's pi0.5 optimisation
schedule (App. Table 8: AdamW 5e-5, betas (0.9, 0.95), eps 1e-8, weight decay 1e-8,
clip 1.0, 5K linear warmup then constant).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from lerobot.configs import PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_layerroute.policies.action_transforms import build_action_transforms, resolve_action_features
from lerobot_layerroute.policies.common import lookup_preset
from lerobot_layerroute.policies.lr_schedules import ScaledWarmupConstantSchedulerConfig
from lerobot_layerroute.policies.observation_transforms import (
    check_observation_transforms,
    model_input_features,
    without_state,
)
from lerobot_layerroute.routing import RoutingConfig

from .presets import PI05_PRESETS, PI05BackboneSpec

#: Parameter groups of ``get_optim_params`` (App. Table 8: one learning rate for both).
PARAMETER_GROUPS = ("base", "routing")


@PreTrainedConfig.register_subclass("pi05_layerroute")
@dataclass
class PI05LayerRouteConfig(PI05Config):
    #: ``full`` is the paper's size (PaliGemma 2B + Gemma 300M expert); ``tiny`` a
    #: random-initialised miniature of the same architecture that trains on a CPU.
    preset: str = "full"
    #: Hub id or local directory of the tokenizer used by the processor pipeline.
    tokenizer_name: str = "google/paligemma-3b-pt-224"
    #: Router / reread switches, route rule and memory layers (None takes the preset's).
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    #: Heads of the per-layer action-to-VLM cross-attention adapter (App.: H = 8).
    adapter_heads: int = 8
    #: Inference: compute router keys and the adapter's per-candidate keys/values once per
    #: observation instead of at every Euler step (same actions up to float rounding).
    inference_cache: bool = True
    #: Inference: ``torch.compile`` the denoising step (the part repeated every Euler step,
    #: static shapes), with LeRobot's ``compile_mode``; the prefix stays eager. Narrower than
    #: ``compile_model`` (LeRobot's: all of ``sample_actions`` and the training ``forward``).
    compile_denoise_step: bool = False
    #: Inference: ``torch.compile`` the whole sampling (the prefix pass and the denoising loop,
    #: static shapes) with ``compile_mode`` (issue 23; ``"reduce-overhead"`` on CUDA adds CUDA
    #: graphs); it supersedes ``compile_denoise_step``. RTC inference stays eager.
    compile_sampling: bool = False
    #: Camera frames are resized (with padding) to this; None: the preset's size (224 at ``full``).
    image_resolution: tuple[int, int] | None = None
    #: Evaluation of a multi-source checkpoint (``--dataset.mixture``): the source whose
    #: statistics normalise observations and un-normalise actions
    #: (``lerobot-eval --policy.norm_source=NAME``; StarVLA calls this the ``unnorm_key``). A
    #: checkpoint trained on several sources refuses to run without it; a single-dataset
    #: checkpoint needs none (see :mod:`lerobot_layerroute.policies.normalization`).
    norm_source: str | None = None
    #: Registered processor steps (``ProcessorStepRegistry`` names) the preprocessor applies to
    #: the observation right after normalisation and before the state is discretised into the
    #: prompt, in order: e.g. RoboCasa-GR1's ``[layerroute_state_select]`` (the 29 arm, hand and
    #: waist joints of the 44-value GR1 state; see
    #: :mod:`lerobot_layerroute.policies.observation_transforms`). Set by the mixture / dataset
    #: config file (``--policy.observation_transforms``), never by code.
    observation_transforms: list[str] = field(default_factory=list)
    #: Constructor arguments of those steps by registry name, e.g.
    #: ``{"layerroute_state_select": {"slices": [[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]}}``.
    observation_transform_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: Whether the policy takes the robot state. False (the SimplerEnv paper runs: StarVLA's
    #: SimplerEnv models take no state and its SimplerEnv client sends none, issue 21):
    #: ``observation.state`` is left out of ``input_features`` (the saved config has none, a
    #: server serves frames without it) and the prompt is ``"Task: <task>;\nAction: "``.
    use_state: bool = True
    #: Registered action steps (see :mod:`lerobot_layerroute.policies.action_transforms`) that map
    #: the dataset's action to the model's, e.g. RoboCasa-GR1's ``[layerroute_action_select]``
    #: (29 of the 44 GR1 dimensions); ``output_features["action"]`` is then the model's (29-D)
    #: and the postprocessor un-normalises and returns those 29 values in the selected order.
    action_transforms: list[str] = field(default_factory=list)
    #: Constructor arguments of those steps by registry name, e.g. ``{"layerroute_action_select":
    #: {"slices": [[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]}}`` (``dim``, the dataset's
    #: action width, is recorded at training).
    action_transform_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: With ``action_transforms``: the postprocessor returns the full (dataset-width) action,
    #: the unselected dimensions set to ``action_fill_value``, for envs that want the full vector.
    full_action_output: bool = False
    action_fill_value: float = 0.0

    # The paper's pi0.5 schedule (App. "Optimization details", Table 8).
    optimizer_lr: float = 5e-5
    #: Learning rates of parameter groups that differ from ``optimizer_lr``, by group name
    #: (``base``, ``routing``: the adapter + routing parameters), e.g. ``{"routing": 1e-4}``.
    optimizer_group_lrs: dict[str, float] = field(default_factory=dict)
    optimizer_weight_decay: float = 1e-8
    scheduler_warmup_steps: int = 5_000
    #: Training length the warmup is specified for; shorter runs scale the warmup down.
    scheduler_reference_steps: int = 30_000

    def __post_init__(self) -> None:
        spec = self.backbone_spec
        if self.image_resolution is None:
            self.image_resolution = (spec.image_size, spec.image_size)
        self.image_resolution = tuple(self.image_resolution)
        super().__post_init__()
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
        self.routing.validate_layers(vlm_depth=spec.vlm_depth, action_depth=spec.action_depth)
        unknown = sorted(set(self.optimizer_group_lrs) - set(PARAMETER_GROUPS))
        if unknown:
            raise ValueError(
                f"policy.optimizer_group_lrs has unknown group(s) {unknown}; the groups are "
                f"{list(PARAMETER_GROUPS)}."
            )
        if self.adapter_heads < 1 or spec.expert.width % self.adapter_heads:
            raise ValueError(
                f"policy.adapter_heads={self.adapter_heads} must divide the expert width {spec.expert.width}."
            )

    @classmethod
    def from_base_config(cls, base: PI05Config, **overrides) -> PI05LayerRouteConfig:
        """A routed config that keeps every field of a LeRobot ``pi05`` config."""
        names = {f.name for f in fields(cls) if f.init} & {f.name for f in fields(base) if f.init}
        values = {name: getattr(base, name) for name in names}
        values.update(overrides)
        return cls(**values)

    @property
    def backbone_spec(self) -> PI05BackboneSpec:
        return lookup_preset(PI05_PRESETS, self.preset)

    @property
    def model_input_features(self) -> dict[str, PolicyFeature]:
        """``input_features`` after the ``observation_transforms``: what the network receives."""
        return model_input_features(
            self.input_features, self.observation_transforms, self.observation_transform_args
        )

    def group_learning_rates(self) -> dict[str, float]:
        """The learning rate of every parameter group: ``optimizer_lr`` unless overridden."""
        return {**dict.fromkeys(PARAMETER_GROUPS, self.optimizer_lr), **self.optimizer_group_lrs}

    def validate_features(self) -> None:
        super().validate_features()  # LeRobot's adds a state feature where there is none
        self.input_features = without_state(self.input_features, self.use_state)
        resolve_action_features(self)  # the dataset's action -> the model's (policy.action_transforms)
        action = self.output_features[ACTION].shape[0]
        if action > self.max_action_dim:
            raise ValueError(
                f"The action dimension {action} is larger than policy.max_action_dim={self.max_action_dim}; "
                "raise policy.max_action_dim."
            )
        if not self.use_state:
            return
        state = self.model_input_features[OBS_STATE].shape[0]  # after the observation transforms
        if state > self.max_state_dim:
            raise ValueError(
                f"The state dimension {state} is larger than policy.max_state_dim={self.max_state_dim}; "
                "raise policy.max_state_dim (or select the joints the model needs with "
                "policy.observation_transforms=[layerroute_state_select])."
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> ScaledWarmupConstantSchedulerConfig:
        return ScaledWarmupConstantSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            reference_steps=self.scheduler_reference_steps,
        )
