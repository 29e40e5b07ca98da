"""Multi-source training mixtures (``--dataset.mixture``): sampling, per-source normalisation,
feature harmonisation, checkpoints, evaluation with ``--policy.norm_source`` and exact resume.

The three sources (``tests/mixture_utils.py``: 40, 400 and 2,000 frames; cameras ``front`` /
``wrist``; state 6 / 8; action 4 / 7 / 4; clearly different statistics) are written once per
session. One module fixture trains the tiny pi05_layerroute on them three ways (4 steps; 2
steps then ``--resume=true``); its checkpoint serves the checkpoint, ``lerobot-eval`` and
server tests. ``lerobot-eval`` runs in-process (its own ``eval_main``: policy, processors and
``--policy.norm_source`` handling are LeRobot's), with the rollout replaced by a probe that
runs one observation through the loaded processors and policy.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from mixture_utils import (
    CHUNK,
    MAX_ACTION_DIM,
    MAX_STATE_DIM,
    NAMES,
    SOURCES,
    WEIGHTS,
    minmax_normalise,
    quantile_normalise,
    quantile_unnormalise,
    source_columns,
    source_stats,
    train_args,
    write_mixture,
)
from training_utils import LossRecorder

from lerobot_layerroute.policies import normalization
from lerobot_layerroute.policies.normalization import NormSourceError
from lerobot_layerroute.training import Callback, Trainer
from lerobot_layerroute.training.cli import main as cli_main
from lerobot_layerroute.training.cli import parse_config, prepare_resume_args
from lerobot_layerroute.training.data import build_loader, build_mixture_dataset, build_sampler
from lerobot_layerroute.training.errors import TrainerSetupError
from lerobot_layerroute.training.exit_status import ExitStatus

pytestmark = pytest.mark.timeout(900)

REPO = Path(__file__).resolve().parents[1]
STEPS = 4
ACTION_DIMS = {s[0]: s[6] for s in SOURCES}
STATE_DIMS = {s[0]: s[5] for s in SOURCES}
CAMERAS = {s[0]: s[3] for s in SOURCES}


class DrawRecorder(Callback):
    """Every micro-batch's ``(source_index, index)`` pairs, by the step they train."""

    def __init__(self) -> None:
        self.draws: dict[int, list[tuple[int, int]]] = {}

    def on_train_batch_start(self, trainer, batch, micro_step):
        pairs = list(zip(batch["source_index"].tolist(), batch["index"].tolist(), strict=True))
        self.draws[trainer.step + 1] = pairs


def fit(args: list[str]) -> tuple[Trainer, dict[int, float], dict[int, list]]:
    losses, draws = LossRecorder(), DrawRecorder()
    trainer = Trainer(parse_config(prepare_resume_args(list(args))), callbacks=[losses, draws])
    trainer.fit()
    return trainer, losses.losses, draws.draws


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@dataclass
class Runs:
    full_dir: Path
    full_losses: dict[int, float]
    full_draws: dict[int, list]
    resumed: Trainer
    resumed_losses: dict[int, float]
    resumed_draws: dict[int, list]
    split_dir: Path

    @property
    def checkpoint(self) -> Path:
        return self.full_dir / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="module")
def runs(tmp_path_factory, mixture_datasets, tiny_tokenizer_dir) -> Runs:
    tmp = tmp_path_factory.mktemp("mixture_runs")
    data = mixture_datasets
    full_dir, split_dir = tmp / "full", tmp / "split"
    _, full_losses, full_draws = fit(train_args(data, tiny_tokenizer_dir, full_dir, steps=STEPS))
    fit(train_args(data, tiny_tokenizer_dir, split_dir, steps=STEPS, extra=["--trainer.steps_per_run=2"]))
    resumed, resumed_losses, resumed_draws = fit(["--resume=true", f"--output_dir={split_dir}"])
    return Runs(full_dir, full_losses, full_draws, resumed, resumed_losses, resumed_draws, split_dir)


# ------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("weighted", [False, True], ids=["equal", "weighted"])
def test_each_draw_picks_a_source_with_its_weight(weighted, mixture_datasets, tiny_tokenizer_dir, tmp_path):
    data = mixture_datasets
    mixture = data.weighted if weighted else data.mixture
    cfg = parse_config(train_args(data, tiny_tokenizer_dir, tmp_path / "out", mixture=mixture, batch_size=30))
    dataset = build_mixture_dataset(cfg)
    assert dataset.source_names == list(NAMES)
    sampler = build_sampler(cfg, dataset, rank=0, world_size=1)
    drawn = [
        dataset.locate(i)
        for epoch in range(3)
        for batch in range(sampler.batches_per_epoch)
        for i in sampler.rank_indices(epoch, batch)
    ]
    n = len(drawn)
    assert n >= 6000
    weights = np.array([WEIGHTS[name] if weighted else 1.0 for name in NAMES])
    expected = weights / weights.sum()
    sources = np.array([s for s, _ in drawn])
    for s, p in enumerate(expected):
        share = float(np.mean(sources == s))
        assert abs(share - p) <= 4 * math.sqrt(p * (1 - p) / n), (NAMES[s], share, p)
    # Frames are drawn within each source, over all of its frames.
    for s in range(len(NAMES)):
        local = [f for src, f in drawn if src == s]
        assert min(local) >= 0 and max(local) < len(dataset.datasets[s])
        assert len(set(local)) > 0.5 * min(len(local), len(dataset.datasets[s]))


def first_batches(cfg, dataset, count: int = 6):
    sampler = build_sampler(cfg, dataset, rank=0, world_size=1)
    loader = build_loader(cfg, dataset, sampler, rank=0, device=torch.device("cpu"))
    batches = iter(loader)
    return [next(batches) for _ in range(count)]


@pytest.mark.parametrize("policy", ["pi05_layerroute", "starvla_layerroute"])
def test_every_frame_is_normalised_with_its_own_sources_statistics(
    policy, mixture_datasets, tiny_tokenizer_dir, tiny_qwen_vl_dir, tmp_path
):
    """pi0.5 normalises with quantiles, StarVLA with min-max (each policy's ``normalization_mapping``);
    the reference is computed with numpy from each source's parquet files and ``stats.json``."""
    data = mixture_datasets
    tokenizer = tiny_tokenizer_dir if policy == "pi05_layerroute" else tiny_qwen_vl_dir
    cfg = parse_config(train_args(data, tokenizer, tmp_path / "out", batch_size=8, policy=policy))
    dataset = build_mixture_dataset(cfg)
    normalise = quantile_normalise if policy == "pi05_layerroute" else minmax_normalise
    action_size = MAX_ACTION_DIM if policy == "pi05_layerroute" else max(ACTION_DIMS.values())
    if policy == "starvla_layerroute":  # unset max dims take the mixture's padded sizes
        assert (cfg.policy.max_action_dim, cfg.policy.max_state_dim) == (7, 8)
    columns = {name: source_columns(data, name) for name in NAMES}
    stats = {name: source_stats(data, name) for name in NAMES}
    seen = set()
    for batch in first_batches(cfg, dataset):
        assert batch["source_index"].dtype == torch.int64 and batch["index"].dtype == torch.int64
        assert bool(batch["info"]["source_normalized"].all())
        for i, (s, index) in enumerate(
            zip(batch["source_index"].tolist(), batch["index"].tolist(), strict=True)
        ):
            name = NAMES[s]
            seen.add(name)
            col, st = columns[name], stats[name]
            state = normalise(col["observation.state"][index], st["observation.state"])
            expected_state = np.zeros(MAX_STATE_DIM)
            expected_state[: STATE_DIMS[name]] = state
            np.testing.assert_allclose(
                batch["observation.state"][i].numpy(), expected_state, rtol=1e-5, atol=1e-5
            )
            episode = col["episode_index"][index]
            for k in range(CHUNK):
                if batch["action_is_pad"][i, k]:
                    continue
                assert col["episode_index"][index + k] == episode
                expected = np.zeros(action_size)
                expected[: ACTION_DIMS[name]] = normalise(col["action"][index + k], st["action"])
                np.testing.assert_allclose(batch["action"][i, k].numpy(), expected, rtol=1e-5, atol=1e-5)
            mask = batch["action_dim_mask"][i].tolist()
            assert mask == [True] * ACTION_DIMS[name] + [False] * (action_size - ACTION_DIMS[name])
            for camera in ("front", "wrist"):
                flag = bool(batch[f"observation.images.{camera}_is_pad"][i])
                assert flag == (CAMERAS[name] != camera)
                image = batch[f"observation.images.{camera}"][i]
                assert image.shape == (3, 8, 8)  # source c's 12x12 frames are resized
                if flag:
                    assert not image.any()
    assert seen == set(NAMES)


def _policy_batch(cfg, dataset, indices: list[int]):
    """A collated batch of ``indices`` through the policy's preprocessor, as the trainer does."""
    from lerobot.policies import make_pre_post_processors
    from torch.utils.data import default_collate

    pre, _ = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats={}, dataset_meta=dataset.meta)
    raw = default_collate([dataset[i] for i in indices])
    batch = dict(raw)
    for key in dataset.meta.camera_keys:
        batch[key] = batch[key].float() / 255.0
    out = pre(batch)
    for key in dataset.passthrough_keys:
        out[key] = raw[key]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["pi05_layerroute", "starvla_layerroute"])
def test_padded_action_dimensions_get_zero_loss_gradient(
    policy, mixture_datasets, tiny_tokenizer_dir, tiny_qwen_vl_dir, tmp_path
):
    from lerobot.policies import make_policy

    data = mixture_datasets
    tokenizer = tiny_tokenizer_dir if policy == "pi05_layerroute" else tiny_qwen_vl_dir
    cfg = parse_config(train_args(data, tokenizer, tmp_path / "out", policy=policy))
    dataset = build_mixture_dataset(cfg)
    torch.manual_seed(0)
    model = make_policy(cfg.policy, ds_meta=dataset.meta).train()
    # two frames of source a (4-D actions) and one of source b (7-D actions)
    indices = [0, 5, int(dataset.offsets[1]) + 3]
    batch = _policy_batch(cfg, dataset, indices)
    head = model.model.action_out_proj if policy == "pi05_layerroute" else model.model.head.action_decoder
    captured = {}

    def keep_velocity(_module, _inputs, output):
        output.retain_grad()
        captured["v"] = output

    def velocity_grad(b: dict) -> torch.Tensor:
        model.zero_grad()
        handle = head.register_forward_hook(keep_velocity)
        try:
            loss, _ = model.forward(b)
            loss.backward()
        finally:
            handle.remove()
        grad = captured["v"].grad
        return grad.reshape(-1, len(indices), *grad.shape[1:])  # [repeats, B, H, width]

    grad = velocity_grad(batch)
    valid_steps = (
        ~batch["action_is_pad"] if policy == "starvla_layerroute" else torch.ones(3, CHUNK, dtype=bool)
    )
    for b, dim in enumerate([4, 4, 7]):
        assert torch.count_nonzero(grad[:, b, :, dim:]) == 0, f"sample {b}: padded dims got gradient"
        assert torch.count_nonzero(grad[:, b][:, valid_steps[b]][..., :dim]) > 0
    # Without the mask the padded dimensions would be trained towards zero.
    unmasked = {k: v for k, v in batch.items() if k != "action_dim_mask"}
    assert torch.count_nonzero(velocity_grad(unmasked)[:, 0, :, 4:7]) > 0


# ---------------------------------------------------------------------- checkpoints
@pytest.mark.slow
def test_checkpoint_round_trips_every_sources_statistics(runs, mixture_datasets):
    from lerobot.processor import PolicyProcessorPipeline

    found = []
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        pipeline = PolicyProcessorPipeline.from_pretrained(runs.checkpoint, config_filename=name)
        steps = normalization.multi_source_steps(pipeline)
        assert len(steps) == 1, [type(s).__name__ for s in pipeline.steps]
        found.append(steps[0])
    pre, post = found
    assert pre.source_names == post.source_names == list(NAMES)
    assert pre.mixture_id == post.mixture_id != ""
    for name in NAMES:
        expected = source_stats(mixture_datasets, name)
        for step, keys in ((pre, ("observation.state", "action")), (post, ("action",))):
            loaded = step.source_stats(name)
            for key in keys:
                for stat in ("q01", "q99", "min", "max", "mean", "std"):
                    np.testing.assert_allclose(
                        loaded[key][stat].numpy().reshape(-1), expected[key][stat].reshape(-1), rtol=1e-6
                    )
        assert tuple(post.source_features[name]["action"].shape) == (ACTION_DIMS[name],)
        assert tuple(pre.source_features[name]["observation.state"].shape) == (STATE_DIMS[name],)
    saved = json.loads((runs.checkpoint / "config.json").read_text())
    assert saved["norm_source"] is None and saved["output_features"]["action"]["shape"] == [MAX_ACTION_DIM]


def test_a_single_dataset_keeps_lerobots_normaliser(mixture_datasets, tiny_tokenizer_dir):
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    meta = LeRobotDatasetMetadata("local/mixture_a", root=mixture_datasets.source_root("a"))
    features = dataset_to_policy_features(meta.features)
    cfg = PreTrainedConfig.get_choice_class("pi05_layerroute")(
        preset="tiny",
        tokenizer_name=str(tiny_tokenizer_dir),
        device="cpu",
        input_features={k: v for k, v in features.items() if k != "action"},
        output_features={"action": features["action"]},
    )
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    assert not normalization.multi_source_steps(pre, post)
    assert "NormalizerProcessorStep" in [type(s).__name__ for s in pre.steps]
    assert "UnnormalizerProcessorStep" in [type(s).__name__ for s in post.steps]


# ------------------------------------------------------------------------- evaluation
def _observation(name: str) -> dict:
    g = torch.Generator().manual_seed(5)
    return {
        f"observation.images.{CAMERAS[name]}": torch.rand(1, 3, 8, 8, generator=g),
        "observation.state": torch.rand(1, STATE_DIMS[name], generator=g),
        "task": ["Pick up the red cube."],
    }


def run_lerobot_eval(checkpoint: Path, out: Path, norm_source: str | None, monkeypatch) -> dict:
    """LeRobot's own ``lerobot-eval`` main, with a probe in place of the rollouts."""
    import lerobot.scripts.lerobot_eval as lerobot_eval

    captured: dict = {}
    fixed = torch.linspace(-0.9, 0.9, 4)[None]

    def probe(*, policy, preprocessor, postprocessor, **_):
        processed = preprocessor(_observation(norm_source or "a"))
        normalized = policy.select_action(processed)
        captured["normalized"] = normalized.clone()
        captured["actions"] = postprocessor(normalized.clone())
        captured["fixed"] = postprocessor(fixed.clone())
        captured["state"] = processed["observation.state"]
        return {"per_task": [], "per_group": {}, "overall": {"pc_success": 0.0}}

    monkeypatch.setattr(lerobot_eval, "make_env", lambda *a, **k: {})
    monkeypatch.setattr(lerobot_eval, "close_envs", lambda envs: None)
    monkeypatch.setattr(lerobot_eval, "eval_policy_all", probe)
    argv = [
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--env.type=gymnasium_robotics",
        "--env.task=FetchReach-v4",  # a 4-D action, as sources a and c
        '--rename_map={"observation.images.external_camera_0": "observation.images.front"}',
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={out}",
    ]
    if norm_source is not None:
        argv.append(f"--policy.norm_source={norm_source}")
    out.mkdir(parents=True, exist_ok=True)
    monkeypatch.setattr(sys, "argv", argv)
    lerobot_eval.eval_main()
    captured["fixed_input"] = fixed
    return captured


@pytest.mark.slow
def test_lerobot_eval_unnormalises_with_the_chosen_norm_source(runs, mixture_datasets, tmp_path, monkeypatch):
    results = {
        name: run_lerobot_eval(runs.checkpoint, tmp_path / name, name, monkeypatch) for name in ("a", "c")
    }
    for name, got in results.items():
        st = source_stats(mixture_datasets, name)
        for normalized, actions in ((got["fixed_input"], got["fixed"]), (got["normalized"], got["actions"])):
            assert actions.shape == (1, 4)
            expected = quantile_unnormalise(normalized.numpy().astype(np.float64), st["action"])
            np.testing.assert_allclose(actions.numpy(), expected, rtol=1e-5, atol=1e-5)
        assert got["state"].shape == (1, MAX_STATE_DIM)  # source a's 6 values padded to the policy's 8
    # The same normalised action comes out in each source's own units (a ~ [-1, 1], c ~ -3 +- 0.1).
    a, c = results["a"]["fixed"], results["c"]["fixed"]
    assert float(a.abs().max()) < 2 and float((c + 3).abs().max()) < 0.2


def test_a_mixture_checkpoint_without_norm_source_is_refused(runs, tmp_path, monkeypatch):
    from lerobot_layerroute.serving import serve
    from lerobot_layerroute.serving.policy import ServedPolicy

    with pytest.raises(NormSourceError, match=r"3 sources .*a, b, c.*--policy\.norm_source=NAME"):
        run_lerobot_eval(runs.checkpoint, tmp_path / "none", None, monkeypatch)
    with pytest.raises(NormSourceError, match=r"'zzz' is not a source .*a, b, c"):
        run_lerobot_eval(runs.checkpoint, tmp_path / "zzz", "zzz", monkeypatch)
    # The server starts without --norm-source (issue 21): each request names its statistics group.
    served = ServedPolicy(runs.checkpoint)
    assert served.norm_sources == list(NAMES) and served.norm_source is None
    with pytest.raises(NormSourceError, match=r"3 sources .*a, b, c.*--norm-source NAME"):
        served.infer_many([served.example_observation("a")])
    with pytest.raises(NormSourceError, match=r"'zzz' is not a source .*a, b, c"):
        served.resolve_norm_source("zzz")
    assert serve.main(["--checkpoint", str(runs.checkpoint), "--port", "0", "--norm-source", "zzz"]) == 2


@pytest.mark.slow
def test_server_unnormalises_with_the_chosen_norm_source(runs, mixture_datasets):
    from lerobot_layerroute.serving.policy import ServedPolicy

    fixed = {}
    for name in NAMES:
        served = ServedPolicy(runs.checkpoint, norm_source=name, seed=0)
        dim = ACTION_DIMS[name]
        assert served.metadata["norm_source"] == name and served.action_shape == (dim,)
        assert served.vector_features == {"observation.state": (STATE_DIMS[name],)}
        assert list(served.image_features) == [f"observation.images.{CAMERAS[name]}"]
        obs = served.example_observation()
        obs["observation.state"] = np.linspace(-1, 1, STATE_DIMS[name]).astype(np.float32)
        result = served.infer_many([obs])
        assert result.actions.shape == (1, CHUNK, dim)
        st = source_stats(mixture_datasets, name)["action"]
        expected = quantile_unnormalise(result.normalized_actions[..., :dim].astype(np.float64), st)
        np.testing.assert_allclose(result.actions, expected, rtol=1e-5, atol=1e-4)
        fixed[name] = served.postprocessor(torch.zeros(1, dim)).numpy()
        np.testing.assert_allclose(
            fixed[name], quantile_unnormalise(np.zeros((1, dim)), st), rtol=1e-5, atol=1e-5
        )
    assert not np.allclose(fixed["a"], fixed["c"])


# ---------------------------------------------------------------------------- resume
def test_stop_and_resume_gives_the_same_losses_and_draws(runs):
    assert sorted(runs.full_losses) == list(range(1, STEPS + 1))
    assert runs.resumed.start_step == 2 and sorted(runs.resumed_losses) == [3, 4]
    for step in (3, 4):
        assert runs.resumed_losses[step] == runs.full_losses[step]
        assert runs.resumed_draws[step] == runs.full_draws[step]
    assert {s for pairs in runs.full_draws.values() for s, _ in pairs} <= set(range(len(NAMES)))
    full, split = (read_jsonl(d / "metrics.jsonl") for d in (runs.full_dir, runs.split_dir))
    assert [r["loss"] for r in full] == [r["loss"] for r in split]
    shares = {k: v for k, v in full[-1].items() if k.startswith("data/share/")}
    assert set(shares) == {f"data/share/{n}" for n in NAMES} and math.isclose(sum(shares.values()), 1.0)
    assert shares == {k: v for k, v in split[-1].items() if k.startswith("data/share/")}
    state = json.loads((runs.split_dir / "checkpoints" / "last" / "trainer_state.json").read_text())
    seen = state["data"]["sources"]["seen"]
    assert state["data"]["sources"]["sources"] == list(NAMES) and sum(seen) == STEPS * 2
    drawn = [s for pairs in runs.full_draws.values() for s, _ in pairs]
    assert seen == [drawn.count(s) for s in range(len(NAMES))]


def test_resume_refuses_another_mixture(runs, mixture_datasets, tmp_path):
    changed = write_mixture(tmp_path / "changed.yaml", {"a": 1.0, "b": 1.0, "c": 3.0})
    args = ["--resume=true", f"--output_dir={runs.split_dir}", f"--dataset.mixture={changed}", "--steps=6"]
    with pytest.raises(TrainerSetupError, match="Cannot resume this mixture exactly"):
        fit(args)


def test_resume_with_another_mixture_is_refused_before_anything_is_built(
    runs, mixture_datasets, tmp_path, monkeypatch
):
    """Issue 22: the pre-flight compares the checkpoint's mixture with the configured one (from
    metadata alone) before the dataset or the policy is built."""
    import lerobot.policies

    from lerobot_layerroute.training import trainer as trainer_module

    def not_built(*args, **kwargs):
        raise AssertionError("built before the resume check")

    monkeypatch.setattr(trainer_module, "make_datasets", not_built)
    monkeypatch.setattr(lerobot.policies, "make_policy", not_built)
    changed = write_mixture(tmp_path / "changed.yaml", {"a": 1.0, "b": 1.0, "c": 3.0})
    args = ["--resume=true", f"--output_dir={runs.split_dir}", f"--dataset.mixture={changed}", "--steps=6"]
    with pytest.raises(TrainerSetupError, match="Cannot resume this mixture exactly") as refused:
        fit(args)
    message = str(refused.value)
    assert "'probabilities': [0.333333333333, 0.333333333333, 0.333333333333]" in message, message
    assert "'probabilities': [0.2, 0.2, 0.6]" in message and "mixture file of the run" in message, message


def test_two_mixture_checkpoints_in_one_process_each_unnormalise_with_their_own(runs, mixture_datasets):
    """Issue 22 (must show): two checkpoints of the same mixture, loaded as ``lerobot-eval`` loads
    them (policy first, then processors from its ``pretrained_path``) with different statistics
    sources; each (un)normalises with its own source's statistics, computed here from the parquet
    files, and a per-request switch of one (``using_norm_source``) leaves the other alone."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    checkpoints = {"a": runs.checkpoint, "c": runs.split_dir / "checkpoints" / "last" / "pretrained_model"}
    policies = {}
    for name, checkpoint in checkpoints.items():
        config = PreTrainedConfig.from_pretrained(checkpoint)
        config.pretrained_path, config.device, config.norm_source = checkpoint, "cpu", name
        policies[name] = get_policy_class(config.type).from_pretrained(checkpoint, config=config)
    processors = {
        name: make_pre_post_processors(policy_cfg=p.config, pretrained_path=p.config.pretrained_path)
        for name, p in policies.items()
    }  # both loaded before either is used
    fixed = torch.linspace(-0.9, 0.9, MAX_ACTION_DIM)[None]

    def expected_actions(name: str) -> np.ndarray:
        st = source_stats(mixture_datasets, name)["action"]
        return quantile_unnormalise(fixed[:, : ACTION_DIMS[name]].numpy().astype(np.float64), st)

    for name, (pre, post) in processors.items():
        assert normalization.choose_norm_source(NAMES, policies[name].config.norm_source) == name
        np.testing.assert_allclose(post(fixed.clone()).numpy(), expected_actions(name), rtol=1e-5, atol=1e-5)
        observation = _observation(name)
        state = pre(observation)["observation.state"]
        st = source_stats(mixture_datasets, name)["observation.state"]
        expected_state = np.zeros((1, MAX_STATE_DIM))
        expected_state[:, : STATE_DIMS[name]] = quantile_normalise(
            observation["observation.state"].numpy().astype(np.float64), st
        )
        np.testing.assert_allclose(state.numpy(), expected_state, rtol=1e-5, atol=1e-5)
    (_, post_a), (_, post_c) = processors["a"], processors["c"]
    assert not np.allclose(post_a(fixed.clone()).numpy(), post_c(fixed.clone()).numpy())
    # A per-request choice switches only the named pipeline, and only within the block.
    with normalization.using_norm_source("c", post_a):
        np.testing.assert_allclose(post_a(fixed.clone()).numpy(), expected_actions("c"), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(post_c(fixed.clone()).numpy(), expected_actions("c"), rtol=1e-5, atol=1e-5)
    with normalization.using_norm_source("a", post_c):
        np.testing.assert_allclose(post_a(fixed.clone()).numpy(), expected_actions("a"), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(post_c(fixed.clone()).numpy(), expected_actions("c"), rtol=1e-5, atol=1e-5)


# -------------------------------------------------------------------- set-up errors
def test_an_unmappable_source_fails_before_the_model_is_built(
    mixture_datasets, tiny_tokenizer_dir, tmp_path, monkeypatch, capsys
):
    import lerobot.policies

    def no_model(*args, **kwargs):
        raise AssertionError("the model was built")

    monkeypatch.setattr(lerobot.policies, "make_policy", no_model)
    data = mixture_datasets
    too_small = train_args(data, tiny_tokenizer_dir, tmp_path / "a", extra=["--policy.max_action_dim=5"])
    assert cli_main(too_small) == ExitStatus.DATASET_INVALID
    err = capsys.readouterr().err
    assert "source 'b'" in err and "'action'" in err and "(7,)" in err and "(5,)" in err, err
    renamed = write_mixture(
        tmp_path / "bad_rename.yaml",
        extra="    rename_map: {observation.images.top: observation.images.front}\n",
    )
    assert (
        cli_main(train_args(data, tiny_tokenizer_dir, tmp_path / "b", mixture=renamed))
        == ExitStatus.DATASET_INVALID
    )
    err = capsys.readouterr().err
    assert "source 'c'" in err and "observation.images.top" in err and "observation.images.front" in err, err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_dataset_flags_take_one_dataset_or_one_mixture(mixture_datasets, tiny_tokenizer_dir, tmp_path):
    args = train_args(mixture_datasets, tiny_tokenizer_dir, tmp_path / "out")
    with pytest.raises(TrainerSetupError, match=r"exactly one of --dataset\.repo_id"):
        parse_config([*args, "--dataset.repo_id=local/x"])
    with pytest.raises(TrainerSetupError, match=r"does not support --dataset\.eval_split"):
        parse_config([*args, "--dataset.eval_split=0.1"])


@pytest.mark.parametrize(
    ("script", "sources"),
    [("simplerenv/starvla_layerroute_seed7.sh", 2), ("robocasa_gr1/pi05_layerroute_seed7.sh", 24)],
)
def test_paper_run_dry_runs_print_the_papers_mixture(script, sources, tmp_path, capsys):
    import os
    import subprocess

    from lerobot_layerroute.train import LayerRouteTrainConfig

    env = dict(os.environ, OUTPUT_ROOT=str(tmp_path), HF_HUB_OFFLINE="1", LAYERROUTE_PRINT_CMD="1")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    cmd = subprocess.run(
        ["bash", str(REPO / "recipes" / "runs" / script), "--dry-run"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
    ).stdout.splitlines()
    assert any(a.startswith("--dataset.mixture=") and a.endswith(".yaml") for a in cmd)
    # The script's own arguments and config class; the generic CLI skips the memory planner.
    assert cli_main(cmd[3:], config_class=LayerRouteTrainConfig) == 0
    report = json.loads(capsys.readouterr().out)
    mixture = report["mixture"]
    assert mixture["num_sources"] == len(mixture["sources"]) == sources
    assert mixture["sampling"] == "equal source probability"
    assert all(math.isclose(s["probability"], 1 / sources) for s in mixture["sources"])
    names = [s["name"] for s in mixture["sources"]]
    assert len(set(names)) == sources
    # Statistics keyed as StarVLA keys them (issue 21): by embodiment, not by dataset.
    groups = ["oxe_bridge", "oxe_rt1"] if sources == 2 else ["gr1"]
    assert mixture["normalization"]["per_source"] is True and mixture["normalization"]["sources"] == groups
    assert sorted(n for g in groups for n in mixture["normalization"]["stats_groups"][g]) == sorted(names)
    assert all(s["frames"] == "unavailable offline" for s in mixture["sources"])
    assert report["checks"]["dataset"].startswith("unavailable")
    if sources == 2:
        assert {s["repo_id"] for s in mixture["sources"]} == {
            "IPEC-COMMUNITY/bridge_orig_lerobot",
            "IPEC-COMMUNITY/fractal20220817_data_lerobot",
        }
        assert {tuple(s["rename_map"].values()) for s in mixture["sources"]} == {
            ("observation.images.primary",)
        }
        bridge = next(s for s in mixture["sources"] if s["name"] == "bridge")
        assert bridge["cameras"] == ["observation.images.image_0"]  # StarVLA's and the paper's one view
