"""StarVLA's policy-server messages (``deployment/model_server/tools/websocket_policy_client.py``).

StarVLA's evaluators (SimplerEnv, RoboCasa-GR1, LIBERO, ...) talk to a policy server through an
openpi-derived client: msgpack-numpy binary frames, one metadata frame on connection, then one
request frame answered by one reply frame.

1. **Metadata** (on connection): the openpi metadata of :mod:`..server` plus the keys StarVLA's
   clients read::

       {"env": "starvla_policy_server", "protocol": "starvla-msgpack-numpy",
        "action_chunk_size": C, "training_obs_image_size": [H, W],   # the first camera's
        "camera_keys": ["observation.images.<cam>", ...],           # order of ``image`` lists
        "available_unnorm_keys": [], "default_unnorm_key": None, ...}

2. **Inference**::

       {"type": "infer", "request_id": <str | int>,
        "examples": [{"image": [uint8 (H, W, 3), ...], "lang": str, "state": float (D,)}, ...]}

   (``type`` defaults to ``"infer"``, ``"predict_action"`` is the same; ``request_id`` defaults
   to ``"default"``; the request may nest its fields under ``"payload"``.) The ``image`` list of
   each example maps in order onto the checkpoint's cameras, ``lang`` onto ``task`` and
   ``state`` onto ``observation.state`` (a leading history axis of one is dropped). StarVLA's
   framework arguments (``unnorm_key``, ``do_sample``, ``use_ddim``, ``num_ddim_steps``,
   ``cfg_scale``) are accepted and ignored: the checkpoint's postprocessor unnormalises.
   The reply::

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
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .. import msgpack_numpy
from ..inputs import describe
from ..policy import MalformedObservationError
from . import Protocol

logger = logging.getLogger(__name__)

STATE_KEY = "observation.state"
#: Arguments StarVLA's evaluators pass to their framework's ``predict_action``; ignored here.
FRAMEWORK_ARGUMENTS = ("unnorm_key", "do_sample", "use_ddim", "num_ddim_steps", "cfg_scale")
_INFER_TYPES = ("infer", "predict_action")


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

    def __init__(self, policy, camera_keys: Sequence[str] | None = None, max_examples: int = 16) -> None:
        super().__init__(policy)
        if max_examples < 1:
            raise ValueError(f"max_examples must be >= 1, got {max_examples}")
        self.max_examples = max_examples
        self.camera_keys = list(policy.camera_keys if camera_keys is None else camera_keys)
        unknown = [k for k in self.camera_keys if k not in policy.image_features]
        if unknown:
            raise ValueError(
                f"camera keys {', '.join(unknown)} are not cameras of the checkpoint "
                f"({', '.join(policy.image_features) or 'none'})"
            )

    # -- frames ----------------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        policy = self.policy
        first = policy.image_features[self.camera_keys[0]] if self.camera_keys else None
        return {
            **policy.metadata,
            "env": "starvla_policy_server",
            "protocol": "starvla-msgpack-numpy",
            "action_chunk_size": policy.chunk_size,
            "training_obs_image_size": None if first is None else [int(first[1]), int(first[2])],
            "camera_keys": list(self.camera_keys),
            "state_dim": int(np.prod(policy.vector_features[STATE_KEY]))
            if STATE_KEY in policy.vector_features
            else None,
            "available_unnorm_keys": [],
            "default_unnorm_key": None,
            "eval_image_contract": (
                "Each example's `image` list fills the cameras in `camera_keys`, in that order; "
                "actions come back unnormalised by the checkpoint's postprocessor."
            ),
        }

    def greeting(self) -> bytes:
        return msgpack_numpy.packb(self.metadata)

    def handle(self, message: bytes | str) -> bytes:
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
            if kind not in _INFER_TYPES:
                reply_type = "unknown"
                raise MalformedObservationError(
                    f"unsupported message type {str(kind)[:60]!r}; use infer, ping or reset"
                )
            payload = request.get("payload", request)
            if not isinstance(payload, Mapping):
                raise MalformedObservationError(f"payload must be a map, got {describe(payload)}")
            result = self.policy.infer_many(self.observations(payload.get("examples")))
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
        except MalformedObservationError as e:
            self.errors += 1
            logger.info("malformed request: %s", e)
            return self._error(reply_type, request_id, e)
        except Exception as e:  # an inference failure: report it, keep serving
            self.errors += 1
            logger.exception("inference failed (request_id=%r)", request_id)
            return self._error(reply_type, request_id, e)

    # -- translation -----------------------------------------------------------------------
    def observations(self, examples: Any) -> list[dict[str, Any]]:
        """LeRobot-named observations from StarVLA ``examples`` (or :class:`MalformedObservationError`)."""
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
        return [self.observation(i, example) for i, example in enumerate(examples)]

    def observation(self, index: int, example: Any) -> dict[str, Any]:
        where = f"examples[{index}]"
        if not isinstance(example, Mapping):
            raise MalformedObservationError(f"{where} must be a map, got {describe(example)}")
        images = example.get("image")
        if isinstance(images, np.ndarray) and images.ndim == 3:  # one view, not in a list
            images = [images]
        elif isinstance(images, np.ndarray) and images.ndim == 4:  # views stacked on axis 0
            images = list(images)
        expected = ", ".join(self.camera_keys) or "none"
        if not isinstance(images, list | tuple):
            raise MalformedObservationError(
                f"{where}.image must be a list of (H, W, 3) uint8 images for the cameras "
                f"[{expected}], got {describe(images)}"
            )
        if len(images) != len(self.camera_keys):
            raise MalformedObservationError(
                f"{where}.image has {len(images)} image(s); the checkpoint expects "
                f"{len(self.camera_keys)}, in order: [{expected}]"
            )
        lang = example.get("lang")
        if not isinstance(lang, str):
            raise MalformedObservationError(
                f"{where}.lang must be the instruction string, got {describe(lang)}"
            )
        observation: dict[str, Any] = dict(zip(self.camera_keys, images, strict=True))
        observation["task"] = lang
        for key in self.policy.vector_features:
            if key == STATE_KEY:
                observation[key] = self._state(where, example)
            elif key in example:  # any other vector feature travels under its LeRobot name
                observation[key] = example[key]
        if "state" in example and STATE_KEY not in self.policy.vector_features:
            raise MalformedObservationError(f"{where}.state was sent but this checkpoint takes no state")
        return observation

    def _state(self, where: str, example: Mapping[str, Any]) -> Any:
        shape = self.policy.vector_features[STATE_KEY]
        if "state" not in example:
            raise MalformedObservationError(
                f"{where} has no 'state'; this checkpoint needs state of shape {shape} ({STATE_KEY})"
            )
        state = example["state"]
        if isinstance(state, list):
            try:
                state = np.asarray(state)
            except (ValueError, TypeError) as e:
                raise MalformedObservationError(f"{where}.state is not a numeric array ({e})") from None
        if isinstance(state, np.ndarray) and state.shape == (1, *shape):  # RoboCasa's history of one
            state = state[0]
        return state

    # -- envelopes -------------------------------------------------------------------------
    @staticmethod
    def _envelope(kind: str, request_id: Any, **fields: Any) -> dict[str, Any]:
        return {"status": "ok", "ok": True, "type": kind, "request_id": request_id, **fields}

    def _ok(self, kind: str, request_id: Any, data: dict[str, Any]) -> bytes:
        return msgpack_numpy.packb(self._envelope(kind, request_id, data=data))

    @staticmethod
    def _error(kind: str, request_id: Any, error: Exception) -> bytes:
        return msgpack_numpy.packb(
            {
                "status": "error",
                "ok": False,
                "type": kind,
                "request_id": request_id,
                "error": {"message": str(error), "type": type(error).__name__},
            }
        )
