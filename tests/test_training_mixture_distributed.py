"""A mixture on two CPU ranks (DDP on gloo, ``accelerate launch``): rank-disjoint, reproducible draws.

Each launch runs the real CLI in a small driver whose probe callback writes, per rank, the
world size and every step's ``(source_index, index)`` pairs (about 30-45 s per launch on 2
shared cores). The draws must equal the sampler's, recomputed here from the seed alone; the
slow test launches the run a second time and compares. World sizes are read from the ranks.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mixture_utils import NAMES, train_args

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "recipes" / "accelerate" / "cpu_ddp_2proc.yaml"
ACCELERATE = Path(sys.executable).parent / "accelerate"
STEPS = 3

pytestmark = pytest.mark.timeout(900)

PROBE = r"""
import json, os, sys
from pathlib import Path

from lerobot_layerroute.training import Callback
from lerobot_layerroute.training.cli import main


class Probe(Callback):
    def __init__(self):
        self.rec = {"draws": []}

    def on_fit_start(self, trainer):
        import torch.distributed as dist

        self.rec.update(
            rank=trainer.rank,
            world_size=trainer.world_size,
            group_world_size=dist.get_world_size() if dist.is_initialized() else 1,
            backend=trainer.engine_info.get("backend"),
            source_names=trainer.dataset.source_names,
        )

    def on_train_batch_start(self, trainer, batch, micro_step):
        self.rec["draws"].append(list(zip(batch["source_index"].tolist(), batch["index"].tolist())))

    def on_fit_end(self, trainer):
        self.rec["seen"] = trainer.loader.source_seen
        out = Path(os.environ["PROBE_DIR"]) / f"rank{trainer.rank}.json"
        out.write_text(json.dumps(self.rec))


sys.exit(main(sys.argv[1:], callbacks=[Probe()]))
"""


def launch(tmp: Path, name: str, args: list[str]) -> list[dict]:
    probe_dir = tmp / f"probe_{name}"
    probe_dir.mkdir()
    driver = tmp / "probe_driver.py"
    driver.write_text(PROBE)
    env = dict(os.environ)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        OMP_NUM_THREADS="1",
        PROBE_DIR=str(probe_dir),
        WANDB_MODE="disabled",
        PYTHONPATH=f"{REPO / 'tests'}{os.pathsep}{env.get('PYTHONPATH', '')}",
    )
    env.pop("ACCELERATE_USE_CPU", None)
    cmd = [str(ACCELERATE), "launch", "--config_file", str(RECIPE), str(driver), *args]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    (tmp / f"{name}.log").write_text(proc.stdout + proc.stderr)
    assert proc.returncode == 0, f"{name} failed ({proc.returncode}):\n{(proc.stdout + proc.stderr)[-6000:]}"
    records = [json.loads(p.read_text()) for p in sorted(probe_dir.glob("rank*.json"))]
    assert len(records) == 2, f"expected one probe file per rank, got {len(records)}"
    return records


def _args(data, tokenizer_dir: Path, output_dir: Path) -> list[str]:
    return train_args(
        data, tokenizer_dir, output_dir, steps=STEPS, save_freq=STEPS, extra=[f"--trainer.recipe={RECIPE}"]
    )


@pytest.fixture(scope="module")
def ddp_mixture_run(tmp_path_factory, mixture_datasets, tiny_tokenizer_dir):
    tmp = tmp_path_factory.mktemp("mixture_ddp")
    return tmp, launch(tmp, "first", _args(mixture_datasets, tiny_tokenizer_dir, tmp / "first"))


def expected_draws(mixture_datasets, tiny_tokenizer_dir, tmp: Path) -> list[list[list[list[int]]]]:
    """Each rank's draws recomputed in this process from the seed: a pure function of it."""
    from lerobot_layerroute.training.cli import parse_config
    from lerobot_layerroute.training.data import MixtureSampler, build_mixture_dataset

    cfg = parse_config(_args(mixture_datasets, tiny_tokenizer_dir, tmp / "recomputed"))
    dataset = build_mixture_dataset(cfg)
    out = []
    for rank in (0, 1):
        sampler = MixtureSampler(dataset, batch_size=cfg.batch_size, num_replicas=2, rank=rank, seed=cfg.seed)
        draws = []
        for batch in range(STEPS):
            pairs = [dataset.locate(i) for i in sampler.rank_indices(0, batch)]
            draws.append([[s, int(dataset.datasets[s][local]["index"])] for s, local in pairs])
        out.append(draws)
    return out


@pytest.mark.slow
def test_two_ranks_draw_different_frames_reproducibly(ddp_mixture_run, mixture_datasets, tiny_tokenizer_dir):
    tmp, first = ddp_mixture_run
    r0, r1 = first
    assert [r["rank"] for r in first] == [0, 1]
    for r in first:
        assert r["world_size"] == r["group_world_size"] == 2 and r["backend"] == "gloo"
        assert r["source_names"] == list(NAMES) and len(r["draws"]) == STEPS
    for step in range(STEPS):
        assert r0["draws"][step] != r1["draws"][step], f"step {step + 1}: both ranks drew {r0['draws'][step]}"
    assert {tuple(p) for d in r0["draws"] for p in d} != {tuple(p) for d in r1["draws"] for p in d}
    assert [r["draws"] for r in first] == expected_draws(mixture_datasets, tiny_tokenizer_dir, tmp)
    # Every rank counts the frames of all ranks (no communication): the same totals, logged once.
    drawn = [s for r in first for d in r["draws"] for s, _ in d]
    expected = [drawn.count(s) for s in range(len(NAMES))]
    assert r0["seen"] == r1["seen"] == expected
    last = [json.loads(line) for line in (tmp / "first" / "metrics.jsonl").read_text().splitlines()][-1]
    assert [last[f"data/share/{n}"] for n in NAMES] == [c / sum(expected) for c in expected]


@pytest.mark.slow
def test_a_second_launch_draws_the_same_frames(ddp_mixture_run, mixture_datasets, tiny_tokenizer_dir):
    tmp, first = ddp_mixture_run
    again = launch(tmp, "again", _args(mixture_datasets, tiny_tokenizer_dir, tmp / "again"))
    for a, b in zip(first, again, strict=True):
        assert a["draws"] == b["draws"] and a["seen"] == b["seen"]
