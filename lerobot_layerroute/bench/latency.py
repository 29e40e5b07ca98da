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

from .policies import benchmark_module, routing_config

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


def _share_base_weights(source, target) -> None:
    """Copy every non-LayerRoute tensor of ``source`` into ``target`` (same backbone)."""
    state = {k: v for k, v in source.state_dict().items() if not source.is_routing_key(k)}
    missing, unexpected = target.load_state_dict(state, strict=False)
    assert not unexpected, unexpected
    assert all(target.is_routing_key(k) for k in missing), missing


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


#: Robot of the latency benchmark: two 64x64 cameras, an 8-D state, a 7-D action.
INPUT_FEATURES = {
    "observation.images.top": ((3, 64, 64), "VISUAL"),
    "observation.images.wrist": ((3, 64, 64), "VISUAL"),
    "observation.state": ((8,), "STATE"),
}
OUTPUT_FEATURES = {"action": ((7,), "ACTION")}


def _features(spec: dict[str, tuple[tuple[int, ...], str]]):
    from lerobot.configs import FeatureType, PolicyFeature

    return {key: PolicyFeature(FeatureType[kind], shape) for key, (shape, kind) in spec.items()}


def tiny_processor(kind: str, workdir: Path) -> Path:
    """A local processor directory of ``kind`` (a policy's ``TINY_PROCESSOR``) for its tiny preset."""
    from lerobot_layerroute.testing import build_tiny_qwen2_5_vl, build_tiny_qwen3_vl

    builders = {"qwen3_vl": build_tiny_qwen3_vl, "qwen2_5_vl": build_tiny_qwen2_5_vl}
    if kind not in builders:
        raise ValueError(f"No offline builder for a {kind!r} processor; known: {', '.join(builders)}.")
    out = workdir / f"tiny_{kind}"
    return out if out.exists() else builders[kind](out, save_weights=False)


def build_variants(
    policy_type: str,
    preset: str,
    device: str,
    inference_cache: bool = True,
    workdir: Path | None = None,
    compile_step: bool = False,
    compile_mode: str = "default",
):
    """(policies by variant, batch builder) of ``policy_type`` (e.g. ``pi05``) at ``preset`` size.

    Every variant has the full variant's base weights; router-only also its router weights.
    """
    workloads = benchmark_module(policy_type)
    workdir = workdir or Path(tempfile.mkdtemp(prefix="layerroute_bench_"))
    local = {}
    if preset == "tiny" and getattr(workloads, "TINY_PROCESSOR", None):
        local["tokenizer_name"] = str(tiny_processor(workloads.TINY_PROCESSOR, workdir))
    policies = {}
    for variant in reversed(TIMED_VARIANTS):
        torch.manual_seed(0)
        policies[variant] = workloads.build_policy(
            routing_config(variant),
            preset,
            workdir,
            device=device,
            inference_cache=inference_cache,
            compile_denoise_step=compile_step,
            compile_mode=compile_mode,
            input_features=_features(INPUT_FEATURES),
            output_features=_features(OUTPUT_FEATURES),
            **local,
        )
    full = policies["full"]
    for variant in ("static", "router-only"):
        _share_base_weights(full, policies[variant])
    routing = {k: v for k, v in full.state_dict().items() if full.is_routing_key(k)}
    policies["router-only"].load_state_dict(routing, strict=False)
    return {v: policies[v].to(device) for v in TIMED_VARIANTS}, lambda: workloads.example_batch(full, device)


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
