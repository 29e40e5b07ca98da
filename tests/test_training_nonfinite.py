"""Bad data never reaches the weights: non-finite batches, losses or gradients skip the step.

The tiny pi05_layerroute trains on copies of the synthetic dataset (2 episodes x 10 frames)
whose ``action`` is NaN at chosen frames (the parquet rewritten, ``meta/stats.json`` kept).
Frame 10 is the first frame of episode 1: with 10-step action chunks only sample 10 reads
it (chunks do not cross episodes), so exactly one sample is bad. The 2-rank runs are 5 steps
of 2 ranks x 2 accumulated micro-batches of 1, one epoch: every sample is drawn exactly
once, sample 10 in one micro-batch of one step, and that whole step must be skipped.

What the bad-frame run is compared with, and why that is the right comparison: a run that
"never drew the frame" would shift every later batch and random draw, so its weights differ
whether or not the skip is correct. The run that must agree bit for bit is the same run on
clean data whose step ``k`` (where the bad frame was drawn) is skipped for another reason:
there the loss of the *other* rank is made NaN at step ``k``. Both runs then draw the same
batches, consume the same random numbers (a skipped step runs its forward and backward
passes on zeros in place of the bad values), skip the same update on both ranks, and touch
neither the optimizer state nor the schedule at step ``k``; if any trace of the bad frame (or
of the skipped step) reached the weights, the final parameters would differ.
"""

from __future__ import annotations

import glob
import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from training_utils import tiny_train_args, two_rank_env

from lerobot_layerroute.training import NonFiniteTrainingError, TrainerConfig, TrainerSetupError
from lerobot_layerroute.training.checkpoint import check_finite_weights
from lerobot_layerroute.training.cli import main
from lerobot_layerroute.training.exit_status import ExitStatus
from lerobot_layerroute.training.nonfinite import StepHealth, format_sample

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes" / "accelerate"
ACCELERATE = Path(sys.executable).parent / "accelerate"
LAUNCH_TIMEOUT_S = 420
BAD_FRAME = 10
STEPS = 5  # one epoch of 20 frames at 2 ranks x 2 micro-batches x batch 1
#: Micro-batch 1, 2 micro-batches per step: a bad micro-batch must skip the whole step.
ACCUMULATE = ["--batch_size=1", "--trainer.gradient_accumulation_steps=2"]

DRIVER = r"""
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
        self.rec = {"indices": {}, "skipped": {}, "digests": {}}
        self.nan_step = int(os.environ.get("NAN_LOSS_STEP", "0"))
        self.nan_rank = int(os.environ.get("NAN_LOSS_RANK", "-1"))
        self.poison = False

    def on_fit_start(self, trainer):
        import torch.distributed as dist

        self.rec.update(
            rank=trainer.rank,
            world_size=trainer.world_size,
            group_world_size=dist.get_world_size() if dist.is_initialized() else 1,
            strategy=trainer.plan.strategy,
            accumulation=trainer.plan.gradient_accumulation_steps,
            params_start=digest(trainer.unwrapped_policy),
        )
        policy = trainer.unwrapped_policy
        forward = policy.forward  # what DDP's / DeepSpeed's wrapper calls

        def maybe_nan_forward(batch, *args, **kwargs):
            loss, outputs = forward(batch, *args, **kwargs)
            return (loss * float("nan") if self.poison else loss), outputs

        policy.forward = maybe_nan_forward

    def on_train_batch_start(self, trainer, batch, micro_step):
        step = trainer.step + 1
        self.poison = step == self.nan_step and trainer.rank == self.nan_rank
        self.rec["indices"].setdefault(step, []).extend(int(i) for i in batch["index"])

    def on_train_batch_end(self, trainer, metrics):
        self.rec["skipped"][trainer.step] = bool(metrics["skipped"])
        self.rec["digests"][trainer.step] = digest(trainer.unwrapped_policy)

    def on_fit_end(self, trainer):
        self.rec["params_end"] = digest(trainer.unwrapped_policy)
        self.rec["skipped_steps"] = trainer.skipped_steps
        wrapped = getattr(trainer.accelerator, "deepspeed_engine_wrapped", None)
        if wrapped is not None:
            self.rec["engine_skipped_steps"] = int(wrapped.engine.skipped_steps)
            self.rec["zero_stage"] = int(wrapped.engine.zero_optimization_stage())
        out = Path(os.environ["PROBE_DIR"]) / f"rank{trainer.rank}.json"
        out.write_text(json.dumps(self.rec))


sys.exit(main(sys.argv[1:], callbacks=[Probe()]))
"""


# ---------------------------------------------------------------- helpers
def nan_copy(src: Path, dst: Path, frames) -> SimpleNamespace:
    """A copy of the LeRobot dataset at ``src`` whose ``action`` is NaN at ``frames`` (global indices)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(src, dst)
    for file in glob.glob(str(dst / "data" / "*" / "*.parquet")):
        table = pq.read_table(file)
        index = np.asarray(table.column("index").to_pylist())
        actions = np.asarray(table.column("action").to_pylist(), dtype=np.float32)
        actions[np.isin(index, list(frames))] = np.nan
        column = pa.FixedSizeListArray.from_arrays(
            pa.array(actions.reshape(-1), pa.float32()), actions.shape[1]
        )
        i = table.schema.get_field_index("action")
        pq.write_table(table.set_column(i, table.schema.field("action"), column), file)
    return SimpleNamespace(repo_id="local/synthetic", root=dst)


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _env(probe_dir: Path, **extra: str) -> dict[str, str]:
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
        **extra,
    )
    env.pop("ACCELERATE_USE_CPU", None)
    return env


def launch(tmp: Path, name: str, recipe: Path, args: list[str], **env: str) -> list[dict]:
    """``accelerate launch`` the driver on 2 CPU ranks; every rank's probe record, by rank."""
    probe_dir = tmp / f"probe_{name}"
    probe_dir.mkdir()
    driver = tmp / "nonfinite_driver.py"
    driver.write_text(DRIVER)
    cmd = [str(ACCELERATE), "launch", "--config_file", str(recipe), str(driver), *args]
    proc = subprocess.run(
        cmd, cwd=REPO, env=_env(probe_dir, **env), capture_output=True, text=True, timeout=LAUNCH_TIMEOUT_S
    )
    (tmp / f"{name}.log").write_text(proc.stdout + proc.stderr)
    assert proc.returncode == 0, f"{name} failed ({proc.returncode}):\n{(proc.stdout + proc.stderr)[-6000:]}"
    records = [json.loads(p.read_text()) for p in sorted(probe_dir.glob("rank*.json"))]
    assert len(records) == 2, f"expected one probe file per rank, got {len(records)}"
    for r in records:  # JSON keys are strings
        for key in ("indices", "skipped", "digests"):
            r[key] = {int(k): v for k, v in r[key].items()}
    return records


def bad_step_and_rank(ranks: list[dict], frame: int) -> tuple[int, int, int]:
    """Where ``frame`` was drawn: (step, rank, micro-batch); micro-batches hold one sample."""
    found = [
        (step, r["rank"], idx.index(frame))
        for r in ranks
        for step, idx in r["indices"].items()
        if frame in idx
    ]
    assert len(found) == 1, f"frame {frame} drawn {len(found)} times: {found}"
    assert all(len(idx) == 2 for r in ranks for idx in r["indices"].values())  # 2 micro-batches of 1
    return found[0]


# ----------------------------------------------------------------- units
def test_screen_names_the_bad_samples_by_source_and_frame_and_zeroes_them():
    raw = {
        "index": torch.tensor([40, 41, 42]),
        "source_index": torch.tensor([0, 1, 1]),
    }
    action = torch.zeros(3, 4, 2)
    action[1, 2, 0] = float("nan")
    state = torch.zeros(3, 5)
    state[2, 1] = float("inf")
    batch = {"action": action, "observation.state": state, "index": raw["index"], "task": ["a", "b", "c"]}
    health = StepHealth()
    clean = health.screen(batch, raw, micro=1, source_names=["libero_10", "bridge"])
    assert health.data_bad and health.bad_keys == ["action", "observation.state"]
    assert health.bad_samples == [
        {"source_index": 1, "source": "bridge", "index": 41, "keys": ["action"], "micro_batch": 1},
        {"source_index": 1, "source": "bridge", "index": 42, "keys": ["observation.state"], "micro_batch": 1},
    ]
    assert torch.isfinite(clean["action"]).all() and torch.isfinite(clean["observation.state"]).all()
    assert torch.isnan(batch["action"][1, 2, 0])  # the caller's batch is not modified
    assert format_sample(health.bad_samples[0]) == "source 'bridge' frame 41 (action)"

    # No mixture: only the frame index; a finite batch is returned as it is.
    plain = StepHealth()
    plain.screen(dict(batch), {"index": raw["index"]}, micro=0)
    assert [s["index"] for s in plain.bad_samples] == [41, 42]
    assert all("source" not in s for s in plain.bad_samples)
    fine = {"action": torch.ones(3, 2), "index": raw["index"]}
    assert StepHealth().screen(fine, raw, micro=0) is fine
    assert StepHealth.loss_bad([torch.tensor(1.0), torch.tensor(float("nan"))])
    assert StepHealth.grad_bad(float("inf")) and not StepHealth.grad_bad(None)


def test_max_consecutive_skips_is_validated():
    TrainerConfig().validate()
    assert TrainerConfig().max_consecutive_skips == 10
    with pytest.raises(TrainerSetupError, match="max_consecutive_skips"):
        TrainerConfig(max_consecutive_skips=0).validate()


def test_a_checkpoint_of_non_finite_weights_is_refused():
    acc = SimpleNamespace(unwrap_model=lambda m: m, num_processes=1, device=torch.device("cpu"))
    model = torch.nn.Linear(3, 2)
    check_finite_weights(acc, model, step=4)
    with torch.no_grad():
        model.weight[0, 0] = float("nan")
    with pytest.raises(NonFiniteTrainingError, match="step 4"):
        check_finite_weights(acc, model, step=4)


# ----------------------------------------------- single process: the stop
def test_a_run_of_all_nan_frames_stops_with_exit_status_non_finite_and_last_intact(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset, capsys
):
    """Two good steps (checkpoint 2), then resumed onto a dataset whose every action is NaN:
    steps 3 and 4 are skipped, the run stops (limit 2) and ``last`` still is step 2's state."""
    out = tmp_path / "out"
    assert main(tiny_train_args(tiny_tokenizer_dir, synthetic_dataset, out, steps=2, save_freq=2)) == 0
    last = out / "checkpoints" / "last"
    good = (last / "pretrained_model" / "model.safetensors").read_bytes()

    all_nan = nan_copy(synthetic_dataset.root, tmp_path / "all_nan", range(20))
    status = main(
        [
            "--resume=true",
            f"--output_dir={out}",
            "--steps=6",
            f"--dataset.root={all_nan.root}",
            "--trainer.max_consecutive_skips=2",
        ]
    )
    err = capsys.readouterr().err
    assert status == ExitStatus.NON_FINITE
    assert "error: 2 optimisation steps in a row were skipped (steps 3-4" in err
    assert "non-finite batch values" in err and "checkpoints/000002" in err

    assert os.readlink(last) == "000002"
    assert json.loads((last / "trainer_state.json").read_text())["step"] == 2
    assert (last / "pretrained_model" / "model.safetensors").read_bytes() == good
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    policy = PI05LayerRoutePolicy.from_pretrained(last / "pretrained_model")
    assert all(torch.isfinite(p).all() for p in policy.parameters())

    records = read_jsonl(out / "metrics.jsonl")
    skips = [r for r in records if "skipped_steps" in r]
    assert [(r["step"], r["skipped_steps"], r["skipped_in_a_row"]) for r in skips] == [(3, 1, 1), (4, 2, 2)]
    for r in skips:
        assert r["skip_reasons"] == ["non-finite batch values"] and r["bad_keys"] == ["action"]
        assert len(r["bad_samples"]) == 2 and all(s["keys"] == ["action"] for s in r["bad_samples"])
    assert [r["step"] for r in records if "loss" in r] == [1, 2]  # skipped steps are not averaged in


# -------------------------------------------------- DDP: one bad frame
@dataclass
class DDPRuns:
    tmp: Path
    bad: list[dict]
    forced: list[dict]
    step: int
    rank: int
    micro: int


@pytest.fixture(scope="module")
def ddp_runs(tmp_path_factory, tiny_tokenizer_dir, synthetic_dataset) -> DDPRuns:
    tmp = tmp_path_factory.mktemp("nonfinite_ddp")
    recipe = RECIPES / "cpu_ddp_2proc.yaml"
    bad_data = nan_copy(synthetic_dataset.root, tmp / "bad_frame", [BAD_FRAME])

    def args(dataset, out):
        extra = [f"--trainer.recipe={recipe}", *ACCUMULATE]
        return tiny_train_args(tiny_tokenizer_dir, dataset, out, steps=STEPS, save_freq=STEPS, extra=extra)

    bad = launch(tmp, "bad_frame", recipe, args(bad_data, tmp / "bad_out"))
    step, rank, micro = bad_step_and_rank(bad, BAD_FRAME)
    # Clean data; the other rank's loss is NaN at the same step.
    forced = launch(
        tmp,
        "forced",
        recipe,
        args(synthetic_dataset, tmp / "forced_out"),
        NAN_LOSS_STEP=str(step),
        NAN_LOSS_RANK=str(1 - rank),
    )
    return DDPRuns(tmp, bad, forced, step, rank, micro)


@pytest.mark.slow
def test_ddp_bad_frame_skips_that_step_on_both_ranks(ddp_runs):
    k = ddp_runs.step
    for r in ddp_runs.bad:
        assert r["world_size"] == r["group_world_size"] == 2 and r["strategy"] == "ddp"
        assert r["accumulation"] == 2
        assert [s for s, skipped in r["skipped"].items() if skipped] == [k]
        assert r["skipped_steps"] == 1
        # Step k left the weights as they were; every other step changed them.
        before = r["digests"].get(k - 1, r["params_start"])
        assert r["digests"][k] == before
        changed = [
            s for s in range(1, STEPS + 1) if r["digests"][s] != r["digests"].get(s - 1, r["params_start"])
        ]
        assert changed == [s for s in range(1, STEPS + 1) if s != k]
    r0, r1 = ddp_runs.bad
    assert r0["params_end"] == r1["params_end"]


def test_ddp_skip_is_logged_with_the_frame_to_blame(ddp_runs):
    records = read_jsonl(ddp_runs.tmp / "bad_out" / "metrics.jsonl")
    skips = [r for r in records if "skipped_steps" in r]
    assert len(skips) == 1
    skip = skips[0]
    assert skip["step"] == ddp_runs.step and skip["skipped_steps"] == 1 and skip["skipped_in_a_row"] == 1
    assert skip["skip_reasons"] == ["non-finite batch values"] and skip["bad_keys"] == ["action"]
    assert skip["bad_samples"] == [
        {"index": BAD_FRAME, "keys": ["action"], "micro_batch": ddp_runs.micro, "rank": ddp_runs.rank}
    ]
    assert sorted(r["step"] for r in records if "loss" in r) == [
        s for s in range(1, STEPS + 1) if s != ddp_runs.step
    ]
    log = (ddp_runs.tmp / "bad_frame.log").read_text()
    assert f"step {ddp_runs.step} skipped, no update: non-finite batch values (on 1 of 2 ranks)" in log
    assert f"frame {BAD_FRAME} (action)" in log


def test_ddp_weights_equal_a_clean_run_that_skips_the_same_step(ddp_runs):
    """See the module docstring: the clean run skips step k because one rank's loss is NaN."""
    k = ddp_runs.step
    for bad, forced in zip(ddp_runs.bad, ddp_runs.forced, strict=True):
        assert [s for s, skipped in forced["skipped"].items() if skipped] == [k]
        assert forced["indices"] == bad["indices"]
        assert forced["digests"] == bad["digests"]
        assert forced["params_end"] == bad["params_end"]
    skip = [r for r in read_jsonl(ddp_runs.tmp / "forced_out" / "metrics.jsonl") if "skipped_steps" in r]
    assert len(skip) == 1 and skip[0]["bad_samples"] == []
    assert "non-finite loss" in skip[0]["skip_reasons"]  # the NaN loss rank ...
    assert "non-finite gradient norm" in skip[0]["skip_reasons"]  # ... and the all-reduced gradients
    ckpt = ddp_runs.tmp / "bad_out" / "checkpoints" / "last"
    assert json.loads((ckpt / "trainer_state.json").read_text())["skipped_steps"] == 1


# ------------------------------------------------ DeepSpeed ZeRO-2 (CPU)
@pytest.mark.slow
def test_deepspeed_zero2_bad_frame_skips_inside_the_engine_on_both_ranks(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset
):
    """DeepSpeed steps inside backward(): the bad rank's NaN loss trips the engine's own
    overflow check, which skips the update (and its schedule) on both ranks."""
    recipe = RECIPES / "cpu_zero2_2proc.yaml"
    bad_data = nan_copy(synthetic_dataset.root, tmp_path / "bad_frame", [BAD_FRAME])
    extra = [f"--trainer.recipe={recipe}", *ACCUMULATE]
    args = tiny_train_args(
        tiny_tokenizer_dir, bad_data, tmp_path / "out", steps=STEPS, save_freq=STEPS, extra=extra
    )
    ranks = launch(tmp_path, "zero2", recipe, args)
    k, rank, micro = bad_step_and_rank(ranks, BAD_FRAME)
    for r in ranks:
        assert r["world_size"] == r["group_world_size"] == 2 and r["zero_stage"] == 2
        assert [s for s, skipped in r["skipped"].items() if skipped] == [k]
        assert r["engine_skipped_steps"] == 1 and r["skipped_steps"] == 1
        assert r["digests"][k] == r["digests"].get(k - 1, r["params_start"])
        assert r["params_end"] != r["params_start"]
    assert ranks[0]["params_end"] == ranks[1]["params_end"]
    skip = [r for r in read_jsonl(tmp_path / "out" / "metrics.jsonl") if "skipped_steps" in r]
    assert [s["step"] for s in skip] == [k]
    assert skip[0]["bad_samples"] == [
        {"index": BAD_FRAME, "keys": ["action"], "micro_batch": micro, "rank": rank}
    ]


# ------------------------------------- the stop under the launcher (2 ranks)
def test_repeated_skips_under_the_launcher_exit_non_finite_on_every_rank_without_an_abort(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset
):
    """Issue 22's must-show: the repeated-skip stop of 2 gloo ranks under ``accelerate launch``
    (:mod:`lerobot_layerroute.training.launch`) returns the documented status from the launcher,
    every rank exits with it, and no rank aborts in its teardown."""
    recipe = RECIPES / "cpu_ddp_2proc.yaml"
    all_nan = nan_copy(synthetic_dataset.root, tmp_path / "all_nan", range(20))
    extra = [f"--trainer.recipe={recipe}", "--trainer.max_consecutive_skips=2"]
    args = tiny_train_args(tiny_tokenizer_dir, all_nan, tmp_path / "out", steps=4, save_freq=4, extra=extra)
    cmd = [
        sys.executable,
        *("-m", "lerobot_layerroute.training.launch", "--config_file", str(recipe)),
        *("-m", "lerobot_layerroute.train", *args),
    ]
    proc = subprocess.run(
        cmd, cwd=REPO, env=two_rank_env(), capture_output=True, text=True, timeout=LAUNCH_TIMEOUT_S
    )
    output = proc.stdout + proc.stderr
    (tmp_path / "launch.log").write_text(output)
    assert proc.returncode == ExitStatus.NON_FINITE, output[-6000:]
    assert "non-finite batch values (on 2 of 2 ranks)" in output  # a world of 2 ranks, both bad
    assert output.count("error: 2 optimisation steps in a row were skipped (steps 1-2") == 2  # each rank
    # Each rank stops with status 5; a rank still shutting down when the launcher's agent sees the
    # other one exit is ended by the agent's SIGTERM (143); neither aborts (134 / -6).
    statuses = [int(s) for s in re.findall(r"launch: rank (?:0|1) exited with status (\d+)", output)]
    assert len(statuses) == 2 and 5 in statuses and set(statuses) <= {5, 143}, statuses
    for abort in ("SIGABRT", "Signal 6", "exitcode  : -6", "status 134", "Aborted"):
        assert abort not in output, output[-6000:]
    assert not (tmp_path / "out" / "checkpoints" / "last").exists()  # no step was good: no checkpoint
