"""``motiond proxy`` on real sockets: one endpoint for the predictions of several replicas."""

from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

import pytest
import zmq
from conftest import Bind

from motiond.daemon.proxy import Proxy
from motiond.errors import ConfigError

WAIT = 10.0


def receive_all(sub: zmq.Socket[Any], pubs: list[zmq.Socket[Any]], want: int) -> list[list[bytes]]:
    """Publish on every replica until ``want`` messages came through (subscriptions travel)."""
    got: list[list[bytes]] = []
    deadline = time.monotonic() + WAIT
    while len(got) < want:
        assert time.monotonic() < deadline, f"only {got} came through the proxy"
        for i, pub in enumerate(pubs):
            pub.send_multipart([b"motion/a/", b"from %d" % i])
            pub.send_multipart([b"motion/b/", b"from %d" % i])
        while sub.poll(50):
            got.append(sub.recv_multipart())
    return got


def test_the_proxy_forwards_every_replica_and_only_what_is_subscribed(
    bind: Bind, context: zmq.Context[Any]
) -> None:
    (pub1, end1), (pub2, end2) = bind(zmq.PUB), bind(zmq.PUB)
    proxy = Proxy([end1, end2], "tcp://127.0.0.1:*", context=context)
    endpoint = proxy.start()
    assert endpoint.startswith("tcp://127.0.0.1:")
    sub = context.socket(zmq.SUB)
    sub.linger = 0
    sub.subscribe(b"motion/a/")
    sub.connect(endpoint)
    try:
        got = receive_all(sub, [pub1, pub2], want=20)
        assert {topic for topic, _ in got} == {b"motion/a/"}  # motion/b/ is not subscribed
        assert {payload for _, payload in got} == {b"from 0", b"from 1"}
    finally:
        sub.close()
        proxy.close()
    assert proxy._thread is not None
    assert not proxy._thread.is_alive()


def test_the_proxy_needs_replicas_and_a_bindable_endpoint(context: zmq.Context[Any]) -> None:
    with pytest.raises(ConfigError, match="at least one --from"):
        Proxy([], "tcp://127.0.0.1:*", context=context)
    with pytest.raises(ConfigError, match="motiond proxy"):
        Proxy(["tcp://127.0.0.1:1"], "nonsense://x", context=context).start()


def test_motiond_proxy_stops_on_sigterm(bind: Bind, context: zmq.Context[Any]) -> None:
    pub, end = bind(zmq.PUB)
    proc = subprocess.Popen(
        [sys.executable, "-m", "motiond.cli", "proxy", "--from", end, "--bind",
         "tcp://127.0.0.1:*"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # the ready line names the bound endpoint
        assert "proxy: subscribers on tcp://127.0.0.1:" in line, line
        endpoint = line.split("subscribers on ")[1].split(",")[0].strip()
        sub = context.socket(zmq.SUB)
        sub.linger = 0
        sub.subscribe(b"")
        sub.connect(endpoint)
        got = receive_all(sub, [pub], want=2)
        assert got[0][0] in (b"motion/a/", b"motion/b/")
        proc.terminate()
        assert proc.wait(WAIT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT)
