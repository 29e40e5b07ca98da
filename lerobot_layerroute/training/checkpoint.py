"""Atomic, resumable checkpoints: ``output_dir/checkpoints/<step>/`` plus a ``last`` pointer.

Layout of one checkpoint::

    checkpoints/000020/
      pretrained_model/    config.json, model.safetensors, train_config.json, processors
                           (LeRobot's format: ``lerobot-eval --policy.path=.../pretrained_model``)
      training_state/      Accelerate's ``save_state``: optimizer, scheduler, every rank's
                           Python/NumPy/torch/CUDA RNG, the loader position; under DeepSpeed the
                           engine checkpoint (ZeRO partitions of every rank)
      trainer_state.json   step, data position, world size, batch arithmetic, seeds
      callback_states.pt   the callbacks' own state (``Callback.state_dict``; only where one has any)
      checkpoint.json      manifest (every file and its size), written last
    checkpoints/last -> 000020

A save writes everything into ``checkpoints/.tmp-<step>`` and renames it into place only
when every rank has finished, then swaps ``last`` atomically (a new symlink renamed over the
old). A process killed mid-save leaves the previous checkpoint and ``last`` untouched; the
stale temp dir is removed at the next start. Only checkpoints with a manifest count as
complete; the newest ``keep_last`` are kept.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lerobot.common.train_utils import get_step_identifier
from lerobot.utils.constants import (
    CHECKPOINTS_DIR,
    LAST_CHECKPOINT_LINK,
    PRETRAINED_MODEL_DIR,
    TRAINING_STATE_DIR,
)

from .errors import NonFiniteTrainingError, ResumeError

MANIFEST = "checkpoint.json"
TRAINER_STATE = "trainer_state.json"
CALLBACK_STATES = "callback_states.pt"
TMP_PREFIX = ".tmp-"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _standalone_state_dict(module) -> dict[str, Any]:
    copies: dict[int, Any] = {}
    out = {}
    for name, tensor in module.state_dict().items():
        if id(tensor) not in copies:
            copies[id(tensor)] = tensor.detach().clone()
        out[name] = copies[id(tensor)]
    return out


def check_finite_weights(accelerator: Any, policy: Any, step: int) -> None:
    """Raise (on every rank alike) if any rank's parameters hold NaN or +-inf."""
    import torch

    params = [p.detach() for p in accelerator.unwrap_model(policy).parameters() if p.numel()]
    device = params[0].device if params else accelerator.device
    bad = torch.stack([~torch.isfinite(p).all().to(device) for p in params]).any() if params else None
    flag = torch.tensor([0.0 if bad is None else float(bad)], device=accelerator.device)
    if accelerator.num_processes > 1:
        flag = accelerator.reduce(flag, reduction="sum")
    if float(flag.item()) > 0:
        raise NonFiniteTrainingError(
            f"Refusing to write the checkpoint of step {step}: the policy's parameters are not finite. "
            "The previous checkpoint (checkpoints/last) is untouched; resume from it with --resume=true."
        )


def checkpoint_problems(ckpt: Path) -> list[str]:
    """Why ``ckpt`` is not a complete checkpoint (empty list: it is)."""
    if not ckpt.is_dir():
        return [f"{ckpt} is not a directory"]
    manifest = ckpt / MANIFEST
    if not manifest.is_file():
        return [f"{MANIFEST} is missing (the save did not finish)"]
    try:
        files = json.loads(manifest.read_text())["files"]
    except (json.JSONDecodeError, KeyError) as e:
        return [f"{MANIFEST} is unreadable ({e})"]
    problems = []
    for rel, size in files.items():
        path = ckpt / rel
        if not path.is_file():
            problems.append(f"{rel} is missing")
        elif path.stat().st_size != size:
            problems.append(f"{rel} has {path.stat().st_size} bytes, the manifest says {size}")
    for required in (f"{PRETRAINED_MODEL_DIR}/config.json", TRAINER_STATE):
        if required not in files:
            problems.append(f"{required} is not in the manifest")
    return problems


def resolve_resume_checkpoint(path: Path) -> Path:
    """The complete checkpoint directory to resume from ``path``.

    ``path`` is a run's ``output_dir`` (its ``checkpoints/last`` is used), a checkpoint
    directory, its ``pretrained_model`` directory or that directory's ``train_config.json``.
    """
    path = Path(path)
    if path.name == "train_config.json":
        path = path.parent
    if path.name == PRETRAINED_MODEL_DIR:
        path = path.parent
    if not path.exists():
        raise ResumeError(f"Cannot resume: {path} does not exist.")
    if (path / CHECKPOINTS_DIR).is_dir():
        root = path / CHECKPOINTS_DIR
        last = root / LAST_CHECKPOINT_LINK
        if not last.exists():
            partial = sorted(p.name for p in root.iterdir() if p.name.startswith(TMP_PREFIX))
            hint = f" (interrupted saves: {', '.join(partial)})" if partial else ""
            raise ResumeError(
                f"Cannot resume from {path}: {root} has no complete checkpoint ({LAST_CHECKPOINT_LINK} is "
                f"missing){hint}. Start the run without --resume=true."
            )
        path = last.resolve()
    elif path.name == CHECKPOINTS_DIR and (path / LAST_CHECKPOINT_LINK).exists():
        path = (path / LAST_CHECKPOINT_LINK).resolve()
    problems = checkpoint_problems(path)
    if problems:
        raise ResumeError(
            f"Cannot resume from {path}: the checkpoint is incomplete: {'; '.join(problems)}. "
            f"Resume from an earlier checkpoint (--config_path=<checkpoint>/{PRETRAINED_MODEL_DIR}/train_config.json)."
        )
    return path


def read_trainer_state(ckpt: Path) -> dict[str, Any]:
    return json.loads((Path(ckpt) / TRAINER_STATE).read_text())


def read_callback_states(ckpt: Path) -> dict[str, Any]:
    """The callbacks' states saved with ``ckpt`` (``{state_key: state}``; empty when none was)."""
    path = Path(ckpt) / CALLBACK_STATES
    if not path.is_file():
        return {}
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


class CheckpointManager:
    """Writes, prunes and finds checkpoints under ``output_dir/checkpoints``."""

    def __init__(self, output_dir: Path, total_steps: int, keep_last: int = 3) -> None:
        self.root = Path(output_dir) / CHECKPOINTS_DIR
        self.total_steps = total_steps
        self.keep_last = keep_last

    def step_dir(self, step: int) -> Path:
        return self.root / get_step_identifier(step, self.total_steps)

    def tmp_dir(self, step: int) -> Path:
        return self.root / f"{TMP_PREFIX}{get_step_identifier(step, self.total_steps)}"

    @property
    def last(self) -> Path | None:
        link = self.root / LAST_CHECKPOINT_LINK
        return link.resolve() if link.exists() else None

    def remove_stale(self) -> list[Path]:
        """Delete what interrupted saves left behind (call on the main process only)."""
        removed = []
        if self.root.is_dir():
            for path in self.root.iterdir():
                if path.name.startswith(TMP_PREFIX) or path.name.startswith(f".{LAST_CHECKPOINT_LINK}."):
                    if path.is_dir() and not path.is_symlink():
                        shutil.rmtree(path)
                    else:
                        path.unlink()
                    removed.append(path)
        return removed

    def complete_checkpoints(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        found = [p for p in self.root.iterdir() if p.name.isdigit() and (p / MANIFEST).is_file()]
        return sorted(found, key=lambda p: int(p.name))

    def save(
        self,
        step: int,
        accelerator: Any,
        policy: Any,
        *,
        train_config: Any,
        preprocessor: Any = None,
        postprocessor: Any = None,
        trainer_state: dict[str, Any],
        callback_states: dict[str, Any] | None = None,
        before_commit: Callable[[Path], None] | None = None,
    ) -> Path:
        """Write the checkpoint of ``step`` (collective: call on every rank).

        ``policy`` is the prepared (wrapped) model, ``train_config`` the run's
        ``TrainPipelineConfig`` (saved as ``train_config.json``), ``trainer_state`` what
        ``trainer_state.json`` records, ``callback_states`` the callbacks' (main process; written
        when not empty); ``before_commit(tmp_dir)`` runs once every file is
        written and before the checkpoint is renamed into place. Non-finite weights are never
        written (:class:`~.errors.NonFiniteTrainingError`; ``last`` keeps pointing at the previous one).
        """
        acc = accelerator
        check_finite_weights(acc, policy, step)
        tmp, final = self.tmp_dir(step), self.step_dir(step)
        if acc.is_main_process:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
        acc.wait_for_everyone()

        self._save_pretrained(
            acc, policy, train_config, preprocessor, postprocessor, tmp / PRETRAINED_MODEL_DIR
        )
        acc.save_state(str(tmp / TRAINING_STATE_DIR))
        if acc.is_main_process:
            _write_json_atomic(tmp / TRAINER_STATE, trainer_state)
            if callback_states:
                import torch

                torch.save(callback_states, tmp / CALLBACK_STATES)
        acc.wait_for_everyone()
        if before_commit is not None:
            before_commit(tmp)
        acc.wait_for_everyone()
        if acc.is_main_process:
            self._commit(tmp, final, step)
        acc.wait_for_everyone()
        return final

    def _save_pretrained(
        self, acc: Any, wrapped: Any, train_config: Any, preprocessor: Any, postprocessor: Any, out: Path
    ) -> None:
        from accelerate.utils import DistributedType

        state_dict = None
        if acc.distributed_type == DistributedType.FSDP:
            state_dict = acc.get_state_dict(wrapped)  # collective gather of the shards
        if not acc.is_main_process:
            return
        policy = acc.unwrap_model(wrapped)
        if acc.distributed_type == DistributedType.DEEPSPEED:
            # ZeRO keeps the parameters as views into flat buffers, which safetensors refuses
            # to write; copy them out (once per tensor, so tied weights stay tied).
            state_dict = _standalone_state_dict(policy)
        policy.save_pretrained(out, state_dict=state_dict)
        train_config.save_pretrained(out)
        if preprocessor is not None:
            preprocessor.save_pretrained(out)
        if postprocessor is not None:
            postprocessor.save_pretrained(out)

    def _commit(self, tmp: Path, final: Path, step: int) -> None:
        files = {str(p.relative_to(tmp)): p.stat().st_size for p in sorted(tmp.rglob("*")) if p.is_file()}
        manifest = {
            "step": step,
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "files": files,
        }
        _write_json_atomic(tmp / MANIFEST, manifest)
        if final.exists():  # re-saving a step (e.g. after a resume): move the old one aside first
            old = self.root / f"{TMP_PREFIX}old-{final.name}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
        _fsync_dir(self.root)
        self._point_last_at(final)
        self._prune(keep=final)

    def _point_last_at(self, target: Path) -> None:
        link = self.root / LAST_CHECKPOINT_LINK
        tmp_link = self.root / f".{LAST_CHECKPOINT_LINK}.{target.name}"
        if tmp_link.is_symlink() or tmp_link.exists():
            tmp_link.unlink()
        tmp_link.symlink_to(target.name)
        os.replace(tmp_link, link)
        _fsync_dir(self.root)

    def _prune(self, keep: Path) -> None:
        if self.keep_last <= 0:
            return
        complete = self.complete_checkpoints()
        for path in complete[: max(0, len(complete) - self.keep_last)]:
            if path.resolve() != keep.resolve():
                shutil.rmtree(path)
