"""``lerobot-layerroute-bench``: one JSON line per variant; routed inference FLOPs within 1.12x (pi0.5)
and 1.01x (StarVLA) of the static model; the pi0.5 inference cache cuts the adapter FLOPs."""

from __future__ import annotations

import json

import pytest
import torch

from lerobot_layerroute.bench.cli import main


def _rows(capsys, argv):
    assert main(argv) == 0
    return [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]


def _latency_rows(capsys, policy: str, *extra: str, warmup: int = 1, iters: int = 1):
    """``bench latency`` at the tiny preset with a few runs (one training step)."""
    argv = ["latency", "--policy", policy, "--warmup", str(warmup), "--iters", str(iters)]
    return _rows(capsys, [*argv, "--train-iters", "1", *extra])


def test_bench_params_prints_one_line_per_variant(capsys):
    rows = _rows(capsys, ["params", "--policy", "starvla"])
    assert [r["variant"] for r in rows] == ["static", "router-only", "full"]
    assert rows[0]["added"] == 0 and rows[2]["added"] > rows[1]["added"] > 0


@pytest.mark.slow
@pytest.mark.parametrize(("policy", "goal"), [("pi05", 1.12), ("starvla", 1.01)])
def test_bench_flops_routed_inference_within_goal(capsys, policy, goal):
    rows = {r["variant"]: r for r in _rows(capsys, ["flops", "--policy", policy])}
    assert rows["static"]["inference_ratio_to_static"] == 1.0
    with capsys.disabled():
        print(
            f"\n{policy} flops: "
            + ", ".join(f"{v} {r['inference_ratio_to_static']:.4f}" for v, r in rows.items())
        )
    assert 1.0 < rows["full"]["inference_ratio_to_static"] <= goal
    # every routed module launches operators of its own, the reread on top of the router
    ops = [rows[v]["inference_ops"] for v in ("static", "router-only", "full")]
    assert ops[0] < ops[1] < ops[2] and rows["static"]["inference_ops_ratio_to_static"] == 1.0
    assert rows["static"]["train_step_ops"] < rows["full"]["train_step_ops"]


@pytest.mark.slow
def test_pi05_inference_cache_cuts_the_adapter_flops(capsys):
    before = {r["variant"]: r for r in _rows(capsys, ["flops", "--policy", "pi05", "--no-inference-cache"])}
    after = {r["variant"]: r for r in _rows(capsys, ["flops", "--policy", "pi05"])}
    static = after["static"]["inference_tflop"]
    added_before = before["full"]["inference_tflop"] - static
    added_after = after["full"]["inference_tflop"] - static
    with capsys.disabled():
        print(
            f"\npi05 routed/static inference FLOPs: {before['full']['inference_ratio_to_static']:.3f} -> "
            f"{after['full']['inference_ratio_to_static']:.3f}; added {added_before:.3f} -> {added_after:.3f} TFLOP"
        )
    assert before["full"]["inference_ratio_to_static"] > 1.25
    assert added_before / added_after > 1.7
    assert after["full"]["train_step_tflop"] == before["full"]["train_step_tflop"]  # training untouched
    assert after["full"]["inference_ops"] < before["full"]["inference_ops"]  # fewer operators too
    assert after["full"]["train_step_ops"] == before["full"]["train_step_ops"]


def test_bench_latency_tiny_runs(capsys):
    rows = _latency_rows(capsys, "pi05", iters=2)
    assert [r["variant"] for r in rows] == ["static", "router-only", "full", "lerobot"]
    assert all(r["inference_median_ms"] > 0 for r in rows)
    assert rows[0]["inference_ratio_to_static"] == 1.0 and rows[0]["inference_mean_ratio_to_static"] == 1.0
    # the lerobot row: LeRobot's own PI05Policy on the same weights, and every row's ratios to it
    native = rows[-1]
    assert native["lerobot_compile_model"] is False and native["inference_median_ms"] > 0
    assert native["inference_ratio_to_lerobot"] == 1.0 and native["train_ratio_to_lerobot"] == 1.0
    for r in rows:
        for kind, stat in (("inference", "inference_median_ms"), ("train", "train_step_median_ms")):
            assert r[f"{kind}_ratio_to_lerobot"] == pytest.approx(r[stat] / native[stat], rel=1e-12)
        assert r["inference_mean_ratio_to_lerobot"] == pytest.approx(
            r["inference_mean_ms"] / native["inference_mean_ms"], rel=1e-12
        )
        assert r["inference_ratio_to_static"] == pytest.approx(
            r["inference_median_ms"] / rows[0]["inference_median_ms"], rel=1e-12
        )


def test_bench_latency_records_its_settings(capsys):
    previous = torch.get_num_threads()
    try:
        rows = _latency_rows(capsys, "starvla", "--threads", "1")
    finally:
        torch.set_num_threads(previous)
    assert all(r["threads"] == 1 and r["compile"] is False and r["inference_cache"] for r in rows)
    assert "inductor_cpp_wrapper" not in rows[0]
    # StarVLA-pi has no LeRobot counterpart: no lerobot row, no ratios to it
    assert [r["variant"] for r in rows] == ["static", "router-only", "full"]
    assert not any(k.endswith("_to_lerobot") for r in rows for k in r)


@pytest.mark.slow
def test_bench_latency_compiled_variants(capsys):
    rows = _latency_rows(capsys, "starvla", "--compile", warmup=2, iters=2)
    assert [r["variant"] for r in rows] == ["static", "router-only", "full"]
    assert all(r["compile"] is True and r["inference_median_ms"] > 0 for r in rows)
    assert isinstance(rows[0]["inductor_cpp_wrapper"], bool)


def test_lerobot_row_is_lerobots_pi05_on_the_static_weights():
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch

    from lerobot_layerroute.bench.latency import build_lerobot, build_variants

    policies, make_batch = build_variants("pi05", "tiny", "cpu")
    static = policies["static"].eval()
    native = build_lerobot("pi05", static).eval()
    assert type(native) is PI05Policy and type(native.model) is PI05Pytorch
    assert native.config.type == "pi05" and native.config.compile_model is False
    batch = make_batch()
    with torch.no_grad():
        torch.manual_seed(0)
        ours = static.predict_action_chunk(batch)
        torch.manual_seed(0)
        theirs = native.predict_action_chunk(batch)
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_bench_latency_compiled_lerobot_row(capsys):
    """With --compile the lerobot row is LeRobot's own compile_model (its whole sample_actions)."""
    rows = _latency_rows(capsys, "pi05", "--compile", warmup=2, iters=2)
    assert [r["variant"] for r in rows] == ["static", "router-only", "full", "lerobot"]
    assert rows[-1]["lerobot_compile_model"] is True and rows[-1]["compile_mode"] == "default"
    assert all(r["inference_median_ms"] > 0 and r["inference_ratio_to_lerobot"] > 0 for r in rows)
