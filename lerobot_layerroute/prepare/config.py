"""Flags of ``lerobot-layerroute-prepare`` (a draccus dataclass, like LeRobot's scripts)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.datasets.utils import DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_VIDEO_FILE_SIZE_IN_MB

from .errors import PrepareError


@dataclass
class PrepareConfig:
    """``--input_dir=SRC --output_dir=DST [--cameras=KEY,...] [--task_from=...] [--skip_broken=true]``.

    * ``input_dir``: a LeRobot v2.0 or v2.1 dataset folder (``meta/info.json``, ``data/``, ``videos/``).
    * ``output_dir``: where the v3.0 dataset is written. A non-empty folder is refused unless it was
      prepared from the same source with the same flags (then nothing is done) or ``--overwrite=true``
      (then it is replaced, once the new copy is complete).
    * ``cameras``: comma-separated camera keys to keep (``observation.images.image_0`` or ``image_0``);
      the others are neither decoded nor copied. Default: every camera.
    * ``task_from``: the column holding each frame's task: ``task_index`` or an annotation named in
      ``meta/modality.json`` (``human.coarse_action`` or its column ``annotation.human.coarse_action``).
      Default: the annotation ``meta/modality.json`` names (GR00T), else ``task_index``.
    * ``skip_broken``: leave out episodes whose files are missing or unreadable (they are listed);
      without it such an episode is an error.
    * ``data_file_size_in_mb`` / ``video_file_size_in_mb``: LeRobot v3.0 file sizes (its defaults).
    """

    input_dir: str | None = None
    output_dir: str | None = None
    cameras: str | None = None
    task_from: str | None = None
    skip_broken: bool = False
    overwrite: bool = False
    data_file_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB
    video_file_size_in_mb: int = DEFAULT_VIDEO_FILE_SIZE_IN_MB

    @property
    def input_path(self) -> Path:
        if not self.input_dir:
            raise PrepareError("--input_dir is required (a LeRobot v2.0 or v2.1 dataset folder).")
        return Path(self.input_dir).expanduser().resolve()

    @property
    def output_path(self) -> Path:
        if not self.output_dir:
            raise PrepareError("--output_dir is required (where the LeRobot v3.0 dataset is written).")
        return Path(self.output_dir).expanduser().resolve()

    def camera_list(self) -> list[str] | None:
        """``--cameras`` split on commas, or None for every camera."""
        if self.cameras is None:
            return None
        names = [c.strip() for c in self.cameras.split(",") if c.strip()]
        if not names:
            raise PrepareError("--cameras is empty: name at least one camera key, or leave the flag out.")
        return names

    def options(self) -> dict:
        """The flags that change the output (recorded with it, for re-runs)."""
        return {
            "cameras": self.camera_list(),
            "task_from": self.task_from,
            "skip_broken": self.skip_broken,
            "data_file_size_in_mb": self.data_file_size_in_mb,
            "video_file_size_in_mb": self.video_file_size_in_mb,
        }
