"""``lerobot-layerroute-ablate`` with the real tools on a three-task Fetch recording (CPU, offline).

The CI study (a module fixture): ``static`` and ``full``, one seed, two training steps of
batch 4 with a checkpoint after each, evaluated with ``lerobot-eval --env.type=gymnasium_robotics``
on two of the tasks (one 3-step episode each), the routed run analysed at both checkpoints
with ``lerobot-layerroute-analyze``. The tests read its table, CSV and JSON, compare the
batch digests of the two runs, and check that a finished study runs nothing again. The data
order across seeds and the MDS of an untrained checkpoint use the trainer and the analysis
in-process; training long enough for routing to move is marked ``slow``.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from lerobot_layerroute.ablate.cli import main
from lerobot_layerroute.ablate.config import parse_config
from lerobot_layerroute.ablate.digests import read_digests
from lerobot_layerroute.ablate.plan import Run, train_command
from lerobot_layerroute.ablate.presets import instructions
from lerobot_layerroute.ablate.results import routing_summary
from lerobot_layerroute.ablate.trainer_entry import BatchDigests
from lerobot_layerroute.ablate.variants import VARIANTS

TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")
EVAL_TASKS = ("FetchReach-v4", "FetchPickAndPlace-v4")
REPO_ID = "local/fetch3"

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def fetch3(tmp_path_factory):
    """Tokenizer + one 6-step expert episode of each Fetch task in one dataset (state padded to 20)."""
    from lerobot_layerroute.fixtures import build_tiny_tokenizer
    from lerobot_layerroute.fixtures.datasets import record_gymnasium_robotics_dataset

    tmp = tmp_path_factory.mktemp("ablate_fetch3")
    tokenizer = build_tiny_tokenizer(tmp / "tokenizer", texts=instructions())
    root = tmp / "fetch3"
    record_gymnasium_robotics_dataset(
        root, task=",".join(TASKS), repo_id=REPO_ID, num_episodes=1, episode_length=6, state_velocities=False
    )
    return {"root": root, "tokenizer": tokenizer, "tmp": tmp}


def tiny_args(fetch3, out: Path, *extra: str, tasks=EVAL_TASKS) -> list[str]:
    return [
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={fetch3['root']}",
        f"--env.tasks={','.join(tasks)}",
        f"--output_dir={out}",
        "--num_threads=1",
        "--train.policy.preset=tiny",
        f"--train.policy.tokenizer_name={fetch3['tokenizer']}",
        "--train.policy.tokenizer_max_length=32",
        "--train.policy.chunk_size=5",
        "--train.policy.n_action_steps=3",
        "--train.policy.device=cpu",
        "--train.policy.push_to_hub=false",
        "--train.wandb.enable=false",
        "--train.num_workers=0",
        "--train.log_freq=1",
        "--train.trainer.progress_bar=false",
        "--eval.policy.device=cpu",
        "--eval.env.state_velocities=false",
        "--eval.env.episode_length=3",
        "--eval.eval.use_async_envs=false",
        "--analyze.device=cpu",
        *extra,
    ]


CI_STUDY = (
    "--variants=static,full",
    "--seeds=7",
    "--steps=2",
    "--save_freq=1",
    "--batch_size=4",
    "--eval_episodes=1",
    "--eval_batch_size=1",
    "--analysis_samples=18",
    "--jobs=2",
)


@pytest.fixture(scope="module")
def ci_study(fetch3):
    import contextlib
    import io

    out = fetch3["tmp"] / "study"
    args = tiny_args(fetch3, out, *CI_STUDY)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(args)
    assert rc == 0, buf.getvalue()[-6000:]
    return {"out": out, "args": args, "stdout": buf.getvalue()}


@pytest.mark.slow
def test_ci_study_writes_the_table_csv_and_json(ci_study):
    res = ci_study["out"] / "custom"
    results = json.loads((res / "results.json").read_text())
    assert [(r["variant"], r["label"]) for r in results["rows"]] == [
        ("static", "static interface"),
        ("full", "VLM router + action-state reread"),
    ]
    assert results["tasks"] == list(EVAL_TASKS) and results["avg_label"] == "Avg2"
    for row in results["rows"]:
        seed = row["seeds"]["7"]
        assert seed["trained_steps"] == 2
        assert set(seed["tasks"]) == set(EVAL_TASKS)
        for task in EVAL_TASKS:
            assert (
                seed["tasks"][task]["n_episodes"] == 1 and 0.0 <= seed["tasks"][task]["pc_success"] <= 100.0
            )
            assert row["episodes"][task] == [1] and row["tasks"][task]["std"] is None  # one seed
        assert row["avg"]["mean"] == pytest.approx(
            sum(seed["tasks"][t]["pc_success"] for t in EVAL_TASKS) / 2
        )
    static, full = results["rows"]
    assert static["delta"]["avg"]["mean"] == 0.0
    assert full["delta"]["avg"]["mean"] == pytest.approx(full["avg"]["mean"] - static["avg"]["mean"])
    assert static["routing"] is None
    assert full["routing"]["final_step"] == 2 and set(full["routing"]["over_training"]) == {"1", "2"}
    final = full["seeds"]["7"]["routing"]["2"]
    assert set(final["tasks"]) == set(EVAL_TASKS) and len(final["bin_names"]) == 6
    for task in EVAL_TASKS:
        depth = final["tasks"][task]["depth"]
        assert all(sum(depth[b]) == pytest.approx(1.0) for b in final["bin_names"])

    md = (res / "results.md").read_text()
    assert "| Variant | Reach | PickAndPlace | Avg2 | Δ Avg2 | Seeds | Episodes / task |" in md
    table = [
        line for line in md.splitlines() if line.startswith("| static interface") or line.startswith("| VLM")
    ]
    assert len(table) == 3  # two success rows and the routing row
    assert table[0].endswith("| +0.0 | 1/1 | 1 |")
    with open(res / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["static", "full"]
    assert {
        "FetchReach-v4_mean",
        "FetchPickAndPlace-v4_mean",
        "avg_mean",
        "delta_avg_mean",
        "mds_mean",
    } <= set(rows[0])
    assert rows[1]["FetchReach-v4_episodes"] == "1" and rows[1]["mds_mean"] != ""
    assert (res / "figures" / "heatmap_full.png").is_file()
    assert (res / "figures" / "routing_over_training.png").is_file()
    assert not (res / "figures" / "heatmap_static.png").exists()
    # Evaluation: one lerobot-eval per task, the state padded as recorded.
    log = (ci_study["out"] / "runs/full/seed7/logs/eval_FetchPickAndPlace-v4.log").read_text().splitlines()[0]
    assert "--env.task=FetchPickAndPlace-v4" in log and "--env.state_pad_to=20" in log
    assert "ETA" in ci_study["stdout"] and "step 2/2 loss" in ci_study["stdout"]


def test_static_and_routed_runs_of_a_seed_see_the_same_batches(ci_study):
    runs = ci_study["out"] / "runs"
    static, full = (read_digests(runs / name / "seed7/train") for name in ("static", "full"))
    assert sorted(static) == [1, 2] and static == full
    results = json.loads((ci_study["out"] / "custom/results.json").read_text())
    assert results["data_order"]["across_variants"]["7"]["identical"] is True
    assert results["data_order"]["across_variants"]["7"]["steps"] == 2
    assert (
        "seed 7: identical batches in 2 runs over 2 steps"
        in (ci_study["out"] / "custom/results.md").read_text()
    )


def test_finished_study_runs_nothing_and_plans_only_what_is_missing(ci_study, capsys):
    assert main(ci_study["args"]) == 0
    out = capsys.readouterr().out
    assert "2 run(s) already complete" in out and "[ablate] 0 command(s) run" in out
    marker = ci_study["out"] / "runs/full/seed7/stages/eval_FetchPickAndPlace-v4.json"
    saved = marker.read_text()
    marker.unlink()
    try:
        assert main([*ci_study["args"], "--dry-run"]) == 0
        planned = [line for line in capsys.readouterr().out.splitlines() if line.startswith("$ ")]
        assert len(planned) == 1
        assert "lerobot-eval" in planned[0] and "--env.task=FetchPickAndPlace-v4" in planned[0]
        assert "runs/full/seed7" in planned[0]
    finally:
        marker.write_text(saved)


def _train_in_process(fetch3, out: Path, seed: int, *extra: str) -> dict[int, str]:
    """The study's own training command for ``static`` at ``seed``, run in this process with the digests."""
    from lerobot_layerroute.train import main as train_main

    cfg = parse_config(
        tiny_args(fetch3, out, "--variants=static", f"--seeds={seed}", "--steps=2", "--batch_size=4", *extra)
    )
    run = Run(cfg, VARIANTS["static"], seed)
    cmd = train_command(run)
    assert cmd[1:3] == ["-m", "lerobot_layerroute.ablate.trainer_entry"]
    assert train_main(cmd[3:], callbacks=[BatchDigests()]) == 0
    return read_digests(run.train_dir)


@pytest.mark.slow
def test_seeds_change_the_data_order_without_a_data_seed(fetch3, tmp_path):
    """The trainer seeds the data order from --seed (the paper's independent runs): the digests
    of two seeds of one variant differ, which also shows the digest check is not vacuous."""
    first = _train_in_process(fetch3, tmp_path / "a", 7)
    second = _train_in_process(fetch3, tmp_path / "b", 8)
    assert sorted(first) == sorted(second) == [1, 2]
    assert first != second


@pytest.mark.slow
def test_two_seeds_share_the_data_order_with_a_data_seed(fetch3, tmp_path):
    first = _train_in_process(fetch3, tmp_path / "a", 7, "--data_seed=0")
    second = _train_in_process(fetch3, tmp_path / "b", 8, "--data_seed=0")
    assert first == second and len(first) == 2


def _analyse(checkpoint: Path, fetch3, out: Path) -> dict:
    from lerobot_layerroute.diagnostics.analyze import main as analyze_main

    suites = out / "suites.json"
    out.mkdir(parents=True, exist_ok=True)
    from lerobot_layerroute.envs import get_task

    suites.write_text(json.dumps({t: {"tasks": [get_task(t).instruction]} for t in TASKS}))
    args = [
        f"--policy-path={checkpoint}",
        f"--dataset-repo-id={REPO_ID}",
        f"--dataset-root={fetch3['root']}",
        f"--suites={suites}",
        "--max-samples=12",
        "--device=cpu",
        f"--output-dir={out / 'analysis'}",
    ]
    assert analyze_main(args) == 0
    return routing_summary(out / "analysis" / "routing_report.json")


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", ["pi05_layerroute", "starvla_layerroute"])
def test_untrained_routed_checkpoint_has_zero_mds(fetch3, tmp_path, policy_type):
    """At initialisation every router is uniform: no change of MDS, no JS between the tasks."""
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    if policy_type == "starvla_layerroute":
        from lerobot_layerroute.fixtures import build_tiny_qwen3_vl

        tokenizer = build_tiny_qwen3_vl(tmp_path / "qwen", vocab_texts=instructions(), save_weights=False)
        extra = {"chunk_size": 5, "n_action_steps": 5}
    else:
        tokenizer, extra = (
            fetch3["tokenizer"],
            {"chunk_size": 5, "n_action_steps": 3, "tokenizer_max_length": 32},
        )
    ckpt = save_initial_checkpoint(
        tmp_path / "untrained",
        dataset_root=fetch3["root"],
        repo_id=REPO_ID,
        tokenizer_dir=tokenizer,
        policy_type=policy_type,
        **extra,
    )
    summary = _analyse(ckpt, fetch3, tmp_path)
    assert set(summary["tasks"]) == set(TASKS)
    assert summary["task_js"] == pytest.approx(0.0, abs=1e-9)
    assert summary["mean_normalized_entropy"] == pytest.approx(1.0, abs=1e-6)
    if policy_type == "pi05_layerroute":  # six bins, early / middle / late groups
        assert summary["mds"] == pytest.approx(0.0, abs=1e-9)
        assert summary["mds_raw"] > 0.2  # the paper's formula sees the causal memory's support
    else:  # the tiny DiT has three router sites: three bins, no groups, no MDS
        assert len(summary["bin_names"]) == 3 and summary["mds"] is None


@pytest.mark.slow
def test_routing_moves_after_training_on_three_fetch_tasks(tmp_path):
    """About 5 minutes on 2 cores: 150 steps of ``full`` on four episodes of each task."""
    from lerobot_layerroute.fixtures import build_tiny_tokenizer

    data = tmp_path / "data"
    fetch = {"root": data / "fetch3", "tokenizer": build_tiny_tokenizer(data / "tok", texts=instructions())}
    _record(fetch["root"])  # as --preset=fetch_tiny records, four episodes per task
    out = tmp_path / "study"
    args = tiny_args(
        fetch,
        out,
        "--variants=full",
        "--seeds=7",
        "--steps=150",
        "--save_freq=75",
        "--batch_size=16",
        "--analysis_samples=48",
        "--stages=train,analysis",
        tasks=TASKS,
    )
    args = [a for a in args if not a.startswith("--train.log_freq")] + ["--train.log_freq=25"]
    assert main(args) == 0
    results = json.loads((out / "custom/results.json").read_text())
    final = results["rows"][0]["seeds"]["7"]["routing"]["150"]
    # The routers left uniform routing: the depth profiles of the tasks and of the action-layer
    # groups moved (pi0.5's raw MDS is > 0 already at init, the diagnostics' MDS is its change).
    assert final["task_js"] > 1e-4
    assert abs(final["mds"]) > 1e-4 and final["mds_raw"] > 0
    assert final["mean_normalized_entropy"] < 0.999


def _record(root: Path) -> None:
    import subprocess
    import sys

    from lerobot_layerroute.ablate.presets import FETCH_RECORD

    cmd = [
        str(Path(sys.executable).parent / "lerobot-layerroute-record"),
        f"--env.task={','.join(TASKS)}",
        *FETCH_RECORD,
        f"--root={root}",
        f"--repo_id={REPO_ID}",
        "--num_episodes=4",
        "--image_format=image",
    ]
    subprocess.run(cmd, check=True, capture_output=True)


@pytest.mark.slow
def test_half_finished_training_resumes_with_the_same_batches(fetch3, ci_study, tmp_path, capsys):
    """A time-sliced run (one step per launch) stops half-way, then resumes from its checkpoint
    with ``--resume=true`` and sees the batches of the uninterrupted CI run of the same seed."""
    out = tmp_path / "study"
    args = tiny_args(
        fetch3,
        out,
        "--variants=static",
        "--seeds=7",
        "--steps=2",
        "--save_freq=1",
        "--batch_size=4",
        "--stages=train",
        "--train.trainer.steps_per_run=1",
    )
    assert main(args) == 0
    assert "training stopped at step 1 of 2" in capsys.readouterr().out
    run = out / "runs/static/seed7"
    assert json.loads((run / "train/checkpoints/last/trainer_state.json").read_text())["step"] == 1
    assert main(args) == 0
    assert "resume from step 1" in capsys.readouterr().out
    assert "--resume=true" in (run / "logs/train.log").read_text()
    assert read_digests(run / "train") == read_digests(ci_study["out"] / "runs/static/seed7/train")
    shutil.rmtree(out)
