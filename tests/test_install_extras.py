"""The set `make test` installs is consistent: pip finds no broken requirement, and every extra that
the Makefile's install line names is declared in pyproject.toml.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _makefile_extras() -> list[str]:
    text = (ROOT / "Makefile").read_text()
    match = re.search(r'pip install -e "\.\[([^\]]+)\]"', text)
    assert match, 'no `pip install -e ".[...]"` line in Makefile'
    return [name.strip() for name in match.group(1).split(",")]


def test_pip_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True, timeout=300)
    print(proc.stdout, proc.stderr, sep="")
    assert proc.returncode == 0, f"pip check failed:\n{proc.stdout}{proc.stderr}"


def test_makefile_extras_are_declared():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    extras = _makefile_extras()
    assert {"libero", "metaworld", "sim"} <= set(extras), extras
    missing = [name for name in extras if name not in declared]
    assert not missing, f"Makefile installs undeclared extras {missing}; pyproject has {sorted(declared)}"
