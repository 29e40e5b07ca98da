"""Diagnostics figures: PNGs are written, open, have sane sizes and are not blank."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lerobot_layerroute.diagnostics import (
    aggregate_routing,
    pi05_layout,
    pi05_site_slots,
    plot_entropy_over_training,
    plot_routing_heatmap,
    plot_site_diagnostics,
    plot_suite_heatmaps,
    starvla_layout,
    suite_subtitle,
)

SITES = list(range(0, 36, 2))

#: The paper's pi0.5 memory (App. Table 8), written out independently of the package.
PI05_STORED_LAYERS = (2, 5, 8, 11, 14, 17)


@pytest.fixture(scope="module")
def report():
    dists = {
        "spatial": [0.3, 0.3, 0.1, 0.1, 0.1, 0.1],
        "object": [0.1, 0.1, 0.3, 0.3, 0.1, 0.1],
        "goal": [0.05, 0.05, 0.1, 0.1, 0.35, 0.35],
        "long": [1 / 6] * 6,
    }
    rng = np.random.default_rng(0)
    weights = {
        u: {s: 0.8 * np.tile(p, (3, 1)) + 0.2 * rng.dirichlet(np.ones(6), size=3) for s in SITES}
        for u, p in dists.items()
    }
    return aggregate_routing(weights, starvla_layout())


def _check_png(path: Path, width: tuple[int, int], height: tuple[int, int]) -> None:
    assert path.is_file() and path.suffix == ".png"
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert width[0] <= w <= width[1] and height[0] <= h <= height[1], im.size
        pixels = np.asarray(im.convert("RGB"), dtype=np.float64)
    assert pixels.std() > 0


def test_routing_heatmap(report, tmp_path: Path) -> None:
    path = plot_routing_heatmap(report, tmp_path / "sub" / "heatmap.png", dpi=100)
    assert path == tmp_path / "sub" / "heatmap.png"
    _check_png(path, (500, 700), (350, 450))  # 6 x 4 in at 100 dpi


def test_suite_heatmaps_with_margin_subtitles(report, tmp_path: Path) -> None:
    assert suite_subtitle(report, "spatial", "shallow_mass").endswith("(6/6)")
    assert "shallow-mass margin +" in suite_subtitle(report, "spatial", "shallow_mass")
    assert "expected-layer" in suite_subtitle(report, "goal")  # picked automatically
    path = plot_suite_heatmaps(report, tmp_path / "suites.png", metrics={"spatial": "shallow_mass"}, dpi=80)
    _check_png(path, (1000, 1200), (280, 330))  # (3.2 * 4 + 1) x 3.8 in at 80 dpi


def test_site_diagnostics(report, tmp_path: Path) -> None:
    _check_png(plot_site_diagnostics(report, tmp_path / "site.png", dpi=80), (400, 480), (360, 440))


def test_entropy_over_training(tmp_path: Path) -> None:
    steps = [0, 5_000, 10_000, 15_000, 20_000]
    ne = np.array([np.full(6, 1.0), np.full(6, 0.9), *np.random.default_rng(0).uniform(0.78, 0.84, (3, 6))])
    path = plot_entropy_over_training(
        steps, ne, tmp_path / "entropy.png", late_window=(15_000, 20_000), dpi=80
    )
    _check_png(path, (440, 520), (260, 320))
    # A [T] curve with an explicit deficit works as well.
    mean = ne.mean(axis=1)
    _check_png(
        plot_entropy_over_training(steps, mean, tmp_path / "e1.png", deficit=1 - mean),
        (400, 1000),
        (200, 600),
    )
    with pytest.raises(ValueError, match="normalized_entropy"):
        plot_entropy_over_training(steps, mean[:3], tmp_path / "bad.png")


def test_pi05_report_plots(tmp_path: Path) -> None:
    slots = pi05_site_slots(PI05_STORED_LAYERS, 18)
    rng = np.random.default_rng(0)
    weights = {u: {s: rng.dirichlet(np.ones(len(slots[s])), size=2) for s in range(18)} for u in ("a", "b")}
    rep = aggregate_routing(weights, pi05_layout(PI05_STORED_LAYERS, 18))
    _check_png(plot_routing_heatmap(rep, tmp_path / "pi05.png", dpi=60), (300, 420), (200, 280))
    _check_png(plot_suite_heatmaps(rep, tmp_path / "pi05_suites.png", dpi=60), (400, 500), (200, 260))
    # Fixed-K deficits and the JS at initialisation are drawn next to the headline values.
    assert not rep.full_support and rep.mds_at_init > 0
    _check_png(plot_site_diagnostics(rep, tmp_path / "pi05_sites.png", dpi=80), (400, 480), (360, 440))


def _unavailable_cells_from_the_memory_rule(stored: tuple[int, ...], depth: int) -> set[tuple[int, int]]:
    """(slot, bin) cells no site of the bin can read, from the online causal memory rule alone.

    Site ``s`` reads the candidates of :func:`online_causal_boundaries`; boundary ``h`` lies in
    slot ``k``, the first stored layer whose output (``hidden_states[b + 1]``) is at or after it.
    Bins are six consecutive groups of sites (three each for 18 layers).
    """
    from lerobot_layerroute.routing.memory import online_causal_boundaries

    per_bin = depth // 6
    readable: dict[int, set[int]] = {j: set() for j in range(6)}
    for s in range(depth):
        for h in online_causal_boundaries(list(stored), s):
            readable[s // per_bin].add(next(k for k, b in enumerate(stored) if h <= b + 1))
    return {(k, j) for j in range(6) for k in range(6) if k not in readable[j]}


def test_pi05_heatmap_marks_exactly_the_unavailable_cells(tmp_path: Path) -> None:
    """Issue 22: cells a pi0.5 bin cannot read (V2-V6 for E1, ...) are n/a / NaN, not a measured 0.00."""
    import json

    from matplotlib.figure import Figure

    from lerobot_layerroute.diagnostics.plots import UNAVAILABLE_LABEL, draw_heatmap

    expected = _unavailable_cells_from_the_memory_rule(PI05_STORED_LAYERS, 18)
    assert (1, 0) in expected and (5, 0) in expected and (0, 0) not in expected  # E1 reads V1 only
    assert not any(j == 5 for _, j in expected)  # L2 reads every slot
    slots = pi05_site_slots(PI05_STORED_LAYERS, 18)
    rng = np.random.default_rng(1)
    weights = {u: {s: rng.dirichlet(np.ones(len(slots[s])), size=3) for s in range(18)} for u in ("a", "b")}
    rep = aggregate_routing(weights, pi05_layout(PI05_STORED_LAYERS, 18))

    for suite in (None, "a"):
        heat = rep.heatmap(suite)
        assert {(int(k), int(j)) for k, j in zip(*np.nonzero(np.isnan(heat)))} == expected
        measured = ~np.isnan(heat)
        np.testing.assert_allclose(heat[measured], rep.matrix(suite)[measured])
        assert np.all(rep.matrix(suite)[np.isnan(heat)] == 0.0)  # what used to be drawn as 0.00

    fig = Figure()
    ax = fig.add_subplot(1, 1, 1)
    draw_heatmap(ax, rep.heatmap(), rep.bin_names, rep.slot_names, vmax=1.0)
    labelled = {
        (round(t.get_position()[1]), round(t.get_position()[0]))
        for t in ax.texts
        if t.get_text() == UNAVAILABLE_LABEL
    }
    values = [t.get_text() for t in ax.texts if t.get_text() != UNAVAILABLE_LABEL]
    assert labelled == expected and len(values) == 36 - len(expected)
    assert len([p for p in ax.patches if p.get_hatch()]) == len(expected)

    data = rep.to_dict()
    cells = data["heatmap"]
    assert {(k, j) for k in range(6) for j in range(6) if cells[k][j] is None} == expected
    json.dumps(data, allow_nan=False)  # None, not NaN, in the JSON
    rows = [line.split(",") for line in rep.heatmap_csv().splitlines()]
    assert rows[0] == ["slot", *rep.bin_names] and [r[0] for r in rows[1:]] == rep.slot_names
    assert {(k, j) for k, r in enumerate(rows[1:]) for j, v in enumerate(r[1:]) if v == "nan"} == expected
    _check_png(plot_routing_heatmap(rep, tmp_path / "pi05_na.png", dpi=60), (300, 420), (200, 280))


def test_starvla_heatmap_has_no_unavailable_cells(report) -> None:
    assert not np.isnan(report.heatmap()).any() and report.availability().all()
