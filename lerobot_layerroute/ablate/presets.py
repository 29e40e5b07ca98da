"""``--preset=fetch_tiny``: the ablation study that runs on a CPU (``make study``).

Three Fetch tasks with scripted experts (Reach, Push, PickAndPlace), each with its own
instruction, recorded into one dataset by ``lerobot-layerroute-record --env.task=A,B,C`` (the
states zero-padded to the largest, ``--env.state_pad_to``), and a tiny policy with a local
tokenizer, both built under ``<output_dir>/data`` when missing; the policy settings are the
demo's (:mod:`lerobot_layerroute.demo`: chunk 5, 3 actions executed, lr 1e-3, the Fetch state
without its velocity terms, one torch thread per process).

The defaults below are study flags placed *before* the command line's, so every one of them
can be overridden (``--steps=300``, ``--seeds=7``, ``--dataset.repo_id=...``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .config import AblateConfig

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")
FETCH_REPO_ID = "local/fetch3"

#: Budget of ``make study``: components x 2 seeds, two runs at a time with one thread each: 8
#: trainings of 1000 steps of 32, 24 evaluations of 20 episodes, the analyses of every 250-step
#: checkpoint, 40 recorded episodes per task (measured wall time: README "Ablations").
FETCH_TINY_STUDY = [
    "--env.type=gymnasium_robotics",
    f"--env.tasks={','.join(FETCH_TASKS)}",
    "--long_task=FetchPickAndPlace-v4",
    "--seeds=7,42",
    "--data_seed=0",  # one data order for both seeds
    "--steps=1000",
    "--batch_size=32",
    "--save_freq=250",
    "--eval_episodes=20",
    "--eval_batch_size=5",
    "--analysis_samples=96",
    "--record_episodes=40",
    "--jobs=2",
    "--num_threads=1",
]
#: ``lerobot-layerroute-record`` settings: the demo's slow, slightly noisy expert (0.5: every
#: Push / PickAndPlace attempt succeeds within the 50-step limit).
FETCH_RECORD = ["--env.state_velocities=false", "--max_speed=0.5", "--noise=0.05", "--post_success_steps=3"]
#: The demo's policy and optimiser settings (``lerobot_layerroute.demo.DEFAULTS``).
TINY_TRAIN = [
    "--policy.preset=tiny",
    "--policy.chunk_size=5",
    "--policy.n_action_steps=3",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.optimizer_lr=1e-3",
    "--wandb.enable=false",
    "--num_workers=0",
    "--log_freq=50",
    "--trainer.progress_bar=false",
]
#: Synchronous envs: on a CPU, async workers only add start-up time (38 s vs 89 s for 20 episodes).
TINY_EVAL = ["--policy.device=cpu", "--env.state_velocities=false", "--eval.use_async_envs=false"]
TINY_ANALYZE = ["--device=cpu"]


def preset_study_defaults(preset: str) -> list[str]:
    if preset == "fetch_tiny":
        return list(FETCH_TINY_STUDY)
    raise ValueError(f"Unknown preset {preset!r}.")


def data_dir(cfg: AblateConfig) -> Path:
    return Path(cfg.output_dir) / "data"


def tokenizer_dir(cfg: AblateConfig) -> Path:
    """The local tokenizer (pi0.5) or tiny Qwen3-VL processor (StarVLA) of the preset."""
    name = "qwen3_vl" if cfg.policy.startswith("starvla") else "tokenizer"
    return data_dir(cfg) / name


def apply_preset(cfg: AblateConfig) -> None:
    """Fill the dataset and the pass-through defaults of ``cfg.preset`` (explicit flags win)."""
    if cfg.preset != "fetch_tiny" or cfg.output_dir is None:
        return
    if cfg.dataset.repo_id is None:
        cfg.dataset.repo_id = FETCH_REPO_ID
        cfg.dataset.root = data_dir(cfg) / "fetch3"
    train = [*TINY_TRAIN, f"--policy.tokenizer_name={tokenizer_dir(cfg)}"]
    if cfg.policy.startswith("pi05"):
        train.append("--policy.tokenizer_max_length=32")
    cfg.train_args = [*train, *cfg.train_args]
    cfg.eval_args = [*TINY_EVAL, *cfg.eval_args]
    cfg.analyze_args = [*TINY_ANALYZE, *cfg.analyze_args]


def instructions() -> list[str]:
    """Every gymnasium-robotics instruction (the tokenizer's vocabulary)."""
    from lerobot_layerroute.envs.tasks import TASKS

    return sorted({spec.instruction for spec in TASKS.values()})


def record_command(cfg: AblateConfig) -> list[str]:
    from .plan import console_script

    return [
        console_script("lerobot-layerroute-record"),
        f"--env.task={','.join(cfg.tasks)}",
        *FETCH_RECORD,
        f"--root={cfg.dataset.root}",
        f"--repo_id={cfg.dataset.repo_id}",
        f"--num_episodes={cfg.record_episodes}",
        "--seed=0",
        "--image_format=image",
    ]


def prepare(cfg: AblateConfig, env: dict[str, str], log) -> None:
    """Build the tokenizer and record the dataset of the preset when they are missing."""
    if cfg.preset != "fetch_tiny":
        return
    tok = tokenizer_dir(cfg)
    if cfg.dry_run:
        log(f"[ablate] (dry run) tokenizer: {tok}{' (exists)' if tok.is_dir() else ' (to build)'}")
    elif not (tok / "tokenizer_config.json").is_file() and not (tok / "preprocessor_config.json").is_file():
        log(f"[ablate] building the local tokenizer in {tok}")
        if tok.exists():
            shutil.rmtree(tok)
        if cfg.policy.startswith("starvla"):
            from lerobot_layerroute.fixtures import build_tiny_qwen3_vl

            build_tiny_qwen3_vl(tok, vocab_texts=instructions(), save_weights=False)
        else:
            from lerobot_layerroute.fixtures import build_tiny_tokenizer

            build_tiny_tokenizer(tok, texts=instructions())
    root = Path(cfg.dataset.root) if cfg.dataset.root is not None else None
    if root is None or root != data_dir(cfg) / "fetch3":
        return  # a dataset of the user's
    cmd = record_command(cfg)
    if (root / "meta" / "info.json").is_file():
        return
    if cfg.dry_run:
        log("[ablate] (dry run) record the dataset:\n  $ " + " ".join(cmd))
        return
    if root.exists():
        shutil.rmtree(root)  # an interrupted recording
    root.parent.mkdir(parents=True, exist_ok=True)
    log_path = data_dir(cfg) / "record.log"
    log(f"[ablate] recording {cfg.record_episodes} expert episodes of each of {', '.join(cfg.tasks)}")
    log("  $ " + " ".join(cmd) + f"\n  (log: {log_path})")
    with open(log_path, "w") as out:
        rc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, check=False).returncode
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(True)[-15:])
        print(tail, file=sys.stderr)
        raise RuntimeError(f"lerobot-layerroute-record failed (exit {rc}); full log: {log_path}")
