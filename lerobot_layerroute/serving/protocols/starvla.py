"""StarVLA's policy-server messages (``deployment/model_server/tools/websocket_policy_client.py``).

StarVLA's evaluators (SimplerEnv, RoboCasa-GR1, LIBERO, ...) talk to a policy server through an
openpi-derived client: msgpack-numpy binary frames, one metadata frame on connection, then one
request frame answered by one reply frame. Serve them **without** ``--profile``: StarVLA's
clients expect the model's own actions, un-normalised, and convert them themselves (Euler to
axis-angle, gripper binarising / sticking, ensembling; ``ModelClient.step``).

1. **Metadata** (on connection): the openpi metadata of :mod:`..server` plus the keys StarVLA's
   clients read::

       {"env": "starvla_policy_server", "protocol": "starvla-msgpack-numpy",
        "action_chunk_size": C, "training_obs_image_size": [H, W],   # the first camera's
        "camera_keys": ["observation.images.<cam>", ...],           # order of ``image`` lists
        "available_unnorm_keys": ["oxe_bridge", "oxe_rt1"],         # statistics groups ([]: one dataset)
        "default_unnorm_key": "oxe_bridge" | None,                  # --norm-source / the only group
        "state_dim": D | None, "encoded_state_dim": 58 | None, ...}

2. **Inference**::

       {"type": "infer", "request_id": <str | int>, "unnorm_key": "oxe_bridge",
        "examples": [{"image": [uint8 (H, W, 3), ...], "lang": str, "state": float (D,)}, ...]}

   (``type`` defaults to ``"infer"``, ``"predict_action"`` is the same; ``request_id`` defaults
   to ``"default"``; the request may nest its fields under ``"payload"``.) The ``image`` list of
   each example maps in order onto the checkpoint's cameras, ``lang`` onto ``task`` and
   ``state`` onto ``observation.state`` (a leading history axis of one is dropped; a checkpoint
   that encodes its state, e.g. RoboCasa-GR1's sines and cosines, also takes it encoded at
   ``encoded_state_dim``, as StarVLA's ``PolicyWarper`` sends it). A checkpoint trained without
   state takes examples without one (StarVLA's SimplerEnv client sends none).

   ``unnorm_key`` picks the statistics group that un-normalises the actions (and normalises
   the state), per request; an example may carry its own ``unnorm_key``. Without one: the
   session's (``{"type": "init", "unnorm_key": K}`` on this connection), else the server's
   ``--norm-source``, else the only group; an unknown key is an error naming the choices. A
   single-dataset checkpoint has one set of statistics and ignores the key. StarVLA's other
   framework arguments (``do_sample``, ``use_ddim``, ``num_ddim_steps``, ``cfg_scale``) are
   accepted and ignored. The reply::

       {"status": "ok", "ok": True, "type": "inference_result", "request_id": <same>,
        "data": {"actions": float32 (B, C, A),              # unnormalised
                 "normalized_actions": float32 (B, C, A)},
        "server_timing": {"infer_ms", "model_ms", "request_ms": float}}

3. **Ping** ``{"type": "ping"}`` is answered ``{"status": "ok", "ok": True, "type": "ping",
   "request_id": ..., "data": {"pong": True}}`` (StarVLA's server answers with type ``ping``);
   ``{"type": "reset"}`` resets the policy (``type: "reset"``).

4. **Errors** come back in the same envelope, never as a text frame and never closing the
   connection::

       {"status": "error", "ok": False, "type": "inference_result" | "unknown", "request_id": ...,
        "error": {"message": "...", "type": "MalformedObservationError"}}

   StarVLA's clients read ``data`` without looking at ``status`` (a ``KeyError: 'data'`` on
   their side), so the server also logs every error reply, one line each with its request id.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ...policies.normalization import NormSourceError
from .. import msgpack_numpy
from ..inputs import describe
from ..policy import MalformedObservationError, ServedPolicy
from . import openpi
from .base import Protocol, ServeOptions

logger = logging.getLogger(__name__)

STATE_KEY = "observation.state"
#: The request (or example) key naming its statistics group, as StarVLA's clients send it.
UNNORM_KEY = "unnorm_key"
#: Arguments StarVLA's evaluators pass to their framework's ``predict_action``; ignored here.
FRAMEWORK_ARGUMENTS = ("do_sample", "use_ddim", "num_ddim_steps", "cfg_scale")
_INFER_TYPES = ("infer", "predict_action")
#: Examples one request may carry unless ``--max-batch-size`` says otherwise.
MAX_EXAMPLES = 16


def camera_order(camera_map: Mapping[str, str]) -> list[str] | None:
    """The checkpoint camera of each ``image`` list position from ``--camera-map 0=KEY,1=KEY``.

    None when the map names no positions (then images fill the cameras in order).
    """
    positions = {k: v for k, v in camera_map.items() if k.isdigit()}
    if not positions:
        return None
    if sorted(int(k) for k in positions) != list(range(len(positions))):
        raise ValueError(
            f"--camera-map positions for StarVLA image lists must be 0..{len(positions) - 1}, got "
            f"{', '.join(sorted(positions, key=int))}"
        )
    return [positions[str(i)] for i in range(len(positions))]


class StarVLAProtocol(Protocol):
    """StarVLA's request/reply envelopes over a served policy (module docstring: the schema).

    Args:
        camera_keys: the checkpoint camera each position of an ``image`` list fills (default:
            the checkpoint's cameras in configuration order; ``--camera-map 0=KEY,1=KEY``).
        max_examples: the most ``examples`` one request may carry (``--max-batch-size``).
    """

    name = "starvla"

    def __init__(
        self, policy, camera_keys: Sequence[str] | None = None, max_examples: int = MAX_EXAMPLES
    ) -> None:
        super().__init__(policy)
        if max_examples < 1:
            raise ValueError(f"max_examples must be >= 1, got {max_examples}")
        self.max_examples = max_examples
        self._explicit_cameras = camera_keys is not None
        self.camera_keys = list(policy.camera_keys if camera_keys is None else camera_keys)
        unknown = [k for k in self.camera_keys if k not in policy.image_features]
        if unknown:
            raise ValueError(
                f"camera keys {', '.join(unknown)} are not cameras of the checkpoint "
                f"({', '.join(policy.image_features) or 'none'})"
            )

    @property
    def examples_per_frame(self) -> int:
        return self.max_examples

    # -- frames ----------------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        policy = self.policy
        first = policy.image_features[self.camera_keys[0]] if self.camera_keys else None
        return {
            **openpi.metadata(policy),
            "env": "starvla_policy_server",
            "protocol": "starvla-msgpack-numpy",
            "action_chunk_size": policy.chunk_size,
            "training_obs_image_size": None if first is None else [int(first[1]), int(first[2])],
            "camera_keys": list(self.camera_keys),
            "state_dim": int(np.prod(policy.vector_features[STATE_KEY]))
            if STATE_KEY in policy.vector_features
            else None,
            "encoded_state_dim": policy.encoded_state_dim,
            "available_unnorm_keys": list(policy.norm_sources),
            "default_unnorm_key": policy.norm_source,
            "eval_image_contract": (
                "Each example's `image` list fills the cameras in `camera_keys`, in that order; "
                "actions come back unnormalised by the checkpoint's postprocessor."
            ),
        }

    def greeting(self) -> bytes:
        return msgpack_numpy.packb(self.metadata)

    def handle(self, message: bytes | str, session: dict[str, Any] | None = None) -> bytes:
        """One reply envelope; ``session`` is this connection's state (its ``unnorm_key``)."""
        session = {} if session is None else session
        start = time.monotonic()
        request_id: Any = None
        reply_type = "inference_result"
        try:
            request = self.decode(message)
            if not isinstance(request, Mapping):
                raise MalformedObservationError(
                    f"a request must be a map with 'type' and 'examples', got {describe(request)}"
                )
            request_id = request.get("request_id", "default")
            if not isinstance(request_id, str | int) or isinstance(request_id, bool):
                request_id = None
                raise MalformedObservationError("request_id must be a string or an integer")
            kind = request.get("type", "infer")
            if kind == "ping":
                return self._ok("ping", request_id, {"pong": True})
            if kind == "reset":
                self.policy.reset()
                return self._ok("reset", request_id, {"reset": True})
            if kind == "init":  # the session's statistics group (checked now)
                payload = request.get("payload", request)
                key = self._key(payload, "init") if isinstance(payload, Mapping) else None
                group = self.policy.resolve_norm_source(key)
                session[UNNORM_KEY] = key
                return self._ok("init", request_id, {UNNORM_KEY: group})
            if kind not in _INFER_TYPES:
                reply_type = "unknown"
                raise MalformedObservationError(
                    f"unsupported message type {str(kind)[:60]!r}; use infer, ping or reset"
                )
            payload = request.get("payload", request)
            if not isinstance(payload, Mapping):
                raise MalformedObservationError(f"payload must be a map, got {describe(payload)}")
            observations, groups = self.observations(payload.get("examples"), payload, session)
            result = self.policy.infer_many(observations, groups)
            envelope = self._envelope(
                "inference_result",
                request_id,
                data={"actions": result.actions, "normalized_actions": result.normalized_actions},
            )
            envelope["server_timing"] = {
                "infer_ms": result.infer_ms,
                "model_ms": result.model_ms,
                "request_ms": (time.monotonic() - start) * 1000.0,
            }
            return msgpack_numpy.packb(envelope)
        except (MalformedObservationError, NormSourceError) as e:
            return self._error(reply_type, request_id, e)
        except Exception as e:  # an inference failure: report it, keep serving
            logger.error("inference failed (request_id=%r)", request_id, exc_info=True)  # a server fault
            return self._error(reply_type, request_id, e)

    # -- translation -----------------------------------------------------------------------
    @staticmethod
    def _key(mapping: Mapping[str, Any], where: str) -> str | None:
        key = mapping.get(UNNORM_KEY)
        if key is not None and not isinstance(key, str):
            raise MalformedObservationError(f"{where}.{UNNORM_KEY} must be a string, got {describe(key)}")
        return key

    def observations(
        self,
        examples: Any,
        request: Mapping[str, Any] | None = None,
        session: Mapping[str, Any] | None = None,
    ) -> tuple[list[dict[str, Any]], list[str | None]]:
        """LeRobot-named observations from StarVLA ``examples`` and each one's statistics group
        (the example's ``unnorm_key``, the request's, the session's, the server's default), or
        :class:`MalformedObservationError` / :class:`NormSourceError`."""
        request_key = self._key(request or {}, "request")
        session_key = (session or {}).get(UNNORM_KEY)
        if not isinstance(examples, list) or not examples:
            raise MalformedObservationError(
                f"'examples' must be a non-empty list of {{'image', 'lang', 'state'}} maps, "
                f"got {describe(examples)}"
            )
        if len(examples) > self.max_examples:
            raise MalformedObservationError(
                f"'examples' holds {len(examples)} examples, more than this server's {self.max_examples} "
                "(--max-batch-size)"
            )
        observations, groups = [], []
        for i, example in enumerate(examples):
            if not isinstance(example, Mapping):
                raise MalformedObservationError(f"examples[{i}] must be a map, got {describe(example)}")
            group = self.policy.resolve_norm_source(
                self._key(example, f"examples[{i}]"), request_key, session_key
            )
            observations.append(self.observation(i, example, group))
            groups.append(group)
        return observations, groups

    def observation(self, index: int, example: Any, norm_source: str | None = None) -> dict[str, Any]:
        """One example as a LeRobot-named observation of statistics group ``norm_source``."""
        where = f"examples[{index}]"
        if not isinstance(example, Mapping):
            raise MalformedObservationError(f"{where} must be a map, got {describe(example)}")
        features = self.policy.features(norm_source if norm_source is not None else self.policy.norm_source)
        cameras = self.camera_keys if self._explicit_cameras else list(features.images)
        images = example.get("image")
        if isinstance(images, np.ndarray) and images.ndim == 3:  # one view, not in a list
            images = [images]
        elif isinstance(images, np.ndarray) and images.ndim == 4:  # views stacked on axis 0
            images = list(images)
        expected = ", ".join(cameras) or "none"
        if not isinstance(images, list | tuple):
            raise MalformedObservationError(
                f"{where}.image must be a list of (H, W, 3) uint8 images for the cameras "
                f"[{expected}], got {describe(images)}"
            )
        if len(images) != len(cameras):
            raise MalformedObservationError(
                f"{where}.image has {len(images)} image(s); the checkpoint expects "
                f"{len(cameras)}, in order: [{expected}]"
            )
        lang = example.get("lang")
        if not isinstance(lang, str):
            raise MalformedObservationError(
                f"{where}.lang must be the instruction string, got {describe(lang)}"
            )
        observation: dict[str, Any] = dict(zip(cameras, images, strict=True))
        observation["task"] = lang
        for key in features.vectors:
            if key == STATE_KEY:
                observation[key] = self._state(where, example, features.vectors[key])
            elif key in example:  # any other vector feature travels under its LeRobot name
                observation[key] = example[key]
        if "state" in example and STATE_KEY not in features.vectors:
            raise MalformedObservationError(
                f"{where}.state was sent but this checkpoint takes no state (it was trained without one)"
            )
        return observation

    def _state(self, where: str, example: Mapping[str, Any], shape: tuple[int, ...]) -> Any:
        if "state" not in example:
            encoded = self.policy.encoded_state_dim
            raise MalformedObservationError(
                f"{where} has no 'state'; this checkpoint was trained with a state input and needs "
                f"{STATE_KEY} of shape {shape}"
                + (f" (or {encoded} encoded values)" if encoded else "")
                + "; a client that sends no state (StarVLA's SimplerEnv ModelClient) needs a checkpoint "
                "trained without state"
            )
        state = example["state"]
        if isinstance(state, list):
            try:
                state = np.asarray(state)
            except (ValueError, TypeError) as e:
                raise MalformedObservationError(f"{where}.state is not a numeric array ({e})") from None
        history_of_one = isinstance(state, np.ndarray) and state.ndim == 2 and state.shape[0] == 1
        if history_of_one:  # RoboCasa's PolicyWarper sends (1, D)
            state = state[0]
        return state

    # -- envelopes -------------------------------------------------------------------------
    @staticmethod
    def _envelope(kind: str, request_id: Any, **fields: Any) -> dict[str, Any]:
        return {"status": "ok", "ok": True, "type": kind, "request_id": request_id, **fields}

    def _ok(self, kind: str, request_id: Any, data: dict[str, Any]) -> bytes:
        return msgpack_numpy.packb(self._envelope(kind, request_id, data=data))

    def _error(self, kind: str, request_id: Any, error: Exception) -> bytes:
        """The error envelope, counted and logged in one line (StarVLA's clients do not show it)."""
        self.errors += 1
        message = " ".join(str(error).split())
        logger.warning("error reply (request_id=%r): %s: %s", request_id, type(error).__name__, message)
        return msgpack_numpy.packb(
            {
                "status": "error",
                "ok": False,
                "type": kind,
                "request_id": request_id,
                "error": {"message": str(error), "type": type(error).__name__},
            }
        )


def make(policy: ServedPolicy, options: ServeOptions) -> StarVLAProtocol:
    """StarVLA's policy-server messages (SimplerEnv, RoboCasa-GR1).

    ``--max-batch-size`` examples per request (default :data:`MAX_EXAMPLES`); ``--camera-map
    0=KEY,1=KEY`` orders ``image`` lists; warns about a ``--profile`` (StarVLA's clients convert
    the raw actions themselves).
    """
    if policy.profile is not None:
        logger.warning(
            "--profile %s converts actions on the server; StarVLA's own evaluator clients convert the raw "
            "actions again (Euler -> axis-angle, gripper): serve them without --profile",
            policy.profile.name,
        )
    max_examples = MAX_EXAMPLES if options.max_batch_size is None else options.max_batch_size
    return StarVLAProtocol(
        policy, camera_keys=camera_order(policy.inputs.camera_map), max_examples=max_examples
    )
