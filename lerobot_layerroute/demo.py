"""End-to-end demo that learns, offline on a CPU: record Fetch, ``lerobot-train``, ``lerobot-eval``.

1. builds a tiny WordPiece tokenizer holding the instructions' words
   (:func:`lerobot_layerroute.fixtures.build_tiny_tokenizer`),
2. records 400 scripted-expert episodes of ``FetchReach-v4`` into a LeRobotDataset v3
   (:func:`lerobot_layerroute.envs.record.record_dataset`: a slow (0.25), slightly noisy
   proportional controller, about 11 frames per episode; the state without its velocity
   terms, ``--env.state_velocities=false``),
3. saves the untrained initialisation of a tiny ``pi05_layerroute`` with the dataset's
   normalisation (:func:`lerobot_layerroute.fixtures.save_initial_checkpoint`), the baseline,
4. trains ``pi05_layerroute`` (``preset=tiny``, chunk 5, 1500 steps of 32, lr 1e-3) with the
   unmodified ``lerobot-train``,
5. evaluates both checkpoints with the unmodified ``lerobot-eval --env.type=gymnasium_robotics
   --env.task=FetchReach-v4`` on the same 20 seeds (3 actions executed per chunk),
6. records the router's depth weights on dataset frames and plots the routing heatmap
   (:func:`routing_heatmap`, through :mod:`lerobot_layerroute.diagnostics.analyze`),

one function per stage (:func:`main` calls them in turn), streaming the commands' output
(:mod:`lerobot_layerroute.fixtures.commands`), then prints both success rates, the wall time and the
heatmap path (also written to ``demo_summary.json``). Every process runs with one torch
thread (``--num-threads``). Everything lives under ``--output-dir`` (default
``outputs/demo``), whose sub-folders are replaced on each run.

Measured on the 2-core CPU machine (one run, defaults): untrained 15 %, trained 95 %
success over 20 episodes, 8.9 minutes in all (training 6.5 of them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from lerobot_layerroute.fixtures import (
    OFFLINE_ENV,
    lerobot_eval_command,
    lerobot_train_command,
    parse_losses,
    run_streaming,
    subprocess_env,
)

if TYPE_CHECKING:
    from lerobot_layerroute.envs.record import RecordSummary

#: The task the demo learns.
DEMO_TASK = "FetchReach-v4"
#: Demo settings, chosen so that ``make demo`` ends in under 20 minutes on 2 CPU cores.
DEFAULTS = {
    "episodes": 400,
    "expert_max_speed": 0.25,
    "record_noise": 0.05,
    "post_success_steps": 3,
    "steps": 1500,
    "batch_size": 32,
    "lr": 1e-3,
    "chunk_size": 5,
    "n_action_steps": 3,
    "tokenizer_max_length": 32,
    "eval_episodes": 20,
    "eval_batch_size": 5,
    "num_threads": 1,
    # ``--seed`` of lerobot-train and lerobot-eval (``--seed`` of the demo seeds the recording).
    "lerobot_seed": 1000,
    "num_workers": 0,
    "heatmap_frames": 32,
}
#: ``--env.*`` flags of the demo's environment, for recording and evaluation alike: the Fetch
#: state without its velocity terms (behaviour cloning from velocities learns to continue
#: the current motion instead of heading for the goal).
DEMO_ENV_FLAGS = {"state_velocities": False}
#: Sub-folders of ``--output-dir`` that each run replaces.
STAGE_DIRS = ("tokenizer", "dataset", "untrained", "train", "eval_untrained", "eval_trained")


class StageError(RuntimeError):
    """A ``lerobot-*`` subprocess of the demo failed: ``returncode`` is the demo's exit code."""

    def __init__(self, returncode: int, message: str) -> None:
        super().__init__(message)
        self.returncode = returncode


@dataclass
class DemoRun:
    """Paths and settings shared by the demo's stages, and what the stages measured."""

    args: argparse.Namespace
    out: Path
    repo_id: str
    #: Environment of the ``lerobot-*`` subprocesses (offline, ``--num-threads`` threads).
    env: dict[str, str]
    started: float
    timings: dict[str, float] = field(default_factory=dict)

    def dir(self, name: str) -> Path:
        return self.out / name

    @property
    def checkpoint(self) -> Path:
        """The trained ``pretrained_model`` directory of ``lerobot-train``."""
        return self.dir("train") / "checkpoints" / "last" / "pretrained_model"

    def policy_config(self) -> dict[str, int]:
        """The ``pi05_layerroute`` fields of the untrained and the trained checkpoint alike."""
        return {k: DEFAULTS[k] for k in ("chunk_size", "n_action_steps", "tokenizer_max_length")}

    def env_args(self) -> list[str]:
        """The ``--env.*`` flags of ``lerobot-eval`` (the recording's environment)."""
        flags = [f"--env.task={self.args.task}"]
        return flags + [f"--env.{k}={str(v).lower()}" for k, v in DEMO_ENV_FLAGS.items()]


def routing_heatmap(
    checkpoint: Path,
    *,
    dataset_root: Path,
    repo_id: str,
    out_path: Path,
    num_samples: int = DEFAULTS["heatmap_frames"],
    suite: str = DEMO_TASK,
) -> tuple[Path, str]:
    """Plot the router's depth weights of ``checkpoint`` on ``num_samples`` dataset frames.

    Loads the policy as LeRobot does (``PreTrainedConfig.from_pretrained`` and
    ``get_policy_class(config.type)``, any routed policy type), runs ``predict_action_chunk``
    on evenly spaced frames (preprocessed by the checkpoint's own pipeline) with
    :func:`~lerobot_layerroute.diagnostics.analyze.collect_weights`, every frame in the one
    suite ``suite``, aggregates the alphas of every denoising pass with
    :func:`~lerobot_layerroute.diagnostics.aggregate_routing` on the policy's layout
    (:func:`~lerobot_layerroute.diagnostics.analyze.layout_for`) and writes
    :func:`~lerobot_layerroute.diagnostics.plot_routing_heatmap`. Returns (png path, summary).
    """
    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from torch.utils.data import Subset

    from lerobot_layerroute.diagnostics import aggregate_routing, plot_routing_heatmap
    from lerobot_layerroute.diagnostics.analyze import collect_weights, layout_for
    from lerobot_layerroute.plugin import register_plugins

    register_plugins()
    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    config.device = "cpu"
    policy = get_policy_class(config.type).from_pretrained(str(checkpoint), config=config)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset(repo_id, root=dataset_root)
    indices = torch.linspace(0, len(dataset) - 1, min(num_samples, len(dataset))).long().tolist()
    one_suite = {suite: {"episodes": range(dataset.meta.total_episodes)}}
    torch.manual_seed(0)
    weights = collect_weights(policy, preprocessor, Subset(dataset, indices), one_suite, progress=False)
    report = aggregate_routing(weights, layout_for(policy))
    path = plot_routing_heatmap(
        report, out_path, title=f"{suite}: routing over VLM layers ({len(indices)} frames)"
    )
    return Path(path), report.summary()


def _eval_success(eval_dir: Path) -> dict:
    return json.loads((eval_dir / "eval_info.json").read_text())["overall"]


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="lerobot-layerroute-demo",
        description=f"Offline CPU demo on {DEMO_TASK}: record scripted-expert episodes, train a tiny "
        "pi05_layerroute with lerobot-train, evaluate it and its untrained initialisation with "
        "lerobot-eval --env.type=gymnasium_robotics, plot the routing heatmap.",
    )
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/demo"), help="default: outputs/demo")
    parser.add_argument("--task", default=DEMO_TASK, help=f"a Fetch task id (default: {DEMO_TASK})")
    parser.add_argument(
        "--episodes", type=int, default=DEFAULTS["episodes"], help="expert episodes to record"
    )
    parser.add_argument("--steps", type=int, default=DEFAULTS["steps"], help="lerobot-train steps")
    parser.add_argument(
        "--batch-size", type=int, default=DEFAULTS["batch_size"], help="lerobot-train batch size"
    )
    parser.add_argument(
        "--lr", type=float, default=DEFAULTS["lr"], help="learning rate (both parameter groups)"
    )
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=DEFAULTS["eval_episodes"],
        help="lerobot-eval episodes per policy",
    )
    parser.add_argument(
        "--eval-batch-size", type=int, default=DEFAULTS["eval_batch_size"], help="vectorised envs"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the recorded episodes (default: 0)")
    parser.add_argument(
        "--num-threads",
        type=int,
        default=DEFAULTS["num_threads"],
        help="torch/OpenMP threads per process (default: 1; on a shared 2-core machine two threads "
        "can run an order of magnitude slower when another process takes a core)",
    )
    args = parser.parse_args(argv)
    for name in ("episodes", "steps", "batch_size", "eval_episodes", "eval_batch_size", "num_threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def setup(args: argparse.Namespace) -> DemoRun:
    """Offline, ``--num-threads`` threads in this process and the subprocesses; fresh sub-folders."""
    os.environ.update(OFFLINE_ENV)  # also for the in-process recording
    threads = {"OMP_NUM_THREADS": str(args.num_threads), "MKL_NUM_THREADS": str(args.num_threads)}
    os.environ.update(threads)
    started = time.monotonic()
    out = args.output_dir.resolve()
    for name in STAGE_DIRS:
        if (out / name).exists():
            shutil.rmtree(out / name)
    out.mkdir(parents=True, exist_ok=True)
    import torch

    torch.set_num_threads(args.num_threads)
    repo_id = "local/" + args.task.lower().replace("-", "_")
    return DemoRun(args=args, out=out, repo_id=repo_id, env=subprocess_env(threads), started=started)


def build_tokenizer(run: DemoRun) -> Path:
    """Stage 1: the tiny tokenizer, holding the words of every task's instruction."""
    from lerobot_layerroute.fixtures import build_tiny_tokenizer
    from lerobot_layerroute.fixtures.datasets import gymnasium_robotics_instructions

    print(f"[demo] building the tiny tokenizer in {run.dir('tokenizer')}", flush=True)
    return build_tiny_tokenizer(run.dir("tokenizer"), texts=gymnasium_robotics_instructions())


def record(run: DemoRun) -> RecordSummary:
    """Stage 2: the scripted expert's episodes; returns the recording's summary."""
    from lerobot_layerroute.envs import GymnasiumRoboticsEnv
    from lerobot_layerroute.envs.record import RecordConfig, record_dataset

    args = run.args
    print(
        f"[demo] recording {args.episodes} scripted-expert {args.task} episodes into {run.dir('dataset')}",
        flush=True,
    )
    t = time.monotonic()
    _, summary = record_dataset(
        RecordConfig(
            env=GymnasiumRoboticsEnv(task=args.task, **DEMO_ENV_FLAGS),
            root=run.dir("dataset"),
            repo_id=run.repo_id,
            num_episodes=args.episodes,
            seed=args.seed,
            noise=DEFAULTS["record_noise"],
            max_speed=DEFAULTS["expert_max_speed"],
            post_success_steps=DEFAULTS["post_success_steps"],
        )
    )
    run.timings["record"] = time.monotonic() - t
    print(f"[demo] dataset: {summary}", flush=True)
    return summary


def save_untrained(run: DemoRun) -> Path:
    """Stage 3: the untrained initialisation with the dataset's normalisation (the baseline)."""
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    print(f"[demo] saving the untrained initialisation in {run.dir('untrained')}", flush=True)
    return save_initial_checkpoint(
        run.dir("untrained"),
        dataset_root=run.dir("dataset"),
        repo_id=run.repo_id,
        tokenizer_dir=run.dir("tokenizer"),
        seed=DEFAULTS["lerobot_seed"],
        **run.policy_config(),
    )


def train(run: DemoRun) -> str:
    """Stage 4: ``lerobot-train``; returns its output (raises :class:`StageError`)."""
    args = run.args
    cmd = lerobot_train_command(
        dataset_root=run.dir("dataset"),
        tokenizer_dir=run.dir("tokenizer"),
        output_dir=run.dir("train"),
        steps=args.steps,
        batch_size=args.batch_size,
        repo_id=run.repo_id,
        log_freq=max(1, min(50, args.steps // 10)),
        num_workers=DEFAULTS["num_workers"],
        seed=DEFAULTS["lerobot_seed"],
        extra_args=[f"--policy.optimizer_lr={args.lr}"],
        **run.policy_config(),
    )
    print("[demo] $ " + " ".join(cmd), flush=True)
    log = run.out / "train.log"
    t = time.monotonic()
    rc, output = run_streaming(cmd, env=run.env, log_path=log)
    run.timings["train"] = time.monotonic() - t
    if rc != 0:
        raise StageError(rc, f"[demo] lerobot-train failed with exit code {rc}; full log: {log}")
    return output


def evaluate(run: DemoRun, name: str, policy_path: Path) -> dict:
    """Stage 5: ``lerobot-eval`` of one checkpoint; returns ``eval_info.json``'s ``overall``."""
    args = run.args
    cmd = lerobot_eval_command(
        policy_path=policy_path,
        output_dir=run.dir(f"eval_{name}"),
        n_episodes=args.eval_episodes,
        seed=DEFAULTS["lerobot_seed"],
        env_type="gymnasium_robotics",
        env_args=run.env_args(),
        batch_size=min(args.eval_batch_size, args.eval_episodes),
    )
    print("[demo] $ " + " ".join(cmd), flush=True)
    log = run.out / f"eval_{name}.log"
    t = time.monotonic()
    rc, _ = run_streaming(cmd, env=run.env, log_path=log)
    run.timings[f"eval_{name}"] = time.monotonic() - t
    if rc != 0:
        raise StageError(rc, f"[demo] lerobot-eval ({name}) failed with exit code {rc}; full log: {log}")
    return _eval_success(run.dir(f"eval_{name}"))


def plot_routing(run: DemoRun) -> tuple[Path, str]:
    """Stage 6: the trained checkpoint's routing heatmap on dataset frames."""
    print("[demo] recording routing weights on dataset frames", flush=True)
    return routing_heatmap(
        run.checkpoint,
        dataset_root=run.dir("dataset"),
        repo_id=run.repo_id,
        out_path=run.out / "routing_heatmap.png",
        suite=run.args.task,
    )


def report(
    run: DemoRun,
    recording: RecordSummary,
    results: dict[str, dict],
    train_output: str,
    heatmap: Path,
    routing_summary: str,
) -> dict:
    """Stage 7: write ``demo_summary.json`` and print the results; returns the summary."""
    args = run.args
    wall = time.monotonic() - run.started
    losses = parse_losses(train_output)
    checkpoint = run.checkpoint
    summary = {
        "task": args.task,
        "episodes": recording.episodes,
        "frames": recording.frames,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "eval_episodes": args.eval_episodes,
        "pc_success": {name: r["pc_success"] for name, r in results.items()},
        "loss_first_last": [losses[0], losses[-1]] if losses else None,
        "seconds": {**run.timings, "total": wall},
        "checkpoint": str(checkpoint),
        "routing_heatmap": str(heatmap),
    }
    (run.out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\n[demo] done in {wall:.0f} s ({wall / 60:.1f} min)")
    print(
        f"[demo] dataset:    {run.dir('dataset')}  (repo_id={run.repo_id}, "
        f"{recording.episodes} episodes, {recording.frames} frames)"
    )
    print(f"[demo] checkpoint: {checkpoint.resolve()}")
    if losses:
        print(f"[demo] train loss: first {losses[0]:.4f}, last {losses[-1]:.4f} ({len(losses)} log lines)")
    print(f"[demo] {args.task} success over {args.eval_episodes} episodes (lerobot-eval):")
    for name in ("untrained", "trained"):
        info = run.dir(f"eval_{name}") / "eval_info.json"
        print(f"[demo]   {name:>9}: {results[name]['pc_success']:5.1f}%   (eval info: {info})")
    print(f"[demo] routing heatmap: {heatmap}")
    print(f"[demo] summary: {run.out / 'demo_summary.json'}")
    print(
        "[demo] routing of the trained checkpoint (deficit, entropy and MDS against uniform routing "
        "over each bin's available candidates, 0 / 1 / 0 untrained; fixed K=6: the paper's formula as is):"
    )
    print(routing_summary)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    run = setup(_parse_args(argv))
    try:
        build_tokenizer(run)
        recording = record(run)
        untrained = save_untrained(run)
        train_output = train(run)
        results = {
            "untrained": evaluate(run, "untrained", untrained),
            "trained": evaluate(run, "trained", run.checkpoint),
        }
    except StageError as failure:
        print(failure, file=sys.stderr)
        return failure.returncode
    heatmap, routing_summary = plot_routing(run)
    report(run, recording, results, train_output, heatmap, routing_summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
