"""A saved checkpoint with its processor pipelines: one observation in, one action chunk out.

:class:`ServedPolicy` loads any LeRobot policy checkpoint (``config.json``,
``model.safetensors``, ``policy_preprocessor.json``, ``policy_postprocessor.json``; in this
project ``pi05_layerroute`` and ``starvla_layerroute``) the way ``lerobot-eval`` does, checks
each observation against the checkpoint's input features (:class:`MalformedObservationError` names
the offending key, what was expected and what came), and runs
``preprocessor -> predict_action_chunk -> postprocessor``.

A checkpoint trained on a mixture holds every statistics group's statistics (StarVLA's
``unnorm_key``, e.g. ``oxe_bridge`` / ``oxe_rt1`` / ``gr1``): each request may name its group,
and observations are checked against that group's own features (its state size and cameras);
actions come back at its action size. The choice is :func:`~lerobot_layerroute.policies.
normalization.choose_norm_source`: the request's key, else the session's, else ``--norm-source``
(the default), else the only group.

A checkpoint whose observation transforms encode the state (``layerroute_joint_sincos``, e.g.
RoboCasa-GR1's 29 joints -> 58 sines and cosines) also accepts the state already encoded, at
the size the network receives, as StarVLA's RoboCasa client sends it: it is decoded back to the
checkpoint's input (the steps' ``inverse``; checked to re-encode to what was sent) so that the
checkpoint's own pipeline encodes it exactly once.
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


def _shape(value: Any) -> tuple[int, ...]:
    try:
        return tuple(np.shape(value))
    except (ValueError, TypeError):
        return ()


def _key_list(mapping: Mapping[Any, Any], limit: int = 20) -> str:
    keys = [str(k)[:60] for k in list(mapping)[:limit]]
    return ", ".join(keys) + (f", ... ({len(mapping)} keys)" if len(mapping) > limit else "")


STATE_KEY = "observation.state"
#: A state sent encoded must re-encode to itself within this (sines and cosines of angles).
ENCODED_STATE_TOLERANCE = 1e-4


@dataclass(frozen=True)
class GroupFeatures:
    """What one statistics group's observations hold and its actions measure."""

    images: dict[str, tuple[int, ...]]
    vectors: dict[str, tuple[int, ...]]
    action_shape: tuple[int, ...]


class StateDecoder:
    """A state at the network's size back to the checkpoint's input, through the inverses of the
    policy's state transforms (``policy.observation_transforms``, e.g. ``layerroute_joint_sincos``'s
    ``atan2``). ``encoded_shape`` is that size, or None where the transforms keep the size or
    one of them has no ``inverse``. ``encoding="sincos"``: the client adds a per-part sine/cosine
    encoding on top of the checkpoint's own transforms (StarVLA's RoboCasa-GR1 ``PolicyWarper`` in
    front of a checkpoint that selects raw joints), the parts being the selected slices."""

    def __init__(self, config: Any, encoding: str = "raw") -> None:
        from lerobot_layerroute.policies.observation_transforms import (
            JOINT_SINCOS,
            STATE_SELECT,
            build_observation_transforms,
            model_input_features,
        )

        names = list(getattr(config, "observation_transforms", []) or [])
        args = {k: dict(v) for k, v in (getattr(config, "observation_transform_args", {}) or {}).items()}
        if encoding == "sincos" and JOINT_SINCOS not in names:
            slices = args.get(STATE_SELECT, {}).get("slices")
            names.append(JOINT_SINCOS)
            args[JOINT_SINCOS] = {"groups": [int(b) - int(a) for a, b in slices]} if slices else {}
        self.steps = build_observation_transforms(names, args)
        state = config.input_features.get(STATE_KEY)
        model = model_input_features(config.input_features, names, args).get(STATE_KEY) if state else None
        invertible = bool(self.steps) and all(hasattr(step, "inverse") for step in self.steps)
        self.encoded_shape = tuple(model.shape) if model is not None and invertible else None

    def accepts(self, shape: tuple[int, ...], raw_shape: tuple[int, ...]) -> bool:
        return self.encoded_shape is not None and shape == self.encoded_shape != raw_shape

    def decode(self, value: np.ndarray, raw_shape: tuple[int, ...]) -> np.ndarray:
        encoded = torch.from_numpy(np.asarray(value, dtype=np.float64))
        raw = encoded
        for step in reversed(self.steps):
            raw = step.inverse(raw)
        raw = torch.nn.functional.pad(raw, (0, int(raw_shape[-1]) - raw.shape[-1]))
        again = {STATE_KEY: raw.clone()}
        for step in self.steps:
            again = step.observation(again)
        error = float((again[STATE_KEY] - encoded).abs().max())
        if error > ENCODED_STATE_TOLERANCE:
            raise MalformedObservationError(
                f"{STATE_KEY} of shape {tuple(encoded.shape)} is taken as already encoded by the checkpoint's "
                f"observation transforms (e.g. sines and cosines), but it does not re-encode to itself "
                f"(max error {error:.3g}); send the raw state of shape {tuple(raw_shape)} instead"
            )
        return raw.numpy().astype(np.float32)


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
        norm_source: for a checkpoint trained on a mixture (``--dataset.mixture``), the default
            statistics group of requests that name none (default: the config's ``norm_source``,
            else the only group; a checkpoint of several groups starts without one, and its
            requests must then name theirs).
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
        self._choose_norm_sources(config, norm_source)
        self.policy = get_policy_class(config.type).from_pretrained(str(self.checkpoint), config=config)
        self.policy.to(device)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=config,
            pretrained_path=str(self.checkpoint),
            preprocessor_overrides={"device_processor": {"device": device}},
        )
        if self.norm_source is not None:  # the default group; a request switches it for its own run
            from lerobot_layerroute.policies.normalization import select_norm_source

            select_norm_source(self.norm_source, self.preprocessor, self.postprocessor)
        self.seed = seed
        images = {
            k: tuple(f.shape)
            for k, f in config.input_features.items()
            if f.type is FeatureType.VISUAL and ".empty_camera_" not in k
        }
        vectors = {
            k: tuple(f.shape) for k, f in config.input_features.items() if f.type is not FeatureType.VISUAL
        }
        self._groups: dict[str | None, GroupFeatures] = {
            None: GroupFeatures(images, vectors, tuple(config.output_features["action"].shape))
        }
        from lerobot_layerroute.policies.action_transforms import output_action_feature

        for name, own in self._source_features.items():  # each group: its cameras, sizes, action size
            self._groups[name] = GroupFeatures(
                {k: v for k, v in images.items() if k in own},
                {k: tuple(own[k].shape) for k in vectors if k in own},
                tuple(output_action_feature(config, own["action"]).shape),  # what the postprocessor returns
            )
        default = self._groups[self.norm_source]
        self.image_features, self.vector_features = default.images, default.vectors
        self.action_shape = default.action_shape
        self._state_decoder = StateDecoder(config, (inputs or InputOptions()).state_encoding)
        self._set_inputs(inputs or InputOptions(), profile)

    def _choose_norm_sources(self, config: Any, norm_source: str | None) -> None:
        """The checkpoint's statistics groups (``norm_sources``, empty for one dataset) and the
        default group (``norm_source``, checked; None when several and none named). The policy
        itself gets no choice: each request names its own (:meth:`resolve_norm_source`)."""
        from lerobot_layerroute.policies.normalization import (
            NormSourceError,
            checkpoint_sources,
            choose_norm_source,
        )

        mixture = checkpoint_sources(self.checkpoint)
        named = norm_source or getattr(config, "norm_source", None)
        if hasattr(config, "norm_source"):
            config.norm_source = None  # the processors stay unbound; requests choose
        if mixture is None:
            if norm_source is not None:
                raise NormSourceError(
                    f"--norm-source {norm_source}: {self.checkpoint} was trained on one dataset; its "
                    "statistics need no choice (leave --norm-source out)."
                )
            self.norm_sources, self.norm_source, self._source_features = [], None, {}
            return
        self.norm_sources = list(mixture.sources)
        self._source_features = mixture.source_features
        self.norm_source = (
            choose_norm_source(self.norm_sources, named)
            if named is not None or len(self.norm_sources) == 1
            else None
        )

    def resolve_norm_source(self, *named: str | None) -> str | None:
        """The statistics group of a request: the first of ``named`` given (the request's
        ``unnorm_key``, the session's), else the default; None for a single-dataset checkpoint
        (its one set of statistics: names are not checked). :class:`NormSourceError` otherwise."""
        if not self.norm_sources:
            return None
        from lerobot_layerroute.policies.normalization import choose_norm_source

        return choose_norm_source(self.norm_sources, *named, self.norm_source)

    def features(self, norm_source: str | None) -> GroupFeatures:
        """The features of statistics group ``norm_source`` (a :meth:`resolve_norm_source` result)."""
        return self._groups[norm_source]

    @property
    def camera_keys(self) -> list[str]:
        """The checkpoint's cameras, in configuration order (protocols that send image lists map onto these)."""
        return list(self.image_features)

    @property
    def encoded_state_dim(self) -> int | None:
        """The state size the network receives when it differs from the checkpoint's input and
        is accepted as sent (e.g. 58 sines and cosines of 29 joints); None otherwise."""
        shape = self._state_decoder.encoded_shape
        raw = self.vector_features.get(STATE_KEY)
        return int(np.prod(shape)) if shape is not None and shape != raw else None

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
        """What the checkpoint serves: its type, features, statistics groups and chunk (every
        protocol's own greeting builds on it, e.g. :func:`.protocols.openpi.metadata`)."""
        return {
            "policy_type": self.config.type,
            "checkpoint": str(self.checkpoint),
            "images": {k: list(v) for k, v in self.image_features.items()},
            "vectors": {k: list(v) for k, v in self.vector_features.items()},
            "action_dim": int(self.action_shape[0]),
            "norm_source": self.norm_source,
            "norm_sources": {
                name: {
                    "images": {k: list(v) for k, v in self._groups[name].images.items()},
                    "vectors": {k: list(v) for k, v in self._groups[name].vectors.items()},
                    "action_dim": int(self._groups[name].action_shape[0]),
                }
                for name in self.norm_sources
            },
            "chunk_size": self.chunk_size,
            "n_action_steps": self.n_action_steps,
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
    def validate(self, observation: Any, norm_source: str | None = None) -> dict[str, Any]:
        """LeRobot batch of one from an observation message, or :class:`MalformedObservationError`,
        checked against the features of statistics group ``norm_source`` (default: the server's)."""
        if not isinstance(observation, Mapping):
            raise MalformedObservationError(
                f"an observation must be a map of feature name -> value, got {describe(observation)}"
            )
        if self.profile is not None:
            observation = self.profile.transform_observation(observation, self._profile_context)
        observation = rename_keys(observation, self.inputs, self.state_feature)
        group = self.features(norm_source if norm_source is not None else self.norm_source)
        expected = [*group.images, *group.vectors]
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
        for key, shape in group.images.items():
            batch[key] = self._image(key, observation[key], shape)
        for key, shape in group.vectors.items():
            value = observation[key]
            if key == STATE_KEY and self._state_decoder.accepts(_shape(value), shape):
                value = self._state_decoder.decode(self._vector(key, value, _shape(value))[0].numpy(), shape)
            batch[key] = self._vector(key, value, shape)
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
    def _predict(
        self, batch: dict[str, Any], norm_source: str | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """(actions, normalized_actions, model milliseconds) of a validated batch of one
        statistics group: the postprocessor's output and the policy's own (normalised) output,
        ``(B, C, A)`` float32 (``A``: the group's action size)."""
        from lerobot_layerroute.policies.normalization import using_norm_source

        if self.seed is not None:
            torch.manual_seed(self.seed)
        with using_norm_source(norm_source, self.preprocessor, self.postprocessor):
            return self._run(batch)

    def _run(self, batch: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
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
        actions = actions.detach().to("cpu", torch.float32).numpy()
        normalized = normalized.detach().to("cpu", torch.float32).numpy()
        return actions, normalized[..., : actions.shape[-1]], model_ms

    def example_observation(self, norm_source: str | None = None) -> dict[str, Any]:
        """A zero observation in the checkpoint's own features, or group ``norm_source``'s (warm-up)."""
        group = self.features(norm_source if norm_source is not None else self.norm_source)
        observation: dict[str, Any] = {"task": "warm up"}
        for key, (channels, height, width) in group.images.items():
            observation[key] = np.zeros((height, width, channels), dtype=np.uint8)
        for key, shape in group.vectors.items():
            observation[key] = np.zeros(shape, dtype=np.float32)
        return observation

    def warm_up(self, iterations: int = 2) -> float:
        """Run ``iterations`` inferences (compilation, CUDA graphs, allocator); returns their milliseconds."""
        start = time.monotonic()
        for _ in range(iterations):
            group = self.norm_source or (self.norm_sources[0] if self.norm_sources else None)
            self.infer_many([self.example_observation(group)], [group])
        self.reset()
        return (time.monotonic() - start) * 1000.0

    def infer_many(
        self, observations: Sequence[Any], norm_sources: Sequence[str | None] | None = None
    ) -> BatchResult:
        """Validate every observation (checkpoint feature names), then one batched inference.

        ``norm_sources``: each observation's statistics group (:meth:`resolve_norm_source`
        results; default: the server's). With ``seed`` set, every observation gets the noise
        of a request of one (the policy runs once per observation), so answers never depend on
        how requests were batched; without it each group's observations run in one forward.
        """
        start = time.monotonic()
        groups = self._groups_of(len(observations), norm_sources)
        batches = [self.validate(o, g) for o, g in zip(observations, groups, strict=True)]
        return self.infer_validated(batches, start, groups)

    def _groups_of(self, count: int, norm_sources: Sequence[str | None] | None) -> list[str | None]:
        if norm_sources is None:
            return [self.resolve_norm_source()] * count
        if len(norm_sources) != count:
            raise ValueError(f"{len(norm_sources)} statistics groups for {count} observations")
        return list(norm_sources)

    def infer_validated(
        self,
        batches: Sequence[dict[str, Any]],
        start: float | None = None,
        norm_sources: Sequence[str | None] | None = None,
    ) -> BatchResult:
        """:meth:`infer_many` on observations already :meth:`validate`-d (batches of one);
        ``start`` (``time.monotonic()``) is when their handling began, for ``infer_ms``."""
        if not batches:
            raise MalformedObservationError("a batch needs at least one observation")
        start = time.monotonic() if start is None else start
        groups = self._groups_of(len(batches), norm_sources)
        sizes = {g: self.features(g).action_shape for g in groups}
        if len(set(sizes.values())) > 1:
            raise MalformedObservationError(
                "one request mixes statistics groups of different action sizes ("
                + ", ".join(f"{g}: {s[0]}" for g, s in sizes.items())
                + "); send them as separate requests"
            )
        if self.seed is not None:  # each observation alone: the noise of a request of one
            runs = [[i] for i in range(len(batches))]
        else:  # one forward per statistics group
            runs = [[i for i, g in enumerate(groups) if g == group] for group in dict.fromkeys(groups)]
        rows_actions: list[np.ndarray | None] = [None] * len(batches)
        rows_normalized: list[np.ndarray | None] = [None] * len(batches)
        model_ms = 0.0
        for rows in runs:
            run_actions, run_normalized, ms = self._predict(
                _stack([batches[i] for i in rows]), groups[rows[0]]
            )
            model_ms += ms
            for k, i in enumerate(rows):
                rows_actions[i], rows_normalized[i] = run_actions[k], run_normalized[k]
        actions, normalized = np.stack(rows_actions), np.stack(rows_normalized)
        actions = self.finish_actions(actions)
        return BatchResult(actions, normalized, (time.monotonic() - start) * 1000.0, model_ms)

    def infer(self, observation: Any) -> dict[str, Any]:
        """One observation's ``{"actions": (chunk_size, A), "infer_ms", "model_ms"}`` (raises
        :class:`MalformedObservationError`); each protocol shapes its own reply from it."""
        result = self.infer_many([observation])
        return {"actions": result.actions[0], "infer_ms": result.infer_ms, "model_ms": result.model_ms}
