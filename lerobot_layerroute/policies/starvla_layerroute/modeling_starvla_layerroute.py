"""``starvla_layerroute``: StarVLA-pi (a Hugging Face VLM + action DiT) with LayerRoute.

The VLM runs once per observation through its own processor; the hidden states after
``routing.vlm_layers`` (or, router off, after each cross block's fixed layer) are cached
with the valid-token mask and read by the DiT blocks (:mod:`.layerroute_starvla`).
"""

from __future__ import annotations

import builtins
import logging
from collections import deque
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_layerroute.policies.action_transforms import model_action_mask
from lerobot_layerroute.policies.common import (
    ROUTING_PREFIX,
    LayerRoutePolicy,
    RoutedModel,
    compiled_method,
    pop_hub_kwargs,
)
from lerobot_layerroute.policies.normalization import (
    ACTION_DIM_MASK,
    absent_camera_ok,
    bind_norm_source,
    padded_cameras,
)
from lerobot_layerroute.policies.weight_loading import load_routed_state_dict
from lerobot_layerroute.routing import RoutingRecorder

from .backbone import build_vlm
from .configuration_starvla_layerroute import StarVLALayerRouteConfig
from .dit import DiTSpec, StarVLAActionHead
from .layerroute_starvla import StarVLALayerRoute, VLMContext
from .vlm import VLMHiddenStateCache

VLM_PREFIX = "model.vlm."


class StarVLALayerRoutePytorch(RoutedModel, nn.Module):
    """VLM hidden-state cache + action head + LayerRoute, with the flow-matching objective.

    ``vlm`` is a built ``(model, processor)`` pair; None builds it for the preset
    (:func:`.backbone.build_vlm`).
    """

    def __init__(self, config: StarVLALayerRouteConfig, vlm: tuple[nn.Module, Any] | None = None) -> None:
        super().__init__()
        self.config = config
        spec = config.backbone_spec
        model, processor = build_vlm(config) if vlm is None else vlm
        vlm_depth, vlm_width = _text_sizes(model)
        config.routing.validate_layers(vlm_depth=vlm_depth, action_depth=spec.action_depth)
        width = vlm_width if config.dit_width is None else config.dit_width
        if width != vlm_width and not config.project_vlm:
            raise ValueError(
                f"policy.dit_width={width} differs from the VLM width {vlm_width}: set policy.project_vlm=true "
                "to project the VLM states, or leave policy.dit_width unset to follow the VLM."
            )
        self.vlm_proj = nn.Linear(vlm_width, width) if width != vlm_width else None
        self.layerroute = StarVLALayerRoute(config.routing, spec.num_blocks, width, width, vlm_depth)
        self.vlm = VLMHiddenStateCache(model, processor, self.layerroute.vlm_layers)
        action_dim = config.max_action_dim or config.output_features[ACTION].shape[0]
        state = config.model_input_features.get(OBS_STATE)  # after the observation transforms
        dit = DiTSpec.from_backbone(spec, width)
        self.head = StarVLAActionHead(dit, action_dim, state.shape[0] if state is not None else None)
        # CPU parameters: the distribution is sampled on the CPU (also when built on ``meta``).
        self.time_dist = torch.distributions.Beta(
            torch.tensor(config.time_beta_alpha, device="cpu"),
            torch.tensor(config.time_beta_beta, device="cpu"),
        )
        self.recorder: RoutingRecorder | None = None

    def encode_context(
        self, images: list[list[Tensor]], instructions: list[str], inference: bool = False
    ) -> VLMContext:
        """Run the VLM once: cached states per layer, the valid-token mask and the router caches."""
        inputs = self.vlm.prepare_inputs(images, instructions)
        return self.encode_inputs(dict(inputs.to(self.head.future_tokens.weight.device)), inference)

    def encode_inputs(self, inputs: dict[str, Tensor], inference: bool = False) -> VLMContext:
        """:meth:`encode_context` from the processor's tensors (the VLM pass onwards)."""
        out = self.vlm(**inputs)
        states = dict(zip(self.vlm.layers, out.states, strict=True))
        if self.vlm_proj is not None:
            states = {n: self.vlm_proj(v.to(self.vlm_proj.weight.dtype)) for n, v in states.items()}
        dtype = self.head.future_tokens.weight.dtype
        return self.context_from_states({n: v.to(dtype) for n, v in states.items()}, out.mask, inference)

    def context_from_states(
        self, states: dict[int, Tensor], mask: Tensor, inference: bool = False
    ) -> VLMContext:
        """The routers' context of cached VLM states (plus the inference caches when ``inference``)."""
        cache = self.config.inference_cache
        # inference with the cache: the route plans fold every site's keys at once instead
        context = self.layerroute.build_context(states, mask, cache_keys=cache and not inference)
        if inference and cache:
            self.layerroute.prepare_inference(context)
        return context

    def velocity(self, context: VLMContext, x_t: Tensor, t_discrete: Tensor, state: Tensor | None) -> Tensor:
        a, temb = self.head.embed(x_t, t_discrete, state)
        a = self.layerroute.run(self.head, a, temb, context, self.recorder)
        return self.head.decode(a, x_t.shape[1])

    def sample_time(self, batch: int, device: torch.device) -> Tensor:
        u = self.time_dist.sample((batch,)).to(device)
        return self.config.time_scale * (1 - u)

    def forward(
        self, images, instructions, state, actions, action_is_pad=None, action_dim_mask=None
    ) -> Tensor:
        """Per-element flow-matching loss [R*B, H, A] (R = repeated_diffusion_steps); zero on padded
        steps (``action_is_pad`` [B, H]) and padded action dimensions (``action_dim_mask`` [B, A])."""
        context = self.encode_context(images, instructions)
        repeats = self.config.repeated_diffusion_steps
        if repeats > 1:
            context = _repeat_context(context, repeats)
            actions = actions.repeat(repeats, 1, 1)
            state = None if state is None else state.repeat(repeats, 1)
        noise = torch.randn_like(actions)
        t = self.sample_time(actions.shape[0], actions.device)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * actions
        v = self.velocity(context, x_t, self.head.discretize(t), state)
        loss = F.mse_loss(v.float(), (actions - noise).float(), reduction="none")
        if action_is_pad is not None:
            keep = ~action_is_pad.repeat(repeats, 1) if repeats > 1 else ~action_is_pad
            loss = loss * keep[..., None]
        if action_dim_mask is not None:
            loss = loss * action_dim_mask.to(loss.dtype).repeat(repeats, 1)[:, None, :]
        return loss

    @torch.no_grad()
    def sample_actions(self, images, instructions, state, noise: Tensor | None = None) -> Tensor:
        """Forward-Euler integration from noise (t = 0) to actions (t = 1).

        ``compile_sampling``: everything after the processor runs as one compiled function.
        """
        device = self.head.future_tokens.weight.device
        inputs = dict(self.vlm.prepare_inputs(images, instructions).to(device))
        if noise is None:
            shape = (len(instructions), self.config.chunk_size, self.head.action_dim)
            noise = torch.randn(shape, device=device)
        if self.config.compile_sampling:
            return compiled_method(self, "integrate", self.config.compile_mode)(inputs, state, noise)
        return self.integrate(inputs, state, noise)

    def integrate(self, inputs: dict[str, Tensor], state: Tensor | None, noise: Tensor) -> Tensor:
        """The VLM pass, then the Euler steps from ``noise`` (what ``compile_sampling`` compiles)."""
        context = self.encode_inputs(inputs, inference=True)
        x = noise
        velocity = self.velocity
        if self.config.compile_denoise_step and not self.config.compile_sampling:
            velocity = compiled_method(self, "velocity", self.config.compile_mode)
        steps, batch = self.config.num_inference_steps, noise.shape[0]
        for k in range(steps):
            t_discrete = torch.full(
                (batch,), int(k / steps * self.head.spec.timestep_buckets), device=x.device
            )
            x = x + velocity(context, x, t_discrete, state) / steps
        return x


def _text_sizes(model: nn.Module) -> tuple[int, int]:
    text = getattr(model.config, "text_config", model.config)
    return text.num_hidden_layers, text.hidden_size


def _repeat_context(context: VLMContext, repeats: int) -> VLMContext:
    return VLMContext(
        states={n: v.repeat(repeats, 1, 1) for n, v in context.states.items()},
        mask=context.mask.repeat(repeats, 1),
        keys={b: k.repeat(repeats, 1, 1) for b, k in context.keys.items()},
        pooled=None if context.pooled is None else context.pooled.repeat(repeats, 1, 1),
        stacked=None if context.stacked is None else context.stacked.repeat(repeats, 1, 1, 1),
    )


class StarVLALayerRoutePolicy(LayerRoutePolicy, PreTrainedPolicy):
    """LeRobot policy ``starvla_layerroute``."""

    config_class = StarVLALayerRouteConfig
    name = "starvla_layerroute"

    def __init__(self, config: StarVLALayerRouteConfig, **kwargs) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = StarVLALayerRoutePytorch(config)
        self.loading_report: dict[str, list[str]] = {}
        self.reset()

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    # ------------------------------------------------------------------ inputs
    def _inputs(self, batch: dict[str, Any]) -> tuple[list[list[Tensor]], list[str], Tensor | None]:
        """Per sample its camera views (views flagged ``<camera>_is_pad``, a source without that
        camera, are left out), the instructions and the state."""
        missing = [k for k in self.config.image_features if k not in batch and not absent_camera_ok(batch, k)]
        if missing:
            present = sorted(k for k in batch if k.startswith("observation.image"))
            raise KeyError(
                f"starvla_layerroute expects camera key(s) {missing} that the batch lacks "
                f"(cameras present: {present})."
            )
        views, pads = [], []
        for key in self.config.image_features:
            if key not in batch:
                continue  # flagged absent for every sample
            img = batch[key]
            if img.ndim != 4 or img.shape[1] != 3:
                raise ValueError(f"{key} must be a [B, 3, H, W] image batch, got shape {tuple(img.shape)}.")
            if tuple(img.shape[-2:]) != tuple(self.config.image_resolution):
                img = F.interpolate(img.float(), size=self.config.image_resolution, mode="bilinear")
            views.append(img)
            pads.append(padded_cameras(batch, key))
        if not views:
            raise KeyError("starvla_layerroute needs at least one camera view in the batch.")
        images = [
            [v[i] for v, pad in zip(views, pads, strict=True) if pad is None or not bool(pad[i])]
            for i in range(views[0].shape[0])
        ]
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("starvla_layerroute needs the task instruction 'task' in the batch.")
        if isinstance(tasks, str):
            tasks = [tasks] * len(images)
        state = batch.get(OBS_STATE) if OBS_STATE in self.config.input_features else None
        if OBS_STATE in self.config.input_features and state is None:
            raise KeyError(f"starvla_layerroute was configured with '{OBS_STATE}' but the batch lacks it.")
        return images, list(tasks), state

    # --------------------------------------------------------------- training
    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict]:
        images, tasks, state = self._inputs(batch)
        actions = batch[ACTION]
        expected = self.config.output_features[ACTION].shape[0]
        if actions.shape[-1] != expected:
            raise ValueError(
                f"Batch actions have dimension {actions.shape[-1]}, the policy expects {expected}."
            )
        # Padded action dimensions add no loss: a mixture's per-source mask, and the head's
        # width beyond the dataset's action (policy.max_action_dim).
        mask = model_action_mask(self.config, batch.get(ACTION_DIM_MASK))  # action_transforms
        width = self.model.head.action_dim
        if mask is not None or width > expected:
            if mask is None:
                mask = torch.ones(actions.shape[0], expected, dtype=torch.bool, device=actions.device)
            mask = F.pad(mask.bool(), (0, width - expected))
            actions = F.pad(actions, (0, width - expected))
        losses = self.model(images, tasks, state, actions, batch.get("action_is_pad"), mask)
        if mask is None:
            per_sample = losses.mean(dim=(1, 2))
        else:  # the mean over each sample's own action dimensions
            valid = mask.to(losses.dtype).sum(-1).repeat(losses.shape[0] // mask.shape[0]).clamp_min(1)
            per_sample = losses.sum(dim=2).mean(dim=1) / valid
        loss = per_sample if reduction == "none" else per_sample.mean()
        return loss, {"loss": per_sample.mean().item()}

    # -------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        self.check_action_features()
        self.eval()
        images, tasks, state = self._inputs(batch)
        actions = self.model.sample_actions(images, tasks, state, noise=noise)
        return actions[..., : self.config.output_features[ACTION].shape[0]]  # the head may be wider

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> Tensor:
        self.eval()
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    # ---------------------------------------------------------------- weights
    def get_optim_params(self) -> list[dict[str, Any]]:
        """Three groups: VLM (base), action module, routing (App. Table 8 learning rates)."""
        groups: dict[str, list[nn.Parameter]] = {"vlm": [], "action": [], "routing": []}
        for name, param in self.named_parameters():
            if not param.requires_grad:
                continue
            if name.startswith(VLM_PREFIX):
                groups["vlm"].append(param)
            elif self.is_routing_key(name):
                groups["routing"].append(param)
            else:
                groups["action"].append(param)
        lrs = self.config.group_learning_rates()
        return [{"params": p, "lr": lrs[name], "name": name} for name, p in groups.items() if p]

    @classmethod
    def from_pretrained(
        cls: builtins.type[StarVLALayerRoutePolicy],
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        strict: bool = True,
        **kwargs,
    ) -> StarVLALayerRoutePolicy:
        """Load a checkpoint; one without LayerRoute weights loads as the base (reported)."""
        hub_kwargs, local_only = pop_hub_kwargs(kwargs)
        saved = PreTrainedConfig.from_pretrained(
            pretrained_name_or_path, local_files_only=local_only, **hub_kwargs
        )
        if config is None:
            config = saved
        config.load_vlm_weights = False  # every weight comes from the checkpoint
        policy = cls(config, **kwargs)
        policy.loading_report = load_routed_state_dict(
            policy,
            pretrained_name_or_path,
            routing_prefix=ROUTING_PREFIX,
            local_files_only=local_only,
            **hub_kwargs,
        )
        policy.remember_checkpoint_features(saved)
        bind_norm_source(policy, pretrained_name_or_path, **hub_kwargs)  # this instance's statistics
        if policy.loading_report["new"]:
            logging.info(
                "starvla_layerroute: %d LayerRoute tensors are new.", len(policy.loading_report["new"])
            )
        policy.to(config.device)
        policy.eval()
        return policy
