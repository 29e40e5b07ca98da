"""Errors the trainer raises before any long work starts (each says what to change), and the
ones that stop a run that went bad (:class:`TrainingAbortedError`).

Each class carries the exit status the command line reports it with (``exit_status``, see
:mod:`.exit_status`) and whether every rank raises it at the same point (``collective``: the
ranks may then meet once more in the teardown).
"""

from __future__ import annotations

from .exit_status import ExitStatus


class TrainerSetupError(ValueError):
    """A configuration, recipe or environment problem found before training starts."""

    exit_status: ExitStatus = ExitStatus.SETUP_ERROR
    collective: bool = False


class RecipeError(TrainerSetupError):
    """The recipe (accelerate / DeepSpeed config) disagrees with the run's flags or the live world."""


class ResumeError(TrainerSetupError):
    """The checkpoint to resume from is missing, incomplete or incompatible."""

    exit_status = ExitStatus.RESUME_REFUSED


class DatasetUnavailableError(TrainerSetupError):
    """The dataset is neither local nor downloadable (offline mode)."""


class DatasetCheckError(TrainerSetupError):
    """A dataset's folder fails the pre-flight checks (statistics, data files, tasks); names the
    source and the file (issue 20)."""

    exit_status = ExitStatus.DATASET_INVALID


class DatasetFormatError(DatasetCheckError):
    """A dataset folder in a layout this LeRobot cannot read (e.g. v2.0 / v2.1): says which was found
    and the command that converts it."""


class UnknownPolicyTypeError(TrainerSetupError):
    """``--policy.type`` names no registered LeRobot policy config."""


class TrainingAbortedError(RuntimeError):
    """Training started but had to stop; ``checkpoints/last`` still holds the last good state.

    The command line reports it with an ``error:`` line and its ``exit_status``.
    """

    exit_status: ExitStatus = ExitStatus.NON_FINITE
    collective: bool = True


class NonFiniteTrainingError(TrainingAbortedError):
    """Too many optimisation steps in a row were skipped for non-finite batches, losses or
    gradients (``--trainer.max_consecutive_skips``), or a checkpoint would hold non-finite weights.
    Every rank raises it at the same step (the ranks agree on every skip first)."""
