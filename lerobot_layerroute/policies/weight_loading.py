"""Loading weights into a routed policy: full checkpoints, or base checkpoints plus new routing.

A base checkpoint (e.g. LeRobot ``pi05``) must hold every base tensor with the right
shape; the LayerRoute tensors it lacks keep their paper initialisation and are reported
as new. Anything that does not fit is an error naming the keys, never a silent skip.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

WEIGHTS_NAME = "model.safetensors"


def resolve_weights_file(path: str | Path, local_files_only: bool = False, **hub_kwargs) -> Path:
    """``model.safetensors`` of a local ``pretrained_model`` directory or of a hub repo."""
    local = Path(path)
    if local.is_dir():
        file = local / WEIGHTS_NAME
        if not file.is_file():
            raise FileNotFoundError(f"{local} has no {WEIGHTS_NAME}: it is not a saved policy directory.")
        return file
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(str(path), WEIGHTS_NAME, local_files_only=local_files_only, **hub_kwargs))
    except Exception as e:  # offline, unknown repo, ...
        raise FileNotFoundError(
            f"Could not find {WEIGHTS_NAME} for {str(path)!r}: give a local pretrained_model directory "
            f"or a hub id that is available (offline: it must be in the local cache). ({e})"
        ) from e


def read_state_dict(file: Path) -> dict[str, Tensor]:
    try:
        return load_file(str(file))
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(f"Checkpoint {file} is corrupt or not a safetensors file: {e}") from e


def _tied_groups(module: nn.Module) -> dict[str, set[str]]:
    """state_dict keys that share storage with other keys (tied embeddings)."""
    by_ptr: dict[int, set[str]] = {}
    for key, tensor in module.state_dict(keep_vars=True).items():
        if tensor.device.type != "meta":
            by_ptr.setdefault(tensor.data_ptr(), set()).add(key)
    return {k: group for group in by_ptr.values() if len(group) > 1 for k in group}


def load_routed_state_dict(
    policy: nn.Module,
    path: str | Path,
    routing_prefix: str,
    fix_keys: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
    local_files_only: bool = False,
    **hub_kwargs,
) -> dict[str, list[str]]:
    """Load ``path`` into ``policy``; returns ``{"loaded": [...], "new": [...]}``."""
    file = resolve_weights_file(path, local_files_only=local_files_only, **hub_kwargs)
    state = read_state_dict(file)
    if fix_keys is not None:
        state = fix_keys(state)
    state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}

    expected = policy.state_dict()
    tied = _tied_groups(policy)
    unexpected = sorted(k for k in state if k not in expected)
    if unexpected:
        raise ValueError(
            f"Checkpoint {file} has {len(unexpected)} tensors this policy does not have "
            f"(first: {unexpected[:5]}); it was saved for a different architecture or preset."
        )
    mismatched = [
        f"{k}: checkpoint {tuple(v.shape)} vs policy {tuple(expected[k].shape)}"
        for k, v in state.items()
        if tuple(v.shape) != tuple(expected[k].shape)
    ]
    if mismatched:
        raise ValueError(
            f"Checkpoint {file} does not fit this policy: {len(mismatched)} base weights have other shapes "
            f"(first: {mismatched[:3]}). Check policy.preset and the feature dimensions."
        )

    def satisfied(key: str) -> bool:
        return key in state or any(t in state for t in tied.get(key, ()))

    routing_keys = [k for k in expected if k.startswith(routing_prefix)]
    missing_base = sorted(k for k in expected if not k.startswith(routing_prefix) and not satisfied(k))
    if missing_base:
        raise ValueError(
            f"Checkpoint {file} lacks {len(missing_base)} base weights (first: {missing_base[:5]})."
        )
    present_routing = [k for k in routing_keys if k in state]
    if present_routing and len(present_routing) != len(routing_keys):
        absent = sorted(set(routing_keys) - set(present_routing))
        raise ValueError(
            f"Checkpoint {file} holds only part of the LayerRoute weights (missing {absent[:5]}); "
            "its routing configuration differs from this policy's."
        )
    policy.load_state_dict(state, strict=False)
    new = [] if present_routing else routing_keys
    return {"loaded": sorted(state), "new": new}
