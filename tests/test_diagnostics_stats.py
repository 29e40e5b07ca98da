"""Routing statistics (§6) against independent hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_layerroute.diagnostics import (
    deep_mass,
    entropy,
    entropy_deficit,
    expected_layer_index,
    js_divergence,
    kl_divergence,
    mds,
    mds_from_pairwise,
    middle_mass,
    normalize,
    normalized_entropy,
    pairwise_js,
    shallow_mass,
    slot_mass,
)


def _hand_entropy(p: list[float]) -> float:
    return -sum(x * math.log(x) for x in p if x > 0)


def _hand_kl(p: list[float], q: list[float]) -> float:
    return sum(a * math.log(a / b) for a, b in zip(p, q) if a > 0)


def _hand_js(p: list[float], q: list[float]) -> float:
    m = [(a + b) / 2 for a, b in zip(p, q)]
    return 0.5 * _hand_kl(p, m) + 0.5 * _hand_kl(q, m)


@pytest.mark.parametrize("k", [2, 3, 6])
def test_uniform_has_zero_deficit(k: int) -> None:
    p = [1.0 / k] * k
    assert entropy(p) == pytest.approx(math.log(k))
    assert normalized_entropy(p) == pytest.approx(1.0)
    assert entropy_deficit(p) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("k", [2, 6])
def test_one_hot_has_unit_deficit(k: int) -> None:
    p = [0.0] * k
    p[k - 1] = 1.0
    assert entropy(p) == 0.0
    assert normalized_entropy(p) == 0.0
    assert entropy_deficit(p) == 1.0


def test_entropy_matches_hand_computation_in_nats() -> None:
    p = [0.5, 0.25, 0.25]
    assert entropy(p) == pytest.approx(_hand_entropy(p))
    assert entropy(p) == pytest.approx(1.5 * math.log(2))  # natural log: 1.5 bits = 1.5 ln 2 nats
    q = [0.1, 0.2, 0.3, 0.15, 0.15, 0.1]
    assert normalized_entropy(q) == pytest.approx(_hand_entropy(q) / math.log(6))
    assert entropy_deficit(q) == pytest.approx(1 - _hand_entropy(q) / math.log(6))


def test_normalisation_uses_each_distributions_own_k() -> None:
    # Same mass spread, different supports: K counts the candidates of that distribution.
    assert normalized_entropy([0.5, 0.5]) == pytest.approx(1.0)
    assert normalized_entropy([0.5, 0.5, 0.0]) == pytest.approx(math.log(2) / math.log(3))
    # A single candidate has no choice to make: no selectivity.
    assert normalized_entropy([1.0]) == 1.0
    assert entropy_deficit([1.0]) == 0.0


def test_normalisation_against_a_reference_distribution() -> None:
    # H(p) / H(reference): the reports pass the bin under uniform routing (its initialisation).
    ref = [2 / 3, 1 / 3, 0, 0, 0, 0]
    p = [0.6, 0.4, 0, 0, 0, 0]
    assert normalized_entropy(ref, ref) == pytest.approx(1.0)
    assert entropy_deficit(ref, ref) == pytest.approx(0.0, abs=1e-12)
    assert normalized_entropy(p, ref) == pytest.approx(_hand_entropy(p) / _hand_entropy(ref))
    assert entropy_deficit(p, ref) == pytest.approx(1 - _hand_entropy(p) / _hand_entropy(ref))
    # More spread than the reference: above 1 (not clipped).
    assert normalized_entropy([0.5, 0.5, 0, 0, 0, 0], ref) > 1.0
    # A uniform reference over all K is the paper's H / log K.
    q = [0.1, 0.2, 0.3, 0.15, 0.15, 0.1]
    assert normalized_entropy(q, [1 / 6] * 6) == pytest.approx(_hand_entropy(q) / math.log(6))
    # A reference with all its mass on one entry leaves no choice: 1 (deficit 0).
    assert normalized_entropy([1, 0, 0], [1, 0, 0]) == 1.0 and entropy_deficit([1, 0, 0], [1, 0, 0]) == 0.0
    batch = np.array([[0.5, 0.5, 0], [1, 0, 0]])
    np.testing.assert_allclose(normalized_entropy(batch, [[0.5, 0.5, 0], [1, 0, 0]]), [1.0, 1.0])
    with pytest.raises(ValueError, match="reference has K=2"):
        normalized_entropy([0.5, 0.5, 0], [0.5, 0.5])


def test_batches_and_tensors() -> None:
    batch = np.array([[0.5, 0.5, 0, 0, 0, 0], [1 / 6] * 6, [1, 0, 0, 0, 0, 0]])
    out = entropy_deficit(batch)
    assert out.shape == (3,)
    np.testing.assert_allclose(out, [1 - math.log(2) / math.log(6), 0.0, 1.0], atol=1e-12)
    t = torch.tensor(batch, dtype=torch.float32)
    np.testing.assert_allclose(entropy_deficit(t), out, atol=1e-6)
    assert isinstance(entropy(torch.tensor([0.5, 0.5])), float)


def test_rejects_non_distributions() -> None:
    with pytest.raises(ValueError, match="sum to 1"):
        entropy([0.5, 0.7])
    with pytest.raises(ValueError, match="negative"):
        entropy([1.5, -0.5])
    np.testing.assert_allclose(normalize([1.0, 3.0]), [0.25, 0.75])


def test_js_hand_two_point_example() -> None:
    p, q = [1.0, 0.0], [0.5, 0.5]
    # m = (0.75, 0.25); KL(p||m) = ln(4/3); KL(q||m) = (ln(2/3) + ln 2)/2 = ln(4/3)/2.
    expected = 0.5 * math.log(4 / 3) + 0.25 * math.log(4 / 3)
    assert js_divergence(p, q) == pytest.approx(expected)
    assert js_divergence(p, q) == pytest.approx(_hand_js(p, q))
    # Disjoint supports reach the natural-log bound.
    assert js_divergence([1.0, 0.0], [0.0, 1.0]) == pytest.approx(math.log(2))


def test_js_symmetric_zero_on_identical_and_bounded() -> None:
    rng = np.random.default_rng(0)
    ps, qs = rng.dirichlet(np.ones(6) * 0.3, size=50), rng.dirichlet(np.ones(6) * 0.3, size=50)
    js = js_divergence(ps, qs)
    np.testing.assert_allclose(js, js_divergence(qs, ps), atol=1e-12)
    np.testing.assert_allclose(js_divergence(ps, ps), 0.0, atol=1e-12)
    assert np.all(js >= 0) and np.all(js <= math.log(2) + 1e-12)
    for p, q, v in zip(ps[:5], qs[:5], js[:5]):
        assert v == pytest.approx(_hand_js(list(p), list(q)))
    assert kl_divergence(ps[0], qs[0]) == pytest.approx(_hand_kl(list(ps[0]), list(qs[0])))
    with pytest.raises(ValueError, match="equal supports"):
        js_divergence([0.5, 0.5], [1 / 3] * 3)


def test_mds_paper_arithmetic_and_definition() -> None:
    # §6: early-middle / early-late / middle-late JS 0.163 / 0.248 / 0.205 -> MDS 0.205.
    assert round(mds_from_pairwise([0.163, 0.248, 0.205]), 3) == 0.205
    e = [0.4, 0.3, 0.1, 0.1, 0.05, 0.05]
    m = [0.1, 0.2, 0.3, 0.25, 0.1, 0.05]
    late = [0.05, 0.05, 0.15, 0.25, 0.25, 0.25]
    expected = (_hand_js(e, m) + _hand_js(e, late) + _hand_js(m, late)) / 3
    assert mds(e, m, late) == pytest.approx(expected)
    assert mds(e, e, e) == pytest.approx(0.0, abs=1e-12)
    pj = pairwise_js({"early": e, "middle": m, "late": late})
    assert list(pj) == ["early-middle", "early-late", "middle-late"]
    assert pj["early-late"] == pytest.approx(_hand_js(e, late))


def test_paper_group_deficit_arithmetic() -> None:
    # Fig. 3 / §6: group means 0.126 / 0.205 / 0.253 of the bin deficits average to the
    # six-bin mean deficit 0.195, i.e. mean normalised entropy 0.805 (equal-size groups).
    groups = [0.126, 0.205, 0.253]
    mean_deficit = sum(groups) / 3
    assert round(mean_deficit, 3) == 0.195
    assert round(1 - mean_deficit, 3) == 0.805


def test_expected_layer_index_and_masses() -> None:
    for n in range(1, 7):
        one_hot = [0.0] * 6
        one_hot[n - 1] = 1.0
        assert expected_layer_index(one_hot) == pytest.approx(n)
    assert expected_layer_index([1 / 6] * 6) == pytest.approx(3.5)
    p = [0.3, 0.2, 0.1, 0.15, 0.05, 0.2]
    assert expected_layer_index(p) == pytest.approx(sum((i + 1) * x for i, x in enumerate(p)))
    assert shallow_mass(p) == pytest.approx(0.5)
    assert middle_mass(p) == pytest.approx(0.25)
    assert deep_mass(p) == pytest.approx(0.25)
    assert slot_mass(p, [0, 5]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="out of range"):
        slot_mass([0.5, 0.5], [3])
