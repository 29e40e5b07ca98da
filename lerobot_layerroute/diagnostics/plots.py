"""Figures of §6 "Routing Diagnostics" (matplotlib, Agg canvas).

Figures are drawn on :class:`matplotlib.figure.Figure` with an explicit Agg canvas, so no
pyplot state or global backend is touched. Each function writes one PNG (parent folders are
created) and returns its path. Sizes are ``figsize * dpi`` exactly (no tight bbox).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from .report import MetricMargin, RoutingReport
from .stats import as_array

#: Short labels of the suite metrics used in subtitles.
METRIC_LABELS: dict[str, str] = {
    "shallow_mass": "shallow-mass",
    "middle_mass": "middle-mass",
    "deep_mass": "deep-mass",
    "expected_layer": "expected-layer",
    "normalized_entropy": "norm.-entropy",
}

#: Metrics a suite panel may be titled with by default (those the paper reports).
SUBTITLE_METRICS: tuple[str, ...] = ("shallow_mass", "middle_mass", "expected_layer", "normalized_entropy")


def _save(fig: Figure, path: str | Path, dpi: int) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi, format="png")
    return path


#: How a cell a bin cannot read is drawn: grey, hatched, labelled (issue 22: not a measured 0.00).
UNAVAILABLE_COLOR = "0.85"
UNAVAILABLE_HATCH = "///"
UNAVAILABLE_LABEL = "n/a"


def draw_heatmap(ax: Any, matrix: np.ndarray, cols: Sequence[str], rows: Sequence[str], vmax: float) -> Any:
    """Annotated heatmap; NaN cells (unavailable: no site of the bin can read the slot) are
    drawn grey and hatched with the label ``n/a`` instead of a value."""
    unavailable = np.isnan(matrix)
    cmap = colormaps["viridis"].with_extremes(bad=UNAVAILABLE_COLOR)
    im = ax.imshow(np.ma.masked_invalid(matrix), cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto")
    ax.set_xticks(range(len(cols)), labels=list(cols))
    ax.set_yticks(range(len(rows)), labels=list(rows))
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            if unavailable[i, j]:
                ax.add_patch(
                    Rectangle(
                        (j - 0.5, i - 0.5), 1, 1, fill=False, hatch=UNAVAILABLE_HATCH, edgecolor="0.6", lw=0
                    )
                )
                ax.text(j, i, UNAVAILABLE_LABEL, ha="center", va="center", fontsize=7, color="0.3")
                continue
            v = matrix[i, j]
            color = "black" if v > 0.6 * vmax else "white"
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7, color=color)
    return im


def _vmax(*matrices: np.ndarray) -> float:
    return max(max(float(np.nanmax(m)) if np.isfinite(m).any() else 0.0 for m in matrices), 1e-6)


def _mds_label(report: RoutingReport) -> str:
    """``"MDS 0.205"`` where uniform routing has MDS 0 (StarVLA), else raw and at-init values."""
    if abs(report.mds_at_init or 0.0) < 1e-12:
        return f"MDS {report.mds_raw:.3f}"
    return f"MDS {report.mds_raw:.3f}, {report.mds_at_init:.3f} at init"


def plot_routing_heatmap(
    report: RoutingReport, path: str | Path, title: str | None = None, dpi: int = 120
) -> Path:
    """Aggregate heatmap (Fig. 4): rows V1..V6, columns E1..L2, annotated weights, colorbar;
    cells a bin cannot read (:meth:`RoutingReport.heatmap`) are hatched ``n/a``."""
    matrix = report.heatmap()
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    im = draw_heatmap(ax, matrix, report.bin_names, report.slot_names, vmax=_vmax(matrix))
    ax.set_xlabel("router bin")
    ax.set_ylabel("VLM layer")
    if title is None:
        title = f"Routing over VLM layers ({_mds_label(report)})" if report.mds is not None else "Routing"
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label=r"mean routing weight $\bar\alpha_n^{(b)}$")
    fig.tight_layout()
    return _save(fig, path, dpi)


def _pick_metric(metrics: Mapping[str, MetricMargin], num_slots: int) -> str:
    """The metric a suite stands out on most: most positive bins, then the largest mean
    margin relative to the metric's range (masses and normalised entropy 1, D ``K - 1``)."""

    def key(name: str) -> tuple[int, float]:
        mm = metrics[name]
        scale = (num_slots - 1) if name == "expected_layer" else 1.0
        margin = mm.mean_margin
        return (mm.positive_bins, margin / scale if np.isfinite(margin) else -np.inf)

    return max((m for m in SUBTITLE_METRICS if m in metrics), key=key)


def suite_subtitle(report: RoutingReport, suite: str, metric: str | None = None) -> str:
    """``"<suite>\\n<metric> margin +0.211 (6/6)"`` (no margin line with a single suite)."""
    if len(report.suites) < 2:
        return suite
    metrics = report.suite_metrics[suite]
    metric = metric or _pick_metric(metrics, len(report.slot_names))
    mm = metrics[metric]
    return f"{suite}\n{METRIC_LABELS.get(metric, metric)} margin {mm.mean_margin:+.3f} ({mm.fraction})"


def plot_suite_heatmaps(
    report: RoutingReport,
    path: str | Path,
    metrics: Mapping[str, str] | None = None,
    dpi: int = 120,
) -> Path:
    """One heatmap panel per suite (Fig. 5), sharing a colour scale and one colorbar.

    Subtitles give the suite's mean margin against the other suites and its positive-bin
    count; ``metrics`` picks the metric per suite (e.g. ``{"spatial": "shallow_mass"}``),
    otherwise the one the suite stands out on most is shown.
    """
    metrics = dict(metrics or {})
    n = len(report.suites)
    vmax = _vmax(*(report.heatmap(u) for u in report.suites))
    fig = Figure(figsize=(3.2 * n + 1.0, 3.8))
    axes = [fig.add_subplot(1, n, i + 1) for i in range(n)]
    im = None
    for i, (ax, u) in enumerate(zip(axes, report.suites)):
        im = draw_heatmap(ax, report.heatmap(u), report.bin_names, report.slot_names, vmax=vmax)
        ax.set_title(suite_subtitle(report, u, metrics.get(u)), fontsize=9)
        ax.set_xlabel("router bin")
        if i == 0:
            ax.set_ylabel("VLM layer")
    fig.tight_layout(rect=(0.0, 0.0, 0.92, 1.0))
    cax = fig.add_axes((0.93, 0.15, 0.015, 0.7))
    fig.colorbar(im, cax=cax, label="mean routing weight")
    return _save(fig, path, dpi)


def plot_entropy_over_training(
    steps: Sequence[float],
    normalized_entropy: Any,
    path: str | Path,
    deficit: Any | None = None,
    late_window: tuple[float, float] | None = None,
    dpi: int = 120,
) -> Path:
    """Normalised entropy and deficit over training steps (Fig. 2).

    Pass the reports' headline values (:func:`~.report.training_curve`: ``H / H_init``,
    which is the paper's ``H / log K`` for StarVLA) or the fixed-K ones (``*_k6``).

    ``normalized_entropy`` is ``[T]`` (e.g. the mean over bins) or ``[T, bins]``; for the
    latter the line is the mean over bins and the band its min..max across bins.
    ``deficit`` defaults to ``1 - normalized_entropy``. ``late_window=(start, end)`` shades a
    step range (the paper's late-training window).
    """
    x = as_array(steps)
    ne = as_array(normalized_entropy)
    if ne.ndim == 1:
        ne = ne[:, None]
    if ne.ndim != 2 or ne.shape[0] != x.shape[0]:
        raise ValueError(f"normalized_entropy must be [T] or [T, bins] with T={x.shape[0]}, got {ne.shape}.")
    de = 1.0 - ne if deficit is None else as_array(deficit)
    if de.ndim == 1:
        de = de[:, None]
    if de.shape[0] != x.shape[0]:
        raise ValueError(f"deficit must have T={x.shape[0]} rows, got {de.shape}.")

    fig = Figure(figsize=(6.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    for values, label, color in (
        (ne, r"normalized entropy $H/\log K$", "C0"),
        (de, r"deficit $\Delta_H$", "C3"),
    ):
        ax.plot(x, values.mean(axis=1), marker="o", ms=3, color=color, label=label)
        if values.shape[1] > 1:
            ax.fill_between(x, values.min(axis=1), values.max(axis=1), color=color, alpha=0.2, lw=0)
    if late_window is not None:
        ax.axvspan(late_window[0], late_window[1], color="grey", alpha=0.15, lw=0, label="late window")
    ax.set_xlabel("training step")
    ax.set_ylabel("value")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    ax.set_title("Routing selectivity over training", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_site_diagnostics(report: RoutingReport, path: str | Path, dpi: int = 120) -> Path:
    """Fig. 3: bin deficits with group means (top) and pairwise group JS with the MDS (bottom).

    The top panel shows the deficit against initialisation (``bin_deficit``; the paper's
    ``1 - H / log 6`` for StarVLA) and, where some bin cannot read every slot (pi0.5), the
    fixed-K deficit ``bin_deficit_k6`` as hollow markers. The bottom panel shows the JS of
    the routing (bars) next to its value at initialisation (black ticks, 0 for StarVLA);
    the legend gives the MDS and its change from initialisation.
    """
    fig = Figure(figsize=(5.5, 5.0))
    top = fig.add_subplot(2, 1, 1)
    xs = np.arange(len(report.bin_names))
    top.plot(
        xs, [report.bin_deficit[b] for b in report.bin_names], "o", color="C0", label="bin, against init"
    )
    if not report.full_support and report.bin_deficit_k6:
        top.plot(
            xs,
            [report.bin_deficit_k6[b] for b in report.bin_names],
            "o",
            mfc="none",
            color="C7",
            label="bin, fixed K=6",
        )
        top.legend(fontsize=7)
    index = {b: i for i, b in enumerate(report.bin_names)}
    for g, members in report.groups.items():
        cx = float(np.mean([index[b] for b in members]))
        top.plot([cx], [report.group_mean_deficit[g]], "D", color="C3", ms=7)
        top.annotate(
            f"{g} {report.group_mean_deficit[g]:.3f}",
            (cx, report.group_mean_deficit[g]),
            textcoords="offset points",
            xytext=(0, 6),
            ha="center",
            fontsize=7,
        )
    top.set_xticks(xs, labels=report.bin_names)
    top.set_ylabel(r"deficit $\Delta_H$")
    top.grid(alpha=0.3)
    bottom = fig.add_subplot(2, 1, 2)
    names = list(report.pairwise_js_raw)
    if names:
        xs = np.arange(len(names))
        bottom.bar(xs, [report.pairwise_js_raw[k] for k in names], color="C2")
        if any(abs(report.pairwise_js_at_init[k]) > 1e-12 for k in names):
            bottom.plot(
                xs,
                [report.pairwise_js_at_init[k] for k in names],
                "_",
                color="k",
                ms=30,
                mew=2,
                label="at init",
            )
        bottom.set_xticks(xs, labels=names)
        if report.mds is not None:
            label = _mds_label(report)
            if abs(report.mds_at_init or 0.0) >= 1e-12:
                label += f" (change {report.mds:+.3f})"
            bottom.axhline(report.mds_raw, ls="--", color="k", label=label)
        bottom.legend(fontsize=8)
    bottom.set_ylabel("JS (nats)")
    bottom.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path, dpi)
