"""``lerobot-layerroute-demo`` (``make demo``): the routing heatmap, argument checks and a small full run.

The full run (record, ``lerobot-train``, two ``lerobot-eval`` runs, heatmap) with a few steps
is marked ``slow``; the figures of the real demo are in the README.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_layerroute.demo import main, routing_heatmap

TASK = "FetchReach-v4"


def test_initial_checkpoint_is_a_pretrained_model_dir(fetch_reach_checkpoint):
    """The untrained checkpoint the demo evaluates as its baseline (``save_initial_checkpoint``)."""
    checkpoint = fetch_reach_checkpoint.path
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "pi05_layerroute" and config["preset"] == "tiny"
    assert {k: v["shape"] for k, v in config["input_features"].items()} == {
        "observation.images.external_camera_0": [3, 64, 64],
        "observation.state": [16],
    }
    for name in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (checkpoint / name).is_file()


def test_routing_heatmap_from_dataset_frames(fetch_reach_checkpoint, tmp_path):
    data = fetch_reach_checkpoint.dataset
    path, summary = routing_heatmap(
        fetch_reach_checkpoint.path,
        dataset_root=data.root,
        repo_id=data.repo_id,
        out_path=tmp_path / "heat.png",
        num_samples=4,
    )
    assert path.is_file() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "layout=pi05" in summary and TASK in summary


@pytest.mark.parametrize("flag", ["--steps=0", "--episodes=0", "--eval-episodes=0"])
def test_bad_arguments_are_refused(flag):
    with pytest.raises(SystemExit):
        main([flag])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_demo_runs_end_to_end_small(tmp_path, capsys):
    args = ["--episodes=3", "--steps=4", "--batch-size=4", "--eval-episodes=2", "--eval-batch-size=2"]
    assert main([f"--output-dir={tmp_path}", *args]) == 0
    summary = json.loads((tmp_path / "demo_summary.json").read_text())
    assert set(summary["pc_success"]) == {"untrained", "trained"}
    assert Path(summary["routing_heatmap"]).is_file()
    out = capsys.readouterr().out
    assert "untrained:" in out and "trained:" in out and "routing heatmap:" in out
