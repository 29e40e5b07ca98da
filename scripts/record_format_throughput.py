"""Loading throughput of a recording stored as video (the recorder's default at this size) vs images.

Records the same scripted episodes twice with ``lerobot-layerroute-record`` (same seed, so the
same frames), once ``--image_format=video`` and once ``--image_format=image``, then loads
samples as a chunked policy trains on them (``delta_timestamps``: one frame of each camera,
a ``--chunk``-step action chunk) from both datasets, interleaved, and prints one JSON line::

    python scripts/record_format_throughput.py --size 480 --chunk 50 --episodes 2 --samples 40
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def record(root: Path, size: int, episodes: int, image_format: str) -> dict:
    from lerobot_layerroute.envs.record import main as record_main

    argv = [
        "--env.task=FetchReach-v4",
        f"--env.observation_height={size}",
        f"--env.observation_width={size}",
        f"--root={root}",
        "--repo_id=local/format_throughput",
        f"--num_episodes={episodes}",
        f"--image_format={image_format}",
        "--seed=0",
    ]
    start = time.perf_counter()
    if record_main(argv) != 0:
        raise SystemExit(f"recording {image_format} failed")
    return {"record_s": time.perf_counter() - start}


def open_dataset(root: Path, chunk: int):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/format_throughput", root=root)
    delta = {"action": [i / meta.fps for i in range(chunk)]}
    return LeRobotDataset("local/format_throughput", root=root, delta_timestamps=delta)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=480)
    parser.add_argument("--chunk", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--samples", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        roots = {fmt: Path(tmp) / fmt for fmt in ("video", "image")}
        recorded = {fmt: record(root, args.size, args.episodes, fmt) for fmt, root in roots.items()}
        datasets = {fmt: open_dataset(root, args.chunk) for fmt, root in roots.items()}
        frames = len(datasets["video"])
        order = np.random.default_rng(args.seed).integers(0, frames, size=args.samples)
        seconds = dict.fromkeys(datasets, 0.0)
        for dataset in datasets.values():  # warm-up: open files, decoders
            dataset[int(order[0])]
        for index in order:  # interleaved, so both see the same machine state
            for fmt, dataset in datasets.items():
                start = time.perf_counter()
                dataset[int(index)]
                seconds[fmt] += time.perf_counter() - start
        row = {
            "size": args.size,
            "chunk": args.chunk,
            "frames": frames,
            "samples": args.samples,
            **{f"{fmt}_samples_per_s": args.samples / s for fmt, s in seconds.items()},
            **{f"{fmt}_s_per_sample": s / args.samples for fmt, s in seconds.items()},
            **{f"{fmt}_record_s": recorded[fmt]["record_s"] for fmt in recorded},
        }
        row["video_over_image"] = row["video_samples_per_s"] / row["image_samples_per_s"]
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
