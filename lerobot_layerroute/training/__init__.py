"""A generic LeRobot trainer: Lightning-style loop on Accelerate, DeepSpeed ZeRO recipes, rank seeding.

It trains any registered LeRobot policy and imports nothing policy-specific;
``lerobot-layerroute-train`` (:mod:`lerobot_layerroute.train`) builds on it. :mod:`.cli`
takes ``lerobot-train``'s flags plus ``--trainer.*``. Components, one job each:

* :mod:`.config`     ``TrainConfig`` (``TrainPipelineConfig`` + ``TrainerConfig``)
* :mod:`.strategy`   recipe -> plan (single / DDP / DeepSpeed ZeRO / FSDP), every number fixed up front
* :mod:`.engines`    one class per engine (DDP, DeepSpeed, FSDP): its ``Accelerator``, backward,
  clipping, optimizer step and skipped step
* :mod:`.seeding`    seed + rank, worker and per-sample seeds, RNG state save / restore
* :mod:`.data`       datasets (one, or a ``--dataset.mixture``: spec, paths, harmonisation, metadata,
  per-source normalisation), rank-sharded seed-only samplers, a resumable loader, the data pre-flight
* :mod:`.optim`      AdamW over the policy's parameter groups, the policy's schedule
* :mod:`.checkpoint` atomic checkpoints, keep-last-k, ``last``, exact resume
* :mod:`.runlog`     ``RunLog``: the JSONL metrics file and Weights & Biases behind ``Trainer.log``
* :mod:`.callbacks`  progress, metrics reduction, checkpointing, evaluation, hub push; callback state
* :mod:`.runtime`    the runtime record beside the checkpoints
* :mod:`.trainer`    ``Trainer.fit`` and ``Trainer.log``: the loop, with hooks and no policy-specific code
* :mod:`.nonfinite`  non-finite batches, losses and gradients skip the step on every rank
* :mod:`.cli`        parse a ``TrainConfig`` (sub)class from the command line, dry run, fit
* :mod:`.exit_status` one documented exit status per way a run can stop
* :mod:`.launch`     ``accelerate launch`` whose exit status is the ranks' status
"""

from .callbacks import Callback
from .config import TrainConfig, TrainerConfig
from .errors import (
    DatasetUnavailableError,
    NonFiniteTrainingError,
    RecipeError,
    ResumeError,
    TrainerSetupError,
    TrainingAbortedError,
    UnknownPolicyTypeError,
)
from .runlog import RunLog
from .trainer import FitResult, Trainer

__all__ = [
    "Callback",
    "DatasetUnavailableError",
    "FitResult",
    "NonFiniteTrainingError",
    "RecipeError",
    "ResumeError",
    "RunLog",
    "TrainConfig",
    "Trainer",
    "TrainerConfig",
    "TrainerSetupError",
    "TrainingAbortedError",
    "UnknownPolicyTypeError",
]
