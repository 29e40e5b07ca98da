"""Where a mixture's sources are: names, directories and sampling probabilities settled, and
each source's LeRobot metadata read (``--dataset.root`` is the base directory of the sources: a
source without ``root`` is read from ``DIR/<repo_id>``, a relative ``root`` from ``DIR/<root>``;
without ``--dataset.root``: the LeRobot cache / the Hub, and ``root`` as given).

Whether downloads are allowed is :func:`lerobot_layerroute.hub_offline`'s answer (the package's one
reading of ``HF_HUB_OFFLINE``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ... import hub_offline
from ..errors import DatasetUnavailableError
from .checks import check_format
from .spec import MixtureConfig, MixtureError, MixtureSourceConfig


@dataclass(frozen=True)
class ResolvedSource:
    """A source with its name, directory and sampling probability settled."""

    index: int
    name: str
    repo_id: str
    root: Path | None
    weight: float
    probability: float
    rename_map: dict[str, str]
    episodes: list[int] | None
    revision: str | None
    cameras: list[str] | None = None
    task_from: str | None = None
    #: The statistics group (``stats_group``, default ``name``).
    stats_group: str = ""

    @property
    def label(self) -> str:
        """How errors name the source."""
        return f"Mixture source {self.name!r} ({self.root or self.repo_id})"


def _default_name(src: MixtureSourceConfig) -> str:
    return Path(src.root).name if src.root else src.repo_id.rstrip("/").split("/")[-1]


def resolve_sources(mixture: MixtureConfig, base_root: str | Path | None) -> list[ResolvedSource]:
    """Names, directories and probabilities of the sources (no I/O)."""
    total = sum(s.weight for s in mixture.sources)
    out = []
    for i, src in enumerate(mixture.sources):
        name = src.name or _default_name(src)
        if not name or "/" in name:
            raise MixtureError(
                f"Mixture source {i} ({src.repo_id}): name {name!r} must be non-empty, without '/'."
            )
        group = name if src.stats_group is None else src.stats_group
        if not group or "/" in group:
            raise MixtureError(
                f"Mixture source {name!r}: stats_group {group!r} must be non-empty, without '/' "
                "(it keys the checkpoint's statistics)."
            )
        if src.root is not None:
            root = Path(src.root)
            if not root.is_absolute() and base_root is not None:
                root = Path(base_root) / root
        else:
            root = Path(base_root) / src.repo_id if base_root is not None else None
        out.append(
            ResolvedSource(
                index=i,
                name=name,
                repo_id=src.repo_id,
                root=root,
                weight=float(src.weight),
                probability=float(src.weight) / total,
                rename_map=dict(src.rename_map),
                episodes=None if src.episodes is None else list(src.episodes),
                revision=src.revision,
                cameras=None if src.cameras is None else list(src.cameras),
                task_from=src.task_from,
                stats_group=group,
            )
        )
    names = [s.name for s in out]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise MixtureError(
            f"Mixture sources share the name(s) {duplicates}; give each source its own `name:` "
            "(names key the sampling shares and, without stats_group, the statistics)."
        )
    return out


def load_source_metadata(src: ResolvedSource):
    """The source's ``LeRobotDatasetMetadata`` (downloads ``meta/`` unless offline); a local folder
    in another layout (v2.0 / v2.1) is :class:`~..errors.DatasetFormatError` with its conversion command."""
    from lerobot.datasets import LeRobotDatasetMetadata

    if src.root is not None:
        check_format(src.label, src.root)
    try:
        return LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)
    except Exception as e:  # hub errors, FileNotFoundError, ... depending on the case
        where = f"root {src.root}" if src.root else "the LeRobot cache ($HF_LEROBOT_HOME)"
        raise DatasetUnavailableError(
            f"Mixture source {src.name!r} ({src.repo_id}) is not available ({where} holds no "
            f"meta/info.json for it{' and HF_HUB_OFFLINE=1 forbids downloading it' if hub_offline() else ''}). "
            f"({type(e).__name__}: {e})"
        ) from e
