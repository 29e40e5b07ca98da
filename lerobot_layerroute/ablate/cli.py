"""``lerobot-layerroute-ablate``: train, evaluate and analyse every row of an ablation table.

::

    lerobot-layerroute-ablate --table=components --policy=pi05_layerroute --seeds=7,42,41 \\
        --dataset.repo_id=local/fetch3 --dataset.root=DIR \\
        --env.type=gymnasium_robotics --env.tasks=FetchReach-v4,FetchPush-v4,FetchPickAndPlace-v4 \\
        --steps=1500 --batch_size=32 --save_freq=500 --eval_episodes=20 --output_dir=outputs/ablate \\
        --train.policy.preset=tiny --train.policy.tokenizer_name=TOK --eval.policy.device=cpu [--dry-run]

    lerobot-layerroute-ablate --preset=fetch_tiny --table=components --output_dir=outputs/study

For every variant of the table (``--table=components|route-controls|route-controls-supp`` or
``--variants=static,full,...``) and every seed it

1. trains with ``lerobot-layerroute-train`` (``--recipe``: under ``accelerate launch``): the
   same seed, dataset, budget and flags for every variant, only the routing switches differ
   (``--policy.routing.{router,reread,route}``), every ``--save_freq`` steps a checkpoint;
2. evaluates the final checkpoint with ``lerobot-eval`` on each task of ``--env.tasks``, one
   task per evaluation (``--env.type=libero``: the four suites by default);
3. analyses every saved checkpoint of the routed variants with ``lerobot-layerroute-analyze``,
   one suite per task (depth distributions, entropy, deficit, MDS; the study adds the JS
   between tasks);

then writes ``results.json``, ``results.csv``, ``results_per_seed.csv``, ``results.md`` (the
paper's layout: per-task success, the average, Δ against static; mean ± std over seeds;
episode counts) and the figures under ``--output_dir``. A finished stage is skipped when the
study is started again, a half-finished training resumes from its last checkpoint, and
``--dry-run`` prints every command still to run. Flags: :mod:`lerobot_layerroute.ablate.config`
(``--train.*``, ``--eval.*`` and ``--analyze.*`` pass through to the three tools).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .config import AblateConfig, AblateConfigError, parse_config
from .plan import subprocess_env, write_suites_file
from .runner import Runner, fmt_duration


def _help() -> str:
    import dataclasses

    from . import config as config_module

    lines = [__doc__ or "", config_module.__doc__ or "", "Study flags (defaults):"]

    def walk(cls, prefix=""):
        for f in dataclasses.fields(cls):
            if f.name.endswith("_args"):
                continue
            if dataclasses.is_dataclass(f.type if not isinstance(f.type, str) else None):
                walk(f.type, prefix + f.name + ".")
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            if dataclasses.is_dataclass(default):
                walk(type(default), prefix + f.name + ".")
                continue
            lines.append(f"  --{prefix}{f.name}={default}")

    walk(AblateConfig)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in args):
        print(_help())
        return 0
    try:
        cfg = parse_config(args)
    except AblateConfigError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    runner = Runner(cfg)
    out = Path(cfg.output_dir)
    table = cfg.table_spec
    print(
        f"[ablate] {table.title} ({', '.join(table.rows)}) for {cfg.policy}, seeds {cfg.seeds}, "
        f"{cfg.steps} steps, tasks {', '.join(cfg.tasks) or '-'} -> {out}",
        flush=True,
    )
    try:
        from .prepare import prepare

        prepare(cfg, subprocess_env(cfg), runner.log)
        if cfg.dry_run:
            runner.dry_run()
            return 0
        cfg.results_dir.mkdir(parents=True, exist_ok=True)
        (cfg.results_dir / "study.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        write_suites_file(cfg)
        failures = runner.run()
    except AblateConfigError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("\n[ablate] interrupted; start the same command again to continue.", file=sys.stderr)
        return 130
    from .results import write_results

    results = write_results(cfg)
    elapsed = fmt_duration(time.monotonic() - runner.progress.started)
    res = cfg.results_dir
    print()
    print((res / "results.md").read_text())
    print(f"[ablate] results: {res / 'results.md'}, {res / 'results.csv'}, {res / 'results.json'}")
    if results.get("figures", {}).get("heatmaps") or results.get("figures", {}).get("routing_over_training"):
        print(f"[ablate] figures: {res / 'figures'}")
    print(f"[ablate] {len(runner.executed)} command(s) run in {elapsed}")
    if failures:
        print(f"[ablate] {len(failures)} stage(s) failed:", file=sys.stderr)
        for failure in failures:
            print(f"  {failure}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
