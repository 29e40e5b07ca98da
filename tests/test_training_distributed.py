"""Two CPU ranks under ``accelerate launch``: DDP on gloo, and DeepSpeed ZeRO-2 through Accelerate.

Each launch runs the real CLI in a small driver that adds a probe callback; every rank
writes what it saw (world size, parameter digests, flow-matching noise, sample indices,
losses, engine facts) to a JSON file. World sizes are read from the ranks, never assumed.
About 20 s per launch on 2 cores (the DeepSpeed CPU op is compiled into
``.torch_extensions`` on the first run: about a minute once).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from training_utils import BackgroundRun, free_ports, tiny_train_args

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes" / "accelerate"
ACCELERATE = Path(sys.executable).parent / "accelerate"
LAUNCH_TIMEOUT_S = 420

PROBE = r"""
import hashlib, json, os, sys
from pathlib import Path

from lerobot_layerroute.training import Callback
from lerobot_layerroute.training.cli import main


def digest(module):
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Probe(Callback):
    def __init__(self):
        self.rec = {"noise": [], "indices": [], "losses": []}

    def on_fit_start(self, trainer):
        import torch.distributed as dist

        self.rec.update(
            rank=trainer.rank,
            world_size=trainer.world_size,
            group_world_size=dist.get_world_size() if dist.is_initialized() else 1,
            engine=trainer.engine_info,
            plan=trainer.plan.to_dict(),
            params_start=digest(trainer.unwrapped_policy),
            start_step=trainer.step,
        )
        model = trainer.unwrapped_policy.model
        sample_noise = model.sample_noise

        def recording_sample_noise(shape, device):
            noise = sample_noise(shape, device)
            self.rec["noise"].append(noise.flatten()[:16].tolist())
            return noise

        model.sample_noise = recording_sample_noise

    def on_train_batch_start(self, trainer, batch, micro_step):
        self.rec["indices"].append([int(i) for i in batch["index"]])

    def on_train_batch_end(self, trainer, metrics):
        self.rec["losses"].append(float(metrics["loss"]))

    def on_fit_end(self, trainer):
        self.rec["params_end"] = digest(trainer.unwrapped_policy)
        self.rec["param_sums"] = {
            n: float(t.double().sum()) for n, t in trainer.unwrapped_policy.state_dict().items()
        }
        wrapped = getattr(trainer.accelerator, "deepspeed_engine_wrapped", None)
        if wrapped is not None:
            zero = wrapped.engine.optimizer
            parts = zero.single_partition_of_fp32_groups
            self.rec["zero"] = {
                "stage": int(wrapped.engine.zero_optimization_stage()),
                "optimizer": type(zero).__name__,
                "partition_numel": [int(p.numel()) for p in parts],
                "exp_avg_numel": [int(zero.optimizer.state[p]["exp_avg"].numel()) for p in parts],
                "partition_count": [int(c) for c in zero.partition_count],
            }
        out = Path(os.environ["PROBE_DIR"]) / f"rank{trainer.rank}.json"
        out.write_text(json.dumps(self.rec))


sys.exit(main(sys.argv[1:], callbacks=[Probe()]))
"""


def _env(probe_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        OMP_NUM_THREADS="1",
        DS_ACCELERATOR="cpu",
        TORCH_EXTENSIONS_DIR=str(REPO / ".torch_extensions"),
        PROBE_DIR=str(probe_dir),
        WANDB_MODE="disabled",
    )
    env.pop("ACCELERATE_USE_CPU", None)
    return env


def _args(
    tokenizer_dir: Path, dataset, output_dir: Path, recipe: Path, steps: int, save_freq: int
) -> list[str]:
    extra = [f"--trainer.recipe={recipe}"]
    return tiny_train_args(tokenizer_dir, dataset, output_dir, steps=steps, save_freq=save_freq, extra=extra)


class Launch:
    """The probe driver under ``accelerate launch`` on its own port, started now; :meth:`records`
    waits for it and gives every rank's probe record, by rank."""

    def __init__(self, tmp: Path, name: str, recipe: Path, args: list[str], port: int) -> None:
        self.name, self.port = name, port
        self.probe_dir = tmp / f"probe_{name}"
        self.probe_dir.mkdir()
        driver = tmp / "probe_driver.py"
        driver.write_text(PROBE)
        cmd = [str(ACCELERATE), "launch", "--config_file", str(recipe), f"--main_process_port={port}"]
        self.run = BackgroundRun([*cmd, str(driver), *args], tmp / f"{name}.log", _env(self.probe_dir))

    def records(self) -> list[dict]:
        returncode, output = self.run.finish(LAUNCH_TIMEOUT_S)
        assert returncode == 0, f"{self.name} failed ({returncode}):\n{output[-6000:]}"
        records = [json.loads(p.read_text()) for p in sorted(self.probe_dir.glob("rank*.json"))]
        assert len(records) == 2, f"expected one probe file per rank, got {len(records)}"
        return records


def launch(tmp: Path, name: str, recipe: Path, args: list[str]) -> list[dict]:
    return Launch(tmp, name, recipe, args, *free_ports(1)).records()


@pytest.fixture(scope="module")
def zero2_launch(tmp_path_factory, tiny_tokenizer_dir, synthetic_dataset) -> Iterator[tuple[Path, Launch]]:
    """The ZeRO-2 run of :func:`zero2_run`, started as soon as one of the module's runs is needed:
    it runs beside the two DDP launches (one free port each)."""
    tmp = tmp_path_factory.mktemp("zero2")
    recipe = RECIPES / "cpu_zero2_2proc.yaml"
    args = _args(tiny_tokenizer_dir, synthetic_dataset, tmp / "out", recipe, 3, 3)
    started = Launch(tmp, "zero2", recipe, args, *free_ports(1))
    try:
        yield tmp, started
    finally:
        started.run.stop()


@pytest.fixture(scope="module")
def ddp_runs(tmp_path_factory, tiny_tokenizer_dir, synthetic_dataset, zero2_launch):
    """Two identical DDP launches, side by side (and beside the ZeRO-2 run)."""
    tmp = tmp_path_factory.mktemp("ddp")
    recipe = RECIPES / "cpu_ddp_2proc.yaml"
    ports = free_ports(2, avoid=[zero2_launch[1].port])
    launches = [
        Launch(tmp, name, recipe, _args(tiny_tokenizer_dir, synthetic_dataset, tmp / out, recipe, 6, 6), port)
        for name, out, port in (("ddp1", "out1", ports[0]), ("ddp2", "out2", ports[1]))
    ]
    try:
        first, again = (started.records() for started in launches)
    finally:
        for started in launches:
            started.run.stop()
    return tmp, first, again


@pytest.mark.slow
def test_ddp_two_gloo_ranks_really_run(ddp_runs):
    _, ranks, _ = ddp_runs
    assert [r["rank"] for r in ranks] == [0, 1]
    for r in ranks:
        assert r["world_size"] == r["group_world_size"] == 2
        assert r["engine"]["distributed_type"] == "MULTI_CPU" and r["engine"]["backend"] == "gloo"
        assert r["plan"]["strategy"] == "ddp" and r["plan"]["global_batch_size"] == 4


def test_ddp_parameters_identical_across_ranks_after_init_and_after_steps(ddp_runs):
    _, (r0, r1), _ = ddp_runs
    assert r0["params_start"] == r1["params_start"]  # rank seeds differ, the broadcast makes them equal
    assert r0["params_end"] == r1["params_end"]
    assert r0["params_end"] != r0["params_start"]


def test_ddp_flow_matching_noise_differs_across_ranks(ddp_runs):
    _, (r0, r1), _ = ddp_runs
    assert len(r0["noise"]) == len(r1["noise"]) == 6
    assert all(a != b for a, b in zip(r0["noise"], r1["noise"]))


def test_ddp_no_sample_twice_per_epoch_across_ranks(ddp_runs):
    _, (r0, r1), _ = ddp_runs
    per_epoch = 20 // (2 * 2)  # 20 frames, 2 ranks x batch 2 -> 5 steps per epoch
    epoch0 = [i for r in (r0, r1) for batch in r["indices"][:per_epoch] for i in batch]
    assert sorted(epoch0) == list(range(20))  # every frame once, none twice
    assert set(r0["indices"][per_epoch]) | set(r1["indices"][per_epoch]) <= set(range(20))  # epoch 1 begins


def test_ddp_rerun_reproduces_the_losses_and_the_noise(ddp_runs):
    tmp, first, again = ddp_runs
    for a, b in zip(first, again):
        assert a["losses"] == b["losses"] and a["noise"] == b["noise"] and a["indices"] == b["indices"]
        differ = {n: (v, b["param_sums"][n]) for n, v in a["param_sums"].items() if v != b["param_sums"][n]}
        assert a["params_end"] == b["params_end"], f"{len(differ)} tensors differ: {list(differ.items())[:4]}"
    logged = [
        [json.loads(line)["loss"] for line in (tmp / d / "metrics.jsonl").read_text().splitlines()]
        for d in ("out1", "out2")
    ]
    assert logged[0] == logged[1] and len(logged[0]) == 6
    state = json.loads((tmp / "out1" / "checkpoints" / "last" / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["rank_seeds"] == [7, 8]
    files = {p.name for p in (tmp / "out1" / "checkpoints" / "last" / "training_state").iterdir()}
    assert {"random_states_0.pkl", "random_states_1.pkl"} <= files  # every rank's RNG streams


@pytest.fixture(scope="module")
def zero2_run(zero2_launch):
    tmp, started = zero2_launch
    return tmp, started.records()


def test_deepspeed_zero2_engages_through_accelerate_on_two_cpu_ranks(zero2_run):
    _, ranks = zero2_run
    numel = ranks[0]["engine"]["model_numel"]
    for r in ranks:
        assert r["world_size"] == r["group_world_size"] == 2
        assert r["engine"]["distributed_type"] == "DEEPSPEED" and r["engine"]["backend"] == "gloo"
        assert r["engine"]["zero_stage"] == 2 and r["zero"]["stage"] == 2
        assert r["zero"]["optimizer"] == "DeepSpeedZeroOptimizer"
        groups = len(r["zero"]["partition_numel"])  # one flat partition per parameter group
        assert groups == 2 and r["zero"]["partition_count"] == [2] * groups
        part = sum(r["zero"]["partition_numel"])
        # Each rank holds (about) half of the fp32 master weights and of the Adam moments.
        assert numel / 2 <= part < numel / 2 + 64 * groups
        assert r["zero"]["exp_avg_numel"] == r["zero"]["partition_numel"]


def test_deepspeed_zero2_trains_keeps_ranks_in_sync_and_checkpoints(zero2_run):
    tmp, (r0, r1) = zero2_run
    assert len(r0["losses"]) == 3 and all(loss == loss for loss in r0["losses"])
    assert r0["params_start"] == r1["params_start"] and r0["params_end"] == r1["params_end"]
    assert r0["params_end"] != r0["params_start"]
    assert all(a != b for a, b in zip(r0["noise"], r1["noise"]))
    ckpt = tmp / "out" / "checkpoints" / "last"
    engine_files = {p.name for p in (ckpt / "training_state" / "pytorch_model").iterdir()}
    assert {
        "zero_pp_rank_0_mp_rank_00_optim_states.pt",
        "zero_pp_rank_1_mp_rank_00_optim_states.pt",
    } <= engine_files

    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    policy = PI05LayerRoutePolicy.from_pretrained(ckpt / "pretrained_model")
    assert policy.config.preset == "tiny"


@pytest.mark.slow
def test_deepspeed_stop_and_resume_continues_the_same_loss_curve(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset
):
    recipe = RECIPES / "cpu_zero2_2proc.yaml"
    full = launch(
        tmp_path, "full", recipe, _args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "a", recipe, 4, 2)
    )
    split = _args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "b", recipe, 4, 2)
    launch(tmp_path, "first", recipe, [*split, "--trainer.steps_per_run=2"])
    resumed = launch(tmp_path, "resumed", recipe, ["--resume=true", f"--output_dir={tmp_path / 'b'}"])
    for a, b in zip(full, resumed):
        assert b["start_step"] == 2 and b["losses"] == a["losses"][2:]
        assert b["params_end"] == a["params_end"]
