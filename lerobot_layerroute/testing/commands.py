"""The ``lerobot-*`` command lines of the tests and the demo, and running them as subprocesses.

* :func:`lerobot_train_command` / :func:`lerobot_eval_command`: the unmodified
  ``lerobot-train`` (a tiny ``pi05_layerroute`` on CPU) and ``lerobot-eval`` command lines;
  their defaults are those of the tests (the PushT dataset :data:`DATASET_REPO_ID`).
* :func:`subprocess_env`: the environment with :data:`OFFLINE_ENV` (no Hub, software EGL).
* :func:`run_streaming`: run a command, echo its output line by line (without torchcodec's
  multi-screen FFmpeg traceback), return (returncode, output).
* :func:`parse_losses`: the ``loss:`` values of LeRobot's training log.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

#: Default ``repo_id`` of :func:`lerobot_train_command` (the PushT dataset of the CLI tests).
DATASET_REPO_ID = "local/pusht"

#: Environment of the ``lerobot-*`` subprocesses: no Hub, software EGL for MuJoCo.
OFFLINE_ENV = {
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "MUJOCO_GL": "egl",
    "TOKENIZERS_PARALLELISM": "false",
}

_LOSS_RE = re.compile(
    r"\bloss:\s*([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|nan|inf|-inf)", re.IGNORECASE
)


def lerobot_executable(name: str) -> str:
    """The console script ``name`` of the running interpreter's environment."""
    candidate = Path(sys.executable).parent / name
    if candidate.exists():
        return str(candidate)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} not found next to {sys.executable} nor on PATH.")
    return found


def subprocess_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """``os.environ`` with :data:`OFFLINE_ENV` and then ``extra`` on top."""
    env = dict(os.environ)
    env.update(OFFLINE_ENV)
    if extra:
        env.update(extra)
    return env


def lerobot_train_command(
    *,
    dataset_root: Path,
    tokenizer_dir: Path,
    output_dir: Path,
    steps: int,
    batch_size: int,
    repo_id: str = DATASET_REPO_ID,
    chunk_size: int = 10,
    n_action_steps: int = 10,
    tokenizer_max_length: int = 48,
    log_freq: int = 10,
    num_workers: int = 0,
    seed: int = 1000,
    extra_args: Sequence[str] = (),
) -> list[str]:
    """The ``lerobot-train`` command line for a tiny ``pi05_layerroute`` on CPU."""
    return [
        lerobot_executable("lerobot-train"),
        "--policy.type=pi05_layerroute",
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizer_dir}",
        f"--policy.tokenizer_max_length={tokenizer_max_length}",
        f"--policy.chunk_size={chunk_size}",
        f"--policy.n_action_steps={n_action_steps}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        f"--log_freq={log_freq}",
        f"--num_workers={num_workers}",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
        *extra_args,
    ]


def lerobot_eval_command(
    *,
    policy_path: Path,
    output_dir: Path,
    n_episodes: int = 2,
    episode_length: int | None = None,
    seed: int = 1000,
    env_type: str = "pusht",
    env_args: Sequence[str] = (),
    batch_size: int = 1,
) -> list[str]:
    """The ``lerobot-eval --env.type=<env_type>`` command line for a saved checkpoint on CPU.

    ``env_args`` are extra ``--env.*`` flags (e.g. ``["--env.task=FetchReach-v4"]``).
    """
    cmd = [
        lerobot_executable("lerobot-eval"),
        f"--policy.path={policy_path}",
        f"--env.type={env_type}",
        *env_args,
        f"--eval.n_episodes={n_episodes}",
        f"--eval.batch_size={batch_size}",
        "--policy.device=cpu",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
    ]
    if episode_length is not None:
        cmd.append(f"--env.episode_length={episode_length}")
    return cmd


def run_streaming(
    cmd: Sequence[str],
    *,
    env: Mapping[str, str] | None = None,
    timeout: float | None = None,
    log_path: Path | None = None,
    echo: bool = True,
) -> tuple[int, str]:
    """Run ``cmd``, echo its merged stdout/stderr line by line, return (returncode, output).

    The output is also written to ``log_path`` when given. On timeout the
    process is killed and :class:`subprocess.TimeoutExpired` is raised with the output so far.
    """
    lines: list[str] = []
    timed_out = threading.Event()
    log = open(log_path, "w") if log_path is not None else None  # noqa: SIM115
    try:
        with subprocess.Popen(
            list(cmd),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            errors="replace",
            bufsize=1,
            env=dict(env) if env is not None else None,
        ) as proc:

            def _kill() -> None:
                timed_out.set()
                proc.kill()

            watchdog = threading.Timer(timeout, _kill) if timeout is not None else None
            if watchdog is not None:
                watchdog.daemon = True
                watchdog.start()
            try:
                assert proc.stdout is not None
                for line in proc.stdout:
                    lines.append(line)
                    if log is not None:
                        log.write(line)
                    if echo:
                        sys.stdout.write(line)
                        sys.stdout.flush()
                returncode = proc.wait()
            finally:
                if watchdog is not None:
                    watchdog.cancel()
    finally:
        if log is not None:
            log.close()
    if timed_out.is_set():
        raise subprocess.TimeoutExpired(list(cmd), timeout, output="".join(lines))
    return returncode, "".join(lines)


def parse_losses(output: str) -> list[float]:
    """The ``loss:`` values of LeRobot's training log lines, in order."""
    return [float(m.group(1)) for m in _LOSS_RE.finditer(output)]
