"""Starts the a4a servers of the test session on free loopback ports: the tiny π0 and π0.5
checkpoints and a stage-one (affordance) π0; and, for the session cap, a tiny π0 that allows one
session. The server binary comes from ``A4A_SERVER_BIN`` or the repository's debug build
(``$CARGO_TARGET_DIR``, default ``target/``)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
STARTUP_TIMEOUT_S = 180


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _server_binary() -> Path:
    if os.environ.get("A4A_SERVER_BIN"):
        return Path(os.environ["A4A_SERVER_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    if not target.is_absolute():
        target = ROOT / target
    return target / "debug" / "a4a-server"


@contextlib.contextmanager
def _serve(log: Path, models: list[str], extra: tuple[str, ...] | list[str] = ()):
    """Runs the server on a free loopback port until it is SERVING; yields its address."""
    from a4a import Client

    binary = _server_binary()
    if not binary.is_file():
        pytest.fail(f"no server binary at {binary}: run `cargo build -p a4a-server` or set A4A_SERVER_BIN")
    addr = f"127.0.0.1:{_free_port()}"
    args = [str(binary), "serve", "--addr", addr, "--no-metrics", "--max-delay-ms", "2", *extra]
    for m in models:
        args += ["--model", m]
    with open(log, "wb") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        client = Client(addr, timeout=5)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited with {proc.returncode}:\n{log.read_text()}")
            try:
                if client.health("") == "SERVING":
                    break
            except Exception:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"server not SERVING after {STARTUP_TIMEOUT_S}s:\n{log.read_text()}")
            time.sleep(0.3)
        client.close()
        yield addr
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """The address (``host:port``) of a SERVING a4a server."""
    models = [
        f"pi0_tiny={ROOT / 'fixtures/pi0/pi0_tiny'}",
        f"pi05_tiny={ROOT / 'fixtures/pi0/pi05_tiny'}",
        f"pi0_affordance={ROOT / 'fixtures/affordance/pi0_stage1'}",
    ]
    with _serve(tmp_path_factory.mktemp("server") / "server.log", models) as addr:
        yield addr


@pytest.fixture(scope="session")
def one_session_server(tmp_path_factory):
    """A second server, tiny π0 only, that allows a single open session (``--max-sessions 1``)."""
    models = [f"pi0_tiny={ROOT / 'fixtures/pi0/pi0_tiny'}"]
    with _serve(tmp_path_factory.mktemp("server1") / "server.log", models, ["--max-sessions", "1"]) as addr:
        yield addr


@pytest.fixture()
def client(server):
    from a4a import Client

    with Client(server, timeout=60) as c:
        yield c
