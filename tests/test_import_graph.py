"""Imports run one way: routing <- policies <- tools, and the generic trainer knows no LayerRoute.

Each package is imported in a fresh interpreter; the test lists the project modules (and
LeRobot) that came with it.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROJECT = "lerobot_layerroute"


def _modules_after_import(module: str) -> set[str]:
    code = (
        f"import json, sys; import {module}; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('lerobot', 'lerobot_layerroute'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _project_packages(modules: set[str]) -> set[str]:
    """Second-level project packages (``lerobot_layerroute.<name>``) among ``modules``."""
    return {m.split(".")[1] for m in modules if m.startswith(PROJECT + ".")}


@pytest.mark.parametrize(
    ("module", "allowed"),
    [
        ("lerobot_layerroute.routing", {"routing"}),
        ("lerobot_layerroute.diagnostics", {"diagnostics", "routing"}),
        ("lerobot_layerroute.training", {"training"}),
        # envs is a tool: it checks checkpoints with the policies' feature comparison.
        ("lerobot_layerroute.envs", {"envs", "policies", "routing"}),
    ],
)
def test_package_pulls_in_only_what_it_builds_on(module, allowed):
    modules = _modules_after_import(module)
    assert _project_packages(modules) <= allowed, sorted(m for m in modules if m.startswith(PROJECT + "."))


@pytest.mark.parametrize("module", ["lerobot_layerroute.routing", "lerobot_layerroute.diagnostics"])
def test_core_packages_need_no_lerobot(module):
    assert not {m for m in _modules_after_import(module) if m.split(".")[0] == "lerobot"}


def test_policies_build_on_routing_only():
    packages = _project_packages(_modules_after_import("lerobot_layerroute.policies"))
    assert packages <= {"policies", "routing"}, packages
