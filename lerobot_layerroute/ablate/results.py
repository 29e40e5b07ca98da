"""Collecting the study: per-task success from ``eval_info.json``, routing from ``routing_report.json``.

:func:`collect` reads what the runs have produced (missing cells stay empty, so a partial
study still gives a table) and :func:`write_results` writes

* ``results.json``: the configuration, every row with its per-seed numbers, the mean ± std
  over seeds, Δ against the static interface (paired by seed), the episode counts, the
  routing analysis of every analysed checkpoint and the batch-order check;
* ``results.csv`` (one line per row, as the table) and ``results_per_seed.csv`` (one line
  per row, seed and task);
* ``results.md``: the table laid out like the paper's (per-task success, the task average,
  Δ against static), then the routing at the final checkpoint and the data-order check;
* ``figures/heatmap_<variant>.png`` (routed rows) and ``figures/routing_over_training.png``.

Std is the sample standard deviation over seeds (n - 1); a single seed has none. Success is
``pc_success`` of ``eval_info.json``'s ``per_group[<task>]`` (LeRobot's per-suite aggregate;
for LIBERO the suite's tasks, ``--eval_episodes`` episodes each).
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from itertools import combinations
from pathlib import Path
from typing import Any

from .config import LIBERO_SUITES, AblateConfig
from .digests import compare, read_digests
from .plan import Run
from .variants import REFERENCE, VARIANTS

ROUTING_METRICS = ("mds", "mds_raw", "mean_normalized_entropy", "mean_deficit", "task_js")


# ---------------------------------------------------------------------- small statistics
def mean_std(values: Iterable[float | None]) -> dict[str, Any]:
    """``{"mean", "std", "n"}`` over the non-missing values (std: n - 1; None for n < 2)."""
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return {"mean": None, "std": None, "n": 0}
    m = sum(xs) / len(xs)
    std = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else None
    return {"mean": m, "std": std, "n": len(xs)}


def task_label(cfg: AblateConfig, task: str) -> str:
    """Column name of a task: LIBERO's Spatial / Object / Goal / Long, ``Reach`` for FetchReach-v4."""
    if cfg.env.type == "libero" and task in LIBERO_SUITES:
        return LIBERO_SUITES[task]
    if cfg.env.type == "gymnasium_robotics":
        return re.sub(r"-v\d+$", "", re.sub(r"^(Fetch|AdroitHand)", "", task)) or task
    return task


def avg_label(cfg: AblateConfig) -> str:
    return f"Avg{len(cfg.tasks)}"


# ---------------------------------------------------------------------- reading one run
def read_eval(eval_dir: Path, task: str) -> dict[str, Any] | None:
    """``{"pc_success", "n_episodes", "subtasks"}`` of one ``lerobot-eval`` output, or None."""
    path = Path(eval_dir) / "eval_info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    group = (info.get("per_group") or {}).get(task) or info.get("overall") or {}
    if group.get("pc_success") is None:
        return None
    subtasks = {}
    for entry in info.get("per_task") or []:
        successes = (entry.get("metrics") or {}).get("successes") or []
        if successes:
            key = f"{entry.get('task_group')}/{entry.get('task_id')}"
            subtasks[key] = {
                "pc_success": 100.0 * sum(map(bool, successes)) / len(successes),
                "n": len(successes),
            }
    return {
        "pc_success": float(group["pc_success"]),
        "n_episodes": int(group.get("n_episodes", 0)),
        "subtasks": subtasks,
    }


def routing_summary(report_file: Path) -> dict[str, Any] | None:
    """The study's view of one ``routing_report.json``: MDS, entropy, deficit, per-task depth, JS between tasks."""
    from lerobot_layerroute.diagnostics import js_divergence

    try:
        result = json.loads(Path(report_file).read_text())
    except (OSError, ValueError):
        return None
    r = result.get("report", result)
    suites = list(r.get("suites") or [])
    bins = list(r.get("bin_names") or [])
    suite_dist = r.get("suite_bin_dist") or {}
    pairs = {}
    for u, v in combinations(suites, 2):
        values = [float(js_divergence(suite_dist[u][b], suite_dist[v][b])) for b in bins]
        pairs[f"{u}|{v}"] = sum(values) / len(values) if values else None
    metrics = r.get("suite_metrics") or {}
    tasks = {}
    for u in suites:
        m = metrics.get(u) or {}
        tasks[u] = {
            "depth": suite_dist.get(u),
            **{
                name: (m.get(name) or {}).get("mean_value")
                for name in ("normalized_entropy", "expected_layer", "deep_mass")
            },
        }
    js_values = [v for v in pairs.values() if v is not None]
    return {
        "mds": r.get("mds"),
        "mds_raw": r.get("mds_raw", r.get("mds")),
        "mean_normalized_entropy": r.get("mean_normalized_entropy"),
        "mean_deficit": r.get("mean_deficit"),
        "task_js": sum(js_values) / len(js_values) if js_values else None,
        "task_js_pairs": pairs,
        "pairwise_js": r.get("pairwise_js"),
        "bin_names": bins,
        "slot_names": r.get("slot_names"),
        "bin_dist": r.get("bin_dist"),
        "bin_support": r.get("bin_support"),
        "tasks": tasks,
        "samples": result.get("samples"),
        "figures": result.get("figures"),
    }


def read_run(run: Run) -> dict[str, Any]:
    cfg = run.cfg
    tasks = {}
    for task in cfg.tasks:
        result = read_eval(run.eval_dir(task), task)
        if result is not None:
            tasks[task] = result
    values = [tasks[t]["pc_success"] for t in cfg.tasks if t in tasks]
    long_task = cfg.resolved_long_task
    routing = {}
    analysis_root = run.root / "analysis"
    if analysis_root.is_dir():
        for step_dir in sorted(analysis_root.iterdir()):
            if step_dir.name.isdigit():
                summary = routing_summary(step_dir / "routing_report.json")
                if summary is not None:
                    routing[int(step_dir.name)] = summary
    return {
        "run": run.name,
        "trained_steps": run.last_step(),
        "tasks": tasks,
        "avg": sum(values) / len(values) if values and len(values) == len(cfg.tasks) else None,
        "long": tasks[long_task]["pc_success"] if long_task in tasks else None,
        "routing": routing,
    }


# ---------------------------------------------------------------------- the study
def collect(cfg: AblateConfig) -> dict[str, Any]:
    table = cfg.table_spec
    tasks = cfg.tasks
    long_task = cfg.resolved_long_task
    per_run: dict[tuple[str, int], dict[str, Any]] = {}
    rows = []
    for name in table.rows:
        variant = VARIANTS[name]
        seeds = {}
        for seed in cfg.seeds:
            key = (variant.run_name, seed)
            if key not in per_run:
                per_run[key] = read_run(Run(cfg, variant, seed))
            seeds[str(seed)] = per_run[key]
        row: dict[str, Any] = {
            "variant": name,
            "label": table.label(name),
            "run": variant.run_name,
            "switches": variant.switches,
            "seeds": seeds,
            "tasks": {
                t: mean_std(s["tasks"].get(t, {}).get("pc_success") for s in seeds.values()) for t in tasks
            },
            "episodes": {
                t: sorted({s["tasks"][t]["n_episodes"] for s in seeds.values() if t in s["tasks"]})
                for t in tasks
            },
            "avg": mean_std(s["avg"] for s in seeds.values()),
            "long": mean_std(s["long"] for s in seeds.values()) if long_task else None,
            "seeds_complete": sum(1 for s in seeds.values() if s["avg"] is not None),
        }
        row["routing"] = _routing_aggregate(seeds) if variant.routed else None
        rows.append(row)
    _add_deltas(rows)
    return {
        "config": cfg.to_dict(),
        "table": table.name,
        "title": table.title,
        "policy": cfg.policy,
        "env": cfg.env.type,
        "tasks": tasks,
        "task_labels": {t: task_label(cfg, t) for t in tasks},
        "avg_label": avg_label(cfg),
        "long_task": long_task,
        "seeds": list(cfg.seeds),
        "reference": REFERENCE if any(r["variant"] == REFERENCE for r in rows) else None,
        "rows": rows,
        "data_order": data_order(cfg),
    }


def _routing_aggregate(seeds: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    steps = sorted({step for s in seeds.values() for step in s["routing"]})
    if not steps:
        return None
    curve = {
        str(step): {
            m: mean_std(s["routing"].get(step, {}).get(m) for s in seeds.values()) for m in ROUTING_METRICS
        }
        for step in steps
    }
    final_step = steps[-1]
    return {"final_step": final_step, "final": curve[str(final_step)], "over_training": curve}


def _add_deltas(rows: list[dict[str, Any]]) -> None:
    """Δ against the static row, paired by seed (the same seed's runs saw the same batches)."""
    ref = next((r for r in rows if r["variant"] == REFERENCE), None)
    for row in rows:
        row["delta"] = None
        if ref is None:
            continue
        delta = {}
        for metric in ("avg", "long"):
            diffs = []
            for seed, s in row["seeds"].items():
                a, b = s.get(metric), ref["seeds"].get(seed, {}).get(metric)
                if a is not None and b is not None:
                    diffs.append(a - b)
            delta[metric] = mean_std(diffs)
        row["delta"] = delta


def data_order(cfg: AblateConfig) -> dict[str, Any]:
    """Batch digests compared across the runs of each seed, and across the seeds of each run."""
    names = []
    for name in cfg.table_spec.rows:
        if VARIANTS[name].run_name not in names:
            names.append(VARIANTS[name].run_name)
    digests = {
        (name, seed): read_digests(Run(cfg, VARIANTS[name], seed).train_dir)
        for name in names
        for seed in cfg.seeds
    }
    per_seed = {str(seed): compare({n: digests[(n, seed)] for n in names}) for seed in cfg.seeds}
    per_run = {n: compare({f"seed{s}": digests[(n, s)] for s in cfg.seeds}) for n in names}
    checked = [v for v in per_seed.values() if v["identical"] is not None]
    return {
        "across_variants": per_seed,
        "across_seeds": per_run,
        "identical_across_variants": all(v["identical"] for v in checked) if checked else None,
        "data_seed": cfg.data_seed,
    }


# ---------------------------------------------------------------------- formatting
def _pm(stat: Mapping[str, Any] | None, signed: bool = False) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    fmt = "{:+.1f}" if signed else "{:.1f}"
    text = fmt.format(stat["mean"])
    if stat.get("std") is not None:
        text += f" ± {stat['std']:.1f}"
    return text


def _pm3(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    text = f"{stat['mean']:.3f}"
    if stat.get("std") is not None:
        text += f" ± {stat['std']:.3f}"
    return text


def _episodes(row: Mapping[str, Any], tasks: Sequence[str]) -> str:
    counts = sorted({n for t in tasks for n in row["episodes"].get(t, [])})
    if not counts:
        return "–"
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"


def table_columns(results: Mapping[str, Any]) -> list[str]:
    """The markdown table's header (also checked by the tests)."""
    labels = [results["task_labels"][t] for t in results["tasks"]]
    cols = ["Variant", *labels, results["avg_label"]]
    if results["reference"]:
        cols.append(f"Δ {results['avg_label']}")
        if results["long_task"]:
            cols.append(f"Δ {results['task_labels'][results['long_task']]}")
    return [*cols, "Seeds", "Episodes / task"]


def to_markdown(results: Mapping[str, Any]) -> str:
    cfg = results["config"]
    tasks = results["tasks"]
    seeds = ", ".join(map(str, results["seeds"]))
    lines = [
        f"## {results['title']}: `{results['policy']}` on `{results['env']}`",
        "",
        f"Success rate (%) per task, mean ± std over seeds {seeds} (sample std, n - 1); "
        f"{results['avg_label']} is the mean over the {len(tasks)} tasks."
        + (
            " Δ: the difference to the static interface at the same seed (percentage points), mean ± std."
            if results["reference"]
            else ""
        ),
        f"Budget: {cfg['steps']} steps"
        + (f" of batch {cfg['batch_size']}" if cfg.get("batch_size") else "")
        + f", checkpoints every {cfg['save_freq']} steps; evaluation: `lerobot-eval --env.type={results['env']}`, "
        f"one task per run, --seed={cfg['eval_seed']}.",
        "",
    ]
    cols = table_columns(results)
    lines += ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] + [":-:"] * (len(cols) - 1)) + "|"]
    for row in results["rows"]:
        cells = [row["label"], *(_pm(row["tasks"][t]) for t in tasks), _pm(row["avg"])]
        if results["reference"]:
            delta = row["delta"] or {}
            cells.append(_pm(delta.get("avg"), signed=True))
            if results["long_task"]:
                cells.append(_pm(delta.get("long"), signed=True))
        cells += [f"{row['seeds_complete']}/{len(results['seeds'])}", _episodes(row, tasks)]
        lines.append("| " + " | ".join(cells) + " |")
    routed = [r for r in results["rows"] if r.get("routing")]
    if routed:
        lines += [
            "",
            "### Routing at the final checkpoint",
            "",
            "`lerobot-layerroute-analyze` per task on dataset frames; MDS: mean JS (nats) between the early / "
            "middle / late depth profiles, as a change from initialisation, with the paper's raw value; "
            "JS between tasks: mean over bins and task pairs.",
            "",
            "| Variant | Step | MDS | MDS (raw) | Norm. entropy | Deficit | JS between tasks |",
            "|---|:-:|:-:|:-:|:-:|:-:|:-:|",
        ]
        for row in routed:
            f = row["routing"]["final"]
            lines.append(
                f"| {row['label']} | {row['routing']['final_step']} | {_pm3(f['mds'])} | {_pm3(f['mds_raw'])} | "
                f"{_pm3(f['mean_normalized_entropy'])} | {_pm3(f['mean_deficit'])} | {_pm3(f['task_js'])} |"
            )
    order = results["data_order"]
    lines += ["", "### Data order", ""]
    for seed, c in order["across_variants"].items():
        if c["identical"] is None:
            lines.append(f"- seed {seed}: no batch digests to compare")
        else:
            verdict = (
                "identical batches"
                if c["identical"]
                else f"DIFFERENT batches from step {c['first_difference']}"
            )
            lines.append(f"- seed {seed}: {verdict} in {len(c['runs'])} runs over {c['steps']} steps")
    return "\n".join(lines) + "\n"


def write_csv(results: Mapping[str, Any], path: Path, per_seed_path: Path) -> None:
    tasks = results["tasks"]
    header = ["table", "variant", "label", "run", "seeds_complete"]
    for t in tasks:
        header += [f"{t}_mean", f"{t}_std", f"{t}_episodes"]
    header += ["avg_mean", "avg_std", "long_mean", "long_std"]
    header += ["delta_avg_mean", "delta_avg_std", "delta_long_mean", "delta_long_std"]
    header += [f"{m}_{s}" for m in ROUTING_METRICS for s in ("mean", "std")]

    def num(stat, key):
        return "" if not stat or stat.get(key) is None else f"{stat[key]:.6g}"

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in results["rows"]:
            line = [results["table"], row["variant"], row["label"], row["run"], row["seeds_complete"]]
            for t in tasks:
                stat = row["tasks"][t]
                line += [num(stat, "mean"), num(stat, "std"), "/".join(map(str, row["episodes"][t]))]
            line += [
                num(row["avg"], "mean"),
                num(row["avg"], "std"),
                num(row["long"], "mean"),
                num(row["long"], "std"),
            ]
            delta = row["delta"] or {}
            for m in ("avg", "long"):
                line += [num(delta.get(m), "mean"), num(delta.get(m), "std")]
            final = (row.get("routing") or {}).get("final") or {}
            for m in ROUTING_METRICS:
                line += [num(final.get(m), "mean"), num(final.get(m), "std")]
            w.writerow(line)
    with open(per_seed_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["table", "variant", "label", "run", "seed", "task", "pc_success", "n_episodes", "trained_steps"]
        )
        for row in results["rows"]:
            for seed, s in row["seeds"].items():
                for t in tasks:
                    r = s["tasks"].get(t)
                    w.writerow(
                        [
                            results["table"],
                            row["variant"],
                            row["label"],
                            row["run"],
                            seed,
                            t,
                            "" if r is None else f"{r['pc_success']:.6g}",
                            "" if r is None else r["n_episodes"],
                            s["trained_steps"] if s["trained_steps"] is not None else "",
                        ]
                    )


def write_results(cfg: AblateConfig, plots: bool = True) -> dict[str, Any]:
    """Collect the study and write results.json / .csv / _per_seed.csv / .md and the figures."""
    out = cfg.results_dir
    out.mkdir(parents=True, exist_ok=True)
    results = collect(cfg)
    figures: dict[str, Any] = {}
    if plots:
        from .plots import plot_routing_over_training, plot_variant_heatmap

        fig_dir = out / "figures"
        heatmaps = {}
        for row in results["rows"]:
            path = plot_variant_heatmap(row, fig_dir / f"heatmap_{row['variant']}.png", policy=cfg.policy)
            if path is not None:
                heatmaps[row["variant"]] = str(path)
        figures["heatmaps"] = heatmaps
        curve = plot_routing_over_training(results["rows"], fig_dir / "routing_over_training.png")
        figures["routing_over_training"] = str(curve) if curve is not None else None
    results["figures"] = figures
    (out / "results.json").write_text(json.dumps(results, indent=2, default=_jsonable))
    write_csv(results, out / "results.csv", out / "results_per_seed.csv")
    (out / "results.md").write_text(to_markdown(results))
    return results


def _jsonable(x: Any) -> Any:
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"Not JSON serialisable: {type(x).__name__}")
