"""``pi05_layerroute``: LeRobot's pi0.5 with LayerRoute (App. Table 8, pi0.5 row).

Built on LeRobot's ``PI05Policy``/``PI05Pytorch`` by subclassing: image/language
embedding, suffix embedding, flow-matching losses, Euler integration, RTC and the
action queue are LeRobot's. This module replaces the layer loop of both paths with the
routed one of :mod:`.layerroute_pi05`; with ``routing.router=false`` and
``routing.reread=false`` it computes exactly LeRobot's pi0.5.
"""

from __future__ import annotations

import builtins
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import PreTrainedConfig
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import (
    create_sinusoidal_pos_embedding,
    make_att_2d_masks,
    prepare_attention_masks_4d,
)
from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, PI05Policy, PI05Pytorch
from lerobot.policies.pi_gemma import (
    PaliGemmaForConditionalGenerationWithPiGemma,
    PiGemmaForCausalLM,
    layernorm_forward,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn
from transformers.models.auto import CONFIG_MAPPING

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

from .configuration_pi05_layerroute import PI05LayerRouteConfig
from .layerroute_pi05 import PI05LayerRoute, RouteState, joint_routed_layer
from .presets import PI05BackboneSpec
from .suffix_pass import (
    StepConditioning,
    SuffixAttention,
    ada_rms_norm,
    euler_times,
    prepare_suffix_attention,
    step_conditionings,
    suffix_layer,
)


@dataclass
class VLMContext:
    """One observation's prefix pass, shared by every Euler step of the inference path."""

    pad_masks: Tensor  # [B, T_v] valid prefix tokens
    #: Per expert layer, key/value buffers holding the prefix cache (and each step's suffix), the
    #: suffix mask, rotary tables and layer weights (:func:`~.suffix_pass.prepare_suffix_attention`).
    attention: SuffixAttention
    routing: RouteState  # the VLM bank the routers read, and the inference caches


def build_paligemma_with_expert(
    config: PI05LayerRouteConfig, spec: PI05BackboneSpec
) -> PaliGemmaWithExpertModel:
    """LeRobot's ``PaliGemmaWithExpertModel`` at the preset's size.

    The ``full`` preset is LeRobot's own constructor; other presets fill the same
    transformers configs with the preset's widths (LeRobot hard-codes the full ones).
    """
    if config.preset == "full":
        from lerobot.policies.pi05.modeling_pi05 import get_gemma_config

        return PaliGemmaWithExpertModel(
            get_gemma_config(config.paligemma_variant),
            get_gemma_config(config.action_expert_variant),
            use_adarms=[False, True],
            precision=config.dtype,
            image_size=config.image_resolution[0],
            freeze_vision_encoder=config.freeze_vision_encoder,
            train_expert_only=config.train_expert_only,
        )
    vlm, expert, vision = spec.vlm, spec.expert, spec.vision
    hf = CONFIG_MAPPING["paligemma"]()
    hf._vocab_size = spec.vocab_size
    hf.image_token_index = spec.vocab_size
    text = hf.text_config
    text.hidden_size, text.intermediate_size, text.num_hidden_layers = vlm.width, vlm.mlp_dim, vlm.depth
    text.num_attention_heads, text.num_key_value_heads, text.head_dim = (
        vlm.num_heads,
        vlm.num_kv_heads,
        vlm.head_dim,
    )
    text.hidden_activation, text.dtype, text.vocab_size = "gelu_pytorch_tanh", "float32", spec.vocab_size
    text.use_adarms, text.adarms_cond_dim = False, None
    vis = hf.vision_config
    vis.image_size, vis.patch_size = config.image_resolution[0], vision.patch_size
    vis.hidden_size, vis.num_hidden_layers = vision.hidden_size, vision.num_layers
    vis.num_attention_heads, vis.intermediate_size = vision.num_heads, vision.intermediate_size
    vis.projection_dim, vis.projector_hidden_act, vis.dtype = vlm.width, "gelu_fast", "float32"
    hf.projection_dim = vlm.width
    expert_hf = CONFIG_MAPPING["gemma"](
        head_dim=expert.head_dim,
        hidden_size=expert.width,
        intermediate_size=expert.mlp_dim,
        num_attention_heads=expert.num_heads,
        num_hidden_layers=expert.depth,
        num_key_value_heads=expert.num_kv_heads,
        vocab_size=spec.vocab_size,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=True,
        adarms_cond_dim=expert.width,
    )
    model = PaliGemmaWithExpertModel.__new__(PaliGemmaWithExpertModel)
    nn.Module.__init__(model)
    model.freeze_vision_encoder = config.freeze_vision_encoder
    model.train_expert_only = config.train_expert_only
    model.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=hf)
    model.gemma_expert = PiGemmaForCausalLM(config=expert_hf)
    model.gemma_expert.model.embed_tokens = None
    model.to_bfloat16_for_selected_params(config.dtype)
    model._set_requires_grad()
    return model


class _DropMessages(logging.Filter):
    """Drops log records whose message starts with ``prefix``."""

    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefix)


class PI05LayerRoutePytorch(RoutedModel, PI05Pytorch):
    """``PI05Pytorch`` whose layer loops carry the LayerRoute interface."""

    def __init__(self, config: PI05LayerRouteConfig, rtc_processor=None) -> None:
        spec = config.backbone_spec
        if config.preset == "full":
            super().__init__(config, rtc_processor=rtc_processor)
        else:
            nn.Module.__init__(self)
            self.config = config
            self.rtc_processor = rtc_processor
            self.paligemma_with_expert = build_paligemma_with_expert(config, spec)
            width = spec.expert.width
            self.action_in_proj = nn.Linear(config.max_action_dim, width)
            self.action_out_proj = nn.Linear(width, config.max_action_dim)
            self.time_mlp_in = nn.Linear(width, width)
            self.time_mlp_out = nn.Linear(width, width)
            self.gradient_checkpointing_enabled = False
            if config.compile_model:  # what LeRobot's PI05Pytorch does at full size
                torch.set_float32_matmul_precision("high")
                self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
                self.forward = torch.compile(self.forward, mode=config.compile_mode)
        # Router and reread stay in float32 (their logits/softmaxes are float32 anyway);
        # the adapter's four matrices follow the backbone dtype.
        self.layerroute = PI05LayerRoute(config.routing, spec, adapter_heads=config.adapter_heads)
        if config.dtype == "bfloat16":
            for site in self.layerroute.sites:
                if site.adapter is not None:
                    site.adapter.to(torch.bfloat16)
        self.recorder: RoutingRecorder | None = None

    # ----------------------------------------------------------------- helpers
    @property
    def _language_model(self) -> nn.Module:
        return self.paligemma_with_expert.paligemma.model.language_model

    @property
    def _expert_model(self) -> nn.Module:
        return self.paligemma_with_expert.gemma_expert.model

    def _cast_like_backbone(self, *tensors: Tensor) -> list[Tensor]:
        if self._stream_dtype() == torch.bfloat16:
            return [t.to(torch.bfloat16) for t in tensors]
        return list(tensors)

    def _stream_dtype(self) -> torch.dtype:
        """The dtype of the prefix and suffix streams: bfloat16 where the backbone holds bf16 weights."""
        if self._language_model.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
            return torch.bfloat16
        return torch.float32

    def _step_state(self, shared: RouteState, action_init: Tensor) -> RouteState:
        """A denoising step's state: the observation's bank and caches, a fresh action memory."""
        if self.recorder is not None:
            self.recorder.begin_pass()
        state = dataclasses.replace(shared, action_init=action_init, recorder=self.recorder)
        buffered = shared.reread_queries is not None and not torch.is_grad_enabled()
        self.layerroute.start_memory(state, buffered=buffered)
        return state

    def _new_state(self, prefix_pad_masks: Tensor, action_init: Tensor) -> RouteState:
        if self.recorder is not None:
            self.recorder.begin_pass()
        state = RouteState(vlm_mask=prefix_pad_masks, action_init=action_init, recorder=self.recorder)
        self.layerroute.start_memory(state)
        return state

    def embed_suffix(self, noisy_actions: Tensor, timestep: Tensor):
        """LeRobot's suffix embedding, its inputs cast to the dtype the projections hold (issue 20:
        DeepSpeed bf16 holds every weight in bf16). The time embedding is computed from the float32
        time, then cast; in float32 this is LeRobot's computation exactly."""
        time_emb = create_sinusoidal_pos_embedding(
            timestep,
            self.action_in_proj.out_features,
            min_period=self.config.min_period,
            max_period=self.config.max_period,
            device=timestep.device,
        ).to(self.time_mlp_in.weight.dtype)
        action_emb = self._apply_checkpoint(
            self.action_in_proj, noisy_actions.to(self.action_in_proj.weight.dtype)
        )

        def time_mlp(emb: Tensor) -> Tensor:
            return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))

        adarms_cond = self._apply_checkpoint(time_mlp, time_emb)
        batch, horizon = action_emb.shape[:2]
        pad_masks = torch.ones(batch, horizon, dtype=torch.bool, device=timestep.device)
        # Image, language and state tokens do not attend to the action tokens.
        att = [1] + [0] * (self.config.chunk_size - 1)
        att_masks = torch.tensor(att, dtype=action_emb.dtype, device=action_emb.device)
        return action_emb, pad_masks, att_masks[None, :].expand(batch, len(att)), adarms_cond

    # ---------------------------------------------------------- training path
    def predict_velocity_joint(self, images, img_masks, tokens, masks, x_t: Tensor, time: Tensor) -> Tensor:
        """v_t from a joint prefix/suffix pass (the training path), float32 [B, H, A]."""
        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(images, img_masks, tokens, masks)
        suffix_embs, suffix_pad_masks, suffix_att_masks, adarms_cond = self.embed_suffix(x_t, time)
        prefix_embs, suffix_embs = self._cast_like_backbone(prefix_embs, suffix_embs)

        pad_masks = torch.cat([prefix_pad_masks, suffix_pad_masks], dim=1)
        att_masks = torch.cat([prefix_att_masks, suffix_att_masks], dim=1)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        position_ids = torch.cumsum(pad_masks, dim=1) - 1

        route = self.layerroute
        state = self._new_state(prefix_pad_masks, suffix_embs)
        route.store_boundary(0, prefix_embs, state)
        checkpointing = self.gradient_checkpointing_enabled and self.training
        rotary = self._language_model.rotary_emb
        prefix, suffix = prefix_embs, suffix_embs
        layers = zip(self._language_model.layers, self._expert_model.layers, route.sites, strict=True)
        for index, (vlm_layer, expert_layer, site) in enumerate(layers):
            # The layer reads the memory as it is now (a recomputation must see the same).
            layer_state = dataclasses.replace(state, action_memory=state.action_memory.snapshot())
            args = (prefix, suffix, att_4d, position_ids, adarms_cond, vlm_layer, expert_layer, rotary)
            if checkpointing:
                prefix, suffix = torch.utils.checkpoint.checkpoint(
                    joint_routed_layer,
                    *args,
                    route,
                    site,
                    layer_state,
                    use_reentrant=False,
                    preserve_rng_state=False,
                )
            else:
                prefix, suffix = joint_routed_layer(*args, route, site, layer_state)
            route.store_boundary(index + 1, prefix, state)
            route.retain(index, suffix, state)
        return self._project_actions(suffix, adarms_cond)

    def _project_actions(self, suffix: Tensor, adarms_cond: Tensor) -> Tensor:
        """The velocity in float32 (the loss and the Euler steps are float32 whatever the weights)."""
        suffix, _ = layernorm_forward(self._expert_model.norm, suffix, adarms_cond)
        suffix = suffix[:, -self.config.chunk_size :].to(dtype=self.action_out_proj.weight.dtype)
        return self.action_out_proj(suffix).to(dtype=torch.float32)

    def forward(self, images, img_masks, tokens, masks, actions, noise, time) -> Tensor:
        """Flow-matching loss per element (LeRobot's objective, routed layers)."""
        time_expanded = time[:, None, None]
        x_t = time_expanded * noise + (1 - time_expanded) * actions
        u_t = noise - actions
        v_t = self.predict_velocity_joint(images, img_masks, tokens, masks, x_t, time)
        return F.mse_loss(u_t, v_t, reduction="none")

    # --------------------------------------------------------- inference path
    def encode_context(self, images, img_masks, tokens, masks) -> VLMContext:
        """Run the prefix once: KV cache, pad mask and the VLM bank the routers read."""
        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(images, img_masks, tokens, masks)
        (prefix_embs,) = self._cast_like_backbone(prefix_embs)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(prefix_pad_masks, prefix_att_masks))
        position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
        self._language_model.config._attn_implementation = "eager"
        need_bank = bool(self.layerroute.needed_boundaries)
        out = self._language_model.forward(
            inputs_embeds=prefix_embs,
            attention_mask=att_4d,
            position_ids=position_ids,
            past_key_values=None,
            use_cache=True,
            output_hidden_states=need_bank,
        )
        # hidden_states[h] is the input of layer h (h = 0: embeddings); the last entry is
        # the final-normed output, which no router reads (boundaries stop at depth - 1).
        bank = {h: out.hidden_states[h] for h in self.layerroute.needed_boundaries} if need_bank else {}
        cache = out.past_key_values
        kv = [(cache.layers[i].keys, cache.layers[i].values) for i in range(len(cache.layers))]
        attention = prepare_suffix_attention(
            self._expert_model, kv, prefix_pad_masks, self.config.chunk_size, self._stream_dtype()
        )
        routing = RouteState(vlm_mask=prefix_pad_masks)
        self.layerroute.store_bank(bank, routing)
        if self.config.inference_cache:
            self.layerroute.prepare_inference(routing)
        return VLMContext(pad_masks=prefix_pad_masks, attention=attention, routing=routing)

    def denoise_step_routed(
        self,
        context: VLMContext,
        x_t: Tensor,
        timestep: Tensor,
        conditioning: StepConditioning | None = None,
    ) -> Tensor:
        """v_t of one Euler step: expert-only pass against the (read-only) prefix cache.

        ``conditioning`` is the step's time MLP and adaRMS modulations, from
        :func:`~.suffix_pass.step_conditionings` for all steps at once; without it they are computed
        from ``timestep`` [B] here.
        """
        if conditioning is None:
            conditioning = step_conditionings(self, timestep[None], self._stream_dtype())[0]
        (suffix,) = self._cast_like_backbone(self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype)))
        route, attention = self.layerroute, context.attention
        state = self._step_state(context.routing, suffix)
        for index, site in enumerate(route.sites):
            suffix = suffix_layer(suffix, index, attention, conditioning, route, site, state)
            route.retain(index, suffix, state)
        suffix = ada_rms_norm(suffix, conditioning.final, attention.norm_eps_term)
        suffix = suffix[:, -self.config.chunk_size :].to(dtype=self.action_out_proj.weight.dtype)
        return self.action_out_proj(suffix).to(dtype=torch.float32)

    @torch.no_grad()
    def sample_actions(
        self, images, img_masks, tokens, masks, noise=None, num_steps=None, **kwargs
    ) -> Tensor:
        """Euler integration from noise (LeRobot's loop) over routed denoising steps.

        ``compile_sampling``: the prefix pass and the whole loop run as one compiled function.
        """
        num_steps = self.config.num_inference_steps if num_steps is None else num_steps
        if noise is None:
            shape = (tokens.shape[0], self.config.chunk_size, self.config.max_action_dim)
            noise = self.sample_noise(shape, tokens.device)
        if self.config.compile_sampling and not self._rtc_enabled():
            sample = compiled_method(self, "integrate", self.config.compile_mode)
            return sample(images, img_masks, tokens, masks, noise, num_steps)
        return self.integrate(images, img_masks, tokens, masks, noise, num_steps, **kwargs)

    def integrate(self, images, img_masks, tokens, masks, noise: Tensor, num_steps: int, **kwargs) -> Tensor:
        """The prefix pass, then ``num_steps`` Euler steps from ``noise`` (what ``compile_sampling`` compiles)."""
        context = self.encode_context(images, img_masks, tokens, masks)
        step = self.denoise_step_routed
        if self.config.compile_denoise_step and not self.config.compile_sampling:
            step = compiled_method(self, "denoise_step_routed", self.config.compile_mode)
        conditionings = None
        if not self._rtc_enabled():  # one velocity per step, at LeRobot's step times
            times = torch.tensor(euler_times(num_steps), dtype=torch.float32, device=noise.device)
            batched = times[:, None].expand(num_steps, noise.shape[0])
            conditionings = iter(step_conditionings(self, batched, self._stream_dtype()))

        def velocity(x_t: Tensor, t: Tensor) -> Tensor:
            return step(context, x_t, t, None if conditionings is None else next(conditionings))

        return euler_integrate(
            velocity,
            noise,
            num_steps,
            rtc_processor=self.rtc_processor,
            rtc_enabled=self._rtc_enabled(),
            inference_delay=kwargs.get("inference_delay"),
            prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
            execution_horizon=kwargs.get("execution_horizon"),
        )


class PI05LayerRoutePolicy(LayerRoutePolicy, PI05Policy):
    """LeRobot policy ``pi05_layerroute`` (same public face as ``pi05``)."""

    config_class = PI05LayerRouteConfig
    name = "pi05_layerroute"

    def __init__(self, config: PI05LayerRouteConfig, **kwargs) -> None:
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = PI05LayerRoutePytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()
        #: Filled by ``from_pretrained``: which parameters the checkpoint did not hold.
        self.loading_report: dict[str, list[str]] = {}

    # ---------------------------------------------------------------- weights
    @classmethod
    def from_pretrained(
        cls: builtins.type[PI05LayerRoutePolicy],
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        strict: bool = True,
        **kwargs,
    ) -> PI05LayerRoutePolicy:
        """Load a ``pi05_layerroute`` checkpoint, or a LeRobot ``pi05`` one as the base.

        A ``pi05`` checkpoint must provide every base weight with the right shape; the
        LayerRoute parameters are then initialised as the paper says (zero router
        queries, default-initialised adapters) and listed in ``loading_report["new"]``.
        """
        if pretrained_name_or_path is None:
            raise ValueError("pretrained_name_or_path is required")
        hub_kwargs, local_only = pop_hub_kwargs(kwargs)
        saved = PreTrainedConfig.from_pretrained(
            pretrained_name_or_path, local_files_only=local_only, **hub_kwargs
        )
        if config is None:
            config = saved
        if not isinstance(config, PI05LayerRouteConfig):
            config = PI05LayerRouteConfig.from_base_config(config)
        policy = cls(config, **kwargs)
        report = load_routed_state_dict(
            policy,
            pretrained_name_or_path,
            routing_prefix=ROUTING_PREFIX,
            fix_keys=policy._fix_keys_quietly,
            local_files_only=local_only,
            **hub_kwargs,
        )
        policy.loading_report = report
        policy.remember_checkpoint_features(saved)
        bind_norm_source(policy, pretrained_name_or_path, **hub_kwargs)  # this instance's statistics
        if report["new"]:
            logging.info(
                "pi05_layerroute: loaded %d base tensors; %d LayerRoute tensors are new (initialised).",
                len(report["loaded"]),
                len(report["new"]),
            )
        policy.to(config.device)
        policy.eval()
        return policy

    # -------------------------------------------------------------- inference
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        self.check_action_features()
        return super().select_action(batch)

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        self.check_action_features()
        return super().predict_action_chunk(batch, **kwargs)

    def _fix_keys_quietly(self, state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
        """LeRobot's pi0.5 key fixes, without its per-key "Vision embedding key might need handling"
        warning: those keys load unchanged and ``load_routed_state_dict`` checks every shape."""
        root = logging.getLogger()
        quiet = _DropMessages("Vision embedding key might need handling")
        root.addFilter(quiet)
        try:
            return self._fix_pytorch_state_dict_keys(state_dict, self.config)
        finally:
            root.removeFilter(quiet)

    def get_optim_params(self) -> list[dict[str, Any]]:
        """Two parameter groups (App. Table 8): base, and adapter + routing."""
        params: dict[str, list[nn.Parameter]] = {"base": [], "routing": []}
        for name, param in self.named_parameters():
            if param.requires_grad:
                params["routing" if self.is_routing_key(name) else "base"].append(param)
        lrs = self.config.group_learning_rates()
        return [{"params": p, "lr": lrs[name], "name": name} for name, p in params.items() if p]

    # ------------------------------------------------------------- inputs
    def _preprocess_images(self, batch: dict[str, Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        """LeRobot's image preprocessing, but a configured camera missing from the batch is an error.

        Multi-source batches (``--dataset.mixture``) flag cameras a source lacks with
        ``<camera>_is_pad``: a flagged camera may be absent (LeRobot's empty-camera padding),
        and where it is flagged per sample its image is masked exactly as LeRobot masks an
        absent camera (image -1, ``img_mask`` False).
        """
        expected = [k for k in self.config.image_features if ".empty_camera_" not in k]
        missing = [k for k in expected if k not in batch and not absent_camera_ok(batch, k)]
        if missing:
            present = sorted(k for k in batch if k.startswith(OBS_IMAGES))
            raise KeyError(
                f"pi05_layerroute expects camera key(s) {missing} that the batch lacks "
                f"(cameras present: {present}). Record them, or rename with --rename_map."
            )
        images, img_masks = super()._preprocess_images(batch)
        present = [k for k in self.config.image_features if k in batch]  # super()'s order
        for i, key in enumerate(present):
            pad = padded_cameras(batch, key)
            if pad is not None:
                keep = ~pad.to(img_masks[i].device)
                images[i] = torch.where(
                    keep[:, None, None, None], images[i], torch.full_like(images[i], -1.0)
                )
                img_masks[i] = img_masks[i] & keep
        return images, img_masks

    # ------------------------------------------------------------- training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """LeRobot's pi0.5 loss; with ``action_dim_mask`` (a mixture's padded action dimensions)
        the masked dimensions add no loss and each sample averages over its own dimensions."""
        mask = model_action_mask(self.config, batch.get(ACTION_DIM_MASK))  # action_transforms
        if mask is None:
            return super().forward(batch, reduction)
        images, img_masks = self._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(actions.shape[0], actions.device)
        losses = self.model.forward(images, img_masks, tokens, masks, actions, noise, time)
        dim = self.config.output_features[ACTION].shape[0]
        weight = mask[:, :dim].to(device=losses.device, dtype=losses.dtype)[:, None, :]
        losses = losses[:, :, :dim] * weight  # padded dimensions: zero loss, zero gradient
        per_sample = losses.sum(dim=(1, 2)) / (weight.sum(dim=(1, 2)) * losses.shape[1]).clamp_min(1)
        per_dim = losses.sum(dim=(0, 1)) / (weight.sum(dim=(0, 1)) * losses.shape[1]).clamp_min(1)
        loss_dict = {"loss_per_dim": per_dim.detach().cpu().numpy().tolist()}
        loss = per_sample if reduction == "none" else per_sample.mean()
        loss_dict["loss"] = per_sample.mean().item()
        return loss, loss_dict
