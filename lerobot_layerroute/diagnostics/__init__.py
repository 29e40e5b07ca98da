"""Routing diagnostics of §6 "Layer-Routing Analysis" (plain numpy + matplotlib).

These modules import neither LeRobot nor torch themselves (torch tensors are accepted and
converted); pi0.5 slot labels reuse :mod:`lerobot_layerroute.routing.memory`. Typical use::

    from lerobot_layerroute.diagnostics import (
        aggregate_routing, starvla_layout, weights_from_recorder, plot_routing_heatmap,
    )

    weights = {suite: weights_from_recorder(rec) for suite, rec in recorders.items()}
    report = aggregate_routing(weights, starvla_layout())
    print(report.summary())
    plot_routing_heatmap(report, "outputs/routing_heatmap.png")

Logs are natural: entropies and JS divergences are in nats. The report's headline deficit,
normalised entropy and JS/MDS are measured against uniform routing over the candidates
available in each bin (0 / 1 / 0 for an untrained policy of either type; exactly the paper's
``1 - H / log 6`` and MDS for StarVLA); ``*_k6`` and ``*_raw`` keep the paper's fixed-K
formula as is (see :data:`METRIC_DEFINITIONS`).
"""

from .bins import (
    BIN_NAMES,
    GROUPS,
    NUM_SLOTS,
    SLOT_NAMES,
    STARVLA_BINS,
    BinLayout,
    as_layout,
    consecutive_bins,
    layout_from_routing,
    pi05_layout,
    pi05_site_slots,
    starvla_layout,
    to_slots,
)
from .plots import (
    plot_entropy_over_training,
    plot_routing_heatmap,
    plot_site_diagnostics,
    plot_suite_heatmaps,
    suite_subtitle,
)
from .report import (
    METRIC_DEFINITIONS,
    SUITE_METRICS,
    MetricMargin,
    RoutingReport,
    aggregate_routing,
    training_curve,
    weights_from_recorder,
)
from .stats import (
    DEEP_SLOTS,
    GROUP_PAIRS,
    MIDDLE_SLOTS,
    SHALLOW_SLOTS,
    deep_mass,
    entropy,
    entropy_deficit,
    expected_layer_index,
    js_divergence,
    kl_divergence,
    mds,
    mds_from_pairwise,
    mean_distribution_separation,
    middle_mass,
    normalize,
    normalized_entropy,
    pairwise_js,
    shallow_mass,
    slot_mass,
)

__all__ = [
    "BIN_NAMES",
    "DEEP_SLOTS",
    "GROUPS",
    "GROUP_PAIRS",
    "METRIC_DEFINITIONS",
    "MIDDLE_SLOTS",
    "NUM_SLOTS",
    "SHALLOW_SLOTS",
    "SLOT_NAMES",
    "STARVLA_BINS",
    "SUITE_METRICS",
    "BinLayout",
    "MetricMargin",
    "RoutingReport",
    "aggregate_routing",
    "as_layout",
    "consecutive_bins",
    "deep_mass",
    "entropy",
    "entropy_deficit",
    "expected_layer_index",
    "js_divergence",
    "kl_divergence",
    "layout_from_routing",
    "mds",
    "mds_from_pairwise",
    "mean_distribution_separation",
    "middle_mass",
    "normalize",
    "normalized_entropy",
    "pairwise_js",
    "pi05_layout",
    "pi05_site_slots",
    "plot_entropy_over_training",
    "plot_routing_heatmap",
    "plot_site_diagnostics",
    "plot_suite_heatmaps",
    "shallow_mass",
    "slot_mass",
    "starvla_layout",
    "suite_subtitle",
    "to_slots",
    "training_curve",
    "weights_from_recorder",
]
