"""``lerobot-layerroute-ablate``: the tables' rows, the flags, the pass-through groups and ``--dry-run``.

No subprocess runs here: the dry run only prints the commands (and writes nothing).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_layerroute.ablate import TABLES, VARIANTS, resolve_table
from lerobot_layerroute.ablate.cli import main
from lerobot_layerroute.ablate.config import (
    AblateConfigError,
    parse_config,
    split_pass_through,
)
from lerobot_layerroute.bench.policies import VARIANTS as BENCH_VARIANTS
from lerobot_layerroute.routing.config import ROUTE_RULES

FETCH2 = "FetchReach-v4,FetchPush-v4"


def _args(tmp_path, *extra: str) -> list[str]:
    return [
        "--dataset.repo_id=local/x",
        f"--dataset.root={tmp_path / 'no_dataset'}",
        f"--env.tasks={FETCH2}",
        f"--output_dir={tmp_path / 'study'}",
        *extra,
    ]


def test_components_rows_are_the_bench_variants():
    table = TABLES["components"]
    assert table.rows == ("static", "router-only", "reread-only", "full")
    for name in table.rows:
        v = VARIANTS[name]
        assert {"router": v.router, "reread": v.reread} == BENCH_VARIANTS[name]
    assert [table.label(n) for n in table.rows] == [
        "static interface",
        "VLM router only",
        "action-state reread only",
        "VLM router + action-state reread",
    ]


def test_route_controls_differ_only_in_the_route_and_keep_the_reread():
    table = TABLES["route-controls"]
    assert table.rows == ("static", "uniform", "shallow", "middle", "deep", "independent", "current")
    assert table.label("static") == "original static interface"
    routed = [VARIANTS[n] for n in table.rows[1:]]
    assert all(v.router and v.reread for v in routed)
    assert [v.route for v in routed] == ["uniform", "shallow", "middle", "deep", "independent", "current"]
    # Table 7's current-state route is Table 6's full interface: one run serves both.
    assert VARIANTS["current"].run_name == "full" and VARIANTS["static"].run_name == "static"
    assert TABLES["route-controls-supp"].rows == ("static", "static-mixture", "initial", "current")
    assert not VARIANTS["static-mixture"].reread


def test_every_variant_is_a_valid_routing_config():
    for v in VARIANTS.values():
        assert v.route in ROUTE_RULES
        cfg = v.routing_config()
        assert (cfg.router, cfg.reread, cfg.route) == (v.router, v.reread, v.route)
    assert VARIANTS["deep"].train_flags() == [
        "--policy.routing.router=true",
        "--policy.routing.reread=true",
        "--policy.routing.route=deep",
    ]


def test_tables_and_variant_lists_resolve_with_clear_errors():
    assert resolve_table(None).name == "components"
    assert resolve_table("static,full").rows == ("static", "full")
    assert resolve_table(None, ["uniform", "static"]).rows == ("uniform", "static")
    with pytest.raises(ValueError, match=r"Unknown --table='table8'.*components, route-controls"):
        resolve_table("table8")
    with pytest.raises(ValueError, match=r"Unknown variant.*nope"):
        resolve_table(None, ["static", "nope"])
    with pytest.raises(ValueError, match="either --table or --variants"):
        resolve_table("components", ["static"])


def test_pass_through_groups_are_split_off():
    own, groups = split_pass_through(
        [
            "--steps=3",
            "--train.policy.preset=tiny",
            "--eval.env.episode_length=9",
            "--analyze.device=cpu",
            "--dry-run",
        ]
    )
    assert own == ["--steps=3", "--dry_run=true"]
    assert groups == {
        "train": ["--policy.preset=tiny"],
        "eval": ["--env.episode_length=9"],
        "analyze": ["--device=cpu"],
    }


@pytest.mark.parametrize(
    ("flag", "use"),
    [
        ("--train.seed=3", "--seeds"),
        ("--train.policy.routing.route=deep", "--table / --variants"),
        ("--train.output_dir=x", "--output_dir"),
        ("--eval.env.task=FetchPush-v4", "--env.tasks"),
        ("--eval.eval.n_episodes=5", "--eval_episodes"),
        ("--analyze.max-samples=3", "--analysis_samples"),
    ],
)
def test_flags_the_study_sets_are_refused_in_pass_through(flag, use):
    with pytest.raises(AblateConfigError, match=f"use {use}"):
        split_pass_through([flag])


def test_parse_lists_defaults_and_errors(tmp_path):
    cfg = parse_config(
        _args(tmp_path, "--seeds=7,42", "--variants=static,full", "--train.policy.preset=tiny")
    )
    assert cfg.seeds == [7, 42] and cfg.table_spec.rows == ("static", "full")
    assert cfg.tasks == ["FetchReach-v4", "FetchPush-v4"] and cfg.train_args == ["--policy.preset=tiny"]
    assert cfg.resolved_save_freq == 7500 and cfg.checkpoint_steps() == [7500, 15000, 22500, 30000]
    assert parse_config(_args(tmp_path, "--seeds=[1,2]")).seeds == [1, 2]
    with pytest.raises(AblateConfigError, match="--output_dir is required"):
        parse_config(["--dataset.repo_id=local/x", f"--env.tasks={FETCH2}"])
    with pytest.raises(AblateConfigError, match=r"--dataset\.repo_id is required"):
        parse_config([f"--env.tasks={FETCH2}", f"--output_dir={tmp_path}"])
    with pytest.raises(AblateConfigError, match=r"--env\.tasks is empty"):
        parse_config(["--dataset.repo_id=local/x", f"--output_dir={tmp_path}"])
    with pytest.raises(AblateConfigError, match="lists a seed twice"):
        parse_config(_args(tmp_path, "--seeds=7,7"))
    with pytest.raises(AblateConfigError, match="must be a \\*_layerroute type"):
        parse_config(_args(tmp_path, "--policy=pi05"))
    with pytest.raises(AblateConfigError, match="--long_task=FetchSlide-v4 is not one of"):
        parse_config(_args(tmp_path, "--long_task=FetchSlide-v4"))


def test_libero_defaults_are_the_four_suites(tmp_path):
    cfg = parse_config(["--env.type=libero", f"--output_dir={tmp_path}", "--table=route-controls"])
    assert cfg.tasks == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert cfg.resolved_long_task == "libero_10" and cfg.dataset.repo_id == "HuggingFaceVLA/libero"


def test_dry_run_prints_every_command_and_writes_nothing(tmp_path, capsys):
    args = _args(tmp_path, "--variants=static,full", "--seeds=7,8", "--steps=4", "--save_freq=2", "--dry-run")
    assert main(args) == 0
    out = capsys.readouterr().out
    cmds = [line[2:].split() for line in out.splitlines() if line.startswith("$ ")]
    # per seed: static = train + 2 evals; full = train + 2 evals + 2 analyses (steps 2 and 4)
    assert len(cmds) == 2 * (3 + 5)
    assert "# 16 command(s) for 4 run(s)." in out
    trains = [c for c in cmds if "lerobot_layerroute.ablate.trainer_entry" in c]
    evals = [c for c in cmds if c[0].endswith("lerobot-eval")]
    analyses = [c for c in cmds if c[0].endswith("lerobot-layerroute-analyze")]
    assert (len(trains), len(evals), len(analyses)) == (4, 8, 4)
    assert {a for c in evals for a in c if a.startswith("--env.task=")} == {
        "--env.task=FetchReach-v4",
        "--env.task=FetchPush-v4",
    }
    assert all("--env.type=gymnasium_robotics" in c and "--eval.n_episodes=50" in c for c in evals)
    assert sorted(a.rsplit("/", 2)[-1] for c in analyses for a in c if a.startswith("--output-dir=")) == [
        "000002",
        "000002",
        "000004",
        "000004",
    ]
    assert not (tmp_path / "study").exists()


def test_runs_of_a_seed_share_seed_data_and_budget(tmp_path, capsys):
    """Across variants a seed's training commands differ only in the routing switches and the run."""
    assert main(_args(tmp_path, "--table=components", "--seeds=7", "--steps=10", "--dry-run")) == 0
    trains = [
        line[2:].split()
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("$ ") and "trainer_entry" in line
    ]
    assert len(trains) == 4

    def shared(cmd):
        return [a for a in cmd if not a.startswith(("--policy.routing.", "--output_dir=", "--job_name="))]

    assert all(shared(c) == shared(trains[0]) for c in trains)
    assert "--seed=7" in trains[0] and "--steps=10" in trains[0] and "--save_freq=2" in trains[0]
    switches = {tuple(a for a in c if a.startswith("--policy.routing.")) for c in trains}
    assert len(switches) == 4


def test_the_tool_builds_on_the_command_lines_only():
    """Import direction (routing <- policies <- tools): the study never imports a policy package,
    and importing its CLI loads neither torch nor LeRobot (they come with the subprocesses)."""
    package = Path(__file__).resolve().parents[1] / "lerobot_layerroute" / "ablate"
    for path in package.glob("*.py"):
        text = path.read_text()
        assert "lerobot_layerroute.policies" not in text and "from ..policies" not in text, path.name
    code = (
        "import json, sys; import lerobot_layerroute.ablate.cli, lerobot_layerroute.ablate.results; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('lerobot', 'lerobot_layerroute', 'torch'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    modules = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert {m.split(".")[1] for m in modules if m.startswith("lerobot_layerroute.")} <= {"ablate", "bench"}
    assert not {m for m in modules if m.split(".")[0] in ("lerobot", "torch")}
