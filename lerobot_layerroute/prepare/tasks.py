"""Each frame's task text: from the annotation column ``meta/modality.json`` names (GR00T), else
``task_index`` (issue 20).

GR00T keeps the prompt as an int64 index into ``meta/tasks.jsonl`` in an annotation column
(``annotation.human.coarse_action``; ``modality.json`` maps the annotation name to its column with
``original_key``), with ``tasks.jsonl`` index 0 the empty string and every ``task_index`` 0: read
through ``task_index`` such a folder trains on an empty prompt. The output's ``task_index`` is the
chosen column's task; an empty task on any frame is an error naming the episode.

The output task table holds the tasks the kept frames use (the chosen column and the other
annotation columns), in the source's index order; the annotation columns are renumbered into it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import PrepareError
from .layout import MODALITY, TASKS, SourceLayout

TASK_INDEX = "task_index"
ANNOTATION_PREFIX = "annotation."
#: Annotation names that hold the language prompt, best first (GR00T's names).
PROMPT_ANNOTATIONS = ("human.coarse_action", "human.action.task_description", "human.task_description")


@dataclass(frozen=True)
class TaskSource:
    """The column each frame's task is read from, and where that choice came from."""

    column: str
    origin: str

    def __str__(self) -> str:
        return f"{self.column} ({self.origin})"


def annotation_columns(layout: SourceLayout) -> dict[str, str]:
    """``meta/modality.json`` annotation name -> its data column (``original_key`` or ``annotation.<name>``)."""
    annotations = (layout.modality or {}).get("annotation") or {}
    return {
        name: (spec or {}).get("original_key") or f"{ANNOTATION_PREFIX}{name}"
        for name, spec in annotations.items()
    }


def choose_task_source(layout: SourceLayout, task_from: str | None) -> TaskSource:
    """``--task_from`` if given, else the prompt annotation ``meta/modality.json`` names, else ``task_index``."""
    annotations = annotation_columns(layout)
    if task_from is not None:
        if task_from == TASK_INDEX:
            return TaskSource(TASK_INDEX, "--task_from")
        if task_from in annotations:
            return TaskSource(annotations[task_from], f"--task_from, {MODALITY} annotation {task_from!r}")
        if task_from in annotations.values() or task_from in layout.features:
            return TaskSource(task_from, "--task_from")
        choices = [TASK_INDEX, *annotations, *(c for c in annotations.values() if c not in annotations)]
        raise PrepareError(
            f"--task_from={task_from!r} is neither task_index nor an annotation of {layout.root / MODALITY} "
            f"or a feature of meta/info.json; choices: {', '.join(choices)}."
        )
    if not annotations:
        return TaskSource(TASK_INDEX, "no annotation in meta/modality.json" if layout.modality else "default")
    for name in PROMPT_ANNOTATIONS:
        if name in annotations:
            return TaskSource(annotations[name], f"{MODALITY} annotation {name!r}")
    if len(annotations) == 1:
        name = next(iter(annotations))
        return TaskSource(annotations[name], f"{MODALITY} annotation {name!r}")
    raise PrepareError(
        f"{layout.root / MODALITY} names several annotations ({', '.join(annotations)}) and none of them is a "
        f"known prompt annotation ({', '.join(PROMPT_ANNOTATIONS)}); pass --task_from=NAME (or task_index)."
    )


def _column_ids(table, column: str) -> np.ndarray:
    return np.asarray(table.column(column).to_numpy(zero_copy_only=False)).reshape(-1).astype(np.int64)


def frame_task_ids(
    layout: SourceLayout, table, episode: dict, source: TaskSource, data_file: str
) -> np.ndarray:
    """Each frame's source task index (into ``meta/tasks.jsonl``); an unknown or empty task is an error."""
    index = int(episode["episode_index"])
    if source.column in table.column_names:
        ids = _column_ids(table, source.column)
    elif source.column == TASK_INDEX and len(episode.get("tasks") or []) == 1:
        by_text = {text: i for i, text in layout.tasks.items()}
        text = episode["tasks"][0]
        if text not in by_text:
            raise PrepareError(
                f"{layout.root}: episode {index} ({data_file}): its task {text!r} is not in {layout.root / TASKS}."
            )
        ids = np.full(table.num_rows, by_text[text], dtype=np.int64)
    else:
        raise PrepareError(
            f"{layout.root}: episode {index} ({data_file}) has no column {source.column!r} ({source.origin}) and it cannot be "
            f"rebuilt{' (meta/episodes.jsonl does not give the episode exactly one task)' if source.column == TASK_INDEX else ''}."
        )
    unknown = sorted(set(ids.tolist()) - set(layout.tasks))
    if unknown:
        raise PrepareError(
            f"{layout.root}: episode {index} ({data_file}): {source.column} holds {unknown[:5]}, not in {layout.root / TASKS}."
        )
    empty = [i for i in np.unique(ids).tolist() if not layout.tasks[i].strip()]
    if empty:
        count = int(np.isin(ids, empty).sum())
        raise PrepareError(
            f"{layout.root}: episode {index} ({data_file}): {count} of {len(ids)} frames have an empty task "
            f"({source.column} = {empty[0]}, which is {layout.tasks[empty[0]]!r} in {TASKS}; task from "
            f"{source.origin}).{_hint(layout, table, source)}"
        )
    return ids


def _hint(layout: SourceLayout, table, source: TaskSource) -> str:
    others = [c for c in table.column_names if c.startswith(ANNOTATION_PREFIX) and c != source.column]
    if source.column == TASK_INDEX and others:
        return f" The prompt may be in {', '.join(others)}: pass --task_from=COLUMN."
    return " Fix the episode's task, or leave it out of the source folder."


def annotation_ids(layout: SourceLayout, table, source: TaskSource) -> dict[str, np.ndarray]:
    """The other ``meta/modality.json`` annotation columns of ``table`` (also indices into tasks.jsonl)."""
    return {
        column: _column_ids(table, column)
        for column in annotation_columns(layout).values()
        if column != source.column and column in table.column_names
    }


@dataclass
class TaskTable:
    """The output's tasks (new index -> text) and the source -> output index map."""

    strings: list[str]
    old_to_new: dict[int, int]

    def remap(self, ids: np.ndarray) -> np.ndarray:
        lookup = np.vectorize(self.old_to_new.__getitem__, otypes=[np.int64])
        return lookup(ids) if ids.size else ids.astype(np.int64)


def build_task_table(layout: SourceLayout, used: set[int]) -> TaskTable:
    """The used source tasks in source index order, renumbered from 0."""
    unknown = sorted(used - set(layout.tasks))
    if unknown:
        raise PrepareError(
            f"{layout.root / TASKS} has no task with index {unknown[:5]} (used by an annotation column)."
        )
    ordered = sorted(used)
    return TaskTable(
        strings=[layout.tasks[i] for i in ordered], old_to_new={old: new for new, old in enumerate(ordered)}
    )
