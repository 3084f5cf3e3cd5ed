"""systemd notifications: the sd_notify datagrams, and the watchdog of a serving daemon."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import pytest
import zmq
from daemon_helpers import NotifyListener, make_config, serving

from motiond.daemon.notify import notify, watchdog_interval


def test_notify_without_systemd_does_nothing() -> None:
    assert notify("READY=1", env={}) is False
    assert notify("READY=1", env={"NOTIFY_SOCKET": "vsock:2:1234"}) is False
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "4000000"}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None


def test_notify_sends_one_datagram(tmp_path: Path) -> None:
    path = str(tmp_path / "n.sock")
    listener = NotifyListener(path)
    try:
        assert notify("RELOADING=1", "MONOTONIC_USEC=5", env={"NOTIFY_SOCKET": path})
        assert listener.wait("RELOADING=1") == "RELOADING=1\nMONOTONIC_USEC=5"
    finally:
        listener.close()
    # Nobody listening any more: reported, not raised.
    assert notify("READY=1", env={"NOTIFY_SOCKET": path}) is False


@pytest.mark.data
def test_the_watchdog_is_fed_while_serving(
    tiny_bundle: Path, monkeypatch: pytest.MonkeyPatch, context: zmq.Context[Any]
) -> None:
    address = f"@motiond-test-{uuid.uuid4().hex}"
    listener = NotifyListener(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # a ping every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    try:
        with serving(make_config(tiny_bundle, http_bind=""), context=context):
            listener.wait("READY=1")
            listener.wait("WATCHDOG=1")
            listener.wait("WATCHDOG=1")
    finally:
        listener.close()
