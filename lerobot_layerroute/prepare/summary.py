"""The summary printed at the end of a run (and kept in the output's record)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass
class PrepareSummary:
    """Episodes, frames, cameras, dtypes and tasks of a prepared folder, and what changed on the way."""

    input_dir: str
    output_dir: str
    source_version: str
    episodes: int
    frames: int
    cameras: dict[str, str]
    dtypes: dict[str, str]
    task_source: str
    tasks: int
    task_table: int
    dropped_cameras: list[str] = field(default_factory=list)
    cast_to_float32: list[str] = field(default_factory=list)
    rebuilt_columns: list[str] = field(default_factory=list)
    added_columns: list[str] = field(default_factory=list)
    dropped_columns: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    up_to_date: bool = False

    def to_dict(self) -> dict:
        """The summary without the run's own facts (time, up to date), as the record keeps it."""
        d = dataclasses.asdict(self)
        d.pop("seconds")
        d.pop("up_to_date")
        return d

    @classmethod
    def from_dict(cls, data: dict, **overrides) -> PrepareSummary:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{**{k: v for k, v in data.items() if k in names}, **overrides})

    def lines(self) -> list[str]:
        head = (
            "up to date (same source and flags), nothing done" if self.up_to_date else f"{self.seconds:.1f} s"
        )
        out = [
            f"{self.input_dir} ({self.source_version}) -> {self.output_dir} (v3.0): {head}",
            f"  episodes: {self.episodes}, frames: {self.frames}",
            "  cameras: " + (", ".join(f"{k} {v}" for k, v in self.cameras.items()) or "none"),
            "  features: " + ", ".join(f"{k} {v}" for k, v in self.dtypes.items()),
            f"  tasks: {self.tasks} (from {self.task_source}); task table: {self.task_table}",
        ]
        optional = (
            ("cameras left out", self.dropped_cameras),
            ("float64 stored as float32", self.cast_to_float32),
            ("columns rebuilt", self.rebuilt_columns),
            ("columns declared", self.added_columns),
            ("columns dropped", self.dropped_columns),
        )
        out += [f"  {label}: {', '.join(values)}" for label, values in optional if values]
        if self.skipped:
            out.append(f"  episodes left out (--skip_broken): {len(self.skipped)}")
            out += [f"    {s}" for s in self.skipped]
        return out

    def __str__(self) -> str:
        return "\n".join(self.lines())
