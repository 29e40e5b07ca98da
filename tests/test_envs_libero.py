"""``lerobot-layerroute-record --env.type=libero``: random frames through LeRobot's LIBERO env.

LIBERO's scene assets are not in the hf-libero wheel: it downloads them from the Hugging Face
Hub at first use. Offline and without them, the recorder stops with one clear error (tested
here); with them, it records random-action smoke-test frames in the format ``lerobot-eval``
gives (``observation.images.image`` / ``image2``, the 8-D state after LeRobot's
``LiberoProcessorStep``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from lerobot_layerroute.envs.record import main as record_main

ARGV = ["--env.type=libero", "--env.task=libero_spatial", "--env.task_ids=[0]", "--expert=random"]


@pytest.fixture
def libero_assets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> bool:
    """Whether LIBERO's assets are installed; hf-libero's config file goes to ``tmp_path``
    (it would otherwise write ``~/.libero/config.yaml`` pointing at this venv)."""
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "libero_config"))
    from libero.libero import get_libero_path

    return Path(get_libero_path("assets"), "scenes").is_dir()


def test_offline_libero_without_assets_is_one_clear_error(libero_assets, tmp_path: Path, capsys):
    if libero_assets:
        pytest.skip("LIBERO's assets are installed here")
    rc = record_main([*ARGV, "--num_episodes=1", f"--root={tmp_path / 'data'}"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--env.type=libero could not load a file it needs" in err and "assets" in err


@pytest.mark.slow
def test_random_libero_frames_have_lerobot_eval_features(libero_assets, tmp_path: Path):
    if not libero_assets:
        pytest.skip("LIBERO's scene assets come from the Hugging Face Hub at first use (offline here)")
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "data"
    assert record_main([*ARGV, "--env.episode_length=5", "--num_episodes=1", f"--root={root}"]) == 0
    features = LeRobotDataset("local/recording", root=root).meta.features
    assert {"observation.images.image", "observation.images.image2"} <= set(features)
    assert tuple(features["observation.state"]["shape"]) == (8,)
    assert tuple(features["action"]["shape"]) == (7,)
