"""The routing-diagnostics training callback: scalars + heatmap every N steps, nothing when off."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PIL import Image
from test_training_trainer import tiny_args
from training_utils import LossRecorder

from lerobot_layerroute.diagnostics.callback import RoutingDiagnostics
from lerobot_layerroute.train import layerroute_callbacks, parse_config
from lerobot_layerroute.training import Trainer
from lerobot_layerroute.training.callbacks import default_callbacks
from lerobot_layerroute.training.cli import prepare_resume_args


def fit(args: list[str]) -> tuple[Trainer, dict[int, float]]:
    """As ``lerobot-layerroute-train`` builds it: the LayerRoute flags' callbacks, then a loss recorder."""
    recorder = LossRecorder()
    cfg = parse_config(prepare_resume_args(list(args)))
    trainer = Trainer(cfg, callbacks=[*layerroute_callbacks(cfg), recorder])
    trainer.fit()
    return trainer, recorder.losses


def test_callback_logs_routing_scalars_and_heatmaps(tiny_tokenizer_dir, synthetic_dataset, tmp_path):
    out = tmp_path / "run"
    extra = ["--routing_diagnostics_freq=2", "--save_freq=100"]
    start = time.perf_counter()
    trainer, losses = fit(tiny_args(tiny_tokenizer_dir, synthetic_dataset, out, extra=extra))
    elapsed_on = time.perf_counter() - start
    assert any(isinstance(cb, RoutingDiagnostics) for cb in trainer.callbacks)
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    routing = [r for r in records if "routing/mean_deficit" in r]
    assert [r["step"] for r in routing] == [2, 4, 6]
    for r in routing:
        assert 0.0 <= r["routing/mean_deficit"] <= 1.0
        assert abs(r["routing/mean_normalized_entropy"] + r["routing/mean_deficit"] - 1.0) < 1e-9
    image = np.asarray(Image.open(out / "routing" / "heatmap_000006.png").convert("L"), dtype=np.float32)
    assert image.shape[0] > 150 and image.std() > 5.0
    # off: the callback is not even constructed
    start = time.perf_counter()
    off, off_losses = fit(
        tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "off", extra=["--save_freq=100"])
    )
    elapsed_off = time.perf_counter() - start
    assert not any(isinstance(cb, RoutingDiagnostics) for cb in off.callbacks)
    assert off_losses == losses  # recording changes nothing in training
    print(f"\nrouting diagnostics every 2 steps: {elapsed_on:.1f}s vs off {elapsed_off:.1f}s")


def test_default_callbacks_without_routing_diagnostics():
    from lerobot_layerroute.training.config import TrainerConfig

    class Cfg:  # the fields default_callbacks reads
        trainer = TrainerConfig()
        log_freq, eval_steps, env_eval_freq, save_freq, save_checkpoint = 1, 0, 0, 1, True
        env, output_dir = None, "x"

        class wandb:  # noqa: N801
            enable, project = False, None

    assert not any(isinstance(cb, RoutingDiagnostics) for cb in default_callbacks(Cfg))


def test_routing_diagnostics_flag_is_validated_and_off_by_default(tmp_path):
    from lerobot.configs.default import DatasetConfig

    from lerobot_layerroute.train import LayerRouteTrainConfig
    from lerobot_layerroute.training import TrainerSetupError

    cfg = LayerRouteTrainConfig(dataset=DatasetConfig(repo_id="local/x"), output_dir=tmp_path / "o")
    assert cfg.routing_diagnostics_freq == 0 and layerroute_callbacks(cfg) == []
    cfg.routing_diagnostics_freq = 3
    (cb,) = layerroute_callbacks(cfg)
    assert isinstance(cb, RoutingDiagnostics) and cb.every_n_steps == 3 and cb.output_dir == cfg.output_dir
    cfg.routing_diagnostics_freq = -1
    with pytest.raises(TrainerSetupError, match="--routing_diagnostics_freq must be >= 0"):
        cfg.validate()
