"""A generic LeRobot trainer: Lightning-style loop on Accelerate, DeepSpeed ZeRO recipes, rank seeding.

It trains any registered LeRobot policy and imports nothing policy-specific;
``lerobot-layerroute-train`` (:mod:`lerobot_layerroute.train`) builds on it. :mod:`.cli`
takes ``lerobot-train``'s flags plus ``--trainer.*``. Components, one job each:

* :mod:`.config`     ``TrainConfig`` (``TrainPipelineConfig`` + ``TrainerConfig``)
* :mod:`.strategy`   recipe -> plan -> ``Accelerator`` (single / DDP / DeepSpeed ZeRO / FSDP)
* :mod:`.seeding`    seed + rank, worker and per-sample seeds
* :mod:`.data`       rank-sharded, seed-only sampler and a resumable loader
* :mod:`.mixture`    ``--dataset.mixture``: multi-source datasets, weighted sampling, per-source normalisation
* :mod:`.optim`      AdamW over the policy's parameter groups, the policy's schedule
* :mod:`.checkpoint` atomic checkpoints, keep-last-k, ``last``, exact resume
* :mod:`.runlog`     ``RunLog``: the JSONL metrics file and Weights & Biases behind ``Trainer.log``
* :mod:`.callbacks`  progress, metrics reduction, checkpointing, evaluation, hub push
* :mod:`.runtime`    the runtime record beside the checkpoints
* :mod:`.trainer`    ``Trainer.fit`` and ``Trainer.log``: the loop, with hooks and no policy-specific code
* :mod:`.nonfinite`  non-finite batches, losses and gradients skip the step on every rank
* :mod:`.cli`        parse a ``TrainConfig`` (sub)class from the command line, dry run, fit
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
