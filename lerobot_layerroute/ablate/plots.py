"""The study's figures, drawn from the collected results (matplotlib, Agg).

* :func:`plot_variant_heatmap`: one figure per routed row, the depth distribution over the
  slots V1..V6 (rows) in each bin E1..L2 (columns) at the final checkpoint, averaged over
  seeds: all tasks, then one panel per task.
* :func:`plot_routing_over_training`: normalised entropy, MDS and the JS between tasks at every
  analysed checkpoint, one line per routed row (mean over seeds, the band spans the seeds).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_layerroute.diagnostics.plots import UNAVAILABLE_COLOR, UNAVAILABLE_HATCH, UNAVAILABLE_LABEL


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _matrix(dists: Mapping[str, Sequence[float]] | None, bins: Sequence[str]) -> np.ndarray | None:
    if not dists or any(b not in dists or dists[b] is None for b in bins):
        return None
    return np.stack([np.asarray(dists[b], dtype=float) for b in bins], axis=1)  # [slots, bins]


def _mask_unavailable(
    m: np.ndarray, support: Mapping[str, Sequence[int]] | None, bins: Sequence[str]
) -> np.ndarray:
    """NaN in the cells a bin cannot read (``bin_support``: pi0.5's causal memory), not 0.00."""
    if not support:
        return m
    out = np.full_like(m, np.nan)
    for j, b in enumerate(bins):
        readable = [int(k) for k in support.get(b, range(m.shape[0]))]
        out[readable, j] = m[readable, j]
    return out


def _final_summaries(row: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    routing = row.get("routing")
    if not routing:
        return []
    step = routing["final_step"]
    out = []
    for s in row["seeds"].values():
        summary = s["routing"].get(step) or s["routing"].get(str(step))
        if summary is not None:
            out.append(summary)
    return out


def plot_variant_heatmap(row: Mapping[str, Any], path: Path, policy: str = "") -> Path | None:
    """Heatmap of one routed row at its final checkpoint (None for rows without routing)."""
    summaries = _final_summaries(row)
    if not summaries:
        return None
    bins = summaries[0]["bin_names"]
    slots = summaries[0].get("slot_names") or [f"V{i + 1}" for i in range(6)]
    panels: list[tuple[str, np.ndarray]] = []
    agg = [m for m in (_matrix(s["bin_dist"], bins) for s in summaries) if m is not None]
    if agg:
        panels.append(("all tasks", np.mean(agg, axis=0)))
    for task in summaries[0].get("tasks", {}):
        mats = [_matrix((s.get("tasks", {}).get(task) or {}).get("depth"), bins) for s in summaries]
        mats = [m for m in mats if m is not None]
        if mats:
            panels.append((task, np.mean(mats, axis=0)))
    if not panels:
        return None
    support = summaries[0].get("bin_support")
    panels = [(title, _mask_unavailable(m, support, bins)) for title, m in panels]
    plt = _pyplot()
    vmax = max(max(float(np.nanmax(m)) for _, m in panels if np.isfinite(m).any()), 1e-6)
    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels) + 1.2, 3.0), squeeze=False)
    image = None
    for ax, (title, m) in zip(axes[0], panels):
        cmap = plt.get_cmap("viridis").with_extremes(bad=UNAVAILABLE_COLOR)
        image = ax.imshow(
            np.ma.masked_invalid(m), cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto", origin="lower"
        )
        ax.set_xticks(range(len(bins)), bins, fontsize=7)
        ax.set_yticks(range(len(slots)), slots, fontsize=7)
        ax.set_title(title, fontsize=8)
        for (i, j), v in np.ndenumerate(m):
            if np.isnan(v):  # unavailable: hatched, "n/a"
                ax.add_patch(
                    plt.Rectangle(
                        (j - 0.5, i - 0.5), 1, 1, fill=False, hatch=UNAVAILABLE_HATCH, edgecolor="0.6", lw=0
                    )
                )
                ax.text(j, i, UNAVAILABLE_LABEL, ha="center", va="center", fontsize=5, color="0.3")
                continue
            ax.text(
                j, i, f"{v:.2f}", ha="center", va="center", fontsize=5, color="w" if v < vmax / 2 else "k"
            )
    fig.colorbar(image, ax=axes[0].tolist(), fraction=0.03)
    seeds = len(summaries)
    fig.suptitle(
        f"{row['label']} ({policy}): depth weights at step {row['routing']['final_step']}, mean of {seeds} seed(s)",
        fontsize=9,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_routing_over_training(rows: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """Entropy, MDS and JS between tasks over the analysed checkpoints (None: nothing analysed)."""
    routed = [r for r in rows if r.get("routing")]
    if not routed:
        return None
    plt = _pyplot()
    panels = [
        ("mean_normalized_entropy", "normalised entropy"),
        ("mds", "MDS (change from init)"),
        ("mds_raw", "MDS (raw)"),
        ("task_js", "JS between tasks"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.2))
    for k, row in enumerate(routed):
        steps = sorted({int(step) for s in row["seeds"].values() for step in s["routing"]})
        for ax, (metric, _) in zip(axes, panels):
            per_step = []
            for step in steps:
                vals = []
                for s in row["seeds"].values():
                    summary = s["routing"].get(step) or s["routing"].get(str(step))
                    if summary is not None and summary.get(metric) is not None:
                        vals.append(float(summary[metric]))
                per_step.append(vals)
            xs = [st for st, v in zip(steps, per_step) if v]
            if not xs:
                continue
            vs = [v for v in per_step if v]
            mean = [float(np.mean(v)) for v in vs]
            ax.plot(xs, mean, marker="o", ms=3, color=f"C{k}", label=row["label"])
            ax.fill_between(xs, [min(v) for v in vs], [max(v) for v in vs], color=f"C{k}", alpha=0.2, lw=0)
    for ax, (_, title) in zip(axes, panels):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("training step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Routing over training (mean over seeds; band: min to max)", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
