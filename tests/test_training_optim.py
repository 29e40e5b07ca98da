"""Optimizer from the policy's parameter groups, and the paper's schedules in closed form."""

from __future__ import annotations

import math

import pytest
import torch
from pi05_utils import tiny_config

from lerobot_layerroute.policies.lr_schedules import (
    ScaledWarmupConstantSchedulerConfig,
    ScaledWarmupCosineSchedulerConfig,
)
from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy
from lerobot_layerroute.training.errors import TrainerSetupError
from lerobot_layerroute.training.optim import (
    build_optimizer,
    build_scheduler,
    group_learning_rates,
    policy_param_groups,
)


def _lrs_over(scheduler, optimizer, steps: int) -> list[list[float]]:
    """Every group's learning rate used at steps 0 .. steps-1."""
    seen = []
    for _ in range(steps):
        seen.append([g["lr"] for g in optimizer.param_groups])
        optimizer.step()
        scheduler.step()
    return seen


def _two_group_optimizer(lrs=(2.5e-5, 1e-4)):
    params = [torch.nn.Parameter(torch.zeros(2)) for _ in lrs]
    groups = [{"params": [p], "lr": lr, "name": n} for p, lr, n in zip(params, lrs, ("vlm", "action"))]
    return torch.optim.AdamW(groups, lr=1.0, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-8)


def test_warmup_cosine_matches_closed_form_per_group():
    total, warmup, floor = 100, 10, 1e-7
    opt = _two_group_optimizer()
    sched = ScaledWarmupCosineSchedulerConfig(num_warmup_steps=warmup, reference_steps=0, min_lr=floor).build(
        opt, total
    )
    seen = _lrs_over(sched, opt, total + 5)

    def closed_form(t: int, base: float) -> float:
        if t < warmup:
            return base * t / warmup
        progress = min(1.0, (t - warmup) / (total - warmup))
        return floor + (base - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    for t in (0, 1, 5, 9, 10, 11, 40, 55, 99, 100, 104):
        for g, base in enumerate((2.5e-5, 1e-4)):
            assert seen[t][g] == pytest.approx(closed_form(t, base), rel=1e-12, abs=1e-18), (t, g)
    assert seen[warmup] == pytest.approx([2.5e-5, 1e-4])  # warmup ends at each group's own rate
    assert seen[total] == pytest.approx([floor, floor])  # both decay to the same absolute floor
    assert seen[55][0] == pytest.approx(floor + (2.5e-5 - floor) / 2)  # half-way: the mid-point


def test_warmup_constant_matches_closed_form_and_scales_for_short_runs():
    opt = _two_group_optimizer((5e-5, 1e-4))
    sched = ScaledWarmupConstantSchedulerConfig(num_warmup_steps=5_000, reference_steps=30_000).build(
        opt, 300
    )
    seen = _lrs_over(sched, opt, 300)
    warmup = 50  # 5000 * 300 / 30000
    for t in (0, 1, 25, 49, 50, 299):
        start = 1 / (warmup + 1)
        factor = 1.0 if t >= warmup else start + (1 - start) * t / warmup
        assert seen[t] == pytest.approx([5e-5 * factor, 1e-4 * factor], rel=1e-12)


def test_optimizer_groups_keep_the_policys_learning_rates_after_warmup():
    cfg = tiny_config()
    cfg.optimizer_group_lrs = {"routing": 3e-4}
    torch.manual_seed(0)
    policy = PI05LayerRoutePolicy(cfg)
    expected = {g["name"]: g["lr"] for g in policy.get_optim_params()}
    assert expected == {"base": 5e-5, "routing": 3e-4}

    opt = build_optimizer(policy, cfg.get_optimizer_preset())
    assert isinstance(opt, torch.optim.AdamW)
    assert [g["betas"] for g in opt.param_groups] == [(0.9, 0.95)] * 2
    assert {g["eps"] for g in opt.param_groups} == {1e-8}
    assert {g["weight_decay"] for g in opt.param_groups} == {1e-8}
    total = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == total

    sched = build_scheduler(opt, cfg.get_scheduler_preset(), num_training_steps=600)  # warmup 100
    for _ in range(100):
        opt.step()
        sched.step()
    assert group_learning_rates(opt.param_groups) == pytest.approx({"lr/base": 5e-5, "lr/routing": 3e-4})


def test_param_groups_must_cover_every_parameter_once():
    class Policy(torch.nn.Module):
        def __init__(self, groups):
            super().__init__()
            self.a = torch.nn.Linear(2, 2)
            self.b = torch.nn.Linear(2, 2)
            self._groups = groups

        def get_optim_params(self):
            return self._groups(self)

    ok = Policy(
        lambda m: [{"params": list(m.a.parameters()), "lr": 1e-3}, {"params": list(m.b.parameters())}]
    )
    assert [g["name"] for g in policy_param_groups(ok)] == ["group0", "group1"]

    missing = Policy(lambda m: [{"params": list(m.a.parameters())}])
    with pytest.raises(TrainerSetupError, match="in no parameter group"):
        policy_param_groups(missing)
    twice = Policy(lambda m: [{"params": list(m.parameters())}, {"params": list(m.b.parameters())}])
    with pytest.raises(TrainerSetupError, match="in both groups"):
        policy_param_groups(twice)


@pytest.mark.parametrize("implementation", ["foreach", "fused", "for_loop"])
def test_adamw_implementations_give_the_same_update(implementation):
    """``--trainer.adamw_implementation`` changes how AdamW runs, not what it computes (issue 23)."""
    from lerobot.optim import AdamWConfig

    from lerobot_layerroute.training.optim import ADAMW_IMPLEMENTATIONS, build_optimizer

    def step(impl):
        torch.manual_seed(0)
        model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Linear(16, 4))
        cfg = AdamWConfig(lr=1e-2, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-2)
        opt = build_optimizer(model, cfg, impl)
        for _ in range(3):
            model(torch.randn(5, 8)).square().mean().backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
        return opt, torch.cat([p.detach().flatten() for p in model.parameters()])

    opt, params = step(implementation)
    _, reference = step(None)
    for group in opt.param_groups:
        assert {k: group[k] for k in ADAMW_IMPLEMENTATIONS[implementation]} == ADAMW_IMPLEMENTATIONS[
            implementation
        ]
        assert group["lr"] == 1e-2 and group["betas"] == (0.9, 0.95) and group["weight_decay"] == 1e-2
    torch.testing.assert_close(params, reference, rtol=1e-6, atol=1e-7)


def test_unknown_adamw_implementation_is_refused():
    from lerobot_layerroute.training.errors import TrainerSetupError
    from lerobot_layerroute.training.optim import adamw_kwargs

    with pytest.raises(TrainerSetupError, match="adamw_implementation='apex' is not one of foreach, fused"):
        adamw_kwargs("apex")
