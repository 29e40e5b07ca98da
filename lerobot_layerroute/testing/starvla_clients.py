"""StarVLA's evaluator clients, written from StarVLA's code (github.com/starVLA/starVLA, HEAD 0ed0aad).

* :class:`WebsocketClientPolicy`: ``deployment/model_server/tools/websocket_policy_client.py``
  (connect, retrying only on ``ConnectionRefusedError`` every 2 s; read one metadata frame;
  ``predict_action`` sends one msgpack frame and unpacks the reply, a text frame is an error);
* :class:`ModelClient`: ``examples/simBenchmarks/SimplerEnv/eval_files/model2simpler_interface.py``
  (``widowx_bridge`` -> ``unnorm_key`` ``oxe_bridge``, ``google_robot`` -> ``oxe_rt1``; one
  224x224 image and the instruction, no state; reads ``response["data"]["actions"][0]``, then
  ``AdaptiveEnsembler`` (``adaptive_ensemble.py``), Euler -> axis-angle and the gripper);
* :class:`PolicyWarper`: ``examples/simBenchmarks/Robocasa_tabletop/eval_files/model2robocasa_interface.py``
  (sine/cosine of left_arm, right_arm, left_hand, right_hand, waist computed client-side, a
  ``(1, 58)`` state and a list of images per example, ``data.actions`` sliced 7/7/6/6/3).

The transport is the only thing a test swaps: the websocket client for the server, or an
in-process function for the reference answers, so both go through the same client code.
The rotation conversion is ``transforms3d.euler.euler2axangle``, as StarVLA's client imports it.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections import deque
from collections.abc import Callable

import cv2 as cv
import numpy as np
from transforms3d.euler import euler2axangle

from lerobot_layerroute.serving import msgpack_numpy


class WebsocketClientPolicy:
    def __init__(self, host: str = "127.0.0.1", port: int = 10093, timeout: float = 300) -> None:
        self._uri = f"ws://{host}:{port}"
        self._packer = msgpack_numpy.Packer()
        self.refused = 0  # connection attempts refused while waiting
        self._ws, self._server_metadata = self._wait_for_server(timeout)

    def get_server_metadata(self) -> dict:
        return self._server_metadata

    def _wait_for_server(self, timeout: float):
        import websockets.sync.client

        start_time = time.time()
        for k in ("HTTP_PROXY", "http_proxy", "HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy"):
            os.environ.pop(k, None)
        while True:
            if time.time() - start_time > timeout:
                raise TimeoutError(f"Failed to connect to server within {timeout} seconds")
            try:
                conn = websockets.sync.client.connect(
                    self._uri,
                    compression=None,
                    max_size=None,
                    open_timeout=150,
                    ping_interval=None,
                    ping_timeout=60,
                )
                metadata = msgpack_numpy.unpackb(conn.recv())
                return conn, metadata
            except ConnectionRefusedError:
                self.refused += 1
                time.sleep(2)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._ws.close()

    def predict_action(self, query_info: dict) -> dict:
        self._ws.send(self._packer.pack(query_info))
        response = self._ws.recv()
        if isinstance(response, str):
            raise RuntimeError(f"Error in inference server:\n{response}")
        return msgpack_numpy.unpackb(response)


class AdaptiveEnsembler:
    def __init__(self, pred_action_horizon: int, adaptive_ensemble_alpha: float = 0.0) -> None:
        self.action_history: deque = deque(maxlen=pred_action_horizon)
        self.adaptive_ensemble_alpha = adaptive_ensemble_alpha

    def reset(self) -> None:
        self.action_history.clear()

    def ensemble_action(self, cur_action: np.ndarray) -> np.ndarray:
        self.action_history.append(cur_action)
        num_actions = len(self.action_history)
        if cur_action.ndim == 1:
            curr_act_preds = np.stack(self.action_history)
        else:
            curr_act_preds = np.stack(
                [p[i] for (i, p) in zip(range(num_actions - 1, -1, -1), self.action_history, strict=False)]
            )
        ref = curr_act_preds[num_actions - 1, :]
        dot_product = np.sum(curr_act_preds * ref, axis=1)
        norm_previous_pred = np.linalg.norm(curr_act_preds, axis=1)
        cos_similarity = dot_product / (norm_previous_pred * np.linalg.norm(ref) + 1e-7)
        weights = np.exp(self.adaptive_ensemble_alpha * cos_similarity)
        weights = weights / weights.sum()
        return np.sum(weights[:, None] * curr_act_preds, axis=0)


Transport = Callable[[dict], dict]


class ModelClient:
    """SimplerEnv's ``ModelClient`` (its ``__init__``, ``reset`` and ``step``) over ``transport``."""

    def __init__(
        self, transport: Transport, policy_setup: str = "widowx_bridge", image_size=(224, 224)
    ) -> None:
        self.predict_action = transport
        if policy_setup == "widowx_bridge":
            self.unnorm_key, self.action_ensemble_horizon, self.sticky_gripper_num_repeat = "oxe_bridge", 7, 1
        elif policy_setup == "google_robot":
            self.unnorm_key, self.action_ensemble_horizon, self.sticky_gripper_num_repeat = "oxe_rt1", 2, 10
        else:
            raise NotImplementedError(policy_setup)
        self.policy_setup = policy_setup
        self.image_size = list(image_size)
        self.action_scale = 1.0
        self.action_ensembler = AdaptiveEnsembler(self.action_ensemble_horizon, 0.1)
        self.task_description = None
        self.reset(None)

    def reset(self, task_description) -> None:
        self.task_description = task_description
        self.action_ensembler.reset()
        self.sticky_action_is_on = False
        self.gripper_action_repeat = 0
        self.sticky_gripper_action = 0.0
        self.previous_gripper_action = None

    def step(self, image: np.ndarray, task_description: str | None = None) -> tuple[dict, dict]:
        if task_description is not None and task_description != self.task_description:
            self.reset(task_description)
        assert image.dtype == np.uint8
        image = cv.resize(image, tuple(self.image_size), interpolation=cv.INTER_AREA)
        vla_input = {
            "examples": [{"image": [image], "lang": self.task_description}],
            "do_sample": False,
            "use_ddim": True,
            "num_ddim_steps": 10,
            "unnorm_key": self.unnorm_key,
        }
        response = self.predict_action(vla_input)
        raw_actions = np.array(response["data"]["actions"][0])  # (T, D)
        raw_actions = self.action_ensembler.ensemble_action(raw_actions)[None]
        raw_action = {
            "world_vector": np.array(raw_actions[0, :3]),
            "rotation_delta": np.array(raw_actions[0, 3:6]),
            "open_gripper": np.array(raw_actions[0, 6:7]),
        }
        action = {"world_vector": raw_action["world_vector"] * self.action_scale}
        roll, pitch, yaw = np.asarray(raw_action["rotation_delta"], dtype=np.float64)
        axes, angles = euler2axangle(roll, pitch, yaw)
        action["rot_axangle"] = axes * angles * self.action_scale
        if self.policy_setup == "google_robot":
            current_gripper_action = raw_action["open_gripper"]
            if self.previous_gripper_action is None:
                relative_gripper_action = np.array([0])
                self.previous_gripper_action = current_gripper_action
            else:
                relative_gripper_action = self.previous_gripper_action - current_gripper_action
            if np.abs(relative_gripper_action) > 0.5 and (not self.sticky_action_is_on):
                self.sticky_action_is_on = True
                self.sticky_gripper_action = relative_gripper_action
                self.previous_gripper_action = current_gripper_action
            if self.sticky_action_is_on:
                self.gripper_action_repeat += 1
                relative_gripper_action = self.sticky_gripper_action
            if self.gripper_action_repeat == self.sticky_gripper_num_repeat:
                self.sticky_action_is_on = False
                self.gripper_action_repeat = 0
                self.sticky_gripper_action = 0.0
            action["gripper"] = relative_gripper_action
        else:
            action["gripper"] = 2.0 * (raw_action["open_gripper"] > 0.5) - 1.0
        action["terminate_episode"] = np.array([0.0])
        return raw_action, action


class PolicyWarper:
    """RoboCasa-GR1's ``PolicyWarper`` (its ``step``, ``normalize_state``) over ``transport``."""

    def __init__(
        self, transport: Transport, unnorm_key=None, image_size=(224, 224), n_action_steps=2
    ) -> None:
        self.predict_action = transport
        self.unnorm_key = unnorm_key
        self.image_size = list(image_size)
        self.n_action_steps = n_action_steps
        self.task_description = None

    def step(self, observations: dict) -> dict:
        task_description = list(observations["annotation.human.coarse_action"])
        state = {
            key: observations[f"state.{key}"]
            for key in ("left_arm", "right_arm", "left_hand", "right_hand", "waist")
        }
        state = self.normalize_state(state)
        input_state = np.concatenate([state[key] for key in state], axis=-1)  # (B, 1, 58)
        if task_description != self.task_description:
            self.task_description = task_description
        images = [
            [cv.resize(img, tuple(self.image_size), interpolation=cv.INTER_AREA) for img in sample]
            for sample in observations["video.ego_view"]
        ]
        examples = [
            {"image": images[b], "lang": self.task_description[b], "state": input_state[b]}
            for b in range(len(images))
        ]
        vla_input = {"examples": examples, "do_sample": False, "use_ddim": True, "num_ddim_steps": 10}
        vla_input["unnorm_key"] = self.unnorm_key
        response = self.predict_action(vla_input)
        raw_actions = np.array(response["data"]["actions"])  # (B, chunk, D)
        n = self.n_action_steps
        return {
            "actions": {
                "action.left_arm": raw_actions[:, :n, :7],
                "action.right_arm": raw_actions[:, :n, 7:14],
                "action.left_hand": raw_actions[:, :n, 14:20],
                "action.right_hand": raw_actions[:, :n, 20:26],
                "action.waist": raw_actions[:, :n, 26:29],
            }
        }

    @staticmethod
    def normalize_state(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        for key in state:
            state[key] = np.concatenate([np.sin(state[key]), np.cos(state[key])], axis=-1)
        return state
