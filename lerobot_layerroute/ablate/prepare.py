"""What a ``--preset`` study builds before its first run: the tiny tokenizer and the recorded dataset.

Both go under ``<output_dir>/data`` and are built only when missing (:mod:`.presets` holds the
settings; a dataset of the user's, ``--dataset.root`` elsewhere, is left alone).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from .config import AblateConfig, data_dir, preset_of, tokenizer_dir
from .plan import console_script
from .presets import instructions, tiny_tokenizer


def record_command(cfg: AblateConfig) -> list[str]:
    """The ``lerobot-layerroute-record`` command line of the preset's dataset."""
    preset = preset_of(cfg)
    return [
        console_script("lerobot-layerroute-record"),
        f"--env.task={','.join(cfg.tasks)}",
        *(preset.record if preset is not None else ()),
        f"--root={cfg.dataset.root}",
        f"--repo_id={cfg.dataset.repo_id}",
        f"--num_episodes={cfg.record_episodes}",
        "--seed=0",
        "--image_format=image",
    ]


def _build_tokenizer(cfg: AblateConfig, tok: Path) -> None:
    import lerobot_layerroute.fixtures as fixtures

    spec = tiny_tokenizer(preset_of(cfg), cfg.policy)
    getattr(fixtures, spec.builder)(tok, **{spec.texts_arg: instructions()}, **dict(spec.options))


def prepare(cfg: AblateConfig, env: dict[str, str], log: Callable[[str], None]) -> None:
    """Build the tokenizer and record the dataset of the preset when they are missing."""
    preset = preset_of(cfg)
    if preset is None:
        return
    tok = tokenizer_dir(cfg)
    if cfg.dry_run:
        log(f"[ablate] (dry run) tokenizer: {tok}{' (exists)' if tok.is_dir() else ' (to build)'}")
    elif not (tok / "tokenizer_config.json").is_file() and not (tok / "preprocessor_config.json").is_file():
        log(f"[ablate] building the local tokenizer in {tok}")
        if tok.exists():
            shutil.rmtree(tok)
        _build_tokenizer(cfg, tok)
    root = Path(cfg.dataset.root) if cfg.dataset.root is not None else None
    if root is None or root != data_dir(cfg) / preset.dataset_dir:
        return  # a dataset of the user's
    cmd = record_command(cfg)
    if (root / "meta" / "info.json").is_file():
        return
    if cfg.dry_run:
        log("[ablate] (dry run) record the dataset:\n  $ " + " ".join(cmd))
        return
    if root.exists():
        shutil.rmtree(root)  # an interrupted recording
    root.parent.mkdir(parents=True, exist_ok=True)
    log_path = data_dir(cfg) / "record.log"
    log(f"[ablate] recording {cfg.record_episodes} expert episodes of each of {', '.join(cfg.tasks)}")
    log("  $ " + " ".join(cmd) + f"\n  (log: {log_path})")
    with open(log_path, "w") as out:
        rc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, check=False).returncode
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(True)[-15:])
        print(tail, file=sys.stderr)
        raise RuntimeError(f"lerobot-layerroute-record failed (exit {rc}); full log: {log_path}")
