"""Assertions shared by the policy tests on recorded routing weights."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from lerobot_layerroute.routing import RoutingPass


def assert_same_routing(
    actual: Sequence[RoutingPass], expected: Sequence[RoutingPass], rtol: float, atol: float
) -> None:
    """Same number of passes, the same routed and reread sites, and close alpha / rho at each."""
    assert len(actual) == len(expected) > 0
    for got, want in zip(actual, expected, strict=True):
        assert got.alpha.keys() == want.alpha.keys() and len(want.alpha) > 0
        assert got.rho.keys() == want.rho.keys()
        for site, alpha in want.alpha.items():
            torch.testing.assert_close(got.alpha[site], alpha, rtol=rtol, atol=atol)
        for site, rho in want.rho.items():
            torch.testing.assert_close(got.rho[site], rho, rtol=rtol, atol=atol)
