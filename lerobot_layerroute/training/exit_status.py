"""Exit statuses of the trainer's command line: one per way a run can stop (issue 22, item 10).

The same number alone (``lerobot-layerroute-train ...``), under the launcher
(``python -m lerobot_layerroute.training.launch ...``: ``accelerate launch`` whose status is the
ranks' status, :mod:`.launch`) and through ``recipes/slurm/multinode.sbatch``; every rank of a
run that stops for one of these reasons exits with the same status. A set-up problem prints one
``error:`` line before anything long runs.

====  ==========================  ===========================================================
  0   ``OK``                      ``--steps`` reached, ``--trainer.steps_per_run`` steps done
                                  (checkpoint written), or a dry run that found nothing wrong
  1   ``UNEXPECTED``              an unexpected exception (a Python traceback): a bug or a
                                  crash outside the trainer's checks
  2   ``SETUP_ERROR``             a flag, recipe, policy type, environment or output-directory
                                  problem (``TrainerSetupError``), or a dataset not available
                                  offline
  3   ``DATASET_INVALID``         a dataset on disk that would not train (pre-flight:
                                  ``checks.dataset`` ``invalid`` / ``unmappable``), dry run too
  4   ``RESUME_REFUSED``          ``--resume=true`` refused: no complete checkpoint, or one
                                  written by another recipe, batch or data order
  5   ``NON_FINITE``              ``--trainer.max_consecutive_skips`` steps in a row skipped for
                                  non-finite data, loss or gradients, or non-finite weights
                                  (``checkpoints/last`` keeps the last good state)
 130  ``INTERRUPTED``             Ctrl-C (SIGINT)
128+N                             killed by signal N (e.g. 137: SIGKILL, the OOM killer; 143:
                                  SIGTERM, a SLURM pre-emption)
====  ==========================  ===========================================================
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from enum import IntEnum
from typing import Any


class ExitStatus(IntEnum):
    OK = 0
    UNEXPECTED = 1
    SETUP_ERROR = 2
    DATASET_INVALID = 3
    RESUME_REFUSED = 4
    NON_FINITE = 5
    INTERRUPTED = 130


#: A process killed by signal N exits (in a shell's and the launcher's terms) with 128 + N.
SIGNAL_BASE = 128


def from_returncode(returncode: int) -> int:
    """A subprocess' ``returncode`` as a shell status: ``-N`` (killed by signal N) is ``128 + N``."""
    return SIGNAL_BASE - returncode if returncode < 0 else returncode


def exit_with_on_sigterm(status: int) -> None:
    """A rank that knows why the run stops exits with that status even when the launcher ends it.

    torch elastic terminates the other ranks (SIGTERM) as soon as the first one exits; a rank
    still tearing down would report 143 instead of the run's status (the table above).
    """

    def _exit(signum: int, frame: Any) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(int(status))

    with contextlib.suppress(ValueError):  # not the main thread: keep the default handler
        signal.signal(signal.SIGTERM, _exit)
