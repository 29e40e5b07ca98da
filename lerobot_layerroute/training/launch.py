"""``accelerate launch`` whose exit status is the ranks' status (issue 22, item 10).

``accelerate launch`` (1.16) reports every failed rank as status 1: a rank's
``SystemExit(5)`` reaches it as torch elastic's ``ChildFailedError`` (the launcher re-raises it,
so Python exits with 1), a single process' as ``subprocess.CalledProcessError`` (the same). This
module runs Accelerate's own launcher in-process, with the same flags, and exits with the status
of the rank that failed first (a rank killed by signal N: 128 + N), so that a run stopped for a
documented reason (:mod:`.exit_status`) reports the same number alone and launched::

    lerobot-layerroute-launch --config_file recipes/accelerate/ddp_8gpu.yaml \\
        -m lerobot_layerroute.train --trainer.recipe=recipes/accelerate/ddp_8gpu.yaml ...

On a failure it prints one line per failed rank (``launch: rank R exited with status S``).
Ctrl-C and the launcher's own signals keep Accelerate's statuses (130, 128 + N).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence

from .exit_status import ExitStatus, from_returncode


def rank_statuses(error: BaseException) -> dict[int, int]:
    """``{global rank: exit status}`` of the failed ranks in torch elastic's ``ChildFailedError``."""
    return {int(rank): from_returncode(int(f.exitcode)) for rank, f in sorted(error.failures.items())}


def main(argv: Sequence[str] | None = None) -> int:
    from accelerate.commands.launch import launch_command, launch_command_parser
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError

    args = launch_command_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        launch_command(args)
    except ChildFailedError as error:
        statuses = rank_statuses(error)
        for rank, status in statuses.items():
            print(f"launch: rank {rank} exited with status {status}", file=sys.stderr, flush=True)
        first, _ = error.get_first_failure()
        return statuses[int(first)]
    except subprocess.CalledProcessError as error:
        status = from_returncode(error.returncode)
        print(f"launch: the process exited with status {status}", file=sys.stderr, flush=True)
        return status
    return ExitStatus.OK


def main_exit() -> None:
    """``lerobot-layerroute-launch``: :func:`main` as a console script."""
    sys.exit(main())


if __name__ == "__main__":
    main_exit()
