"""How often refused CURVE clients try again, as the daemon's sockets see it (not a test).

A CURVE server PULL socket (what producers PUSH to) and PUB socket (what
subscribers SUB from), each with the daemon's ZAP authenticator and socket
monitor (``motiond.daemon.security``, ``motiond.daemon.monitor``), on
127.0.0.1. For each kind of refused client (the wrong server public key,
no CURVE, a client key not in the allow-list) one client socket connects
for ``--seconds`` and the failed handshakes the monitor counted are printed
by kind (count, and per second). The rate is the client's retry rate: libzmq's
``ZMQ_RECONNECT_IVL`` (100 ms by default) plus the handshake.

    .venv/bin/python bench/bench_curve_retries.py --seconds 3

docs/security.md has the latest figures.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
import time
from pathlib import Path

import zmq
import zmq.auth
from prometheus_client import CollectorRegistry

from motiond.daemon.metrics import HANDSHAKE_KINDS, DaemonMetrics
from motiond.daemon.monitor import SocketMonitor
from motiond.daemon.security import apply_client, apply_server, start_authenticator

CASES = ("wrong server key", "no CURVE", "refused client key")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="per case (default 3)")
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the monitor's own log lines
    root = Path(tempfile.mkdtemp(prefix="curve-"))
    try:
        run(root, args.seconds)
    finally:
        shutil.rmtree(root)


def run(root: Path, seconds: float) -> None:
    allow = root / "clients"
    allow.mkdir()
    keys = {}
    for name in ("server", "allowed", "refused"):
        _, secret = zmq.auth.create_certificates(root, name)
        keys[name] = zmq.auth.load_certificate(secret)
    shutil.copy(root / "allowed.key", allow)
    ctx = zmq.Context()
    auth = start_authenticator(ctx, str(allow))
    print(f"libzmq {zmq.zmq_version()}, pyzmq {zmq.pyzmq_version()}, {seconds:g} s per case")
    print(f"{'client':20} {'socket':12} " + " ".join(f"{k:>14}" for k in HANDSHAKE_KINDS))
    try:
        for server_kind, client_kind, label in (
            (zmq.PULL, zmq.PUSH, "PUSH->PULL"),
            (zmq.PUB, zmq.SUB, "SUB->PUB"),
        ):
            for case in CASES:
                counts = measure(ctx, keys, server_kind, client_kind, case, seconds)
                cells = (f"{n:4.0f} ({n / seconds:4.1f}/s)" for n in counts.values())
                print(f"{case:20} {label:12} " + " ".join(cells))
    finally:
        auth.stop()
        ctx.destroy(linger=0)


def measure(
    ctx: zmq.Context[zmq.Socket[bytes]],
    keys: dict[str, tuple[bytes, bytes | None]],
    server_kind: int,
    client_kind: int,
    case: str,
    seconds: float,
) -> dict[str, float]:
    registry = CollectorRegistry()
    monitor = SocketMonitor(DaemonMetrics(registry))
    server = ctx.socket(server_kind)
    server.linger = 0
    public, secret = keys["server"]
    assert secret is not None
    apply_server(server, public, secret)
    monitor.watch(server)
    port = server.bind_to_random_port("tcp://127.0.0.1")
    client = ctx.socket(client_kind)
    client.linger = 0
    if client_kind == zmq.SUB:
        client.subscribe(b"")
    if case != "no CURVE":
        server_public = zmq.curve_keypair()[0] if case == "wrong server key" else public
        mine, mine_secret = keys["refused"] if case == "refused client key" else keys["allowed"]
        assert mine_secret is not None
        apply_client(client, server_public, mine, mine_secret)
    client.connect(f"tcp://127.0.0.1:{port}")
    if client_kind == zmq.PUSH:
        client.send(b"frames", zmq.NOBLOCK)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        monitor.drain(timeout_ms=20)
    client.close(linger=0)
    monitor.drain(timeout_ms=100)
    monitor.close()
    server.close(linger=0)
    counts = {
        kind: registry.get_sample_value("motiond_curve_handshake_failures_total", {"kind": kind})
        or 0.0
        for kind in HANDSHAKE_KINDS
    }
    return counts


if __name__ == "__main__":
    main()
