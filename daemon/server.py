"""``motiond serve``: the streaming recogniser on ZeroMQ sockets.

A message's path through the daemon, and the module of each step:

1. **receive** (this module): the loop polls the ingest sockets (a PULL
   socket bound at ``ingest_bind``, a SUB socket connected to
   ``ingest_connect``) with a short timeout and, when one is readable,
   drains up to :data:`MAX_BATCH_MESSAGES` messages (or ``batch_max_frames``
   frames) without blocking; with ``ingest = kafka://...`` the loop takes
   them from the Kafka client instead (:mod:`~motiond.daemon.kafka`);
2. **decode** (:mod:`~motiond.daemon.intake` on
   :mod:`~motiond.daemon.protocol`, the one place wire input is validated):
   each message becomes a frame block of one batch, with the channels and
   rate its stream declared before (kept over a reload);
3. **window, project, invariants, classify**
   (:mod:`~motiond.daemon.pipeline`): the whole batch in one
   :meth:`Pipeline.process <motiond.daemon.pipeline.Pipeline.process>` call
   (preprocessing and resampling, one onnxruntime projection, the moment
   invariants of each completed window, the nearest prototypes);
4. **publish** (this module, encoded by :mod:`~motiond.daemon.protocol`):
   predictions and rejections on the PUB socket (``publish_bind``), counted
   in :mod:`~motiond.daemon.metrics`.

:mod:`~motiond.daemon.build` loads and smoke-tests the bundle into a
pipeline, at start and at each reload; :mod:`~motiond.daemon.logs` formats
the log lines. The metrics HTTP server, the ZAP authenticator (CURVE) and a
model reload run in threads of their own; a reload hands its result to the
loop, which swaps it in between two batches.

Between state changes the loop also publishes ``status/`` every
``status_interval_seconds`` as a heartbeat (``"heartbeat": true``, with
``uptime_seconds``), so that a subscriber that connects late learns the
state within one interval.

Nothing a client sends can stop the loop: a rejected message is counted,
reported on ``error/<stream>/`` and dropped; an unexpected exception while
handling one message or one batch is logged, counted
(``motiond_internal_errors_total``) and survived.

Signals (:func:`main`): SIGTERM and SIGINT stop the daemon (stop taking new
connections, classify what was already received for at most
``drain_seconds``, publish ``status/ stopping``, close the sockets with
``linger_ms``; a second signal skips the rest of the drain); SIGHUP reloads
the model bundle from the same path and re-reads the CURVE allow-list.
Under systemd (``$NOTIFY_SOCKET``) the daemon reports READY, RELOADING and
STOPPING (:mod:`motiond.daemon.notify`).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any, Final

import zmq
from prometheus_client import CollectorRegistry

from motiond.daemon.build import build_pipeline
from motiond.daemon.config import DaemonConfig, parse_host_port
from motiond.daemon.events import ErrorEvent, Prediction
from motiond.daemon.http import HealthServer
from motiond.daemon.intake import Batch, Intake
from motiond.daemon.kafka import KafkaIngest, parse_kafka_url
from motiond.daemon.logs import ThrottledLog, configure_logging
from motiond.daemon.metrics import DaemonMetrics
from motiond.daemon.monitor import SocketMonitor
from motiond.daemon.notify import notify, reloading_states, watchdog_interval
from motiond.daemon.pipeline import BatchStats, Pipeline
from motiond.daemon.protocol import (
    TOO_MANY_STREAMS,
    UNDECODABLE,
    IngestError,
    encode_error,
    encode_prediction,
    encode_status,
    new_session_id,
    reject_non_finite,
)
from motiond.daemon.security import (
    apply_server,
    load_server_keys,
    reload_allow_list,
    start_authenticator,
)
from motiond.errors import ConfigError, MotiondError
from motiond.models.matching import UNKNOWN
from motiond.models.recogniser import Recogniser

__all__ = ["EVICT_INTERVAL", "MAX_BATCH_MESSAGES", "POLL_MS", "Server", "main"]

log = logging.getLogger(__name__)

#: Poll timeout of the loop (ms): the longest a stop, reload or eviction waits.
POLL_MS: Final = 50
#: Most messages received into one batch.
MAX_BATCH_MESSAGES: Final = 4096
#: Seconds between two idle-stream sweeps.
EVICT_INTERVAL: Final = 1.0


class Server:
    """One ``motiond serve`` daemon: sockets, pipeline, metrics, reloads.

    Parameters
    ----------
    config : DaemonConfig
        The merged settings. Endpoints may use port ``*`` (``tcp://127.0.0.1:*``)
        and ``http_bind`` port 0: :attr:`ingest_endpoints`,
        :attr:`publish_endpoint` and :attr:`http_port` then say what was bound.
    registry : CollectorRegistry, optional
        Where the metrics live (default: a new one).
    context : zmq.Context, optional
        Default: a new one, terminated when the server stops.

    Call :meth:`start` then :meth:`run` (which blocks until :meth:`stop`) in
    one thread, or :meth:`run` alone. :meth:`stop` and :meth:`reload` may be
    called from any thread and from signal handlers.
    """

    def __init__(
        self,
        config: DaemonConfig,
        *,
        registry: CollectorRegistry | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
    ) -> None:
        self.config = config
        self.registry = registry if registry is not None else CollectorRegistry()
        self.metrics = DaemonMetrics(self.registry)
        self._own_context = context is None
        self.context: zmq.Context[zmq.Socket[bytes]] = context or zmq.Context()
        self.session = new_session_id()
        self.clock: Callable[[], float] = time.monotonic
        self.health: HealthServer | None = HealthServer(self.registry) if config.http_bind else None
        self._intake: Intake | None = None  # made by start()
        #: The endpoints the PULL socket bound (resolved ``*`` ports), and the PUB one.
        self.ingest_endpoints: list[str] = []
        self.publish_endpoint: str | None = None
        #: The port of the HTTP server, or None without one.
        self.http_port: int | None = None

        self._stop = threading.Event()
        self._hurry = threading.Event()  # a second stop signal: skip the drain
        self._reload_requested = threading.Event()
        self._reload_thread: threading.Thread | None = None
        self._reload_result: tuple[Pipeline | None, list[str]] | None = None
        self._started = False
        self._serving = False  # started completely
        self._closed = False
        self._pull: zmq.Socket[bytes] | None = None
        self._sub: zmq.Socket[bytes] | None = None
        self._pub: zmq.Socket[bytes] | None = None
        self._ingest: list[zmq.Socket[bytes]] = []
        self._kafka: KafkaIngest | None = None  # with ingest = kafka://... (daemon/kafka.py)
        self._poller = zmq.Poller()
        # The ingest sockets alone: the drain must not wake for handshake events.
        self._ingest_poller = zmq.Poller()
        self._auth: Any = None
        self._monitor: SocketMonitor | None = None
        self._errors = ThrottledLog(log)
        self._watchdog = watchdog_interval()
        self._next_watchdog = 0.0
        self._started_at = 0.0  # clock() when start() began, for uptime_seconds

    # ------------------------------------------------------------ control

    def stop(self) -> None:
        """Ask the loop to stop (a second call also cuts the drain short)."""
        if self._stop.is_set():
            self._hurry.set()
        self._stop.set()

    def reload(self) -> None:
        """Ask the loop to reload the model bundle and the CURVE allow-list."""
        self._reload_requested.set()

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stop.is_set()

    @property
    def intake(self) -> Intake:
        """What turns received messages into batches for :attr:`pipeline` (after :meth:`start`)."""
        if self._intake is None:
            raise RuntimeError("the server is not started: call start() first")
        return self._intake

    @property
    def pipeline(self) -> Pipeline:
        """The pipeline in use (a reload swaps it)."""
        return self.intake.pipeline

    @property
    def model(self) -> Recogniser:
        """The model bundle in use (the pipeline's)."""
        return self.intake.pipeline.model

    # -------------------------------------------------------------- start

    def start(self) -> None:
        """Load the model, bind every socket, then announce readiness.

        Raises
        ------
        BundleError, ConfigError
            A broken bundle, bad settings, unreadable CURVE keys, or an
            endpoint that cannot be bound. Nothing stays open.
        """
        if self._started:
            raise RuntimeError("the server is already started")
        self._started = True
        self._started_at = self.clock()
        try:
            self._start()
        except BaseException:
            self._close()
            raise

    def _start(self) -> None:
        config = self.config
        if self.health is not None:
            # First, so /healthz and /readyz (503) answer while the model loads.
            host, port = parse_host_port(config.http_bind)
            try:
                _, self.http_port = self.health.start(host, port)
            except OSError as err:
                raise ConfigError(
                    f"cannot serve HTTP on http_bind {config.http_bind}: {err}"
                ) from None
        self._intake = Intake(
            build_pipeline(config, clock=self.clock),
            max_frames=config.max_frames_per_message,
            max_bytes=config.max_message_bytes,
            ttl=config.stream_ttl_seconds,
            log_exception=self._errors.exception,
        )
        self._set_model_metrics(self.model)
        if self.health is not None:
            self.health.beat()

        # Before any socket: libzmq reports ingest disconnects (a message over
        # max_message_bytes closes its sender's connection) and failed handshakes there only.
        self._monitor = SocketMonitor(self.metrics, max_message_bytes=config.max_message_bytes)
        keys = None
        if config.curve:
            keys = load_server_keys(config.curve_secret_key)
            # Before any bind: without the authenticator any client would be let in.
            self._auth = start_authenticator(self.context, config.curve_allow_dir)

        pub = self._pub = self._socket(zmq.PUB, keys)
        pub.sndhwm = config.sndhwm
        self.publish_endpoint = self._bind(pub, "publish_bind", config.publish_bind)
        self._publish_status("starting")
        if config.ingest_bind:
            pull = self._pull = self._socket(zmq.PULL, keys)
            self._ingest_options(pull)
            self.ingest_endpoints.append(self._bind(pull, "ingest_bind", config.ingest_bind))
            self._ingest.append(pull)
        if config.ingest_connect:
            sub = self._sub = self._socket(zmq.SUB, keys)
            self._ingest_options(sub)
            sub.subscribe(b"")
            for endpoint in config.ingest_connect:
                try:
                    sub.connect(endpoint)
                except zmq.ZMQError as err:
                    raise ConfigError(f"cannot connect ingest_connect {endpoint}: {err}") from None
            self._ingest.append(sub)
        for sock in self._ingest:
            self._poller.register(sock, zmq.POLLIN)
            self._ingest_poller.register(sock, zmq.POLLIN)
        if self._monitor is not None:
            for monitor in self._monitor.sockets:
                self._poller.register(monitor, zmq.POLLIN)
        if config.ingest:
            self._kafka = KafkaIngest(
                parse_kafka_url(config.ingest, need_group=True),
                metrics=self.metrics,
                max_messages=MAX_BATCH_MESSAGES,
                max_frames=config.batch_max_frames,
            )
            self._kafka.start()

        self._publish_status("ready")
        self._serving = True
        if self.health is not None:
            self.health.set_ready(True)
        notify("READY=1", f"MAINPID={os.getpid()}")
        info = self.model.info()
        log.info(
            "ready: ingest %s%s, publish %s, http %s, model %s %s",
            ",".join(self.ingest_endpoints) or "-",
            (" + " + ",".join(config.ingest_connect)) if config.ingest_connect else "",
            self.publish_endpoint,
            self.http_port if self.http_port is not None else "-",
            info["name"],
            info["sha256"][:12],
            extra={
                "event": "ready",
                "ingest": self.ingest_endpoints,
                "ingest_connect": list(config.ingest_connect),
                "ingest_kafka": self._kafka.url.display() if self._kafka is not None else None,
                "publish": self.publish_endpoint,
                "http_port": self.http_port,
                "model": info,
                "session": self.session,
                "curve": config.curve,
                "shard": [config.shard_index, config.shard_count],
            },
        )

    def _socket(self, kind: int, keys: tuple[bytes, bytes] | None) -> zmq.Socket[bytes]:
        sock = self.context.socket(kind)
        sock.linger = self.config.linger_ms
        if keys is not None:
            apply_server(sock, *keys)
        if self._monitor is not None:
            self._monitor.watch(sock, handshakes=keys is not None, connections=kind != zmq.PUB)
        return sock

    def _ingest_options(self, sock: zmq.Socket[bytes]) -> None:
        sock.setsockopt(zmq.MAXMSGSIZE, self.config.max_message_bytes)
        sock.rcvhwm = self.config.rcvhwm

    @staticmethod
    def _bind(sock: zmq.Socket[bytes], setting: str, endpoint: str) -> str:
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as err:
            raise ConfigError(
                f"cannot bind {setting} {endpoint}: {err}; is another daemon using it?"
            ) from None
        endpoint_bound = sock.getsockopt(zmq.LAST_ENDPOINT)
        assert isinstance(endpoint_bound, bytes)
        return endpoint_bound.decode()

    def _set_model_metrics(self, model: Recogniser) -> None:
        info = model.info()
        self.metrics.set_model(
            info["name"], info["version"], info["sha256"], (*model.classes, UNKNOWN)
        )

    # --------------------------------------------------------------- loop

    def run(self) -> None:
        """Serve until :meth:`stop`, then drain and close everything."""
        if not self._started:
            self.start()
        if self._closed:
            raise RuntimeError("the server is closed; make a new one")
        try:
            self._loop()
            self._drain()
        finally:
            self._close()

    def _loop(self) -> None:
        next_evict = self.clock() + EVICT_INTERVAL
        interval = self.config.status_interval_seconds
        # The ready of start() was the first status of the period.
        next_heartbeat = self.clock() + interval if interval > 0 else math.inf
        monitors = set(self._monitor.sockets) if self._monitor is not None else set()
        ingest = set(self._ingest)
        while not self._stop.is_set():
            if self.health is not None:
                self.health.beat()
            self._reload_step()
            # With Kafka, the client's consume() below is the wait.
            events = dict(self._poller.poll(POLL_MS if self._kafka is None else 0))
            if monitors and monitors.intersection(events):
                assert self._monitor is not None
                self._monitor.drain(0)
            if ingest.intersection(events):
                self._pump()
            if self._kafka is not None:
                self._kafka.pump(self.intake, self._process, POLL_MS / 1000)
            now = self.clock()
            if now >= next_evict:
                self._evict(now)
                if self._monitor is not None:
                    self._monitor.revive()
                next_evict = now + EVICT_INTERVAL
            if now >= next_heartbeat and not self._stop.is_set():
                self._heartbeat(now)
                next_heartbeat = now + interval
            if self._watchdog is not None and now >= self._next_watchdog:
                notify("WATCHDOG=1")
                self._next_watchdog = now + self._watchdog

    def _pump(self) -> int:
        """Receive one batch without blocking, process it; returns the messages received."""
        intake = self.intake
        batch = Batch()
        active = list(self._ingest)
        cap_frames = self.config.batch_max_frames
        received = 0
        while active and received < MAX_BATCH_MESSAGES and batch.frames < cap_frames:
            for sock in list(active):
                try:
                    # A Frame says whether more parts follow: getsockopt(RCVMORE) per
                    # message would cost twice the receive itself.
                    frame = sock.recv(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    active.remove(sock)
                    continue
                arrival = time.perf_counter()
                received += 1
                parts = 1
                more = frame.more
                while more:
                    more = sock.recv(copy=False).more
                    parts += 1
                if parts > 1:
                    batch.reject(
                        IngestError(
                            UNDECODABLE,
                            f"message has {parts} ZeroMQ frames: send one msgpack map as a "
                            "single-frame message (no topic frame)",
                        )
                    )
                    continue
                batch = intake.add(batch, frame.bytes, arrival, self._process)
        self._process(batch)
        return received

    def _process(self, batch: Batch) -> None:
        """One pipeline call for the batch; publish and count what it gave."""
        if not batch:
            return
        metrics = self.metrics
        for _ in range(batch.internal_errors):
            metrics.internal_error("message")
        accepted = 0  # frames of the messages the pipeline took
        try:
            for err in batch.rejected:
                metrics.rejected(err.reason, 1, err.frames)
                if err.reason == TOO_MANY_STREAMS:  # relabelled by the intake
                    metrics.refused_stream()
                self._publish(encode_error(err.event(), session=self.session), "error")
                if log.isEnabledFor(logging.DEBUG):
                    log.debug("rejected a message of stream %s: %s", err.stream, err)
            blocks, non_finite = reject_non_finite(batch.blocks)
            for err in non_finite:
                metrics.rejected(err.reason, 1, err.frames)
                self._publish(encode_error(err.event(), session=self.session), "error")
            if blocks:
                preds, errors, stats = self.pipeline.process(blocks, now=self.clock())
                accepted = stats.frames
                self._publish_results(preds, errors, stats, batch)
                self.intake.settle(batch, blocks, stats)
        except Exception:
            metrics.internal_error("batch")
            self._errors.exception(
                "batch",
                f"unexpected error processing a batch of {batch.messages} messages; dropped",
            )
        metrics.received(batch.messages, accepted)

    def _publish_results(
        self,
        preds: list[Prediction],
        errors: list[ErrorEvent],
        stats: BatchStats,
        batch: Batch,
    ) -> None:
        metrics = self.metrics
        info = self.model.info()
        for pred in preds:
            self._publish(encode_prediction(pred, session=self.session, model=info), None)
        published = time.perf_counter()
        for ev in errors:
            self._publish(encode_error(ev, session=self.session), "error")
        if preds:
            metrics.published_messages("motion", len(preds))
            arrival = batch.arrival
            metrics.observe_latency(published - arrival[p.stream] for p in preds)
        metrics.pipeline_batch(stats)
        metrics.set_active_streams(self.pipeline.n_streams)

    def _publish(self, parts: list[bytes], kind: str | None) -> None:
        assert self._pub is not None
        self._pub.send_multipart(parts)
        if kind is not None:
            self.metrics.published_messages(kind)

    def _publish_status(self, state: str, extra: dict[str, Any] | None = None) -> None:
        if self._pub is None:
            return
        model = self.model.info()
        self._publish(
            encode_status(state, session=self.session, model=model, extra=extra), "status"
        )

    def _heartbeat(self, now: float) -> None:
        """Publish the current state again, for subscribers that missed its change."""
        state = "reloading" if self._reload_thread is not None else "ready"
        extra = {"heartbeat": True, "uptime_seconds": round(now - self._started_at, 3)}
        self._publish_status(state, extra)

    def _evict(self, now: float) -> None:
        try:
            gone = self.intake.evict(now)
        except Exception:
            self.metrics.internal_error("batch")
            self._errors.exception("batch", "unexpected error evicting idle streams")
            return
        if gone:
            self.metrics.evicted("ttl", len(gone))
            log.info(
                "forgot %d idle streams", len(gone), extra={"event": "evicted", "count": len(gone)}
            )
        self.metrics.set_active_streams(self.pipeline.n_streams)

    # ------------------------------------------------------------- reload

    def _reload_step(self) -> None:
        thread = self._reload_thread
        if thread is not None:
            if thread.is_alive():
                return
            self._reload_thread = None
            self._finish_reload()
        if self._reload_requested.is_set():
            self._reload_requested.clear()
            self._begin_reload()

    def _begin_reload(self) -> None:
        log.info("reloading %s", self.config.model, extra={"event": "reloading"})
        if self.health is not None:
            self.health.set_ready(False)
        notify(*reloading_states())
        self._publish_status("reloading")
        self._reload_result = None
        self._reload_thread = threading.Thread(
            target=self._reload_work, name="motiond-reload", daemon=True
        )
        self._reload_thread.start()

    def _reload_work(self) -> None:
        """Off the loop: re-read the allow-list, load and smoke-test the bundle."""
        problems: list[str] = []
        if self._auth is not None:
            try:
                count = reload_allow_list(self._auth, self.config.curve_allow_dir)
                log.info("CURVE allow-list: %d client keys", count, extra={"event": "allow_list"})
            except Exception as err:
                problems.append(f"the CURVE allow-list was kept: {err}")
        pipeline = None
        try:
            pipeline = build_pipeline(self.config, clock=self.clock)
        except Exception as err:
            problems.append(f"the model was kept: {type(err).__name__}: {err}")
        self._reload_result = (pipeline, problems)

    def _finish_reload(self) -> None:
        result, self._reload_result = self._reload_result, None
        pipeline, problems = result if result is not None else (None, ["no result"])
        if pipeline is not None:
            old, model = self.model, pipeline.model
            # The new pipeline holds no stream: each one restarts its windows, and
            # what it declared (channels, rate) is re-declared at its next message.
            carried = self.intake.swap(pipeline, self.clock())
            self._set_model_metrics(model)
            self.metrics.set_active_streams(0)
            log.info(
                "model %s %s replaced %s",
                model.name,
                model.sha256[:12],
                old.sha256[:12],
                extra={
                    "event": "model_swapped",
                    "model": model.info(),
                    "streams": carried,
                },
            )
        ok = not problems
        self.metrics.reloaded(ok)
        for problem in problems:
            log.error("reload failed: %s", problem, extra={"event": "reload_failed"})
        self._publish_status("ready", {"reload": "ok" if ok else "failed"})
        if self.health is not None:
            self.health.set_ready(True)
        notify("READY=1")

    # -------------------------------------------------------------- close

    def _drain(self) -> None:
        """Stop taking connections, classify what already came (within ``drain_seconds``)."""
        if self.health is not None:
            self.health.set_ready(False)
        notify("STOPPING=1")
        self._publish_status("stopping")
        log.info("stopping", extra={"event": "stopping"})
        if self._pull is not None:
            for endpoint in self.ingest_endpoints:
                try:
                    # New connections are refused and producers keep what they have not
                    # sent; what is queued here can still be received.
                    self._pull.unbind(endpoint)
                except zmq.ZMQError as err:
                    log.warning("cannot unbind %s: %s", endpoint, err)
        # The SUB socket of ingest_connect stays connected: disconnecting or
        # unsubscribing drops what it already queued. With producers still
        # publishing, the drain then takes new input for all of drain_seconds.
        deadline = self.clock() + self.config.drain_seconds
        drained = 0
        while self.clock() < deadline and not self._hurry.is_set():
            if self.health is not None:
                self.health.beat()
            got = self._pump()
            drained += got
            if not got and not self._ingest_poller.poll(10):
                break
        if drained:
            log.info("classified %d messages received before stopping", drained)

    def _close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._kafka is not None:
            self._kafka.close()  # commits what was processed, leaves the group
        if self._monitor is not None:
            self._monitor.close()
        for sock in (self._pull, self._sub):
            if sock is not None and not sock.closed:
                sock.close(linger=0)
        if self._pub is not None:
            self._pub.close(linger=self.config.linger_ms)
        if self._auth is not None:
            self._auth.stop()
        if self.health is not None:
            self.health.set_ready(False)
            self.health.stop()
        if self._own_context:
            self.context.term()
        if self._serving:
            # What this run took in, for an operator (and a test) to reconcile with producers.
            counts = {
                key: int(self.registry.get_sample_value(f"motiond_{key}_total") or 0)
                for key in ("messages_received", "frames_received")
            }
            log.info("stopped", extra={"event": "stopped", **counts})


# ----------------------------------------------------------------------- main


@contextmanager
def _signals(server: Server) -> Iterator[None]:
    """Install SIGTERM/SIGINT -> stop and SIGHUP -> reload; restore the old ones after."""

    def on_stop(signum: int, frame: FrameType | None) -> None:
        log.info("%s received", signal.Signals(signum).name, extra={"event": "signal"})
        server.stop()

    def on_reload(signum: int, frame: FrameType | None) -> None:
        server.reload()

    old = {
        signal.SIGTERM: signal.signal(signal.SIGTERM, on_stop),
        signal.SIGINT: signal.signal(signal.SIGINT, on_stop),
        signal.SIGHUP: signal.signal(signal.SIGHUP, on_reload),
    }
    try:
        yield
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler)


def main(config: DaemonConfig) -> int:
    """Run ``motiond serve`` with ``config`` until SIGTERM or SIGINT; returns the exit status.

    Raises
    ------
    MotiondError
        What prevented the start (the CLI prints it and exits with status 2).
    """
    configure_logging(config.log_level, config.log_format)
    server = Server(config)
    with _signals(server):  # from here on, even while the model loads
        try:
            server.start()
        except MotiondError as err:
            log.error("cannot start: %s", err, extra={"event": "start_failed"})
            raise
        server.run()
    return 0
