"""The policy server under hostile frames: refused dtypes, forged shapes, size bounds, seeded fuzzing.

A module fixture starts ``lerobot-layerroute-serve --seed`` as a subprocess on an untrained
tiny ``pi05_layerroute`` FetchReach checkpoint. After every bad frame the process
must still run and answer a good observation with exactly the actions it gave before.
The default run fuzzes the first 400 frames of the seeded sequence (every kind of bad frame
many times); ``make test-all`` (``slow``) fuzzes all 2000.
"""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
from serving_utils import ServerProcess

from lerobot_layerroute.serving import msgpack_numpy

CAMERA = "observation.images.external_camera_0"
#: Frames of the seeded fuzz sequence: the first 400 in the default run, all 2000 in ``slow``.
FUZZ_FRAMES = 400
FUZZ_FRAMES_SLOW = 2000

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def server(tmp_path_factory, fetch_reach_dataset, fetch_tokenizer_dir):
    """The FetchReach checkpoint's architecture with one denoising step, so fuzzing stays cheap."""
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    checkpoint = save_initial_checkpoint(
        tmp_path_factory.mktemp("hostile") / "checkpoint",
        dataset_root=fetch_reach_dataset.root,
        repo_id=fetch_reach_dataset.repo_id,
        tokenizer_dir=fetch_tokenizer_dir,
        chunk_size=4,
        n_action_steps=4,
        num_inference_steps=1,
        tokenizer_max_length=40,
    )
    srv = ServerProcess(checkpoint, "--seed=3")
    srv.wait(timeout=180)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def good() -> dict:
    from lerobot_layerroute.envs.wrapper import make_robotics_env

    env = make_robotics_env("FetchReach-v4")
    try:
        obs, _ = env.reset(seed=0)
        return {
            CAMERA: obs["pixels"]["external_camera_0"],
            "observation.state": obs["agent_pos"],
            "task": env.task_description,
        }
    finally:
        env.close()


class Connection:
    """A raw WebSocket connection: send any frame, get the raw reply."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=60)
        self.metadata = msgpack_numpy.unpackb(self.ws.recv(timeout=60))

    def send(self, frame: bytes | str) -> bytes | str:
        self.ws.send(frame)
        return self.ws.recv(timeout=60)

    def close(self) -> None:
        self.ws.close()


def _ndarray(data: bytes, dtype: object, shape: object) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def _object_array() -> dict:
    """An 8-element object array whose "pointers" are client bytes (the frame that crashed numpy)."""
    return _ndarray(b"\x41" * 64, "|O", [8])


def _actions(reply: bytes | str) -> np.ndarray:
    assert isinstance(reply, bytes), reply
    return msgpack_numpy.unpackb(reply)["actions"]


# ------------------------------------------------------------------ the decoder alone
@pytest.mark.parametrize(
    "dtype", ["|O", "O", "|V8", "<c8", "<c16", "f4,O", "(2,)f4", "<U3", "|S4", "<M8[s]", "<f16", "zz"]
)
def test_decoder_refuses_unsafe_dtypes_in_arrays_and_scalars(dtype):
    for value in (_ndarray(b"\x00" * 64, dtype, [8]), {b"__npgeneric__": True, b"data": 1, b"dtype": dtype}):
        with pytest.raises(msgpack_numpy.FrameDecodeError, match="dtype"):
            msgpack_numpy.unpackb(msgpack.packb({"x": value}, use_bin_type=True))


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (_ndarray(b"\x00" * 12, "<f4", [4]), "needs 16 bytes, the frame holds 12"),
        (_ndarray(b"\x00" * 16, "<f4", [2]), "needs 8 bytes, the frame holds 16"),
        (_ndarray(b"", "<f4", [-1]), "shape sizes must be integers"),
        (_ndarray(b"", "<f4", [1 << 40, 1 << 40]), "shape sizes must be integers|more than"),
        (_ndarray(b"", "<f4", [65536, 65536]), "more than"),
        (_ndarray(b"", "<f4", [1] * 9), "at most 8 sizes"),
        (_ndarray(b"", "<f4", "44"), "shape must be a list"),
        (_ndarray(b"", "<f4", [True]), "shape sizes must be integers"),
        (_ndarray("not bytes", "<f4", [9]), "array data must be binary"),
        ({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}, "scalar needs"),
        ({b"__npgeneric__": True, b"data": 300, b"dtype": "|i1"}, "not a int8 value"),
        ({b"nd": True, b"type": "|O", b"kind": b"", b"shape": [2], b"data": b"\x00" * 16}, "dtype"),
        ({b"nd": True, b"type": "<f4", b"kind": b"V", b"shape": [2], b"data": b"\x00" * 8}, "kind"),
    ],
)
def test_decoder_names_what_is_wrong(value, message):
    with pytest.raises(msgpack_numpy.FrameDecodeError, match=message):
        msgpack_numpy.unpackb(msgpack.packb({"x": value}, use_bin_type=True))


def test_decoder_bounds_nesting_and_declared_sizes():
    nested: object = 1
    for _ in range(17):
        nested = [nested]
    with pytest.raises(msgpack_numpy.FrameDecodeError, match="deeper than 16"):
        msgpack_numpy.unpackb(msgpack.packb(nested))
    for header in (
        b"\xc6" + struct.pack(">I", 1 << 31),
        b"\xdd" + struct.pack(">I", 1 << 31),
        b"\xdf" + struct.pack(">I", 1 << 31),
    ):
        with pytest.raises(msgpack_numpy.FrameDecodeError, match="not valid msgpack"):
            msgpack_numpy.unpackb(header + b"\x00" * 16)
    with pytest.raises(msgpack_numpy.FrameDecodeError, match="not valid msgpack"):
        msgpack_numpy.unpackb(b"\x91" * 5000 + b"\xc0")


def test_decoded_bools_are_bools():
    decoded = msgpack_numpy.unpackb(
        msgpack.packb({"b": _ndarray(b"\x00\x01\x02\xff", "|b1", [4])}, use_bin_type=True)
    )
    assert decoded["b"].dtype == np.bool_ and decoded["b"].tolist() == [False, True, True, True]


# ------------------------------------------------------------------ the running server
def test_object_dtype_frames_leave_the_process_alive(server, good):
    """The frames that made numpy read client bytes as object pointers: in __ctrl__ and in a state list."""
    connection = Connection(server.wait(0))
    try:
        reference = _actions(connection.send(msgpack_numpy.packb(good)))
        forged = [
            msgpack.packb({"__ctrl__": _object_array()}, use_bin_type=True),
            msgpack.packb({"__ctrl__": [_object_array()]}, use_bin_type=True),
            msgpack.packb(
                {
                    CAMERA: _ndarray(good[CAMERA].tobytes(), "|u1", list(good[CAMERA].shape)),
                    "observation.state": [_object_array()],
                    "task": good["task"],
                },
                use_bin_type=True,
            ),
            msgpack.packb(
                {"observation.state": {b"__npgeneric__": True, b"data": 7, b"dtype": "|O"}}, use_bin_type=True
            ),
        ]
        assert all(len(forged[i]) < 200 for i in (0, 1, 3))  # about 100 bytes each
        for frame in forged:
            reply = connection.send(frame)
            assert (
                isinstance(reply, str)
                and reply.startswith("MalformedObservationError: ")
                and "dtype" in reply
            )
            assert server.proc.poll() is None, server.output()[-3000:]
            np.testing.assert_array_equal(_actions(connection.send(msgpack_numpy.packb(good))), reference)
    finally:
        connection.close()
    assert server.proc.poll() is None


def test_a_frame_over_the_size_limit_closes_only_its_connection(server, good):
    from websockets.exceptions import ConnectionClosed

    port = server.wait(0)
    limit = int(
        next(line for line in server.lines if "frames up to" in line).split("frames up to")[1].split()[0]
    )
    assert 1 << 20 < limit < 64 << 20  # derived from one 64x64 camera and a 16-D state, with margin
    keeper = Connection(port)
    reference = _actions(keeper.send(msgpack_numpy.packb(good)))
    big = Connection(port)
    big.ws.send(b"\x00" * (limit + 1))
    with pytest.raises(ConnectionClosed) as closed:
        big.ws.recv(timeout=60)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009  # message too big
    np.testing.assert_array_equal(_actions(keeper.send(msgpack_numpy.packb(good))), reference)
    keeper.close()
    assert server.proc.poll() is None


def _fuzz_frames(good_frame: bytes, count: int, seed: int):
    """``count`` seeded (kind, frame) pairs: random, truncated, mutated, forged, deep, huge, mistyped.

    Kind 2 flips a few bytes of the good frame, which often still is a valid observation;
    every other kind is never one.
    """
    rng = np.random.default_rng(seed)
    dtypes = ["|O", "|V4", "<c8", "f4,O", "<U2", "<f4", "|u1", "<i8", "|b1", "<f16", 7, None, b"\xff\xfe"]
    shapes = [[3], [-3], [1 << 31], [64, 64, 3], [], [2, 2], "x", [1.5], [[2]], None, [0], [1 << 20, 1 << 20]]
    for i in range(count):
        kind = i % 9
        if kind == 0:
            yield kind, rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:
            yield kind, good_frame[: int(rng.integers(0, len(good_frame)))]
        elif kind == 2:
            frame = bytearray(good_frame)
            for pos in rng.integers(0, len(frame), int(rng.integers(1, 9))):
                frame[pos] = int(rng.integers(0, 256))
            yield kind, bytes(frame)
        elif kind == 3:
            value = _ndarray(
                rng.bytes(int(rng.integers(0, 80))),
                dtypes[rng.integers(len(dtypes))],
                shapes[rng.integers(len(shapes))],
            )
            key = [CAMERA, "observation.state", "__ctrl__", "task"][rng.integers(4)]
            yield (
                kind,
                msgpack.packb(
                    {key: value, "task": "reach"} if key != "task" else {key: value}, use_bin_type=True
                ),
            )
        elif kind == 4:
            depth = int(rng.integers(10, 3000))
            yield kind, (b"\x91" if rng.random() < 0.5 else b"\x81\xa1k") * depth + b"\xc0"
        elif kind == 5:  # container and binary headers declaring huge sizes, then little data
            head = [b"\xc6", b"\xdb", b"\xdd", b"\xdf", b"\xc9"][rng.integers(5)]
            yield (
                kind,
                (
                    head
                    + struct.pack(">I", int(rng.integers(1 << 20, 1 << 32)))
                    + rng.bytes(int(rng.integers(0, 64)))
                ),
            )
        elif kind == 6:
            wrong = [
                1,
                "obs",
                None,
                [1, 2],
                {1: 2},
                {"task": 5},
                {"__ctrl__": None},
                {CAMERA: "img", "task": "t"},
                2.5,
                {"task": "x" * 5000},
            ]
            yield kind, msgpack.packb(wrong[rng.integers(len(wrong))], use_bin_type=True)
        elif kind == 7:
            data = ["x", (1 << 64) - 1, 1.5, None, True][rng.integers(5)]
            scalar = {b"__npgeneric__": True, b"data": data, b"dtype": dtypes[rng.integers(len(dtypes))]}
            yield kind, msgpack.packb({"observation.state": scalar, "task": "t"}, use_bin_type=True)
        else:
            yield kind, "text frame " + "é" * int(rng.integers(0, 50))


@pytest.mark.parametrize(
    "frames",
    [FUZZ_FRAMES, pytest.param(FUZZ_FRAMES_SLOW, marks=pytest.mark.slow)],
    ids=lambda n: f"{n}frames",
)
def test_seeded_fuzzing_never_changes_the_answer(server, good, frames):
    connection = Connection(server.wait(0))
    good_frame = msgpack_numpy.packb(good)
    reference = _actions(connection.send(good_frame))
    refused = 0
    try:
        for i, (kind, frame) in enumerate(_fuzz_frames(good_frame, frames, seed=0)):
            reply = connection.send(frame)
            if kind != 2:  # every frame but a byte-flipped good one is refused with an error frame
                assert isinstance(reply, str) and reply.startswith("MalformedObservationError: "), (i, reply)
                refused += 1
            assert server.proc.poll() is None, f"frame {i} killed the server:\n{server.output()[-3000:]}"
            np.testing.assert_array_equal(
                _actions(connection.send(good_frame)), reference, err_msg=f"after frame {i}"
            )
    finally:
        connection.close()
    assert refused > 0.8 * frames
