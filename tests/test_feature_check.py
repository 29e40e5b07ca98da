"""The feature check of both policies: the first observation and the declared action, any env.

In-process: the processor step names every mismatching key with both shapes (and a missing
task), runs once, survives the processor files; the action check compares the env's action
with the checkpoint's. Under the unmodified ``lerobot-eval`` on LeRobot's own ``pusht`` env, a
checkpoint whose image key matches but whose state size differs stops with that one error
before any rollout step.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES, OBS_STATE

from lerobot_layerroute.fixtures import (
    lerobot_eval_command,
    run_streaming,
    save_initial_checkpoint,
    subprocess_env,
)
from lerobot_layerroute.policies.feature_check import (
    FEATURE_CHECK_STEP,
    FeatureCheckProcessorStep,
    FeatureMismatchError,
)

pytestmark = pytest.mark.timeout(600)

FEATURES = {
    f"{OBS_IMAGES}.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 56, 56)),
    f"{OBS_IMAGES}.wrist": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 56, 56)),
    OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(4,)),
}


def _transition(images: dict[str, tuple[int, int]], state_dim: int, task: object = ("go",)) -> dict:
    observation = {key: torch.zeros(1, 3, h, w) for key, (h, w) in images.items()}
    observation[OBS_STATE] = torch.zeros(1, state_dim)
    data = {} if task is None else {"task": list(task) if isinstance(task, tuple) else task}
    return {TransitionKey.OBSERVATION: observation, TransitionKey.COMPLEMENTARY_DATA: data}


def test_matching_observation_passes_unchanged():
    step = FeatureCheckProcessorStep.from_features(FEATURES, "pi05_layerroute")
    transition = _transition({f"{OBS_IMAGES}.top": (56, 56), f"{OBS_IMAGES}.wrist": (56, 56)}, 4)
    assert step(transition) is transition


def test_every_mismatching_key_is_named_with_both_shapes():
    step = FeatureCheckProcessorStep.from_features(FEATURES, "pi05_layerroute")
    bad = _transition({f"{OBS_IMAGES}.top": (64, 64), f"{OBS_IMAGES}.side": (56, 56)}, 7, task=None)
    bad[TransitionKey.OBSERVATION][f"{OBS_IMAGES}.top"] = torch.zeros(1, 1, 64, 64)  # grey
    with pytest.raises(FeatureMismatchError) as info:
        step(bad)
    lines = info.value.mismatches
    assert len(lines) == 4, lines
    text = str(info.value)
    assert "observation.images.top: the checkpoint expects (3, 56, 56), the env gives (1, 64, 64)" in text
    assert "observation.images.wrist: the checkpoint expects (3, 56, 56), the env has no such key" in text
    assert "observation.images.side" in text  # the cameras it does have are listed
    assert "observation.state: the checkpoint expects (4,), the env gives (7,)" in text
    assert "task:" in text


def test_frames_of_another_size_pass():
    """Both policies resize every frame (LeRobot's LIBERO env: 360x360 frames, 256x256 dataset)."""
    step = FeatureCheckProcessorStep.from_features(FEATURES, "pi05_layerroute")
    transition = _transition({f"{OBS_IMAGES}.top": (360, 360), f"{OBS_IMAGES}.wrist": (48, 64)}, 4)
    assert step(transition) is transition


def test_the_check_runs_once():
    """After the first observation the step only passes transitions through."""
    step = FeatureCheckProcessorStep.from_features(FEATURES, "pi05_layerroute")
    step(_transition({f"{OBS_IMAGES}.top": (56, 56), f"{OBS_IMAGES}.wrist": (56, 56)}, 4))
    later = _transition({f"{OBS_IMAGES}.top": (8, 8)}, 1)
    assert step(later) is later
    fresh = FeatureCheckProcessorStep(**step.get_config())
    with pytest.raises(FeatureMismatchError):
        fresh(later)


@pytest.mark.parametrize("policy_type", ["pi05_layerroute", "starvla_layerroute"])
def test_both_preprocessors_save_and_restore_the_check(
    policy_type, synthetic_dataset, tiny_tokenizer_dir, tiny_qwen_vl_dir, tmp_path
):
    from lerobot.policies.factory import make_pre_post_processors

    tokenizer = tiny_tokenizer_dir if policy_type == "pi05_layerroute" else tiny_qwen_vl_dir
    checkpoint = save_initial_checkpoint(
        tmp_path / "ckpt",
        dataset_root=synthetic_dataset.root,
        repo_id=synthetic_dataset.repo_id,
        tokenizer_dir=tokenizer,
        policy_type=policy_type,
    )
    saved = json.loads((checkpoint / "policy_preprocessor.json").read_text())
    entries = [s for s in saved["steps"] if s.get("registry_name") == FEATURE_CHECK_STEP]
    assert len(entries) == 1
    assert entries[0]["config"]["features"][OBS_STATE]["shape"] == [synthetic_dataset.state_dim]
    from lerobot.configs import PreTrainedConfig

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    preprocessor, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    assert sum(isinstance(s, FeatureCheckProcessorStep) for s in preprocessor.steps) == 1
    batch = {
        **{
            f"{OBS_IMAGES}.{cam}": torch.rand(3, synthetic_dataset.image_size, synthetic_dataset.image_size)
            for cam in synthetic_dataset.cameras
        },
        OBS_STATE: torch.zeros(synthetic_dataset.state_dim + 2),
        "task": "pick",
    }
    with pytest.raises(FeatureMismatchError, match=r"observation.state: the checkpoint expects \(4,\)"):
        preprocessor(batch)


def test_policy_refuses_an_env_action_of_another_size(synthetic_dataset, tiny_tokenizer_dir, tmp_path):
    """lerobot-eval sets output_features from the env; the checkpoint's own action size wins."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    checkpoint = save_initial_checkpoint(
        tmp_path / "ckpt",
        dataset_root=synthetic_dataset.root,
        repo_id=synthetic_dataset.repo_id,
        tokenizer_dir=tiny_tokenizer_dir,
    )
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    policy = PI05LayerRoutePolicy.from_pretrained(checkpoint, config=cfg)
    with pytest.raises(
        FeatureMismatchError, match=r"action: the checkpoint expects \(3,\), the env gives \(7,\)"
    ):
        policy.predict_action_chunk({})
    same = PI05LayerRoutePolicy.from_pretrained(checkpoint)
    same.check_action_features()  # its own features: nothing to report


def _pusht_like_dataset(root: Path, state_dim: int) -> str:
    """One episode with pusht's image key and size (``observation.image``, 96x96) but ``state_dim`` states."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_layerroute.fixtures.datasets import PUSHT_TASK

    repo_id = "local/pusht_like"
    features = {
        OBS_IMAGE: {"dtype": "image", "shape": (96, 96, 3), "names": ["height", "width", "channels"]},
        OBS_STATE: {"dtype": "float32", "shape": (state_dim,), "names": [f"s{i}" for i in range(state_dim)]},
        ACTION: {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    dataset = LeRobotDataset.create(repo_id=repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(6):
        dataset.add_frame(
            {
                OBS_IMAGE: rng.integers(0, 256, size=(96, 96, 3), dtype=np.uint8),
                OBS_STATE: rng.uniform(0, 500, size=state_dim).astype(np.float32),
                ACTION: rng.uniform(0, 500, size=2).astype(np.float32),
                "task": PUSHT_TASK,
            }
        )
    dataset.save_episode()
    dataset.finalize()
    return repo_id


@pytest.mark.slow
def test_lerobot_eval_on_a_lerobot_env_stops_before_the_first_step(tiny_tokenizer_dir, tmp_path):
    """pusht gives a 2-D state; the checkpoint was trained on 5 values with the same camera key."""
    root = tmp_path / "data"
    repo_id = _pusht_like_dataset(root, state_dim=5)
    checkpoint = save_initial_checkpoint(
        tmp_path / "ckpt", dataset_root=root, repo_id=repo_id, tokenizer_dir=tiny_tokenizer_dir
    )
    out = tmp_path / "eval"
    cmd = lerobot_eval_command(policy_path=checkpoint, output_dir=out, n_episodes=1, episode_length=5)
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=300, echo=False)
    assert rc != 0
    assert "FeatureMismatchError" in output
    assert "observation.state: the checkpoint expects (5,), the env gives (2,)" in output
    assert "observation.image:" not in output  # the camera matches
    assert "Traceback" in output and "select_action" not in output.split("FeatureMismatchError")[0]
    assert not (out / "eval_info.json").exists()
