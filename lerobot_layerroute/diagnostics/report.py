"""Aggregate routing report of §6 "Routing Diagnostics" (plain numpy).

Pipeline (App. "Routing Diagnostics"), for router weights ``weights[suite][site]`` of shape
``[N, K_site]``:

1. per site: map candidates onto the slots V1..V6 (:func:`~.bins.to_slots`; identity for
   StarVLA) and average over the ``N`` samples;
2. per suite and bin: the arithmetic mean of the bin's site distributions, renormalised
   (``alpha^(u,b)``);
3. per bin: the equal-weight mean over suites, renormalised (``alpha^(b)``), with its
   entropy (nats), normalised entropy and deficit;
4. per group (early / middle / late): the mean of its bins' distributions, its pairwise
   Jensen-Shannon divergences (nats) and their mean, the MDS;
5. per suite: shallow (V1+V2), middle (V3+V4) and deep (V5+V6) mass, expected layer index
   ``D = sum_n n alpha_n`` and normalised entropy in each bin, each against the mean of the
   *other* suites: the per-bin margin, its mean over bins and the number of bins with a
   positive margin (the paper's "6/6").

**Measured against initialisation.** Each bin is measured against uniform routing over the
candidates available in it (:meth:`~.bins.BinLayout.uniform_dist`, ``bin_dist_at_init``:
what the zero-initialised routers give). The headline ``bin_normalized_entropy`` is
``H(alpha^(b)) / H(bin_dist_at_init)`` and ``bin_deficit`` one minus it; the headline
``pairwise_js`` / ``mds`` are the change from their value at initialisation. An untrained
checkpoint of either policy therefore reads deficit 0, normalised entropy 1 and MDS 0. For
StarVLA every site sees all six slots, ``bin_dist_at_init`` is uniform and all of this is
exactly the paper's ``1 - H / log 6`` and MDS. pi0.5's causal memory gives early sites
fewer candidates: the paper's fixed-``K = 6`` formula (kept as ``*_k6``) and the raw JS/MDS
(``*_raw``) then read large at initialisation, measuring causal availability rather than
learned selectivity. A bin with a single readable slot (E1 and E2 of the tiny pi0.5) has no
choice: normalised entropy 1 and deficit 0 by definition, and it is left out of every mean
(``bins_with_choice``). See :data:`METRIC_DEFINITIONS`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .bins import BinLayout, as_layout, to_slots
from .stats import (
    GROUP_PAIRS,
    NO_CHOICE_ENTROPY,
    as_array,
    check_distribution,
    deep_mass,
    entropy,
    entropy_deficit,
    expected_layer_index,
    js_divergence,
    mds_from_pairwise,
    middle_mass,
    normalize,
    normalized_entropy,
    shallow_mass,
)

#: Per-suite statistics compared against the other suites, with the function computing each.
SUITE_METRICS: dict[str, Any] = {
    "shallow_mass": shallow_mass,
    "middle_mass": middle_mass,
    "deep_mass": deep_mass,
    "expected_layer": expected_layer_index,
    "normalized_entropy": normalized_entropy,
}

#: Suite metrics evaluated against the bin's distribution at initialisation
#: (``fn(p, bin_dist_at_init[b])``, see :func:`~.stats.normalized_entropy`).
REFERENCED_SUITE_METRICS: frozenset[str] = frozenset({"normalized_entropy"})

#: What each quantity of :class:`RoutingReport` (and its JSON, key ``"definitions"``) is.
METRIC_DEFINITIONS: dict[str, str] = {
    "bin_dist_at_init": "slot distribution of the bin when every site routes uniformly over its own "
    "candidates (the routers at initialisation); uniform over V1..V6 for StarVLA",
    "bin_normalized_entropy": "H(bin_dist) / H(bin_dist_at_init): entropy against uniform routing over the "
    "candidates available in the bin; 1 at initialisation; StarVLA: H / log 6 (the paper); 1 for a bin "
    "with a single readable slot",
    "bin_deficit": "1 - bin_normalized_entropy: 0 at initialisation; StarVLA: 1 - H / log 6 (the paper)",
    "bins_with_choice": "bins with at least two readable slots; the means below average over these only",
    "mean_normalized_entropy": "mean of bin_normalized_entropy over bins_with_choice (1 if there are none)",
    "mean_deficit": "mean of bin_deficit over bins_with_choice (0 if there are none)",
    "bin_normalized_entropy_k6": "the paper's H / log K with K = 6 slots in every bin; for pi0.5 it also "
    "counts causal availability (below 1 at initialisation)",
    "bin_deficit_k6": "1 - bin_normalized_entropy_k6 (the paper's formula applied as is)",
    "mean_normalized_entropy_k6": "mean of bin_normalized_entropy_k6 over all bins",
    "mean_deficit_k6": "mean of bin_deficit_k6 over all bins",
    "bin_deficit_on_support": "1 - H / log |bin_support| (0 for a single readable slot)",
    "group_deficit": "1 - H(group_dist) / H(group_dist_at_init)",
    "group_deficit_k6": "1 - H(group_dist) / log 6",
    "group_mean_deficit": "mean of bin_deficit over the group's bins_with_choice (0 if none)",
    "group_mean_deficit_k6": "mean of bin_deficit_k6 over the group's bins",
    "pairwise_js_raw": "JS divergence (nats) between the group distributions (the paper's JS)",
    "pairwise_js_at_init": "the same JS for the groups of bin_dist_at_init (0 for StarVLA)",
    "pairwise_js": "pairwise_js_raw - pairwise_js_at_init: 0 at initialisation; StarVLA: the paper's JS",
    "mds_raw": "mean of pairwise_js_raw (the paper's MDS formula)",
    "mds_at_init": "mean of pairwise_js_at_init (0 for StarVLA)",
    "mds": "mds_raw - mds_at_init (= mean of pairwise_js): 0 at initialisation; StarVLA: the paper's MDS",
    "suite normalized_entropy": "H(alpha^(u,b)) / H(bin_dist_at_init), as bin_normalized_entropy",
}


def _mean_over(values: Mapping[str, float], keys: Sequence[str], default: float) -> float:
    """Mean of ``values[k]`` over ``keys``; ``default`` when ``keys`` is empty."""
    return float(np.mean([values[k] for k in keys])) if keys else default


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


@dataclass
class MetricMargin:
    """One suite's statistic per bin against the mean of the other suites.

    ``margins[b] = values[b] - reference[b]``; with a single suite there is no reference and
    the margins are NaN (``positive_bins`` 0).
    """

    metric: str
    values: dict[str, float]
    reference: dict[str, float]
    margins: dict[str, float]

    @property
    def num_bins(self) -> int:
        return len(self.values)

    @property
    def mean_value(self) -> float:
        return float(np.mean(list(self.values.values())))

    @property
    def mean_reference(self) -> float:
        return float(np.mean(list(self.reference.values())))

    @property
    def mean_margin(self) -> float:
        """Margin averaged over bins (the paper's "exceeding ... by 0.504 on average")."""
        return float(np.mean(list(self.margins.values())))

    @property
    def positive_bins(self) -> int:
        return sum(1 for m in self.margins.values() if m > 0)

    @property
    def fraction(self) -> str:
        """``"6/6"``-style count of bins with a positive margin."""
        return f"{self.positive_bins}/{self.num_bins}"

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(
            {
                "metric": self.metric,
                "values": self.values,
                "reference": self.reference,
                "margins": self.margins,
                "mean_value": self.mean_value,
                "mean_reference": self.mean_reference,
                "mean_margin": self.mean_margin,
                "positive_bins": self.positive_bins,
                "num_bins": self.num_bins,
                "fraction": self.fraction,
            }
        )


@dataclass
class RoutingReport:
    """Everything the routing figures and paragraphs of §6 are computed from."""

    layout: str
    suites: list[str]
    bin_names: list[str]
    slot_names: list[str]
    groups: dict[str, tuple[str, ...]]
    #: Samples per suite and site (rows of the weight arrays).
    num_samples: dict[str, dict[int, int]]
    #: Per-suite bin distributions alpha^(u,b) over the slots.
    suite_bin_dist: dict[str, dict[str, np.ndarray]]
    #: Equal-weight suite mean alpha^(b), renormalised.
    bin_dist: dict[str, np.ndarray]
    bin_entropy: dict[str, float]
    #: ``H / H(bin_dist_at_init)``: against uniform routing over the bin's available candidates.
    bin_normalized_entropy: dict[str, float]
    #: ``1 - bin_normalized_entropy`` (0 at initialisation; StarVLA: the paper's ``1 - H / log 6``).
    bin_deficit: dict[str, float]
    #: Slots readable by some site of the bin (all six for StarVLA; fewer in early pi0.5 bins).
    bin_support: dict[str, list[int]]
    #: The bin under uniform routing over each site's candidates (the routers at initialisation).
    bin_dist_at_init: dict[str, np.ndarray] = field(default_factory=dict)
    bin_entropy_at_init: dict[str, float] = field(default_factory=dict)
    #: The paper's fixed ``H / log 6`` and ``1 - H / log 6`` (for pi0.5 this also counts the
    #: causal availability of the slots: below 1 / above 0 at initialisation).
    bin_normalized_entropy_k6: dict[str, float] = field(default_factory=dict)
    bin_deficit_k6: dict[str, float] = field(default_factory=dict)
    #: ``1 - H / log |support|`` (0 for a single readable slot): selectivity among the slots a
    #: bin can read at all; equals ``bin_deficit`` when every slot is readable.
    bin_deficit_on_support: dict[str, float] = field(default_factory=dict)
    #: Group distributions (mean of the group's bin distributions), renormalised.
    group_dist: dict[str, np.ndarray] = field(default_factory=dict)
    group_dist_at_init: dict[str, np.ndarray] = field(default_factory=dict)
    #: Deficit of each group *distribution*, against its value at initialisation / fixed K = 6.
    group_deficit: dict[str, float] = field(default_factory=dict)
    group_deficit_k6: dict[str, float] = field(default_factory=dict)
    #: Mean of the group's *bin-level* deficits over its bins with a choice (the diamonds of
    #: Fig. 3: 0.126/0.205/0.253); ``_k6``: of the fixed-K deficits over all its bins.
    group_mean_deficit: dict[str, float] = field(default_factory=dict)
    group_mean_deficit_k6: dict[str, float] = field(default_factory=dict)
    #: JS divergence (nats) per group pair, keyed "early-middle", "early-late", "middle-late":
    #: ``_raw`` of the routing (the paper's), ``_at_init`` of uniform routing over the
    #: available candidates, and the headline ``pairwise_js`` = raw - at init.
    pairwise_js: dict[str, float] = field(default_factory=dict)
    pairwise_js_raw: dict[str, float] = field(default_factory=dict)
    pairwise_js_at_init: dict[str, float] = field(default_factory=dict)
    #: ``mds = mds_raw - mds_at_init`` (0 at initialisation; StarVLA: ``mds_at_init = 0``).
    mds: float | None = None
    mds_raw: float | None = None
    mds_at_init: float | None = None
    #: suite -> metric -> margin against the other suites.
    suite_metrics: dict[str, dict[str, MetricMargin]] = field(default_factory=dict)
    entropy_reference: str = "mean"

    @property
    def bins_with_choice(self) -> list[str]:
        """Bins with at least two readable slots (all six bins for StarVLA); the means use these."""
        return [b for b in self.bin_names if self.bin_entropy_at_init.get(b, 1.0) > NO_CHOICE_ENTROPY]

    @property
    def mean_normalized_entropy(self) -> float:
        """Mean over :attr:`bins_with_choice` of ``H / H(bin_dist_at_init)`` (the paper: 1.000 -> 0.805)."""
        return _mean_over(self.bin_normalized_entropy, self.bins_with_choice, 1.0)

    @property
    def mean_deficit(self) -> float:
        """``1 - mean_normalized_entropy``: 0 at initialisation (the paper: 0.195)."""
        return _mean_over(self.bin_deficit, self.bins_with_choice, 0.0)

    @property
    def mean_normalized_entropy_k6(self) -> float:
        """The paper's formula as is: mean over all bins of ``H / log 6``."""
        return _mean_over(self.bin_normalized_entropy_k6, self.bin_names, 1.0)

    @property
    def mean_deficit_k6(self) -> float:
        """The paper's formula as is: mean over all bins of ``1 - H / log 6``."""
        return _mean_over(self.bin_deficit_k6, self.bin_names, 0.0)

    @property
    def full_support(self) -> bool:
        """Whether every bin can read every slot (StarVLA): the ``_k6`` / ``_raw`` values then
        equal the headline ones."""
        return all(len(self.bin_support[b]) == len(self.slot_names) for b in self.bin_names)

    def matrix(self, suite: str | None = None) -> np.ndarray:
        """``[slots, bins]`` matrix (rows V1..V6, columns E1..L2) of the aggregate or a suite."""
        dists = self.bin_dist if suite is None else self.suite_bin_dist[suite]
        return np.stack([dists[b] for b in self.bin_names], axis=1)

    def availability(self) -> np.ndarray:
        """``[slots, bins]`` booleans: the cells some site of the bin can read (:attr:`bin_support`)."""
        out = np.zeros((len(self.slot_names), len(self.bin_names)), dtype=bool)
        for j, b in enumerate(self.bin_names):
            out[list(self.bin_support[b]), j] = True
        return out

    def heatmap(self, suite: str | None = None) -> np.ndarray:
        """:meth:`matrix` with the cells no site of the bin can read as NaN (unavailable, not 0.00)."""
        return np.where(self.availability(), self.matrix(suite), np.nan)

    def heatmap_csv(self, suite: str | None = None) -> str:
        """The :meth:`heatmap` as CSV: a header of bins, one row per slot, ``nan`` where unavailable."""
        rows = [",".join(["slot", *self.bin_names])]
        for name, values in zip(self.slot_names, self.heatmap(suite)):
            rows.append(",".join([name, *("nan" if np.isnan(v) else f"{v:.6f}" for v in values)]))
        return "\n".join(rows) + "\n"

    def margin(self, suite: str, metric: str) -> MetricMargin:
        return self.suite_metrics[suite][metric]

    @property
    def normalized_entropy_margin(self) -> dict[str, float]:
        """Per suite: mean over bins of its normalised-entropy margin (the paper: Long +0.081)."""
        return {u: self.suite_metrics[u]["normalized_entropy"].mean_margin for u in self.suites}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as lists, NaN as ``None``)."""
        return _jsonable(
            {
                "layout": self.layout,
                "log_base": "e",
                "suites": self.suites,
                "bin_names": self.bin_names,
                "slot_names": self.slot_names,
                "groups": {g: list(b) for g, b in self.groups.items()},
                "num_samples": self.num_samples,
                "suite_bin_dist": self.suite_bin_dist,
                "bin_dist": self.bin_dist,
                "bin_entropy": self.bin_entropy,
                "bin_normalized_entropy": self.bin_normalized_entropy,
                "bin_deficit": self.bin_deficit,
                "bin_support": self.bin_support,
                # [slots][bins], None where the bin cannot read the slot (not a measured 0).
                "heatmap": self.heatmap(),
                "suite_heatmaps": {u: self.heatmap(u) for u in self.suites},
                "bin_dist_at_init": self.bin_dist_at_init,
                "bin_entropy_at_init": self.bin_entropy_at_init,
                "bins_with_choice": self.bins_with_choice,
                "mean_normalized_entropy": self.mean_normalized_entropy,
                "mean_deficit": self.mean_deficit,
                "bin_normalized_entropy_k6": self.bin_normalized_entropy_k6,
                "bin_deficit_k6": self.bin_deficit_k6,
                "mean_normalized_entropy_k6": self.mean_normalized_entropy_k6,
                "mean_deficit_k6": self.mean_deficit_k6,
                "bin_deficit_on_support": self.bin_deficit_on_support,
                "group_dist": self.group_dist,
                "group_dist_at_init": self.group_dist_at_init,
                "group_deficit": self.group_deficit,
                "group_deficit_k6": self.group_deficit_k6,
                "group_mean_deficit": self.group_mean_deficit,
                "group_mean_deficit_k6": self.group_mean_deficit_k6,
                "pairwise_js": self.pairwise_js,
                "pairwise_js_raw": self.pairwise_js_raw,
                "pairwise_js_at_init": self.pairwise_js_at_init,
                "mds": self.mds,
                "mds_raw": self.mds_raw,
                "mds_at_init": self.mds_at_init,
                "entropy_reference": self.entropy_reference,
                "suite_metrics": {
                    u: {m: mm.to_dict() for m, mm in metrics.items()}
                    for u, metrics in self.suite_metrics.items()
                },
                "definitions": METRIC_DEFINITIONS,
            }
        )

    def summary(self) -> str:
        """A few human-readable lines with the paper's headline numbers."""

        def signed(v: float) -> str:  # no "-0.000" from rounding noise around 0
            return f"{v if abs(v) >= 5e-4 else 0.0:+.3f}"

        def per_bin(values: Mapping[str, float]) -> str:
            return ", ".join(f"{b} {values[b]:.3f}" for b in self.bin_names)

        choice = self.bins_with_choice
        if self.full_support:
            scope = f"every bin reads all {len(self.slot_names)} slots: the paper's 1 - H/log {len(self.slot_names)}"
        else:
            forced = [b for b in self.bin_names if b not in choice]
            scope = f"against uniform routing over each bin's available candidates, {len(choice)}/{len(self.bin_names)} bins"
            if forced:
                scope += f"; {', '.join(forced)}: one readable slot, no choice"
        lines = [
            f"layout={self.layout or '?'} suites={', '.join(self.suites)}",
            f"mean normalized entropy {self.mean_normalized_entropy:.3f}, mean deficit {self.mean_deficit:.3f} "
            f"({scope})",
            "bin deficit: " + per_bin(self.bin_deficit),
        ]
        if not self.full_support:
            k = len(self.slot_names)
            lines.append(
                f"fixed K={k} (paper's formula as is, counts causal availability): mean normalized entropy "
                f"{self.mean_normalized_entropy_k6:.3f}, mean deficit {self.mean_deficit_k6:.3f}; "
                "bin deficit: " + per_bin(self.bin_deficit_k6)
            )
        if self.group_mean_deficit:
            lines.append(
                "group mean deficit: " + ", ".join(f"{g} {v:.3f}" for g, v in self.group_mean_deficit.items())
            )
        if self.pairwise_js:
            if self.full_support:
                js = ", ".join(f"{k} {v:.3f}" for k, v in self.pairwise_js.items())
                lines.append(f"JS (nats): {js}; MDS {self.mds:.3f}")
            else:
                js = ", ".join(f"{k} {signed(v)}" for k, v in self.pairwise_js.items())
                lines.append(
                    f"JS (nats) change from initialisation: {js}; MDS {signed(self.mds)} "
                    f"(raw {self.mds_raw:.3f}, at initialisation {self.mds_at_init:.3f})"
                )
        if len(self.suites) > 1:
            for u in self.suites:
                parts = [
                    f"{m} {mm.mean_margin:+.3f} ({mm.fraction})" for m, mm in self.suite_metrics[u].items()
                ]
                lines.append(f"{u}: " + ", ".join(parts))
        return "\n".join(lines)


def _site_weights(suite_weights: Mapping[Any, Any]) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    for site, w in suite_weights.items():
        arr = as_array(w)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ValueError(f"Site {site}: expected weights [N, K] with N >= 1, got shape {arr.shape}.")
        out[int(site)] = check_distribution(arr)
    return out


def aggregate_routing(
    weights: Mapping[str, Mapping[Any, Any]],
    bins: BinLayout | Mapping[str, Sequence[int]],
    slots: Mapping[int, Sequence[int]] | None = None,
    entropy_reference: Literal["mean", "distribution"] = "mean",
) -> RoutingReport:
    """Build the :class:`RoutingReport` from router weights per suite and site.

    Every bin is also computed under uniform routing over each site's recorded candidates
    (``bin_dist_at_init``); the headline normalised entropy, deficit, JS and MDS are measured
    against it (module docstring, :data:`METRIC_DEFINITIONS`).

    Args:
        weights: ``{suite: {site: weights [N, K_site]}}`` (numpy or torch; a ``[K]`` vector is
            one sample); sites are keyed as in ``bins`` (StarVLA: zero-based DiT block).
        bins: a :class:`~.bins.BinLayout` (e.g. :func:`~.bins.starvla_layout`,
            :func:`~.bins.pi05_layout`) or a plain ``{bin: sites}`` mapping.
        slots: per-site slot label of each candidate, overriding/adding to the layout's;
            needed for sites whose candidate count is not six.
        entropy_reference: the normalised-entropy margin compares a suite's value with the
            mean of the other suites' values (``"mean"``, like every other metric) or with the
            normalised entropy of the mean of their distributions (``"distribution"``). The
            linear metrics (masses, expected layer) are the same either way.
    """
    if entropy_reference not in ("mean", "distribution"):
        raise ValueError(f"entropy_reference must be 'mean' or 'distribution', got {entropy_reference!r}.")
    layout = as_layout(bins, slots)
    if not weights:
        raise ValueError("aggregate_routing() needs weights of at least one suite.")
    suites = [str(u) for u in weights]
    bin_names = layout.bin_names

    suite_bin: dict[str, dict[str, np.ndarray]] = {}
    num_samples: dict[str, dict[int, int]] = {}
    candidates: dict[int, int] = {}
    for u, raw in zip(suites, weights.values()):
        site_w = _site_weights(raw)
        missing = [s for s in layout.sites if s not in site_w]
        if missing:
            raise ValueError(f"Suite {u!r} has no weights for sites {missing} (has {sorted(site_w)}).")
        for s in layout.sites:
            k = candidates.setdefault(s, int(site_w[s].shape[1]))
            if k != site_w[s].shape[1]:
                raise ValueError(f"Site {s} has {site_w[s].shape[1]} candidates in suite {u!r}, {k} before.")
        num_samples[u] = {s: int(site_w[s].shape[0]) for s in layout.sites}
        suite_bin[u] = {}
        for b in bin_names:
            site_dists = [
                to_slots(site_w[s], layout.site_slots(s, site_w[s].shape[1]), layout.num_slots).mean(axis=0)
                for s in layout.bins[b]
            ]
            suite_bin[u][b] = normalize(np.mean(site_dists, axis=0))

    bin_dist = {b: normalize(np.mean([suite_bin[u][b] for u in suites], axis=0)) for b in bin_names}
    # Uniform routing over each site's candidates (the recorded counts, checked above).
    init = {b: layout.uniform_dist(b, candidates) for b in bin_names}
    report = RoutingReport(
        layout=layout.name,
        suites=suites,
        bin_names=bin_names,
        slot_names=layout.slot_names,
        groups=dict(layout.groups),
        num_samples=num_samples,
        suite_bin_dist=suite_bin,
        bin_dist=bin_dist,
        bin_entropy={b: float(entropy(p)) for b, p in bin_dist.items()},
        bin_normalized_entropy={b: float(normalized_entropy(p, init[b])) for b, p in bin_dist.items()},
        bin_deficit={b: float(entropy_deficit(p, init[b])) for b, p in bin_dist.items()},
        bin_support={b: layout.bin_support(b) for b in bin_names},
        bin_dist_at_init=init,
        bin_entropy_at_init={b: float(entropy(p)) for b, p in init.items()},
        bin_normalized_entropy_k6={b: float(normalized_entropy(p)) for b, p in bin_dist.items()},
        bin_deficit_k6={b: float(entropy_deficit(p)) for b, p in bin_dist.items()},
        entropy_reference=entropy_reference,
    )
    for b in bin_names:
        k = len(report.bin_support[b])
        report.bin_deficit_on_support[b] = 0.0 if k < 2 else 1.0 - report.bin_entropy[b] / math.log(k)

    if layout.groups:
        choice = set(report.bins_with_choice)
        for g, members in layout.groups.items():
            report.group_dist[g] = normalize(np.mean([bin_dist[b] for b in members], axis=0))
            report.group_dist_at_init[g] = normalize(np.mean([init[b] for b in members], axis=0))
            report.group_deficit[g] = float(
                entropy_deficit(report.group_dist[g], report.group_dist_at_init[g])
            )
            report.group_deficit_k6[g] = float(entropy_deficit(report.group_dist[g]))
            report.group_mean_deficit[g] = _mean_over(
                report.bin_deficit, [b for b in members if b in choice], 0.0
            )
            report.group_mean_deficit_k6[g] = _mean_over(report.bin_deficit_k6, members, 0.0)
        pairs = [(a, b) for a, b in GROUP_PAIRS if a in report.group_dist and b in report.group_dist]
        if not pairs:  # custom group names: every pair in order
            names = list(report.group_dist)
            pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
        for a, b in pairs:
            key = f"{a}-{b}"
            report.pairwise_js_raw[key] = float(js_divergence(report.group_dist[a], report.group_dist[b]))
            report.pairwise_js_at_init[key] = float(
                js_divergence(report.group_dist_at_init[a], report.group_dist_at_init[b])
            )
            report.pairwise_js[key] = report.pairwise_js_raw[key] - report.pairwise_js_at_init[key]
        if report.pairwise_js:
            report.mds_raw = mds_from_pairwise(report.pairwise_js_raw.values())
            report.mds_at_init = mds_from_pairwise(report.pairwise_js_at_init.values())
            report.mds = report.mds_raw - report.mds_at_init

    def value(metric: str, p: np.ndarray, b: str) -> float:
        fn = SUITE_METRICS[metric]
        return float(fn(p, init[b]) if metric in REFERENCED_SUITE_METRICS else fn(p))

    report.suite_metrics = {u: {} for u in suites}
    for metric in SUITE_METRICS:
        values = {u: {b: value(metric, suite_bin[u][b], b) for b in bin_names} for u in suites}
        for u in suites:
            others = [v for v in suites if v != u]
            reference: dict[str, float] = {}
            for b in bin_names:
                if not others:
                    reference[b] = math.nan
                elif metric == "normalized_entropy" and entropy_reference == "distribution":
                    mix = normalize(np.mean([suite_bin[v][b] for v in others], axis=0))
                    reference[b] = value(metric, mix, b)
                else:
                    reference[b] = float(np.mean([values[v][b] for v in others]))
            margins = {b: values[u][b] - reference[b] for b in bin_names}
            report.suite_metrics[u][metric] = MetricMargin(metric, values[u], reference, margins)
    return report


def weights_from_recorder(recorder: Any, site_ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
    """Router weights of a :class:`~lerobot_layerroute.routing.RoutingRecorder`, per site.

    Concatenates ``alpha[site]`` (``[B, K_site]``) over ``recorder.passes`` along the sample
    axis, giving ``{site: [sum_B, K_site]}`` for :func:`aggregate_routing`. Also accepts a
    plain sequence of passes. ``site_ids`` keeps only those sites (each must be recorded).
    """
    passes = getattr(recorder, "passes", recorder)
    chunks: dict[int, list[np.ndarray]] = {}
    for p in passes:
        for site, alpha in p.alpha.items():
            arr = as_array(alpha)
            arr = arr.reshape(-1, arr.shape[-1])
            chunks.setdefault(int(site), []).append(arr)
    if site_ids is not None:
        wanted = [int(s) for s in site_ids]
        missing = [s for s in wanted if s not in chunks]
        if missing:
            raise KeyError(f"Sites {missing} were never recorded (recorded: {sorted(chunks)}).")
        chunks = {s: chunks[s] for s in wanted}
    out: dict[int, np.ndarray] = {}
    for site, parts in sorted(chunks.items()):
        widths = {a.shape[-1] for a in parts}
        if len(widths) != 1:
            raise ValueError(f"Site {site} was recorded with different candidate counts {sorted(widths)}.")
        out[site] = np.concatenate(parts, axis=0)
    return out


def training_curve(reports: Mapping[int, RoutingReport]) -> dict[str, np.ndarray]:
    """Per-bin normalised entropy and deficit over training steps, for the entropy plot.

    Returns ``steps [T]`` (sorted) and ``normalized_entropy`` / ``deficit`` of shape
    ``[T, bins]`` (against initialisation, the reports' headline values), plus the paper's
    fixed-K ``normalized_entropy_k6`` / ``deficit_k6``.
    """
    steps = sorted(reports)
    if not steps:
        raise ValueError("training_curve() needs at least one report.")
    bins = reports[steps[0]].bin_names
    ne = np.array([[reports[t].bin_normalized_entropy[b] for b in bins] for t in steps])
    ne6 = np.array([[reports[t].bin_normalized_entropy_k6[b] for b in bins] for t in steps])
    return {
        "steps": np.array(steps),
        "normalized_entropy": ne,
        "deficit": 1.0 - ne,
        "normalized_entropy_k6": ne6,
        "deficit_k6": 1.0 - ne6,
    }
