"""``lerobot-layerroute-serve --protocol vla-eval`` under allenai's vla-evaluation-harness.

A module fixture starts the server as a subprocess (``--port 0 --seed 7 --max-batch-size 2``);
vla-eval's own orchestrator then runs FetchReach episodes (:mod:`vla_eval_utils`) against it in
two shards at once, and every action that came back must equal what the checkpoint gives
in-process for the observation that was sent. StarVLA goes through ``vla_eval.evaluate``.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("vla_eval", reason="needs the [vla-eval] extra (make test installs it)")

from serving_utils import ServerProcess
from vla_eval_utils import RECORDS, eval_config, expected_actions, run_shards

from lerobot_layerroute.serving.protocols.vla_eval import (
    INSTALL_HINT,
    LayerRouteModelServer,
    ObservationMappingError,
    map_observation,
)

SEED = 7
CAMERA_KEY = "observation.images.external_camera_0"
SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"

pytestmark = pytest.mark.timeout(400)


# -- observation mapping (no server) -------------------------------------------------------
CAMERAS = ["observation.images.top", "observation.images.wrist"]
VECTORS = {"observation.state": (3,)}


def _obs(images: dict, **extra) -> dict:
    return {"images": images, "task_description": "reach", "state": np.zeros(3, np.float32), **extra}


def test_images_map_by_name_then_in_order():
    a, b = np.zeros((8, 8, 3), np.uint8), np.ones((8, 8, 3), np.uint8)
    mapped, sources = map_observation(_obs({"wrist": a, "agentview": b}), CAMERAS, VECTORS)
    assert mapped["observation.images.wrist"] is a and mapped["observation.images.top"] is b
    assert sources["observation.images.top"] == "images['agentview']"
    mapped, _ = map_observation(_obs({"first": a, "second": b}), CAMERAS, VECTORS)
    assert mapped["observation.images.top"] is a and mapped["observation.images.wrist"] is b
    mapped, _ = map_observation(_obs({"observation.images.wrist": a, "x": b, "extra": b}), CAMERAS, VECTORS)
    assert mapped["observation.images.wrist"] is a and mapped["observation.images.top"] is b
    # "states" (LIBERO) for the state, the checkpoint's own key first; the instruction as "task"
    obs = {"images": {"a": a, "b": b}, "states": np.ones(3), "prompt": "p", "task_description": "t"}
    mapped, sources = map_observation(obs, CAMERAS, VECTORS)
    assert sources["observation.state"] == "'states'" and mapped["task"] == "t"
    assert set(mapped) == {*CAMERAS, "observation.state", "task", *obs}  # vla-eval's keys are kept


def test_the_servers_camera_map_and_state_key_come_first():
    a, b = np.zeros((8, 8, 3), np.uint8), np.ones((8, 8, 3), np.uint8)
    obs = {"images": {"agentview": a, "wrist": b}, "states": np.ones(3), "task_description": "t"}
    mapped, sources = map_observation(
        obs, CAMERAS, VECTORS, camera_map={"agentview": "observation.images.wrist"}, state_key="states"
    )
    # --camera-map / --state-key targets are left to ServedPolicy's renaming; the rest map as usual
    assert "observation.images.wrist" not in mapped and "observation.state" not in mapped
    assert mapped["observation.images.top"] is b and sources == {
        "observation.images.top": "images['wrist']",
        "task": "'task_description'",
    }
    # a --profile may build what is missing: not an error here, ServedPolicy.validate names it
    mapped, _ = map_observation({"images": {}, "prompt": "p"}, CAMERAS, VECTORS, strict=False)
    assert mapped["task"] == "p" and not set(CAMERAS) & set(mapped)


@pytest.mark.parametrize(
    ("observation", "message"),
    [
        (
            _obs({"agentview": np.zeros((8, 8, 3), np.uint8)}),
            "the checkpoint needs 2 camera(s) (observation.images.top, observation.images.wrist) but the "
            "vla-eval observation has 1 image(s) (agentview); no image for observation.images.wrist",
        ),
        (
            _obs({"a": 0, "b": 0}, state=np.zeros(7)),
            "vla-eval's 'state' has shape (7,) but the checkpoint's observation.state needs (3,)",
        ),
        (
            {"images": {"a": 0, "b": 0}, "task_description": "t"},
            "the checkpoint needs observation.state (3,) but the vla-eval observation has no "
            "'observation.state' or 'states' or 'state'",
        ),
        (
            {"images": {"a": 0, "b": 0}, "state": np.zeros(3)},
            "the checkpoint needs an instruction but the vla-eval observation has no task_description",
        ),
        ({"images": [1, 2]}, "vla-eval's 'images' must be a map"),
    ],
)
def test_mismatches_name_both_sides(observation, message):
    with pytest.raises(ObservationMappingError) as info:
        map_observation(observation, CAMERAS, VECTORS)
    assert message in str(info.value)


def test_missing_extra_names_the_install_command(monkeypatch):
    import lerobot_layerroute.serving.protocols as protocols

    for name in [m for m in sys.modules if m == "vla_eval" or m.startswith("vla_eval.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "vla_eval", None)
    monkeypatch.delitem(sys.modules, "lerobot_layerroute.serving.protocols.vla_eval")
    monkeypatch.delattr(protocols, "vla_eval", raising=False)
    with pytest.raises(ImportError, match=f"--protocol vla-eval needs .*{INSTALL_HINT.replace('[', '.')}"):
        importlib.import_module("lerobot_layerroute.serving.protocols.vla_eval")


# -- a served pi05_layerroute checkpoint ---------------------------------------------------
@pytest.fixture(scope="module")
def server(fetch_reach_checkpoint):
    srv = ServerProcess(
        fetch_reach_checkpoint.path, "--protocol=vla-eval", f"--seed={SEED}", "--max-batch-size=2"
    )
    srv.wait(timeout=180)
    yield srv
    srv.stop()
    print(srv.output()[-3000:])


@pytest.mark.slow
def test_sharded_evaluation_gets_the_in_process_actions(server, fetch_reach_checkpoint, tmp_path):
    from lerobot_layerroute.serving import ServedPolicy

    n_action_steps = fetch_reach_checkpoint.n_action_steps
    assert "vla-eval protocol" in server.output()
    config = eval_config("pi05", str(tmp_path), url=f"ws://127.0.0.1:{server.wait(0)}")
    results = run_shards(config, num_shards=2)
    episodes = [e for result in results for task in result["tasks"] for e in task["episodes"]]
    assert len(episodes) == 3 and sum(r["num_errors"] for r in results) == 0, results
    recorded = RECORDS["pi05"]
    assert sorted(e["seed"] for e in recorded) == [0, 1, 2]
    policy = ServedPolicy(fetch_reach_checkpoint.path, seed=SEED)
    for episode in recorded:
        assert len(episode["actions"]) == 7 or len(episode["actions"]) == len(episode["observations"])
        # the server's HELLO asked for the state (send_state), which this benchmark omits by default
        assert all(obs["state"].shape == (16,) for obs in episode["observations"])
        served = np.stack(episode["actions"])
        assert served.shape == (len(episode["actions"]), 4) and served.dtype == np.float32
        want = expected_actions(
            episode, lambda o: policy.infer_many([o]).actions[0], n_action_steps, CAMERA_KEY
        )
        np.testing.assert_allclose(served, want, rtol=1e-4, atol=1e-5)
    assert server.proc.poll() is None, "the server died"
    # a batch of two, as vla-eval's dispatcher forms them under load: one infer_many, same answers
    model_server = LayerRouteModelServer(policy, max_batch_size=2)
    first = [episode["observations"][0] for episode in recorded[:2]]
    batched = model_server.predict_batch(first, [None, None])
    assert model_server.batch_sizes == {2: 1} and len(batched) == 2
    for obs, reply in zip(first, batched):
        single = policy.infer_many([model_server.map_observation(obs)]).actions[0]
        assert reply["actions"].shape == (fetch_reach_checkpoint.chunk_size, 4)
        np.testing.assert_allclose(reply["actions"], single, rtol=1e-4, atol=1e-5)


def test_hello_and_malformed_observations(server, fetch_reach_checkpoint):
    import anyio
    from vla_eval.connection import Connection

    from lerobot_layerroute.envs.wrapper import make_robotics_env

    env = make_robotics_env("FetchReach-v4")
    try:
        raw, _ = env.reset(seed=3)
    finally:
        env.close()
    good = {
        "images": {"agentview": raw["pixels"]["external_camera_0"]},
        "task_description": env.task_description,
        "state": raw["agent_pos"],
    }
    bad = [
        ({**good, "state": np.zeros(7, np.float32)}, "vla-eval's 'state' has shape (7,)"),
        ({**good, "images": {}}, f"the checkpoint needs 1 camera(s) ({CAMERA_KEY})"),
        (
            {**good, "images": {"agentview": np.zeros((32, 32), np.uint8)}},
            f"(mapped from vla-eval: images['agentview'] -> {CAMERA_KEY}",
        ),
        ({k: v for k, v in good.items() if k != "task_description"}, "needs an instruction"),
    ]

    async def session() -> None:
        async with Connection(f"ws://127.0.0.1:{server.wait(0)}", timeout=60) as conn:
            info = conn.server_info
            assert info["model_server"] == "LayerRouteModelServer"
            assert info["observation_params"] == {"send_state": True}
            assert info["action_spec"]["actions"]["dims"] == 4
            assert set(info["observation_spec"]) == {"external_camera_0", "language", "state"}
            await conn.start_episode({"task": {"name": "malformed"}})
            for observation, message in bad:
                with pytest.raises(RuntimeError, match="observation_failed") as caught:
                    await conn.act(observation)
                assert message in str(caught.value)
            for _ in range(fetch_reach_checkpoint.n_action_steps + 1):  # still serving, chunk by chunk
                action = await conn.act(good)
                assert action["actions"].shape == (4,) and np.isfinite(action["actions"]).all()
            await conn.end_episode({"success": False})

    anyio.run(session)
    assert server.proc.poll() is None


def test_a_frame_over_the_limit_closes_only_its_connection(server):
    """vla-eval's server reads frames of any size by default; ours caps them like every protocol."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    port = server.wait(0)
    limit = int(server.output().split("frames up to")[1].split()[0])
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.send(b"\x00" * (limit + 1))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    assert server.proc.poll() is None


# -- a starvla_layerroute checkpoint through vla_eval.evaluate -----------------------------
def test_starvla_through_vla_eval_evaluate(tmp_path, fetch_reach_dataset, tiny_qwen_vl_dir):
    import vla_eval
    from serving_protocol_utils import save_starvla_checkpoint

    from lerobot_layerroute.serving import ServedPolicy

    path = save_starvla_checkpoint(
        tmp_path / "starvla", fetch_reach_dataset, tiny_qwen_vl_dir, chunk_size=4, n_action_steps=3
    )
    policy = ServedPolicy(path, seed=0)
    model_server = LayerRouteModelServer(policy)
    assert model_server.chunk_size == 3
    params = {"record_key": "starvla", "seed": 20, "image_name": "agentview"}  # mapped in order
    config = eval_config(
        "starvla", str(tmp_path / "results"), episodes_per_task=2, max_steps=5, params=params
    )
    results = vla_eval.evaluate(model_server, config, no_save=True, docker=False)
    assert results[0]["num_errors"] == 0 and results[0]["tasks"][0]["num_episodes"] == 2, results
    assert model_server.errors == 0 and model_server.batch_sizes == {1: 4}  # 2 chunks of 3 per episode
    for episode in RECORDS["starvla"]:
        want = expected_actions(episode, lambda o: policy.infer_many([o]).actions[0], 3, CAMERA_KEY)
        np.testing.assert_allclose(np.stack(episode["actions"]), want, rtol=1e-4, atol=1e-5)


# -- latency figures (printed, not asserted) -----------------------------------------------
@pytest.mark.slow
def test_print_latency_figures(fetch_reach_checkpoint):
    sys.path.insert(0, str(SCRIPTS))
    try:
        latency = importlib.import_module("vla_eval_latency")
    finally:
        sys.path.remove(str(SCRIPTS))
    rows = latency.measure(fetch_reach_checkpoint.path, batch_sizes=(1, 2), requests=50)
    print()
    print(latency.format_table(rows))
    assert [row["batch_size"] for row in rows] == [1, 2]
