"""Rehearsal of every paper run on stand-ins of its published data (issue 20, ``make rehearse``).

For each of the six benchmark x policy runs (LIBERO, SimplerEnv, RoboCasa-GR1 x pi05_layerroute,
starvla_layerroute), on this machine's CPU:

1. **data**: stand-ins of the run's datasets in their *published* formats
   (:mod:`lerobot_layerroute.fixtures.published`: LIBERO v3.0; Bridge, Fractal and the GR1 task
   folders v2.0), the v2.0 ones turned into v3.0 by ``lerobot-layerroute-prepare`` (Bridge with
   ``--cameras=observation.images.image_0``), laid out under ``DATASET_ROOT`` as the paper's
   mixture files expect (RoboCasa-GR1: the first ``--gr1-tasks`` of the 24 sources of
   ``recipes/mixtures/robocasa_gr1_24.yaml``, every other field as the file has it);
2. **train**: the run's own script ``recipes/runs/<benchmark>/<policy>_seed7.sh`` with only size
   flags added (tiny preset, local tokenizer, a tiny LeRobot pi05 base as ``PRETRAINED_PATH``,
   2 CPU ranks under the recipe's engine: DDP for pi05, DeepSpeed ZeRO-2 for StarVLA, both
   bf16), stopped after 2 steps (``--trainer.steps_per_run=2``, a checkpoint);
3. **resume**: the same script with ``--resume=true`` to ``--steps``;
4. **eval**: through the path the benchmark uses. LIBERO: ``lerobot-eval --env.type=libero``
   (LIBERO's assets: ``make libero-assets``). SimplerEnv and RoboCasa-GR1: the server started as the
   README says for StarVLA's evaluators, queried with requests shaped as StarVLA's own clients send
   them (:mod:`lerobot_layerroute.fixtures.starvla_clients`: ``ModelClient`` for ``widowx_bridge``
   and ``google_robot``, ``PolicyWarper`` with batch 2).

It prints one table, a row per run: the step reached and ``ok`` or the first error line of the
phase that failed, and writes ``rehearse.json``; the exit status is 0 only when every row is ok.
``--size=ci`` is the CI-sized version (``tests/test_rehearse.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RECIPES = REPO / "recipes"
BENCHMARKS = ("libero", "simplerenv", "robocasa_gr1")
POLICIES = ("pi05_layerroute", "starvla_layerroute")
#: The recipe of each policy's paper runs, on 2 CPU ranks (same engine and precision).
CPU_RECIPES = {
    "pi05_layerroute": "accelerate/cpu_ddp_bf16_2proc.yaml",
    "starvla_layerroute": "accelerate/cpu_zero2_2proc.yaml",
}
SEED = 7
LIBERO_REPO_ID = "HuggingFaceVLA/libero"
BRIDGE_REPO_ID = "IPEC-COMMUNITY/bridge_orig_lerobot"
FRACTAL_REPO_ID = "IPEC-COMMUNITY/fractal20220817_data_lerobot"
GR1_MIXTURE = RECIPES / "mixtures" / "robocasa_gr1_24.yaml"
#: Per size: episodes and frames per stand-in, RoboCasa-GR1 tasks, steps, LIBERO episode length.
SIZES = {
    "ci": {"episodes": 2, "frames": 8, "gr1_tasks": 2, "steps": 3, "episode_length": 4},
    "full": {"episodes": 3, "frames": 20, "gr1_tasks": 24, "steps": 3, "episode_length": 20},
}
PHASE_TIMEOUT_S = 900


class PhaseError(RuntimeError):
    """A phase of one run failed; the message is its first error line."""


@dataclass
class Row:
    run: str
    step: int = 0
    result: str = "not run"
    seconds: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers
def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        MUJOCO_GL=env.get("MUJOCO_GL", "egl"),
        DS_ACCELERATOR="cpu",
        OMP_NUM_THREADS="1",
        WANDB_MODE="offline",
        TORCH_EXTENSIONS_DIR=env.get("TORCH_EXTENSIONS_DIR", str(REPO / ".torch_extensions")),
        PATH=f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}",
        PYTHON=sys.executable,
        LAUNCHER=str(Path(sys.executable).parent / "lerobot-layerroute-launch"),
    )
    env.pop("ACCELERATE_USE_CPU", None)
    env.update(extra or {})
    return env


_ERROR_RE = re.compile(r"(error|exception|traceback|refused|failed)", re.IGNORECASE)


def first_error_line(output: str) -> str:
    """The first line of ``output`` that reads as an error (else its last non-empty line)."""
    lines = [line.strip() for line in output.splitlines() if line.strip()]
    for line in lines:
        if _ERROR_RE.search(line) and "warning" not in line.lower():
            return line[:300]
    return lines[-1][:300] if lines else "(no output)"


def run_phase(name: str, cmd: Sequence[str], log: Path, env: dict[str, str]) -> str:
    """Run ``cmd``, keep its output in ``log``; :class:`PhaseError` with its first error line."""
    try:
        proc = subprocess.run(
            list(cmd), cwd=REPO, env=env, capture_output=True, text=True, timeout=PHASE_TIMEOUT_S
        )
    except subprocess.TimeoutExpired as e:
        raise PhaseError(f"{name}: timed out after {PHASE_TIMEOUT_S} s") from e
    output = proc.stdout + proc.stderr
    log.write_text(output)
    if proc.returncode != 0:
        raise PhaseError(f"{name} (exit {proc.returncode}): {first_error_line(output)}")
    return output


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------ data
@dataclass(frozen=True)
class Data:
    """Where one benchmark's prepared data lie, as the run script is told."""

    env: dict[str, str]
    tasks: tuple[str, ...]


def _prepare(raw: Path, out: Path, log: Path, *extra: str) -> None:
    cmd = [sys.executable, "-m", "lerobot_layerroute.prepare", f"--input_dir={raw}", f"--output_dir={out}"]
    run_phase("prepare", [*cmd, *extra], log, _env())


def _gr1_subset(work: Path, count: int) -> tuple[Path, list[dict]]:
    """The paper's RoboCasa-GR1 mixture file cut to its first ``count`` sources (nothing else changed)."""
    import yaml

    mixture = yaml.safe_load(GR1_MIXTURE.read_text())
    mixture["sources"] = mixture["sources"][:count]
    path = work / f"robocasa_gr1_{count}.yaml"
    path.write_text(yaml.safe_dump(mixture, sort_keys=False))
    return path, mixture["sources"]


def build_data(benchmark: str, work: Path, size: dict) -> Data:
    from lerobot_layerroute.fixtures import published

    raw, root = work / "raw" / benchmark, work / "data" / benchmark
    if root.exists():
        shutil.rmtree(root)
    if raw.exists():
        shutil.rmtree(raw)
    sizes = {"episodes": size["episodes"], "frames": size["frames"]}
    if benchmark == "libero":
        published.build_libero_v30(root, **sizes)
        return Data(env={"DATASET_ROOT": str(root)}, tasks=published.LIBERO_DEFAULT_TASKS)
    if benchmark == "simplerenv":
        bridge = published.build_bridge_v20(raw / "bridge", **sizes)
        fractal = published.build_fractal_v20(raw / "fractal", **sizes)
        _prepare(
            bridge, root / BRIDGE_REPO_ID, work / "prepare_bridge.log", "--cameras=observation.images.image_0"
        )
        _prepare(fractal, root / FRACTAL_REPO_ID, work / "prepare_fractal.log")
        tasks = (*published.BRIDGE_DEFAULT_TASKS, *published.FRACTAL_DEFAULT_TASKS)
        return Data(env={"DATASET_ROOT": str(root)}, tasks=tasks)
    mixture, sources = _gr1_subset(work, size["gr1_tasks"])
    tasks = []
    for i, source in enumerate(sources):
        task = f"unlocked_waist: {source['name']}"
        folder = published.build_gr1_v20(raw / source["root"], task=task, seed=i, **sizes)
        _prepare(folder, root / source["root"], work / f"prepare_gr1_{i}.log")
        tasks.append(task)
    return Data(env={"DATASET_ROOT": str(root), "DATASET_MIXTURE": str(mixture)}, tasks=tuple(tasks))


# ------------------------------------------------------------------------ models
def build_tokenizers(work: Path, tasks: Sequence[str]) -> dict[str, Path]:
    """Local tokenizers (pi05: WordPiece over the tasks; StarVLA: a tiny Qwen3-VL processor) and
    the tiny LeRobot pi05 base checkpoint that stands in for ``lerobot/pi05_base``."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_layerroute.fixtures.checkpoints import save_tiny_pi05_base
    from lerobot_layerroute.fixtures.qwen_vl import build_tiny_qwen3_vl
    from lerobot_layerroute.fixtures.tokenizer import build_tiny_tokenizer

    for name in ("tokenizer", "qwen_vl", "pi05_base"):
        if (work / name).exists():
            shutil.rmtree(work / name)
    tokenizer = build_tiny_tokenizer(work / "tokenizer", texts=list(tasks))
    qwen = build_tiny_qwen3_vl(work / "qwen_vl", vocab_texts=list(tasks), save_weights=False)
    base = save_tiny_pi05_base(
        work / "pi05_base",
        tokenizer_dir=tokenizer,
        input_features={
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    return {"pi05_layerroute": tokenizer, "starvla_layerroute": qwen, "pi05_base": base}


def size_flags(policy: str, tokenizers: dict[str, Path], steps: int) -> list[str]:
    """The flags the rehearsal adds to a paper run script: sizes only."""
    return [
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizers[policy]}",
        "--policy.device=cpu",
        f"--steps={steps}",
        "--batch_size=2",
        "--trainer.global_batch_size=4",
        "--trainer.mixed_precision=bf16",
        "--num_workers=0",
        "--log_freq=1",
        "--save_freq=2",
        "--trainer.progress_bar=false",
    ]


# --------------------------------------------------------------------- train + eval
def train(benchmark: str, policy: str, work: Path, data: Data, flags: list[str], base: Path) -> Path:
    script = RECIPES / "runs" / benchmark / f"{policy}_seed{SEED}.sh"
    env = _env(
        {
            **data.env,
            "OUTPUT_ROOT": str(work / "runs"),
            "RECIPE": CPU_RECIPES[policy],
            "PRETRAINED_PATH": str(base),
        }
    )
    run_dir = work / "runs" / f"{benchmark}_{policy}_seed{SEED}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    output = run_phase(
        "train", ["bash", str(script), *flags, "--trainer.steps_per_run=2"], work / "train.log", env
    )
    _check_world_size(output, "train")
    output = run_phase("resume", ["bash", str(script), *flags, "--resume=true"], work / "resume.log", env)
    _check_world_size(output, "resume")
    return run_dir / "checkpoints" / "last"


def _check_world_size(output: str, phase: str) -> None:
    sizes = set(re.findall(r"world[ _]size[\"'=: ]+(\d+)", output, re.IGNORECASE))
    if sizes != {"2"}:
        raise PhaseError(f"{phase}: expected world size 2 in the log, found {sorted(sizes) or 'none'}")


def checkpoint_step(checkpoint: Path) -> int:
    state = json.loads((checkpoint / "trainer_state.json").read_text())
    return int(state["step"])


def eval_libero(checkpoint: Path, work: Path, size: dict) -> str:
    cmd = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={checkpoint / 'pretrained_model'}",
        "--env.type=libero",
        "--env.task=libero_spatial",
        "--env.task_ids=[0]",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--env.episode_length={size['episode_length']}",
        "--policy.device=cpu",
        f"--output_dir={work / 'eval'}",
    ]
    if (work / "eval").exists():
        shutil.rmtree(work / "eval")
    run_phase("lerobot-eval", cmd, work / "eval.log", _env())
    info = json.loads((work / "eval" / "eval_info.json").read_text())
    return f"pc_success={info['overall']['pc_success']}"


def _serve(checkpoint: Path, work: Path, extra: Sequence[str]) -> tuple[subprocess.Popen, int]:
    """``lerobot-layerroute-serve`` as the README starts it for StarVLA's evaluators (no profile)."""
    port = free_port()
    cmd = [
        str(Path(sys.executable).parent / "lerobot-layerroute-serve"),
        "--protocol",
        "starvla",
        "--checkpoint",
        str(checkpoint / "pretrained_model"),
        "--port",
        str(port),
        *extra,
    ]
    log = open(work / "serve.log", "w")  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=log, stderr=subprocess.STDOUT)
    proc.log = log  # type: ignore[attr-defined]
    return proc, port


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    proc.log.close()  # type: ignore[attr-defined]


#: RoboCasa-GR1's parts as StarVLA's ``PolicyWarper`` reads them, with their slices of the 44 values.
GR1_PARTS = {
    "left_arm": (0, 7),
    "right_arm": (22, 29),
    "left_hand": (7, 13),
    "right_hand": (29, 35),
    "waist": (41, 44),
}
#: The README's extra server flags per (benchmark, policy) for StarVLA's evaluators.
SERVE_FLAGS = {("robocasa_gr1", "pi05_layerroute"): ("--state-encoding", "sincos")}
SERVE_SEED = 0
MATCH_ATOL = 1e-5


def robocasa_observations(rng, batch: int, task: str) -> dict:
    """A batch of RoboCasa-GR1 observations as the simulator hands them to StarVLA's ``PolicyWarper``
    (per-part joint angles ``(B, 1, d)``, ``video.ego_view`` ``(B, 1, H, W, 3)``, the prompt)."""
    import numpy as np

    observations = {
        f"state.{k}": rng.uniform(-1.0, 1.0, (batch, 1, b - a)) for k, (a, b) in GR1_PARTS.items()
    }
    observations["video.ego_view"] = rng.integers(0, 256, (batch, 1, 256, 256, 3), dtype=np.uint8)
    observations["annotation.human.coarse_action"] = [task] * batch
    return observations


def in_process(served, raw_states=None):
    """A transport answering StarVLA requests by in-process inference with the request's group;
    ``raw_states``: the examples' raw 44-value states (RoboCasa-GR1), in place of what was sent."""

    def transport(vla_input: dict) -> dict:
        camera = served.camera_keys[0]
        observations = []
        for i, example in enumerate(vla_input["examples"]):
            observation = {camera: example["image"][0], "task": example["lang"]}
            if raw_states is not None:
                observation["observation.state"] = raw_states[i]
            observations.append(observation)
        groups = [served.resolve_norm_source(vla_input.get("unnorm_key"))] * len(observations)
        return {"status": "ok", "data": {"actions": served.infer_many(observations, groups).actions}}

    return transport


def _same(got: dict, want: dict, what: str) -> None:
    import numpy as np

    for key in want:
        error = float(np.max(np.abs(np.asarray(got[key], float) - np.asarray(want[key], float))))
        if not error <= MATCH_ATOL:
            raise PhaseError(f"{what}: {key} differs from in-process inference by {error:.3g}")


def eval_starvla_clients(
    benchmark: str, policy: str, checkpoint: Path, work: Path, tasks: Sequence[str]
) -> str:
    """StarVLA's own client flows against the server; the actions the client would hand the
    simulator must equal the same client fed by in-process inference (same group), to 1e-5."""
    import numpy as np

    from lerobot_layerroute.fixtures import starvla_clients as clients
    from lerobot_layerroute.serving import ServedPolicy
    from lerobot_layerroute.serving.inputs import InputOptions

    flags = SERVE_FLAGS.get((benchmark, policy), ())
    server, port = _serve(checkpoint, work, (*flags, "--seed", str(SERVE_SEED)))
    connection = None
    try:
        encoding = flags[1] if flags else "raw"
        local = ServedPolicy(
            checkpoint / "pretrained_model", seed=SERVE_SEED, inputs=InputOptions(state_encoding=encoding)
        )
        connection = clients.WebsocketClientPolicy(host="127.0.0.1", port=port, timeout=300)
        rng = np.random.default_rng(0)
        if benchmark == "simplerenv":
            for robot in ("widowx_bridge", "google_robot"):
                served = clients.ModelClient(connection.predict_action, policy_setup=robot)
                reference = clients.ModelClient(in_process(local), policy_setup=robot)
                for _ in range(2):
                    image = rng.integers(0, 256, (256, 320, 3), dtype=np.uint8)
                    got_raw, got = served.step(image, tasks[0])
                    want_raw, want = reference.step(image, tasks[0])
                    _same(got_raw, want_raw, robot)
                    _same(got, want, robot)
            return "widowx_bridge/oxe_bridge, google_robot/oxe_rt1 = in-process"
        observations = robocasa_observations(rng, batch=2, task=tasks[0])
        raw = np.zeros((2, 44), dtype=np.float32)
        for key, (a, b) in GR1_PARTS.items():
            raw[:, a:b] = observations[f"state.{key}"][:, 0]
        got = clients.PolicyWarper(connection.predict_action, unnorm_key="gr1").step(observations)["actions"]
        want = clients.PolicyWarper(in_process(local, raw), unnorm_key="gr1").step(observations)["actions"]
        values = np.concatenate([np.asarray(v) for v in got.values()], axis=-1)
        if values.shape[0] != 2 or values.shape[-1] != 29:
            raise PhaseError(f"PolicyWarper: expected 2 x 29 actions, got {values.shape}")
        _same(got, want, "PolicyWarper")
        return "PolicyWarper 2 x 29 (gr1) = in-process"
    except PhaseError:
        raise
    except Exception as e:  # a client's own error: the server's log names the cause
        raise PhaseError(f"{type(e).__name__}: {str(e)[:200]} (server log: {work / 'serve.log'})") from e
    finally:
        if connection is not None:
            connection.close()
        _stop(server)


# ----------------------------------------------------------------------------- main
def rehearse_one(benchmark: str, policy: str, work: Path, data: Data, tokenizers, size) -> Row:
    row = Row(run=f"{benchmark}/{policy}")
    run_work = work / f"{benchmark}_{policy}"
    run_work.mkdir(parents=True, exist_ok=True)
    phases: list[tuple[str, Callable[[], object]]] = []
    checkpoint: list[Path] = []
    flags = size_flags(policy, tokenizers, size["steps"])
    phases.append(
        (
            "train",
            lambda: checkpoint.append(
                train(benchmark, policy, run_work, data, flags, tokenizers["pi05_base"])
            ),
        )
    )
    if benchmark == "libero":
        phases.append(("eval", lambda: eval_libero(checkpoint[0], run_work, size)))
    else:
        phases.append(
            ("eval", lambda: eval_starvla_clients(benchmark, policy, checkpoint[0], run_work, data.tasks))
        )
    detail = ""
    try:
        for name, phase in phases:
            start = time.perf_counter()
            result = phase()
            row.seconds[name] = round(time.perf_counter() - start, 1)
            if name == "train":
                row.step = checkpoint_step(checkpoint[0])
                if row.step != size["steps"]:
                    raise PhaseError(f"resume: reached step {row.step}, expected {size['steps']}")
            else:
                detail = str(result)
        row.result = f"ok ({detail})"
    except PhaseError as e:
        row.result = str(e)
    except Exception as e:  # a bug of the rehearsal itself still gives its row
        row.result = f"{type(e).__name__}: {e}"[:300]
    return row


def print_table(rows: Sequence[Row], wall_s: float) -> None:
    width = max(len(r.run) for r in rows)
    print(f"\n{'run':<{width}}  step  result")
    for r in rows:
        print(f"{r.run:<{width}}  {r.step:>4}  {r.result}")
    print(f"wall time: {wall_s:.0f} s")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output_dir", type=Path, default=REPO / "outputs" / "rehearse")
    parser.add_argument("--size", choices=sorted(SIZES), default="full")
    parser.add_argument(
        "--runs", default="all", help="comma-separated BENCHMARK/POLICY (or BENCHMARK) to run; default all"
    )
    args = parser.parse_args(argv)
    size = SIZES[args.size]
    wanted = [
        (b, p)
        for b in BENCHMARKS
        for p in POLICIES
        if args.runs == "all" or any(w in (b, f"{b}/{p}") for w in args.runs.split(","))
    ]
    if not wanted:
        parser.error(f"--runs={args.runs} names no run (benchmarks {BENCHMARKS}, policies {POLICIES})")
    work = args.output_dir.resolve()
    work.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows: list[Row] = []
    datasets: dict[str, Data] = {}
    failed_data: dict[str, str] = {}
    for benchmark in dict.fromkeys(b for b, _ in wanted):
        try:
            datasets[benchmark] = build_data(benchmark, work, size)
        except PhaseError as e:
            failed_data[benchmark] = f"data: {e}"
    tasks = [t for d in datasets.values() for t in d.tasks]
    tokenizers = build_tokenizers(work, tasks or ["task"])
    for benchmark, policy in wanted:
        if benchmark in failed_data:
            rows.append(Row(run=f"{benchmark}/{policy}", result=failed_data[benchmark]))
            continue
        print(f"rehearse: {benchmark}/{policy} ...", flush=True)
        rows.append(rehearse_one(benchmark, policy, work, datasets[benchmark], tokenizers, size))
        print(f"rehearse: {rows[-1].run}: step {rows[-1].step}, {rows[-1].result}", flush=True)
    wall = time.perf_counter() - start
    (work / "rehearse.json").write_text(
        json.dumps({"size": args.size, "wall_s": round(wall, 1), "rows": [asdict(r) for r in rows]}, indent=2)
    )
    print_table(rows, wall)
    return 0 if all(r.result.startswith("ok") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
