"""The daemon's small HTTP server: ``/metrics``, ``/healthz`` and ``/readyz``.

A stdlib :class:`~http.server.ThreadingHTTPServer` in a daemon thread, so a
scrape never runs on the ZeroMQ loop and a stuck client never blocks shutdown.

- ``/metrics``: the injected registry in the Prometheus text format (or
  OpenMetrics when the scraper asks for it).
- ``/healthz`` (liveness): 200 while the server loop calls :meth:`beat`; 503
  once the last beat is older than ``stale_after`` seconds (the loop hangs).
- ``/readyz`` (readiness): 200 once :meth:`set_ready` was called with True
  (model loaded, sockets bound), 503 before, during a reload and while
  stopping.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

from prometheus_client import CollectorRegistry
from prometheus_client.exposition import choose_encoder

__all__ = ["HealthServer"]

log = logging.getLogger(__name__)


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # a slow client must not hold up shutdown
    allow_reuse_address = True
    #: Set by HealthServer.start: requests served at once (a thread each).
    slots: threading.BoundedSemaphore

    def process_request(self, request: Any, client_address: Any) -> None:
        # Beyond the cap the connection is closed at once: clients that hold
        # connections open must not make the daemon start a thread for each.
        if not self.slots.acquire(blocking=False):
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


class _Server6(_Server):
    address_family = socket.AF_INET6


class HealthServer:
    """Metrics and health endpoints for one daemon.

    Parameters
    ----------
    registry : CollectorRegistry
        What ``/metrics`` exposes.
    stale_after : float
        Seconds without :meth:`beat` after which ``/healthz`` answers 503.
        The clock starts at construction, so startup counts as alive for
        that long.
    request_timeout : float
        Socket timeout of one request, seconds (a client that sends nothing
        is dropped after it).
    max_connections : int
        Requests served at once; a connection beyond them is closed unanswered.
    clock : callable
        Monotonic seconds (injectable for tests).
    """

    def __init__(
        self,
        registry: CollectorRegistry,
        *,
        stale_after: float = 10.0,
        request_timeout: float = 5.0,
        max_connections: int = 16,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if stale_after <= 0:
            raise ValueError(f"stale_after must be > 0 seconds, got {stale_after}")
        if max_connections < 1:
            raise ValueError(f"max_connections must be >= 1, got {max_connections}")
        self.max_connections = max_connections
        self.registry = registry
        self.stale_after = stale_after
        self.request_timeout = request_timeout
        self._clock = clock
        # A float assignment is atomic under the GIL: no lock for the heartbeat.
        self._last_beat = clock()
        self._ready = threading.Event()
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def beat(self) -> None:
        """Record that the server loop is alive (call it every loop iteration)."""
        self._last_beat = self._clock()

    def set_ready(self, ready: bool) -> None:
        """Set what ``/readyz`` answers."""
        if ready:
            self._ready.set()
        else:
            self._ready.clear()

    @property
    def ready(self) -> bool:
        """Whether ``/readyz`` answers 200."""
        return self._ready.is_set()

    def heartbeat_age(self) -> float:
        """Seconds since the last :meth:`beat`."""
        return self._clock() - self._last_beat

    def start(self, host: str, port: int) -> tuple[ThreadingHTTPServer, int]:
        """Bind ``host:port`` (port 0: any free port) and serve in a daemon thread.

        Returns
        -------
        server : ThreadingHTTPServer
            The running server.
        port : int
            The port actually bound.

        Raises
        ------
        OSError
            If the address cannot be bound (in use, not local).
        RuntimeError
            If already started.
        """
        if self._server is not None:
            raise RuntimeError("the HTTP server is already running; stop() it first")
        server_class = _Server6 if ":" in host else _Server
        server = server_class((host, port), self._handler_class())
        server.slots = threading.BoundedSemaphore(self.max_connections)
        thread = threading.Thread(
            target=server.serve_forever,
            kwargs={"poll_interval": 0.1},
            name="motiond-http",
            daemon=True,
        )
        thread.start()
        self._server, self._thread = server, thread
        actual = int(server.server_address[1])
        log.info("HTTP server listening on %s:%d", host, actual)
        return server, actual

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving and close the socket; waits at most about ``timeout`` seconds."""
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is None or thread is None:
            return
        # shutdown() waits for serve_forever to notice (one poll interval); run
        # it in a helper thread so even a wedged server cannot block the caller.
        stopper = threading.Thread(target=server.shutdown, name="motiond-http-stop", daemon=True)
        stopper.start()
        stopper.join(timeout)
        thread.join(max(0.0, timeout / 2))
        server.server_close()

    def __enter__(self) -> HealthServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        owner = self

        class Handler(BaseHTTPRequestHandler):
            server_version = "motiond"
            timeout = owner.request_timeout

            def do_GET(self) -> None:
                self._respond(head=False)

            def do_HEAD(self) -> None:
                self._respond(head=True)

            def _respond(self, *, head: bool) -> None:
                path = urlsplit(self.path).path
                if path == "/metrics":
                    encoder, content_type = choose_encoder(self.headers.get("Accept", ""))
                    self._send(200, encoder(owner.registry), content_type, head)
                elif path == "/healthz":
                    age = owner.heartbeat_age()
                    if age <= owner.stale_after:
                        self._send(200, b"ok\n", head=head)
                    else:
                        stale = f"stale: the server loop last ran {age:.1f} s ago\n"
                        self._send(503, stale.encode(), head=head)
                elif path == "/readyz":
                    if owner.ready:
                        self._send(200, b"ready\n", head=head)
                    else:
                        self._send(503, b"not ready\n", head=head)
                else:
                    body = f"no {path}: try /metrics, /healthz or /readyz\n".encode()
                    self._send(404, body, head=head)

            def _send(
                self,
                status: int,
                body: bytes,
                content_type: str = "text/plain; charset=utf-8",
                head: bool = False,
            ) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                if not head:
                    self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:
                # Scrapes every few seconds would flood stderr; debug level only.
                log.debug("%s %s", self.address_string(), format % args)

        return Handler
