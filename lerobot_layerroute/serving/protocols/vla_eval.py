"""``--protocol vla-eval``: a checkpoint as a model server of allenai's vla-evaluation-harness.

vla-eval (PyPI ``vla-eval``, optional extra ``[vla-eval]``) runs benchmarks (LIBERO,
SimplerEnv, CALVIN, ...) against a model server with episode sharding and batched inference.
Its server side is used as it is: :class:`LayerRouteModelServer` subclasses its
``vla_eval.model_servers.predict.PredictModelServer`` and is run by its
``vla_eval.model_servers.serve.serve_async`` (HELLO / EPISODE_START / OBSERVATION / ACTION /
EPISODE_END msgpack messages; this module adds no framing of its own).

**Observations** (vla-eval's convention, :mod:`vla_eval.types`)::

    {"images": {"<camera>": uint8 (H, W, 3), ...},    # in the benchmark's order
     "task_description": "pick up the red block",
     "state": float (D,)}                              # or "states"; sent when asked for

are mapped onto the checkpoint's LeRobot features (:func:`map_observation`): each checkpoint
camera takes the image of the same name (its full key or its camera name, the part after
``observation.images.``), the remaining cameras take the remaining images in the order sent;
``states`` (else ``state``) becomes ``observation.state``; ``task_description`` (or ``prompt``,
``instruction``, ``task``) the task. Any other checkpoint vector is read under its own key. The
server's ``--camera-map`` / ``--state-key`` come first (those keys are left to ``ServedPolicy``'s
renaming) and with a ``--profile`` what is missing is left for it to build. A mismatch is an
error naming both sides, sent to that session only (vla-eval's ``ERROR`` message; the server
keeps serving). The server's HELLO asks the benchmark for what the checkpoint needs
(``send_state``, ``send_wrist_image``: :meth:`get_observation_params`). ``EPISODE_START``
resets the policy (``ServedPolicy.reset``: a profile's per-episode state).

**Actions**: :meth:`LayerRouteModelServer.predict_batch` runs ``ServedPolicy.infer_many``
once per batch (vla-eval gathers up to ``max_batch_size`` observations across sessions,
``--max-batch-size``) and returns each observation's unnormalised chunk
``{"actions": float32 (chunk_size, action_dim)}``. vla-eval keeps the first ``chunk_size``
rows per session, by default the checkpoint's ``n_action_steps`` (what LeRobot's
``select_action`` executes), answers each observation with one action
``{"actions": float32 (action_dim,)}`` and runs the policy again when they are used up;
``EPISODE_START`` drops what is left. With ``--seed`` every observation gets the noise of a
request of one, so actions do not depend on how sessions were batched.

vla-eval's server would read frames of any size; :func:`bound_frames` gives it the same
``--max-frame-bytes`` limit as every protocol (a larger frame closes its connection, code 1009).
It binds ``--port 0`` to a free port, reported in the ``listening on`` line.
"""

from __future__ import annotations

import collections
import logging
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..policy import MalformedObservationError, ServedPolicy
from .base import ServeOptions

INSTALL_HINT = "pip install 'lerobot_policy_layerroute[vla-eval]'"

try:
    import anyio
    import anyio.to_thread
    from vla_eval import __version__ as VLA_EVAL_VERSION
    from vla_eval.model_servers.predict import PredictModelServer
    from vla_eval.specs import IMAGE_RGB, LANGUAGE, DimSpec
except ModuleNotFoundError as e:  # the optional extra is not installed
    if not (e.name or "").startswith(("vla_eval", "anyio")):
        raise
    raise ImportError(
        f"--protocol vla-eval needs allenai's vla-evaluation-harness (vla-eval==0.8.0): {INSTALL_HINT}"
    ) from e

logger = logging.getLogger(__name__)

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
#: Where vla-eval benchmarks put the proprioceptive state and the instruction, in order of preference.
STATE_KEYS = ("states", "state")
INSTRUCTION_KEYS = ("task_description", "prompt", "instruction", "task")


class ObservationMappingError(MalformedObservationError):
    """A vla-eval observation that does not map onto the checkpoint's features."""


def camera_name(key: str) -> str:
    """``observation.images.wrist`` -> ``wrist``."""
    return key.removeprefix(IMAGE_PREFIX)


def _names(values: Sequence[str] | Mapping[str, Any]) -> str:
    return ", ".join(str(v)[:60] for v in list(values)[:20]) or "none"


def _shape(value: Any) -> tuple[int, ...] | None:
    if isinstance(value, np.ndarray):
        return tuple(value.shape)
    if isinstance(value, list | tuple):
        try:
            return tuple(np.shape(value))
        except ValueError:  # ragged
            return None
    return None


def map_images(images: Mapping[str, Any], camera_keys: Sequence[str], strict: bool = True) -> dict[str, str]:
    """``{checkpoint camera key: vla-eval image name}``: same names first, the rest in order.

    With ``strict=False`` cameras left without an image are left out instead of an error.
    """
    chosen: dict[str, str] = {}
    for key in camera_keys:
        for name in (key, camera_name(key)):
            if name in images and name not in chosen.values():
                chosen[key] = name
                break
    rest_keys = [k for k in camera_keys if k not in chosen]
    rest_names = [n for n in images if n not in chosen.values()]
    if strict and len(rest_names) < len(rest_keys):
        raise ObservationMappingError(
            f"the checkpoint needs {len(camera_keys)} camera(s) ({_names(camera_keys)}) but the vla-eval "
            f"observation has {len(images)} image(s) ({_names(images)}); no image for "
            f"{_names(rest_keys[len(rest_names) :])} (images map by name, e.g. {camera_name(rest_keys[0])!r}, "
            "else in order)"
        )
    chosen.update(zip(rest_keys, rest_names))
    return {key: chosen[key] for key in camera_keys if key in chosen}


def map_observation(
    observation: Any,
    camera_keys: Sequence[str],
    vector_features: Mapping[str, tuple[int, ...]],
    camera_map: Mapping[str, str] | None = None,
    state_key: str | None = None,
    strict: bool = True,
) -> tuple[dict[str, Any], dict[str, str]]:
    """A vla-eval observation as ``ServedPolicy`` input, and where each checkpoint key came from.

    The result keeps every key of ``observation`` and adds the checkpoint's keys. Cameras that
    ``camera_map`` (the server's ``--camera-map``: sender -> checkpoint key) targets, and the
    state when ``state_key`` (``--state-key``) is set, are left to the policy's own renaming.
    Raises :class:`ObservationMappingError` (naming the vla-eval and the checkpoint side) when an
    image, the state or the instruction is missing (unless ``strict=False``: a ``--profile``
    may build them) or the state has the wrong shape; values are checked by ``ServedPolicy.validate``.
    """
    if not isinstance(observation, Mapping):
        raise ObservationMappingError(
            f"a vla-eval observation must be a map (images, task_description, state), got "
            f"{type(observation).__name__}"
        )
    images = observation.get("images")
    if images is None:
        images = {}
    if not isinstance(images, Mapping):
        raise ObservationMappingError(
            f"vla-eval's 'images' must be a map of camera name -> (H, W, 3) uint8 image, got "
            f"{type(images).__name__}"
        )
    camera_map = dict(camera_map or {})
    sources: dict[str, str] = {}
    mapped: dict[str, Any] = dict(observation)
    own_cameras = [k for k in camera_keys if k not in camera_map.values() and k not in observation]
    free_images = {n: v for n, v in images.items() if n not in camera_map}
    for key, name in map_images(free_images, own_cameras, strict).items():
        mapped[key] = images[name]
        sources[key] = f"images[{name!r}]"
    for key, shape in vector_features.items():
        if key == STATE_KEY and state_key:
            continue  # --state-key: the policy renames it
        candidates = (key, *STATE_KEYS) if key == STATE_KEY else (key,)
        source = next((c for c in candidates if observation.get(c) is not None), None)
        if source is None:
            if not strict:
                continue
            raise ObservationMappingError(
                f"the checkpoint needs {key} {tuple(shape)} but the vla-eval observation has no "
                f"{' or '.join(repr(c) for c in candidates)} (got {_names(observation)}); "
                "the benchmark sends the state when asked for it (send_state=True)"
            )
        value = observation[source]
        got = _shape(value)
        if got is not None and got != tuple(shape):
            raise ObservationMappingError(
                f"vla-eval's {source!r} has shape {got} but the checkpoint's {key} needs {tuple(shape)}"
            )
        mapped[key] = value
        sources[key] = repr(source)
    instruction = next((k for k in INSTRUCTION_KEYS if observation.get(k) is not None), None)
    if instruction is None:
        raise ObservationMappingError(
            f"the checkpoint needs an instruction but the vla-eval observation has no "
            f"{' / '.join(INSTRUCTION_KEYS)} (got {_names(observation)})"
        )
    mapped["task"] = observation[instruction]
    sources["task"] = repr(instruction)
    return mapped, sources


def _describe_sources(sources: Mapping[str, str]) -> str:
    return ", ".join(f"{src} -> {key}" for key, src in sources.items())


class LayerRouteModelServer(PredictModelServer):
    """vla-eval's ``PredictModelServer`` over one :class:`~..policy.ServedPolicy`.

    Args:
        policy: the served checkpoint.
        max_batch_size: observations (from concurrent sessions, e.g. shards) per inference.
        chunk_size: actions used per inference (default: the checkpoint's ``n_action_steps``).
        **kwargs: further ``PredictModelServer`` options (``max_wait_time``, ``action_ensemble``).
    """

    def __init__(
        self,
        policy: ServedPolicy,
        *,
        max_batch_size: int = 1,
        chunk_size: int | None = None,
        **kwargs: Any,
    ) -> None:
        if int(max_batch_size) < 1:
            raise ValueError(f"max_batch_size must be at least 1, got {max_batch_size}")
        chunk = policy.n_action_steps if chunk_size is None else int(chunk_size)
        if not 1 <= chunk <= policy.chunk_size:
            raise ValueError(f"chunk_size must lie in [1, {policy.chunk_size}] (the checkpoint's chunk)")
        super().__init__(chunk_size=chunk, max_batch_size=int(max_batch_size), **kwargs)
        self.policy = policy
        self.requests = 0  # observations received
        self.errors = 0  # observations answered with an ERROR
        self.batch_sizes: collections.Counter[int] = collections.Counter()
        #: ``(batch size, infer_ms)`` of the latest inferences (``BatchResult.infer_ms``).
        self.timings: collections.deque[tuple[int, float]] = collections.deque(maxlen=10_000)
        #: session id -> (observation, its validated batch): each observation is validated once,
        #: when it arrives (a session waits for its action, so it has one in flight at most).
        self._validated: dict[str, tuple[Any, dict[str, Any]]] = {}
        self._stats_lock = threading.Lock()
        self._policy_lock = threading.Lock()  # inference and resets, from vla-eval's worker threads
        self._logged_sources = False

    # -- declarations (sent in vla-eval's HELLO) --------------------------------------------
    def get_observation_params(self) -> dict[str, Any]:
        params: dict[str, Any] = {}
        if STATE_KEY in self.policy.vector_features:
            params["send_state"] = True
        if len(self.policy.camera_keys) > 1:
            params["send_wrist_image"] = True
        return params

    def get_action_spec(self) -> dict[str, DimSpec]:
        (action_dim,) = self.policy.action_shape
        return {
            "actions": DimSpec(
                "actions",
                int(action_dim),
                "raw",
                description=f"{self.policy.config.type}'s unnormalised actions (its dataset's convention)",
            )
        }

    def get_observation_spec(self) -> dict[str, DimSpec]:
        spec: dict[str, DimSpec] = {}
        for key, (channels, height, width) in self.policy.image_features.items():
            spec[camera_name(key)] = DimSpec(
                camera_name(key),
                IMAGE_RGB.dims,
                IMAGE_RGB.format,
                description=f"{key} ({height}, {width}, {channels}); by name, else in order",
            )
        spec["language"] = LANGUAGE
        for key, shape in self.policy.vector_features.items():
            name = "state" if key == STATE_KEY else key
            spec[name] = DimSpec(name, int(np.prod(shape)), "raw", description=f"{key} {tuple(shape)}")
        return spec

    # -- inference ---------------------------------------------------------------------------
    def _map(self, observation: Any) -> tuple[dict[str, Any], dict[str, str]]:
        # The server's --camera-map / --state-key / --profile (ServedPolicy's inputs) come first.
        inputs = getattr(self.policy, "inputs", None)
        return map_observation(
            observation,
            self.policy.camera_keys,
            self.policy.vector_features,
            camera_map=getattr(inputs, "camera_map", None),
            state_key=getattr(inputs, "state_key", None),
            strict=getattr(self.policy, "profile", None) is None,
        )

    def map_observation(self, observation: Any) -> dict[str, Any]:
        """The observation as ``ServedPolicy`` input (:func:`map_observation`)."""
        mapped, sources = self._map(observation)
        if not self._logged_sources:
            self._logged_sources = True
            logger.info("vla-eval observation -> checkpoint: %s", _describe_sources(sources))
        return mapped

    async def on_observation(self, obs: dict[str, Any], ctx: Any) -> None:
        """Check the observation first, so a malformed one fails its own session, not a batch."""
        with self._stats_lock:
            self.requests += 1
        try:
            mapped, sources = self._map(obs)
            try:
                validated = self.policy.validate(mapped)
            except ObservationMappingError:
                raise
            except MalformedObservationError as e:
                raise MalformedObservationError(
                    f"{e} (mapped from vla-eval: {_describe_sources(sources)})"
                ) from e
        except MalformedObservationError as e:
            with self._stats_lock:
                self.errors += 1
            logger.info("malformed vla-eval observation (session %s): %s", ctx.session_id[:8], e)
            raise
        with self._stats_lock:
            self._validated[ctx.session_id] = (obs, validated)
        await super().on_observation(obs, ctx)

    async def on_episode_start(self, config: dict[str, Any], ctx: Any) -> None:
        """Reset the policy (its ``--profile`` state, e.g. a sticky gripper), then vla-eval's buffer."""
        await anyio.to_thread.run_sync(self._reset_policy)
        await super().on_episode_start(config, ctx)

    async def on_episode_end(self, result: dict[str, Any], ctx: Any) -> None:
        """Forget the session's last validated observation (it may have been served from the buffer)."""
        with self._stats_lock:
            self._validated.pop(ctx.session_id, None)
        await super().on_episode_end(result, ctx)

    def _reset_policy(self) -> None:
        with self._policy_lock:
            self.policy.reset()

    def predict_batch(self, obs_batch: list[dict[str, Any]], ctx_batch: list[Any]) -> list[dict[str, Any]]:
        """One batched inference: each observation's ``{"actions": (chunk_size, A)}``.

        Observations that :meth:`on_observation` validated are not validated again.
        """
        start = time.monotonic()
        batches = [self._validated_batch(obs, ctx) for obs, ctx in zip(obs_batch, ctx_batch, strict=True)]
        with self._policy_lock:
            result = self.policy.infer_validated(batches, start)
        with self._stats_lock:
            self.batch_sizes[len(obs_batch)] += 1
            self.timings.append((len(obs_batch), result.infer_ms))
        logger.debug("batch of %d in %.1f ms", len(obs_batch), result.infer_ms)
        return [{"actions": actions} for actions in result.actions]

    def _validated_batch(self, obs: dict[str, Any], ctx: Any) -> dict[str, Any]:
        session = getattr(ctx, "session_id", None)
        with self._stats_lock:
            stored = self._validated.pop(session, None) if session is not None else None
        if stored is not None and stored[0] is obs:
            return stored[1]
        return self.policy.validate(self.map_observation(obs))

    def summary(self) -> str:
        batches = ", ".join(f"{n} of {size}" for size, n in sorted(self.batch_sizes.items())) or "none"
        return f"{self.requests} requests ({self.errors} errors), inference batches: {batches}"


def bound_frames(max_frame_bytes: int) -> None:
    """Make vla-eval's WebSocket server refuse frames over ``max_frame_bytes`` (code 1009).

    vla-eval 0.8.0's ``serve_async`` opens ``websockets``' server with ``max_size=None`` and
    offers no option; its module-level ``ws_serve`` is wrapped to pass our limit instead.
    """
    from vla_eval.model_servers import serve as serve_module

    original = getattr(serve_module.ws_serve, "__wrapped__", serve_module.ws_serve)

    def ws_serve(*args: Any, **kwargs: Any) -> Any:
        kwargs["max_size"] = max_frame_bytes
        return original(*args, **kwargs)

    ws_serve.__wrapped__ = original
    serve_module.ws_serve = ws_serve


async def _serve(
    model_server: LayerRouteModelServer, host: str, port: int, on_ready: Any, stop_on_signals: bool
) -> None:
    from vla_eval.model_servers.serve import serve_async

    async with anyio.create_task_group() as tg:
        bound = await tg.start(serve_async, model_server, host, port)
        on_ready(bound)
        if stop_on_signals:
            with anyio.open_signal_receiver(signal.SIGINT, signal.SIGTERM) as signals:
                async for _ in signals:
                    break
            tg.cancel_scope.cancel()


class VlaEvalService:
    """``--protocol vla-eval``: ``policy`` as a vla-eval model server on ``ws://host:port``.

    Reads ``max_batch_size`` (default 1), ``max_frame_bytes`` (default: the policy's) and
    ``warmup`` (inferences before binding: vla-eval expects a server to be warm once it listens).
    A bad option raises ``ValueError`` here, before anything is served.
    """

    def __init__(self, policy: ServedPolicy, options: ServeOptions) -> None:
        self.policy = policy
        self.options = options
        self.max_batch_size = 1 if options.max_batch_size is None else int(options.max_batch_size)
        self.model_server = LayerRouteModelServer(policy, max_batch_size=self.max_batch_size)
        self.max_frame_bytes = int(options.max_frame_bytes or policy.max_frame_bytes())

    def run(self) -> int:
        """Serve until SIGINT / SIGTERM; 2 when the address cannot be bound."""
        policy, model_server, max_batch_size = self.policy, self.model_server, self.max_batch_size
        host, port, max_frame_bytes = self.options.host, int(self.options.port), self.max_frame_bytes
        bound_frames(max_frame_bytes)
        if self.options.warmup > 0 and hasattr(policy, "warm_up"):
            logger.info("warmed up in %.0f ms", policy.warm_up(self.options.warmup))

        def ready(bound: int) -> None:
            print(f"[serve] {policy.config.type} from {policy.checkpoint} (vla-eval protocol)", flush=True)
            print(
                f"[serve] vla-eval {VLA_EVAL_VERSION}: {model_server.chunk_size} of {policy.chunk_size} "
                f"actions per inference, batches up to {max_batch_size}",
                flush=True,
            )
            print(f"[serve] frames up to {max_frame_bytes} bytes", flush=True)
            print(f"[serve] listening on ws://{host}:{bound}", flush=True)

        failed: BaseException | None = None
        start = time.monotonic()
        on_main_thread = threading.current_thread() is threading.main_thread()
        try:
            try:
                anyio.run(_serve, model_server, host, port, ready, on_main_thread)
            except* OSError as group:  # the address is taken or cannot be bound
                failed = group
                while isinstance(failed, BaseExceptionGroup):  # task groups nest their errors
                    failed = failed.exceptions[0]
        except KeyboardInterrupt:
            pass
        if failed is not None:
            print(f"lerobot-layerroute-serve: cannot listen on {host}:{port}: {failed}", file=sys.stderr)
            return 2
        print(
            f"[serve] stopped after {time.monotonic() - start:.0f} s: {model_server.summary()}",
            flush=True,
        )
        return 0


def make_service(policy: ServedPolicy, options: ServeOptions) -> VlaEvalService:
    """allenai's vla-evaluation-harness (its own ``PredictModelServer``; extra ``[vla-eval]``)."""
    return VlaEvalService(policy, options)


def serve_vla_eval(policy: ServedPolicy, args: Any) -> int:
    """Serve ``policy`` to vla-eval with the command's ``args`` (host, port, max_batch_size,
    max_frame_bytes, warmup where it has them) until SIGINT / SIGTERM."""
    options = ServeOptions(
        host=args.host,
        port=int(args.port),
        warmup=int(getattr(args, "warmup", 0) or 0),
        max_frame_bytes=getattr(args, "max_frame_bytes", None),
        max_batch_size=getattr(args, "max_batch_size", None),
    )
    try:
        service = make_service(policy, options)
    except ValueError as e:
        print(f"lerobot-layerroute-serve: {e}", file=sys.stderr)
        return 2
    return service.run()
