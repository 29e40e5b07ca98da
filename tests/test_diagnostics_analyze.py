"""``lerobot-layerroute-analyze`` on a tiny checkpoint and a local dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from PIL import Image

from lerobot_layerroute.diagnostics.analyze import main
from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy
from lerobot_layerroute.policies.pi05_layerroute.processor_pi05_layerroute import (
    make_pi05_layerroute_pre_post_processors,
)
from lerobot_layerroute.routing import RoutingConfig


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, synthetic_dataset, tiny_tokenizer_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    info = synthetic_dataset
    meta = LeRobotDatasetMetadata(info.repo_id, root=info.root)
    config = PI05LayerRouteConfig(
        preset="tiny",
        device="cpu",
        tokenizer_name=str(tiny_tokenizer_dir),
        tokenizer_max_length=48,
        chunk_size=4,
        n_action_steps=4,
        num_inference_steps=2,
        input_features={
            **{
                f"observation.images.{c}": PolicyFeature(
                    FeatureType.VISUAL, (3, info.image_size, info.image_size)
                )
                for c in info.cameras
            },
            "observation.state": PolicyFeature(FeatureType.STATE, (info.state_dim,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (info.action_dim,))},
    )
    torch.manual_seed(0)
    policy = PI05LayerRoutePolicy(config)
    with torch.no_grad():  # leave the uniform initialisation so that suites differ
        for site in policy.model.layerroute.sites:
            site.router.q_proj.weight.normal_(std=0.3)
    out = tmp_path_factory.mktemp("analyze_ckpt")
    policy.save_pretrained(out)
    pre, post = make_pi05_layerroute_pre_post_processors(config, dataset_stats=meta.stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def test_analyze_writes_report_and_heatmaps(checkpoint, synthetic_dataset, tmp_path, capsys):
    info = synthetic_dataset
    suites = tmp_path / "suites.json"
    suites.write_text(json.dumps({"first": {"episodes": [0]}, "second": {"episodes": [1]}}))
    out = tmp_path / "analysis"
    argv = [
        "--policy-path",
        str(checkpoint),
        "--dataset-repo-id",
        info.repo_id,
        "--dataset-root",
        str(info.root),
    ]
    assert main([*argv, "--suites", str(suites), "--max-samples", "8", "--output-dir", str(out)]) == 0
    report = json.loads((out / "routing_report.json").read_text())
    assert set(report["samples"]) == {"first", "second"}
    assert sum(report["samples"].values()) == 8 * 2  # every frame x every denoising step
    for name in ("heatmap", "suite_heatmaps"):
        image = np.asarray(Image.open(report["figures"][name]).convert("L"), dtype=np.float32)
        assert image.shape[0] > 150 and image.shape[1] > 150
        assert image.std() > 5.0, f"{name} looks blank"
    body = report["report"]
    assert body["layout"] == "pi05" and body["suites"] == ["first", "second"]
    assert len(body["bin_names"]) == 6 and 0.0 <= body["mean_deficit_k6"] <= 1.0
    assert body["mean_deficit"] <= 1.0  # against initialisation: not bounded below by 0 for pi0.5
    assert body["mean_deficit"] == pytest.approx(1.0 - body["mean_normalized_entropy"])
    assert body["mds"] == pytest.approx(body["mds_raw"] - body["mds_at_init"])
    for dist in body["bin_dist"].values():
        assert abs(sum(dist) - 1.0) < 1e-6


def _analyze_untrained(checkpoint, dataset, out) -> dict:
    """``lerobot-layerroute-analyze`` with the default suites: one per task string."""
    argv = ["--policy-path", str(checkpoint), "--dataset-repo-id", dataset.repo_id]
    argv += ["--dataset-root", str(dataset.root), "--max-samples", "4", "--output-dir", str(out)]
    assert main(argv) == 0
    result = json.loads((out / "routing_report.json").read_text())
    assert sorted(result["report"]["suites"]) == sorted(dataset.tasks)  # per task
    return result["report"]


@pytest.fixture(scope="module")
def untrained_pi05(tmp_path_factory, synthetic_dataset, tiny_tokenizer_dir):
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    return save_initial_checkpoint(
        tmp_path_factory.mktemp("analyze_untrained_pi05") / "checkpoint",
        dataset_root=synthetic_dataset.root,
        repo_id=synthetic_dataset.repo_id,
        tokenizer_dir=tiny_tokenizer_dir,
        chunk_size=4,
        n_action_steps=4,
        tokenizer_max_length=48,
    )


def test_untrained_pi05_reads_no_selectivity_per_task(untrained_pi05, synthetic_dataset, tmp_path):
    """Issue 15: the causal memory alone must not read as learned selectivity."""
    body = _analyze_untrained(untrained_pi05, synthetic_dataset, tmp_path / "analysis")
    assert body["layout"] == "pi05"
    assert abs(body["mean_deficit"]) < 1e-6
    assert round(body["mean_normalized_entropy"], 3) == 1.0
    assert all(abs(v) < 1e-6 for v in body["bin_deficit"].values())
    assert abs(body["mds"]) < 1e-6  # uniform routing: no separation beyond the causal memory's
    assert all(abs(v) < 1e-6 for v in body["pairwise_js"].values())
    # E1 and E2 (expert layers 0 and 1) read one slot: no choice, out of the means.
    assert body["bins_with_choice"] == ["M1", "M2", "L1", "L2"]
    # The paper's fixed-K formula and the raw MDS are kept: on this untrained checkpoint they
    # are what the headline figures gave before (mean deficit 0.555, MDS 0.270, E1 = E2 = 1).
    assert round(body["mean_deficit_k6"], 3) == 0.555
    assert round(body["mean_normalized_entropy_k6"], 3) == 0.445
    assert body["bin_deficit_k6"]["E1"] == pytest.approx(1.0) and body["bin_deficit_k6"][
        "E2"
    ] == pytest.approx(1.0)
    assert round(body["mds_raw"], 3) == 0.270
    assert body["mds_at_init"] == pytest.approx(body["mds_raw"], abs=1e-6)


def test_untrained_starvla_reads_no_selectivity_per_task(synthetic_dataset, tiny_qwen_vl_dir, tmp_path):
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    checkpoint = save_initial_checkpoint(
        tmp_path / "checkpoint",
        dataset_root=synthetic_dataset.root,
        repo_id=synthetic_dataset.repo_id,
        tokenizer_dir=tiny_qwen_vl_dir,
        policy_type="starvla_layerroute",
        chunk_size=4,
        n_action_steps=4,
    )
    body = _analyze_untrained(checkpoint, synthetic_dataset, tmp_path / "analysis")
    assert body["layout"] == "starvla"
    assert abs(body["mean_deficit"]) < 1e-6
    assert round(body["mean_normalized_entropy"], 3) == 1.0
    # Every StarVLA site reads all six slots: the headline is the paper's formula.
    assert body["bins_with_choice"] == body["bin_names"]
    for b in body["bin_names"]:
        assert body["bin_dist_at_init"][b] == pytest.approx([1 / 6] * 6)
        assert body["bin_deficit"][b] == pytest.approx(body["bin_deficit_k6"][b], abs=1e-12)
    assert body["mean_deficit_k6"] == pytest.approx(body["mean_deficit"], abs=1e-12)


def test_analyze_rejects_a_policy_without_router(tmp_path):
    config = PI05LayerRouteConfig(
        preset="tiny",
        device="cpu",
        routing=RoutingConfig(router=False),
        input_features={"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 56, 56))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    PI05LayerRoutePolicy(config).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"routing\.router=false"):
        main(
            [
                "--policy-path",
                str(tmp_path),
                "--dataset-repo-id",
                "local/x",
                "--output-dir",
                str(tmp_path / "o"),
            ]
        )
