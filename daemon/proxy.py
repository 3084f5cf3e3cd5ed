"""``motiond proxy``: one publish endpoint for the predictions of many replicas.

Replicas that share a Kafka topic (or ZeroMQ shards) each publish their own
streams' predictions on their own PUB socket. The proxy's XSUB socket
connects to every replica's ``publish_bind``, its XPUB socket binds one
endpoint for the subscribers, and :func:`zmq.proxy_steerable` forwards
messages one way and subscriptions the other: a subscriber of
``motion/cam7/`` receives that stream from whichever replica holds it now,
and only the replicas' matching messages cross the proxy. Messages pass
through unchanged (``session`` says which replica published each).

The proxy holds no state and can be restarted at any time; subscribers and
the proxy reconnect by themselves. It does not speak CURVE.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any

import zmq

from motiond.errors import ConfigError

__all__ = ["Proxy"]

log = logging.getLogger(__name__)


class Proxy:
    """XSUB (connected to each replica) -> XPUB (bound for subscribers).

    Parameters
    ----------
    upstreams : sequence of str
        The replicas' publish endpoints (``tcp://host:5556``).
    bind : str
        Where subscribers connect (``tcp://*:5557``; port ``*`` picks one:
        :attr:`endpoint` says which).
    sndhwm : int
        Send high-water mark of the XPUB socket per subscriber (messages).
    context : zmq.Context, optional
        Default: a new one, terminated by :meth:`close`.

    Call :meth:`start`, then :meth:`stop` (from any thread) and :meth:`close`.
    """

    def __init__(
        self,
        upstreams: Sequence[str],
        bind: str,
        *,
        sndhwm: int = 10000,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        if not upstreams:
            raise ConfigError("motiond proxy needs at least one --from endpoint (a replica's PUB)")
        self.upstreams = list(upstreams)
        self.bind = bind
        self.sndhwm = sndhwm
        self._own = context is None
        self.context: zmq.Context[Any] = context or zmq.Context()
        self.endpoint: str | None = None
        self._thread: threading.Thread | None = None
        self._control = f"inproc://motiond-proxy-{id(self)}"
        self._stopper: zmq.Socket[Any] | None = None

    def start(self) -> str:
        """Bind and connect, and forward in a thread; returns the bound endpoint.

        Raises
        ------
        ConfigError
            An endpoint that cannot be bound or connected.
        """
        ctx = self.context
        xsub = ctx.socket(zmq.XSUB)
        xpub = ctx.socket(zmq.XPUB)
        control = ctx.socket(zmq.PAIR)
        for sock in (xsub, xpub, control):
            sock.linger = 0
        xpub.sndhwm = self.sndhwm
        try:
            xpub.bind(self.bind)
            for endpoint in self.upstreams:
                xsub.connect(endpoint)
        except zmq.ZMQError as err:
            for sock in (xsub, xpub, control):
                sock.close()
            raise ConfigError(
                f"motiond proxy: {err} (bind {self.bind}, from {self.upstreams})"
            ) from None
        bound = xpub.getsockopt(zmq.LAST_ENDPOINT)
        assert isinstance(bound, bytes)
        self.endpoint = bound.decode()
        control.bind(self._control)
        stopper = self._stopper = ctx.socket(zmq.PAIR)
        stopper.linger = 0
        stopper.connect(self._control)

        def forward() -> None:
            try:
                zmq.proxy_steerable(xsub, xpub, None, control)
            except zmq.ContextTerminated:
                pass
            finally:
                for sock in (xsub, xpub, control):
                    sock.close()

        self._thread = threading.Thread(target=forward, name="motiond-proxy", daemon=True)
        self._thread.start()
        log.info(
            "proxy: subscribers on %s, replicas %s",
            self.endpoint,
            ",".join(self.upstreams),
            extra={"event": "ready", "publish": self.endpoint, "upstreams": self.upstreams},
        )
        return self.endpoint

    def stop(self, timeout: float = 5.0) -> None:
        """End the forwarding (the thread exits)."""
        if self._stopper is not None and self._thread is not None:
            self._stopper.send(b"TERMINATE")
            self._thread.join(timeout)

    def close(self) -> None:
        """Stop, close the sockets, and terminate an own context."""
        self.stop()
        if self._stopper is not None:
            self._stopper.close()
            self._stopper = None
        if self._own:
            self.context.term()


def main(upstreams: Sequence[str], bind: str, *, sndhwm: int = 10000) -> int:
    """Run ``motiond proxy`` until SIGTERM or SIGINT; returns the exit status."""
    import signal

    from motiond.daemon.logs import configure_logging

    configure_logging("info", "text")
    stop = threading.Event()
    old = {
        sig: signal.signal(sig, lambda signum, frame: stop.set())
        for sig in (signal.SIGTERM, signal.SIGINT)
    }
    proxy = Proxy(upstreams, bind, sndhwm=sndhwm)
    try:
        proxy.start()
        while not stop.wait(0.5):
            pass
    finally:
        proxy.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    log.info("proxy stopped", extra={"event": "stopped"})
    return 0
