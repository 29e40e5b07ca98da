"""StarVLA's own evaluator clients against ``lerobot-layerroute-serve --protocol starvla`` (issue 21).

The clients (``lerobot_layerroute.fixtures.starvla_clients``) are written from StarVLA's code, not from
this server's: SimplerEnv's ``ModelClient.step`` for ``widowx_bridge`` / ``google_robot`` and
RoboCasa-GR1's ``PolicyWarper.step``. The server is a subprocess started as the README says
(no ``--profile``, no ``--norm-source``; ``--seed`` so answers compare exactly); the final
actions a client would send to the simulator equal those the same client code computes from
in-process inference with the same statistics group, to 1e-5.

Checkpoints: a tiny ``starvla_layerroute`` trained for one step (``lerobot-layerroute-train``'s
trainer, ``--policy.use_state=false``) on a two-group mixture ``oxe_bridge`` / ``oxe_rt1``
(7-D actions with different statistics), and an untrained tiny one for a GR1-like dataset (44-D
state through ``layerroute_state_select`` + ``layerroute_joint_sincos``, 29-D action).
"""

from __future__ import annotations

import logging
import shutil
import socket
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from mixture_utils import MixtureDatasets, train_args
from serving_protocol_utils import SEED
from serving_utils import ServerProcess

from lerobot_layerroute.fixtures.starvla_clients import ModelClient, PolicyWarper, WebsocketClientPolicy
from lerobot_layerroute.serving import msgpack_numpy

pytestmark = pytest.mark.timeout(600)

CAMERA = "observation.images.image"
#: group name, action scale, action offset, dataset seed: clearly different statistics.
GROUPS = (("oxe_bridge", 0.3, 0.0, 21), ("oxe_rt1", 0.2, 0.4, 22))
GR1_CAMERA = "observation.images.ego_view"
GR1_SLICES = (
    (0, 7),
    (22, 29),
    (7, 13),
    (29, 35),
    (41, 44),
)  # left arm, right arm, left hand, right hand, waist
GR1_KEYS = ("left_arm", "right_arm", "left_hand", "right_hand", "waist")


def frames(count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (256, 320, 3), dtype=np.uint8) for _ in range(count)]


def minmax_unnormalise(y: np.ndarray, stats: dict[str, np.ndarray], eps: float = 1e-8) -> np.ndarray:
    """StarVLA's MIN_MAX mode back: ``(y + 1) (max - min) / 2 + min``."""
    denom = stats["max"] - stats["min"]
    denom = np.where(denom == 0, eps, denom)
    return (y + 1.0) * denom / 2.0 + stats["min"]


@pytest.fixture(scope="module")
def simpler(tmp_path_factory, tiny_qwen_vl_dir):
    """(checkpoint, {group: action stats}) of the two-group stateless SimplerEnv mixture."""
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset
    from lerobot_layerroute.training import Trainer
    from lerobot_layerroute.training.cli import parse_config, prepare_resume_args

    base = tmp_path_factory.mktemp("simpler")
    lines = ["name: simplerenv_groups", "sources:"]
    stats = {}
    for name, scale, offset, seed in GROUPS:
        dataset = make_synthetic_dataset(
            base / "sources" / name,
            repo_id=f"local/{name}",
            num_episodes=2,
            frames_per_episode=8,
            cameras=("image",),
            image_size=16,
            state_dim=8,
            action_dim=7,
            seed=seed,
            value_scale=scale,
            value_offset=offset,
        )
        stats[name] = {k: np.asarray(v, dtype=np.float64) for k, v in dataset.meta.stats["action"].items()}
        lines += [f"  - repo_id: local/{name}", f"    root: {name}", f"    name: {name}"]
    mixture = base / "mixture.yaml"
    mixture.write_text("\n".join(lines) + "\n")
    data = MixtureDatasets(root=base / "sources", mixture=mixture, weighted=mixture)
    args = train_args(
        data,
        tiny_qwen_vl_dir,
        base / "run",
        steps=1,
        save_freq=1,
        policy="starvla_layerroute",
        extra=["--policy.use_state=false"],
    )
    Trainer(parse_config(prepare_resume_args(args))).fit()
    return base / "run" / "checkpoints" / "last" / "pretrained_model", stats


@pytest.fixture(scope="module")
def simpler_server(simpler):
    """The README's StarVLA SimplerEnv line (plus --seed and a free port)."""
    checkpoint, _ = simpler
    server = ServerProcess(checkpoint, "--protocol=starvla", f"--seed={SEED}", "--warmup=1")
    server.wait(timeout=240)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def simpler_local(simpler):
    from lerobot_layerroute.serving import ServedPolicy

    return ServedPolicy(simpler[0], seed=SEED)


def in_process(served, camera: str = CAMERA):
    """A transport answering StarVLA requests from in-process inference (the request's group)."""

    def transport(vla_input: dict) -> dict:
        observations = [{camera: ex["image"][0], "task": ex["lang"]} for ex in vla_input["examples"]]
        groups = [served.resolve_norm_source(vla_input.get("unnorm_key"))] * len(observations)
        return {"status": "ok", "data": {"actions": served.infer_many(observations, groups).actions}}

    return transport


# ---------------------------------------------------------------------------- SimplerEnv
@pytest.mark.parametrize("setup", ["widowx_bridge", "google_robot"])
def test_simplerenv_model_client_gets_in_process_actions(setup, simpler_server, simpler_local):
    client = WebsocketClientPolicy("127.0.0.1", simpler_server.port)
    meta = client.get_server_metadata()
    assert meta["available_unnorm_keys"] == ["oxe_bridge", "oxe_rt1"] and meta["default_unnorm_key"] is None
    assert meta["state_dim"] is None and meta["vectors"] == {}  # trained without state
    served_client = ModelClient(client.predict_action, setup)
    local_client = ModelClient(in_process(simpler_local), setup)
    task = "put the spoon on the towel"
    try:
        for image in frames(4, seed=1 if setup == "widowx_bridge" else 2):
            got_raw, got = served_client.step(image, task)
            want_raw, want = local_client.step(image, task)
            for key in want_raw:
                np.testing.assert_allclose(got_raw[key], want_raw[key], rtol=1e-5, atol=1e-5)
            for key in want:
                np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=1e-5)
            assert got["rot_axangle"].shape == (3,)
    finally:
        client.close()


def test_one_server_alternating_groups_unnormalises_with_each(simpler, simpler_server, simpler_local):
    _, stats = simpler
    client = WebsocketClientPolicy("127.0.0.1", simpler_server.port)
    image = frames(1, seed=3)[0]
    example = {"image": [image], "lang": "open the drawer"}
    answers = {}
    try:
        for i, key in enumerate(["oxe_bridge", "oxe_rt1"] * 2):
            reply = client.predict_action({"request_id": i, "examples": [example], "unnorm_key": key})
            assert reply["ok"] is True and reply["request_id"] == i
            actions, normalized = reply["data"]["actions"], reply["data"]["normalized_actions"]
            expected = simpler_local.infer_many([{CAMERA: image, "task": example["lang"]}], [key])
            np.testing.assert_allclose(actions, expected.actions, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(
                actions, minmax_unnormalise(normalized.astype(np.float64), stats[key]), rtol=1e-5, atol=1e-5
            )
            answers.setdefault(key, []).append(actions)
        np.testing.assert_allclose(answers["oxe_bridge"][0], answers["oxe_bridge"][1], rtol=1e-6, atol=1e-6)
        assert not np.allclose(answers["oxe_bridge"][0], answers["oxe_rt1"][0], atol=1e-3)
        # Examples of one request may name their own group; the request's key is the default.
        mixed = client.predict_action(
            {
                "request_id": "m",
                "unnorm_key": "oxe_bridge",
                "examples": [example, {**example, "unnorm_key": "oxe_rt1"}],
            }
        )
        np.testing.assert_allclose(
            mixed["data"]["actions"][0], answers["oxe_bridge"][0][0], rtol=1e-5, atol=1e-5
        )
        np.testing.assert_allclose(
            mixed["data"]["actions"][1], answers["oxe_rt1"][0][0], rtol=1e-5, atol=1e-5
        )
        # The session's key (init) applies to requests that name none.
        init = client.predict_action({"type": "init", "request_id": "s", "unnorm_key": "oxe_rt1"})
        assert init["ok"] is True and init["data"] == {"unnorm_key": "oxe_rt1"}
        session = client.predict_action({"request_id": "s2", "examples": [example]})
        np.testing.assert_allclose(session["data"]["actions"], answers["oxe_rt1"][0], rtol=1e-5, atol=1e-5)
        # An unknown key is an error naming both groups; without any key, the choices too.
        unknown = client.predict_action(
            {"request_id": "u-7", "examples": [example], "unnorm_key": "oxe_kuka"}
        )
        assert unknown["ok"] is False and "data" not in unknown
        assert "'oxe_kuka' is not a source" in unknown["error"]["message"]
        assert "oxe_bridge, oxe_rt1" in unknown["error"]["message"]
    finally:
        client.close()
    fresh = WebsocketClientPolicy("127.0.0.1", simpler_server.port)  # a new session has no key
    try:
        none = fresh.predict_action({"request_id": "n-1", "examples": [example]})
        assert none["ok"] is False and "oxe_bridge, oxe_rt1" in none["error"]["message"]
    finally:
        fresh.close()
    deadline = time.monotonic() + 10
    while "request_id='n-1'" not in simpler_server.output() and time.monotonic() < deadline:
        time.sleep(0.1)
    logged = [line for line in simpler_server.output().splitlines() if "error reply" in line]
    assert any("request_id='u-7'" in line and "oxe_kuka" in line for line in logged), logged
    assert any("request_id='n-1'" in line for line in logged), logged


def test_a_checkpoint_that_needs_state_says_so_and_logs_it(fetch_reach_checkpoint, caplog):
    """StarVLA's SimplerEnv client sends no state: the error names the cause, and is logged."""
    from lerobot_layerroute.serving import ServedPolicy
    from lerobot_layerroute.serving.protocols.starvla import StarVLAProtocol

    protocol = StarVLAProtocol(ServedPolicy(fetch_reach_checkpoint.path, seed=SEED))
    image = frames(1)[0]
    request = {
        "request_id": "r-42",
        "examples": [{"image": [image], "lang": "reach"}],
        "unnorm_key": "oxe_bridge",
    }
    with caplog.at_level(logging.WARNING, logger="lerobot_layerroute.serving.protocols.starvla"):
        reply = msgpack_numpy.unpackb(protocol.handle(msgpack_numpy.packb(request)))
    assert reply["ok"] is False and "data" not in reply  # StarVLA's client would raise KeyError: 'data'
    message = reply["error"]["message"]
    assert "trained with a state input" in message and "(16,)" in message and "without state" in message
    lines = [r.getMessage() for r in caplog.records if "error reply" in r.getMessage()]
    assert len(lines) == 1 and "request_id='r-42'" in lines[0] and "trained with a state input" in lines[0]
    assert "\n" not in lines[0]


# ---------------------------------------------------------------------------- statistics per instance
def test_two_policies_of_one_mixture_each_unnormalise_with_their_own(simpler, tmp_path):
    """Issue 22: as lerobot-eval loads them (policy first, then processors from its pretrained_path)."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    checkpoint, stats = simpler
    loaded = {}
    for name, _, _, _ in GROUPS:
        copy = shutil.copytree(checkpoint, tmp_path / name)  # two checkpoints of the same mixture
        config = PreTrainedConfig.from_pretrained(copy)
        config.pretrained_path, config.device, config.norm_source = copy, "cpu", name
        policy = get_policy_class(config.type).from_pretrained(copy, config=config)
        loaded[name] = policy
    processors = {
        name: make_pre_post_processors(policy_cfg=p.config, pretrained_path=p.config.pretrained_path)
        for name, p in loaded.items()
    }  # both loaded before either is used
    fixed = torch.linspace(-0.9, 0.9, 7)[None]
    for name, (_, post) in processors.items():
        got = post(fixed.clone()).numpy()
        np.testing.assert_allclose(
            got, minmax_unnormalise(fixed.numpy().astype(np.float64), stats[name]), rtol=1e-5, atol=1e-6
        )
    a, b = (processors[n][1](fixed.clone()) for n, *_ in GROUPS)
    assert not torch.allclose(a, b)


# ---------------------------------------------------------------------------- RoboCasa-GR1
@pytest.fixture(scope="module")
def gr1_checkpoint(tmp_path_factory, tiny_qwen_vl_dir) -> Path:
    from lerobot_layerroute.fixtures import save_initial_checkpoint
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    base = tmp_path_factory.mktemp("gr1")
    make_synthetic_dataset(
        base / "gr1", repo_id="local/gr1", cameras=("ego_view",), image_size=16, state_dim=44, action_dim=29
    )
    return save_initial_checkpoint(
        base / "checkpoint",
        dataset_root=base / "gr1",
        repo_id="local/gr1",
        tokenizer_dir=tiny_qwen_vl_dir,
        policy_type="starvla_layerroute",
        chunk_size=4,
        n_action_steps=4,
        observation_transforms=["layerroute_state_select", "layerroute_joint_sincos"],
        observation_transform_args={
            "layerroute_state_select": {"slices": [list(s) for s in GR1_SLICES]},
            "layerroute_joint_sincos": {"groups": [7, 7, 6, 6, 3]},
        },
        normalization_mapping={"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "MIN_MAX"},
    )


def gr1_observations(batch: int, seed: int = 4) -> dict:
    """What RoboCasa-GR1 hands ``PolicyWarper.step``: per-key joint angles (B, 1, n), ego views."""
    rng = np.random.default_rng(seed)
    obs = {
        f"state.{key}": rng.uniform(-np.pi, np.pi, (batch, 1, b - a))
        for key, (a, b) in zip(GR1_KEYS, GR1_SLICES, strict=True)
    }
    obs["video.ego_view"] = rng.integers(0, 256, (batch, 1, 240, 320, 3), dtype=np.uint8)
    obs["annotation.human.coarse_action"] = ["pick the apple and place it in the bowl", "close the drawer"][
        :batch
    ]
    return obs


def test_robocasa_policy_warper_sends_sincos_state_and_slices_29(gr1_checkpoint):
    import cv2 as cv

    from lerobot_layerroute.serving import ServedPolicy

    server = ServerProcess(gr1_checkpoint, "--protocol=starvla", f"--seed={SEED}", "--warmup=1")
    local = ServedPolicy(gr1_checkpoint, seed=SEED)
    observations = gr1_observations(2)
    try:
        server.wait(timeout=240)
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        meta = client.get_server_metadata()
        assert meta["state_dim"] == 44 and meta["encoded_state_dim"] == 58
        got = PolicyWarper(client.predict_action, unnorm_key="gr1").step(observations)["actions"]
        client.close()
    finally:
        server.stop()
    # In process from the raw 44-value state (joints at their GR1 slices): encoded once, by the checkpoint.
    raw = np.zeros((2, 44))
    for key, (a, b) in zip(GR1_KEYS, GR1_SLICES, strict=True):
        raw[:, a:b] = observations[f"state.{key}"][:, 0]
    local_obs = [
        {
            GR1_CAMERA: cv.resize(
                observations["video.ego_view"][i, 0], (224, 224), interpolation=cv.INTER_AREA
            ),
            "observation.state": raw[i].astype(np.float32),
            "task": observations["annotation.human.coarse_action"][i],
        }
        for i in range(2)
    ]
    actions = local.infer_many(local_obs).actions
    assert actions.shape == (2, 4, 29)
    offsets = {
        "left_arm": (0, 7),
        "right_arm": (7, 14),
        "left_hand": (14, 20),
        "right_hand": (20, 26),
        "waist": (26, 29),
    }
    for key, (a, b) in offsets.items():
        assert got[f"action.{key}"].shape == (2, 2, b - a)
        np.testing.assert_allclose(got[f"action.{key}"], actions[:, :2, a:b], rtol=1e-5, atol=1e-5)
    # The same 58 values in process equal the raw 44; values that are not sines and cosines are refused.
    encoded = PolicyWarper.normalize_state({k: observations[f"state.{k}"][:, 0] for k in GR1_KEYS})
    state58 = np.concatenate([encoded[k] for k in GR1_KEYS], axis=-1)
    again = local.infer_many([{**o, "observation.state": s} for o, s in zip(local_obs, state58, strict=True)])
    np.testing.assert_allclose(again.actions, actions, rtol=1e-5, atol=1e-5)
    from lerobot_layerroute.serving.policy import MalformedObservationError

    with pytest.raises(MalformedObservationError, match=r"does not re-encode to itself .*shape \(44,\)"):
        local.infer_many([{**local_obs[0], "observation.state": np.full(58, 0.9, dtype=np.float32)}])
    with pytest.raises(MalformedObservationError, match=r"must have shape \(44,\), got \(30,\)"):
        local.infer_many([{**local_obs[0], "observation.state": np.zeros(30, dtype=np.float32)}])


# ---------------------------------------------------------------------------- readiness
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_client_connecting_during_warm_up_gets_its_handshake_when_ready():
    """StarVLA's client retries only on a refused connection: nothing listens until warm."""
    from lerobot_layerroute.serving import PolicyServer, health

    warm = threading.Event()

    def warm_up(iterations: int) -> float:
        time.sleep(3.0)
        warm.set()
        return 3000.0

    policy = SimpleNamespace(max_frame_bytes=lambda: 1 << 20, warm_up=warm_up, checkpoint="fake")
    greeting = msgpack_numpy.packb({"env": "starvla_policy_server", "warm": True})
    protocol = SimpleNamespace(errors=0, greeting=lambda: greeting, handle=lambda m, s=None: m)
    port = _free_port()
    server = PolicyServer(policy, port=port, protocol=protocol, warmup=2)
    result = {}

    def connect():
        client = WebsocketClientPolicy("127.0.0.1", port, timeout=60)
        result["metadata"], result["refused"], result["warm"] = (
            client.get_server_metadata(),
            client.refused,
            warm.is_set(),
        )
        client.close()

    thread = threading.Thread(target=connect)
    thread.start()  # before the server starts warming up
    time.sleep(0.3)
    serving = threading.Thread(target=server.serve_forever, daemon=True)
    serving.start()
    time.sleep(0.5)
    assert not health("127.0.0.1", port) and not server.ready  # refused, not 503
    thread.join(timeout=60)
    try:
        assert result["metadata"] == {"env": "starvla_policy_server", "warm": True}
        assert result["refused"] >= 1 and result["warm"]
        assert server.ready and health("127.0.0.1", port)
    finally:
        server.stop()
        serving.join(timeout=10)
