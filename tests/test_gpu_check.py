"""``scripts/gpu_check.sh`` in its CPU form (tiny preset): one JSON file, both policies, every
latency row positive, the ratios consistent, the CUDA-only modes skipped with a reason, one
training step per variant with its step ratio, and the budget guard."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "gpu_check.sh"


def _load_tool():
    """``scripts/gpu_check.py`` (a tool, not a package module), imported from its file."""
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "scripts" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


gpu_check = _load_tool()


@pytest.fixture(scope="module")
def cpu_report(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("gpu_check") / "gpu_check.json"
    env = dict(os.environ, PYTHON=sys.executable, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="2")
    proc = subprocess.run(
        ["bash", str(SCRIPT), "--device", "cpu", "--preset", "tiny", "--out", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["out"] == str(out)
    return json.loads(out.read_text())


def _ratios_consistent(rows: list[dict], reference: str) -> None:
    ref = next(r for r in rows if r["variant"] == reference)
    for r in rows:
        assert r[f"inference_ratio_to_{reference}"] == pytest.approx(
            r["inference_median_ms"] / ref["inference_median_ms"], rel=1e-9
        )
        assert r[f"inference_mean_ratio_to_{reference}"] == pytest.approx(
            r["inference_mean_ms"] / ref["inference_mean_ms"], rel=1e-9
        )


@pytest.mark.slow
def test_cpu_check_latency_rows(cpu_report):
    settings = cpu_report["settings"]
    assert settings["device"] == "cpu" and settings["preset"] == "tiny" and settings["dtype"] == "float32"
    expected = {
        "pi05": ["static", "router-only", "full", "lerobot"],
        "starvla": ["static", "router-only", "full"],
    }
    for policy, variants in expected.items():
        eager = cpu_report["latency"][policy]["eager"]
        assert eager["status"] == "done" and eager["errors"] == {}, eager
        rows = eager["rows"]
        assert [r["variant"] for r in rows] == variants
        for r in rows:
            assert r["inference_median_ms"] > 0 and r["inference_mean_ms"] > 0
            assert r["iters_done"] == settings["iters"]
        _ratios_consistent(rows, "static")
        if policy == "pi05":
            _ratios_consistent(rows, "lerobot")
            assert rows[-1]["lerobot_compile_model"] is False
        else:
            assert not any(k.endswith("_to_lerobot") for r in rows for k in r)


@pytest.mark.slow
def test_cpu_check_skips_the_compiled_modes_with_reasons(cpu_report):
    skipped = {s["phase"]: s["reason"] for s in cpu_report["skipped"]}
    for policy in ("pi05", "starvla"):
        assert "CUDA" in skipped[f"{policy}:cudagraphs"]
        assert "--phases" in skipped[f"{policy}:compile"]
        for mode in ("compile", "cudagraphs"):
            assert cpu_report["latency"][policy][mode]["status"] == "skipped"
    assert cpu_report["complete"] is False and cpu_report["problems"] == {}
    assert cpu_report["elapsed_s"] < cpu_report["settings"]["budget_s"]


@pytest.mark.slow
def test_cpu_check_training_step(cpu_report):
    for policy in ("pi05", "starvla"):
        train = cpu_report["training"][policy]
        assert train["status"] == "done", train
        runs = train["variants"]
        assert set(runs) == {"static", "full"}
        for run in runs.values():
            assert run["micro_batch"] == train["micro_batch"] >= 1
            assert run["step_median_ms"] > 0 and run["params"] > 0
            assert run["peak_bytes"] is None and "CUDA" in run["peak_note"]
        assert runs["full"]["params"] > runs["static"]["params"]
        assert train["train_step_ratio_routed_to_static"] == pytest.approx(
            runs["full"]["step_median_ms"] / runs["static"]["step_median_ms"], rel=1e-9
        )
        planner = train["planner"]
        assert planner["kwargs"]["world_size"] == 1 and planner["kwargs"]["strategy"] == "ddp"
        assert planner["kwargs"]["gradient_checkpointing"] is True
        if planner["status"].startswith("planner unavailable"):  # the planner module is optional
            assert train["micro_batch"] == 1 and "planner unavailable" in train["note"]
            continue
        assert planner["status"] == "done", planner
        assert train["micro_batch"] == planner["micro_batch"] == 1  # on a CPU: --micro-batch 1, one plan
        assert planner["plan"]["micro_batch"] == 1 and planner["plan"]["world_size"] == 1
        for run in runs.values():
            assert run["planned_peak_bytes"] == planner["planned_peak_bytes"] > 0


def test_budget_guard_skips_what_does_not_fit(tmp_path, capsys):
    out = tmp_path / "guard.json"
    argv = ["--device", "cpu", "--preset", "tiny", "--out", str(out), "--budget-s", "15"]
    assert gpu_check.main(argv) == 0
    report = json.loads(out.read_text())
    reasons = {s["phase"]: s["reason"] for s in report["skipped"]}
    assert reasons["pi05:eager"].startswith("time budget") and reasons["starvla:train"].startswith(
        "time budget"
    )
    assert report["latency"]["pi05"]["eager"]["status"] == "skipped"
    assert report["training"]["pi05"]["status"] == "skipped" and report["complete"] is False


@pytest.mark.slow
def test_bf16_path_on_cpu(tmp_path):
    """StarVLA's bf16 inference (bf16 weights, float32 LayerRoute, autocast) runs on a CPU too."""
    out = tmp_path / "bf16.json"
    argv = ["--device", "cpu", "--preset", "tiny", "--dtype", "bfloat16", "--out", str(out)]
    assert gpu_check.main([*argv, "--phases", "starvla:eager", "--warmup", "1", "--iters", "1"]) == 0
    eager = json.loads(out.read_text())["latency"]["starvla"]["eager"]
    assert eager["status"] == "done" and "autocast" in eager["precision"]
    assert all(r["inference_median_ms"] > 0 for r in eager["rows"])


def test_plan_worker_asks_the_planner_for_the_largest_micro_batch(monkeypatch):
    """The GPU path: the planner's own search (``largest_micro_batch``), then the plan at its answer."""
    memory = pytest.importorskip("lerobot_layerroute.bench.memory")
    gib, calls = 2**30, []

    def plan_training(policy, preset, *, micro_batch, **settings):  # 10 GiB + 3 GiB per sample
        calls.append((policy, preset, settings))
        row = {"micro_batch": micro_batch, "peak": (10 + 3 * micro_batch) * gib}
        fits = lambda size: row["peak"] <= memory.usable_bytes(size)  # noqa: E731
        return SimpleNamespace(peak=row["peak"], fits=fits, to_row=lambda: row)

    monkeypatch.setattr(memory, "plan_training", plan_training)
    device = 80 * gib
    spec = {
        "policy": "pi05",
        "preset": "full",
        "device_bytes": device,
        "kwargs": gpu_check.planner_kwargs("bf16"),
        "micro_batch": None,
        "limit": None,
    }
    out = gpu_check.plan_worker(spec)
    expected = max(b for b in range(1, 100) if (10 + 3 * b) * gib <= memory.usable_bytes(device))
    assert out["status"] == "done" and out["largest_micro_batch"] == out["micro_batch"] == expected
    assert out["planned_peak_bytes"] == out["plan"]["peak"] == (10 + 3 * expected) * gib
    settings = {"world_size": 1, "strategy": "ddp", "mixed_precision": "bf16", "gradient_checkpointing": True}
    assert calls and all(c == ("pi05", "full", settings) for c in calls)
