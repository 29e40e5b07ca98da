"""Inference latency and training-step time of static / router-only / full, side by side.

Protocol of the paper (App. "Reporting Conventions"): batch size 1, 50 warm-up inferences
then 100 timed ones; we report the median (and mean) of the timed runs. All variants are
built in one process from the same base weights (the routed ones add their LayerRoute
parameters), and timed in interleaved rounds so that machine load affects them alike;
Python's cyclic GC is paused during the timed inferences. ``--compile`` compiles every
variant's denoising step alike.
"""

from __future__ import annotations

import contextlib
import gc
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from .params import VARIANTS

TIMED_VARIANTS = ("static", "router-only", "full")


@dataclass
class Timing:
    variant: str
    inference_ms: list[float]
    train_ms: list[float]

    def summary(self, reference: Timing | None = None) -> dict[str, float | str]:
        out: dict[str, float | str] = {
            "variant": self.variant,
            "inference_median_ms": statistics.median(self.inference_ms),
            "inference_mean_ms": statistics.fmean(self.inference_ms),
            "train_step_median_ms": statistics.median(self.train_ms) if self.train_ms else float("nan"),
        }
        if reference is not None:
            out["inference_ratio_to_static"] = out["inference_median_ms"] / statistics.median(
                reference.inference_ms
            )
            # the paper reports the mean of the timed runs
            out["inference_mean_ratio_to_static"] = out["inference_mean_ms"] / statistics.fmean(
                reference.inference_ms
            )
            if self.train_ms:
                out["train_ratio_to_static"] = out["train_step_median_ms"] / statistics.median(
                    reference.train_ms
                )
        return out


def _share_base_weights(source: nn.Module, target: nn.Module, routing_prefix: str) -> None:
    state = {k: v for k, v in source.state_dict().items() if not k.startswith(routing_prefix)}
    missing, unexpected = target.load_state_dict(state, strict=False)
    assert not unexpected, unexpected
    assert all(k.startswith(routing_prefix) for k in missing), missing


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextlib.contextmanager
def _gc_paused():
    """Collect once, then keep Python's cyclic GC out of the timed runs (as ``timeit`` does)."""
    gc.collect()
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _time(fn: Callable[[], object], device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return (time.perf_counter() - start) * 1e3


def build_variants(
    policy_type: str,
    preset: str,
    device: str,
    inference_cache: bool = True,
    workdir: Path | None = None,
    compile_step: bool = False,
    compile_mode: str = "default",
):
    """(policies by variant, batch builder) for ``pi05`` or ``starvla`` at ``preset`` size."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_layerroute.routing import RoutingConfig

    features_in = {
        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    features_out = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    policies = {}
    if policy_type == "pi05":
        from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import (
            PI05LayerRouteConfig,
        )
        from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import (
            ROUTING_PREFIX,
            PI05LayerRoutePolicy,
        )

        for variant in reversed(TIMED_VARIANTS):
            config = PI05LayerRouteConfig(
                preset=preset,
                device=device,
                routing=RoutingConfig(**VARIANTS[variant]),
                inference_cache=inference_cache,
                compile_denoise_step=compile_step,
                compile_mode=compile_mode,
                input_features=dict(features_in),
                output_features=dict(features_out),
            )
            torch.manual_seed(0)
            policies[variant] = PI05LayerRoutePolicy(config)
        prompt = 48 if preset == "tiny" else 200

        def batch() -> dict:
            return {
                "observation.images.top": torch.rand(1, 3, 64, 64, device=device),
                "observation.images.wrist": torch.rand(1, 3, 64, 64, device=device),
                "observation.language.tokens": torch.randint(0, 1000, (1, prompt), device=device),
                "observation.language.attention_mask": torch.ones(1, prompt, dtype=torch.bool, device=device),
                "action": torch.randn(1, policies["full"].config.chunk_size, 7, device=device),
            }

    elif policy_type == "starvla":
        from lerobot_layerroute.policies.starvla_layerroute.configuration_starvla_layerroute import (
            StarVLALayerRouteConfig,
        )
        from lerobot_layerroute.policies.starvla_layerroute.modeling_starvla_layerroute import (
            ROUTING_PREFIX,
            StarVLALayerRoutePolicy,
        )

        processor = ""
        if preset == "tiny":
            from lerobot_layerroute.testing.qwen_vl import build_tiny_qwen3_vl

            workdir = workdir or Path(tempfile.mkdtemp(prefix="layerroute_bench_"))
            processor = str(build_tiny_qwen3_vl(workdir / "tiny_qwen3_vl", save_weights=False))
        for variant in reversed(TIMED_VARIANTS):
            config = StarVLALayerRouteConfig(
                preset=preset,
                tokenizer_name=processor,
                device=device,
                routing=RoutingConfig(**VARIANTS[variant]),
                inference_cache=inference_cache,
                compile_denoise_step=compile_step,
                compile_mode=compile_mode,
                input_features=dict(features_in),
                output_features=dict(features_out),
            )
            torch.manual_seed(0)
            policies[variant] = StarVLALayerRoutePolicy(config)

        def batch() -> dict:
            return {
                "observation.images.top": torch.rand(1, 3, 64, 64, device=device),
                "observation.images.wrist": torch.rand(1, 3, 64, 64, device=device),
                "observation.state": torch.rand(1, 8, device=device),
                "task": ["pick up the cube"],
                "action": torch.randn(1, policies["full"].config.chunk_size, 7, device=device),
            }

    else:
        raise ValueError(f"Unknown policy {policy_type!r}; expected 'pi05' or 'starvla'.")
    for variant in ("static", "router-only"):
        _share_base_weights(policies["full"], policies[variant], ROUTING_PREFIX)
    for variant in ("router-only",):
        routing = {k: v for k, v in policies["full"].state_dict().items() if k.startswith(ROUTING_PREFIX)}
        policies[variant].load_state_dict(routing, strict=False)
    return {v: policies[v].to(device) for v in TIMED_VARIANTS}, batch


def measure_latency(
    policy_type: str = "pi05",
    preset: str = "tiny",
    device: str | None = None,
    warmup: int = 50,
    iters: int = 100,
    train_iters: int = 20,
    inference_cache: bool = True,
    progress: bool = True,
    compile_step: bool = False,
    compile_mode: str = "default",
) -> list[dict[str, float | str]]:
    """Median latencies and ratios to static, one dict per variant.

    ``compile_step`` compiles every variant's denoising step alike (the first warm-up
    inference of each variant pays the compilation).
    """
    from tqdm.auto import tqdm

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    policies, make_batch = build_variants(
        policy_type, preset, device, inference_cache, compile_step=compile_step, compile_mode=compile_mode
    )
    batch = make_batch()
    timings = {v: Timing(v, [], []) for v in policies}
    with torch.no_grad():
        for p in policies.values():
            p.eval()
        for _ in tqdm(range(warmup), desc="warm-up", disable=not progress):
            for p in policies.values():
                p.predict_action_chunk(batch)
        with _gc_paused():
            for _ in tqdm(range(iters), desc="inference", disable=not progress):
                for v, p in policies.items():  # interleaved: load drifts hit every variant alike
                    timings[v].inference_ms.append(_time(lambda p=p: p.predict_action_chunk(batch), dev))
    for p in policies.values():
        p.train()
    for i in tqdm(range(train_iters + 3), desc="train step", disable=not progress):
        for v, p in policies.items():

            def step(p=p):
                loss, _ = p.forward(batch)
                loss.backward()
                p.zero_grad(set_to_none=True)

            elapsed = _time(step, dev)
            if i >= 3:
                timings[v].train_ms.append(elapsed)
    reference = timings["static"]
    return [timings[v].summary(reference) for v in TIMED_VARIANTS]
