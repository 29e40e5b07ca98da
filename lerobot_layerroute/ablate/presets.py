"""``--preset=fetch_tiny``: the ablation study that runs on a CPU (``make study``), as data.

Three Fetch tasks with scripted experts (Reach, Push, PickAndPlace), each with its own
instruction, recorded into one dataset by ``lerobot-layerroute-record --env.task=A,B,C`` (the
states zero-padded to the largest, ``--env.state_pad_to``), and a tiny policy with a local
tokenizer, both built under ``<output_dir>/data`` when missing; the policy settings are the
demo's (:mod:`lerobot_layerroute.demo`: chunk 5, 3 actions executed, lr 1e-3, the Fetch state
without its velocity terms, one torch thread per process).

A :class:`Preset` is plain data (issue 22): its study flags are placed *before* the command
line's, so every one of them can be overridden (``--steps=300``, ``--seeds=7``,
``--dataset.repo_id=...``); :func:`~.config.apply_preset` fills the rest into a config and
:mod:`.prepare` builds the tokenizer and records the dataset. This module imports nothing
of the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: The one preset of ``make study``.
FETCH_TINY = "fetch_tiny"

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")
FETCH_REPO_ID = "local/fetch3"

#: Budget of ``make study``: components x 2 seeds, two runs at a time with one thread each: 8
#: trainings of 1000 steps of 32, 24 evaluations of 20 episodes, the analyses of every 250-step
#: checkpoint, 40 recorded episodes per task (measured wall time: README "Ablations").
FETCH_TINY_STUDY = [
    "--env.type=gymnasium_robotics",
    f"--env.tasks={','.join(FETCH_TASKS)}",
    "--long_task=FetchPickAndPlace-v4",
    "--seeds=7,42",
    "--data_seed=0",  # one data order for both seeds
    "--steps=1000",
    "--batch_size=32",
    "--save_freq=250",
    "--eval_episodes=20",
    "--eval_batch_size=5",
    "--analysis_samples=96",
    "--record_episodes=40",
    "--jobs=2",
    "--num_threads=1",
]
#: ``lerobot-layerroute-record`` settings: the demo's slow, slightly noisy expert (0.5: every
#: Push / PickAndPlace attempt succeeds within the 50-step limit).
FETCH_RECORD = ["--env.state_velocities=false", "--max_speed=0.5", "--noise=0.05", "--post_success_steps=3"]
#: The demo's policy and optimiser settings (``lerobot_layerroute.demo.DEFAULTS``).
TINY_TRAIN = [
    "--policy.preset=tiny",
    "--policy.chunk_size=5",
    "--policy.n_action_steps=3",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.optimizer_lr=1e-3",
    "--wandb.enable=false",
    "--num_workers=0",
    "--log_freq=50",
    "--trainer.progress_bar=false",
]
#: Synchronous envs: on a CPU, async workers only add start-up time (38 s vs 89 s for 20 episodes).
TINY_EVAL = ["--policy.device=cpu", "--env.state_velocities=false", "--eval.use_async_envs=false"]
TINY_ANALYZE = ["--device=cpu"]


@dataclass(frozen=True)
class TinyTokenizer:
    """The local tokenizer a policy type trains with at ``--policy.preset=tiny``.

    ``builder``: the :mod:`lerobot_layerroute.fixtures` function that writes it
    (``build_tiny_tokenizer`` or ``build_tiny_qwen3_vl``), called as
    ``builder(directory, **{texts_arg: instructions}, **options)``; ``directory``: its folder
    under the preset's data; ``train``: further training flags it needs.
    """

    builder: str
    directory: str
    train: tuple[str, ...] = ()
    texts_arg: str = "texts"
    options: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class Preset:
    """A study preset: its flags, pass-through defaults, tokenizers and recorded dataset."""

    name: str
    study: tuple[str, ...]
    train: tuple[str, ...]
    eval: tuple[str, ...]
    analyze: tuple[str, ...]
    #: Policy type -> its tiny tokenizer (a type missing here is refused by name).
    tokenizers: dict[str, TinyTokenizer] = field(default_factory=dict)
    #: The recorded dataset: its repo id, its folder under ``<output_dir>/data`` and the
    #: ``lerobot-layerroute-record`` flags.
    repo_id: str = FETCH_REPO_ID
    dataset_dir: str = "fetch3"
    record: tuple[str, ...] = ()


PRESETS: dict[str, Preset] = {
    FETCH_TINY: Preset(
        name=FETCH_TINY,
        study=tuple(FETCH_TINY_STUDY),
        train=tuple(TINY_TRAIN),
        eval=tuple(TINY_EVAL),
        analyze=tuple(TINY_ANALYZE),
        tokenizers={
            "pi05_layerroute": TinyTokenizer(
                "build_tiny_tokenizer", "tokenizer", ("--policy.tokenizer_max_length=32",)
            ),
            "starvla_layerroute": TinyTokenizer(
                "build_tiny_qwen3_vl", "qwen3_vl", texts_arg="vocab_texts", options=(("save_weights", False),)
            ),
        },
        record=tuple(FETCH_RECORD),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset ``name`` (``--preset``), or a ``ValueError`` naming the choices."""
    if name not in PRESETS:
        raise ValueError(f"--preset={name!r}; expected one of {', '.join(PRESETS)}.")
    return PRESETS[name]


def preset_study_defaults(preset: str) -> list[str]:
    return list(get_preset(preset).study)


def tiny_tokenizer(preset: Preset, policy: str) -> TinyTokenizer:
    """The tokenizer ``policy`` trains with in ``preset`` (a clear error for another type)."""
    if policy not in preset.tokenizers:
        raise ValueError(
            f"--preset={preset.name} has no tiny tokenizer for --policy={policy}; it covers "
            f"{', '.join(preset.tokenizers)} (give --train.policy.tokenizer_name and --dataset.* instead)."
        )
    return preset.tokenizers[policy]


def instructions() -> list[str]:
    """Every gymnasium-robotics instruction (the tokenizer's vocabulary)."""
    from lerobot_layerroute.envs.tasks import TASKS

    return sorted({spec.instruction for spec in TASKS.values()})
