"""``lerobot-layerroute-ablate``'s configuration: the study's own flags plus three pass-through groups.

The study's flags (a draccus dataclass, LeRobot's ``--a.b=value`` style) fix what must be
equal across the rows of a table: the policy type, the seeds, the dataset, the training
budget (``--steps``, ``--batch_size``, ``--save_freq``) and the evaluation protocol
(``--env.*``, ``--eval_episodes``, ``--eval_seed``). Everything else goes through unchanged:

* ``--train.ARG=V``   -> ``--ARG=V`` of every ``lerobot-layerroute-train`` run
  (``--train.policy.preset=tiny``, ``--train.trainer.mixed_precision=bf16``, ...);
* ``--eval.ARG=V``    -> ``--ARG=V`` of every ``lerobot-eval`` run
  (``--eval.env.episode_length=100``, ``--eval.policy.device=cuda``, ...);
* ``--analyze.ARG=V`` -> ``--ARG=V`` of every ``lerobot-layerroute-analyze`` run (``--analyze.device=cuda``).

The flags the study sets itself (seed, output directory, routing switches, checkpoint and
env task, ...) are refused in the pass-through groups with the study flag to use instead.
List flags take ``a,b,c`` or ``[a,b,c]``. ``--dry-run`` is ``--dry_run=true``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .presets import PRESETS, Preset, get_preset, preset_study_defaults, tiny_tokenizer
from .variants import VARIANTS, Table, resolve_table

#: Flags of each pass-through group that the study sets itself -> the study flag to use.
TRAIN_OWNED: dict[str, str] = {
    "seed": "--seeds",
    "output_dir": "--output_dir",
    "steps": "--steps",
    "batch_size": "--batch_size",
    "save_freq": "--save_freq",
    "resume": "(the study resumes half-finished runs itself)",
    "config_path": "(the study resumes half-finished runs itself)",
    "policy.type": "--policy",
    "policy.path": "(every run trains from the policy type)",
    "policy.routing.router": "--table / --variants",
    "policy.routing.reread": "--table / --variants",
    "policy.routing.route": "--table / --variants",
    "dataset.repo_id": "--dataset.repo_id",
    "dataset.root": "--dataset.root",
    "trainer.recipe": "--recipe",
    "trainer.data_seed": "--data_seed",
    "dry-run": "--dry_run",
    "dry_run": "--dry_run",
}
EVAL_OWNED: dict[str, str] = {
    "policy.path": "(the study evaluates each run's final checkpoint)",
    "env.type": "--env.type",
    "env.task": "--env.tasks",
    "output_dir": "--output_dir",
    "seed": "--eval_seed",
    "eval.n_episodes": "--eval_episodes",
    "eval.batch_size": "--eval_batch_size",
}
ANALYZE_OWNED: dict[str, str] = {
    "policy-path": "(the study analyses each saved checkpoint)",
    "dataset-repo-id": "--dataset.repo_id",
    "dataset-root": "--dataset.root",
    "output-dir": "--output_dir",
    "max-samples": "--analysis_samples",
    "suites": "--analysis_suites",
}
PASS_THROUGH = {"train": TRAIN_OWNED, "eval": EVAL_OWNED, "analyze": ANALYZE_OWNED}
#: Fields given as lists (``a,b`` is accepted as well as ``[a,b]``).
LIST_FLAGS = ("seeds", "variants", "env.tasks", "stages")
STAGES = ("train", "eval", "analysis")

#: The LIBERO suites of the paper (Avg4), in the paper's column order, and their column names.
LIBERO_SUITES: dict[str, str] = {
    "libero_spatial": "Spatial",
    "libero_object": "Object",
    "libero_goal": "Goal",
    "libero_10": "Long",
}
LIBERO_DATASET = "HuggingFaceVLA/libero"


class AblateConfigError(ValueError):
    """A bad combination of flags (printed as one ``error:`` line, exit status 2)."""


@dataclass
class DatasetArgs:
    #: The training dataset (also the frames the routing analysis runs on).
    repo_id: str | None = None
    root: Path | None = None


@dataclass
class EnvArgs:
    #: ``lerobot-eval --env.type``: ``gymnasium_robotics`` (this package), ``libero``, ...
    type: str = "gymnasium_robotics"
    #: Evaluated one at a time (one ``lerobot-eval --env.task=T`` each): gymnasium-robotics task
    #: ids, LIBERO suites, ...; empty: the four LIBERO suites for ``libero``.
    tasks: list[str] = field(default_factory=list)


@dataclass
class AblateConfig:
    #: ``components`` (Table 6), ``route-controls`` (Table 7), ``route-controls-supp``
    #: (App. Table 11); default ``components`` unless ``--variants`` is given.
    table: str | None = None
    #: Explicit rows instead of a table (``static,full``); see ``ablate.variants.VARIANTS``.
    variants: list[str] = field(default_factory=list)
    #: The policy type (``pi05_layerroute`` or ``starvla_layerroute``).
    policy: str = "pi05_layerroute"
    #: One run per variant and seed; every variant of a seed trains with the same seed.
    seeds: list[int] = field(default_factory=lambda: [7, 42, 41])
    output_dir: Path | None = None
    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    env: EnvArgs = field(default_factory=EnvArgs)
    #: ``fetch_tiny`` (:mod:`.presets`): the CPU study (``make study``): a tiny policy, a local tokenizer and a
    #: three-task Fetch dataset recorded under ``<output_dir>/data`` when missing.
    preset: str | None = None
    #: Training budget, the same for every run.
    steps: int = 30_000
    batch_size: int | None = None
    #: Checkpoint interval (each saved checkpoint is analysed); None: ``steps // 4``.
    save_freq: int | None = None
    #: Episodes per task and run (LIBERO: per task of a suite, 50 in the paper).
    eval_episodes: int = 50
    eval_batch_size: int = 1
    #: ``lerobot-eval --seed``: every checkpoint is evaluated on the same episodes.
    eval_seed: int = 1000
    #: The task shown as "Long" with its own Δ column; None: ``libero_10`` when evaluated.
    long_task: str | None = None
    #: Routing analysis of every saved checkpoint of the routed runs.
    analysis: bool = True
    #: ``all`` saved checkpoints or only the ``last``.
    analysis_checkpoints: str = "all"
    #: Dataset frames per analysis (``lerobot-layerroute-analyze --max-samples``).
    analysis_samples: int = 128
    #: JSON ``{"suite": {"tasks": [...]} | {"episodes": [...]}}``; None: one suite per
    #: evaluated gymnasium-robotics task (by its instruction), else one per task string.
    analysis_suites: Path | None = None
    #: Accelerate config of the training runs (``accelerate launch --config_file``); None: one process.
    recipe: str | None = None
    #: Seed of the data order, the same for every seed (``--trainer.data_seed``); None: the
    #: trainer's default, the data order follows ``--seed`` (the paper's independent runs).
    data_seed: int | None = None
    #: Hash every training batch's frame indices (``train/batch_digests.rank<r>.jsonl``) to
    #: check that the runs of a seed saw the same batches.
    batch_digests: bool = True
    #: Stages to run (``train``, ``eval``, ``analysis``); the results are written from what exists.
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    #: Runs processed at the same time (CPU: one per core with ``--num_threads=1``).
    jobs: int = 1
    #: ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` of every subprocess; None: inherited.
    num_threads: int | None = None
    #: A preset's recording: expert episodes recorded per task.
    record_episodes: int = 60
    dry_run: bool = False
    #: Echo every subprocess line (otherwise: the study's progress lines; full logs under logs/).
    verbose: bool = False
    #: Pass-through groups (filled from ``--train.*``, ``--eval.*``, ``--analyze.*``).
    train_args: list[str] = field(default_factory=list)
    eval_args: list[str] = field(default_factory=list)
    analyze_args: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._table: Table | None = None

    # ------------------------------------------------------------------ derived
    @property
    def table_spec(self) -> Table:
        if self._table is None:
            self._table = resolve_table(self.table, self.variants)
        return self._table

    @property
    def tasks(self) -> list[str]:
        if self.env.tasks:
            return list(self.env.tasks)
        if self.env.type == "libero":
            return list(LIBERO_SUITES)
        return []

    @property
    def resolved_save_freq(self) -> int:
        return self.save_freq if self.save_freq is not None else max(1, self.steps // 4)

    @property
    def resolved_long_task(self) -> str | None:
        if self.long_task is not None:
            return self.long_task
        return "libero_10" if "libero_10" in self.tasks else None

    @property
    def results_dir(self) -> Path:
        """``<output_dir>/<table>``: the table's results and figures (the runs are shared)."""
        return Path(self.output_dir) / self.table_spec.name

    def checkpoint_steps(self) -> list[int]:
        """The steps the trainer saves at (``save_freq`` multiples and the last step)."""
        freq = self.resolved_save_freq
        steps = list(range(freq, self.steps + 1, freq))
        if not steps or steps[-1] != self.steps:
            steps.append(self.steps)
        return steps

    def validate(self) -> None:
        table = self.table_spec  # raises on unknown names
        if self.output_dir is None:
            raise AblateConfigError("--output_dir is required (every run, log and result goes there).")
        if not self.seeds:
            raise AblateConfigError("--seeds is empty.")
        if len(set(self.seeds)) != len(self.seeds):
            raise AblateConfigError(f"--seeds lists a seed twice: {self.seeds}.")
        if self.steps < 1:
            raise AblateConfigError(f"--steps must be >= 1, got {self.steps}.")
        for name in ("save_freq", "batch_size"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise AblateConfigError(f"--{name} must be >= 1, got {value}.")
        for name in ("eval_episodes", "eval_batch_size", "analysis_samples", "jobs", "record_episodes"):
            if getattr(self, name) < 1:
                raise AblateConfigError(f"--{name} must be >= 1, got {getattr(self, name)}.")
        if self.num_threads is not None and self.num_threads < 1:
            raise AblateConfigError(f"--num_threads must be >= 1, got {self.num_threads}.")
        if self.analysis_checkpoints not in ("all", "last"):
            raise AblateConfigError(
                f"--analysis_checkpoints={self.analysis_checkpoints!r}; choose all or last."
            )
        bad_stages = [s for s in self.stages if s not in STAGES]
        if bad_stages:
            raise AblateConfigError(f"--stages: unknown {bad_stages}; choose from {', '.join(STAGES)}.")
        if self.preset is not None and self.preset not in PRESETS:
            raise AblateConfigError(f"--preset={self.preset!r}; expected one of {', '.join(PRESETS)}.")
        if not self.policy.endswith("_layerroute"):
            raise AblateConfigError(
                f"--policy={self.policy!r}: the ablations switch LayerRoute's routing, so the policy "
                "type must be a *_layerroute type (pi05_layerroute, starvla_layerroute)."
            )
        if "eval" in self.stages and not self.tasks:
            raise AblateConfigError(
                f"--env.tasks is empty: name the tasks to evaluate for --env.type={self.env.type} "
                "(e.g. --env.tasks=FetchReach-v4,FetchPush-v4), or leave eval out of --stages."
            )
        if len(set(self.tasks)) != len(self.tasks):
            raise AblateConfigError(f"--env.tasks lists a task twice: {self.tasks}.")
        if self.long_task is not None and self.long_task not in self.tasks:
            raise AblateConfigError(f"--long_task={self.long_task} is not one of --env.tasks ({self.tasks}).")
        if self.dataset.repo_id is None and self.preset is None:
            raise AblateConfigError("--dataset.repo_id is required (the training dataset).")
        for v in table.rows:
            VARIANTS[v].routing_config()  # raises on an unknown route

    # ------------------------------------------------------------------ fingerprints
    def fingerprint(self, stage: str) -> str:
        """A hash of everything a stage's result depends on (a change re-runs the stage)."""
        parts: dict[str, object] = {"policy": self.policy}
        if stage == "train":
            parts.update(
                dataset=[self.dataset.repo_id, str(self.dataset.root)],
                steps=self.steps,
                batch_size=self.batch_size,
                save_freq=self.resolved_save_freq,
                recipe=self.recipe,
                data_seed=self.data_seed,
                train_args=[a for a in self.train_args if not _launch_only(a)],
            )
        elif stage == "eval":
            parts.update(
                env=self.env.type,
                episodes=self.eval_episodes,
                batch=self.eval_batch_size,
                seed=self.eval_seed,
                eval_args=self.eval_args,
                steps=self.steps,
            )
        elif stage == "analysis":
            parts.update(
                dataset=[self.dataset.repo_id, str(self.dataset.root)],
                samples=self.analysis_samples,
                suites=str(self.analysis_suites),
                analyze_args=self.analyze_args,
                tasks=self.tasks,
            )
        else:
            raise ValueError(stage)
        blob = json.dumps(parts, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["table"] = self.table_spec.name
        out["variants"] = list(self.table_spec.rows)
        out["tasks"] = self.tasks
        out["save_freq"] = self.resolved_save_freq
        out["long_task"] = self.resolved_long_task
        return json.loads(json.dumps(out, default=str))


#: ``--train.*`` flags that do not change what a run learns (left out of its fingerprint, so a
#: study can be continued with other values, e.g. a time-sliced ``--trainer.steps_per_run``).
LAUNCH_ONLY_TRAIN_FLAGS = ("trainer.steps_per_run", "trainer.progress_bar", "log_freq", "job_name")
LAUNCH_ONLY_TRAIN_PREFIXES = ("wandb.",)


def _launch_only(arg: str) -> bool:
    key = _key(arg)
    return key in LAUNCH_ONLY_TRAIN_FLAGS or key.startswith(LAUNCH_ONLY_TRAIN_PREFIXES)


# ---------------------------------------------------------------------- argv
def _key(arg: str) -> str:
    return arg[2:].split("=", 1)[0]


def split_pass_through(argv: Sequence[str]) -> tuple[list[str], dict[str, list[str]]]:
    """Separate ``--train.* / --eval.* / --analyze.*`` from the study's own flags.

    Returns (study args, {group: [``--ARG=V``, ...]}); raises :class:`AblateConfigError` for a
    flag the study sets itself, or a pass-through flag given as ``--group.ARG VALUE``.
    """
    own: list[str] = []
    groups: dict[str, list[str]] = {g: [] for g in PASS_THROUGH}
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        i += 1
        if arg in ("--dry-run", "--dry_run"):
            own.append("--dry_run=true")
            continue
        group = next((g for g in PASS_THROUGH if arg.startswith(f"--{g}.")), None)
        if group is None:
            own.append(arg)
            continue
        inner = "--" + arg[len(group) + 3 :]
        if "=" not in inner and i < len(args) and not args[i].startswith("--"):
            raise AblateConfigError(f"Give {arg} as {arg}=VALUE (pass-through flags need the = form).")
        key = _key(inner)
        owned = PASS_THROUGH[group]
        if key in owned:
            raise AblateConfigError(
                f"{arg}: the study sets --{key} of every {group} run itself; use {owned[key]}."
            )
        groups[group].append(inner)
    return own, groups


def normalize_lists(args: Sequence[str]) -> list[str]:
    """``--seeds=7,42`` -> ``--seeds=[7,42]`` (draccus reads lists in brackets)."""
    out = []
    for arg in args:
        if arg.startswith("--") and "=" in arg:
            key, value = arg[2:].split("=", 1)
            if key in LIST_FLAGS and not value.strip().startswith("["):
                items = [v.strip() for v in value.split(",") if v.strip()]
                arg = f"--{key}=[{','.join(items)}]"
        out.append(arg)
    return out


def parse_config(argv: Sequence[str]) -> AblateConfig:
    """Parse the study's flags (preset defaults first, so explicit flags win) and validate."""
    import draccus

    own, groups = split_pass_through(argv)
    own = normalize_lists(own)
    preset = None
    for arg in own:
        if arg.startswith("--preset="):
            preset = arg.split("=", 1)[1] or None
    defaults: list[str] = []
    if preset is not None:
        if preset not in PRESETS:
            raise AblateConfigError(f"--preset={preset!r}; expected one of {', '.join(PRESETS)}.")
        defaults = normalize_lists(preset_study_defaults(preset))
    try:
        cfg = draccus.parse(AblateConfig, args=[*defaults, *own])
    except draccus.utils.ParsingError as e:
        cause = e.__cause__
        while cause is not None and isinstance(cause, draccus.utils.ParsingError) and cause.__cause__:
            cause = cause.__cause__
        raise AblateConfigError(str(cause or e)) from e
    cfg.train_args = [*cfg.train_args, *groups["train"]]
    cfg.eval_args = [*cfg.eval_args, *groups["eval"]]
    cfg.analyze_args = [*cfg.analyze_args, *groups["analyze"]]
    if cfg.env.type == "libero" and cfg.dataset.repo_id is None:
        cfg.dataset.repo_id = LIBERO_DATASET
    if cfg.preset is not None:
        apply_preset(cfg)
    cfg.validate()
    return cfg


def data_dir(cfg: AblateConfig) -> Path:
    """``<output_dir>/data``: where a preset builds its tokenizer and records its dataset."""
    return Path(cfg.output_dir) / "data"


def preset_of(cfg: AblateConfig) -> Preset | None:
    return get_preset(cfg.preset) if cfg.preset is not None else None


def tokenizer_dir(cfg: AblateConfig) -> Path:
    """The local tokenizer (pi0.5) or tiny Qwen3-VL processor (StarVLA) of the preset."""
    preset = preset_of(cfg)
    if preset is None:
        raise AblateConfigError("the study has no --preset, so it builds no tokenizer")
    try:
        return data_dir(cfg) / tiny_tokenizer(preset, cfg.policy).directory
    except ValueError as e:
        raise AblateConfigError(str(e)) from None


def apply_preset(cfg: AblateConfig) -> None:
    """Fill the dataset and the pass-through defaults of ``cfg.preset`` (explicit flags win)."""
    preset = preset_of(cfg)
    if preset is None or cfg.output_dir is None:
        return
    if cfg.dataset.repo_id is None:
        cfg.dataset.repo_id = preset.repo_id
        cfg.dataset.root = data_dir(cfg) / preset.dataset_dir
    train = [*preset.train, f"--policy.tokenizer_name={tokenizer_dir(cfg)}"]
    train += tiny_tokenizer(preset, cfg.policy).train
    cfg.train_args = [*train, *cfg.train_args]
    cfg.eval_args = [*preset.eval, *cfg.eval_args]
    cfg.analyze_args = [*preset.analyze, *cfg.analyze_args]
