"""``lerobot-layerroute-bench``: parameter, FLOP and latency overheads (Table 10).

Each subcommand prints one JSON object per variant (static / router-only / full) per line::

    lerobot-layerroute-bench params  --policy pi05
    lerobot-layerroute-bench flops   --policy starvla [--no-inference-cache]
    lerobot-layerroute-bench latency --policy pi05 --preset tiny [--warmup 50 --iters 100] [--compile]

``memory`` prints one JSON object per training configuration (the planned per-GPU peak of
one step: parameters, gradients, optimizer state, activations, communication buffers; full
size, no GPU) and one per inference batch (the per-observation caches)::

    lerobot-layerroute-bench memory --policy pi05 [--preset full] [--strategy ddp zero2] \
        [--world-size 8] [--micro-batch 32] [--gradient-checkpointing on off] \
        [--mixed-precision bf16] [--cameras 2] [--prompt-tokens 200] [--inference-batch 1 8]

``latency --policy pi05`` adds a ``lerobot`` row (LeRobot's own ``PI05Policy`` on the same
weights, with LeRobot's ``compile_model`` under ``--compile``) and ``*_ratio_to_lerobot``
to every row.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence

import torch

from .params import param_overhead
from .policies import policy_names

VARIANT_ORDER = ("static", "router-only", "full")


def _emit(row: dict) -> None:
    clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
    print(json.dumps(clean), flush=True)


def run_params(policy: str) -> list[dict]:
    rows = []
    for variant in VARIANT_ORDER:
        o = param_overhead(policy, variant)
        rows.append(
            {
                "policy": policy,
                "variant": variant,
                "base": o.base,
                "added": o.added,
                "percent": round(o.percent, 4),
                "by_module": o.by_module,
            }
        )
    return rows


def run_flops(policy: str, inference_cache: bool) -> list[dict]:
    from .flops import count_flops

    results = {v: count_flops(policy, v, inference_cache=inference_cache) for v in VARIANT_ORDER}
    static = results["static"]
    return [
        {
            "policy": policy,
            "variant": v,
            "inference_cache": inference_cache,
            "inference_tflop": r.inference / 1e12,
            "train_step_tflop": r.train_step / 1e12,
            "inference_ratio_to_static": r.inference / static.inference,
            "train_ratio_to_static": r.train_step / static.train_step,
            "inference_ops": r.inference_ops,
            "inference_ops_ratio_to_static": r.inference_ops / static.inference_ops,
            "train_step_ops": r.train_step_ops,
            **{k: val / 1e12 for k, val in r.extra.items()},
        }
        for v, r in results.items()
    ]


def run_latency(args: argparse.Namespace) -> list[dict]:
    from .latency import measure_latency

    rows = measure_latency(
        args.policy,
        preset=args.preset,
        device=args.device,
        warmup=args.warmup,
        iters=args.iters,
        train_iters=args.train_iters,
        inference_cache=args.inference_cache,
        compile_step=args.compile,
        compile_mode=args.compile_mode,
        lerobot=args.lerobot,
    )
    settings = {
        "policy": args.policy,
        "preset": args.preset,
        "inference_cache": args.inference_cache,
        "compile": args.compile,
        "threads": torch.get_num_threads(),
    }
    if args.compile:
        import torch._inductor.config as inductor_config

        settings["inductor_cpp_wrapper"] = bool(inductor_config.cpp_wrapper)  # TORCHINDUCTOR_CPP_WRAPPER=1
        settings["compile_mode"] = args.compile_mode
    return [{**settings, **r} for r in rows]


def run_memory(args: argparse.Namespace):
    """``bench memory``'s rows, one at a time (a full-size plan takes tens of seconds)."""
    from .memory import DEVICES, GiB, plan_rows

    devices = {**DEVICES, **{f"{g:g}GiB": int(g * GiB) for g in args.device_gib}}
    return plan_rows(
        args.policy,
        args.preset,
        micro_batches=args.micro_batch,
        world_size=args.world_size,
        strategies=args.strategy,
        mixed_precision=args.mixed_precision,
        checkpointing=[c == "on" for c in args.gradient_checkpointing],
        cameras=args.cameras,
        prompt_tokens=args.prompt_tokens,
        inference_batches=args.inference_batch,
        devices=devices,
    )


def _add_memory_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=("full", "small", "tiny"), default="full")
    p.add_argument("--strategy", nargs="+", choices=("ddp", "zero2"), default=["ddp"])
    p.add_argument("--world-size", type=int, default=8, help="GPUs of the data-parallel group")
    p.add_argument("--micro-batch", type=int, nargs="+", default=[32], help="per-GPU batch(es)")
    p.add_argument("--gradient-checkpointing", nargs="+", choices=("on", "off"), default=["off"])
    p.add_argument(
        "--mixed-precision",
        "--dtype",
        choices=("bf16", "fp16", "no"),
        default="bf16",
        help="DDP: autocast dtype (weights float32); ZeRO-2: parameter dtype; no: float32",
    )
    p.add_argument("--cameras", type=int, default=None, help="default: the policy's benchmark batch")
    p.add_argument("--prompt-tokens", type=int, default=None, help="default: the policy's benchmark batch")
    p.add_argument(
        "--inference-batch", type=int, nargs="*", default=[1, 8], help="inference rows (none: no rows)"
    )
    p.add_argument(
        "--device-gib", type=float, nargs="*", default=[], help="more devices for the fits_* fields (GiB)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lerobot-layerroute-bench", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    policies = policy_names()
    for name, help_text in (
        ("params", "parameter overhead at full size (meta device)"),
        (
            "flops",
            "FLOPs and kernel-launching operators of one inference and one training step "
            "at full size (meta device)",
        ),
        ("latency", "median inference / training-step time, same weights, one process"),
        (
            "memory",
            "planned per-GPU peak of one training step, and the inference caches, at full size "
            "without a GPU (fake tensors)",
        ),
    ):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--policy", choices=policies, default="pi05", help="a LayerRoute policy type")
        if name in ("flops", "latency"):
            p.add_argument(
                "--no-inference-cache",
                dest="inference_cache",
                action="store_false",
                help="recompute router keys (and pi0.5 adapter K/V) at every denoising step",
            )
        if name == "memory":
            _add_memory_arguments(p)
        if name == "latency":
            p.add_argument("--preset", choices=("tiny", "full"), default="tiny")
            p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
            p.add_argument("--warmup", type=int, default=50)
            p.add_argument("--iters", type=int, default=100)
            p.add_argument("--train-iters", type=int, default=20)
            p.add_argument(
                "--compile",
                action="store_true",
                help="torch.compile every variant's whole sampling: prefix pass and denoising loop (compile_sampling=true)",
            )
            p.add_argument("--compile-mode", default="default", help="torch.compile mode (with --compile)")
            p.add_argument(
                "--no-lerobot",
                dest="lerobot",
                action="store_false",
                help="leave out the 'lerobot' row (LeRobot's own policy on the same weights, pi05)",
            )
            p.add_argument(
                "--threads", type=int, default=None, help="torch intra-op threads (default: torch's)"
            )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "params":
        rows = run_params(args.policy)
    elif args.command == "flops":
        rows = run_flops(args.policy, args.inference_cache)
    elif args.command == "memory":
        rows = run_memory(args)
    else:
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        rows = run_latency(args)
    for row in rows:
        _emit(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
