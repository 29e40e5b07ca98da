"""Per-GPU memory of one training step, planned at full size without a GPU; and the inference caches.

:func:`plan_training` runs one real training step of a policy (its package's
``benchmark.memory_*`` workload: forward, backward, gradient clipping, AdamW step) on
*fake* tensors and reads the peak off PyTorch's own memory tracker:

* ``torch._subclasses.fake_tensor.FakeTensorMode``: every tensor carries shape, dtype and
  strides but no storage, so a 4-billion-parameter model and its batch-32 activations cost
  nothing and the real code runs unchanged (autocast, gradient checkpointing, SDPA kernel
  choice, autograd's saved tensors). The model is built on ``meta`` and its tensors made
  fake on the CPU device (a fake CUDA tensor needs a GPU for autograd).
* ``torch.distributed._tools.mem_tracker.MemTracker``: a dispatch mode that follows every
  storage and sorts it into parameters, buffers, gradients, activations, backward
  temporaries and optimizer state; its peak snapshot is the breakdown at the peak moment.
  Its module tracker is left out (:class:`_PeakTracker`): per-module snapshots cost ~10x
  the time, and its multi-grad hooks would keep saved tensors alive past the backward.
  AdamW's state is made before the step as after a first one (steady state), less that of
  parameters no gradient reaches (pi0.5's unused LM heads: AdamW never makes theirs).
* Data-dependent glue (token positions, image grids, boolean masks) needs values: ops whose
  tensors are all real, and small factories, run on real tensors (:class:`_RealSmallOps`);
  the batch is real CPU tensors (tens of MB at full size).
* No collectives run, so ``fake_collectives`` is not needed: what a strategy holds per rank
  is laid out explicitly, as the engines lay it out:

  - DDP: float32 parameters and gradients, AdamW's two moments (4 + 4 + 8 bytes per
    parameter) and DDP's all-reduce buckets, flat gradient-sized buffers. With
    ``gradient_as_bucket_view=False`` (PyTorch's and Accelerate's default) the buckets are a
    second copy of every gradient ("communication"); with ``True`` (the paper's pi0.5 recipe,
    ``--trainer.ddp_gradient_as_bucket_view``) the gradients are views of the buckets: each
    fresh gradient lives only until DDP copies it into its bucket, and the buckets count as
    the gradients. AdamW's step (``--trainer.adamw_implementation``) keeps temporaries of a
    parameter group's size (``foreach``, PyTorch's default on a GPU), of one parameter
    (``for_loop``) or none (``fused``). ``bf16``/``fp16`` is autocast: weights stay float32,
    matmuls run in bf16 and autocast caches the bf16 weight copies while the forward runs.
  - ZeRO-2 (DeepSpeed's ``DeepSpeedZeroOptimizer``, bf16): bf16 parameters (buffers stay
    float32), and per rank 1/world of the float32 master weights and of AdamW's moments
    ("optimizer"), a bf16 partition of the averaged gradients (the rank that keeps the most,
    whole boundary parameters included, as ``copy_grads_in_partition`` allocates it), each
    fresh gradient only until it is copied into a reduce bucket, two reduce buckets of
    ``reduce_bucket_size`` elements during the backward (``overlap_comm``:
    "communication"), and, per parameter group in the step, the float32 gradient partition
    and AdamW's temporary.

  A policy's ``benchmark`` module may add ``MEMORY_NOTES`` (caveats by strategy, in the
  rows) and ``MEMORY_HALF_AUTOCAST`` (ZeRO-2 steps under autocast, where its code does not
  cast float32 inputs for half-precision weights yet).

:func:`measure_training` runs the same step on real tensors on the CPU under the same
tracker, which checks the plan at sizes that run here (``tests/test_bench_memory.py``).
Not planned: the CUDA context and NCCL's buffers (outside PyTorch's allocator), allocator
fragmentation, and CUDA-only autocast choices (CPU autocast runs a few pointwise ops in
bf16 that CUDA autocast runs in float32); :meth:`MemoryPlan.fits` keeps
:data:`RESERVE_BYTES` and :data:`RESERVE_PERCENT` % of the device free for them.
:func:`plan_inference` sums the per-observation caches of one inference (pi0.5's KV cache,
the VLM states the routers read, router keys, the adapter's keys and values).
"""

from __future__ import annotations

import contextlib
import gc
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensor, FakeTensorMode, unset_fake_temporarily
from torch.distributed._tools.mem_tracker import MemTracker, _MemRefType
from torch.utils import _pytree as pytree
from torch.utils._python_dispatch import TorchDispatchMode, _disable_current_modes

from lerobot_layerroute.training.optim import adamw_kwargs

from .policies import benchmark_module

STRATEGIES = ("ddp", "zero2")
MIXED_PRECISIONS = ("bf16", "fp16", "no")
#: DeepSpeed's ``reduce_bucket_size`` in the paper's ZeRO-2 recipe (recipes/deepspeed/).
REDUCE_BUCKET_SIZE = 500_000_000
#: Kept free by :meth:`MemoryPlan.fits`: the CUDA context and NCCL's buffers ...
RESERVE_BYTES = 2**30
#: ... and this share (%) of the device for allocator fragmentation.
RESERVE_PERCENT = 5
#: Factories with at most this many elements run on real tensors (index / position glue).
REAL_FACTORY_NUMEL = 2**20
GiB = 2**30
#: Devices of the ``fits_*`` fields: what ``nvidia-smi`` reports for an H100 / A100 80 GB and an H200.
DEVICES = {"80GB": 81_559 * 2**20, "141GB": 143_771 * 2**20}


def usable_bytes(device_bytes: int) -> int:
    """What a plan may use of a device with ``device_bytes``: less the reserves."""
    return device_bytes * (100 - RESERVE_PERCENT) // 100 - RESERVE_BYTES


def required_device_bytes(peak: int) -> int:
    """The smallest device whose :func:`usable_bytes` hold ``peak``."""
    return -(-(peak + RESERVE_BYTES) * 100 // (100 - RESERVE_PERCENT))


#: DDP settings of the paper's pi0.5 recipe (recipes/launch.sh: ``--trainer.ddp_gradient_as_bucket_view=true
#: --trainer.adamw_implementation=fused``, issue 23), the planner's defaults.
PAPER_DDP: dict[str, Any] = {"gradient_as_bucket_view": True, "adamw_implementation": "fused"}


#: The parts of a training plan's peak, in bytes (``MemoryPlan`` fields).
BREAKDOWN_FIELDS = ("parameters", "buffers", "gradients", "optimizer", "activations", "communication")


@dataclass(frozen=True)
class MemoryPlan:
    """One training step's per-GPU peak and what it is made of at that moment (bytes)."""

    policy: str
    preset: str
    strategy: str
    world_size: int
    micro_batch: int
    mixed_precision: str
    gradient_checkpointing: bool
    cameras: int
    prompt_tokens: int
    parameters: int
    buffers: int
    gradients: int
    optimizer: int  # optimizer state (ZeRO-2: with the float32 master partition) and its temporaries
    activations: int  # saved activations, recomputation and backward temporaries, the batch
    communication: int  # DDP's gradient buckets / ZeRO-2's reduce buckets
    peak: int
    peak_phase: str  # forward, backward or optimizer
    measured: bool = False  # True: real tensors on the CPU; False: planned on fake tensors
    notes: tuple[str, ...] = ()  # the policy's caveats for this strategy (``MEMORY_NOTES``)
    gradient_as_bucket_view: bool = False  # DDP's gradients are views of its buckets (world size > 1)
    adamw_implementation: str = "foreach"  # DDP's AdamW step: foreach, fused or for_loop (ZeRO-2: foreach)

    def fits(self, device_bytes: int) -> bool:
        """Whether the peak fits a device of ``device_bytes`` (:func:`usable_bytes`)."""
        return self.peak <= usable_bytes(device_bytes)

    @property
    def required_device_bytes(self) -> int:
        """The smallest device this plan fits (:func:`required_device_bytes`)."""
        return required_device_bytes(self.peak)

    def to_row(self) -> dict[str, Any]:
        """The plan as one JSON row: every field, and the byte counts in GiB as well."""
        row = asdict(self)
        for name in (*BREAKDOWN_FIELDS, "peak"):
            row[f"{name}_gib"] = round(row[name] / GiB, 3)
        row["required_device_gib"] = round(self.required_device_bytes / GiB, 3)
        return {"kind": "training", **row}


@dataclass(frozen=True)
class InferenceCaches:
    """The per-observation caches one inference keeps for all its denoising steps (bytes)."""

    policy: str
    preset: str
    batch: int
    dtype: str
    cameras: int
    prompt_tokens: int
    parameters: int
    caches: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.caches.values())

    def to_row(self) -> dict[str, Any]:
        row = {"kind": "inference", **asdict(self), "caches_total": self.total}
        row["caches_mib"] = {k: round(v / 2**20, 2) for k, v in self.caches.items()}
        row["caches_total_mib"] = round(self.total / 2**20, 2)
        row["parameters_gib"] = round(self.parameters / GiB, 3)
        return row


class _PeakTracker(MemTracker):
    """``MemTracker`` without its module tracker: the global peak only, and explicit categories.

    MemTracker's ``ModTracker`` adds per-module snapshots this plan does not use, and its
    multi-grad hooks hold autograd nodes in a reference cycle, which keeps the saved
    tensors of branches the backward does not run (the VLM states the loss does not
    reach) alive after the backward: memory a training step without the tracker frees.
    Without it, parameter gradients are still told apart (:meth:`track_model`'s hooks);
    backward temporaries count as activations, as the plan reports them anyway.
    """

    def __enter__(self) -> _PeakTracker:
        if self._depth == 0:
            self._register_global_optimizer_hook()
            self._track_resize()
            self._peak_mem_snap = self.get_tracker_snapshot()
            self._peak_mem = {dev: snap["Total"] for dev, snap in self._peak_mem_snap.items()}
        TorchDispatchMode.__enter__(self)
        self._depth += 1
        return self

    def __exit__(self, *args: Any) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._deregister_param_and_optimizer_hooks()
            self._restore_resize()
        TorchDispatchMode.__exit__(self, *args)

    def track_model(self, model: nn.Module) -> None:
        """Track ``model``'s parameters and buffers, and its parameters' gradients as gradients."""
        self._track_module_params_and_buffers(model, install_grad_hooks=True)

    def _update_peak_stats(self, peak_state: Any) -> None:
        for dev, snap in self._curr_mem_snap.items():
            if self._peak_mem.get(dev, 0) < snap["Total"]:
                self._peak_mem[dev] = snap["Total"]
                self._peak_mem_snap[dev] = dict(snap)

    def track_as(self, kind: _MemRefType, *tensors: torch.Tensor) -> None:
        """Count ``tensors`` (already tracked or not) as ``kind`` from now on."""
        for t in tensors:
            self._update_and_maybe_create_winfos(t, kind)

    def peak_total(self) -> int:
        return sum(snap["Total"] for snap in self._peak_mem_snap.values())

    def peak_by_kind(self) -> dict[_MemRefType, int]:
        out = dict.fromkeys(_MemRefType, 0)
        for snap in self._peak_mem_snap.values():
            for kind in _MemRefType:
                out[kind] += snap.get(kind, 0)
        return out


def _numel_of(out: Any) -> int:
    return sum(t.numel() for t in pytree.tree_leaves(out) if isinstance(t, torch.Tensor))


def _tensors(obj: Any) -> Iterator[torch.Tensor]:
    """Every tensor in nested mappings and sequences."""
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, Mapping):
        for value in obj.values():
            yield from _tensors(value)
    elif isinstance(obj, list | tuple):
        for value in obj:
            yield from _tensors(value)


class _RealSmallOps(TorchDispatchMode):
    """Inside ``FakeTensorMode``: values where the code needs them (shapes stay exact elsewhere).

    Ops whose tensor arguments are all real run for real (token ids, image grids, masks);
    factories of at most :data:`REAL_FACTORY_NUMEL` elements make real tensors; a real
    boolean mask indexing a fake tensor becomes its real ``nonzero()`` indices (as
    PyTorch's own boolean indexing does), so the output shape is known.
    """

    _INDEX_OPS = (
        torch.ops.aten.index.Tensor,
        torch.ops.aten.index_put.default,
        torch.ops.aten.index_put_.default,
        torch.ops.aten._unsafe_index_put.default,
    )

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        tensors = [t for t in pytree.arg_tree_leaves(*args, **kwargs) if isinstance(t, torch.Tensor)]
        fake = any(isinstance(t, FakeTensor) for t in tensors)
        if fake:
            if func in self._INDEX_OPS:
                args = (args[0], _real_mask_indices(args[1]), *args[2:])
            return func(*args, **kwargs)
        if tensors or _factory_numel(func, args, kwargs) <= REAL_FACTORY_NUMEL:
            with unset_fake_temporarily():
                return func(*args, **kwargs)
        return func(*args, **kwargs)


def _factory_numel(func, args: tuple, kwargs: dict) -> float:
    """Elements a factory op would make, from a ``meta`` run outside every mode (inf: unknown)."""
    with _disable_current_modes():
        try:
            return _numel_of(func(*args, **{**kwargs, "device": torch.device("meta")}))
        except (RuntimeError, TypeError, NotImplementedError):
            return math.inf


def _real_mask_indices(indices: Sequence[torch.Tensor | None]) -> list[torch.Tensor | None]:
    out: list[torch.Tensor | None] = []
    for index in indices:
        if index is not None and not isinstance(index, FakeTensor) and index.dtype == torch.bool:
            with unset_fake_temporarily():
                out.extend(index.nonzero(as_tuple=True))
        else:
            out.append(index)
    return out


def _to_fake(module: nn.Module, mode: FakeTensorMode) -> None:
    """Replace every ``meta`` parameter and buffer of ``module`` by a fake CPU tensor (ties kept)."""
    convert = mode.fake_tensor_converter.from_meta_and_device
    cpu = torch.device("cpu")
    done: dict[int, torch.Tensor] = {}
    for sub in module.modules():
        for registry, is_param in ((sub._parameters, True), (sub._buffers, False)):
            for name, t in registry.items():
                if t is None:
                    continue
                if id(t) not in done:
                    fake = convert(mode, t.detach(), cpu)
                    done[id(t)] = nn.Parameter(fake, requires_grad=t.requires_grad) if is_param else fake
                registry[name] = done[id(t)]


def _storage_bytes(tensors: Sequence[torch.Tensor], seen: set[int]) -> int:
    """Bytes of the storages of ``tensors`` not in ``seen`` (which they are added to)."""
    total = 0
    for t in tensors:
        storage = t.untyped_storage()
        if storage._cdata not in seen:
            seen.add(storage._cdata)
            total += storage.nbytes()
    return total


def zero2_partitions(
    groups: Sequence[Sequence[int]], world_size: int, alignment: int = 2
) -> tuple[list[int], int]:
    """DeepSpeed ZeRO-1/2's layout: each group's partition size (elements), and the most
    gradient elements one rank keeps (``grads_in_partition``: whole parameters overlapping
    its partition), for parameter groups of the given element counts."""
    partitions, kept = [], [0] * world_size
    for numels in groups:
        unit = alignment * world_size
        size = max(1, math.ceil(sum(numels) / unit)) * unit // world_size
        partitions.append(size)
        start = 0
        for n in numels:
            if n:
                for rank in range(start // size, min(world_size - 1, (start + n - 1) // size) + 1):
                    kept[rank] += n
            start += n
    return partitions, max(kept)


def _prefill_adamw(optimizer: torch.optim.Optimizer) -> None:
    """AdamW's state as after its first step, so one tracked step shows the steady state."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            optimizer.state[p] = {
                "step": torch.tensor(1.0),
                "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
            }


@dataclass
class _Step:
    """What one strategy holds around one training step (built inside the modes)."""

    tracker: _PeakTracker
    strategy: str
    world_size: int
    half: torch.dtype | None  # autocast (DDP) or parameter (ZeRO-2) dtype; None: float32
    reduce_bucket_size: int
    overlap_comm: bool
    params: list[nn.Parameter] = field(default_factory=list)
    optimizers: list[torch.optim.Optimizer] = field(default_factory=list)
    masters: list[torch.Tensor] = field(default_factory=list)
    grad_partition: int = 0
    grad_buffer: torch.Tensor | None = None
    buckets: list[torch.Tensor] = field(default_factory=list)
    hooks: list[Any] = field(default_factory=list)
    unused_state: int = 0  # bytes of prefilled optimizer state no step uses
    half_autocast: bool = False  # ZeRO-2: autocast over half parameters (the policy's benchmark asks)
    gradient_as_bucket_view: bool = False  # DDP: the gradients are views of the buckets
    adamw_implementation: str = "foreach"  # DDP: the AdamW step's kernels (ADAMW_IMPLEMENTATIONS)
    views: dict[int, torch.Tensor] = field(default_factory=dict)  # DDP bucket views, by id(param)
    reduced: list[nn.Parameter] = field(default_factory=list)  # DDP: parameters whose gradient is in a bucket

    def setup(self, groups: list[list[nn.Parameter]]) -> None:
        self.params = [p for g in groups for p in g]
        if self.strategy == "ddp":
            opt = torch.optim.AdamW(
                [{"params": g} for g in groups], lr=1e-4, **adamw_kwargs(self.adamw_implementation)
            )
            _prefill_adamw(opt)
            self.optimizers = [opt]
            self.tracker.track_external(opt)
            if self.world_size > 1:  # DDP's buckets: flat gradient-sized buffers
                bucket = torch.empty(sum(p.numel() for p in self.params), dtype=self.params[0].dtype)
                self.buckets = [bucket]
                if self.gradient_as_bucket_view:  # the buckets hold the gradients themselves
                    self.tracker.track_as(_MemRefType.GRAD, bucket)
                    offset = 0
                    for p in self.params:
                        self.views[id(p)] = bucket[offset : offset + p.numel()].view_as(p)
                        offset += p.numel()
                else:  # a second copy of every gradient
                    self.tracker.track_as(_MemRefType.OTH, bucket)
            return
        sizes, self.grad_partition = zero2_partitions(
            [[p.numel() for p in g] for g in groups], self.world_size
        )
        for size in sizes:
            master = torch.empty(size, dtype=torch.float32, requires_grad=True)
            opt = torch.optim.AdamW([master], lr=1e-4, foreach=True)
            _prefill_adamw(opt)
            self.masters.append(master)
            self.optimizers.append(opt)
            self.tracker.track_external(opt)
            self.tracker.track_as(_MemRefType.OPT, master)

    @property
    def autocast(self) -> contextlib.AbstractContextManager:
        if self.half is not None and (self.strategy == "ddp" or self.half_autocast):
            return torch.autocast("cpu", dtype=self.half)
        return contextlib.nullcontext()

    def before_backward(self) -> None:
        if self.strategy == "ddp":
            if self.views:  # DDP's reducer copies each fresh gradient into its bucket view

                def into_bucket(p: nn.Parameter) -> None:
                    # The copy into the (allocated) bucket adds nothing and is left out: under
                    # FakeTensorMode a copy_ keeps its source alive, which the real one frees.
                    self.reduced.append(p)
                    p.grad = None  # DDP then points .grad at the view (done before the step, below)

                self.hooks = [
                    p.register_post_accumulate_grad_hook(into_bucket) for p in self.params if p.requires_grad
                ]
            return
        dtype = self.half or torch.float32
        self.buckets = [
            torch.empty(self.reduce_bucket_size, dtype=dtype) for _ in range(2 if self.overlap_comm else 1)
        ]
        self.tracker.track_as(_MemRefType.OTH, *self.buckets)

        def reduce(p: nn.Parameter) -> None:  # copied into a bucket, reduced, kept in the partition
            if self.grad_buffer is None:
                self.grad_buffer = torch.empty(self.grad_partition, dtype=dtype)
                self.tracker.track_as(_MemRefType.GRAD, self.grad_buffer)
            p.grad = None

        self.hooks = [p.register_post_accumulate_grad_hook(reduce) for p in self.params if p.requires_grad]

    def optimizer_step(self) -> None:
        if self.strategy == "ddp":
            for p in self.reduced:  # .grad is the bucket view: no memory of its own
                p.grad = self.views[id(p)]
            grads = [p for p in self.params if p.grad is not None]
            # AdamW never makes state for parameters that get no gradient (e.g. pi0.5's unused
            # LM heads): the prefilled state of those was there all along, a constant to drop.
            opt = self.optimizers[0]
            self.unused_state = sum(
                _storage_bytes(list(opt.state[p].values()), set()) for p in self.params if p.grad is None
            )
            torch.nn.utils.clip_grad_norm_(grads, 1.0, foreach=True)
            opt.step()
            opt.zero_grad(set_to_none=True)
            for hook in self.hooks:
                hook.remove()
            return
        for hook in self.hooks:
            hook.remove()
        self.buckets = []  # the epilogue releases the reduce buckets
        for master, opt in zip(self.masters, self.optimizers, strict=True):
            flat = torch.empty(master.numel(), dtype=self.half or torch.float32)
            master.grad = flat.float()  # the float32 gradient partition of this group
            self.tracker.track_as(_MemRefType.GRAD, master.grad)
            del flat
            opt.step()
            master.grad = None
        self.grad_buffer = None


def _phase_of(tracker: _PeakTracker, peaks: list[tuple[str, int]]) -> str:
    peak = tracker.peak_total()
    return next((phase for phase, value in peaks if value >= peak), peaks[-1][0])


def _check(strategy: str, mixed_precision: str, micro_batch: int, world_size: int) -> None:
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy={strategy!r} is not one of {', '.join(STRATEGIES)}.")
    if mixed_precision not in MIXED_PRECISIONS:
        raise ValueError(f"mixed_precision={mixed_precision!r} is not one of {', '.join(MIXED_PRECISIONS)}.")
    if micro_batch < 1 or world_size < 1:
        raise ValueError(f"micro_batch and world_size must be >= 1, got {micro_batch} and {world_size}.")


def _half(mixed_precision: str) -> torch.dtype | None:
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(mixed_precision)


@contextlib.contextmanager
def _modes(fake: FakeTensorMode | None, tracker: _PeakTracker) -> Iterator[None]:
    with contextlib.ExitStack() as stack:
        if fake is not None:
            stack.enter_context(fake)
        stack.enter_context(tracker)
        if fake is not None:
            stack.enter_context(_RealSmallOps())
        yield


def _training_step(
    policy: str,
    preset: str,
    *,
    micro_batch: int,
    world_size: int,
    strategy: str,
    mixed_precision: str,
    gradient_checkpointing: bool,
    cameras: int | None,
    prompt_tokens: int | None,
    reduce_bucket_size: int,
    overlap_comm: bool,
    gradient_as_bucket_view: bool,
    adamw_implementation: str,
    fake: bool,
) -> MemoryPlan:
    _check(strategy, mixed_precision, micro_batch, world_size)
    workloads = benchmark_module(policy)
    cameras = workloads.NUM_CAMERAS if cameras is None else cameras
    prompt_tokens = workloads.PROMPT_TOKENS[preset] if prompt_tokens is None else prompt_tokens
    half = _half(mixed_precision)
    param_dtype = half if strategy == "zero2" and half is not None else torch.float32
    kwargs = {"gradient_checkpointing": gradient_checkpointing, "cameras": cameras, "dtype": param_dtype}
    mode = FakeTensorMode(allow_non_fake_inputs=True) if fake else None
    torch.manual_seed(0)
    if fake:
        with torch.device("meta"):
            model = workloads.memory_model(preset, **kwargs)
        _to_fake(model, mode)
    else:
        model = workloads.memory_model(preset, **kwargs)
    model.train()
    inputs = workloads.memory_inputs(model, micro_batch, cameras, prompt_tokens)
    tracker = _PeakTracker()
    tracker.track_model(model)
    tracker.track_as(_MemRefType.ACT, *_tensors(inputs))
    step = _Step(tracker, strategy, world_size, half, reduce_bucket_size, overlap_comm)
    step.half_autocast = bool(getattr(workloads, "MEMORY_HALF_AUTOCAST", False))  # see its docs
    step.gradient_as_bucket_view, step.adamw_implementation = gradient_as_bucket_view, adamw_implementation
    peaks: list[tuple[str, int]] = []
    gc.collect()
    with _modes(mode, tracker):
        step.setup(workloads.memory_param_groups(model))
        with step.autocast:
            loss = workloads.memory_loss(model, inputs)
        peaks.append(("forward", tracker.peak_total()))
        step.before_backward()
        loss.backward()
        del loss
        peaks.append(("backward", tracker.peak_total()))
        step.optimizer_step()
        peaks.append(("optimizer", tracker.peak_total()))
    by_kind = tracker.peak_by_kind()
    unused = step.unused_state
    return MemoryPlan(
        policy=policy.removesuffix("_layerroute"),
        preset=preset,
        strategy=strategy,
        world_size=world_size,
        micro_batch=micro_batch,
        mixed_precision=mixed_precision,
        gradient_checkpointing=gradient_checkpointing,
        cameras=cameras,
        prompt_tokens=prompt_tokens,
        parameters=by_kind[_MemRefType.PARAM],
        buffers=by_kind[_MemRefType.BUFFER],
        gradients=by_kind[_MemRefType.GRAD],
        optimizer=by_kind[_MemRefType.OPT] - unused,
        activations=by_kind[_MemRefType.ACT] + by_kind[_MemRefType.TEMP],
        communication=by_kind[_MemRefType.OTH],
        peak=tracker.peak_total() - unused,
        peak_phase=_phase_of(tracker, peaks),
        measured=not fake,
        notes=tuple(n for n in [getattr(workloads, "MEMORY_NOTES", {}).get(strategy)] if n),
        gradient_as_bucket_view=gradient_as_bucket_view and strategy == "ddp" and world_size > 1,
        adamw_implementation=adamw_implementation if strategy == "ddp" else "foreach",
    )


def plan_training(
    policy: str,
    preset: str = "full",
    *,
    micro_batch: int,
    world_size: int = 8,
    strategy: str = "ddp",
    mixed_precision: str = "bf16",
    gradient_checkpointing: bool = False,
    cameras: int | None = None,
    prompt_tokens: int | None = None,
    reduce_bucket_size: int = REDUCE_BUCKET_SIZE,
    overlap_comm: bool = True,
    gradient_as_bucket_view: bool = PAPER_DDP["gradient_as_bucket_view"],
    adamw_implementation: str = PAPER_DDP["adamw_implementation"],
) -> MemoryPlan:
    """The planned per-GPU peak of one training step of ``policy`` (``pi05`` / ``starvla``).

    ``strategy``: ``ddp`` (world size 1: one process, no buckets) or ``zero2`` (DeepSpeed
    ZeRO-2); ``mixed_precision``: ``bf16`` (the recipes'), ``fp16`` or ``no``; ``cameras`` and
    ``prompt_tokens`` default to the policy's benchmark batch (pi0.5: 2 cameras, 200
    tokens; StarVLA-pi: 2 cameras, 48 text tokens). ``gradient_as_bucket_view`` and
    ``adamw_implementation`` are DDP's (``--trainer.ddp_gradient_as_bucket_view``,
    ``--trainer.adamw_implementation``); they default to the paper's pi0.5 recipe
    (:data:`PAPER_DDP`), as the other defaults do. No GPU; about 30-60 s at full size.
    """
    return _training_step(
        policy,
        preset,
        micro_batch=micro_batch,
        world_size=world_size,
        strategy=strategy,
        mixed_precision=mixed_precision,
        gradient_checkpointing=gradient_checkpointing,
        cameras=cameras,
        prompt_tokens=prompt_tokens,
        reduce_bucket_size=reduce_bucket_size,
        overlap_comm=overlap_comm,
        gradient_as_bucket_view=gradient_as_bucket_view,
        adamw_implementation=adamw_implementation,
        fake=True,
    )


def measure_training(policy: str, preset: str = "tiny", **settings: Any) -> MemoryPlan:
    """The same step as :func:`plan_training` on real tensors on the CPU (sizes that run here)."""
    settings.setdefault("world_size", 1)
    settings.setdefault("strategy", "ddp")
    settings.setdefault("mixed_precision", "bf16")
    settings.setdefault("gradient_checkpointing", False)
    settings.setdefault("cameras", None)
    settings.setdefault("prompt_tokens", None)
    settings.setdefault("reduce_bucket_size", REDUCE_BUCKET_SIZE)
    settings.setdefault("overlap_comm", True)
    settings.setdefault("gradient_as_bucket_view", PAPER_DDP["gradient_as_bucket_view"])
    settings.setdefault("adamw_implementation", PAPER_DDP["adamw_implementation"])
    return _training_step(policy, preset, fake=False, **settings)


def largest_micro_batch(
    policy: str, preset: str, device_bytes: int, *, limit: int = 1024, **settings: Any
) -> int:
    """The largest micro-batch whose planned peak :meth:`~MemoryPlan.fits` ``device_bytes``
    (0: not even 1), with the other :func:`plan_training` settings.

    Activations grow linearly with the micro-batch: two plans give the slope, then the
    guess is checked and moved one at a time (usually 3-4 plans).
    """
    settings.pop("micro_batch", None)

    def fits(batch: int) -> tuple[bool, MemoryPlan]:
        plan = plan_training(policy, preset, micro_batch=batch, **settings)
        return plan.fits(device_bytes), plan

    ok, one = fits(1)
    if not ok:
        return 0
    ok, two = fits(2)
    if not ok:
        return 1
    slope = max(1, two.peak - one.peak)
    guess = max(2, min(limit, 1 + (usable_bytes(device_bytes) - one.peak) // slope))
    while guess > 2 and not fits(guess)[0]:
        guess -= 1
    while guess < limit and fits(guess + 1)[0]:
        guess += 1
    return guess


def plan_inference(
    policy: str,
    preset: str = "full",
    *,
    batch: int = 1,
    mixed_precision: str = "bf16",
    cameras: int | None = None,
    prompt_tokens: int | None = None,
) -> InferenceCaches:
    """The per-observation caches of one inference of ``batch`` observations (fake tensors).

    ``bf16``: pi0.5's own bfloat16 mode, StarVLA-pi's parameters in bfloat16; ``no``: float32.
    """
    if mixed_precision not in MIXED_PRECISIONS:
        raise ValueError(f"mixed_precision={mixed_precision!r} is not one of {', '.join(MIXED_PRECISIONS)}.")
    workloads = benchmark_module(policy)
    cameras = workloads.NUM_CAMERAS if cameras is None else cameras
    prompt_tokens = workloads.PROMPT_TOKENS[preset] if prompt_tokens is None else prompt_tokens
    dtype = torch.float32 if mixed_precision == "no" else torch.bfloat16
    mode = FakeTensorMode(allow_non_fake_inputs=True)
    with torch.device("meta"):
        model = workloads.memory_model(preset, cameras=cameras, dtype=dtype)
    _to_fake(model, mode)
    model.eval()
    inputs = workloads.memory_inputs(model, batch, cameras, prompt_tokens)
    with mode, _RealSmallOps(), torch.no_grad():
        caches = workloads.memory_inference(model, inputs)
        seen: set[int] = set()
        parameters = _storage_bytes([*model.parameters(), *model.buffers()], set())
        sizes = {kind: _storage_bytes(tensors, seen) for kind, tensors in caches.items()}
    return InferenceCaches(
        policy=policy.removesuffix("_layerroute"),
        preset=preset,
        batch=batch,
        dtype=str(dtype).removeprefix("torch."),
        cameras=cameras,
        prompt_tokens=prompt_tokens,
        parameters=parameters,
        caches=sizes,
    )


def plan_rows(
    policy: str,
    preset: str,
    *,
    micro_batches: Sequence[int],
    world_size: int,
    strategies: Sequence[str],
    mixed_precision: str,
    checkpointing: Sequence[bool],
    cameras: int | None,
    prompt_tokens: int | None,
    inference_batches: Sequence[int] = (1, 8),
    devices: Mapping[str, int] | None = None,
) -> Iterator[dict[str, Any]]:
    """``bench memory``'s rows: one per training configuration, then one per inference batch."""
    for strategy in strategies:
        for ckpt in checkpointing:
            for micro in micro_batches:
                plan = plan_training(
                    policy,
                    preset,
                    micro_batch=micro,
                    world_size=world_size,
                    strategy=strategy,
                    mixed_precision=mixed_precision,
                    gradient_checkpointing=ckpt,
                    cameras=cameras,
                    prompt_tokens=prompt_tokens,
                )
                row = plan.to_row()
                for name, size in (devices or {}).items():
                    row[f"fits_{name}"] = plan.fits(size)
                yield row
    for batch in inference_batches:
        caches = plan_inference(
            policy,
            preset,
            batch=batch,
            mixed_precision=mixed_precision,
            cameras=cameras,
            prompt_tokens=prompt_tokens,
        )
        yield caches.to_row()
