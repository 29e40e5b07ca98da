"""The Qwen-VL side of StarVLA-pi + LayerRoute: load the VLM, build its inputs, cache per-layer states.

StarVLA-pi feeds an action DiT with hidden states of a Qwen3-VL VLM
(``Qwen/Qwen3-VL-4B-Instruct``: 36 decoder layers, width 2560). LayerRoute keeps the
states after six decoder layers (paper, appendix "Implementation Details": layers
``[5, 11, 17, 23, 29, 35]``) as a multi-layer representation cache that the Layer Mixture
Router mixes at every cross-attention block. This module is plain torch + transformers
(nothing from LeRobot):

* :func:`load_vlm` loads a pretrained checkpoint (hub id or local directory) and its
  processor; :func:`build_vlm_from_config` builds a randomly initialised model from a
  config (the ``tiny`` preset's path).
* :class:`VLMHiddenStateCache` wraps model + processor, builds StarVLA-style inputs
  (:meth:`~VLMHiddenStateCache.prepare_inputs`) and returns the selected layers' states
  with a valid-token mask (:meth:`~VLMHiddenStateCache.forward` -> :class:`VLMStates`).

Layer indexing ("after layer n", ``n`` zero-based), as checked with forward hooks on the
decoder layers in ``tests/test_starvla_vlm.py`` (transformers 5.5, Qwen3-VL and
Qwen2.5-VL alike):

* ``outputs.hidden_states`` has ``num_hidden_layers + 1`` entries. ``hidden_states[0]``
  is the decoder's input (token embeddings with the vision-tower features scattered into
  the image-placeholder positions), and ``hidden_states[n + 1]`` is the output of decoder
  layer ``n``. The state "after layer n" is therefore ``hidden_states[n + 1]``; the
  paper's boundary index (``V_n``, ``n = 0`` = embedded input) is the same list.
* For ``n < num_hidden_layers - 1`` the entry is exactly (the same tensor as) decoder
  layer ``n``'s output, i.e. *before* the final RMSNorm.
* The **last** entry (``n = num_hidden_layers - 1``, e.g. layer 35 of Qwen3-VL-4B) is
  *not* the raw output of the last decoder layer: transformers' ``capture_outputs``
  replaces it with ``last_hidden_state``, which **has the final norm (``language_model.norm``)
  applied**. So the cache's deepest state (layer 35 in the paper's preset) is
  post-final-norm, all the others are pre-norm residual-stream states. This is also what
  StarVLA (which reads ``outputs.hidden_states``) feeds its action model.
* Qwen3-VL only ("DeepStack"): after text layers ``0 .. len(deepstack_visual_indexes) - 1``
  (0, 1, 2 for Qwen3-VL-4B) the model adds extra vision features to the image-token
  positions. The recorded ``hidden_states[n + 1]`` is the decoder layer's output
  *before* that addition (the next layer's input differs from it at image positions).
  The paper's layers (5, 11, ...) are past the injection layers.

Inputs follow StarVLA's ``build_qwenvl_inputs``: one user turn per sample holding one
image entry per camera view followed by the instruction, rendered with the processor's
chat template (``add_generation_prompt=True``), tokenised and padded by the processor
(StarVLA pads on the left). The resulting valid-token mask (``attention_mask``) marks
padding as ``False`` for either padding side.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ... import hub_offline

#: Default VLM of StarVLA-pi.
DEFAULT_VLM = "Qwen/Qwen3-VL-4B-Instruct"
#: The config field that lists the cached VLM layers (used in error messages).
LAYERS_FIELD = "routing.vlm_layers"


class VLMNotAvailableError(OSError):
    """The VLM id is neither a local directory nor downloadable."""


def _not_available(name_or_path: str, err: BaseException) -> VLMNotAvailableError:
    offline = hub_offline()
    hint = (
        " HF_HUB_OFFLINE is set, so nothing can be downloaded: point the VLM id at a local directory "
        "(with config.json, the processor files and the weights) or pre-populate the Hugging Face cache."
        if offline
        else ""
    )
    return VLMNotAvailableError(
        f"Cannot load the VLM {name_or_path!r}: the VLM id must be available locally (a directory holding a "
        f"transformers checkpoint, or a Hugging Face cache entry) or downloadable online from the Hugging Face "
        f"Hub.{hint} Original error: {type(err).__name__}: {err}"
    )


def text_config_of(config: Any) -> Any:
    """The decoder's config: ``config.text_config`` (Qwen2.5-VL / Qwen3-VL), else ``config`` itself."""
    return getattr(config, "text_config", None) or config


def load_vlm(
    name_or_path: str = DEFAULT_VLM,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
    **kwargs: Any,
) -> tuple[nn.Module, Any]:
    """Load a pretrained Qwen-VL model (``AutoModelForImageTextToText``) and its ``AutoProcessor``.

    Args:
        name_or_path: Hub id (e.g. ``"Qwen/Qwen3-VL-4B-Instruct"``) or local directory.
        dtype: Parameter dtype.
        attn_implementation: ``"sdpa"``, ``"eager"`` or ``"flash_attention_2"``.
        **kwargs: Forwarded to ``from_pretrained`` of the model.

    Raises:
        VLMNotAvailableError: (an ``OSError``) if the checkpoint is neither local nor downloadable.
    """
    from transformers import AutoConfig, AutoModelForImageTextToText, AutoProcessor

    try:
        config = AutoConfig.from_pretrained(name_or_path)
        processor = AutoProcessor.from_pretrained(name_or_path)
    except (OSError, ValueError) as err:  # hub/cache misses and invalid ids both end up here
        raise _not_available(name_or_path, err) from err
    try:
        model = AutoModelForImageTextToText.from_pretrained(
            name_or_path, config=config, dtype=dtype, attn_implementation=attn_implementation, **kwargs
        )
    except OSError as err:  # e.g. config cached/local but the weight files missing
        raise _not_available(name_or_path, err) from err
    return model, processor


def build_vlm_from_config(
    config_dir_or_config: Any,
    processor_dir: str | os.PathLike | None = None,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
) -> tuple[nn.Module, Any]:
    """Build a randomly initialised VLM from a config (no weights are read) plus a processor.

    Args:
        config_dir_or_config: A ``PreTrainedConfig`` or a directory / hub id with ``config.json``.
        processor_dir: Where the processor files are; defaults to ``config_dir_or_config``
            when that is a path or id.
        dtype: Parameter dtype.
        attn_implementation: Attention backend.
    """
    from transformers import AutoConfig, AutoModelForImageTextToText, AutoProcessor, PreTrainedConfig

    if isinstance(config_dir_or_config, PreTrainedConfig):
        config = config_dir_or_config
        source = None
    else:
        source = str(config_dir_or_config)
        try:
            config = AutoConfig.from_pretrained(source)
        except (OSError, ValueError) as err:
            raise _not_available(source, err) from err
    if processor_dir is None:
        if source is None:
            raise ValueError("build_vlm_from_config: pass processor_dir when giving a config object.")
        processor_dir = source
    try:
        processor = AutoProcessor.from_pretrained(str(processor_dir))
    except (OSError, ValueError) as err:
        raise _not_available(str(processor_dir), err) from err
    model = AutoModelForImageTextToText.from_config(
        config, dtype=dtype, attn_implementation=attn_implementation
    )
    return model, processor


@dataclass
class VLMStates:
    """Per-layer VLM states of one batch.

    Attributes:
        states: One ``[B, T, D]`` tensor per requested layer, in the order of
            :attr:`VLMHiddenStateCache.layers` (``states[i]`` = after layer ``layers[i]``).
        mask: ``[B, T]`` bool, ``True`` at real tokens, ``False`` at padding.
        all_hidden_states: All ``num_layers + 1`` hidden states (index ``n + 1`` = after
            layer ``n``) when requested, else ``None``.
    """

    states: list[Tensor]
    mask: Tensor
    all_hidden_states: tuple[Tensor, ...] | None = None


def _to_uint8_image(image: Tensor) -> Tensor:
    if not isinstance(image, Tensor) or image.ndim != 3 or image.shape[0] not in (1, 3):
        shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
        raise ValueError(f"Each view must be a [3, H, W] tensor (channels first), got {shape}.")
    image = image.detach().cpu()
    if image.dtype != torch.uint8:
        # Float images in [0, 1] (LeRobot's convention) -> uint8, which is what the Qwen processor
        # expects (it rescales by 1/255 itself), so pixel values match a PIL-image pipeline.
        image = (image.float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
    if image.shape[0] == 1:
        image = image.expand(3, -1, -1)
    return image


class VLMHiddenStateCache(nn.Module):
    """A Qwen-VL model whose selected per-layer hidden states form LayerRoute's VLM memory.

    Args:
        model: A Qwen2.5-VL / Qwen3-VL ``...ForConditionalGeneration`` (or its inner ``...Model``).
        processor: The model's processor (tokenizer + image processor + chat template).
        layers: Zero-based decoder layers whose outputs are kept ("after layer n"), in the
            order the states are returned; every entry must be in ``0 .. num_layers - 1``.
        padding_side: Tokenizer padding side used by :meth:`prepare_inputs` (StarVLA: left).
    """

    def __init__(
        self,
        model: nn.Module,
        processor: Any,
        layers: Sequence[int],
        padding_side: str = "left",
    ) -> None:
        super().__init__()
        self.model = model
        self.processor = processor
        if padding_side not in ("left", "right"):
            raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}.")
        self.padding_side = padding_side
        self.layers = self.validate_layers(layers, self.num_layers)

    # -- structure ---------------------------------------------------------------------------------
    @property
    def text_config(self) -> Any:
        return text_config_of(self.model.config)

    @property
    def num_layers(self) -> int:
        """Number of decoder layers of the VLM's text model."""
        return int(self.text_config.num_hidden_layers)

    @property
    def text_width(self) -> int:
        """Width ``D`` of the cached states."""
        return int(self.text_config.hidden_size)

    @property
    def backbone(self) -> nn.Module:
        """The multimodal base model (``Qwen3VLModel`` ...): the LM head is skipped (its logits are unused)."""
        inner = getattr(self.model, "model", None)
        if isinstance(inner, nn.Module) and hasattr(inner, "language_model"):
            return inner
        return self.model

    @property
    def language_model(self) -> nn.Module:
        """The text decoder (``.layers`` are the decoder layers, ``.norm`` the final norm)."""
        return self.backbone.language_model

    @staticmethod
    def validate_layers(layers: Sequence[int], depth: int) -> list[int]:
        """Check ``layers`` against the text model's ``depth``; return them as a list of ints."""
        layers = [int(n) for n in layers]
        if not layers:
            raise ValueError(f"{LAYERS_FIELD} is empty: list at least one VLM layer to cache.")
        if min(layers) < 0:
            raise ValueError(
                f"{LAYERS_FIELD}={layers} holds a negative layer; layers are zero-based decoder indices "
                f"('after layer n'), 0 .. {depth - 1} for this VLM."
            )
        if max(layers) >= depth:
            raise ValueError(
                f"{LAYERS_FIELD}={layers} asks for the state after layer {max(layers)} (zero-based), but the "
                f"VLM's text model has only {depth} decoder layers (num_hidden_layers={depth}), so every "
                f"entry must be in 0 .. {depth - 1}."
            )
        return layers

    # -- inputs ------------------------------------------------------------------------------------
    def build_prompts(self, num_views: Sequence[int], instructions: Sequence[str]) -> list[str]:
        """Prompt strings with one image placeholder per view, then the instruction (chat format)."""
        conversations = [
            [
                {
                    "role": "user",
                    "content": [*({"type": "image"} for _ in range(v)), {"type": "text", "text": text}],
                }
            ]
            for v, text in zip(num_views, instructions, strict=True)
        ]
        if getattr(self.processor, "chat_template", None):
            prompts = self.processor.apply_chat_template(
                conversations, tokenize=False, add_generation_prompt=True
            )
            return [prompts] if isinstance(prompts, str) else list(prompts)
        # No chat template: the Qwen chat format written out by hand.
        tok = self.processor.tokenizer
        vision = (
            getattr(tok, "vision_start_token", None) or "<|vision_start|>",
            getattr(self.processor, "image_token", None) or "<|image_pad|>",
            getattr(tok, "vision_end_token", None) or "<|vision_end|>",
        )
        return [
            f"<|im_start|>user\n{''.join(vision) * v}{text}<|im_end|>\n<|im_start|>assistant\n"
            for v, text in zip(num_views, instructions, strict=True)
        ]

    def prepare_inputs(
        self,
        images: Sequence[Sequence[Tensor]],
        instructions: Sequence[str],
        *,
        padding_side: str | None = None,
        device: torch.device | str | None = None,
    ) -> Any:
        """Tokenise a batch through the model's own processor.

        Args:
            images: Per sample, its camera views: ``[3, H, W]`` tensors (float in ``[0, 1]`` or
                uint8), or one ``[V, 3, H, W]`` tensor. Views may differ in size.
            instructions: One instruction per sample.
            padding_side: Overrides :attr:`padding_side`.
            device: Where to put the tensors; defaults to the model's device.

        Returns:
            A ``BatchFeature`` (``input_ids``, ``attention_mask``, ``mm_token_type_ids``,
            ``pixel_values``, ``image_grid_thw``) to pass to :meth:`forward` as ``**inputs``.
        """
        if len(images) != len(instructions):
            raise ValueError(f"Got {len(images)} image lists but {len(instructions)} instructions.")
        flat: list[Tensor] = []
        num_views = []
        for views in images:
            views = list(views)
            num_views.append(len(views))
            flat.extend(_to_uint8_image(v) for v in views)
        prompts = self.build_prompts(num_views, [str(t) for t in instructions])
        inputs = self.processor(
            text=prompts,
            images=flat or None,
            padding=True,
            padding_side=padding_side or self.padding_side,
            return_tensors="pt",
        )
        if device is None:
            device = next(self.model.parameters()).device
        return inputs.to(device)

    # -- forward -----------------------------------------------------------------------------------
    def forward(self, *, return_all_hidden_states: bool = False, **inputs: Any) -> VLMStates:
        """Run the VLM with ``output_hidden_states=True``; return the cached layers' states.

        ``states[i]`` is ``hidden_states[layers[i] + 1]`` (the output of decoder layer
        ``layers[i]``; for the last layer, after the final norm: see the module docstring).
        """
        outputs = self.backbone(**inputs, output_hidden_states=True, use_cache=False, return_dict=True)
        hidden_states = tuple(outputs.hidden_states)
        if len(hidden_states) != self.num_layers + 1:
            raise RuntimeError(
                f"Expected {self.num_layers + 1} hidden states (embeddings + {self.num_layers} layers), "
                f"got {len(hidden_states)}."
            )
        states = [hidden_states[n + 1] for n in self.layers]
        attention_mask = inputs.get("attention_mask")
        if attention_mask is None:
            mask = torch.ones(states[0].shape[:2], dtype=torch.bool, device=states[0].device)
        else:
            mask = attention_mask.to(device=states[0].device).bool()
        return VLMStates(
            states=states, mask=mask, all_hidden_states=hidden_states if return_all_hidden_states else None
        )
