"""The installed plugin is found by LeRobot's own discovery; the routing core stays LeRobot-free.

Each check runs in a fresh interpreter of its own; a module fixture starts both at once, so
they run side by side.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator

import pytest

CODE = {
    "discovery": (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "register_third_party_plugins()\n"
        "known = PreTrainedConfig.get_known_choices()\n"
        "print('pi05_layerroute' in known, 'starvla_layerroute' in known)\n"
    ),
    "routing_core": (
        "import sys\n"
        "import lerobot_layerroute.routing, lerobot_layerroute.diagnostics\n"
        "print(any(m == 'lerobot' or m.startswith('lerobot.') for m in sys.modules))\n"
    ),
}


@pytest.fixture(scope="module")
def run() -> Iterator[Callable[[str], str]]:
    """``run(name)``: the stripped stdout of ``CODE[name]``, each started in its own interpreter up front."""
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for name, code in CODE.items()
    }

    def result(name: str) -> str:
        proc = procs[name]
        stdout, stderr = proc.communicate(timeout=120)
        if proc.returncode != 0:
            raise subprocess.CalledProcessError(proc.returncode, proc.args, stdout, stderr)
        return stdout.strip()

    try:
        yield result
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_lerobot_discovers_both_policy_types(run):
    assert run("discovery") == "True True"


def test_routing_core_imports_nothing_from_lerobot(run):
    assert run("routing_core") == "False"
