"""``--cameras``: which of a folder's cameras are kept (the others are neither decoded nor copied)."""

from __future__ import annotations

from .errors import PrepareError
from .layout import SourceLayout


def select_cameras(layout: SourceLayout, requested: list[str] | None) -> list[str]:
    """The kept camera keys in the folder's order. A name is a full key (``observation.images.image_0``)
    or its last part (``image_0``); an unknown one is an error listing the folder's cameras."""
    available = layout.camera_keys
    if requested is None:
        return available
    chosen = set()
    for name in requested:
        matches = [k for k in available if k == name or k.rsplit(".", 1)[-1] == name]
        if len(matches) != 1:
            problem = (
                "matches no camera" if not matches else f"matches several cameras ({', '.join(matches)})"
            )
            raise PrepareError(
                f"--cameras: {name!r} {problem} of {layout.root}; its cameras are: "
                f"{', '.join(available) or 'none'}."
            )
        chosen.add(matches[0])
    return [k for k in available if k in chosen]
