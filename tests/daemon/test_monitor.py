"""Ingest connections seen by the socket monitor: an oversized message shows up, with its peer."""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zmq
from daemon_helpers import PROBE, WAIT, make_config, metric, pusher, serving, wait_for
from zmq.utils.monitor import recv_monitor_message

pytestmark = pytest.mark.data

LIMIT = 1024  # max_message_bytes of these tests


def connection_log(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The monitor's log lines, for the message of a failed assertion."""
    return [r.getMessage() for r in caplog.records if r.name == "motiond.daemon.monitor"]


def local_address(monitor: zmq.Socket[Any]) -> str:
    """``host:port`` of the client's side of its connection, from its own monitor."""
    assert monitor.poll(int(WAIT * 1000)), "the client did not connect"
    event = recv_monitor_message(monitor)
    assert event["event"] == zmq.EVENT_CONNECTED
    with socket.socket(fileno=os.dup(int(event["value"]))) as sock:
        host, port = sock.getsockname()[:2]
    return f"{host}:{port}"


def test_an_oversized_message_counts_a_disconnect_naming_its_peer(
    tiny_bundle: Path, context: zmq.Context[Any], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="motiond.daemon.monitor")
    with serving(make_config(tiny_bundle, max_message_bytes=LIMIT)) as server:
        push = context.socket(zmq.PUSH)
        push.linger = 0
        push.sndtimeo = int(WAIT * 1000)
        client = push.get_monitor_socket(zmq.EVENT_CONNECTED)
        push.connect(server.ingest_endpoints[0])
        peer = local_address(client)

        # One message received first: the daemon has seen the connection open.
        push.send(PROBE)
        wait_for(lambda: metric(server, "motiond_messages_received_total") == 1, what="the probe")
        assert metric(server, "motiond_ingest_connections") == 1, connection_log(caplog)
        assert metric(server, "motiond_ingest_disconnects_total") == 0

        push.send(b"\x00" * (LIMIT + 1))
        wait_for(
            lambda: metric(server, "motiond_ingest_disconnects_total") == 1,
            what="the disconnect of the oversized message",
        )
        # libzmq dropped the message: it is neither received nor rejected.
        assert metric(server, "motiond_messages_received_total") == 1
        lines = [r for r in caplog.records if getattr(r, "event", None) == "ingest_disconnected"]
        assert [r.peer for r in lines] == [peer]  # type: ignore[attr-defined]
        assert f"max_message_bytes ({LIMIT})" in lines[0].getMessage()

        # The producer reconnects by itself and its messages arrive again (one sent
        # before it noticed the closed connection is lost with it: send until one comes).
        def probe_received() -> bool:
            push.send(PROBE)
            return metric(server, "motiond_messages_received_total") > 1

        wait_for(probe_received, what="a message after the reconnect")
        assert metric(server, "motiond_ingest_connections") == 1, connection_log(caplog)
        client.close(linger=0)
        push.close(linger=0)


def test_a_publisher_that_sent_an_oversized_message_is_connected_again(
    tiny_bundle: Path, bind: Any, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="motiond.daemon.monitor")
    pub, endpoint = bind(zmq.PUB)
    config = make_config(
        tiny_bundle, max_message_bytes=LIMIT, ingest_bind="", ingest_connect=[endpoint]
    )
    with serving(config) as server:

        def received() -> float:
            return metric(server, "motiond_messages_received_total")

        def probe_until_received(before: float) -> Callable[[], bool]:
            # PUB drops while nobody is subscribed: send until one arrives.
            def probe() -> bool:
                pub.send(PROBE)
                return received() > before

            return probe

        wait_for(probe_until_received(0), what="the subscription")
        assert metric(server, "motiond_ingest_connections") == 1, connection_log(caplog)
        pub.send(b"\x00" * (LIMIT + 1))
        wait_for(
            lambda: metric(server, "motiond_ingest_disconnects_total") == 1,
            what="the disconnect of the oversized message",
        )
        assert metric(server, "motiond_ingest_connections") == 0, connection_log(caplog)
        # libzmq does not connect again after this protocol error; the daemon does.
        wait_for(probe_until_received(received()), what="a message after the reconnect")
        assert metric(server, "motiond_ingest_connections") == 1, connection_log(caplog)
        lines = [r for r in caplog.records if getattr(r, "event", None) == "ingest_reconnected"]
        assert [r.endpoint for r in lines] == [endpoint]  # type: ignore[attr-defined]


def test_producers_that_come_and_go_are_counted_once_each(
    tiny_bundle: Path, context: zmq.Context[Any]
) -> None:
    with serving(make_config(tiny_bundle)) as server:
        for i in range(3):
            push = pusher(context, server.ingest_endpoints[0])
            push.send(PROBE)
            wait_for(lambda i=i: metric(server, "motiond_messages_received_total") == i + 1)
            push.close(linger=0)
            wait_for(lambda i=i: metric(server, "motiond_ingest_disconnects_total") == i + 1)
        assert metric(server, "motiond_ingest_connections") == 0
