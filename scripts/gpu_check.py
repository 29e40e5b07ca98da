"""One prepared GPU check of the LayerRoute policies, written to one JSON file (a tool, not library).

At the ``full`` preset with random weights (nothing is downloaded), bf16, for every
registered policy (``pi05`` and ``starvla``); what each policy needs (config fields, bf16
casts, checkpointing, offline files) is its ``benchmark.device_check`` (issue 22):

* **latency**: batch-1 inference of static / router-only / full with the paper's protocol
  (50 warm-up, 100 timed, interleaved; median and mean), for pi05 also LeRobot's own
  ``PI05Policy`` on the same weights (the ``lerobot`` row, with ``*_ratio_to_lerobot``), in
  three modes: ``eager``, ``compile`` (``compile_sampling``: ``torch.compile`` of the whole
  sampling, the prefix pass and the denoising loop; LeRobot's ``compile_model`` for its row)
  and ``cudagraphs`` (the same with ``compile_mode=reduce-overhead``: CUDA graphs), so one
  call gives the paper's Table 10 row (issue 23);
* **training**: one step of the policy's own ``forward`` and the library's optimizer
  (:func:`lerobot_layerroute.training.optim.build_optimizer`, the policy preset's AdamW in the
  paper recipe's fused implementation; bf16 autocast over float32 weights, gradient
  checkpointing, clipping) of static and full at the largest micro-batch the memory planner
  (:mod:`lerobot_layerroute.bench.memory`, one device, ``ddp``) says fits, the measured peak
  (``torch.cuda.max_memory_allocated``) next to the planned one, and the step-time ratio
  routed / static.

Phases run in priority order (every policy's eager latency, then the training steps, then
the compiled modes) under a time budget (``--budget-s``, 440 s by default: the whole check
stays under 8 minutes on one H100/H200). A phase that would not end in time is skipped, a
loop that reaches the deadline stops early, and the JSON, rewritten after every phase, says
what ran, what stopped early or failed, what was skipped, and why.

    scripts/gpu_check.sh [--device cuda|cpu] [--preset full|tiny] [--out outputs/gpu_check.json]
    scripts/gpu_check.sh --device cpu --preset tiny      # the CI form: well under two minutes

``scripts/gpu_check.sh`` runs this file (``python scripts/gpu_check.py``) under a time limit.

On a CPU the CUDA-graph mode is skipped (it needs CUDA), and so is ``compile`` unless asked
for with ``--phases`` (inductor's CPU compile of every variant takes minutes on few cores).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib.metadata
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a program from a checkout: the package beside it
    sys.path.insert(0, str(REPO))

from lerobot_layerroute.bench import memory  # noqa: E402
from lerobot_layerroute.bench.latency import (  # noqa: E402
    INPUT_FEATURES,
    LEROBOT,
    OUTPUT_FEATURES,
    build_lerobot,
    build_variants,
    policy_features,
    time_policies,
    tiny_processor,
)
from lerobot_layerroute.bench.policies import benchmark_module, policy_names, routing_config  # noqa: E402

#: Every registered LayerRoute policy (``pi05``, ``starvla``): a new one needs only its own folder.
POLICIES = tuple(policy_names())
MODES = ("eager", "compile", "cudagraphs")
#: torch.compile mode of each latency mode.
COMPILE_MODES = {"eager": None, "compile": "default", "cudagraphs": "reduce-overhead"}
#: Variants of the training step (the routed one against the static one).
TRAIN_VARIANTS = ("static", "full")
#: Default order: what matters most first, so that a short budget still covers every kind.
DEFAULT_PHASES = tuple(
    [f"{p}:eager" for p in POLICIES]
    + [f"{p}:train" for p in POLICIES]
    + [f"{p}:{m}" for m in ("compile", "cudagraphs") for p in POLICIES]
)
#: Seconds a phase must have left to start (the first compiled call alone can take a minute).
MIN_START_S = {"eager": 30.0, "train": 45.0, "compile": 90.0, "cudagraphs": 90.0}
#: Assumed compilation time of a compiled mode on a GPU, per policy, for the budget guard.
COMPILE_GUESS_S = 75.0
#: Seconds kept back at the end for freeing memory and writing the JSON.
RESERVE_S = 10.0
#: Seconds a latency phase leaves for every training phase still to come (training comes first).
TRAIN_RESERVE_S = 60.0
DEFAULT_BUDGET_S = 440.0


class Check:
    """The report being filled in, its file, and the time budget."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.start = time.perf_counter()
        self.deadline = self.start + args.budget_s - RESERVE_S
        self.out = Path(args.out)
        self.device = torch.device(args.device)
        self.workdir = Path(tempfile.mkdtemp(prefix="layerroute_gpu_check_"))
        self.report: dict[str, Any] = {
            "check": "lerobot_layerroute gpu_check",
            "settings": {
                "device": args.device,
                "preset": args.preset,
                "dtype": args.dtype,
                "warmup": args.warmup,
                "iters": args.iters,
                "train_steps": args.train_steps,
                "budget_s": args.budget_s,
                "phases": list(args.phases),
                "batch_size_inference": 1,
            },
            "environment": environment(self.device),
            "latency": {},
            "training": {},
            "skipped": [],
            "phase_seconds": {},
            "complete": False,
        }
        self.current: str | None = None
        #: Built inference policies kept between latency modes of one policy: (policy, variants, batch).
        self.inference: tuple[str, dict, dict] | None = None
        #: Each policy's ``benchmark.device_check`` spec, by policy.
        self.specs: dict[str, Any] = {}
        self.planners: Planners | None = None
        #: Seconds the running phase leaves to the phases after it (see TRAIN_RESERVE_S).
        self.reserve = 0.0

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def skip(self, phase: str, reason: str) -> None:
        self.report["skipped"].append({"phase": phase, "reason": reason})
        policy, kind = phase.split(":")
        section = "training" if kind == "train" else "latency"
        entry = {"status": "skipped", "reason": reason}
        if section == "training":
            self.report["training"][policy] = entry
        else:
            self.report["latency"].setdefault(policy, {})[kind] = entry

    def write(self) -> None:
        self.report["elapsed_s"] = round(time.perf_counter() - self.start, 2)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.out.with_suffix(self.out.suffix + ".tmp")
        tmp.write_text(json.dumps(_clean(self.report), indent=1))
        os.replace(tmp, self.out)


def _clean(value: Any) -> Any:
    """JSON-safe: NaN -> None, tuples -> lists."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


def environment(device: torch.device) -> dict[str, Any]:
    env: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "lerobot": importlib.metadata.version("lerobot"),
        "cuda": torch.version.cuda,
        "threads": torch.get_num_threads(),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(
            gpu=props.name, gpu_total_bytes=int(props.total_memory), cudnn=torch.backends.cudnn.version()
        )
    return env


# ----------------------------------------------------------------- building


def _free(check: Check) -> None:
    check.inference = None
    torch._dynamo.reset()  # compiled graphs (and CUDA graph trees) hold on to freed models' tensors
    gc.collect()
    if check.device.type == "cuda":
        torch.cuda.empty_cache()


@contextlib.contextmanager
def _build_on(device: torch.device):
    """Build modules directly on the GPU (random initialisation there, not on the CPU)."""
    if device.type == "cuda":
        with torch.device(device):
            yield
    else:
        yield


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def local_dir(workdir: Path) -> Any:
    """The check's builder of the offline directories a policy's spec names, by kind."""
    from lerobot_layerroute.fixtures import build_qwen3_vl_architecture

    def build(kind: str) -> Path:
        if kind == "qwen3_vl_4b":
            return build_qwen3_vl_architecture(workdir / "qwen3_vl_4b_random")
        return tiny_processor(kind, workdir)

    return build


def spec_of(check: Check, policy: str):
    """``policy``'s :class:`~lerobot_layerroute.policies.device_check.DeviceCheckSpec`."""
    if policy not in check.specs:
        check.specs[policy] = benchmark_module(policy).device_check(
            check.args.preset, bfloat16=check.args.dtype == "bfloat16", local_dir=local_dir(check.workdir)
        )
    return check.specs[policy]


def _autocast(device: torch.device, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


class Autocast:
    """A policy whose inference runs under bf16 autocast (the spec's ``inference_autocast``)."""

    def __init__(self, policy, device: torch.device) -> None:
        self.policy, self.device = policy, device

    def eval(self):
        self.policy.eval()
        return self

    def train(self, mode: bool = True):
        self.policy.train(mode)
        return self

    def predict_action_chunk(self, batch):
        with _autocast(self.device, True):
            return self.policy.predict_action_chunk(batch)


def build_inference(check: Check, policy: str) -> tuple[dict, dict]:
    if check.inference is not None and check.inference[0] == policy:
        return check.inference[1], check.inference[2]
    _free(check)
    torch.manual_seed(0)
    spec = spec_of(check, policy)
    with _build_on(check.device):
        variants, make_batch = build_variants(
            policy,
            check.args.preset,
            check.args.device,
            workdir=check.workdir,
            fields=spec.inference_fields,
            prepare=spec.prepare_inference,
        )
    batch = make_batch()
    check.inference = (policy, variants, batch)
    return variants, batch


# ------------------------------------------------------------------ latency


def latency_phase(check: Check, policy: str, mode: str) -> dict[str, Any]:
    args, dev = check.args, check.device
    t0 = time.perf_counter()
    spec = spec_of(check, policy)
    variants, batch = build_inference(check, policy)
    compile_mode = COMPILE_MODES[mode]
    for p in variants.values():  # the whole sampling: the prefix pass and the denoising loop
        p.config.compile_sampling = compile_mode is not None
        p.config.compile_mode = compile_mode or "default"
    timed: dict[str, Any] = dict(variants)
    errors: dict[str, str] = {}
    if compile_mode is not None:
        torch._dynamo.reset()  # every mode compiles afresh, within dynamo's recompile limit
    try:  # LeRobot's own policy, where the policy's benchmark builds one (None otherwise)
        with _build_on(dev):
            native = build_lerobot(
                policy,
                variants["static"],
                compile_model=compile_mode is not None,
                compile_mode=compile_mode or "default",
            )
        if native is not None:
            timed[LEROBOT] = native
    except Exception as err:  # recorded; the variants still run
        errors[LEROBOT] = f"{type(err).__name__}: {err}"[:2000]
    if spec.inference_autocast:
        timed = {v: Autocast(p, dev) for v, p in timed.items()}
    build_s = time.perf_counter() - t0
    counters_before = _cudagraph_skips()
    timings = time_policies(
        timed,
        batch,
        dev,
        warmup=args.warmup,
        iters=args.iters,
        progress=False,
        deadline=check.deadline - check.reserve,
        errors=errors,
    )
    timed.pop(LEROBOT, None)  # frees LeRobot's copy of the weights with this phase
    static, native_t = timings.get("static"), timings.get(LEROBOT)
    rows = [t.summary(static, native_t) for t in timings.values() if t.inference_ms]
    for row in rows:
        row["iters_done"] = len(timings[row["variant"]].inference_ms)
        if row["variant"] == LEROBOT:
            row["lerobot_compile_model"] = compile_mode is not None
    done = min((r["iters_done"] for r in rows), default=0)
    out: dict[str, Any] = {
        "status": "done" if done == args.iters and not errors else ("partial" if rows else "failed"),
        "compile_mode": compile_mode,
        "compile_sampling": compile_mode is not None,
        "precision": spec.precision,
        "build_s": round(build_s, 2),
        "rows": rows,
        "errors": errors,
    }
    if done < args.iters:
        out["stopped_early"] = f"time budget: {done} of {args.iters} timed inferences"
    if mode == "cudagraphs":
        out["cudagraph_skips"] = _cudagraph_skips() - counters_before
    return out


def _cudagraph_skips() -> int:
    """Inductor's count of graphs it ran without CUDA graphs (informative)."""
    from torch._dynamo.utils import counters

    return int(counters["inductor"]["cudagraph_skips"])


# ----------------------------------------------------------------- training


def planner_kwargs(mixed_precision: str) -> dict[str, Any]:
    """The planner's settings of the check's training step (cameras and prompt: the policy's benchmark)."""
    return {
        "world_size": 1,
        "strategy": "ddp",
        "mixed_precision": mixed_precision,
        "gradient_checkpointing": True,
    }


def device_bytes(device: torch.device) -> int:
    """The device's memory as the planner sees a device (it keeps its own reserves)."""
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    import psutil

    return int(psutil.virtual_memory().total)


def plan_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """What the planner says for one policy: the largest micro-batch that fits and the plan at
    the micro-batch the check will use (run in a background process: minutes at full size)."""
    t0 = time.perf_counter()
    from lerobot_layerroute.plugin import register_plugins

    register_plugins()
    policy, preset, kwargs = spec["policy"], spec["preset"], spec["kwargs"]
    out: dict[str, Any] = {}
    try:
        micro = spec.get("micro_batch")
        if micro is None:
            limit = spec.get("limit") or 1024
            largest = int(
                memory.largest_micro_batch(policy, preset, spec["device_bytes"], limit=limit, **kwargs)
            )
            out["largest_micro_batch"] = largest
            out["limit"] = limit
            micro = largest
        out["micro_batch"] = micro
        if micro >= 1:
            plan = memory.plan_training(policy, preset, micro_batch=micro, **kwargs)
            out.update(status="done", plan=plan.to_row(), planned_peak_bytes=int(plan.peak))
        else:
            out["status"] = "does not fit"
    except Exception as err:  # reported in the JSON
        out["status"] = f"planner failed: {type(err).__name__}: {err}"[:2000]
    out["seconds"] = round(time.perf_counter() - t0, 2)
    return out


class Planners:
    """One background planner process per policy (no GPU: fake tensors on the CPU).

    On a GPU they start with the check and run while the latency phases use the GPU; on a
    CPU they start with the first training phase (they would share the cores with the timed
    inferences). A training phase waits for its policy's.
    """

    def __init__(self, check: Check, policies: Sequence[str]) -> None:
        self.check, self.policies, self.procs, self.files = check, list(policies), {}, {}
        self.started: float | None = None

    def start(self) -> None:
        if self.started is not None:
            return
        self.started = time.perf_counter()
        check, policies = self.check, self.policies
        args = check.args
        env = dict(os.environ, CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS=str(args.planner_threads))
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
        for policy in policies:
            spec = {
                "policy": policy,
                "preset": args.preset,
                "device_bytes": device_bytes(check.device),
                "kwargs": planner_kwargs("bf16" if args.dtype == "bfloat16" else "no"),
                "micro_batch": args.micro_batch,
                "limit": args.max_micro_batch,
            }
            spec_file = check.workdir / f"plan_{policy}.json"
            spec_file.write_text(json.dumps(spec))
            self.files[policy] = (spec, check.workdir / f"plan_{policy}.out.json")
            self.procs[policy] = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--plan-worker", str(spec_file)],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=(check.workdir / f"plan_{policy}.log").open("w"),
            )

    def ready(self, policy: str) -> bool:
        proc = self.procs.get(policy)
        return proc is not None and proc.poll() is not None

    def result(self, policy: str, wait_s: float) -> dict[str, Any]:
        self.start()
        spec, result_file = self.files[policy]
        proc = self.procs[policy]
        try:
            proc.wait(timeout=max(0.0, wait_s))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return {
                "status": f"planner did not finish within the budget "
                f"({time.perf_counter() - self.started:.0f} s after the start)",
                "device_bytes": spec["device_bytes"],
                "kwargs": spec["kwargs"],
            }
        base = {"device_bytes": spec["device_bytes"], "kwargs": spec["kwargs"]}
        if result_file.exists():
            return {**base, **json.loads(result_file.read_text())}
        log = (self.check.workdir / f"plan_{policy}.log").read_text()[-1500:]
        return {**base, "status": f"planner failed (exit {proc.returncode}): {log}"}

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()


def _batch_of(batch: dict[str, Any], size: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            out[key] = value.expand(size, *value.shape[1:]).clone()
        elif isinstance(value, list):
            out[key] = value * size
        else:
            out[key] = value
    return out


def train_variant(
    check: Check, policy_name: str, variant: str, micro_batch: int, mixed_precision: str
) -> dict[str, Any]:
    """Steps of the policy's own ``forward`` and the library's optimizer (the policy preset's
    AdamW, :data:`~lerobot_layerroute.bench.memory.PAPER_DDP`'s implementation, as planned)."""
    from lerobot_layerroute.training.optim import build_optimizer

    dev, args = check.device, check.args
    workloads = benchmark_module(policy_name)
    spec = spec_of(check, policy_name)
    out: dict[str, Any] = {"micro_batch": micro_batch}
    cuda = dev.type == "cuda"
    policy = optimizer = batch = None
    try:
        torch.manual_seed(0)
        with _build_on(dev):
            policy = workloads.build_policy(
                routing_config(variant),
                args.preset,
                check.workdir,
                device=args.device,
                input_features=policy_features(INPUT_FEATURES),
                output_features=policy_features(OUTPUT_FEATURES),
                **spec.training_fields,
            )
        policy.to(dev)
        if spec.prepare_training is not None:
            spec.prepare_training(policy)
        out["gradient_checkpointing"] = spec.checkpointing
        preset, adamw = policy.config.get_optimizer_preset(), memory.PAPER_DDP["adamw_implementation"]
        optimizer = build_optimizer(policy, preset, adamw)
        out["adamw_implementation"] = adamw
        batch = _batch_of(workloads.example_batch(policy, args.device), micro_batch)
        params = [p for p in policy.parameters() if p.requires_grad]
        clip = float(preset.grad_clip_norm or 0.0)
        policy.train()
        if cuda:
            torch.cuda.reset_peak_memory_stats(dev)
        step_ms: list[float] = []
        for i in range(1 + args.train_steps):  # the first allocates AdamW's moments: not timed
            synchronize(dev)
            t = time.perf_counter()
            with _autocast(dev, mixed_precision == "bf16"):
                loss, _ = policy.forward(batch)
            loss.backward()
            if clip > 0:
                torch.nn.utils.clip_grad_norm_(params, clip)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            synchronize(dev)
            if i:
                step_ms.append((time.perf_counter() - t) * 1e3)
            if not torch.isfinite(loss.detach()).item():
                out["loss_not_finite"] = True
            if check.left() < 0:
                out["stopped_early"] = f"time budget: {len(step_ms)} of {args.train_steps} timed steps"
                break
        out.update(
            status="done",
            step_ms=step_ms,
            step_median_ms=statistics.median(step_ms) if step_ms else None,
            loss=float(loss.detach().float()),
            params=sum(p.numel() for p in params),
        )
    except torch.OutOfMemoryError as err:
        out.update(status="oom", error=str(err).splitlines()[0][:500])
    except Exception as err:  # recorded, the check goes on
        out.update(status="failed", error=f"{type(err).__name__}: {err}"[:2000])
    finally:
        if cuda:
            out["peak_bytes"] = int(torch.cuda.max_memory_allocated(dev))
        else:
            out["peak_bytes"] = None
            out["peak_note"] = "torch.cuda.max_memory_allocated is CUDA only"
        del policy, optimizer, batch
        gc.collect()
        if cuda:
            torch.cuda.empty_cache()
    return out


def train_phase(check: Check, policy: str) -> dict[str, Any]:
    _free(check)
    args = check.args
    mixed_precision = "bf16" if args.dtype == "bfloat16" else "no"
    wait_s = check.left() - MIN_START_S["train"]
    planner = check.planners.result(policy, wait_s) if check.planners else {"status": "not started"}
    out: dict[str, Any] = {
        "optimizer": f"AdamW (the policy preset, {memory.PAPER_DDP['adamw_implementation']}), clipping, "
        + ("bf16 autocast over float32 weights" if mixed_precision == "bf16" else "float32"),
        "planner": planner,
    }
    planned = planner.get("planned_peak_bytes")
    if planner.get("status") == "does not fit":
        out.update(
            status="does not fit",
            reason=f"the planner says no micro-batch fits {planner['device_bytes']} bytes",
        )
        return out
    micro = args.micro_batch or planner.get("micro_batch") or 1
    if planner.get("status") != "done":
        out["note"] = f"micro-batch {micro}: {planner.get('status')}"
    attempts = []
    candidates = [micro] + ([micro // 2] if micro > 1 else [])
    for size in candidates:
        if check.left() < MIN_START_S["train"] / 2:
            attempts.append({"micro_batch": size, "status": "skipped", "reason": "time budget"})
            break
        runs = {}
        for variant in TRAIN_VARIANTS:
            runs[variant] = train_variant(check, policy, variant, size, mixed_precision)
            if runs[variant]["status"] != "done":
                break
        for run in runs.values():
            run["planned_peak_bytes"] = planned if size == micro else None
            if run["planned_peak_bytes"] and run.get("peak_bytes"):
                run["measured_to_planned"] = run["peak_bytes"] / run["planned_peak_bytes"]
        attempts.append({"micro_batch": size, "variants": runs})
        if len(runs) == len(TRAIN_VARIANTS) and all(r["status"] == "done" for r in runs.values()):
            break
    out["attempts"] = attempts
    last = attempts[-1]
    runs = last.get("variants", {})
    ok = len(runs) == len(TRAIN_VARIANTS) and all(r["status"] == "done" for r in runs.values())
    out["status"] = "done" if ok else "failed"
    out["micro_batch"] = last["micro_batch"]
    if ok:
        out["variants"] = runs
        static, full = runs["static"]["step_median_ms"], runs["full"]["step_median_ms"]
        if static and full:
            out["train_step_ratio_routed_to_static"] = full / static
        if len(attempts) > 1:
            out["note"] = (
                f"micro-batch {micro} failed ({_statuses(attempts[0])}); measured at {last['micro_batch']}"
            )
    return out


def _statuses(attempt: dict[str, Any]) -> str:
    return ", ".join(f"{v}: {r['status']}" for v, r in attempt.get("variants", {}).items())


# ------------------------------------------------------------------- driver


def phase_estimate(check: Check, policy: str, kind: str) -> float:
    """Seconds the phase is expected to take (the budget guard), from the eager timings."""
    floor = MIN_START_S[kind]
    if kind not in ("compile", "cudagraphs"):
        return floor
    eager = check.report["latency"].get(policy, {}).get("eager", {})
    round_ms = sum(r["inference_median_ms"] for r in eager.get("rows", []))
    runs = (check.args.warmup + check.args.iters) * round_ms / 1e3
    guess = COMPILE_GUESS_S if check.device.type == "cuda" else 0.0
    return max(floor, guess + 0.8 * runs)


def run_phase(check: Check, phase: str, pending_train: int = 0) -> None:
    """Run one phase, or skip it when it would not end in time; ``pending_train`` training
    phases still to come keep :data:`TRAIN_RESERVE_S` each for themselves."""
    policy, kind = phase.split(":")
    if kind == "cudagraphs" and check.device.type != "cuda":
        check.skip(phase, "CUDA graphs (compile_mode=reduce-overhead) need a CUDA device")
        return
    check.reserve = 0.0 if kind == "train" else TRAIN_RESERVE_S * pending_train
    need, left = phase_estimate(check, policy, kind), check.left() - check.reserve
    if left < need:
        kept = f" ({check.reserve:.0f} s kept for the training phases)" if check.reserve else ""
        check.skip(phase, f"time budget: {left:.0f} s left{kept}, the phase needs about {need:.0f} s")
        return
    check.current = phase
    if kind == "train":
        check.report["training"][policy] = {"status": "running"}
    else:
        check.report["latency"].setdefault(policy, {})[kind] = {"status": "running"}
    check.write()
    t0 = time.perf_counter()
    try:
        result = train_phase(check, policy) if kind == "train" else latency_phase(check, policy, kind)
    except torch.OutOfMemoryError as err:
        _free(check)
        result = {"status": "oom", "error": str(err).splitlines()[0][:500]}
    except Exception as err:  # recorded, the next phase runs
        _free(check)
        result = {"status": "failed", "error": f"{type(err).__name__}: {err}"[:2000]}
    result["seconds"] = round(time.perf_counter() - t0, 2)
    result["float32_matmul_precision"] = torch.get_float32_matmul_precision()  # LeRobot's compile sets "high"
    if kind == "train":
        check.report["training"][policy] = result
    else:
        check.report["latency"][policy][kind] = result
    check.report["phase_seconds"][phase] = result["seconds"]
    check.current = None
    check.write()


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    cuda = torch.cuda.is_available()
    parser = argparse.ArgumentParser(prog="gpu_check", description=__doc__.split("\n")[0])
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cuda" if cuda else "cpu")
    parser.add_argument("--preset", choices=("tiny", "full"), default="full")
    parser.add_argument("--out", default="outputs/gpu_check.json")
    parser.add_argument("--warmup", type=int, default=None, help="warm-up inferences (GPU: 50, CPU: 2)")
    parser.add_argument("--iters", type=int, default=None, help="timed inferences (GPU: 100, CPU: 5)")
    parser.add_argument(
        "--train-steps",
        type=int,
        default=None,
        help="timed training steps after one untimed (GPU: 3, CPU: 1)",
    )
    parser.add_argument("--budget-s", type=float, default=DEFAULT_BUDGET_S, help="time budget of the check")
    parser.add_argument(
        "--dtype",
        choices=("bfloat16", "float32"),
        default=None,
        help="inference precision and training autocast (GPU: bfloat16, CPU: float32, where bf16 is slow)",
    )
    parser.add_argument("--policies", default=",".join(POLICIES), help="comma list of policies")
    parser.add_argument(
        "--phases",
        default=None,
        help=f"comma list of POLICY:KIND (KIND: {', '.join(MODES)}, train), in order "
        f"(default: {','.join(DEFAULT_PHASES)}; on a CPU without compile)",
    )
    parser.add_argument(
        "--micro-batch",
        type=int,
        default=None,
        help="training micro-batch (default: the planner's largest on a GPU, 1 on a CPU)",
    )
    parser.add_argument(
        "--planner-threads",
        type=int,
        default=None,
        help="torch threads of each planner process (GPU: 4, CPU: 1)",
    )
    parser.add_argument(
        "--max-micro-batch",
        type=int,
        default=None,
        help="cap on the planner's micro-batch search (largest_micro_batch's limit; default 1024)",
    )
    args = parser.parse_args(argv)
    if args.device == "cuda" and not cuda:
        parser.error("--device cuda but torch sees no CUDA device")
    gpu = args.device == "cuda"
    args.warmup = args.warmup if args.warmup is not None else (50 if gpu else 2)
    args.iters = args.iters if args.iters is not None else (100 if gpu else 5)
    args.train_steps = args.train_steps if args.train_steps is not None else (3 if gpu else 1)
    args.dtype = args.dtype or ("bfloat16" if gpu else "float32")
    args.planner_threads = args.planner_threads or (4 if gpu else 1)
    if args.micro_batch is None and not gpu:
        args.micro_batch = 1  # one plan per policy: the planner's search takes minutes on few cores
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    unknown = sorted(set(policies) - set(POLICIES))
    if unknown:
        parser.error(f"unknown policies {unknown}; choose from {', '.join(POLICIES)}")
    if args.phases is None:
        phases = [p for p in DEFAULT_PHASES if p.split(":")[0] in policies]
        args.cpu_skipped = [] if gpu else [p for p in phases if p.endswith(":compile")]
        phases = [p for p in phases if p not in args.cpu_skipped]
    else:
        phases = [p.strip() for p in args.phases.split(",") if p.strip()]
        args.cpu_skipped = []
        for phase in phases:
            policy, _, kind = phase.partition(":")
            if policy not in POLICIES or kind not in (*MODES, "train"):
                parser.error(f"--phases: {phase!r} is not POLICY:KIND")
    args.phases = phases
    return args


def _next_phase(check: Check, queue: list[str]) -> str:
    """The next phase to run: a training phase whose planner still runs yields to a later
    latency phase (the GPU keeps working while the planner does)."""
    for i, phase in enumerate(queue):
        policy, kind = phase.split(":")
        if kind != "train" or check.planners is None or check.planners.ready(policy):
            return queue.pop(i)
    return queue.pop(0)  # only waiting training phases are left: train_phase waits


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--plan-worker"]:  # a background planner process (see Planners)
        os.nice(10)  # behind the timed process
        spec = json.loads(Path(argv[1]).read_text())
        result = plan_worker(spec)
        Path(argv[1]).with_suffix(".out.json").write_text(json.dumps(_clean(result)))
        return 0
    args = parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    from lerobot_layerroute.plugin import register_plugins

    register_plugins()
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    check = Check(args)
    for phase in args.cpu_skipped:
        check.skip(phase, "torch.compile on a CPU takes minutes per variant; ask for it with --phases")

    def on_term(signum, frame):  # the wrapper's timeout: keep what is done, name what was running
        if check.planners is not None:
            check.planners.stop()
        check.report["killed"] = f"signal {signum} while running {check.current}"
        check.write()
        sys.exit(124)

    signal.signal(signal.SIGTERM, on_term)
    trained = [p.split(":")[0] for p in args.phases if p.endswith(":train")]
    if trained and check.left() > MIN_START_S["train"]:
        check.planners = Planners(check, trained)
        if check.device.type == "cuda":
            check.planners.start()
            when = "started with the check, while the latency phases use the GPU"
        else:
            when = "started with the first training phase (not beside the timed inferences on the CPU)"
        check.report["planner_processes"] = f"the memory planner runs in background CPU processes: {when}"
    check.write()
    queue = list(args.phases)
    try:
        while queue:
            phase = _next_phase(check, queue)
            run_phase(check, phase, pending_train=sum(p.endswith(":train") for p in queue))
    finally:
        if check.planners is not None:
            check.planners.stop()
    _free(check)
    results = {f"{p}:train": r for p, r in check.report["training"].items()}
    results.update({f"{p}:{m}": r for p, modes in check.report["latency"].items() for m, r in modes.items()})
    check.report["problems"] = {
        phase: r["status"] for phase, r in results.items() if r.get("status") not in ("done", "skipped")
    }
    check.report["complete"] = not check.report["skipped"] and not check.report["problems"]
    check.write()
    summary = {
        "out": str(check.out),
        "elapsed_s": check.report["elapsed_s"],
        "skipped": check.report["skipped"],
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
