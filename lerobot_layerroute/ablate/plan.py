"""The study's runs, their directories, the command line of every stage and what is already done.

Layout under ``--output_dir``::

    runs/<run>/seed<seed>/          one per configuration and seed (<run>: Variant.run_name),
                                    shared by the tables studied in this directory
      train/                        lerobot-layerroute-train --output_dir (checkpoints/<step>/...)
      eval/<task>/eval_info.json    lerobot-eval --env.task=<task> of the final checkpoint
      analysis/<step>/routing_report.json   lerobot-layerroute-analyze of checkpoint <step>
      stages/<stage>.json           written when a stage finishes: its settings' fingerprint
      logs/<stage>.log              the full output of each command
    <table>/                        study.json (the resolved configuration), results.json,
                                    results.csv, results_per_seed.csv, results.md, figures/

A stage counts as done when its marker holds the fingerprint of the current settings
(:meth:`AblateConfig.fingerprint`); evaluations and analyses whose settings changed are run
again, a training run whose settings changed is an error (use another ``--output_dir``).
A training run with a complete checkpoint short of ``--steps`` resumes from its last
checkpoint (``--resume=true``); one without any complete checkpoint starts over.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from .config import AblateConfig, AblateConfigError
from .variants import VARIANTS, Variant

#: The module run for training when batch digests are on (lerobot-layerroute-train + one callback).
TRAIN_MODULE_WITH_DIGESTS = "lerobot_layerroute.ablate.trainer_entry"
TRAIN_MODULE = "lerobot_layerroute.train"


def console_script(name: str) -> str:
    """The console script ``name`` next to the running interpreter (else on PATH, else the bare name)."""
    candidate = Path(sys.executable).parent / name
    if candidate.exists():
        return str(candidate)
    return shutil.which(name) or name


@dataclass(frozen=True)
class Stage:
    """One command of a run: ``kind`` is ``train``, ``eval`` or ``analysis``; ``key`` names it."""

    kind: str
    key: str
    cmd: tuple[str, ...]
    #: For display: "resume from step 500", "(settings changed)", ...
    note: str = ""
    #: Work units for the time estimate (train: steps to run; eval: episodes; analysis: 1).
    units: float = 1.0


@dataclass(frozen=True)
class Run:
    """One (configuration, seed) of the study."""

    cfg: AblateConfig
    variant: Variant
    seed: int

    @property
    def name(self) -> str:
        return f"{self.variant.run_name}/seed{self.seed}"

    @property
    def root(self) -> Path:
        return Path(self.cfg.output_dir) / "runs" / self.variant.run_name / f"seed{self.seed}"

    @property
    def train_dir(self) -> Path:
        return self.root / "train"

    def eval_dir(self, task: str) -> Path:
        return self.root / "eval" / task

    def analysis_dir(self, step: int) -> Path:
        return self.root / "analysis" / f"{step:06d}"

    def marker(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json"

    def log_path(self, stage: str) -> Path:
        return self.root / "logs" / f"{stage}.log"

    # ------------------------------------------------------------------ checkpoints
    def checkpoints(self) -> dict[int, Path]:
        """Complete checkpoints (manifest written) by step: ``{step: .../pretrained_model}``."""
        root = self.train_dir / "checkpoints"
        if not root.is_dir():
            return {}
        found = {}
        for path in root.iterdir():
            if path.name.isdigit() and (path / "checkpoint.json").is_file():
                found[int(path.name)] = path / "pretrained_model"
        return dict(sorted(found.items()))

    def last_step(self) -> int | None:
        state = self.train_dir / "checkpoints" / "last" / "trainer_state.json"
        if not (self.train_dir / "checkpoints" / "last" / "checkpoint.json").is_file():
            return None
        try:
            return int(json.loads(state.read_text())["step"])
        except (OSError, ValueError, KeyError):
            return None

    def final_checkpoint(self) -> Path:
        return self.train_dir / "checkpoints" / "last" / "pretrained_model"

    # ------------------------------------------------------------------ markers
    def read_marker(self, stage: str) -> dict | None:
        try:
            return json.loads(self.marker(stage).read_text())
        except (OSError, ValueError):
            return None

    def done(self, stage: str, fingerprint: str) -> bool:
        marker = self.read_marker(stage)
        return marker is not None and marker.get("fingerprint") == fingerprint

    def mark(self, stage: str, fingerprint: str, **info) -> None:
        path = self.marker(stage)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"fingerprint": fingerprint, "finished": time.time(), **info}, indent=2))
        os.replace(tmp, path)


def runs(cfg: AblateConfig) -> list[Run]:
    """Every distinct (configuration, seed) of the table, seed-major (one seed's rows together)."""
    seen: set[tuple[str, int]] = set()
    out = []
    for seed in cfg.seeds:
        for name in cfg.table_spec.rows:
            variant = VARIANTS[name]
            if (variant.run_name, seed) in seen:
                continue
            seen.add((variant.run_name, seed))
            out.append(Run(cfg, variant, seed))
    return out


# ---------------------------------------------------------------------- command lines
def _env_threads(cfg: AblateConfig) -> dict[str, str]:
    if cfg.num_threads is None:
        return {}
    n = str(cfg.num_threads)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n}


def subprocess_env(cfg: AblateConfig) -> dict[str, str]:
    env = dict(os.environ)
    env.update(_env_threads(cfg))
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    return env


def train_launcher(cfg: AblateConfig) -> list[str]:
    module = TRAIN_MODULE_WITH_DIGESTS if cfg.batch_digests else TRAIN_MODULE
    if cfg.recipe is None:
        return [sys.executable, "-m", module]
    accelerate = os.environ.get("ACCELERATE") or console_script("accelerate")
    extra = os.environ.get("ACCELERATE_ARGS", "").split()
    return [
        accelerate,
        "launch",
        "--config_file",
        cfg.recipe,
        *extra,
        "-m",
        module,
        f"--trainer.recipe={cfg.recipe}",
    ]


def train_command(run: Run, resume: bool = False) -> list[str]:
    cfg = run.cfg
    cmd = [
        *train_launcher(cfg),
        f"--policy.type={cfg.policy}",
        *run.variant.train_flags(),
        f"--dataset.repo_id={cfg.dataset.repo_id}",
    ]
    if cfg.dataset.root is not None:
        cmd.append(f"--dataset.root={cfg.dataset.root}")
    cmd += [f"--steps={cfg.steps}", f"--save_freq={cfg.resolved_save_freq}"]
    if cfg.batch_size is not None:
        cmd.append(f"--batch_size={cfg.batch_size}")
    cmd += [f"--seed={run.seed}"]
    if cfg.data_seed is not None:
        cmd.append(f"--trainer.data_seed={cfg.data_seed}")
    # Every saved checkpoint is analysed: keep them all (a --train.trainer.keep_last_checkpoints wins).
    cmd += [
        "--trainer.keep_last_checkpoints=0",
        f"--job_name=ablate_{run.variant.run_name}_seed{run.seed}",
        *cfg.train_args,
        f"--output_dir={run.train_dir}",
    ]
    if resume:
        cmd.append("--resume=true")
    return cmd


def dataset_state_dim(cfg: AblateConfig) -> int | None:
    """``observation.state`` size of the training dataset (None when it is not on disk)."""
    if cfg.dataset.root is None:
        return None
    try:
        info = json.loads((Path(cfg.dataset.root) / "meta" / "info.json").read_text())
        return int(info["features"]["observation.state"]["shape"][0])
    except (OSError, ValueError, KeyError, IndexError):
        return None


def _predicted_state_dim(cfg: AblateConfig) -> int | None:
    """Before the dataset exists (a dry run): the largest state of the tasks, as the recorder pads."""
    from lerobot_layerroute.envs import get_task

    velocities = not any(a.replace(" ", "") == "--env.state_velocities=false" for a in cfg.eval_args)
    try:
        return max(get_task(t).state_size(velocities) for t in cfg.tasks)
    except ValueError:
        return None


def _gym_env_has(field_name: str) -> bool:
    import dataclasses

    from lerobot_layerroute.envs import GymnasiumRoboticsEnv

    return field_name in {f.name for f in dataclasses.fields(GymnasiumRoboticsEnv)}


def env_flags(cfg: AblateConfig, task: str) -> list[str]:
    """``--env.*`` of one task's evaluation.

    For ``gymnasium_robotics`` the state is zero-padded to the dataset's state size
    (``--env.state_pad_to``, as ``lerobot-layerroute-record`` padded it for several tasks)
    unless ``--eval.env.state_pad_to`` is given.
    """
    flags = [f"--env.type={cfg.env.type}", f"--env.task={task}"]
    if cfg.env.type == "gymnasium_robotics" and not any(
        a.startswith("--env.state_pad_to") for a in cfg.eval_args
    ):
        dim = dataset_state_dim(cfg)
        if dim is None:
            dim = _predicted_state_dim(cfg)
        if dim is not None and _gym_env_has("state_pad_to"):
            flags.append(f"--env.state_pad_to={dim}")
    return flags


def eval_command(run: Run, task: str) -> list[str]:
    cfg = run.cfg
    return [
        console_script("lerobot-eval"),
        f"--policy.path={run.final_checkpoint()}",
        *env_flags(cfg, task),
        f"--eval.n_episodes={cfg.eval_episodes}",
        f"--eval.batch_size={cfg.eval_batch_size}",
        f"--seed={cfg.eval_seed}",
        *cfg.eval_args,
        f"--output_dir={run.eval_dir(task)}",
    ]


def suites_file(cfg: AblateConfig) -> Path | None:
    """The analysis suites: ``--analysis_suites``, else one per gymnasium-robotics task."""
    if cfg.analysis_suites is not None:
        return Path(cfg.analysis_suites)
    if cfg.env.type != "gymnasium_robotics" or not cfg.tasks:
        return None
    return Path(cfg.output_dir) / "analysis_suites.json"


def write_suites_file(cfg: AblateConfig) -> None:
    path = suites_file(cfg)
    if path is None or cfg.analysis_suites is not None:
        return
    from lerobot_layerroute.envs import get_task

    suites = {task: {"tasks": [get_task(task).instruction]} for task in cfg.tasks}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(suites, indent=2))


def analysis_command(run: Run, step: int, checkpoint: Path) -> list[str]:
    cfg = run.cfg
    cmd = [
        console_script("lerobot-layerroute-analyze"),
        f"--policy-path={checkpoint}",
        f"--dataset-repo-id={cfg.dataset.repo_id}",
    ]
    if cfg.dataset.root is not None:
        cmd.append(f"--dataset-root={cfg.dataset.root}")
    suites = suites_file(cfg)
    if suites is not None:
        cmd.append(f"--suites={suites}")
    cmd += [
        f"--max-samples={cfg.analysis_samples}",
        *cfg.analyze_args,
        f"--output-dir={run.analysis_dir(step)}",
    ]
    return cmd


# ---------------------------------------------------------------------- what is left
def train_stage(run: Run) -> Stage | None:
    """The training command still to run (None: done), resuming a half-finished run."""
    cfg = run.cfg
    fp = cfg.fingerprint("train")
    started = run.read_marker("train.started")
    if started is not None and started.get("fingerprint") != fp and run.train_dir.exists():
        raise AblateConfigError(
            f"{run.train_dir} was trained with other settings (policy, dataset, budget or --train.* "
            "flags changed since). Use another --output_dir, or delete that run to train it again."
        )
    last = run.last_step()
    if run.done("train", fp) and last is not None and last >= cfg.steps:
        return None
    if last is not None and last >= cfg.steps:
        return None  # finished, the marker was not written yet
    if last is not None:
        return Stage(
            "train",
            "train",
            tuple(train_command(run, resume=True)),
            f"resume from step {last}",
            units=cfg.steps - last,
        )
    note = "start over (no complete checkpoint)" if run.train_dir.exists() else ""
    return Stage("train", "train", tuple(train_command(run)), note, units=cfg.steps)


def eval_stages(run: Run) -> Iterator[Stage]:
    cfg = run.cfg
    fp = cfg.fingerprint("eval")
    for task in cfg.tasks:
        key = f"eval_{task}"
        if run.done(key, fp) and (run.eval_dir(task) / "eval_info.json").is_file():
            continue
        note = "settings changed" if run.read_marker(key) is not None else ""
        yield Stage("eval", key, tuple(eval_command(run, task)), note, units=cfg.eval_episodes)


def analysis_steps(run: Run, predicted: bool = False) -> dict[int, Path]:
    """The checkpoints to analyse by step (``predicted``: those the budget will save)."""
    cfg = run.cfg
    if predicted:
        steps = cfg.checkpoint_steps()
        found = {s: run.train_dir / "checkpoints" / f"{s:06d}" / "pretrained_model" for s in steps}
        found.update(run.checkpoints())
    else:
        found = run.checkpoints()
    if cfg.analysis_checkpoints == "last" and found:
        last = max(found)
        found = {last: found[last]}
    return found


def analysis_stages(run: Run, predicted: bool = False) -> Iterator[Stage]:
    cfg = run.cfg
    if not run.variant.routed:
        return
    fp = cfg.fingerprint("analysis")
    for step, ckpt in analysis_steps(run, predicted).items():
        key = f"analysis_{step:06d}"
        if run.done(key, fp) and (run.analysis_dir(step) / "routing_report.json").is_file():
            continue
        yield Stage("analysis", key, tuple(analysis_command(run, step, ckpt)), f"step {step}")
