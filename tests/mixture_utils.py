"""The three small LeRobot datasets of the mixture tests, their mixture files and a numpy reference.

Sources (written once per session by the ``mixture_datasets`` fixture in ``conftest.py``):

======  ======  ========  ======  =======  ==========================
name    frames  camera    state   action   values
======  ======  ========  ======  =======  ==========================
a       40      front 8   6       4        random walk in [-1, 1]
b       400     wrist 8   8       7        x 10 + 5
c       2000    front 12  8       4        x 0.1 - 3 (frames resized to 8)
======  ======  ========  ======  =======  ==========================

so the mixture pads state to 8 and action to ``max_action_dim``, flags ``front`` / ``wrist``
as cameras some source lacks, and every source has clearly different statistics.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: name, episodes, frames per episode, camera, image size, state dim, action dim, scale, offset, seed
SOURCES = (
    ("a", 2, 20, "front", 8, 6, 4, 1.0, 0.0, 11),
    ("b", 4, 100, "wrist", 8, 8, 7, 10.0, 5.0, 12),
    ("c", 10, 200, "front", 12, 8, 4, 0.1, -3.0, 13),
)
NAMES = tuple(s[0] for s in SOURCES)
WEIGHTS = {"a": 1.0, "b": 2.0, "c": 5.0}
CHUNK = 4
MAX_STATE_DIM = 8
MAX_ACTION_DIM = 8


@dataclass(frozen=True)
class MixtureDatasets:
    root: Path  # --dataset.root: the sources are root/<name>
    mixture: Path  # equal weights
    weighted: Path  # WEIGHTS

    def source_root(self, name: str) -> Path:
        return self.root / name


def write_mixture(path: Path, weights: dict[str, float] | None = None, extra: str = "") -> Path:
    lines = ["name: test_mixture", "sources:"]
    for name, *_ in SOURCES:
        lines.append(f"  - repo_id: local/mixture_{name}")
        lines.append(f"    root: {name}")
        lines.append(f"    name: {name}")
        if weights is not None:
            lines.append(f"    weight: {weights[name]}")
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


def make_mixture_datasets(base: Path) -> MixtureDatasets:
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    root = base / "sources"
    for name, episodes, frames, camera, size, state, action, scale, offset, seed in SOURCES:
        make_synthetic_dataset(
            root / name,
            repo_id=f"local/mixture_{name}",
            num_episodes=episodes,
            frames_per_episode=frames,
            cameras=(camera,),
            image_size=size,
            state_dim=state,
            action_dim=action,
            seed=seed,
            value_scale=scale,
            value_offset=offset,
        )
    return MixtureDatasets(
        root=root,
        mixture=write_mixture(base / "mixture.yaml"),
        weighted=write_mixture(base / "weighted.yaml", WEIGHTS),
    )


def train_args(
    data: MixtureDatasets,
    tokenizer_dir: Path,
    output_dir: Path,
    *,
    mixture: Path | None = None,
    steps: int = 4,
    save_freq: int = 2,
    batch_size: int = 2,
    seed: int = 7,
    policy: str = "pi05_layerroute",
    extra: Sequence[str] = (),
) -> list[str]:
    """``lerobot-layerroute-train`` flags: a tiny policy on the test mixture (CPU, offline)."""
    policy_args = (
        [
            "--policy.type=pi05_layerroute",
            "--policy.tokenizer_max_length=48",
            f"--policy.max_state_dim={MAX_STATE_DIM}",
            f"--policy.max_action_dim={MAX_ACTION_DIM}",
        ]
        if policy == "pi05_layerroute"
        else ["--policy.type=starvla_layerroute", "--policy.repeated_diffusion_steps=1"]
    )
    return [
        *policy_args,
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizer_dir}",
        f"--policy.chunk_size={CHUNK}",
        f"--policy.n_action_steps={CHUNK}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--dataset.mixture={mixture or data.mixture}",
        f"--dataset.root={data.root}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={save_freq}",
        "--log_freq=1",
        "--num_workers=0",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
        "--trainer.progress_bar=false",
        *extra,
    ]


# ------------------------------------------------------------------ numpy reference
def source_stats(data: MixtureDatasets, name: str) -> dict[str, dict[str, np.ndarray]]:
    """``meta/stats.json`` of a source, read with json + numpy."""
    raw = json.loads((data.source_root(name) / "meta" / "stats.json").read_text())
    return {k: {s: np.asarray(v, dtype=np.float64) for s, v in d.items()} for k, d in raw.items()}


def source_columns(data: MixtureDatasets, name: str) -> dict[str, np.ndarray]:
    """``index``, ``episode_index``, ``observation.state`` and ``action`` of every frame (pyarrow)."""
    import pyarrow.parquet as pq

    files = sorted((data.source_root(name) / "data").rglob("*.parquet"))
    columns = ["index", "episode_index", "observation.state", "action"]
    tables = [pq.read_table(f, columns=columns).to_pydict() for f in files]
    out = {c: np.concatenate([np.asarray(t[c]) for t in tables]) for c in columns}
    order = np.argsort(out["index"])
    return {c: v[order] for c, v in out.items()}


def quantile_normalise(x: np.ndarray, stats: dict[str, np.ndarray], eps: float = 1e-8) -> np.ndarray:
    """pi0.5's QUANTILES mode: ``2 (x - q01) / (q99 - q01) - 1``."""
    denom = stats["q99"] - stats["q01"]
    denom = np.where(denom == 0, eps, denom)
    return 2.0 * (x - stats["q01"]) / denom - 1.0


def quantile_unnormalise(y: np.ndarray, stats: dict[str, np.ndarray], eps: float = 1e-8) -> np.ndarray:
    denom = stats["q99"] - stats["q01"]
    denom = np.where(denom == 0, eps, denom)
    return (y + 1.0) * denom / 2.0 + stats["q01"]


def minmax_normalise(x: np.ndarray, stats: dict[str, np.ndarray], eps: float = 1e-8) -> np.ndarray:
    """StarVLA's MIN_MAX mode: ``2 (x - min) / (max - min) - 1``."""
    denom = stats["max"] - stats["min"]
    denom = np.where(denom == 0, eps, denom)
    return 2.0 * (x - stats["min"]) / denom - 1.0
