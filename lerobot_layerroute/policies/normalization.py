"""Per-source normalisation of multi-source checkpoints (both policy types).

A policy trained on a mixture (``--dataset.mixture``, :mod:`lerobot_layerroute.training.data`)
keeps **every source's statistics** in its processor files: the preprocessor's
:class:`MultiSourceNormalizerStep` (``layerroute_multi_source_normalizer``) and the
postprocessor's :class:`MultiSourceUnnormalizerStep` (``layerroute_multi_source_unnormalizer``)
take the place of LeRobot's ``normalizer_processor`` / ``unnormalizer_processor``. Their
state (``policy_preprocessor_step_*.safetensors``) holds ``<source>/<feature>.<stat>`` tensors,
their config the source names, each source's own feature shapes and the policy's
``normalization_mapping``, so ``PolicyProcessorPipeline.from_pretrained`` restores them all.
Each source is (un)normalised by LeRobot's own ``NormalizerProcessorStep`` /
``UnnormalizerProcessorStep`` with that source's statistics.

Who normalises what is the batch contract's (:mod:`lerobot_layerroute.batch_contract`, whose
keys and helpers both sides import):

* Training: the mixture normalises every frame with its own source's statistics before it
  is batched and declares it (:func:`~lerobot_layerroute.batch_contract.mark_source_normalized`);
  the normaliser passes such a batch through untouched. The steps subclass the contract's
  :class:`~lerobot_layerroute.batch_contract.PerSourceNormalizer`: the policy's explicit
  statement, which the trainer requires of a mixture's preprocessor.
* Evaluation / serving: one source's statistics normalise observations (state padded to the
  policy's size, ``<camera>_is_pad`` flags for cameras that source never had) and
  un-normalise actions (cut to that source's action size). Which source is decided by one
  function, :func:`choose_norm_source`, from what the caller names (a request's ``unnorm_key``,
  StarVLA's name for it; a session's; ``lerobot-layerroute-serve --norm-source``;
  ``policy.norm_source``; the step's own ``norm_source``), else the only source. A checkpoint
  of several sources refuses to run without one (:class:`NormSourceError` names the choices);
  a single-dataset checkpoint has LeRobot's steps and runs as before.

The choice belongs to the step instances (and, in the server, to each request: it switches
its own pipelines' steps with :func:`using_norm_source`), never to module state, so two
policies of one mixture in one process each use their own (issue 22). ``lerobot-eval``
builds the policy (``from_pretrained`` with ``--policy.*``) before it loads the processors
from ``policy.pretrained_path``, and passes them nothing of the policy config: the policies'
``from_pretrained`` (:func:`bind_norm_source`) therefore points that policy's
``config.pretrained_path`` at a per-instance view of the checkpoint's two processor files
whose multi-source steps carry ``norm_source`` (state files are referenced, not copied).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, PolicyAction, TransitionKey
from lerobot.processor import (
    NormalizerProcessorStep,
    ProcessorStep,
    ProcessorStepRegistry,
    UnnormalizerProcessorStep,
)
from lerobot.utils.constants import ACTION

from ..batch_contract import (  # noqa: F401  (ACTION_DIM_MASK, SOURCE_INDEX: read by the policies)
    ACTION_DIM_MASK,
    SOURCE_INDEX,
    PerSourceNormalizer,
    camera_pad_key,
    is_source_normalized,
    meta_sources,
    pad_last,
)

NORMALIZER = "layerroute_multi_source_normalizer"
UNNORMALIZER = "layerroute_multi_source_unnormalizer"
PREPROCESSOR_FILE = "policy_preprocessor.json"

POSTPROCESSOR_FILE = "policy_postprocessor.json"


class NormSourceError(ValueError):
    """A multi-source checkpoint was run without (or with an unknown) statistics source."""


def _choices(sources: list[str]) -> str:
    return ", ".join(sources)


def missing_source_error(sources: list[str]) -> NormSourceError:
    return NormSourceError(
        f"This checkpoint was trained on {len(sources)} sources with per-source normalisation "
        f"({_choices(sources)}); choose whose statistics normalise observations and un-normalise "
        "actions: --policy.norm_source=NAME (lerobot-eval; StarVLA's unnorm_key) or --norm-source NAME "
        f"(lerobot-layerroute-serve), NAME one of: {_choices(sources)}."
    )


def unknown_source_error(name: str, sources: list[str]) -> NormSourceError:
    return NormSourceError(
        f"norm_source={name!r} is not a source of this checkpoint; its sources are: {_choices(sources)}."
    )


def choose_norm_source(sources: Sequence[str], *named: str | None) -> str:
    """The statistics group to use: the first of ``named`` that is not None (most specific
    first: a request's ``unnorm_key``, the session's, the server's ``--norm-source``, the
    policy's or step's ``norm_source``), else the only group.

    The one place the choice is made; an unknown name, or no name for several groups, is a
    :class:`NormSourceError` naming the choices.
    """
    sources = list(sources)
    name = next((n for n in named if n is not None), None)
    if name is not None:
        if name not in sources:
            raise unknown_source_error(name, sources)
        return name
    if len(sources) == 1:
        return sources[0]
    raise missing_source_error(sources)


def padded_cameras(batch: dict[str, Any], camera: str) -> torch.Tensor | None:
    """``[B]`` bool: True where ``camera`` is filler in ``batch``; None when the batch has no flag."""
    flag = batch.get(camera_pad_key(camera))
    if flag is None or not isinstance(flag, torch.Tensor):
        return None
    return flag.reshape(-1).bool()


def absent_camera_ok(batch: dict[str, Any], camera: str) -> bool:
    """Whether a camera missing from ``batch`` is flagged as absent for every sample."""
    flag = padded_cameras(batch, camera)
    return flag is not None and bool(flag.all())


# ----------------------------------------------------------------------- (de)serialisation
def _features(raw: dict[str, Any]) -> dict[str, PolicyFeature]:
    out = {}
    for key, ft in (raw or {}).items():
        if isinstance(ft, PolicyFeature):
            out[key] = ft
        else:
            out[key] = PolicyFeature(type=FeatureType(ft["type"]), shape=tuple(ft["shape"]))
    return out


def _features_json(features: dict[str, PolicyFeature]) -> dict[str, Any]:
    return {k: {"type": ft.type.value, "shape": list(ft.shape)} for k, ft in features.items()}


def _norm_map(raw: dict[Any, Any]) -> dict[FeatureType, NormalizationMode]:
    return {
        FeatureType(getattr(k, "value", k)): NormalizationMode(getattr(v, "value", v)) for k, v in raw.items()
    }


def mixture_digest(sources: list[str], stats: dict[str, dict[str, dict[str, Any]]]) -> str:
    """A digest of the source names and their statistics: recorded as the steps' ``mixture_id``."""
    h = hashlib.sha256(json.dumps(sources).encode())
    for name in sources:
        for key in sorted(stats.get(name, {})):
            for stat in sorted(stats[name][key]):
                h.update(f"{name}/{key}.{stat}".encode())
                h.update(np.asarray(stats[name][key][stat], dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------------- steps
@dataclass
class _MultiSourceStep(ProcessorStep, PerSourceNormalizer):
    """Shared state of the two steps: one LeRobot (un)normaliser per source."""

    #: The policy's features (the padded sizes: what the network sees).
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    norm_map: dict[FeatureType, NormalizationMode] = field(default_factory=dict)
    #: Source names, in mixture order (``source_index`` indexes this list).
    sources: list[str] = field(default_factory=list)
    #: Per source: its features under the policy's names, with its own shapes.
    source_features: dict[str, dict[str, PolicyFeature]] = field(default_factory=dict)
    #: Per source: ``{feature: {stat: array}}``; restored from the state file when loading.
    stats: dict[str, dict[str, dict[str, Any]]] | None = None
    #: The statistics used outside training (None: ``policy.norm_source``, see the module doc).
    norm_source: str | None = None
    mixture_id: str = ""
    eps: float = 1e-8

    _leaf_class: Any = field(default=None, init=False, repr=False)
    _leaves: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.features = _features(self.features)
        self.norm_map = _norm_map(self.norm_map)
        self.sources = list(self.sources)
        self.source_features = {n: _features(f) for n, f in self.source_features.items()}
        missing = [n for n in self.sources if n not in self.source_features]
        if missing:
            raise ValueError(f"{type(self).__name__}: no source_features for {missing}.")
        if self.norm_source is not None and self.norm_source not in self.sources:
            raise unknown_source_error(self.norm_source, self.sources)
        self._build(self.stats or {})

    def _build(self, stats: dict[str, dict[str, dict[str, Any]]]) -> None:
        self._leaves = {
            name: self._leaf_class(
                features=self.leaf_features(name),
                norm_map=dict(self.norm_map),
                stats=stats.get(name),
                eps=self.eps,
            )
            for name in self.sources
        }
        if not self.mixture_id and stats:
            self.mixture_id = mixture_digest(self.sources, stats)

    def leaf_features(self, name: str) -> dict[str, PolicyFeature]:
        return self.source_features[name]

    @property
    def source_names(self) -> list[str]:
        return list(self.sources)

    def source_stats(self, name: str) -> dict[str, dict[str, torch.Tensor]]:
        """``{feature: {stat: tensor}}`` of source ``name`` (as loaded)."""
        out: dict[str, dict[str, torch.Tensor]] = {}
        for flat, tensor in self._leaves[name].state_dict().items():
            key, stat = flat.rsplit(".", 1)
            out.setdefault(key, {})[stat] = tensor
        return out

    # -- which source --------------------------------------------------------------------
    def select(self, name: str | None) -> None:
        """Use ``name``'s statistics outside training (None: no choice; several sources then refuse)."""
        if name is not None:
            choose_norm_source(self.sources, name)
        self.norm_source = name

    def resolve(self) -> str:
        """The source whose statistics apply now (:func:`choose_norm_source`)."""
        return choose_norm_source(self.sources, self.norm_source)

    # -- state ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        flat: dict[str, torch.Tensor] = {}
        for name in self.sources:
            for key, tensor in self._leaves[name].state_dict().items():
                flat[f"{name}/{key}"] = tensor
        return flat

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        per_source: dict[str, dict[str, torch.Tensor]] = {n: {} for n in self.sources}
        for flat_key, tensor in state.items():
            name, key = flat_key.split("/", 1)
            if name in per_source:
                per_source[name][key] = tensor
        for name in self.sources:
            self._leaves[name].load_state_dict(per_source[name])

    def get_config(self) -> dict[str, Any]:
        return {
            "features": _features_json(self.features),
            "norm_map": {k.value: v.value for k, v in self.norm_map.items()},
            "sources": list(self.sources),
            "source_features": {n: _features_json(f) for n, f in self.source_features.items()},
            "norm_source": self.norm_source,
            "mixture_id": self.mixture_id,
            "eps": self.eps,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _batch_size(observation: dict[str, Any]) -> int:
    for value in observation.values():
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            return int(value.shape[0])
    return 1


@ProcessorStepRegistry.register(name=NORMALIZER)
@dataclass
class MultiSourceNormalizerStep(_MultiSourceStep):
    """The preprocessor's normaliser of a multi-source checkpoint (see the module docstring)."""

    _checked: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        self._leaf_class = NormalizerProcessorStep
        super().__post_init__()

    def select(self, name: str | None) -> None:
        super().select(name)
        self._checked = False

    def _check(self, name: str, observation: dict[str, Any]) -> None:
        """The first observation against source ``name``'s own features (state size, its cameras)."""
        lines = []
        for key, ft in self.source_features[name].items():
            if ft.type is FeatureType.ACTION:
                continue
            value = observation.get(key)
            if value is None:
                lines.append(f"{key}: source {name!r} has {tuple(ft.shape)}, the input has no such key")
            elif ft.type is not FeatureType.VISUAL and tuple(value.shape[1:]) != tuple(ft.shape):
                lines.append(
                    f"{key}: source {name!r} has {tuple(ft.shape)}, the input gives {tuple(value.shape[1:])}"
                )
        if lines:
            raise ValueError(
                f"The observation does not fit source {name!r} of this multi-source checkpoint "
                "(--policy.norm_source / --norm-source):\n  " + "\n  ".join(lines)
            )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if is_source_normalized(transition.get(TransitionKey.INFO)):  # a training batch (batch_contract)
            return transition
        name = self.resolve()
        own = self.source_features[name]
        if not self._checked:
            self._check(name, transition.get(TransitionKey.OBSERVATION) or {})
            self._checked = True
        out = self._leaves[name](transition)
        observation = dict(out.get(TransitionKey.OBSERVATION) or {})
        for key, ft in self.features.items():
            if ft.type is FeatureType.VISUAL:
                if key not in own and key not in observation and camera_pad_key(key) not in observation:
                    observation[camera_pad_key(key)] = torch.ones(_batch_size(observation), dtype=torch.bool)
            elif ft.type is not FeatureType.ACTION and isinstance(observation.get(key), torch.Tensor):
                observation[key] = pad_last(observation[key], int(ft.shape[-1]))
        out[TransitionKey.OBSERVATION] = observation
        action = out.get(TransitionKey.ACTION)
        if isinstance(action, torch.Tensor) and ACTION in self.features:
            out[TransitionKey.ACTION] = pad_last(action, int(self.features[ACTION].shape[-1]))
        return out


@ProcessorStepRegistry.register(name=UNNORMALIZER)
@dataclass
class MultiSourceUnnormalizerStep(_MultiSourceStep):
    """The postprocessor's un-normaliser: the chosen source's statistics, its action size."""

    def __post_init__(self) -> None:
        self._leaf_class = UnnormalizerProcessorStep
        super().__post_init__()

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        if not isinstance(action, PolicyAction):
            raise ValueError(f"Action should be a PolicyAction type got {type(action)}")
        name = self.resolve()
        size = int(self.source_features[name][ACTION].shape[-1])
        if action.shape[-1] < size:
            raise ValueError(
                f"The policy returned {action.shape[-1]}-D actions but source {name!r} has {size}-D actions."
            )
        out = dict(transition)
        out[TransitionKey.ACTION] = action[..., :size]
        return self._leaves[name](out)

    def source_action_dim(self, name: str) -> int:
        return int(self.source_features[name][ACTION].shape[-1])


# ------------------------------------------------------------------------------ factories
def mixture_sources(dataset_meta: Any) -> list[str] | None:
    """The source names of a training mixture's metadata, None for one dataset (the contract's
    :func:`~lerobot_layerroute.batch_contract.meta_sources`)."""
    return meta_sources(dataset_meta)


def normalization_steps(
    config: Any, dataset_meta: Any, normalize: ProcessorStep, unnormalize: ProcessorStep
) -> tuple[ProcessorStep, ProcessorStep]:
    """``(normalize, unnormalize)`` for the policy's pipelines: LeRobot's given steps for one
    dataset, the multi-source steps for a mixture (``dataset_meta.source_stats``)."""
    sources = mixture_sources(dataset_meta)
    if sources is None:
        return normalize, unnormalize
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = {**config.input_features, **config.output_features}
    source_features = {
        name: {
            k: ft
            for k, ft in dataset_to_policy_features(dataset_meta.source_features[name]).items()
            if k in features
        }
        for name in sources
    }
    stats = {name: dataset_meta.source_stats[name] for name in sources}
    common = {
        "norm_map": dict(config.normalization_mapping),
        "sources": sources,
        "stats": stats,
        "norm_source": getattr(config, "norm_source", None),
        "mixture_id": mixture_digest(sources, stats),
    }
    pre = MultiSourceNormalizerStep(features=features, source_features=source_features, **common)
    output = dict(config.output_features)
    post = MultiSourceUnnormalizerStep(
        features=output,
        source_features={n: {k: v for k, v in f.items() if k in output} for n, f in source_features.items()},
        **common,
    )
    return pre, post


def multi_source_steps(*pipelines: Any) -> list[_MultiSourceStep]:
    """The multi-source steps of loaded processor pipelines (empty for a single-dataset checkpoint)."""
    return [step for p in pipelines for step in getattr(p, "steps", []) if isinstance(step, _MultiSourceStep)]


def select_norm_source(name: str | None, *pipelines: Any) -> str | None:
    """Point every multi-source step of ``pipelines`` at ``name`` (checked); returns the source used.

    For a multi-source checkpoint, ``name`` None is :class:`NormSourceError` (several sources);
    for a single-dataset one, a ``name`` is an error too (there is nothing to choose).
    """
    steps = multi_source_steps(*pipelines)
    if not steps:
        if name is not None:
            raise NormSourceError(
                f"norm_source={name!r}: this checkpoint was trained on one dataset; its statistics need no choice."
            )
        return None
    for step in steps:
        step.select(name)
    return steps[0].resolve()


@contextlib.contextmanager
def using_norm_source(name: str | None, *pipelines: Any) -> Iterator[None]:
    """Within the block, the multi-source steps of ``pipelines`` use ``name`` (checked); restored after.

    A server switches its own pipelines per request (one inference at a time per policy)."""
    steps = multi_source_steps(*pipelines)
    previous = [step.norm_source for step in steps]
    try:
        for step in steps:
            step.select(name)
        yield
    finally:
        for step, old in zip(steps, previous, strict=True):
            step.norm_source = old


# ---------------------------------------------------------------------------- policy side
@dataclass(frozen=True)
class CheckpointMixture:
    """What a checkpoint's ``policy_preprocessor.json`` says about its sources."""

    sources: list[str]
    mixture_id: str
    #: Per source: its features under the policy's names, with its own shapes.
    source_features: dict[str, dict[str, PolicyFeature]]

    def action_feature(self, name: str) -> PolicyFeature:
        return self.source_features[name][ACTION]


def checkpoint_sources(pretrained: str | Path, **hub: Any) -> CheckpointMixture | None:
    """The sources of a checkpoint's multi-source normaliser; None when it has LeRobot's
    single-dataset steps (or no readable ``policy_preprocessor.json``)."""
    path = Path(str(pretrained)) / PREPROCESSOR_FILE
    if not path.is_file():
        if Path(str(pretrained)).is_dir():
            return None
        try:
            from huggingface_hub import hf_hub_download

            kwargs = {
                k: v for k, v in hub.items() if k in ("revision", "cache_dir", "token", "force_download")
            }
            path = Path(hf_hub_download(str(pretrained), PREPROCESSOR_FILE, **kwargs))
        except Exception:
            return None
    try:
        steps = json.loads(path.read_text()).get("steps", [])
    except (OSError, json.JSONDecodeError):
        return None
    for step in steps:
        if step.get("registry_name") == NORMALIZER:
            config = step.get("config", {})
            return CheckpointMixture(
                sources=list(config.get("sources", [])),
                mixture_id=str(config.get("mixture_id", "")),
                source_features={n: _features(f) for n, f in config.get("source_features", {}).items()},
            )
    return None


def _local_file(pretrained: str | Path, filename: str, **hub: Any) -> Path:
    path = Path(str(pretrained)) / filename
    if path.is_file() or Path(str(pretrained)).is_dir():
        return path
    from huggingface_hub import hf_hub_download

    kwargs = {k: v for k, v in hub.items() if k in ("revision", "cache_dir", "token", "force_download")}
    return Path(hf_hub_download(str(pretrained), filename, **kwargs))


def processor_view(pretrained: str | Path, norm_source: str, **hub: Any) -> tempfile.TemporaryDirectory:
    """A directory holding the checkpoint's two processor files with ``norm_source`` set on
    their multi-source steps (state files referenced by absolute path): what
    ``PolicyProcessorPipeline.from_pretrained`` loads for a policy that chose ``norm_source``."""
    view = tempfile.TemporaryDirectory(prefix="layerroute-norm-source-")
    for filename in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        source = _local_file(pretrained, filename, **hub)
        config = json.loads(source.read_text())
        for step in config.get("steps", []):
            if step.get("registry_name") in (NORMALIZER, UNNORMALIZER):
                step.setdefault("config", {})["norm_source"] = norm_source
            if step.get("state_file"):
                step["state_file"] = str(_local_file(pretrained, step["state_file"], **hub).resolve())
        (Path(view.name) / filename).write_text(json.dumps(config, indent=2))
    return view


def bind_norm_source(policy: Any, pretrained: str | Path, **hub: Any) -> None:
    """``from_pretrained``'s part for multi-source checkpoints: check ``policy.config.norm_source``
    (:func:`choose_norm_source`), compare the env's action size with that source's, and point
    this policy's ``config.pretrained_path`` at a :func:`processor_view` carrying the choice
    (``lerobot-eval`` loads the processors from there without the policy config).

    A name given for a single-dataset checkpoint is an error. Without a name nothing is bound:
    the steps refuse to run (several sources) when first used, so training can still resume.
    """
    norm_source = getattr(policy.config, "norm_source", None)
    found = checkpoint_sources(pretrained, **hub)
    if found is None:
        if norm_source is not None:
            raise NormSourceError(
                f"--policy.norm_source={norm_source}: {pretrained} has no per-source statistics (it was "
                "trained on one dataset, or its policy_preprocessor.json is missing); leave norm_source unset."
            )
        return
    chosen = None
    if norm_source is not None or len(found.sources) == 1:
        chosen = choose_norm_source(found.sources, norm_source)
    if hasattr(policy, "checkpoint_output_features"):  # the env's action size is one source's
        from .action_transforms import model_action_feature  # the source's action as the model predicts it

        policy.checkpoint_output_features = (
            {ACTION: model_action_feature(policy.config, found.action_feature(chosen))}
            if chosen in found.source_features
            else None
        )
    if norm_source is not None:
        view = processor_view(pretrained, norm_source, **hub)
        policy.config.pretrained_path = Path(view.name)
        weakref.finalize(policy, view.cleanup)  # the view lives as long as the policy


def feature_check_features(config: Any, dataset_meta: Any) -> dict[str, PolicyFeature]:
    """The input features an env must match before normalisation: all of them for one dataset;
    for a mixture those every source has with the policy's shape (the rest depend on the
    source and are checked by the multi-source normaliser once the source is known)."""
    if mixture_sources(dataset_meta) is None:
        return dict(config.input_features)
    from lerobot.utils.feature_utils import dataset_to_policy_features

    per_source = [dataset_to_policy_features(f) for f in dataset_meta.source_features.values()]
    return {
        key: ft
        for key, ft in config.input_features.items()
        if all(key in f and tuple(f[key].shape) == tuple(ft.shape) for f in per_source)
    }
