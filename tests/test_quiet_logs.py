"""LeRobot runs with this plugin print one line, not a screen of traceback, where nothing is wrong."""

from __future__ import annotations

import logging

import pi05_utils
import pytest

from lerobot_layerroute.fixtures import lerobot_train_command, run_streaming, subprocess_env
from lerobot_layerroute.logs import IMPORT_UTILS_LOGGER, TORCHCODEC_FALLBACK, TorchcodecFallbackFilter

#: What LeRobot 0.6.1 logs when torchcodec cannot load FFmpeg (shortened; the real one is ~100 lines).
LEROBOT_FALLBACK = (
    "Could not load libtorchcodec. Likely causes:\n  1. FFmpeg is not properly installed\n"
    "[start of libtorchcodec loading traceback]\nTraceback (most recent call last):\n  ...\n"
    "OSError: libavutil.so.59: cannot open shared object file\n[end of libtorchcodec loading traceback].\n"
    "'torchcodec' is installed but cannot be loaded (see the error above). "
    "Falling back to 'pyav' as a default decoder."
)


def _record(message: str) -> logging.LogRecord:
    return logging.LogRecord(IMPORT_UTILS_LOGGER, logging.WARNING, __file__, 1, message, (), None)


def test_the_torchcodec_fallback_is_one_line_once_and_the_rest_goes_to_debug(caplog):
    quiet = TorchcodecFallbackFilter()
    other = _record("some other warning")
    assert quiet.filter(other) and other.getMessage() == "some other warning"
    with caplog.at_level(logging.DEBUG, logger=IMPORT_UTILS_LOGGER + ".detail"):
        first, second = _record(LEROBOT_FALLBACK), _record(LEROBOT_FALLBACK)
        assert quiet.filter(first) and first.getMessage() == TORCHCODEC_FALLBACK
        assert not quiet.filter(second)  # said once per process
    assert [r.getMessage() for r in caplog.records] == [LEROBOT_FALLBACK, LEROBOT_FALLBACK]


def test_loading_a_checkpoint_does_not_warn_about_its_vision_embedding(tmp_path, caplog):
    policy = pi05_utils.tiny_policy()
    policy.save_pretrained(tmp_path / "ckpt")
    with caplog.at_level(logging.WARNING):
        loaded = type(policy).from_pretrained(tmp_path / "ckpt", config=policy.config)
    assert not [r for r in caplog.records if "Vision embedding key" in r.getMessage()]
    assert loaded.loading_report["new"] == []  # every tensor, patch embedding included, was loaded


@pytest.mark.slow
def test_plain_lerobot_train_prints_no_traceback(tmp_path, tiny_tokenizer_dir, synthetic_dataset):
    cmd = lerobot_train_command(
        dataset_root=synthetic_dataset.root,
        tokenizer_dir=tiny_tokenizer_dir,
        output_dir=tmp_path / "train",
        steps=2,
        batch_size=2,
        repo_id=synthetic_dataset.repo_id,
        log_freq=1,
    )
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=600, echo=False)
    assert rc == 0, output[-3000:]
    assert "Traceback" not in output, output[:3000]
    assert output.count("libtorchcodec") == 0 and output.count(TORCHCODEC_FALLBACK) <= 1
