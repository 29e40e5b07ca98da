"""Full-size parameter overhead on the meta device: exact router / adapter / reread counts and the
added percentage of the base model (also printed)."""

from __future__ import annotations

from lerobot_layerroute.bench.params import param_overhead


def test_pi05_full_size_overhead_on_meta(capsys):
    static = param_overhead("pi05", "static")
    router = param_overhead("pi05", "router-only")
    full = param_overhead("pi05", "full")
    # The base is LeRobot's pi0.5 at full size (about 4.14 B with its 257k-token embedding).
    assert static.added == 0 and 4.0e9 < static.base < 4.3e9
    assert router.base == full.base == static.base
    d_a, d_v, d_sel, layers = 1024, 2048, 256, 18
    adapter = layers * (2 * d_a * d_a + 2 * d_a * d_v)
    router_params = layers * (2 * d_a + 2 * d_v + d_sel * d_a + d_sel * d_v)
    reread = layers * (d_a + d_a)  # q_A and the RMSNorm scale
    assert router.by_module == {"router": router_params, "adapter": adapter}
    assert full.added - router.added == reread
    with capsys.disabled():
        for o in (router, full):
            print(f"\npi05 {o.variant}: base {o.base:,} added {o.added:,} (+{o.percent:.2f}%) {o.by_module}")
    assert 2.5 < router.percent < 4.0 and full.percent > router.percent


def test_starvla_full_size_overhead_on_meta(capsys):
    router = param_overhead("starvla", "router-only")
    full = param_overhead("starvla", "full")
    d, d_sel, sites, blocks = 2560, 256, 18, 36
    assert router.by_module == {"router": sites * (4 * d + 2 * d_sel * d)}
    assert full.by_module["reread"] == blocks * 2 * d
    assert param_overhead("starvla", "static").added == 0
    with capsys.disabled():
        for o in (router, full):
            print(
                f"\nstarvla {o.variant}: base {o.base:,} added {o.added:,} (+{o.percent:.3f}%) {o.by_module}"
            )
    assert 0.1 < router.percent < full.percent < 1.0
