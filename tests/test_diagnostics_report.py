"""Bins, slot mapping and the aggregate routing report (§6, App. "Routing Diagnostics")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from lerobot_layerroute.diagnostics import (
    BIN_NAMES,
    GROUPS,
    STARVLA_BINS,
    BinLayout,
    aggregate_routing,
    consecutive_bins,
    pi05_layout,
    pi05_site_slots,
    starvla_layout,
    to_slots,
    training_curve,
    weights_from_recorder,
)
from lerobot_layerroute.routing import RoutingRecorder, boundary_slot, online_causal_boundaries

STARVLA_SITES = list(range(0, 36, 2))

#: The paper's pi0.5 memory (App. Table 8), written out independently of the package.
PI05_STORED_LAYERS = (2, 5, 8, 11, 14, 17)


def _hand_entropy(p) -> float:
    return -sum(x * math.log(x) for x in p if x > 0)


def _hand_kl(p, q) -> float:
    return sum(x * math.log(x / y) for x, y in zip(p, q) if x > 0)


def _hand_js(p, q) -> float:
    m = [(a + b) / 2 for a, b in zip(p, q)]
    return 0.5 * _hand_kl(p, m) + 0.5 * _hand_kl(q, m)


def _random_weights(seed: int, suites=("spatial", "object", "goal", "long"), n=(4, 7, 3, 5)):
    rng = np.random.default_rng(seed)
    return {
        u: {s: rng.dirichlet(np.ones(6) * 0.5, size=n_u) for s in STARVLA_SITES} for u, n_u in zip(suites, n)
    }


def test_starvla_bins_layout() -> None:
    assert list(STARVLA_BINS) == ["E1", "E2", "M1", "M2", "L1", "L2"] == list(BIN_NAMES)
    sites = [s for b in STARVLA_BINS.values() for s in b]
    assert sites == STARVLA_SITES  # 18 cross-attention sites, even zero-based DiT blocks 0..34
    assert all(len(b) == 3 for b in STARVLA_BINS.values())
    assert STARVLA_BINS["E1"] == (0, 2, 4) and STARVLA_BINS["L2"] == (30, 32, 34)
    assert GROUPS == {"early": ("E1", "E2"), "middle": ("M1", "M2"), "late": ("L1", "L2")}
    layout = starvla_layout()
    assert layout.sites == STARVLA_SITES and layout.slots == {}
    assert layout.site_slots(10, 6) == (0, 1, 2, 3, 4, 5)
    with pytest.raises(ValueError, match="slot"):
        layout.site_slots(10, 4)


def test_pi05_layout_bins_and_mixed_k_slots() -> None:
    layout = pi05_layout(PI05_STORED_LAYERS, 18)
    assert layout.bins == {n: (3 * i, 3 * i + 1, 3 * i + 2) for i, n in enumerate(BIN_NAMES)}
    stored = [2, 5, 8, 11, 14, 17]
    slots = pi05_site_slots(stored, 18)
    for s in range(18):
        assert slots[s] == tuple(boundary_slot(stored, h) for h in online_causal_boundaries(stored, s))
    assert [len(slots[s]) for s in range(18)] == [1, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5, 6, 6]
    assert slots[0] == (0,) and slots[17] == (0, 1, 2, 3, 4, 5)
    assert layout.bin_support("E1") == [0] and layout.bin_support("L2") == list(range(6))


def test_to_slots_adds_shared_slots_and_keeps_mass() -> None:
    w = np.array([[0.2, 0.3, 0.5], [0.6, 0.1, 0.3]])
    out = to_slots(w, [0, 0, 3])
    np.testing.assert_allclose(out, [[0.5, 0, 0, 0.5, 0, 0], [0.7, 0, 0, 0.3, 0, 0]])
    np.testing.assert_allclose(out.sum(-1), 1.0)
    with pytest.raises(ValueError, match="slot labels"):
        to_slots(w, [0, 1])


def test_pi05_aggregation_with_mixed_k_matches_hand() -> None:
    slots = pi05_site_slots(PI05_STORED_LAYERS, 18)
    rng = np.random.default_rng(1)
    weights = {"a": {s: rng.dirichlet(np.ones(len(slots[s])), size=3) for s in range(18)}}
    # Bin E2 = sites 3 (K=1), 4 (K=2), 5 (K=2): hand-set weights.
    weights["a"][3] = np.ones((2, 1))
    weights["a"][4] = np.array([[0.2, 0.8], [0.2, 0.8]])
    weights["a"][5] = np.array([[0.5, 0.5], [0.7, 0.3]])  # sample mean (0.6, 0.4)
    report = aggregate_routing(weights, pi05_layout(PI05_STORED_LAYERS, 18))
    e2 = [(1 + 0.2 + 0.6) / 3, (0.8 + 0.4) / 3, 0, 0, 0, 0]
    np.testing.assert_allclose(report.suite_bin_dist["a"]["E2"], e2, atol=1e-12)
    np.testing.assert_allclose(report.bin_dist["E1"], [1, 0, 0, 0, 0, 0])
    # E1 (three one-candidate sites) has no choice: the paper's fixed-K formula reads it as
    # fully selective (deficit 1, what this test asserted before the deficit was measured
    # against initialisation); measured against uniform routing it is 0 and left out of the means.
    assert report.bin_deficit_k6["E1"] == pytest.approx(1.0)
    assert report.bin_deficit["E1"] == 0.0 and report.bin_normalized_entropy["E1"] == 1.0
    assert report.bins_with_choice == ["E2", "M1", "M2", "L1", "L2"]
    assert report.bin_deficit_on_support["E1"] == 0.0
    assert report.bin_deficit_on_support["E2"] == pytest.approx(1 - _hand_entropy(e2) / math.log(2))
    # E2 at initialisation: site 3 -> (1), sites 4 and 5 -> (1/2, 1/2): mean (2/3, 1/3).
    e2_init = [2 / 3, 1 / 3, 0, 0, 0, 0]
    np.testing.assert_allclose(report.bin_dist_at_init["E2"], e2_init, atol=1e-12)
    assert report.bin_entropy_at_init["E2"] == pytest.approx(_hand_entropy(e2_init))
    assert report.bin_deficit["E2"] == pytest.approx(1 - _hand_entropy(e2) / _hand_entropy(e2_init))
    assert report.bin_deficit_k6["E2"] == pytest.approx(1 - _hand_entropy(e2) / math.log(6))
    assert report.margin("a", "normalized_entropy").values["E2"] == pytest.approx(
        _hand_entropy(e2) / _hand_entropy(e2_init)
    )
    choice = report.bins_with_choice
    assert report.mean_deficit == pytest.approx(np.mean([report.bin_deficit[b] for b in choice]))
    assert report.mean_deficit_k6 == pytest.approx(np.mean([report.bin_deficit_k6[b] for b in BIN_NAMES]))
    assert report.mean_normalized_entropy == pytest.approx(1 - report.mean_deficit)
    # The early group's mean deficit only counts E2 (E1 has no choice).
    assert report.group_mean_deficit["early"] == pytest.approx(report.bin_deficit["E2"])
    assert report.group_mean_deficit_k6["early"] == pytest.approx(
        (report.bin_deficit_k6["E1"] + report.bin_deficit_k6["E2"]) / 2
    )
    for b in BIN_NAMES:
        np.testing.assert_allclose(report.bin_dist[b].sum(), 1.0)


def _uniform_pi05_weights(stored_layers, depth, suites=("a", "b")):
    """What zero-initialised routers give: every site uniform over its own candidates."""
    slots = pi05_site_slots(stored_layers, depth)
    return {u: {s: np.full((3, len(slots[s])), 1 / len(slots[s])) for s in range(depth)} for u in suites}


@pytest.mark.parametrize("stored_layers", [PI05_STORED_LAYERS, (0, 1, 2, 3, 4, 5)], ids=["paper", "tiny"])
def test_uniform_routing_reads_no_selectivity_on_causal_memories(stored_layers) -> None:
    depth = 18 if stored_layers == PI05_STORED_LAYERS else 6
    slots = pi05_site_slots(stored_layers, depth)
    # The paper's 18 expert layers in bins of three, or the tiny preset's 6 (one site per bin).
    layout = BinLayout(consecutive_bins(range(depth)), dict(GROUPS), slots, 6, "pi05")
    report = aggregate_routing(_uniform_pi05_weights(stored_layers, depth), layout)
    assert report.mean_deficit == pytest.approx(0.0, abs=1e-12)
    assert report.mean_normalized_entropy == pytest.approx(1.0, abs=1e-12)
    for b in BIN_NAMES:
        assert report.bin_deficit[b] == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(report.bin_dist[b], report.bin_dist_at_init[b], atol=1e-12)
    assert report.mds == pytest.approx(0.0, abs=1e-12)
    assert report.pairwise_js == pytest.approx(dict.fromkeys(report.pairwise_js, 0.0), abs=1e-12)
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in report.group_mean_deficit.values())
    # The paper's fixed-K formula and raw MDS read the causal memory instead (issue 15).
    hand_bins = {}
    for b, sites in layout.bins.items():
        dist = np.zeros(6)
        for s in sites:
            for k in slots[s]:
                dist[k] += 1 / len(slots[s]) / len(sites)
        hand_bins[b] = dist
        assert report.bin_deficit_k6[b] == pytest.approx(1 - _hand_entropy(dist) / math.log(6))
    groups = {g: (hand_bins[a] + hand_bins[c]) / 2 for g, (a, c) in GROUPS.items()}
    raw = [
        _hand_js(groups[a], groups[c])
        for a, c in (("early", "middle"), ("early", "late"), ("middle", "late"))
    ]
    assert report.mds_raw == pytest.approx(np.mean(raw)) and report.mds_at_init == pytest.approx(np.mean(raw))
    if depth == 6:  # the numbers the untrained tiny checkpoint gave before (issue 15)
        assert round(report.mean_deficit_k6, 3) == 0.555 and round(report.mds_raw, 3) == 0.270
        assert report.bin_deficit_k6["E1"] == report.bin_deficit_k6["E2"] == 1.0
        assert report.bins_with_choice == ["M1", "M2", "L1", "L2"]
    assert "mean deficit 0.000" in report.summary() and "MDS +0.000" in report.summary()


def test_slots_argument_maps_shared_candidates() -> None:
    bins = {"E1": [0], "E2": [1], "M1": [2], "M2": [3], "L1": [4], "L2": [5]}
    weights = {"x": {s: np.full((1, 6), 1 / 6) for s in range(6)}}
    weights["x"][0] = np.array([[0.2, 0.3, 0.5]])
    report = aggregate_routing(weights, bins, slots={0: [0, 0, 1]})
    np.testing.assert_allclose(report.bin_dist["E1"], [0.5, 0.5, 0, 0, 0, 0])
    assert report.groups == GROUPS  # a plain E1..L2 mapping keeps the default groups


def test_aggregate_matches_independent_computation() -> None:
    weights = _random_weights(0)
    report = aggregate_routing(weights, starvla_layout())
    suites = list(weights)
    assert report.suites == suites and report.num_samples["object"][0] == 7
    hand_bin = {}
    for b, sites in STARVLA_BINS.items():
        per_suite = []
        for u in suites:
            site_means = [
                [sum(row[n] for row in weights[u][s]) / len(weights[u][s]) for n in range(6)] for s in sites
            ]
            suite_b = [sum(sm[n] for sm in site_means) / 3 for n in range(6)]
            np.testing.assert_allclose(report.suite_bin_dist[u][b], suite_b, atol=1e-12)
            per_suite.append(suite_b)
        # Equal weight per suite, whatever the sample counts (4, 7, 3, 5).
        hand_bin[b] = [sum(ps[n] for ps in per_suite) / len(suites) for n in range(6)]
        np.testing.assert_allclose(report.bin_dist[b], hand_bin[b], atol=1e-12)
        h = _hand_entropy(hand_bin[b])
        assert report.bin_entropy[b] == pytest.approx(h)
        assert report.bin_normalized_entropy[b] == pytest.approx(h / math.log(6))
        assert report.bin_deficit[b] == pytest.approx(1 - h / math.log(6))
        # StarVLA: uniform routing is uniform over V1..V6, so the deficit against
        # initialisation is the paper's fixed-K formula.
        np.testing.assert_allclose(report.bin_dist_at_init[b], np.full(6, 1 / 6), atol=1e-15)
        assert report.bin_deficit_k6[b] == pytest.approx(1 - h / math.log(6))
        assert report.bin_deficit[b] == pytest.approx(report.bin_deficit_k6[b], abs=1e-12)
    assert report.bins_with_choice == list(BIN_NAMES) and report.full_support
    hand_group = {
        g: [(hand_bin[a][n] + hand_bin[c][n]) / 2 for n in range(6)] for g, (a, c) in GROUPS.items()
    }
    for g in GROUPS:
        np.testing.assert_allclose(report.group_dist[g], hand_group[g], atol=1e-12)
        assert report.group_deficit[g] == pytest.approx(1 - _hand_entropy(hand_group[g]) / math.log(6))
        a, c = GROUPS[g]
        assert report.group_mean_deficit[g] == pytest.approx(
            (report.bin_deficit[a] + report.bin_deficit[c]) / 2
        )
    js = {
        "early-middle": _hand_js(hand_group["early"], hand_group["middle"]),
        "early-late": _hand_js(hand_group["early"], hand_group["late"]),
        "middle-late": _hand_js(hand_group["middle"], hand_group["late"]),
    }
    assert report.pairwise_js == pytest.approx(js)
    assert report.mds == pytest.approx(sum(js.values()) / 3)
    # Uniform routing has identical groups: JS/MDS at init are 0, so the change is the raw value.
    assert report.pairwise_js_at_init == dict.fromkeys(js, 0.0) and report.mds_at_init == 0.0
    assert report.pairwise_js_raw == report.pairwise_js and report.mds_raw == report.mds
    assert report.mean_deficit == pytest.approx(
        np.mean([1 - _hand_entropy(hand_bin[b]) / math.log(6) for b in BIN_NAMES])
    )
    assert report.mean_deficit_k6 == pytest.approx(report.mean_deficit, abs=1e-12)
    # Equal-size groups: the mean of the group means is the six-bin mean (0.126/0.205/0.253 -> 0.195).
    assert np.mean(list(report.group_mean_deficit.values())) == pytest.approx(report.mean_deficit)
    assert report.mean_normalized_entropy == pytest.approx(1 - report.mean_deficit)
    assert report.matrix().shape == (6, 6)
    np.testing.assert_allclose(report.matrix()[:, 2], report.bin_dist["M1"])


def _suite_example():
    """Spatial shallow-heavy, Goal deep-heavy, Object middle-heavy, Long uniform, in all bins."""
    dists = {
        "spatial": [0.3, 0.3, 0.1, 0.1, 0.1, 0.1],
        "object": [0.1, 0.1, 0.3, 0.3, 0.1, 0.1],
        "goal": [0.05, 0.05, 0.1, 0.1, 0.35, 0.35],
        "long": [1 / 6] * 6,
    }
    weights = {u: {s: np.tile(p, (2, 1)) for s in STARVLA_SITES} for u, p in dists.items()}
    return dists, weights


def test_suite_margins_on_constructed_example() -> None:
    dists, weights = _suite_example()
    report = aggregate_routing(weights, starvla_layout())
    shallow = report.margin("spatial", "shallow_mass")
    others = [dists[u][0] + dists[u][1] for u in ("object", "goal", "long")]
    expected = 0.6 - sum(others) / 3
    assert expected > 0
    assert shallow.margins == pytest.approx(dict.fromkeys(BIN_NAMES, expected))
    assert shallow.mean_margin == pytest.approx(expected)
    assert shallow.positive_bins == 6 and shallow.fraction == "6/6"
    assert report.margin("object", "middle_mass").fraction == "6/6"
    d = {u: sum((n + 1) * x for n, x in enumerate(p)) for u, p in dists.items()}
    goal_d = report.margin("goal", "expected_layer")
    assert goal_d.mean_margin == pytest.approx(d["goal"] - (d["spatial"] + d["object"] + d["long"]) / 3)
    assert goal_d.fraction == "6/6"
    assert report.margin("spatial", "expected_layer").fraction == "0/6"
    ne = {u: _hand_entropy(p) / math.log(6) for u, p in dists.items()}
    long_ne = report.normalized_entropy_margin["long"]
    assert long_ne == pytest.approx(1.0 - (ne["spatial"] + ne["object"] + ne["goal"]) / 3)
    assert report.margin("long", "normalized_entropy").fraction == "6/6"
    # Reference = entropy of the other suites' mean distribution instead of their mean entropy.
    alt = aggregate_routing(weights, starvla_layout(), entropy_reference="distribution")
    mix = [(dists["spatial"][n] + dists["object"][n] + dists["goal"][n]) / 3 for n in range(6)]
    assert alt.normalized_entropy_margin["long"] == pytest.approx(1.0 - _hand_entropy(mix) / math.log(6))
    assert alt.margin("spatial", "shallow_mass").mean_margin == pytest.approx(expected)


def test_single_suite_and_json() -> None:
    _, weights = _suite_example()
    one = aggregate_routing({"spatial": weights["spatial"]}, starvla_layout())
    assert math.isnan(one.margin("spatial", "shallow_mass").mean_margin)
    payload = json.loads(json.dumps(one.to_dict()))
    assert payload["suite_metrics"]["spatial"]["shallow_mass"]["mean_margin"] is None
    full = json.loads(json.dumps(aggregate_routing(weights, starvla_layout()).to_dict()))
    assert full["log_base"] == "e" and len(full["bin_dist"]["E1"]) == 6
    assert full["suite_metrics"]["spatial"]["shallow_mass"]["fraction"] == "6/6"
    assert set(full["pairwise_js"]) == {"early-middle", "early-late", "middle-late"}
    for key in (
        "mean_deficit",
        "mean_deficit_k6",
        "bin_deficit_k6",
        "bin_dist_at_init",
        "mds_raw",
        "mds_at_init",
    ):
        assert key in full and key in full["definitions"]
    assert full["mds_at_init"] == 0.0 and full["mds"] == full["mds_raw"]
    assert "MDS" in aggregate_routing(weights, starvla_layout()).summary()


def test_input_errors() -> None:
    weights = _random_weights(2, suites=("a",), n=(2,))
    del weights["a"][34]
    with pytest.raises(ValueError, match="no weights for sites"):
        aggregate_routing(weights, starvla_layout())
    weights = _random_weights(2, suites=("a",), n=(2,))
    weights["a"][0] = np.full((2, 6), 0.5)
    with pytest.raises(ValueError, match="sum to 1"):
        aggregate_routing(weights, starvla_layout())
    with pytest.raises(ValueError, match="entropy_reference"):
        aggregate_routing(_random_weights(2), starvla_layout(), entropy_reference="x")


def test_weights_from_recorder_concatenates_passes() -> None:
    rec = RoutingRecorder()
    torch.manual_seed(0)
    a = [torch.softmax(torch.randn(b, 6), -1) for b in (2, 3)]
    for x in a:
        rec.begin_pass()
        rec.record_alpha(0, x)
        rec.record_alpha(2, x.flip(-1))
    rec.record_alpha(4, torch.softmax(torch.randn(1, 6), -1))  # only in the last pass
    out = weights_from_recorder(rec)
    assert sorted(out) == [0, 2, 4]
    assert out[0].shape == (5, 6) and out[4].shape == (1, 6)
    np.testing.assert_allclose(out[0], torch.cat(a).numpy(), atol=1e-7)
    assert sorted(weights_from_recorder(rec, site_ids=[2])) == [2]
    with pytest.raises(KeyError, match="never recorded"):
        weights_from_recorder(rec, site_ids=[6])
    # Feeds straight into the report (one suite, StarVLA sites).
    rec2 = RoutingRecorder()
    rec2.begin_pass()
    for s in STARVLA_SITES:
        rec2.record_alpha(s, torch.softmax(torch.randn(2, 6), -1))
    report = aggregate_routing({"libero": weights_from_recorder(rec2)}, starvla_layout())
    assert report.num_samples["libero"][34] == 2


def test_training_curve() -> None:
    reports = {20: aggregate_routing(_random_weights(3), starvla_layout())}
    uniform = {u: {s: np.full((1, 6), 1 / 6) for s in STARVLA_SITES} for u in ("a", "b")}
    reports[0] = aggregate_routing(uniform, starvla_layout())
    curve = training_curve(reports)
    assert curve["steps"].tolist() == [0, 20]
    np.testing.assert_allclose(curve["normalized_entropy"][0], 1.0)
    np.testing.assert_allclose(curve["deficit"][1], [reports[20].bin_deficit[b] for b in BIN_NAMES])
    np.testing.assert_allclose(curve["deficit_k6"][1], [reports[20].bin_deficit_k6[b] for b in BIN_NAMES])
