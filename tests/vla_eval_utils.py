"""A vla-eval ``StepBenchmark`` on the project's FetchReach env that records what went over the wire.

``vla_eval_utils:FetchReachBenchmark`` is the benchmark's import string in an eval config (the
tests directory is on ``sys.path`` under pytest). Every observation it sends and every action
it gets are appended to ``RECORDS[record_key]``, one dict per episode.
"""

from __future__ import annotations

import copy
import threading
from typing import Any

import numpy as np
from vla_eval.benchmarks.base import StepBenchmark, StepResult
from vla_eval.specs import IMAGE_RGB, LANGUAGE, DimSpec

TASK = "FetchReach-v4"
CAMERA = "external_camera_0"

RECORDS: dict[str, list[dict[str, Any]]] = {}
_LOCK = threading.Lock()


class FetchReachBenchmark(StepBenchmark):
    """FetchReach-v4 (64x64 ``external_camera_0``, 16-value state), one task, seeded episodes.

    Args:
        record_key: ``RECORDS`` entry the episodes go to.
        image_name: the name the camera is sent under (vla-eval's ``images`` map).
        send_state: send ``state`` (the model server asks for it in its HELLO).
        seed: episode ``i`` resets the env with ``seed + i``.
    """

    def __init__(
        self, record_key: str, image_name: str = CAMERA, send_state: bool = False, seed: int = 0
    ) -> None:
        super().__init__()
        self.record_key = record_key
        self.image_name = image_name
        self.send_state = send_state
        self.seed = seed
        self._env: Any = None
        self._episode: dict[str, Any] | None = None
        with _LOCK:
            RECORDS.setdefault(record_key, [])

    def get_tasks(self) -> list[dict[str, Any]]:
        return [{"name": TASK}]

    def get_metadata(self) -> dict[str, Any]:
        return {"max_steps": 50}

    def get_action_spec(self) -> dict[str, DimSpec]:
        return {"actions": DimSpec("actions", 4, "raw")}

    def get_observation_spec(self) -> dict[str, DimSpec]:
        spec = {self.image_name: IMAGE_RGB, "language": LANGUAGE}
        if self.send_state:
            spec["state"] = DimSpec("state", 16, "raw")
        return spec

    def reset(self, task: dict[str, Any]) -> Any:
        from lerobot_layerroute.envs.wrapper import make_robotics_env

        if self._env is None:
            self._env = make_robotics_env(TASK)
        seed = self.seed + int(task.get("episode_idx", 0))
        obs, _ = self._env.reset(seed=seed)
        self._episode = {"seed": seed, "observations": [], "actions": []}
        with _LOCK:
            RECORDS[self.record_key].append(self._episode)
        return obs

    def step(self, action: dict[str, Any]) -> StepResult:
        actions = np.asarray(action["actions"], dtype=np.float32)
        assert self._episode is not None
        self._episode["actions"].append(actions.copy())
        obs, reward, terminated, truncated, info = self._env.step(actions)
        return StepResult(obs=obs, reward=reward, done=terminated or truncated, info=info)

    def make_obs(self, raw_obs: Any, task: dict[str, Any]) -> dict[str, Any]:
        obs: dict[str, Any] = {
            "images": {self.image_name: raw_obs["pixels"][CAMERA]},
            "task_description": self._env.task_description,
        }
        if self.send_state:
            obs["state"] = raw_obs["agent_pos"]
        assert self._episode is not None
        self._episode["observations"].append(copy.deepcopy(obs))
        return obs

    def get_step_result(self, step_result: StepResult) -> dict[str, Any]:
        return {"success": bool(step_result.info.get("is_success", False))}

    def cleanup(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def eval_config(record_key: str, output_dir: str, *, url: str | None = None, **entry: Any) -> dict[str, Any]:
    """A vla-eval config of one :class:`FetchReachBenchmark` entry (``entry`` overrides its keys)."""
    config: dict[str, Any] = {
        "output_dir": output_dir,
        "benchmarks": [
            {
                "benchmark": "vla_eval_utils:FetchReachBenchmark",
                "mode": "sync",
                "episodes_per_task": 3,
                "max_steps": 7,
                "params": {"record_key": record_key, "seed": 0},
                **entry,
            }
        ],
    }
    if url is not None:
        config["server"] = {"url": url, "timeout": 60}
    return config


def run_shards(config: dict[str, Any], num_shards: int) -> list[dict[str, Any]]:
    """``vla-eval run --shard-id i --num-shards n`` for every ``i`` at once, in this process.

    Each shard is vla-eval's own ``Orchestrator`` with its own connection (session), as the
    CLI's sharded launcher runs them; returns every shard's benchmark result.
    """
    import anyio
    from vla_eval.orchestrator import Orchestrator

    results: list[Any] = [None] * num_shards

    async def shard(i: int) -> None:
        orchestrator = Orchestrator(copy.deepcopy(config), shard_id=i, num_shards=num_shards, no_save=True)
        results[i] = await orchestrator.run()

    async def main() -> None:
        async with anyio.create_task_group() as tg:
            for i in range(num_shards):
                tg.start_soon(shard, i)

    anyio.run(main)
    return [benchmark for shard_results in results for benchmark in shard_results]


def expected_actions(episode: dict[str, Any], infer: Any, n_action_steps: int, camera_key: str) -> np.ndarray:
    """What vla-eval's chunk buffer serves at each step: row ``t % n`` of the chunk of step ``n * (t // n)``."""
    chunks: dict[int, np.ndarray] = {}
    rows = []
    for t in range(len(episode["actions"])):
        start = n_action_steps * (t // n_action_steps)
        if start not in chunks:
            obs = episode["observations"][start]
            chunks[start] = infer(
                {
                    camera_key: next(iter(obs["images"].values())),
                    "observation.state": obs["state"],
                    "task": obs["task_description"],
                }
            )
        rows.append(chunks[start][t - start])
    return np.stack(rows)
