"""Shared pieces of the wire-protocol tests (StarVLA's messages, openpi's own client).

FetchReach frames as a simulator renders them, the tiny ``starvla_layerroute`` checkpoint,
the in-process answers a served chunk is compared with, and latency figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lerobot_layerroute.fixtures import save_initial_checkpoint

TASK = "FetchReach-v4"
CAMERA = "observation.images.external_camera_0"
SEED = 7
#: The tiny StarVLA checkpoint's chunk (the pi05 session fixture has chunk 10, 5 executed).
STARVLA_CHUNK, STARVLA_STEPS = 4, 2


@dataclass(frozen=True)
class Frame:
    """One FetchReach observation: camera image (H, W, 3) uint8, state (16,), instruction."""

    image: np.ndarray
    state: np.ndarray
    task: str

    def lerobot(self) -> dict:
        """The observation under the checkpoint's LeRobot feature names."""
        return {CAMERA: self.image, "observation.state": self.state, "task": self.task}


def fetch_reach_frames(count: int) -> list[Frame]:
    """``count`` rendered FetchReach observations (one per reset seed, after one random step)."""
    from lerobot_layerroute.envs.wrapper import make_robotics_env

    env = make_robotics_env(TASK)
    rng = np.random.default_rng(0)
    frames = []
    try:
        for seed in range(count):
            env.reset(seed=seed)
            obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            frames.append(Frame(obs["pixels"]["external_camera_0"], obs["agent_pos"], env.task_description))
    finally:
        env.close()
    return frames


def save_starvla_checkpoint(
    out_dir: Path,
    fetch_reach_dataset,
    tiny_qwen_vl_dir: Path,
    chunk_size: int = STARVLA_CHUNK,
    n_action_steps: int = STARVLA_STEPS,
) -> Path:
    """An untrained tiny ``starvla_layerroute`` for the FetchReach dataset."""
    return save_initial_checkpoint(
        out_dir,
        dataset_root=fetch_reach_dataset.root,
        repo_id=fetch_reach_dataset.repo_id,
        tokenizer_dir=tiny_qwen_vl_dir,
        policy_type="starvla_layerroute",
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
    )


def selected_actions(served, frame: Frame, n_action_steps: int, seed: int = SEED) -> np.ndarray:
    """``n_action_steps`` successive ``select_action`` calls on what ``lerobot-eval`` builds from ``frame``."""
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(
        {"pixels": {"external_camera_0": frame.image[None]}, "agent_pos": frame.state[None]}
    )
    batch["task"] = [frame.task]
    torch.manual_seed(seed)
    served.policy.reset()
    with torch.no_grad():
        processed = served.preprocessor(batch)
        steps = [
            served.postprocessor(served.policy.select_action(processed))[0] for _ in range(n_action_steps)
        ]
    return torch.stack(steps).numpy()


def latency_line(name: str, round_trip_ms: list[float], infer_ms: list[float]) -> str:
    """``name: median / p95 round trip, median server infer time`` over the requests."""
    rt, inf = np.asarray(round_trip_ms), np.asarray(infer_ms)
    return (
        f"[latency] {name}: {len(rt)} requests at batch 1: round trip median {np.median(rt):.1f} ms, "
        f"p95 {np.percentile(rt, 95):.1f} ms; server infer_ms median {np.median(inf):.1f} ms, "
        f"p95 {np.percentile(inf, 95):.1f} ms"
    )
