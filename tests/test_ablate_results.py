"""The study's table, CSV and JSON, resuming, and the batch digests, with the subprocesses faked.

``Runner.stream`` is replaced by :class:`FakeTools`, which writes what each tool would write
(checkpoints and batch digests, ``eval_info.json``, ``routing_report.json``) with known
numbers, so the aggregation (mean ± std over seeds, Δ paired by seed, episode counts) and
the skip / resume logic are checked exactly and quickly. The real tools run in
``test_ablate_study.py``.
"""

from __future__ import annotations

import csv
import json
import re
import statistics
from pathlib import Path
from types import SimpleNamespace

import pytest

from lerobot_layerroute.ablate.cli import main
from lerobot_layerroute.ablate.digests import compare, digest_indices, read_digests
from lerobot_layerroute.ablate.runner import Runner
from lerobot_layerroute.ablate.trainer_entry import BatchDigests

TASKS = ("FetchReach-v4", "FetchPush-v4")
BINS = ("E1", "E2", "M1", "M2", "L1", "L2")
#: pc_success of (run, seed, task): static is the worst, full the best, seeds differ by 10.
BASE = {"static": 40.0, "router-only": 50.0, "reread-only": 45.0, "full": 60.0}


def _flag(cmd, name):
    return next(a.split("=", 1)[1] for a in reversed(cmd) if a.startswith(name + "="))


def _run_of(path: str) -> tuple[str, int]:
    m = re.search(r"runs/([^/]+)/seed(\d+)/", path)
    assert m, path
    return m.group(1), int(m.group(2))


def success(run: str, seed: int, task: str) -> float:
    return BASE[run] + (10.0 if seed == 42 else 0.0) + (5.0 if task == "FetchPush-v4" else 0.0)


class FakeTools:
    """Stands in for the three tools: writes their outputs, records each call."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, list[str]]] = []

    def __call__(self, runner, cmd, log_path, run, stage):
        cmd = list(cmd)
        self.calls.append((run.name, stage.key, cmd))
        if stage.kind == "train":
            self.train(run, cmd)
        elif stage.kind == "eval":
            task = _flag(cmd, "--env.task")
            name, seed = _run_of(_flag(cmd, "--policy.path"))
            out = Path(_flag(cmd, "--output_dir"))
            out.mkdir(parents=True)
            n = int(_flag(cmd, "--eval.n_episodes"))
            pc = success(name, seed, task)
            group = {"pc_success": pc, "n_episodes": n}
            info = {"overall": group, "per_group": {task: group}, "per_task": []}
            (out / "eval_info.json").write_text(json.dumps(info))
        else:
            step = int(Path(_flag(cmd, "--output-dir")).name)
            out = Path(_flag(cmd, "--output-dir"))
            out.mkdir(parents=True)
            (out / "routing_report.json").write_text(json.dumps(fake_report(step)))
        return 0

    def train(self, run, cmd):
        steps, freq = int(_flag(cmd, "--steps")), int(_flag(cmd, "--save_freq"))
        ckpts = run.train_dir / "checkpoints"
        start = run.last_step() or 0 if "--resume=true" in cmd else 0
        if "--resume=true" not in cmd:
            assert not run.train_dir.exists(), "a fresh run must start in an empty output_dir"
        ckpts.mkdir(parents=True, exist_ok=True)
        with open(run.train_dir / "batch_digests.rank0.jsonl", "a") as f:
            for step in range(start + 1, steps + 1):
                # The data order depends on the seed only, as in the trainer.
                f.write(json.dumps({"step": step, "digest": f"{run.seed}-{step}", "frames": 4}) + "\n")
        for step in range(start + 1, steps + 1):
            if step % freq == 0 or step == steps:
                write_checkpoint(run, step)


def write_checkpoint(run, step: int) -> None:
    ckpts = run.train_dir / "checkpoints"
    d = ckpts / f"{step:06d}"
    (d / "pretrained_model").mkdir(parents=True, exist_ok=True)
    (d / "pretrained_model" / "config.json").write_text("{}")
    (d / "trainer_state.json").write_text(json.dumps({"step": step}))
    (d / "checkpoint.json").write_text(json.dumps({"files": {}}))
    last = ckpts / "last"
    if last.is_symlink() or last.exists():
        last.unlink()
    last.symlink_to(d.name)


def fake_report(step: int) -> dict:
    """A routing report whose two tasks drift apart with training (JS > 0 after step 0)."""
    sharp = step / 10.0

    def dist(k):
        w = [1.0 + sharp * (i == k) for i in range(6)]
        return [x / sum(w) for x in w]

    suite = {TASKS[0]: {b: dist(0) for b in BINS}, TASKS[1]: {b: dist(5) for b in BINS}}
    report = {
        "suites": list(TASKS),
        "bin_names": list(BINS),
        "slot_names": [f"V{i}" for i in range(1, 7)],
        "suite_bin_dist": suite,
        "bin_dist": {b: [(a + c) / 2 for a, c in zip(dist(0), dist(5))] for b in BINS},
        "mds": 0.01 * step,
        "mds_raw": 0.2 + 0.01 * step,
        "mean_normalized_entropy": 1.0 - 0.05 * step,
        "mean_deficit": 0.05 * step,
        "suite_metrics": {t: {"normalized_entropy": {"mean_value": 1.0 - 0.05 * step}} for t in TASKS},
    }
    return {"report": report, "samples": {t: 4 for t in TASKS}, "figures": {}}


@pytest.fixture
def fake_tools(monkeypatch):
    tools = FakeTools()
    monkeypatch.setattr(
        Runner, "stream", lambda self, cmd, log, run, stage: tools(self, cmd, log, run, stage)
    )
    return tools


def study_args(out: Path, *extra: str) -> list[str]:
    return [
        "--table=components",
        "--seeds=7,42",
        "--steps=4",
        "--save_freq=2",
        "--eval_episodes=10",
        "--dataset.repo_id=local/x",
        f"--dataset.root={out / 'no_dataset'}",
        f"--env.tasks={','.join(TASKS)}",
        f"--output_dir={out}",
        *extra,
    ]


def test_study_writes_the_table_csv_and_json(tmp_path, fake_tools, capsys):
    out = tmp_path / "study"
    assert main(study_args(out, "--jobs=3")) == 0  # evaluations and analyses of a run in parallel too
    # 8 runs: 8 trains + 16 evals + 2 routed variants x 2 seeds x 2 checkpoints
    assert len(fake_tools.calls) == 8 + 16 + 8
    res = out / "components"
    results = json.loads((res / "results.json").read_text())
    assert [r["variant"] for r in results["rows"]] == ["static", "router-only", "reread-only", "full"]
    assert results["task_labels"] == {"FetchReach-v4": "Reach", "FetchPush-v4": "Push"}
    for row in results["rows"]:
        for task in TASKS:
            values = [success(row["run"], s, task) for s in (7, 42)]
            assert row["tasks"][task]["mean"] == pytest.approx(statistics.mean(values))
            assert row["tasks"][task]["std"] == pytest.approx(statistics.stdev(values))
            assert row["episodes"][task] == [10]
        assert row["avg"]["mean"] == pytest.approx(BASE[row["run"]] + 5 + 2.5)
        # Δ is paired by seed: both seeds differ from static by the same amount, so std 0.
        assert row["delta"]["avg"]["mean"] == pytest.approx(BASE[row["run"]] - BASE["static"])
        assert row["delta"]["avg"]["std"] == pytest.approx(0.0)
        assert row["seeds_complete"] == 2
    routed = {r["variant"]: r["routing"] for r in results["rows"]}
    assert routed["static"] is None and routed["reread-only"] is None
    final = routed["full"]["final"]
    assert routed["full"]["final_step"] == 4 and final["mds"]["mean"] == pytest.approx(0.04)
    assert final["task_js"]["mean"] > 0 and set(routed["full"]["over_training"]) == {"2", "4"}
    # Every seed's runs saw the same batches; the seeds differ (data order follows --seed).
    order = results["data_order"]
    assert order["identical_across_variants"] is True
    assert order["across_variants"]["7"]["steps"] == 4 and len(order["across_variants"]["7"]["runs"]) == 4
    assert order["across_seeds"]["full"]["identical"] is False

    md = (res / "results.md").read_text()
    header = "| Variant | Reach | Push | Avg2 | Δ Avg2 | Seeds | Episodes / task |"
    assert header in md
    assert "| static interface | 45.0 ± 7.1 | 50.0 ± 7.1 | 47.5 ± 7.1 | +0.0 ± 0.0 | 2/2 | 10 |" in md
    assert (
        "| VLM router + action-state reread | 65.0 ± 7.1 | 70.0 ± 7.1 | 67.5 ± 7.1 | +20.0 ± 0.0 | 2/2 | 10 |"
        in md
    )
    assert "seed 7: identical batches in 4 runs over 4 steps" in md

    with open(res / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["static", "router-only", "reread-only", "full"]
    assert (
        float(rows[3]["delta_avg_mean"]) == pytest.approx(20.0) and rows[3]["FetchPush-v4_episodes"] == "10"
    )
    assert float(rows[3]["mds_mean"]) == pytest.approx(0.04) and rows[0]["mds_mean"] == ""
    with open(res / "results_per_seed.csv") as f:
        per_seed = list(csv.DictReader(f))
    assert len(per_seed) == 4 * 2 * 2
    figures = sorted(p.name for p in (res / "figures").iterdir())
    assert figures == ["heatmap_full.png", "heatmap_router-only.png", "routing_over_training.png"]
    assert "[ablate] 32 command(s) run" in capsys.readouterr().out


@pytest.mark.slow
def test_resuming_runs_only_what_is_missing(tmp_path, fake_tools, capsys):
    out = tmp_path / "study"
    assert main(study_args(out)) == 0
    fake_tools.calls.clear()
    assert main(study_args(out)) == 0  # finished: nothing runs
    assert fake_tools.calls == []
    assert "8 run(s) already complete" in capsys.readouterr().out

    runs = out / "runs"
    # (a) one evaluation lost; (b) a training killed after its step-2 checkpoint; (c) an analysis lost.
    (runs / "static/seed7/stages/eval_FetchPush-v4.json").unlink()
    half = runs / "full/seed42"
    for name in ("000004", "last"):
        p = half / "train/checkpoints" / name
        p.unlink() if p.is_symlink() else __import__("shutil").rmtree(p)
    (half / "train/checkpoints/last").symlink_to("000002")
    (half / "stages/train.json").unlink()
    __import__("shutil").rmtree(runs / "router-only/seed7/analysis/000002")
    assert main(study_args(out)) == 0
    done = [(run, key) for run, key, _ in fake_tools.calls]
    assert sorted(done) == sorted(
        [
            ("static/seed7", "eval_FetchPush-v4"),
            ("full/seed42", "train"),
            ("full/seed42", "eval_FetchReach-v4"),  # the resumed run's final checkpoint is new
            ("full/seed42", "eval_FetchPush-v4"),
            ("full/seed42", "analysis_000004"),  # step 2 was analysed before the kill
            ("router-only/seed7", "analysis_000002"),
        ]
    )
    train_cmd = next(cmd for run, key, cmd in fake_tools.calls if key == "train")
    assert "--resume=true" in train_cmd and "--seed=42" in train_cmd
    # The resumed run still saw the seed's batches (its digests were appended, then deduplicated).
    assert read_digests(half / "train") == {s: f"42-{s}" for s in range(1, 5)}
    results = json.loads((out / "components/results.json").read_text())
    assert results["data_order"]["identical_across_variants"] is True


def test_a_training_without_checkpoint_starts_over_and_changed_budgets_are_refused(
    tmp_path, fake_tools, capsys
):
    out = tmp_path / "study"
    args = study_args(out, "--variants=static", "--table=", "--seeds=7")
    (out / "runs/static/seed7/train").mkdir(parents=True)  # killed before its first checkpoint
    assert main(args) == 0
    assert fake_tools.calls[0][1] == "train" and "--resume=true" not in fake_tools.calls[0][2]
    capsys.readouterr()
    assert main([*args, "--steps=8"]) == 2
    assert "was trained with other settings" in capsys.readouterr().err
    fake_tools.calls.clear()
    # Launch-only flags (time slicing, logging) do not count as other settings.
    assert main([*args, "--train.trainer.steps_per_run=3", "--train.log_freq=7"]) == 0
    assert fake_tools.calls == []


def test_libero_route_controls_layout(tmp_path, fake_tools):
    """Table 7 on LIBERO: Spatial / Object / Goal / Long, Avg4, Δ Avg4 and Δ Long."""
    out = tmp_path / "study"
    BASE.update({k: 50.0 for k in ("uniform", "shallow", "middle", "deep", "independent")})
    args = ["--table=route-controls", "--env.type=libero", "--seeds=7", "--steps=2", "--save_freq=2"]
    assert main([*args, f"--output_dir={out}", "--stages=train,eval"]) == 0
    md = (out / "route-controls/results.md").read_text()
    assert (
        "| Variant | Spatial | Object | Goal | Long | Avg4 | Δ Avg4 | Δ Long | Seeds | Episodes / task |"
        in md
    )
    labels = [line.split(" | ")[0].lstrip("| ") for line in md.splitlines() if line.startswith("| ")][1:]
    assert labels[:7] == [
        "original static interface",
        "uniform route",
        "forced shallow route",
        "forced middle route",
        "forced deep route",
        "action-independent query",
        "current-state route",
    ]
    results = json.loads((out / "route-controls/results.json").read_text())
    current = results["rows"][-1]
    assert current["run"] == "full" and current["delta"]["long"]["mean"] == pytest.approx(20.0)


def test_batch_digests_callback_and_comparison(tmp_path):
    import torch

    trainer = SimpleNamespace(
        accelerator=SimpleNamespace(process_index=0), cfg=SimpleNamespace(output_dir=tmp_path), step=0
    )
    cb = BatchDigests()
    cb.on_fit_start(trainer)
    for step, batches in enumerate([[[0, 1], [2, 3]], [[4, 5], [6, 7]]], start=1):
        for micro, idx in enumerate(batches):
            cb.on_train_batch_start(trainer, {"index": torch.tensor(idx)}, micro)
        trainer.step = step
        cb.on_train_batch_end(trainer, {})
    digests = read_digests(tmp_path)
    assert digests == {1: digest_indices([0, 1, 2, 3]), 2: digest_indices([4, 5, 6, 7])}
    assert digest_indices([0, 1, 2, 3]) != digest_indices([1, 0, 2, 3])
    assert compare({"a": digests, "b": dict(digests)})["identical"] is True
    other = {1: digests[1], 2: "x"}
    assert compare({"a": digests, "b": other}) | {"runs": None} == {
        "runs": None,
        "steps": 2,
        "identical": False,
        "first_difference": 2,
    }
    assert compare({"a": digests})["identical"] is None
    with pytest.raises(KeyError, match="no 'index' column"):
        cb.on_train_batch_start(trainer, {"frame_index": torch.tensor([0])}, 0)
