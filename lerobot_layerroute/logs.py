"""One-line log messages where LeRobot's dependencies print a screen of traceback.

LeRobot 0.6.1 picks its video backend (``get_safe_default_video_backend``) by importing
torchcodec; without FFmpeg's shared libraries that import fails with a ~100-line message
holding five tracebacks, logged as a warning every time a dataset config is built. The
outcome, pyav, works: :class:`TorchcodecFallbackFilter` says so in one line and keeps the
full text at DEBUG level.
"""

from __future__ import annotations

import logging

#: The logger LeRobot reports the video-backend fallback on.
IMPORT_UTILS_LOGGER = "lerobot.utils.import_utils"
TORCHCODEC_FALLBACK = (
    "torchcodec cannot load FFmpeg's libraries (install FFmpeg 4 to 8 to use it); "
    "videos are decoded with pyav. Full message at DEBUG level."
)


class TorchcodecFallbackFilter(logging.Filter):
    """Shortens LeRobot's "Could not load libtorchcodec" warning to :data:`TORCHCODEC_FALLBACK`,
    said once per process (LeRobot repeats it for every dataset config)."""

    def __init__(self) -> None:
        super().__init__()
        self.said = False

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "libtorchcodec" not in message or "Falling back to 'pyav'" not in message:
            return True
        logging.getLogger(IMPORT_UTILS_LOGGER + ".detail").debug(message)
        if self.said:
            return False
        self.said = True
        record.msg, record.args = TORCHCODEC_FALLBACK, ()
        return True


def install_log_filters() -> None:
    """Add the filters once (idempotent)."""
    logger = logging.getLogger(IMPORT_UTILS_LOGGER)
    if not any(isinstance(f, TorchcodecFallbackFilter) for f in logger.filters):
        logger.addFilter(TorchcodecFallbackFilter())
