"""The offline test helpers: tiny tokenizer and synthetic dataset."""

from __future__ import annotations

import json

import numpy as np
import torch

from lerobot_layerroute.fixtures.tokenizer import MAX_VOCAB, build_tiny_tokenizer, pi05_prompt


def test_tiny_tokenizer_loads_offline_and_keeps_state_bins_whole(tiny_tokenizer_dir):
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(tiny_tokenizer_dir))
    assert len(tok) <= MAX_VOCAB
    assert tok.pad_token_id == 0

    bins = list(range(256))
    prompt = pi05_prompt("Push the T-shaped block onto the T-shaped target.", bins)
    ids = tok(prompt)["input_ids"]
    tokens = tok.convert_ids_to_tokens(ids)
    assert tok.unk_token_id not in ids
    # Every state bin is exactly one token, in order, between "State :" and ";".
    start = tokens.index("State") + 2
    assert tokens[start : start + 256] == [str(b) for b in bins]
    assert tokens[start + 256] == ";"
    for b in bins:
        assert len(tok(str(b), add_special_tokens=False)["input_ids"]) == 1

    # What LeRobot's TokenizerProcessorStep asks for: right padding with id 0 to max_length.
    batch = tok(
        [pi05_prompt("Pick up the red cube.", [3, 200])],
        max_length=48,
        padding="max_length",
        truncation=True,
        padding_side="right",
        return_tensors="pt",
    )
    assert batch["input_ids"].shape == (1, 48)
    n = int(batch["attention_mask"].sum())
    assert torch.all(batch["input_ids"][0, n:] == 0)
    assert int(batch["input_ids"].max()) < MAX_VOCAB


def test_tiny_tokenizer_is_deterministic(tmp_path):
    a = build_tiny_tokenizer(tmp_path / "a", texts=["stack the blocks"])
    b = build_tiny_tokenizer(tmp_path / "b", texts=["stack the blocks"])
    for name in ("tokenizer.json", "tokenizer_config.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    vocab = json.loads((a / "tokenizer.json").read_text())["model"]["vocab"]
    assert sorted(vocab.values()) == list(range(len(vocab)))  # no holes, no duplicates


def test_synthetic_dataset_loads_with_features_and_tasks(synthetic_dataset):
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    info = synthetic_dataset
    ds = LeRobotDataset(info.repo_id, root=info.root)
    assert ds.meta.total_episodes == info.num_episodes
    assert len(ds) == info.num_episodes * info.frames_per_episode
    assert sorted(ds.meta.tasks.index) == sorted(info.tasks)

    features = dataset_to_policy_features(ds.meta.features)
    for cam in info.cameras:
        key = f"observation.images.{cam}"
        assert ds.meta.features[key]["dtype"] == "image"
        assert features[key].shape == (3, info.image_size, info.image_size)
    assert features["observation.state"].shape == (info.state_dim,)
    assert features["action"].shape == (info.action_dim,)

    first, last = ds[0], ds[len(ds) - 1]
    for item in (first, last):
        for cam in info.cameras:
            img = item[f"observation.images.{cam}"]
            assert img.shape == (3, info.image_size, info.image_size) and img.dtype == torch.float32
            assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
        assert item["observation.state"].shape == (info.state_dim,)
        assert item["action"].shape == (info.action_dim,)
        assert np.isfinite(item["action"].numpy()).all()
    assert {first["task"], last["task"]} == set(info.tasks)
    assert set(ds.meta.stats) >= {"observation.state", "action"}
