#!/usr/bin/env python
"""Data-loading throughput (frames/s) of a three-source mixture next to one dataset, in one run.

Writes three small LeRobot image datasets (different cameras, state and action sizes and
statistics, as in ``tests/mixture_utils.py``) and loads batches through the trainer's own
loader (:func:`lerobot_layerroute.training.data.build_loader`) twice: ``--dataset.repo_id`` of
the largest source alone (LeRobot's dataset, the seed-only sharded sampler) and
``--dataset.mixture`` of all three (weighted source sampling, per-source normalisation,
padding and tagging in the dataset). Both use the tiny pi05_layerroute's delta timestamps
(an action chunk per frame); no model is built::

    .venv/bin/python scripts/mixture_throughput.py [--image-size 96] [--batches 40] [--workers 0 2]

Prints one line per (data, workers) and a JSON summary; run on an otherwise idle machine
for comparable numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

#: name, episodes, frames per episode, camera, state dim, action dim, scale, offset, seed
SOURCES = (
    ("a", 2, 20, "front", 6, 4, 1.0, 0.0, 11),
    ("b", 4, 100, "wrist", 8, 7, 10.0, 5.0, 12),
    ("c", 10, 200, "front", 8, 4, 0.1, -3.0, 13),
)


def make_sources(root: Path, image_size: int) -> Path:
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    for name, episodes, frames, camera, state, action, scale, offset, seed in SOURCES:
        make_synthetic_dataset(
            root / name,
            repo_id=f"local/throughput_{name}",
            num_episodes=episodes,
            frames_per_episode=frames,
            cameras=(camera,),
            image_size=image_size,
            state_dim=state,
            action_dim=action,
            seed=seed,
            value_scale=scale,
            value_offset=offset,
        )
    mixture = root / "mixture.yaml"
    lines = ["name: throughput", "sources:"]
    for name, *_ in SOURCES:
        lines += [f"  - repo_id: local/throughput_{name}", f"    root: {name}", f"    name: {name}"]
    mixture.write_text("\n".join(lines) + "\n")
    return mixture


def frames_per_second(args: list[str], batches: int, warmup: int) -> tuple[float, int]:
    import torch

    from lerobot_layerroute.training.cli import parse_config
    from lerobot_layerroute.training.data import build_loader, build_sampler, make_datasets

    cfg = parse_config(args)
    dataset, _ = make_datasets(cfg)
    sampler = build_sampler(cfg, dataset, rank=0, world_size=1)
    loader = build_loader(cfg, dataset, sampler, rank=0, device=torch.device("cpu"))
    it = iter(loader)
    for _ in range(warmup):  # worker start-up and first decodes
        next(it)
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    elapsed = time.perf_counter() - start
    return batches * cfg.batch_size / elapsed, len(dataset)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=40, help="timed batches per measurement")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument(
        "--repeats", type=int, default=3, help="alternating rounds per setting (median reported)"
    )
    parser.add_argument(
        "--root", type=Path, default=None, help="where to write the datasets (default: a temp dir)"
    )
    opts = parser.parse_args(argv)

    tmp = None
    root = opts.root
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="mixture_throughput_")
        root = Path(tmp.name)
    sources = root / "sources"
    mixture = sources / "mixture.yaml"
    if not mixture.exists():
        t = time.perf_counter()
        make_sources(sources, opts.image_size)
        print(f"wrote 3 sources ({opts.image_size}px) in {time.perf_counter() - t:.1f}s", file=sys.stderr)

    common = [
        "--policy.type=pi05_layerroute",
        "--policy.preset=tiny",
        "--policy.tokenizer_name=unused",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=10",
        "--policy.max_state_dim=8",
        "--policy.max_action_dim=8",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--batch_size={opts.batch_size}",
        "--seed=7",
        "--dataloader_multiprocessing_context=fork",
        "--persistent_workers=true",
    ]
    runs = {
        "single (c)": ["--dataset.repo_id=local/throughput_c", f"--dataset.root={sources / 'c'}"],
        "mixture (a+b+c)": [f"--dataset.mixture={mixture}", f"--dataset.root={sources}"],
    }
    results = []
    for workers in opts.workers:
        measured: dict[str, list[float]] = {label: [] for label in runs}
        frames = {}
        for _ in range(opts.repeats):  # alternate, so a busy moment hits both alike
            for label, data in runs.items():
                out = Path(tempfile.mkdtemp(prefix="mixture_throughput_out_")) / "run"  # never written
                fps, frames[label] = frames_per_second(
                    [*common, *data, f"--num_workers={workers}", f"--output_dir={out}"],
                    opts.batches,
                    opts.warmup,
                )
                measured[label].append(fps)
        for label, values in measured.items():
            median = float(np.median(values))
            results.append(
                {
                    "data": label,
                    "frames": frames[label],
                    "workers": workers,
                    "frames_per_s": round(median, 1),
                    "rounds": [round(v, 1) for v in values],
                }
            )
            print(
                f"{label:16s} workers={workers}  {median:8.1f} frames/s (median of {len(values)}: "
                f"{', '.join(f'{v:.0f}' for v in values)})  ({frames[label]} frames)",
                flush=True,
            )
    ratio = {
        w: next(r for r in results if r["workers"] == w and r["data"].startswith("mixture"))["frames_per_s"]
        / next(r for r in results if r["workers"] == w and r["data"].startswith("single"))["frames_per_s"]
        for w in opts.workers
    }
    print(
        json.dumps(
            {
                "image_size": opts.image_size,
                "batch_size": opts.batch_size,
                "batches": opts.batches,
                "results": results,
                "mixture_over_single": {str(k): round(v, 3) for k, v in ratio.items()},
                "cpu_count": os.cpu_count(),
            },
            indent=2,
        )
    )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
