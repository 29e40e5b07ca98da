"""Inference latency and training-step time of static / router-only / full, side by side.

Protocol of the paper (App. "Reporting Conventions"): batch size 1, 50 warm-up inferences
then 100 timed ones; we report the median (and mean) of the timed runs. All variants are
built in one process from the same base weights (the routed ones add their LayerRoute
parameters), and timed in interleaved rounds so that machine load affects them alike;
Python's cyclic GC is paused during the timed inferences. ``--compile`` compiles every
variant's whole sampling alike (``compile_sampling``: the prefix pass and the denoising loop).

Where the policy's benchmark module offers ``build_lerobot_policy`` (pi0.5), a ``lerobot``
row times LeRobot's own policy on the static variant's weights, run as LeRobot runs it:
eager, or with LeRobot's ``compile_model`` (``torch.compile`` of its whole
``sample_actions`` and ``forward``) under ``--compile``; every row then also gives its
ratios to it (``*_ratio_to_lerobot``).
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
#: The row of LeRobot's own policy on the same weights (where the benchmark module builds one).
LEROBOT = "lerobot"


@dataclass
class Timing:
    variant: str
    inference_ms: list[float]
    train_ms: list[float]

    def summary(
        self, reference: Timing | None = None, lerobot: Timing | None = None
    ) -> dict[str, float | str]:
        """Median / mean, and the ratios to ``reference`` (static) and to ``lerobot``."""
        out: dict[str, float | str] = {
            "variant": self.variant,
            "inference_median_ms": statistics.median(self.inference_ms),
            "inference_mean_ms": statistics.fmean(self.inference_ms),
            "train_step_median_ms": statistics.median(self.train_ms) if self.train_ms else float("nan"),
        }
        for name, ref in (("static", reference), (LEROBOT, lerobot)):
            if ref is None:
                continue
            out[f"inference_ratio_to_{name}"] = out["inference_median_ms"] / statistics.median(
                ref.inference_ms
            )
            # the paper reports the mean of the timed runs
            out[f"inference_mean_ratio_to_{name}"] = out["inference_mean_ms"] / statistics.fmean(
                ref.inference_ms
            )
            if self.train_ms and ref.train_ms:
                out[f"train_ratio_to_{name}"] = out["train_step_median_ms"] / statistics.median(ref.train_ms)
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


def policy_features(spec: dict[str, tuple[tuple[int, ...], str]]):
    """LeRobot ``PolicyFeature``s of a ``{key: (shape, FeatureType name)}`` table (e.g. ``INPUT_FEATURES``)."""
    from lerobot.configs import FeatureType, PolicyFeature

    return {key: PolicyFeature(FeatureType[kind], shape) for key, (shape, kind) in spec.items()}


def tiny_processor(kind: str, workdir: Path) -> Path:
    """A local processor directory of ``kind`` (a policy's ``TINY_PROCESSOR``) for its tiny preset."""
    from lerobot_layerroute.fixtures import build_tiny_qwen2_5_vl, build_tiny_qwen3_vl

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
    fields: dict | None = None,
    prepare: Callable[[torch.nn.Module], object] | None = None,
):
    """(policies by variant, batch builder) of ``policy_type`` (e.g. ``pi05``) at ``preset`` size.

    Every variant has the full variant's base weights; router-only also its router weights.
    ``fields`` are more config fields of every variant (e.g. ``{"dtype": "bfloat16"}``);
    ``prepare`` is applied to each policy as soon as it is built (e.g. a cast, before the next
    one is built, so that only one full-precision copy exists at a time).
    """
    workloads = benchmark_module(policy_type)
    workdir = workdir or Path(tempfile.mkdtemp(prefix="layerroute_bench_"))
    local = dict(fields or {})
    if preset == "tiny" and getattr(workloads, "TINY_PROCESSOR", None) and "tokenizer_name" not in local:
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
            compile_sampling=compile_step,
            compile_mode=compile_mode,
            input_features=policy_features(INPUT_FEATURES),
            output_features=policy_features(OUTPUT_FEATURES),
            **local,
        )
        if prepare is not None:
            prepare(policies[variant])
    full = policies["full"]
    for variant in ("static", "router-only"):
        _share_base_weights(full, policies[variant])
    routing = {k: v for k, v in full.state_dict().items() if full.is_routing_key(k)}
    policies["router-only"].load_state_dict(routing, strict=False)
    return {v: policies[v].to(device) for v in TIMED_VARIANTS}, lambda: workloads.example_batch(full, device)


def build_lerobot(policy_type: str, source, *, compile_model: bool = False, compile_mode: str = "default"):
    """LeRobot's own policy on ``source``'s base weights, or None where LeRobot has no counterpart.

    ``compile_model`` is LeRobot's option (``torch.compile`` of its whole ``sample_actions``
    and training ``forward`` in ``compile_mode``).
    """
    build = getattr(benchmark_module(policy_type), "build_lerobot_policy", None)
    if build is None:
        return None
    return build(source, compile_model=compile_model, compile_mode=compile_mode)


def time_policies(
    policies: dict,
    batch: dict,
    device: torch.device,
    *,
    warmup: int,
    iters: int,
    train_iters: int = 0,
    progress: bool = True,
    deadline: float | None = None,
    errors: dict[str, str] | None = None,
) -> dict[str, Timing]:
    """Warm-up, then interleaved timed inferences and training steps of every policy.

    ``deadline`` (a ``time.perf_counter()`` value) ends every loop early: the timings then
    hold fewer runs than asked. With ``errors``, a policy that fails in its first warm-up
    inference is dropped (its error recorded there) instead of raising.
    """
    from tqdm.auto import tqdm

    dev = torch.device(device)
    policies = dict(policies)
    timings = {v: Timing(v, [], []) for v in policies}

    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    with torch.no_grad():
        for p in policies.values():
            p.eval()
        for i in tqdm(range(warmup), desc="warm-up", disable=not progress):
            for v, p in list(policies.items()):
                if i == 0 and errors is not None:
                    try:
                        p.predict_action_chunk(batch)
                    except Exception as err:  # recorded, the others go on
                        errors[v] = f"{type(err).__name__}: {err}"[:2000]
                        del policies[v], timings[v]
                    continue
                p.predict_action_chunk(batch)
            if late():
                break
        with _gc_paused():
            for _ in tqdm(range(iters), desc="inference", disable=not progress):
                for v, p in policies.items():  # interleaved: load drifts hit every variant alike
                    timings[v].inference_ms.append(_time(lambda p=p: p.predict_action_chunk(batch), dev))
                if late():
                    break
    for p in policies.values():
        p.train()
    for i in tqdm(range(train_iters + 3) if train_iters else (), desc="train step", disable=not progress):
        for v, p in policies.items():

            def step(p=p):
                loss, _ = p.forward(batch)
                loss.backward()
                p.zero_grad(set_to_none=True)

            elapsed = _time(step, dev)
            if i >= 3:
                timings[v].train_ms.append(elapsed)
        if late():
            break
    return timings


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
    lerobot: bool = True,
) -> list[dict[str, float | str]]:
    """Median latencies and ratios to static (and to LeRobot's policy), one dict per row.

    ``compile_step`` compiles every variant's whole sampling alike (``compile_sampling``; the
    first warm-up inference of each variant pays the compilation), and LeRobot's policy with its own
    ``compile_model`` in the same ``compile_mode``. ``lerobot`` adds the ``lerobot`` row
    where the policy has a LeRobot counterpart (pi0.5).
    """
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    policies, make_batch = build_variants(
        policy_type, preset, device, inference_cache, compile_step=compile_step, compile_mode=compile_mode
    )
    if lerobot:
        reference = build_lerobot(
            policy_type, policies["static"], compile_model=compile_step, compile_mode=compile_mode
        )
        if reference is not None:
            policies[LEROBOT] = reference
    batch = make_batch()
    timings = time_policies(
        policies, batch, device, warmup=warmup, iters=iters, train_iters=train_iters, progress=progress
    )
    static, native = timings["static"], timings.get(LEROBOT)
    rows = [timings[v].summary(static, native) for v in timings]
    for row in rows:
        if row["variant"] == LEROBOT:
            row["lerobot_compile_model"] = compile_step
    return rows
