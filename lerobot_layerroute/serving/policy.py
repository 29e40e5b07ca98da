"""A saved checkpoint with its processor pipelines: one observation in, one action chunk out.

:class:`ServedPolicy` loads any LeRobot policy checkpoint (``config.json``,
``model.safetensors``, ``policy_preprocessor.json``, ``policy_postprocessor.json``; in this
project ``pi05_layerroute`` and ``starvla_layerroute``) the way ``lerobot-eval`` does, checks
each observation against the checkpoint's input features (:class:`MalformedObservationError` names
the offending key, what was expected and what came), and runs
``preprocessor -> predict_action_chunk -> postprocessor``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .inputs import InputOptions, describe, image_to_chw_float, rename_keys, resize_image, sender_names
from .profiles import Profile, ProfileContext

#: Inference precisions of ``--dtype``.
DTYPES = ("float32", "bfloat16")
#: Keys accepted for the instruction: LeRobot's, then openpi's.
TASK_KEYS = ("task", "prompt")
#: Frame-size budget: images up to this side (any checkpoint size above it too) as float32,
#: plus this much for the instruction and framing, times the margin.
FRAME_MAX_IMAGE_SIDE = 512
FRAME_OVERHEAD_BYTES = 1 << 20
FRAME_MARGIN = 2
_CONTROL_KEY = "__ctrl__"


class MalformedObservationError(ValueError):
    """The request is not an observation this checkpoint can act on (the server keeps serving)."""


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _stack(batches: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One LeRobot batch from validated batches of one."""
    stacked: dict[str, Any] = {"task": [task for b in batches for task in b["task"]]}
    for key in batches[0]:
        if key != "task":
            stacked[key] = torch.cat([b[key] for b in batches], dim=0)
    return stacked


def _key_list(mapping: Mapping[Any, Any], limit: int = 20) -> str:
    keys = [str(k)[:60] for k in list(mapping)[:limit]]
    return ", ".join(keys) + (f", ... ({len(mapping)} keys)" if len(mapping) > limit else "")


@dataclass(frozen=True)
class BatchResult:
    """Actions of a batch of observations: ``(B, chunk_size, action_dim)`` float32 each."""

    actions: np.ndarray  # unnormalised (the checkpoint's postprocessor)
    normalized_actions: np.ndarray  # the policy's output before the postprocessor
    infer_ms: float  # validation, preprocessing, inference and postprocessing
    model_ms: float  # the policy's own inference (``predict_action_chunk``) alone


class ServedPolicy:
    """Load ``checkpoint`` (a ``pretrained_model`` directory) for inference on ``device``.

    Args:
        checkpoint: directory written by ``lerobot-train`` (``.../checkpoints/<step>/pretrained_model``)
            or by ``policy.save_pretrained`` + ``preprocessor/postprocessor.save_pretrained``.
        device: torch device for the policy and the preprocessor's device step.
        seed: if set, ``torch.manual_seed(seed)`` before every chunk, so the flow-matching
            noise (and thus the answer) depends on the observation only.
        dtype: ``float32`` (default) or ``bfloat16``: the policy's own bfloat16 mode where its
            config has one (pi0.5's ``dtype``), else autocast.
        compile_step: ``torch.compile`` the repeated denoising step (``compile_denoise_step``);
            on CUDA with ``reduce-overhead`` (CUDA graphs).
        inputs: frame resizing and sender key names (:class:`~.inputs.InputOptions`).
        profile: a benchmark's observation/action conventions (:mod:`.profiles`), or None.
        norm_source: for a checkpoint trained on a mixture (``--dataset.mixture``), the source
            whose statistics normalise observations and un-normalise actions (required when
            it has several; default: the config's ``norm_source``). Observations are then
            checked against that source's own features (its state size and cameras) and
            actions come back at its action size.
    """

    def __init__(
        self,
        checkpoint: str | Path,
        device: str = "cpu",
        seed: int | None = None,
        dtype: str = "float32",
        compile_step: bool = False,
        inputs: InputOptions | None = None,
        profile: Profile | None = None,
        norm_source: str | None = None,
    ) -> None:
        from lerobot.configs import FeatureType, PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        from lerobot_layerroute.plugin import register_plugins

        register_plugins()  # this project's policy types and any other installed LeRobot plugin

        self.checkpoint = Path(checkpoint)
        if not (self.checkpoint / "config.json").is_file():
            raise FileNotFoundError(
                f"{self.checkpoint} is not a policy checkpoint (no config.json); pass a "
                "'pretrained_model' directory, e.g. outputs/train/checkpoints/last/pretrained_model."
            )
        config = PreTrainedConfig.from_pretrained(str(self.checkpoint))
        config.pretrained_path = self.checkpoint
        config.device = device
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        self.autocast_dtype = None
        if dtype == "bfloat16":
            if hasattr(config, "dtype"):
                config.dtype = "bfloat16"  # the policy's own mixed precision (router statistics stay fp32)
            else:
                self.autocast_dtype = torch.bfloat16
        if compile_step:
            if not hasattr(config, "compile_denoise_step"):
                raise ValueError(
                    f"--compile needs a policy with compile_denoise_step; {config.type} has none"
                )
            config.compile_denoise_step = True
            config.compile_mode = "reduce-overhead" if torch.device(device).type == "cuda" else "default"
        self.config = config
        self.norm_source, source_features = self._choose_norm_source(config, norm_source)
        self.policy = get_policy_class(config.type).from_pretrained(str(self.checkpoint), config=config)
        self.policy.to(device)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=config,
            pretrained_path=str(self.checkpoint),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        if self.norm_source is not None:
            from lerobot_layerroute.policies.normalization import select_norm_source

            select_norm_source(self.norm_source, self.preprocessor, self.postprocessor)
        self.seed = seed
        self.image_features = {
            k: tuple(f.shape)
            for k, f in config.input_features.items()
            if f.type is FeatureType.VISUAL and ".empty_camera_" not in k
        }
        self.vector_features = {
            k: tuple(f.shape) for k, f in config.input_features.items() if f.type is not FeatureType.VISUAL
        }
        self.action_shape = tuple(config.output_features["action"].shape)
        if source_features is not None:  # one source of a mixture: its cameras and state size
            self.image_features = {k: v for k, v in self.image_features.items() if k in source_features}
            self.vector_features = {
                k: tuple(source_features[k].shape) for k in self.vector_features if k in source_features
            }
        self._set_inputs(inputs or InputOptions(), profile)

    def _choose_norm_source(self, config: Any, norm_source: str | None) -> tuple[str | None, dict | None]:
        """The mixture source to serve (checked) and its features; ``(None, None)`` for a
        single-dataset checkpoint. Sets ``config.norm_source`` and the action feature to the source's."""
        from lerobot_layerroute.policies.normalization import (
            NormSourceError,
            checkpoint_sources,
            missing_source_error,
            unknown_source_error,
        )

        mixture = checkpoint_sources(self.checkpoint)
        if mixture is None:
            if norm_source is not None:
                raise NormSourceError(
                    f"--norm-source {norm_source}: {self.checkpoint} was trained on one dataset; its "
                    "statistics need no choice (leave --norm-source out)."
                )
            return None, None
        name = norm_source or getattr(config, "norm_source", None)
        if name is None:
            if len(mixture.sources) > 1:
                raise missing_source_error(mixture.sources)
            name = mixture.sources[0]
        if name not in mixture.sources:
            raise unknown_source_error(name, mixture.sources)
        if hasattr(config, "norm_source"):
            config.norm_source = name
        config.output_features = {**config.output_features, "action": mixture.action_feature(name)}
        return name, mixture.source_features[name]

    @property
    def camera_keys(self) -> list[str]:
        """The checkpoint's cameras, in configuration order (protocols that send image lists map onto these)."""
        return list(self.image_features)

    @property
    def chunk_size(self) -> int:
        return int(getattr(self.config, "chunk_size", 1) or 1)

    @property
    def n_action_steps(self) -> int:
        return int(getattr(self.config, "n_action_steps", self.chunk_size) or self.chunk_size)

    def _set_inputs(self, inputs: InputOptions, profile: Profile | None) -> None:
        """Check ``--camera-map``/``--state-key``/``--profile`` against the checkpoint's features."""
        unknown = {s: t for s, t in inputs.camera_map.items() if t not in self.image_features}
        if unknown:
            raise ValueError(
                "--camera-map maps "
                + ", ".join(f"{s} -> {t}" for s, t in unknown.items())
                + f", but the checkpoint's cameras are {', '.join(self.image_features) or 'none'}"
            )
        self.state_feature = "observation.state" if "observation.state" in self.vector_features else None
        if self.state_feature is None and len(self.vector_features) == 1:
            self.state_feature = next(iter(self.vector_features))
        if inputs.state_key and self.state_feature is None:
            raise ValueError(
                f"--state-key {inputs.state_key}: the checkpoint has no observation.state "
                f"(its vector features: {', '.join(self.vector_features) or 'none'})"
            )
        if profile is not None:
            profile.check(int(self.action_shape[0]))
        self.inputs = inputs
        self.profile = profile
        self._senders = sender_names(inputs, self.state_feature)
        mapped = {*inputs.camera_map, *([inputs.state_key] if inputs.state_key else [])}
        self._profile_context = ProfileContext(
            tuple(self.image_features), self.state_feature, frozenset(mapped)
        )

    def finish_actions(self, actions: np.ndarray) -> np.ndarray:
        """``(B, T, D)`` postprocessed actions in the profile's controller convention (unchanged without one)."""
        if self.profile is None:
            return actions
        return self.profile.transform_actions(actions, n_executed=self.n_action_steps)

    # -- description -----------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """Sent to every client on connection (see :mod:`.server`)."""
        return {
            "server": "lerobot-layerroute",
            "protocol": "openpi-msgpack-numpy",
            "policy_type": self.config.type,
            "checkpoint": str(self.checkpoint),
            "images": {k: list(v) for k, v in self.image_features.items()},
            "vectors": {k: list(v) for k, v in self.vector_features.items()},
            "action_dim": int(self.action_shape[0]),
            "norm_source": self.norm_source,
            "chunk_size": self.chunk_size,
            "n_action_steps": self.n_action_steps,
            "task_keys": list(TASK_KEYS),
        }

    def max_frame_bytes(self) -> int:
        """The largest request frame worth reading: one observation with every camera as float32
        at up to ``FRAME_MAX_IMAGE_SIDE`` (or the checkpoint's size), with margin."""
        images = sum(
            channels * max(height, FRAME_MAX_IMAGE_SIDE) * max(width, FRAME_MAX_IMAGE_SIDE) * 4
            for channels, height, width in self.image_features.values()
        )
        vectors = sum(8 * int(np.prod(shape)) for shape in self.vector_features.values())
        return FRAME_MARGIN * (images + vectors + FRAME_OVERHEAD_BYTES)

    # -- validation ------------------------------------------------------------------------
    def validate(self, observation: Any) -> dict[str, Any]:
        """LeRobot batch of one from an observation message, or :class:`MalformedObservationError`."""
        if not isinstance(observation, Mapping):
            raise MalformedObservationError(
                f"an observation must be a map of feature name -> value, got {describe(observation)}"
            )
        if self.profile is not None:
            observation = self.profile.transform_observation(observation, self._profile_context)
        observation = rename_keys(observation, self.inputs, self.state_feature)
        expected = [*self.image_features, *self.vector_features]
        missing = [k for k in expected if k not in observation]
        task_key = next((k for k in TASK_KEYS if k in observation), None)
        if missing or task_key is None:
            need = [f"{k} (sent as {self._senders[k]})" if k in self._senders else k for k in missing]
            need += [] if task_key else ["task"]
            raise MalformedObservationError(
                f"missing {', '.join(need)}; the checkpoint needs {', '.join([*expected, 'task'])} "
                f"(got {_key_list(observation) or 'nothing'})"
            )
        task = observation[task_key]
        if not isinstance(task, str):
            raise MalformedObservationError(f"{task_key} must be a string, got {describe(task)}")
        batch: dict[str, Any] = {"task": [task]}
        for key, shape in self.image_features.items():
            batch[key] = self._image(key, observation[key], shape)
        for key, shape in self.vector_features.items():
            batch[key] = self._vector(key, observation[key], shape)
        return batch

    def _image(self, key: str, value: Any, shape: tuple[int, ...]) -> torch.Tensor:
        """A frame (HWC/CHW, uint8/float in [0, 1], any size) as ``(1, C, H, W)`` at the checkpoint's size."""
        _, height, width = shape
        label = f"{key} (sent as {self._senders[key]})" if key in self._senders else key
        image = image_to_chw_float(label, value, shape, MalformedObservationError)
        try:
            image = resize_image(image, height, width, self.inputs.resize)
        except ValueError as e:
            raise MalformedObservationError(f"{label}: {e}") from None
        return image.unsqueeze(0)

    @staticmethod
    def _vector(key: str, value: Any, shape: tuple[int, ...]) -> torch.Tensor:
        if isinstance(value, list):
            try:
                value = np.asarray(value)
            except (ValueError, TypeError) as e:  # ragged or mixed lists
                raise MalformedObservationError(f"{key} is not a numeric array ({e})") from None
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiu":
            raise MalformedObservationError(
                f"{key} must be a numeric array of shape {shape}, got {describe(value)}"
            )
        if tuple(value.shape) != shape:
            raise MalformedObservationError(f"{key} must have shape {shape}, got {tuple(value.shape)}")
        tensor = torch.from_numpy(np.array(value, dtype=np.float32))
        if not torch.isfinite(tensor).all():
            raise MalformedObservationError(f"{key} contains NaN or infinite values")
        return tensor.unsqueeze(0)

    # -- inference -------------------------------------------------------------------------
    def reset(self) -> None:
        self.policy.reset()
        if self.profile is not None:
            self.profile.reset()

    @torch.no_grad()
    def _predict(self, batch: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
        """(actions, normalized_actions, model milliseconds) of a validated batch: the
        postprocessor's output and the policy's own (normalised) output, ``(B, C, A)`` float32."""
        if self.seed is not None:
            torch.manual_seed(self.seed)
        processed = self.preprocessor(batch)
        device = torch.device(self.config.device)
        autocast = (
            torch.autocast(device.type, dtype=self.autocast_dtype)
            if self.autocast_dtype is not None
            else contextlib.nullcontext()
        )
        _synchronize(device)
        start = time.monotonic()
        with autocast:
            normalized = self.policy.predict_action_chunk(processed)
        _synchronize(device)
        model_ms = (time.monotonic() - start) * 1000.0
        actions = self.postprocessor(normalized)
        return (
            actions.detach().to("cpu", torch.float32).numpy(),
            normalized.detach().to("cpu", torch.float32).numpy(),
            model_ms,
        )

    def example_observation(self) -> dict[str, Any]:
        """A zero observation in the checkpoint's own features (for the warm-up)."""
        observation: dict[str, Any] = {"task": "warm up"}
        for key, (channels, height, width) in self.image_features.items():
            observation[key] = np.zeros((height, width, channels), dtype=np.uint8)
        for key, shape in self.vector_features.items():
            observation[key] = np.zeros(shape, dtype=np.float32)
        return observation

    def warm_up(self, iterations: int = 2) -> float:
        """Run ``iterations`` inferences (compilation, CUDA graphs, allocator); returns their milliseconds."""
        start = time.monotonic()
        for _ in range(iterations):
            self.infer_many([self.example_observation()])
        self.reset()
        return (time.monotonic() - start) * 1000.0

    def infer_many(self, observations: Sequence[Any]) -> BatchResult:
        """Validate every observation (checkpoint feature names), then one batched inference.

        With ``seed`` set, every observation gets the noise of a request of one (the policy runs
        once per observation), so answers never depend on how requests were batched; without
        it the batch runs in one forward.
        """
        start = time.monotonic()
        return self.infer_validated([self.validate(observation) for observation in observations], start)

    def infer_validated(self, batches: Sequence[dict[str, Any]], start: float | None = None) -> BatchResult:
        """:meth:`infer_many` on observations already :meth:`validate`-d (batches of one);
        ``start`` (``time.monotonic()``) is when their handling began, for ``infer_ms``."""
        if not batches:
            raise MalformedObservationError("a batch needs at least one observation")
        start = time.monotonic() if start is None else start
        outputs = (
            [self._predict(b) for b in batches] if self.seed is not None else [self._predict(_stack(batches))]
        )
        actions = np.concatenate([a for a, _, _ in outputs])
        normalized = np.concatenate([n for _, n, _ in outputs])
        model_ms = sum(ms for _, _, ms in outputs)
        actions = self.finish_actions(actions)
        return BatchResult(actions, normalized, (time.monotonic() - start) * 1000.0, model_ms)

    def infer(self, observation: Any) -> dict[str, Any]:
        """The reply to one observation message (raises :class:`MalformedObservationError`)."""
        result = self.infer_many([observation])
        timing = {"infer_ms": result.infer_ms, "model_ms": result.model_ms}
        return {"actions": result.actions[0], "server_timing": timing}

    def control(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """``{"__ctrl__": "reset" | "episode_start" | "episode_end"}``: reset the policy, acknowledge."""
        command = message.get(_CONTROL_KEY)
        if not isinstance(command, str) or command not in ("reset", "episode_start", "episode_end"):
            raise MalformedObservationError(
                f"unknown {_CONTROL_KEY}={repr(command)[:80]}; use reset, episode_start or episode_end"
            )
        self.reset()
        return {"__ack__": command}
