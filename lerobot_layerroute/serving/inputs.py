"""How a served policy reads frames and key names it was not trained with (``--resize``,
``--camera-map``, ``--state-key``).

* Frames of any size are brought to the checkpoint's ``(H, W)``: ``pad`` (default) keeps the
  aspect ratio and pads with black, centred, as openpi and LeRobot's pi0/pi0.5 do
  (``lerobot.policies.common.vla_utils.resize_with_pad_torch``, an exact copy of openpi's
  ``resize_with_pad_torch``: bilinear, ``align_corners=False``); ``plain`` stretches
  (bilinear, ``align_corners=False``). Frames already at the checkpoint's size are untouched.
* Frames may be HWC or CHW, uint8 or float in ``[0, 1]``; anything else, or an image that is
  not 3-D with 3 channels, is a :class:`~.policy.MalformedObservationError` naming the key.
* ``camera_map`` (``SENDER=CHECKPOINT_KEY``) and ``state_key`` rename a sender's keys (e.g.
  openpi's ``observation/image``, ``observation/state``; a camera may also be an entry of a
  nested ``images`` map, as vla-eval sends) onto the checkpoint's features.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

RESIZE_MODES = ("pad", "plain")
#: How a client's state arrives: ``raw`` (as the checkpoint's dataset had it; also the network's own
#: encoding, recognised by its size) or ``sincos`` (the sine and cosine of every joint the checkpoint
#: selects, per part: StarVLA's RoboCasa-GR1 ``PolicyWarper``, for a checkpoint that encodes no sines).
STATE_ENCODINGS = ("raw", "sincos")


@dataclass(frozen=True)
class InputOptions:
    """Image and key handling of a :class:`~.policy.ServedPolicy` (see the module docstring).

    Args:
        resize: ``"pad"`` (resize-with-pad, openpi / pi0.5) or ``"plain"`` (stretch).
        camera_map: sender key -> checkpoint camera key (``observation.images.*``).
        state_key: the sender's key for the checkpoint's ``observation.state``.
        state_encoding: one of :data:`STATE_ENCODINGS`.
    """

    resize: str = "pad"
    camera_map: Mapping[str, str] = field(default_factory=dict)
    state_key: str | None = None
    state_encoding: str = "raw"

    def __post_init__(self) -> None:
        if self.resize not in RESIZE_MODES:
            raise ValueError(f"resize must be one of {', '.join(RESIZE_MODES)}, got {self.resize!r}")
        if self.state_encoding not in STATE_ENCODINGS:
            raise ValueError(
                f"state encoding must be one of {', '.join(STATE_ENCODINGS)}, got {self.state_encoding!r}"
            )


def parse_camera_map(text: str | None) -> dict[str, str]:
    """``"a=observation.images.top,b=observation.images.wrist"`` -> ``{"a": ..., "b": ...}``."""
    mapping: dict[str, str] = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        sender, sep, target = item.partition("=")
        if not sep or not sender.strip() or not target.strip():
            raise ValueError(f"--camera-map entries are SENDER=CHECKPOINT_KEY, got {item!r}")
        if sender.strip() in mapping:
            raise ValueError(f"--camera-map maps {sender.strip()!r} twice")
        mapping[sender.strip()] = target.strip()
    return mapping


def resize_image(image: torch.Tensor, height: int, width: int, mode: str = "pad") -> torch.Tensor:
    """``(C, h, w)`` float in ``[0, 1]`` -> ``(C, height, width)``, by ``mode`` (``pad`` | ``plain``)."""
    if tuple(image.shape[-2:]) == (height, width):
        return image
    ratio = max(image.shape[-1] / width, image.shape[-2] / height)
    if mode == "pad" and (int(image.shape[-2] / ratio) < 1 or int(image.shape[-1] / ratio) < 1):
        raise ValueError(
            f"a {image.shape[-2]}x{image.shape[-1]} frame is too elongated to resize-with-pad to {height}x{width}"
        )
    if mode == "pad":
        from lerobot.policies.common.vla_utils import resize_with_pad_torch

        # Channels-last with a batch dimension, so that its layout guess (last dim <= 4) is exact.
        hwc = image.permute(1, 2, 0).unsqueeze(0).contiguous()
        return resize_with_pad_torch(hwc, height, width)[0].permute(2, 0, 1).contiguous()
    if mode == "plain":
        resized = torch.nn.functional.interpolate(
            image.unsqueeze(0), size=(height, width), mode="bilinear", align_corners=False
        )
        return resized[0].clamp(0.0, 1.0)
    raise ValueError(f"resize must be one of {', '.join(RESIZE_MODES)}, got {mode!r}")


def describe(value: Any) -> str:
    """A short description of a received value, for error messages."""
    if isinstance(value, np.ndarray):
        return f"array of shape {tuple(value.shape)} and dtype {value.dtype}"
    return f"{type(value).__name__} {value!r}"[:120]


def image_to_chw_float(key: str, value: Any, shape: tuple[int, ...], error: type[Exception]) -> torch.Tensor:
    """A frame (HWC or CHW, uint8 or float in [0, 1], any size) as a ``(C, h, w)`` float32 tensor."""
    channels, height, width = shape
    expected = f"an image array (H, W, {channels}) or ({channels}, H, W), uint8 or float in [0, 1]"
    if not isinstance(value, np.ndarray) or value.ndim != 3:
        raise error(
            f"{key} must be {expected} (the checkpoint's size is {height}x{width}), got {describe(value)}"
        )
    if value.shape == (channels, height, width):
        chw = value
    elif value.shape[-1] == channels:
        chw = np.moveaxis(value, -1, 0)
    elif value.shape[0] == channels:
        chw = value
    else:
        raise error(f"{key} must be {expected}, got shape {tuple(value.shape)}")
    if chw.shape[1] < 1 or chw.shape[2] < 1:
        raise error(f"{key} is an empty image of shape {tuple(value.shape)}")
    if value.dtype == np.uint8:
        return torch.from_numpy(np.array(chw, dtype=np.float32) / 255.0)
    if value.dtype.kind == "f":
        image = torch.from_numpy(np.array(chw, dtype=np.float32))
        if not torch.isfinite(image).all() or image.min() < 0.0 or image.max() > 1.0:
            raise error(f"{key}: float images must lie in [0, 1]")
        return image
    raise error(f"{key} must be uint8 (or float in [0, 1]), got dtype {value.dtype}")


def rename_keys(
    observation: Mapping[str, Any], options: InputOptions, state_feature: str | None
) -> dict[str, Any]:
    """The observation with ``camera_map`` / ``state_key`` senders renamed to checkpoint keys."""
    renamed = dict(observation)
    nested = observation.get("images")  # vla-eval style {"images": {camera: frame}}
    for sender, target in options.camera_map.items():
        if target in observation:
            continue
        if sender in observation:
            renamed[target] = renamed.pop(sender)
        elif isinstance(nested, Mapping) and sender in nested:
            renamed[target] = nested[sender]
    state_key = options.state_key
    if state_key and state_feature and state_key in observation and state_feature not in observation:
        renamed[state_feature] = renamed.pop(options.state_key)
    return renamed


def sender_names(options: InputOptions, state_feature: str | None) -> dict[str, str]:
    """checkpoint key -> the sender key mapped onto it (for error messages)."""
    names = {target: sender for sender, target in options.camera_map.items()}
    if options.state_key and state_feature:
        names[state_feature] = options.state_key
    return names
