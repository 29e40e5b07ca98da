"""``lerobot-layerroute-analyze``: routing diagnostics of a checkpoint on a LeRobot dataset.

    lerobot-layerroute-analyze --policy-path OUT/checkpoints/last/pretrained_model \\
        --dataset-repo-id local/libero --dataset-root DIR [--suites suites.json] \\
        [--max-samples 256] --output-dir outputs/routing

Runs the policy's inference (its own pre-processor, every denoising step recorded) over
dataset frames, groups the router weights into suites (by task string by default, or by a
JSON ``{"suite": {"tasks": [...]} | {"episodes": [...]}}`` file), and writes
``routing_report.json`` plus the heatmap PNGs (aggregate, per suite, site diagnostics) and
``routing_heatmap.csv`` (``nan`` in the cells a bin cannot read: pi0.5's causal memory).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .bins import BinLayout, layout_from_routing
from .plots import plot_routing_heatmap, plot_site_diagnostics, plot_suite_heatmaps
from .report import aggregate_routing, weights_from_recorder


def layout_for(policy: Any) -> BinLayout:
    """The bin layout of a routed policy, from its ``routing_layout()`` (:func:`layout_from_routing`)."""
    return layout_from_routing(policy.routing_layout())


def suite_of(frame: Mapping[str, Any], suites: Mapping[str, Mapping[str, Sequence]] | None) -> str | None:
    task = frame.get("task")
    if suites is None:
        return str(task)
    episode = int(frame["episode_index"])
    for name, rule in suites.items():
        if task in rule.get("tasks", ()) or episode in {int(e) for e in rule.get("episodes", ())}:
            return name
    return None


def collect_weights(
    policy: Any,
    preprocessor: Any,
    dataset: Any,
    suites: Mapping[str, Mapping[str, Sequence]] | None = None,
    max_samples: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, dict[int, np.ndarray]]:
    """``{suite: {site: [N, K]}}`` from the policy's inference on dataset frames."""
    import torch
    from tqdm.auto import tqdm

    indices = np.arange(len(dataset))
    if max_samples is not None and max_samples < len(indices):
        indices = np.sort(np.random.default_rng(seed).choice(indices, max_samples, replace=False))
    per_suite: dict[str, list[dict[int, np.ndarray]]] = {}
    policy.eval()
    for i in tqdm(indices, desc="routing", disable=not progress):
        frame = dataset[int(i)]
        suite = suite_of(frame, suites)
        if suite is None:
            continue
        batch = preprocessor({k: v for k, v in frame.items() if k != "action"})
        with torch.no_grad(), policy.record_routing() as recorder:
            policy.predict_action_chunk(batch)
        per_suite.setdefault(suite, []).append(weights_from_recorder(recorder))
    if not per_suite:
        raise ValueError("No dataset frame fell into any suite: check --suites against the dataset's tasks.")
    return {
        suite: {site: np.concatenate([p[site] for p in parts], axis=0) for site in parts[0]}
        for suite, parts in per_suite.items()
    }


def analyze(
    policy_path: str | Path,
    dataset_repo_id: str,
    dataset_root: str | Path | None,
    output_dir: str | Path,
    suites: Mapping[str, Mapping[str, Sequence]] | None = None,
    max_samples: int | None = 256,
    device: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Write ``routing_report.json`` and PNGs under ``output_dir``; return the report dict."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_layerroute.plugin import register_plugins

    register_plugins()
    policy_path = Path(policy_path)
    if not (policy_path / "config.json").is_file():
        raise FileNotFoundError(f"{policy_path} is not a saved policy directory (no config.json).")
    config = PreTrainedConfig.from_pretrained(policy_path)
    if device is not None:
        config.device = device
    policy = get_policy_class(config.type).from_pretrained(policy_path, config=config)
    if not callable(getattr(policy, "routing_layout", None)):
        raise ValueError(
            f"{policy_path} holds a {config.type!r} policy, which has no LayerRoute router to analyse."
        )
    if not policy.routing_layout().routers:
        raise ValueError(f"{policy_path} has routing.router=false: there are no routing weights to analyse.")
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(policy_path))
    dataset = LeRobotDataset(dataset_repo_id, root=dataset_root)
    weights = collect_weights(policy, preprocessor, dataset, suites, max_samples, progress=progress)
    layout = layout_for(policy)
    report = aggregate_routing(weights, layout)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {
        "heatmap": str(plot_routing_heatmap(report, out / "routing_heatmap.png")),
        "suite_heatmaps": str(plot_suite_heatmaps(report, out / "routing_suites.png")),
    }
    if layout.groups:
        figures["site_diagnostics"] = str(plot_site_diagnostics(report, out / "routing_sites.png"))
    heatmap_csv = out / "routing_heatmap.csv"  # "nan": a cell the bin cannot read, not a 0
    heatmap_csv.write_text(report.heatmap_csv())
    figures["heatmap_csv"] = str(heatmap_csv)
    result = {
        "policy_path": str(policy_path),
        "dataset": dataset_repo_id,
        "samples": {s: int(next(iter(w.values())).shape[0]) for s, w in weights.items()},
        "figures": figures,
        "report": report.to_dict(),
    }
    (out / "routing_report.json").write_text(json.dumps(result, indent=2))
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lerobot-layerroute-analyze", description=__doc__.split("\n")[0])
    p.add_argument("--policy-path", required=True, help="a pretrained_model directory")
    p.add_argument("--dataset-repo-id", required=True)
    p.add_argument("--dataset-root", default=None)
    p.add_argument(
        "--suites", default=None, help='JSON file: {"suite": {"tasks": [...]} or {"episodes": [...]}}'
    )
    p.add_argument("--max-samples", type=int, default=256)
    p.add_argument("--device", default=None)
    p.add_argument("--output-dir", default="outputs/routing_analysis")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    suites = json.loads(Path(args.suites).read_text()) if args.suites else None
    result = analyze(
        args.policy_path,
        args.dataset_repo_id,
        args.dataset_root,
        args.output_dir,
        suites,
        args.max_samples,
        args.device,
    )
    print(
        json.dumps(
            {"report": str(Path(args.output_dir) / "routing_report.json"), **result["figures"]}, indent=2
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
