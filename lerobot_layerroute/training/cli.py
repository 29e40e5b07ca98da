"""The trainer's command line: LeRobot's training flags plus ``--trainer.*``, for any policy.

:func:`main` parses a config class (:class:`~.config.TrainConfig` or a subclass with a
tool's own flags), builds the trainer with the default callbacks, ``callbacks`` and those
``extra_callbacks(cfg)`` returns, and fits. Policy types come from LeRobot's plugin
discovery (``register_third_party_plugins``: installed ``lerobot_policy_*`` distributions).
``lerobot-layerroute-train`` (:mod:`lerobot_layerroute.train`) is one such tool; run it
directly (one process) or under ``accelerate launch --config_file recipes/...``::

    lerobot-layerroute-train --policy.type=TYPE --dataset.repo_id=local/x \\
        --dataset.root=DIR --steps=30000 --batch_size=32 --seed=7 --output_dir=outputs/run \\
        [--trainer.recipe=recipes/accelerate/ddp_8gpu.yaml] [--dry-run]

``--dry-run`` prints the resolved configuration, strategy and pre-flight checks as JSON
and exits (status 3, ``DATASET_INVALID``, when a dataset that is on disk would not train:
``checks.dataset`` ``unmappable`` / ``invalid``); with a tool's ``memory_planner`` also the planned per-GPU peak, and a warning on
stderr when it does not fit the device (``--trainer.device_memory_gib`` or the GPU's). ``--resume=true --output_dir=RUN`` continues ``RUN/checkpoints/last``
(``--config_path=<ckpt>/pretrained_model/train_config.json`` names a checkpoint).
Every way a run can stop has its own exit status (:mod:`.exit_status`): set-up problems exit
with a one-line ``error:`` message before anything long runs (2; 3 for a dataset that would not
train, 4 for a refused resume), a run stopped for bad data with 5 (``TrainingAbortedError``:
``checkpoints/last`` stays intact), Ctrl-C with 130; under ``accelerate launch`` every rank exits
with the same status, and :mod:`.launch` makes it the launcher's.
"""

# No ``from __future__ import annotations`` here: LeRobot's ``parser.wrap`` reads the
# config class from the wrapped function's annotation at runtime (see parse_config).

import contextlib
import functools
import json
import logging
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from lerobot.utils.constants import PRETRAINED_MODEL_DIR

from .callbacks import Callback
from .checkpoint import resolve_resume_checkpoint
from .config import TrainConfig
from .errors import TrainerSetupError, TrainingAbortedError, UnknownPolicyTypeError
from .exit_status import ExitStatus, exit_with_on_sigterm

DRY_RUN_FLAGS = ("--dry-run", "--dry_run")
#: Pre-flight outcomes (``checks.dataset``) for which ``--dry-run`` exits with ``DATASET_INVALID``.
DRY_RUN_REFUSED = ("unmappable:", "invalid:")
_TRUE = {"1", "true", "yes", "on", ""}


@contextlib.contextmanager
def _argv(args: Sequence[str]) -> Iterator[None]:
    """LeRobot's parser and ``TrainPipelineConfig.validate`` read ``sys.argv`` directly."""
    saved = sys.argv
    sys.argv = [saved[0] if saved else "lerobot-layerroute-train", *args]
    try:
        yield
    finally:
        sys.argv = saved


def _flag_value(args: Sequence[str], name: str) -> str | None:
    """The value of ``--name=value`` / ``--name value`` (last wins); ``""`` for a bare ``--name``."""
    value = None
    for i, arg in enumerate(args):
        if arg.startswith(f"--{name}="):
            value = arg.split("=", 1)[1]
        elif arg == f"--{name}":
            nxt = args[i + 1] if i + 1 < len(args) else None
            value = "" if nxt is None or nxt.startswith("--") else nxt
    return value


@functools.cache
def _register_plugins() -> None:
    """Every installed LeRobot plugin (``lerobot_policy_*``, ``lerobot_env_*``, ...), once."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()


def check_policy_type(args: Sequence[str]) -> None:
    """``--policy.type`` must name a registered policy config (checked before draccus parses)."""
    from lerobot.configs import PreTrainedConfig

    _register_plugins()
    name = _flag_value(args, "policy.type")
    if name is None:
        return
    known = sorted(PreTrainedConfig.get_known_choices())
    if name not in known:
        raise UnknownPolicyTypeError(
            f"--policy.type={name} is not a registered LeRobot policy type. Registered: {', '.join(known)}. "
            "(Besides LeRobot's own, policy types come from installed distributions named "
            "lerobot_policy_*, imported by LeRobot's plugin discovery.)"
        )


def prepare_resume_args(args: list[str]) -> list[str]:
    """For ``--resume=true``, find and check the checkpoint, and name it with ``--config_path``."""
    resume = _flag_value(args, "resume")
    if resume is None or resume.strip().lower() not in _TRUE:
        return args
    config_path = _flag_value(args, "config_path")
    if config_path:
        resolve_resume_checkpoint(Path(config_path))
        return args
    output_dir = _flag_value(args, "output_dir")
    if not output_dir:
        raise TrainerSetupError(
            "--resume=true needs the run to continue: --output_dir=RUN (resumes RUN/checkpoints/last) "
            "or --config_path=<checkpoint>/pretrained_model/train_config.json."
        )
    ckpt = resolve_resume_checkpoint(Path(output_dir))
    return [*args, f"--config_path={ckpt / PRETRAINED_MODEL_DIR / 'train_config.json'}"]


def parse_config(args: Sequence[str], config_class: type[TrainConfig] = TrainConfig) -> TrainConfig:
    """Parse ``config_class`` like ``lerobot-train`` (draccus, ``--policy.path``, ``--config_path``)
    and validate it."""
    from lerobot.configs import parser

    _register_plugins()

    def _parse(cfg):
        return cfg

    # parser.wrap reads the class to parse from the first parameter's runtime annotation.
    _parse.__annotations__ = {"cfg": config_class, "return": config_class}
    with _argv(args):
        cfg = parser.wrap()(_parse)()
        cfg.validate()
    return cfg


def preflight(cfg: TrainConfig) -> dict[str, Any]:
    """Checks a dry run reports (a real run raises on the same problems)."""
    from .data import check_dataset_available

    checks: dict[str, Any] = {}
    try:
        check_dataset_available(cfg)
        checks["dataset"] = "ok"
    except TrainerSetupError as e:
        from .data import MixtureFeatureError
        from .errors import DatasetUnavailableError

        kind = (
            "unmappable"
            if isinstance(e, MixtureFeatureError)
            else "unavailable"
            if isinstance(e, DatasetUnavailableError)
            else "invalid"
        )
        checks["dataset"] = f"{kind}: {e}"
    if cfg.resume and cfg.checkpoint_path is not None:
        checks["resume_from"] = str(resolve_resume_checkpoint(Path(cfg.checkpoint_path)))
    return checks


def _describe_mixture(cfg: TrainConfig) -> dict[str, Any]:
    from .data import describe_mixture

    return describe_mixture(cfg)


def memory_report(cfg: TrainConfig, plan: Any, memory_planner: Callable[..., Any]) -> dict[str, Any] | None:
    """The planned per-GPU peak (``memory_planner(cfg, plan)``) against the device; warns on stderr
    when it does not fit, naming the settings that would (:mod:`.memory_check`)."""
    from .memory_check import check

    try:
        report, warning = check(cfg, plan, memory_planner)
    except Exception as e:  # a planning failure must not stop the dry run
        logging.getLogger(__name__).debug("memory planning failed", exc_info=True)
        print(f"warning: no memory plan: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return {"error": f"{type(e).__name__}: {e}"}
    if warning:
        print(warning, file=sys.stderr, flush=True)
    return report


def dry_run_report(cfg: TrainConfig, memory_planner: Callable[..., Any] | None = None) -> dict[str, Any]:
    from .strategy import resolve_plan

    plan = resolve_plan(cfg)
    report = {
        "policy_type": cfg.policy.type,
        "strategy": plan.to_dict(),
        "optimizer": {
            "type": cfg.optimizer.type,
            **json.loads(json.dumps(cfg.to_dict()["optimizer"], default=str)),
        },
        "scheduler": None
        if cfg.scheduler is None
        else {"type": cfg.scheduler.type, **cfg.to_dict()["scheduler"]},
        # --dataset.mixture: sources, weights, cameras, frames, features after renaming, what
        # reaches the model per source, statistics groups, normalisation.
        **({"mixture": _describe_mixture(cfg)} if getattr(cfg.dataset, "mixture", None) else {}),
        "checks": preflight(cfg),
        "config": cfg.to_dict(),
    }
    if memory_planner is not None:
        report["memory"] = memory_report(cfg, plan, memory_planner)
    return report


def main(
    argv: Sequence[str] | None = None,
    callbacks: Sequence[Callback] = (),
    *,
    config_class: type[TrainConfig] = TrainConfig,
    extra_callbacks: Callable[[Any], Sequence[Callback]] | None = None,
    memory_planner: Callable[[Any, Any], dict[str, Any] | None] | None = None,
) -> int:
    """Parse ``argv`` as ``config_class``, then fit; returns the exit status (:class:`~.exit_status.ExitStatus`).

    The trainer gets its default callbacks, then ``extra_callbacks(cfg)`` (callbacks built
    from the parsed config, e.g. from a subclass's own flags; not called for a dry run),
    then ``callbacks`` (for scripts and tests). ``memory_planner(cfg, strategy_plan)``: a
    dry run prints its planned per-GPU peak and checks it against the device
    (:mod:`.memory_check`).
    """
    from lerobot.utils.utils import init_logging

    args = list(sys.argv[1:] if argv is None else argv)
    dry_run = any(a in DRY_RUN_FLAGS for a in args)
    args = [a for a in args if a not in DRY_RUN_FLAGS]
    init_logging()
    _register_plugins()
    try:
        check_policy_type(args)
        args = prepare_resume_args(args)
        cfg = parse_config(args, config_class)
        if dry_run or cfg.trainer.dry_run:
            report = dry_run_report(cfg, memory_planner)
            print(json.dumps(report, indent=2, default=str))
            # A dataset that is there but would not train (unmappable, invalid) refuses the dry run
            # too; one only unavailable here (offline, not downloaded) is reported, not refused.
            problem = str(report["checks"].get("dataset", "ok"))
            if problem.startswith(DRY_RUN_REFUSED):
                print(f"error: {problem}", file=sys.stderr, flush=True)
                return ExitStatus.DATASET_INVALID
            return ExitStatus.OK
        from .trainer import Trainer

        extra = list(extra_callbacks(cfg)) if extra_callbacks is not None else []
        Trainer(cfg, callbacks=[*extra, *callbacks]).fit()
    except (TrainerSetupError, TrainingAbortedError, FileExistsError) as e:
        logging.getLogger(__name__).debug("set-up error or aborted run", exc_info=True)
        print(f"error: {e}", file=sys.stderr, flush=True)
        status = getattr(e, "exit_status", ExitStatus.SETUP_ERROR)
        exit_with_on_sigterm(status)
        return status
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr, flush=True)
        return ExitStatus.INTERRUPTED
    return ExitStatus.OK


if __name__ == "__main__":
    sys.exit(main())
