"""The CI-sized rehearsal of every paper run (issue 20; ``make rehearse`` is the full one).

Six runs (LIBERO, SimplerEnv, RoboCasa-GR1 x both policies): published-format stand-ins, prepared,
each paper run script with size flags only on 2 CPU ranks under its recipe's engine in bf16, a
stop with a checkpoint, a resume, and evaluation through the benchmark's own path.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
TIMEOUT_S = 2400


@pytest.mark.slow
def test_every_paper_run_rehearses_end_to_end(tmp_path: Path):
    out = tmp_path / "rehearse"
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "rehearse.py"), "--size=ci", f"--output_dir={out}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    print(proc.stdout[-4000:])
    report = json.loads((out / "rehearse.json").read_text())
    rows = {row["run"]: row for row in report["rows"]}
    assert set(rows) == {
        f"{b}/{p}"
        for b in ("libero", "simplerenv", "robocasa_gr1")
        for p in ("pi05_layerroute", "starvla_layerroute")
    }
    failed = {run: row["result"] for run, row in rows.items() if not row["result"].startswith("ok")}
    assert not failed, failed
    assert all(row["step"] == 3 for row in rows.values())
    assert proc.returncode == 0
    # The table a person reads: a header, then a row per run with its step and result.
    lines = proc.stdout.splitlines()
    assert any(re.match(r"^run\s+step\s+result$", line) for line in lines)
    for run in rows:
        assert any(re.match(rf"^{re.escape(run)}\s+3\s+ok", line) for line in lines), run
