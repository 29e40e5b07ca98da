"""openpi's real client (PyPI ``openpi-client==0.1.2``) against ``lerobot-layerroute-serve``.

openpi's client pins numpy<2, so it runs as a simulator-side client really runs: from a venv of
its own, ``.venv-openpi/`` (``make test`` builds it beside ``.venv/``), as a subprocess
(``openpi_client_script.py``) that loads observations from an ``.npz`` this test writes, calls
``WebsocketClientPolicy.infer`` and writes the returned actions back. The server is a
subprocess too (openpi protocol, ``--seed``); its answers must equal the in-process
``ServedPolicy.infer_many``, for both policy types.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from serving_protocol_utils import SEED, fetch_reach_frames, latency_line, save_starvla_checkpoint
from serving_utils import ServerProcess

REPO = Path(__file__).resolve().parents[1]
OPENPI_PYTHON = REPO / ".venv-openpi" / "bin" / "python"
SCRIPT = Path(__file__).resolve().parent / "openpi_client_script.py"
LATENCY_REQUESTS = 50

pytestmark = pytest.mark.timeout(300)


def openpi_python() -> Path:
    """The openpi venv's interpreter; a missing venv is a failure, not a skip."""
    if not OPENPI_PYTHON.is_file():
        pytest.fail(
            f"{OPENPI_PYTHON} is missing: openpi's client runs from its own venv; run `make test` "
            "(or `make openpi-venv`) to build .venv-openpi/ (openpi-client==0.1.2, typing_extensions)."
        )
    return OPENPI_PYTHON


@pytest.fixture(scope="module")
def frames():
    return fetch_reach_frames(4)


@pytest.fixture(scope="module", params=["pi05_layerroute", "starvla_layerroute"])
def checkpoint(request, tmp_path_factory) -> Path:
    if request.param == "pi05_layerroute":
        return request.getfixturevalue("fetch_reach_checkpoint").path
    return save_starvla_checkpoint(
        tmp_path_factory.mktemp("starvla") / "checkpoint",
        request.getfixturevalue("fetch_reach_dataset"),
        request.getfixturevalue("tiny_qwen_vl_dir"),
    )


def test_openpi_client_gets_the_in_process_actions(checkpoint, frames, tmp_path, capsys):
    from lerobot_layerroute.serving import ServedPolicy

    python = openpi_python()
    inputs, outputs = tmp_path / "observations.npz", tmp_path / "actions.npz"
    np.savez(
        inputs,
        images=np.stack([f.image for f in frames]),
        states=np.stack([f.state for f in frames]),
        tasks=np.array([f.task for f in frames]),
    )
    server = ServerProcess(checkpoint, f"--seed={SEED}")
    try:
        policy = ServedPolicy(checkpoint, seed=SEED)
        expected = policy.infer_many([f.lerobot() for f in frames]).actions
        port = server.wait(timeout=180)
        task_key = "prompt" if policy.config.type == "pi05_layerroute" else "task"
        env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
        done = subprocess.run(
            [
                *(str(python), str(SCRIPT), "127.0.0.1", str(port), str(inputs), str(outputs)),
                *(f"--task-key={task_key}", f"--latency={LATENCY_REQUESTS}"),
            ],
            capture_output=True,
            text=True,
            timeout=240,
            env=env,
        )
        assert done.returncode == 0, f"the openpi client failed:\n{done.stdout}\n{done.stderr}"
        assert server.proc.poll() is None, "the server died"
    finally:
        server.stop()
    with np.load(outputs) as out:
        result = {k: out[k] for k in out.files}
    assert str(result["numpy_version"]).startswith("1."), "openpi's client should run on its own numpy<2"
    metadata = json.loads(str(result["metadata"]))
    assert metadata["policy_type"] == policy.config.type and metadata["chunk_size"] == policy.chunk_size
    assert result["actions"].shape == (len(frames), policy.chunk_size, 4)
    np.testing.assert_allclose(result["actions"], expected, rtol=1e-4, atol=1e-5)
    assert "MalformedObservationError: missing observation.state" in str(result["error"])
    np.testing.assert_allclose(result["after_error"], expected[0], rtol=1e-4, atol=1e-5)
    assert len(result["round_trip_ms"]) == LATENCY_REQUESTS
    with capsys.disabled():
        print(
            "\n"
            + latency_line(
                f"openpi protocol (openpi-client 0.1.2), {policy.config.type}",
                list(result["round_trip_ms"]),
                list(result["infer_ms"]),
            )
        )
