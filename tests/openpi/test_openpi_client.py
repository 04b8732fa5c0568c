"""a4a's openpi endpoint driven by the real `openpi-client` (WebsocketClientPolicy and
ActionChunkBroker), as openpi's LIBERO example does: no a4a code on the client side."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from openpi_client import action_chunk_broker, websocket_client_policy

ROOT = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 180


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """a4a serving the tiny LIBERO-shaped π0 (two 224x224 cameras, 8-value state, 7-D actions)
    with the openpi endpoint on; yields (host, port)."""
    binary = Path(os.environ["A4A_SERVER_BIN"])
    grpc_port, openpi_port = _free_port(), _free_port()
    log = tmp_path_factory.mktemp("server") / "server.log"
    args = [
        str(binary), "serve", "--addr", f"127.0.0.1:{grpc_port}", "--no-metrics", "--max-delay-ms", "5",
        "--model", f"pi0_libero={ROOT / 'fixtures/pi0/pi0_tiny'}",
        "--openpi-addr", f"127.0.0.1:{openpi_port}", "--openpi-keys", "libero",
    ]
    with open(log, "wb") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited with {proc.returncode}:\n{log.read_text()}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{openpi_port}/healthz", timeout=2) as r:
                    if r.status == 200 and b"listening" in log.read_bytes():
                        break
            except (urllib.error.URLError, ConnectionError, OSError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"no openpi endpoint after {STARTUP_TIMEOUT_S}s:\n{log.read_text()}")
            time.sleep(0.3)
        yield "127.0.0.1", openpi_port
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def libero_observation(rng: np.random.Generator, prompt: str = "put the bowl on the plate") -> dict:
    """The keys and dtypes openpi's examples/libero/main.py sends."""
    return {
        "observation/image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8),  # float64, as the example builds it
        "prompt": prompt,
    }


def test_health_route_and_plain_http(server):
    host, port = server
    with urllib.request.urlopen(f"http://{host}:{port}/healthz") as r:
        assert r.status == 200
        assert r.read() == b"OK\n"
        assert r.headers["Content-Type"] == "text/plain; charset=utf-8"
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"http://{host}:{port}/healthz?x=1")
    assert e.value.code == 426


def test_websocket_client_policy_infers_actions(server):
    host, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    assert policy.get_server_metadata() == {}
    rng = np.random.default_rng(0)
    out = policy.infer(libero_observation(rng))
    actions = out["actions"]
    assert actions.shape == (50, 7) and actions.dtype == np.float32
    assert np.isfinite(actions).all()
    assert out["policy_timing"]["infer_ms"] > 0
    assert out["server_timing"]["infer_ms"] >= out["policy_timing"]["infer_ms"]
    second = policy.infer(libero_observation(rng))
    assert "prev_total_ms" in second["server_timing"]
    # Any path is the same endpoint (third-party clients mount it under a prefix).
    other = websocket_client_policy.WebsocketClientPolicy(host=f"ws://{host}:{port}/v1/robot/openpi")
    assert other.infer(libero_observation(rng))["actions"].shape == (50, 7)


def test_action_chunk_broker_executes_chunk_prefixes(server):
    host, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=5)
    rng = np.random.default_rng(1)
    actions = [broker.infer(libero_observation(rng))["actions"] for _ in range(12)]
    assert all(a.shape == (7,) for a in actions)
    # Steps 0-4 come from one chunk, 5-9 from the next: the broker re-queried every 5 steps.
    assert not np.array_equal(actions[0], actions[5])


def test_errors_are_a_text_frame_then_close_1011(server):
    host, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    obs = libero_observation(np.random.default_rng(2))
    obs["observation/state"] = np.zeros(3)
    with pytest.raises(RuntimeError, match="Error in inference server") as e:
        policy.infer(obs)
    assert "INVALID_ARGUMENT" in str(e.value) and "observation.state" in str(e.value)


def test_clients_do_not_block_each_other(server):
    host, port = server
    results: list[tuple[int, float]] = []
    errors: list[BaseException] = []

    def robot(seed: int) -> None:
        try:
            policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
            rng = np.random.default_rng(seed)
            for _ in range(3):
                out = policy.infer(libero_observation(rng))
                results.append((seed, float(out["actions"][0, 0])))
        except BaseException as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=robot, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    assert len(results) == 12


TOKEN = "openpi-test-token-0123456789"


def test_tokens_from_the_api_key_header(tmp_path):
    """With tokens configured, openpi's `api_key` (sent as `Authorization: Api-Key <key>`) is the
    bearer token; a client without one is refused at the upgrade."""
    binary = Path(os.environ["A4A_SERVER_BIN"])
    grpc_port, openpi_port = _free_port(), _free_port()
    log = tmp_path / "server.log"
    env = dict(os.environ, A4A_AUTH_TOKENS=f"predict {TOKEN}")
    args = [
        str(binary), "serve", "--addr", f"127.0.0.1:{grpc_port}", "--no-metrics",
        "--model", f"pi0_libero={ROOT / 'fixtures/pi0/pi0_tiny'}", "--openpi-addr", f"127.0.0.1:{openpi_port}",
    ]
    with open(log, "wb") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while b"listening" not in log.read_bytes():
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.3)
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=openpi_port, api_key=TOKEN)
        assert policy.infer(libero_observation(np.random.default_rng(3)))["actions"].shape == (50, 7)
        with pytest.raises(Exception, match="401"):
            websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=openpi_port)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
