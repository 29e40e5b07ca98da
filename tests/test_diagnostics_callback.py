"""The routing-diagnostics training callback: scalars + heatmap every N steps, nothing when off."""

from __future__ import annotations

import contextlib
import json
import math
import time

import numpy as np
import pytest
from PIL import Image
from test_training_trainer import tiny_args
from training_utils import LossRecorder

from lerobot_layerroute.diagnostics.callback import RoutingDiagnostics, routing_scalars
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
        # The fixed-K deficit is in [0, 1]; the headline one (against uniform routing over each
        # bin's candidates) is at most 1 and complements the normalised entropy.
        assert 0.0 <= r["routing/mean_deficit_k6"] <= 1.0
        assert r["routing/mean_deficit"] <= 1.0
        assert abs(r["routing/mean_normalized_entropy"] + r["routing/mean_deficit"] - 1.0) < 1e-9
        assert abs(r["routing/mds"] - (r["routing/mds_raw"] - r["routing/mds_at_init"])) < 1e-9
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


class _TrainerLike:
    """What RoutingDiagnostics reads of a Trainer: step, main process, the policy, log()."""

    def __init__(self, policy, step: int = 0) -> None:
        self.step, self.is_main_process, self.unwrapped_policy = step, True, policy
        self.logged: list[tuple[int, dict[str, float], dict | None]] = []

    def log(self, scalars, images=None, step=None):
        self.logged.append((step, dict(scalars), images))


def _spy_recorders(policy) -> list:
    """Keep every recorder ``policy.record_routing()`` hands out (the callback's included)."""
    recorders, record = [], policy.record_routing

    @contextlib.contextmanager
    def spy():
        with record() as rec:
            recorders.append(rec)
            yield rec

    policy.record_routing = spy
    return recorders


def _one_training_step(policy, batch) -> dict[str, float]:
    """The callback around one training forward of ``policy`` at step 0; its logged scalars."""
    callback, trainer = RoutingDiagnostics(every_n_steps=1, heatmap=False), _TrainerLike(policy)
    policy.train()
    callback.on_train_batch_start(trainer, batch, micro_step=0)
    loss, _ = policy.forward(batch)
    callback.on_train_batch_end(trainer, {"loss": float(loss.detach())})
    ((step, scalars, _),) = trainer.logged
    assert step == 0 and callback.history == [{"step": 0, **scalars}]
    return scalars


def _assert_untrained(scalars: dict[str, float]) -> None:
    assert abs(scalars["routing/mean_deficit"]) < 1e-6
    assert round(scalars["routing/mean_normalized_entropy"], 3) == 1.0
    deficits = {k: v for k, v in scalars.items() if k.startswith("routing/deficit/")}
    assert deficits and all(abs(v) < 1e-6 for v in deficits.values())


def test_untrained_pi05_logs_no_selectivity():
    from pi05_utils import make_batch, tiny_policy

    scalars = _one_training_step(tiny_policy(), make_batch())
    _assert_untrained(scalars)
    assert abs(scalars["routing/mds"]) < 1e-6
    assert all(abs(v) < 1e-6 for k, v in scalars.items() if k.startswith("routing/js/"))
    # The paper's fixed K = 6 and raw MDS stay available: they read the causal memory (issue 15).
    assert round(scalars["routing/mean_deficit_k6"], 3) == 0.555
    assert scalars["routing/deficit_k6/E1"] == scalars["routing/deficit_k6/E2"] == 1.0
    assert round(scalars["routing/mds_raw"], 3) == round(scalars["routing/mds_at_init"], 3) == 0.270


def test_untrained_starvla_logs_no_selectivity(tiny_qwen_vl_dir):
    from starvla_utils import make_batch, tiny_policy

    scalars = _one_training_step(tiny_policy(tiny_qwen_vl_dir), make_batch())
    _assert_untrained(scalars)
    assert scalars["routing/mean_deficit_k6"] == scalars["routing/mean_deficit"]


def test_starvla_statistics_are_the_papers_formula_on_the_same_weights(tiny_qwen_vl_dir):
    """Trained-like (perturbed) StarVLA routing: the logged deficits are 1 - H / log 6 by hand."""
    from starvla_utils import make_batch, randomize_routing, tiny_policy

    policy = tiny_policy(tiny_qwen_vl_dir)
    randomize_routing(policy)
    recorders = _spy_recorders(policy)
    scalars = _one_training_step(policy, make_batch())
    (recorder,) = recorders
    layout = policy.routing_layout()
    hand = {}
    for site in layout.router_sites:  # the tiny preset: three sites, one bin each
        weights = np.concatenate([p.alpha[site].detach().double().numpy() for p in recorder.passes])
        mean = weights.mean(axis=0)
        mean = mean / mean.sum()  # "then normalize the resulting distribution" (App.)
        assert mean.shape == (6,)
        hand[site] = 1.0 - float(-(mean * np.log(mean)).sum()) / math.log(6)
    assert max(hand.values()) > 1e-3  # not uniform
    logged = {
        int(k.removeprefix("routing/deficit/S")): v
        for k, v in scalars.items()
        if k.startswith("routing/deficit/S")
    }
    assert logged == pytest.approx(hand, abs=1e-9)
    assert scalars["routing/mean_deficit"] == pytest.approx(np.mean(list(hand.values())), abs=1e-9)
    assert scalars["routing/mean_normalized_entropy"] == pytest.approx(
        1 - np.mean(list(hand.values())), abs=1e-9
    )
    assert scalars["routing/mean_deficit_k6"] == pytest.approx(scalars["routing/mean_deficit"], abs=1e-12)


def test_routing_scalar_names_on_the_full_starvla_layout():
    """18 sites in six bins: JS/MDS scalars, with the paper's values equal to the headline ones."""
    from lerobot_layerroute.diagnostics import aggregate_routing, starvla_layout

    rng = np.random.default_rng(0)
    weights = {"train": {s: rng.dirichlet(np.ones(6) * 0.5, size=4) for s in range(0, 36, 2)}}
    scalars = routing_scalars(aggregate_routing(weights, starvla_layout()))
    assert scalars["routing/mds_at_init"] == 0.0 and scalars["routing/mds"] == scalars["routing/mds_raw"] > 0
    for pair in ("early-middle", "early-late", "middle-late"):
        assert scalars[f"routing/js/{pair}"] == scalars[f"routing/js_raw/{pair}"]
        assert scalars[f"routing/js_at_init/{pair}"] == 0.0
    for b in ("E1", "E2", "M1", "M2", "L1", "L2"):
        assert scalars[f"routing/deficit/{b}"] == pytest.approx(scalars[f"routing/deficit_k6/{b}"], abs=1e-12)
