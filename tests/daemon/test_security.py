"""CURVE: allowed clients exchange messages, refused ones do not and are counted."""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zmq
import zmq.auth
from prometheus_client import CollectorRegistry

from motiond.daemon.metrics import DaemonMetrics
from motiond.daemon.monitor import SocketMonitor
from motiond.daemon.security import (
    apply_client,
    apply_server,
    load_client_keys,
    load_public_key,
    load_server_keys,
    reload_allow_list,
    start_authenticator,
)
from motiond.errors import ConfigError

WAIT_S = 3.0


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("curve")
    allow = root / "clients"
    allow.mkdir()
    paths: dict[str, Path] = {"root": root, "allow": allow}
    for name in ("server", "alice", "bob"):
        public, secret = zmq.auth.create_certificates(root, name)
        paths[name] = Path(secret)
        paths[name + ".pub"] = Path(public)
    shutil.copy(paths["alice.pub"], allow)  # only alice's public key is allowed
    return paths


class Server:
    """A CURVE PULL server with authenticator and handshake monitor."""

    def __init__(self, ctx: zmq.Context[Any], certs: dict[str, Path], kind: int = zmq.PULL):
        self.registry = CollectorRegistry()
        self.metrics = DaemonMetrics(self.registry)
        self.auth = start_authenticator(ctx, str(certs["allow"]))
        self.public, secret = load_server_keys(certs["server"])
        self.socket = ctx.socket(kind)
        self.socket.linger = 0
        apply_server(self.socket, self.public, secret)
        self.monitor = SocketMonitor(self.metrics)
        self.monitor.watch(self.socket, connections=kind == zmq.PULL)
        self.port = self.socket.bind_to_random_port("tcp://127.0.0.1")

    def failures(self, kind: str) -> float:
        value = self.registry.get_sample_value(
            "motiond_curve_handshake_failures_total", {"kind": kind}
        )
        assert value is not None
        return value

    def wait_for_failure(self, kind: str) -> bool:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            self.monitor.drain(timeout_ms=50)
            if self.failures(kind) >= 1:
                return True
        return False

    def close(self) -> None:
        self.monitor.close()
        self.socket.close(linger=0)
        self.auth.stop()


@pytest.fixture
def server(context: zmq.Context[Any], certs: dict[str, Path]) -> Iterator[Server]:
    srv = Server(context, certs)
    try:
        yield srv
    finally:
        srv.close()


def client(
    ctx: zmq.Context[Any], server: Server, cert: Path | None, server_key: bytes | None = None
) -> zmq.Socket[Any]:
    sock = ctx.socket(zmq.PUSH)
    sock.linger = 0
    if cert is not None:
        public, secret = load_client_keys(cert)
        apply_client(sock, server_key or server.public, public, secret)
    sock.connect(f"tcp://127.0.0.1:{server.port}")
    return sock


def test_allowed_client_exchanges_a_message(context, certs, server) -> None:
    push = client(context, server, certs["alice"])
    push.send(b"hello", zmq.NOBLOCK)
    assert server.socket.poll(int(WAIT_S * 1000)), "an allowed client's message did not arrive"
    assert server.socket.recv() == b"hello"
    server.monitor.drain(timeout_ms=50)
    assert server.monitor.failures == 0
    push.close()


def test_refused_key_is_not_delivered_and_counted(context, certs, server) -> None:
    push = client(context, server, certs["bob"])
    push.send(b"let me in", zmq.NOBLOCK)
    assert server.wait_for_failure("auth")
    assert not server.socket.poll(200)
    assert server.failures("protocol") == 0
    push.close()


@pytest.mark.parametrize("case", ["wrong server key", "no curve"])
def test_protocol_failures_are_counted(context, certs, server, case) -> None:
    if case == "no curve":
        push = client(context, server, None)
    else:
        push = client(context, server, certs["alice"], server_key=zmq.curve_keypair()[0])
    push.send(b"x", zmq.NOBLOCK)
    assert server.wait_for_failure("protocol")
    assert not server.socket.poll(100)
    push.close()


def test_a_retrying_client_floods_neither_log_nor_metrics(context, certs, server, caplog) -> None:
    """A client with the wrong server key reconnects every 100 ms (libzmq's default).

    Each attempt counts, under one series; the log says it once (then once a
    minute); a failed handshake is no ingest disconnect.
    """
    caplog.set_level(logging.INFO, logger="motiond.daemon.monitor")
    push = client(context, server, certs["alice"], server_key=zmq.curve_keypair()[0])
    push.send(b"x", zmq.NOBLOCK)
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline:
        server.monitor.drain(timeout_ms=50)
    push.close()
    # About 7 a second were measured; 4 in 1.5 s leaves room for a loaded machine.
    assert server.failures("protocol") >= 4
    series = server.registry.collect()
    handshake = next(m for m in series if m.name == "motiond_curve_handshake_failures")
    assert {s.labels["kind"] for s in handshake.samples if s.name.endswith("_total")} == {
        "auth", "protocol", "other"
    }  # fmt: skip
    lines = [r for r in caplog.records if getattr(r, "event", None) == "handshake_failed"]
    assert len(lines) == 1, [r.getMessage() for r in lines]
    assert "(protocol)" in lines[0].getMessage()
    assert f"tcp://127.0.0.1:{server.port}" in lines[0].getMessage()
    assert server.monitor.disconnects == 0
    assert server.registry.get_sample_value("motiond_ingest_disconnects_total") == 0


def test_publish_socket_reaches_only_allowed_subscribers(context, certs) -> None:
    srv = Server(context, certs, kind=zmq.PUB)
    subs = {}
    try:
        for name in ("alice", "bob"):
            sub = context.socket(zmq.SUB)
            sub.linger = 0
            public, secret = load_client_keys(certs[name])
            apply_client(sub, srv.public, public, secret)
            sub.subscribe(b"")
            sub.connect(f"tcp://127.0.0.1:{srv.port}")
            subs[name] = sub
        # PUB drops until a subscription arrives: publish until alice hears one.
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not subs["alice"].poll(20):
            srv.socket.send(b"status/")
        assert subs["alice"].recv() == b"status/"
        assert srv.wait_for_failure("auth")
        assert not subs["bob"].poll(50)
    finally:
        for sub in subs.values():
            sub.close(linger=0)
        srv.close()


def test_background_monitor_thread(context, certs) -> None:
    srv = Server(context, certs)
    seen: list[tuple[str, str]] = []
    srv.monitor.on_failure = lambda kind, endpoint: seen.append((kind, endpoint))
    srv.monitor.start()
    push = client(context, srv, certs["bob"])
    try:
        push.send(b"x", zmq.NOBLOCK)
        deadline = time.monotonic() + WAIT_S
        while not seen and time.monotonic() < deadline:
            time.sleep(0.02)
        assert seen
        assert seen[0][0] == "auth"
        assert seen[0][1].startswith("tcp://127.0.0.1:")
    finally:
        push.close()
        srv.close()


def test_reload_allow_list(context, certs, tmp_path) -> None:
    allow = tmp_path / "clients"
    allow.mkdir()
    shutil.copy(certs["bob.pub"], allow)
    auth = start_authenticator(context, str(allow))
    try:
        shutil.copy(certs["alice.pub"], allow)
        assert reload_allow_list(auth, str(allow)) == 2
        for p in allow.iterdir():
            p.unlink()
        with pytest.raises(ConfigError, match="no client public keys"):
            reload_allow_list(auth, str(allow))
    finally:
        auth.stop()


def test_key_file_errors(certs, tmp_path, context) -> None:
    public, secret = load_server_keys(certs["server"])
    assert len(public) == len(secret) == 40
    assert load_public_key(certs["server.pub"]) == public
    assert load_public_key(certs["server"]) == public
    with pytest.raises(ConfigError, match="does not exist"):
        load_server_keys(tmp_path / "missing.key_secret")
    with pytest.raises(ConfigError, match="holds only a public key"):
        load_server_keys(certs["server.pub"])
    junk = tmp_path / "junk.key_secret"
    junk.write_text("hello\n")
    with pytest.raises(ConfigError, match=r"not a zmq\.auth certificate"):
        load_server_keys(junk)
    short = tmp_path / "short.key_secret"
    short.write_text('curve\n    public-key = "abc"\n    secret-key = "def"\n')
    with pytest.raises(ConfigError, match="40-character Z85"):
        load_server_keys(short)
    with pytest.raises(ConfigError, match="not a directory"):
        start_authenticator(context, str(tmp_path / "nowhere"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="no client public keys"):
        start_authenticator(context, str(empty))
