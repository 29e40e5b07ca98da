"""Saving, loading, base-weight import and the errors around them."""

from __future__ import annotations

import copy

import pytest
import torch
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from pi05_utils import lerobot_reference, make_batch, randomize_routing, tiny_config, tiny_policy

from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import (
    ROUTING_PREFIX,
    PI05LayerRoutePolicy,
)


def _actions(policy, seed=0):
    torch.manual_seed(seed)
    with torch.no_grad():
        return policy.predict_action_chunk(make_batch())


def test_save_pretrained_round_trip_gives_identical_actions(tmp_path):
    policy = tiny_policy(route="initial")
    randomize_routing(policy)
    policy.save_pretrained(tmp_path)
    loaded = PI05LayerRoutePolicy.from_pretrained(tmp_path)
    assert loaded.config.routing == policy.config.routing and loaded.config.preset == "tiny"
    assert loaded.loading_report["new"] == []
    torch.testing.assert_close(_actions(policy), _actions(loaded), rtol=0, atol=0)


def _save_lerobot_pi05(tmp_path):
    """A tiny checkpoint written by LeRobot's own PI05Policy.save_pretrained."""
    native = tiny_policy(seed=4, router=False, reread=False)
    reference: PI05Policy = lerobot_reference(native)
    base_config = PI05Config(
        device="cpu",
        chunk_size=native.config.chunk_size,
        n_action_steps=native.config.n_action_steps,
        input_features=copy.deepcopy(native.config.input_features),
        output_features=copy.deepcopy(native.config.output_features),
        image_resolution=native.config.image_resolution,
    )
    reference.config = base_config
    reference.save_pretrained(tmp_path)
    return reference


def test_lerobot_pi05_checkpoint_loads_as_base_and_reports_new_parameters(tmp_path):
    reference = _save_lerobot_pi05(tmp_path)
    config = tiny_config()
    policy = PI05LayerRoutePolicy.from_pretrained(tmp_path, config=config)
    report = policy.loading_report
    routing_keys = sorted(k for k in policy.state_dict() if k.startswith(ROUTING_PREFIX))
    assert sorted(report["new"]) == routing_keys and routing_keys
    base = reference.state_dict()
    ours = policy.state_dict()
    for key, value in base.items():
        torch.testing.assert_close(ours[key], value, rtol=0, atol=0, msg=key)
    # The new parameters follow the paper's initialisation: zero router queries.
    for site in policy.model.layerroute.sites:
        assert torch.count_nonzero(site.router.q_proj.weight) == 0
        assert torch.count_nonzero(site.adapter.q_proj.weight) > 0


def test_base_checkpoint_with_routing_off_reproduces_lerobot_actions(tmp_path):
    reference = _save_lerobot_pi05(tmp_path)
    config = tiny_config(router=False, reread=False)
    policy = PI05LayerRoutePolicy.from_pretrained(tmp_path, config=config)
    torch.testing.assert_close(_actions(policy), _actions(reference), rtol=1e-5, atol=1e-5)


def test_checkpoint_whose_base_weights_do_not_fit_is_an_error(tmp_path):
    _save_lerobot_pi05(tmp_path)
    config = tiny_config()
    config.max_action_dim = 16  # action_in_proj / action_out_proj change shape
    with pytest.raises(ValueError, match=r"does not fit.*action_(in|out)_proj"):
        PI05LayerRoutePolicy.from_pretrained(tmp_path, config=config)


def test_checkpoint_with_other_routing_layout_is_an_error(tmp_path):
    policy = tiny_policy(reread=False)
    policy.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="part of the LayerRoute weights"):
        PI05LayerRoutePolicy.from_pretrained(tmp_path, config=tiny_config(reread=True))


def test_corrupt_checkpoint_is_an_error(tmp_path):
    tiny_policy().save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="corrupt"):
        PI05LayerRoutePolicy.from_pretrained(tmp_path)


def test_missing_weights_file_is_an_error(tmp_path):
    tiny_policy().save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"model\.safetensors"):
        PI05LayerRoutePolicy.from_pretrained(tmp_path)


def test_optim_params_split_base_and_routing_groups():
    config = tiny_config()
    config.optimizer_group_lrs = {"routing": 3e-4}
    policy = PI05LayerRoutePolicy(config)
    groups = {g["name"]: g for g in policy.get_optim_params()}
    assert set(groups) == {"base", "routing"}
    assert groups["base"]["lr"] == 5e-5 and groups["routing"]["lr"] == 3e-4
    ids = [id(p) for g in groups.values() for p in g["params"]]
    assert len(ids) == len(set(ids)), "a parameter sits in two groups"
    trainable = {id(p) for p in policy.parameters() if p.requires_grad}
    assert set(ids) == trainable
    routing_ids = {id(p) for p in policy.model.layerroute.parameters()}
    assert {id(p) for p in groups["routing"]["params"]} == routing_ids


def test_paper_schedule_defaults_and_warmup_scaling():
    config = PI05LayerRouteConfig(preset="tiny", device="cpu")
    optimizer_cfg = config.get_optimizer_preset()
    assert (optimizer_cfg.lr, optimizer_cfg.betas, optimizer_cfg.eps) == (5e-5, (0.9, 0.95), 1e-8)
    assert (optimizer_cfg.weight_decay, optimizer_cfg.grad_clip_norm) == (1e-8, 1.0)
    param = torch.nn.Parameter(torch.zeros(1))
    for steps, warmup in [(30_000, 5_000), (60_000, 5_000), (3_000, 500)]:
        opt = torch.optim.AdamW([{"params": [param], "lr": 5e-5}, {"params": [], "lr": 1e-4}])
        sched = config.get_scheduler_preset().build(opt, steps)
        factors = []
        for _ in range(warmup + 2):
            factors.append(opt.param_groups[0]["lr"] / 5e-5)
            assert opt.param_groups[1]["lr"] / 1e-4 == pytest.approx(factors[-1])
            opt.step()
            sched.step()
        assert factors[0] == pytest.approx(1 / (warmup + 1))
        assert factors[warmup // 2] == pytest.approx(1 / (warmup + 1) + (1 - 1 / (warmup + 1)) * 0.5)
        assert factors[warmup] == factors[warmup + 1] == pytest.approx(1.0)
