"""libzmq socket monitors of the daemon: ingest connections and failed CURVE handshakes.

libzmq handles connections out of sight of the code that receives messages;
a socket monitor (an inproc PAIR socket per watched socket) is the only place
it reports them. :class:`SocketMonitor` turns those events into metrics and
log lines:

- **ingest connections** (PULL and SUB): a message over ``max_message_bytes``
  (``ZMQ_MAXMSGSIZE``) is never received: libzmq closes its sender's
  connection instead, and reports that only as ``EVENT_DISCONNECTED``, the
  same event as a producer closing its socket. Every ingest connection that
  closes after its handshake counts in ``motiond_ingest_disconnects_total``,
  ``motiond_ingest_connections`` holds the open ones, and a log line (at most
  one per :data:`~motiond.daemon.logs.LOG_INTERVAL`) names the peer. A
  connecting socket (``ingest_connect``) is not reconnected by libzmq after
  that protocol error, as it is after a producer that went away:
  :meth:`SocketMonitor.revive` connects it again.
- **failed CURVE handshakes** (all CURVE server sockets), counted in
  ``motiond_curve_handshake_failures_total{kind}``: the ZAP authenticator
  sees only clients that got as far as presenting a key (``auth``), the
  monitor also those with the wrong server key or no CURVE (``protocol``).
  A client with the wrong server key reconnects every reconnect interval
  (docs/security.md), so the log says it once a minute per kind.

The peer of a bound socket's connection is not in libzmq's events (they name
the bound endpoint): ``EVENT_ACCEPTED`` carries the connection's file
descriptor, whose peer address is read then and remembered until the
``EVENT_DISCONNECTED`` with the same descriptor. A connection that closed
before its accept event was handled has no name (``unknown peer``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket as pysocket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import zmq
from zmq.utils.monitor import parse_monitor_message

from motiond.daemon.logs import LOG_INTERVAL, ThrottledLog
from motiond.daemon.metrics import DaemonMetrics

__all__ = ["HANDSHAKE_EVENTS", "HANDSHAKE_LOG_INTERVAL", "REVIVE_AFTER", "SocketMonitor"]

log = logging.getLogger(__name__)

#: Monitor events of a failed handshake, and the metric ``kind`` of each.
HANDSHAKE_EVENTS: Final[dict[int, str]] = {
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "auth",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "protocol",
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "other",
}
#: Seconds between two log lines about failed handshakes of one kind.
HANDSHAKE_LOG_INTERVAL: Final = 60.0
#: Seconds after which a connection libzmq does not retry is connected again.
REVIVE_AFTER: Final = 1.0
_CONNECTION_EVENTS: Final = (
    zmq.EVENT_ACCEPTED | zmq.EVENT_CONNECTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_CONNECT_RETRIED
)
_HANDSHAKE_MASK: Final = (
    zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)
_WHY: Final = {
    "auth": "client key not in curve_allow_dir",
    "protocol": "peer does not use CURVE with this server's public key",
    "other": "the handshake broke off without detail",
}


@dataclass
class _Watched:
    """One watched socket: what to report, and the state between two drains."""

    socket: zmq.Socket[bytes]
    handshakes: bool  # count failed handshakes (a CURVE server)
    connections: bool  # count and log connections (an ingest socket)
    #: Open connections: file descriptor -> (peer, opened at, whether this side connected).
    open: dict[int, tuple[str, float, bool]]
    #: Endpoints this side connected to that closed with no retry yet: endpoint -> when.
    stranded: dict[str, float]
    #: The last event was a failed handshake: the disconnect that follows closes it.
    after_failure: bool = False


def _peer_of(fd: int) -> str | None:
    """``host:port`` of the TCP peer of ``fd`` (a descriptor libzmq owns), or None."""
    try:
        # A duplicate, so that closing ours leaves libzmq's descriptor alone.
        with pysocket.socket(fileno=os.dup(fd)) as sock:
            if sock.family not in (pysocket.AF_INET, pysocket.AF_INET6):
                return None
            host, port = sock.getpeername()[:2]
    except OSError:
        return None
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class SocketMonitor:
    """Count ingest disconnects and failed CURVE handshakes of the daemon's sockets.

    Drain the monitors either from the server loop (:attr:`sockets` in its
    poller, then :meth:`drain`) or in a background thread (:meth:`start`),
    not both.

    Parameters
    ----------
    metrics : DaemonMetrics or None
        Where the counts go (``motiond_ingest_disconnects_total``,
        ``motiond_ingest_connections``, ``motiond_curve_handshake_failures_total``).
    on_failure : callable (kind, endpoint) -> None, optional
        Called for every failed handshake.
    on_disconnect : callable (peer, endpoint) -> None, optional
        Called for every ingest connection that closed after its handshake.
    max_message_bytes : int, optional
        The ingest sockets' ``ZMQ_MAXMSGSIZE``, named in the disconnect log line.
    """

    def __init__(
        self,
        metrics: DaemonMetrics | None = None,
        on_failure: Callable[[str, str], None] | None = None,
        on_disconnect: Callable[[str, str], None] | None = None,
        *,
        max_message_bytes: int | None = None,
    ) -> None:
        self.metrics = metrics
        self.on_failure = on_failure
        self.on_disconnect = on_disconnect
        self.max_message_bytes = max_message_bytes
        #: Failed handshakes and ingest disconnects seen so far.
        self.failures = 0
        self.disconnects = 0
        self.sockets: list[zmq.Socket[bytes]] = []
        self._watched: dict[zmq.Socket[bytes], _Watched] = {}
        self._poller = zmq.Poller()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._handshake_log = ThrottledLog(log, HANDSHAKE_LOG_INTERVAL)
        self._disconnect_log = ThrottledLog(log, LOG_INTERVAL)

    def watch(
        self, socket: zmq.Socket[bytes], *, handshakes: bool = True, connections: bool = False
    ) -> zmq.Socket[bytes] | None:
        """Monitor ``socket``: before it binds or connects, from its thread, before :meth:`start`.

        Parameters
        ----------
        handshakes : bool
            Count its failed handshakes (a CURVE server socket).
        connections : bool
            Count and log its connections (an ingest socket).

        Returns the monitor PAIR socket, or None when there is nothing to watch.
        """
        if self._thread is not None:
            raise RuntimeError("watch() sockets before start(): the thread owns the monitors")
        if not (handshakes or connections):
            return None
        # Failed handshakes are always read: they tell which disconnects were theirs.
        events = _HANDSHAKE_MASK | (_CONNECTION_EVENTS if connections else 0)
        monitor = socket.get_monitor_socket(events)
        monitor.linger = 0
        self._watched[monitor] = _Watched(socket, handshakes, connections, {}, {})
        self.sockets.append(monitor)
        self._poller.register(monitor, zmq.POLLIN)
        return monitor

    def drain(self, timeout_ms: int = 0) -> int:
        """Handle the pending events (waiting at most ``timeout_ms``).

        Returns the failed handshakes and ingest disconnects among them.
        """
        counted = 0
        for monitor, _ in self._poller.poll(timeout_ms):
            events = []
            while True:
                try:
                    events.append(parse_monitor_message(monitor.recv_multipart(zmq.NOBLOCK)))
                except zmq.Again:
                    break
            watched = self._watched[monitor]
            for i, event in enumerate(events):
                kind = event["event"]
                endpoint = event["endpoint"].decode(errors="replace")
                if kind in HANDSHAKE_EVENTS:
                    watched.after_failure = True
                    if watched.handshakes:
                        counted += 1
                        self._failed(HANDSHAKE_EVENTS[kind], endpoint)
                    continue
                after_failure, watched.after_failure = watched.after_failure, False
                fd = int(event["value"])
                if kind == zmq.EVENT_ACCEPTED:
                    # Closed already when a later event of this drain says so: its
                    # descriptor may belong to another connection by now.
                    closed = any(
                        e["event"] == zmq.EVENT_DISCONNECTED and int(e["value"]) == fd
                        for e in events[i + 1 :]
                    )
                    self._opened(watched, fd, None if closed else _peer_of(fd), False)
                elif kind == zmq.EVENT_CONNECTED:
                    watched.stranded.pop(endpoint, None)
                    self._opened(watched, fd, endpoint, True)  # a connect side names its peer
                elif kind == zmq.EVENT_CONNECT_RETRIED:
                    watched.stranded.pop(endpoint, None)  # libzmq tries again itself
                elif kind == zmq.EVENT_DISCONNECTED:
                    counted += self._closed(watched, fd, endpoint, after_failure)
        return counted

    def revive(self) -> list[str]:
        """Connect again what libzmq gave up on; returns those endpoints.

        libzmq retries a connection whose peer went away (``EVENT_CONNECT_RETRIED``
        follows the disconnect), but not one it closed for a protocol error, such
        as a message over ``max_message_bytes``: without this, a producer that
        sent one oversized message would be cut off until the daemon restarts.
        Call it now and then from the thread that owns the sockets (the server
        loop does, every second).
        """
        now = time.monotonic()
        revived = []
        for watched in self._watched.values():
            for endpoint, since in list(watched.stranded.items()):
                if now - since < REVIVE_AFTER:
                    continue
                del watched.stranded[endpoint]
                with contextlib.suppress(zmq.ZMQError):  # libzmq may have forgotten it
                    watched.socket.disconnect(endpoint)
                try:
                    watched.socket.connect(endpoint)
                except zmq.ZMQError as err:
                    log.error("cannot connect %s again: %s", endpoint, err)
                    continue
                revived.append(endpoint)
                log.warning(
                    "connected to %s again: libzmq closed the connection for a protocol "
                    "error (a message over max_message_bytes?) and would not retry it",
                    endpoint,
                    extra={"event": "ingest_reconnected", "endpoint": endpoint},
                )
        return revived

    def _opened(self, watched: _Watched, fd: int, peer: str | None, connecting: bool) -> None:
        watched.open[fd] = (peer or "unknown peer", time.monotonic(), connecting)
        if self.metrics is not None:
            self.metrics.ingest_connections.inc()

    def _closed(self, watched: _Watched, fd: int, endpoint: str, after_failure: bool) -> int:
        opened = watched.open.pop(fd, None)
        if opened is None:
            return 0  # opened before the monitor, or not an ingest connection
        if self.metrics is not None:
            self.metrics.ingest_connections.dec()
        if after_failure:
            return 0  # a failed handshake, counted as such (and not retried by design)
        peer, since, connecting = opened
        if connecting:
            # Retried by libzmq unless it closed it for a protocol error: see revive().
            watched.stranded[endpoint] = time.monotonic()
        self.disconnects += 1
        if self.metrics is not None:
            self.metrics.ingest_disconnected()
        if self.on_disconnect is not None:
            self.on_disconnect(peer, endpoint)
        held = self._disconnect_log.allow("disconnect")
        if held is not None:
            limit = (
                f"max_message_bytes ({self.max_message_bytes})"
                if self.max_message_bytes is not None
                else "max_message_bytes"
            )
            log.info(
                "ingest connection from %s on %s closed after %.1f s: the producer closed it, "
                "or it sent a message over %s and libzmq closed it%s",
                peer,
                endpoint,
                time.monotonic() - since,
                limit,
                f" ({held} more disconnects since the last report)" if held else "",
                extra={"event": "ingest_disconnected", "peer": peer, "endpoint": endpoint},
            )
        return 1

    def _failed(self, kind: str, endpoint: str) -> None:
        self.failures += 1
        if self.metrics is not None:
            self.metrics.handshake_failed(kind)
        if self.on_failure is not None:
            self.on_failure(kind, endpoint)
        # A client with the wrong server key retries every reconnect interval:
        # the counter has the rate, the log says it once a minute per kind.
        held = self._handshake_log.allow(kind)
        if held is not None:
            log.warning(
                "CURVE handshake failed on %s (%s): %s%s",
                endpoint,
                kind,
                _WHY[kind],
                f" ({held} more of this kind since the last report)" if held else "",
                extra={"event": "handshake_failed", "kind": kind, "endpoint": endpoint},
            )

    def start(self) -> None:
        """Drain the monitors in a daemon thread until :meth:`stop`."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="motiond-monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.drain(timeout_ms=100)
            except zmq.ZMQError as err:
                if err.errno == zmq.ETERM:
                    return
                raise

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the background thread (bounded by ``timeout`` seconds)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout)

    def close(self) -> None:
        """Stop, then detach the monitors; call from the sockets' thread, before closing them."""
        self.stop()
        for monitor, watched in self._watched.items():
            if not watched.socket.closed:
                watched.socket.disable_monitor()
            self._poller.unregister(monitor)
            monitor.close(linger=0)
        self._watched.clear()
        self.sockets.clear()
