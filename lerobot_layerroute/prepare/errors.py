"""The one error type of ``lerobot-layerroute-prepare`` (issue 20)."""

from __future__ import annotations


class PrepareError(ValueError):
    """A source folder that cannot be turned into LeRobot v3.0; the message names the folder, the
    file or flag at fault, what was found and the fix."""
