"""A saved checkpoint with its processor pipelines: one observation in, one action chunk out.

:class:`ServedPolicy` loads any LeRobot policy checkpoint (``config.json``,
``model.safetensors``, ``policy_preprocessor.json``, ``policy_postprocessor.json``; in this
project ``pi05_layerroute`` and ``starvla_layerroute``) the way ``lerobot-eval`` does, checks
each observation against the checkpoint's input features (:class:`MalformedObservationError` names
the offending key, what was expected and what came), and runs
``preprocessor -> predict_action_chunk -> postprocessor``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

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


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array of shape {tuple(value.shape)} and dtype {value.dtype}"
    return f"{type(value).__name__} {value!r}"[:120]


def _key_list(mapping: Mapping[Any, Any], limit: int = 20) -> str:
    keys = [str(k)[:60] for k in list(mapping)[:limit]]
    return ", ".join(keys) + (f", ... ({len(mapping)} keys)" if len(mapping) > limit else "")


class ServedPolicy:
    """Load ``checkpoint`` (a ``pretrained_model`` directory) for inference on ``device``.

    Args:
        checkpoint: directory written by ``lerobot-train`` (``.../checkpoints/<step>/pretrained_model``)
            or by ``policy.save_pretrained`` + ``preprocessor/postprocessor.save_pretrained``.
        device: torch device for the policy and the preprocessor's device step.
        seed: if set, ``torch.manual_seed(seed)`` before every chunk, so the flow-matching
            noise (and thus the answer) depends on the observation only.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu", seed: int | None = None) -> None:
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
        self.config = config
        self.policy = get_policy_class(config.type).from_pretrained(str(self.checkpoint), config=config)
        self.policy.to(device)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=config,
            pretrained_path=str(self.checkpoint),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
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

    # -- description -----------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """Sent to every client on connection (see :mod:`.server`)."""
        chunk = int(getattr(self.config, "chunk_size", 1) or 1)
        return {
            "server": "lerobot-layerroute",
            "protocol": "openpi-msgpack-numpy",
            "policy_type": self.config.type,
            "checkpoint": str(self.checkpoint),
            "images": {k: list(v) for k, v in self.image_features.items()},
            "vectors": {k: list(v) for k, v in self.vector_features.items()},
            "action_dim": int(self.action_shape[0]),
            "chunk_size": chunk,
            "n_action_steps": int(getattr(self.config, "n_action_steps", chunk) or chunk),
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
                f"an observation must be a map of feature name -> value, got {_describe(observation)}"
            )
        expected = [*self.image_features, *self.vector_features]
        missing = [k for k in expected if k not in observation]
        task_key = next((k for k in TASK_KEYS if k in observation), None)
        if missing or task_key is None:
            need = missing + ([] if task_key else ["task"])
            raise MalformedObservationError(
                f"missing {', '.join(need)}; the checkpoint needs {', '.join([*expected, 'task'])} "
                f"(got {_key_list(observation) or 'nothing'})"
            )
        task = observation[task_key]
        if not isinstance(task, str):
            raise MalformedObservationError(f"{task_key} must be a string, got {_describe(task)}")
        batch: dict[str, Any] = {"task": [task]}
        for key, shape in self.image_features.items():
            batch[key] = self._image(key, observation[key], shape)
        for key, shape in self.vector_features.items():
            batch[key] = self._vector(key, observation[key], shape)
        return batch

    @staticmethod
    def _image(key: str, value: Any, shape: tuple[int, ...]) -> torch.Tensor:
        channels, height, width = shape
        if not isinstance(value, np.ndarray) or value.ndim != 3:
            raise MalformedObservationError(
                f"{key} must be an image array ({height}, {width}, {channels}) uint8, got {_describe(value)}"
            )
        if value.shape == (height, width, channels):
            value = np.moveaxis(value, -1, 0)
        elif value.shape != (channels, height, width):
            raise MalformedObservationError(
                f"{key} must have shape ({height}, {width}, {channels}) or ({channels}, {height}, {width}), "
                f"got {tuple(value.shape)}"
            )
        if value.dtype == np.uint8:
            image = torch.from_numpy(np.array(value, dtype=np.float32) / 255.0)
        elif value.dtype.kind == "f":
            image = torch.from_numpy(np.array(value, dtype=np.float32))
            if not torch.isfinite(image).all() or image.min() < 0.0 or image.max() > 1.0:
                raise MalformedObservationError(f"{key}: float images must lie in [0, 1]")
        else:
            raise MalformedObservationError(
                f"{key} must be uint8 (or float in [0, 1]), got dtype {value.dtype}"
            )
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
                f"{key} must be a numeric array of shape {shape}, got {_describe(value)}"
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

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, Any]) -> np.ndarray:
        """``(chunk_size, action_dim)`` unnormalised actions for a validated batch of one."""
        if self.seed is not None:
            torch.manual_seed(self.seed)
        processed = self.preprocessor(batch)
        chunk = self.policy.predict_action_chunk(processed)
        chunk = self.postprocessor(chunk)
        return chunk[0].detach().to("cpu", torch.float32).numpy()

    def infer(self, observation: Any) -> dict[str, Any]:
        """The reply to one observation message (raises :class:`MalformedObservationError`)."""
        start = time.monotonic()
        actions = self.predict_chunk(self.validate(observation))
        return {
            "actions": actions,
            "server_timing": {"infer_ms": (time.monotonic() - start) * 1000.0},
        }

    def control(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """``{"__ctrl__": "reset" | "episode_start" | "episode_end"}``: reset the policy, acknowledge."""
        command = message.get(_CONTROL_KEY)
        if not isinstance(command, str) or command not in ("reset", "episode_start", "episode_end"):
            raise MalformedObservationError(
                f"unknown {_CONTROL_KEY}={repr(command)[:80]}; use reset, episode_start or episode_end"
            )
        self.reset()
        return {"__ack__": command}
