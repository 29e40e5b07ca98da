"""What an output folder was prepared from, so that running the command again is well defined.

``meta/layerroute_prepare.json`` holds the source folder, a fingerprint of its files (every path and
size, and the bytes of its ``meta/`` files), the flags that change the output, and the summary. A
second run with the same source and flags finds it and leaves the folder as it is; anything else in
a non-empty output folder is refused unless ``--overwrite=true``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

RECORD = "meta/layerroute_prepare.json"
TOOL = "lerobot-layerroute-prepare"


def source_fingerprint(root: Path) -> str:
    """SHA-256 over every file's relative path and size, and the contents of ``meta/``."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        relative = path.relative_to(root).as_posix()
        digest.update(f"{relative}\0{path.stat().st_size}\0".encode())
        if relative.startswith("meta/"):
            digest.update(path.read_bytes())
    return digest.hexdigest()


def make_record(source: Path, options: dict, fingerprint: str, summary: dict) -> dict:
    return {
        "tool": TOOL,
        "source": str(source),
        "source_fingerprint": fingerprint,
        "options": options,
        "summary": summary,
    }


def write_record(root: Path, record: dict) -> None:
    (root / RECORD).write_text(json.dumps(record, indent=2) + "\n")


def read_record(root: Path) -> dict | None:
    path = root / RECORD
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def same_preparation(record: dict | None, source: Path, options: dict, fingerprint: str) -> bool:
    return (
        record is not None
        and record.get("tool") == TOOL
        and record.get("source") == str(source)
        and record.get("options") == options
        and record.get("source_fingerprint") == fingerprint
    )
