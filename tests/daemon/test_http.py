"""The metrics and health HTTP server, over real HTTP on 127.0.0.1."""

from __future__ import annotations

import http.client
import socket
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry, Counter

from motiond.daemon.http import HealthServer

TIMEOUT = 5.0


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def served(clock: FakeClock) -> Iterator[tuple[HealthServer, str]]:
    registry = CollectorRegistry()
    Counter("motiond_test_things", "Things.", registry=registry).inc(3)
    health = HealthServer(registry, stale_after=5.0, clock=clock)
    _, port = health.start("127.0.0.1", 0)
    try:
        yield health, f"http://127.0.0.1:{port}"
    finally:
        health.stop()


def get(url: str, accept: str | None = None) -> tuple[int, str, bytes]:
    request = urllib.request.Request(url, headers={"Accept": accept} if accept else {})
    try:
        with urllib.request.urlopen(request, timeout=TIMEOUT) as response:
            return response.status, response.headers["Content-Type"], response.read()
    except urllib.error.HTTPError as err:
        with err:
            return err.code, err.headers["Content-Type"], err.read()


def test_metrics(served: tuple[HealthServer, str]) -> None:
    _, base = served
    status, content_type, body = get(base + "/metrics")
    assert status == 200
    assert content_type == "text/plain; version=0.0.4; charset=utf-8"
    assert b"motiond_test_things_total 3.0" in body
    status, content_type, body = get(base + "/metrics", "application/openmetrics-text")
    assert status == 200
    assert content_type.startswith("application/openmetrics-text")
    assert body.endswith(b"# EOF\n")


def test_healthz_follows_the_heartbeat(served: tuple[HealthServer, str], clock: FakeClock) -> None:
    health, base = served
    assert get(base + "/healthz")[::2] == (200, b"ok\n")
    clock.now += 6
    status, _, body = get(base + "/healthz")
    assert status == 503
    assert b"6.0 s ago" in body
    health.beat()
    assert get(base + "/healthz")[0] == 200


def test_readyz_follows_the_flag(served: tuple[HealthServer, str]) -> None:
    health, base = served
    assert get(base + "/readyz")[::2] == (503, b"not ready\n")
    health.set_ready(True)
    assert get(base + "/readyz")[::2] == (200, b"ready\n")
    health.set_ready(False)
    assert get(base + "/readyz")[0] == 503


def test_other_paths_are_404(served: tuple[HealthServer, str]) -> None:
    _, base = served
    assert get(base + "/")[0] == 404
    assert get(base + "/metricsx")[0] == 404
    assert get(base + "/healthz?verbose=1")[0] == 200


def test_head(served: tuple[HealthServer, str]) -> None:
    _, base = served
    request = urllib.request.Request(base + "/readyz", method="HEAD")
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(request, timeout=TIMEOUT)
    assert info.value.code == 503
    info.value.close()


def test_stop_is_bounded_and_frees_the_port() -> None:
    health = HealthServer(CollectorRegistry())
    _, port = health.start("127.0.0.1", 0)
    with pytest.raises(RuntimeError, match="already running"):
        health.start("127.0.0.1", 0)
    health.stop(timeout=2.0)
    health.stop()  # idempotent
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1.0)
    # The same port can be bound again at once.
    again = HealthServer(CollectorRegistry())
    _, same = again.start("127.0.0.1", port)
    again.stop()
    assert same == port


def test_connections_beyond_the_cap_are_closed_and_the_rest_served() -> None:
    health = HealthServer(CollectorRegistry(), max_connections=2, request_timeout=TIMEOUT)
    _, port = health.start("127.0.0.1", 0)
    idle = []
    try:
        for _ in range(2):  # connect, send nothing: each holds a slot
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT))
        deadline = time.monotonic() + TIMEOUT
        while True:  # the two are taken once the server has accepted them
            extra = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT)
            extra.sendall(b"GET /readyz HTTP/1.0\r\n\r\n")
            answer = extra.recv(100)
            extra.close()
            if answer == b"":
                break  # closed unanswered: the cap
            assert time.monotonic() < deadline, "a third connection was still served"
        idle.pop().close()  # a slot frees once its handler times out or the peer goes
        deadline = time.monotonic() + TIMEOUT + 2
        while True:
            try:
                if get(f"http://127.0.0.1:{port}/readyz")[0] == 503:
                    break
            except (OSError, http.client.HTTPException):
                pass  # closed unanswered: the freed slot is not released yet
            assert time.monotonic() < deadline, "no request served after a slot freed"
    finally:
        for sock in idle:
            sock.close()
        health.stop()
    with pytest.raises(ValueError, match="max_connections"):
        HealthServer(CollectorRegistry(), max_connections=0)
