"""``lerobot-layerroute-serve`` as a subprocess for the serving tests."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from lerobot_layerroute.fixtures import subprocess_env


class ServerProcess:
    """``python -m lerobot_layerroute.serving.serve --port 0`` with ``extra`` flags; :meth:`wait` gives the port."""

    def __init__(self, checkpoint: Path, *extra: str) -> None:
        cmd = [sys.executable, "-m", "lerobot_layerroute.serving.serve", f"--checkpoint={checkpoint}"]
        cmd += ["--host=127.0.0.1", "--port=0", *extra]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=subprocess_env()
        )
        self.lines: list[str] = []
        self.port: int | None = None
        self._bound = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            match = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", line)
            if match:
                self.port = int(match.group(1))
                self._bound.set()
        self._bound.set()

    def wait(self, timeout: float) -> int:
        if not self._bound.wait(timeout) or self.port is None:
            self.proc.kill()
            pytest.fail("the server did not start:\n" + "".join(self.lines)[-4000:])
        return self.port

    def output(self) -> str:
        return "".join(self.lines)

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)
