"""``motiond serve``: the streaming recogniser on ZeroMQ sockets.

One thread owns every ZeroMQ socket and runs the loop: poll the ingest
sockets (a PULL socket bound at ``ingest_bind``, a SUB socket connected to
``ingest_connect``) with a short timeout; when one is readable, drain up to
:data:`MAX_BATCH_MESSAGES` messages (or ``batch_max_frames`` frames) without
blocking, decode each one (:func:`~motiond.daemon.protocol.decode_ingest`),
run the whole batch through one :meth:`Pipeline.process
<motiond.daemon.pipeline.Pipeline.process>` call, and publish its
predictions and rejections on the PUB socket (``publish_bind``). The
metrics HTTP server, the ZAP authenticator (CURVE) and a model reload run in
threads of their own; a reload hands its result to the loop, which swaps it
in between two batches.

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

import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import partial
from types import FrameType
from typing import IO, Any, Final

import numpy as np
import zmq
from prometheus_client import CollectorRegistry

from motiond.daemon.config import DaemonConfig, parse_host_port
from motiond.daemon.events import ErrorEvent, Prediction
from motiond.daemon.http import HealthServer
from motiond.daemon.metrics import DaemonMetrics
from motiond.daemon.notify import notify, reloading_states, watchdog_interval
from motiond.daemon.pipeline import BatchStats, Pipeline, PipelineSettings
from motiond.daemon.protocol import (
    TOO_MANY_STREAMS,
    UNDECODABLE,
    WRONG_SIZE,
    FrameBlock,
    IngestError,
    decode_ingest,
    encode_error,
    encode_prediction,
    encode_status,
    new_session_id,
    reject_non_finite,
)
from motiond.daemon.security import (
    HandshakeMonitor,
    apply_server,
    load_server_keys,
    reload_allow_list,
    start_authenticator,
)
from motiond.errors import BundleError, ConfigError, MotiondError
from motiond.models.matching import UNKNOWN
from motiond.models.recogniser import Recogniser, load_recogniser

__all__ = [
    "MAX_BATCH_MESSAGES",
    "POLL_MS",
    "JsonFormatter",
    "Server",
    "build_pipeline",
    "configure_logging",
    "main",
    "pipeline_settings",
    "smoke_test",
]

log = logging.getLogger(__name__)

#: Poll timeout of the loop (ms): the longest a stop, reload or eviction waits.
POLL_MS: Final = 50
#: Most messages received into one batch.
MAX_BATCH_MESSAGES: Final = 4096
#: Seconds between two idle-stream sweeps.
EVICT_INTERVAL: Final = 1.0
#: Seconds between two log lines about the same kind of unexpected problem.
LOG_INTERVAL: Final = 10.0


# ---------------------------------------------------------------------- model


def pipeline_settings(config: DaemonConfig, model: Recogniser) -> PipelineSettings:
    """The :class:`PipelineSettings` of ``config`` (seconds -> frames at ``model.rate``)."""
    window = hop = None
    if config.window_seconds is not None:
        window = max(1, round(config.window_seconds * model.rate))
    if config.hop_seconds is not None:
        hop = max(1, round(config.hop_seconds * model.rate))
    return PipelineSettings(
        window=window,
        hop=hop,
        smoothing=config.smoothing_windows,
        publish_mode=config.publish_mode,
        top_k=config.top_k,
        rejection=config.rejection,
        max_streams=config.max_streams,
        stream_ttl=config.stream_ttl_seconds,
        batch_max_frames=config.batch_max_frames,
        shard_index=config.shard_index,
        shard_count=config.shard_count,
    )


def smoke_test(model: Recogniser, settings: PipelineSettings) -> None:
    """Classify a window and a hop of zero frames on a scratch pipeline.

    Raises
    ------
    BundleError
        If no prediction comes out, or one is not finite (the bundle loads
        but cannot classify).
    """
    # The scratch stream is not a client's: whichever shard this daemon is, it is taken.
    scratch = Pipeline(model, replace(settings, shard_index=0, shard_count=1))
    n = math.ceil((scratch.window + scratch.hop) * model.input_rate / model.rate) + 16
    zeros = np.zeros((n, len(model.channels)), dtype=np.float32)
    try:
        preds, errors, _ = scratch.process([FrameBlock("smoke-test", 0, 0.0, zeros)])
    except MotiondError as err:  # e.g. a graph that gives NaN latents
        raise BundleError(f"the smoke test failed: {type(err).__name__}: {err}") from err
    if errors:
        raise BundleError(f"the smoke test was rejected: {errors[0].reason}: {errors[0].detail}")
    if not preds:
        raise BundleError(f"{n} frames of zeros gave no prediction: the bundle cannot classify")
    bad = [p for p in preds if not (math.isfinite(p.distance) and math.isfinite(p.margin))]
    if bad:
        raise BundleError(f"the smoke test gave a non-finite distance ({bad[0].distance})")


def build_pipeline(
    config: DaemonConfig, *, clock: Callable[[], float] = time.monotonic
) -> tuple[Recogniser, Pipeline]:
    """Load ``config.model``, smoke-test it and build the serving pipeline.

    Raises
    ------
    BundleError, ConfigError
        A broken bundle, or settings that do not fit it (a window of another
        length than the bundle's).
    """
    model = load_recogniser(config.model, intra_op_threads=config.intra_op_threads)
    settings = pipeline_settings(config, model)
    pipeline = Pipeline(model, settings, clock=clock)
    smoke_test(model, settings)
    return model, pipeline


# -------------------------------------------------------------------- logging

_RECORD_KEYS: Final = frozenset(
    logging.LogRecord("", 0, "", 0, "", None, None).__dict__.keys() | {"message", "asctime"}
)


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, extra fields, exception."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in record.__dict__.items():
            if key not in _RECORD_KEYS and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str, separators=(",", ":"))


def configure_logging(level: str, fmt: str, stream: IO[str] | None = None) -> None:
    """Send log records of ``level`` and above to ``stream`` (stderr) as JSON or text lines."""
    handler = logging.StreamHandler(stream or sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler._motiond = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_motiond", False):  # ours from an earlier call; others stay
            root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())


class _Throttle:
    """At most one log line per key and interval; counts what it held back."""

    def __init__(self, interval: float = LOG_INTERVAL) -> None:
        self.interval = interval
        self._last: dict[str, float] = {}
        self._held: Counter[str] = Counter()

    def allow(self, key: str) -> int | None:
        """None: stay quiet; else the number of lines held back since the last one."""
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self.interval:
            self._held[key] += 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)


# ---------------------------------------------------------------------- batch


@dataclass(frozen=True)
class _Declaration:
    """What a stream declared (channels, rate), kept to re-declare it to a reloaded model."""

    channels: tuple[str, ...] | None
    rate: float | None


class _FlushFirst(Exception):
    """Decoding this message needs the state the batch so far will leave (see ``_width``)."""


@dataclass
class _Batch:
    """Messages received together, decoded, waiting for one pipeline call."""

    messages: int = 0
    decoded_frames: int = 0
    blocks: list[FrameBlock] = field(default_factory=list)
    rejected: list[IngestError] = field(default_factory=list)
    internal_errors: int = 0
    # stream -> perf_counter arrival of its last message in the batch (latency)
    arrival: dict[str, float] = field(default_factory=dict)
    # blocks that declare channels or rate, and streams whose width they may change
    declaring: list[FrameBlock] = field(default_factory=list)
    unsettled: set[str] = field(default_factory=set)
    # streams whose blocks got the declarations carried over a reload
    carried: set[str] = field(default_factory=set)
    # decode_ingest's width callback, bound to this batch (made once, not per message)
    width: Callable[[str], int] | None = None

    def __bool__(self) -> bool:
        return self.messages > 0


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
        self.model: Recogniser | None = None
        self.pipeline: Pipeline | None = None
        #: The endpoints the PULL socket bound (resolved ``*`` ports), and the PUB one.
        self.ingest_endpoints: list[str] = []
        self.publish_endpoint: str | None = None
        #: The port of the HTTP server, or None without one.
        self.http_port: int | None = None

        self._stop = threading.Event()
        self._hurry = threading.Event()  # a second stop signal: skip the drain
        self._reload_requested = threading.Event()
        self._reload_thread: threading.Thread | None = None
        self._reload_result: tuple[Recogniser | None, Pipeline | None, list[str]] | None = None
        self._started = False
        self._serving = False  # started completely
        self._closed = False
        self._pull: zmq.Socket[bytes] | None = None
        self._sub: zmq.Socket[bytes] | None = None
        self._pub: zmq.Socket[bytes] | None = None
        self._ingest: list[zmq.Socket[bytes]] = []
        self._poller = zmq.Poller()
        # The ingest sockets alone: the drain must not wake for handshake events.
        self._ingest_poller = zmq.Poller()
        self._auth: Any = None
        self._monitor: HandshakeMonitor | None = None
        self._declared: dict[str, _Declaration] = {}
        self._carry: dict[str, _Declaration] = {}
        self._carry_until = 0.0
        self._throttle = _Throttle()
        self._watchdog = watchdog_interval()
        self._next_watchdog = 0.0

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
        self.model, self.pipeline = build_pipeline(config, clock=self.clock)
        self._set_model_metrics(self.model)
        if self.health is not None:
            self.health.beat()

        keys = None
        if config.curve:
            keys = load_server_keys(config.curve_secret_key)
            # Before any bind: without the authenticator any client would be let in.
            self._auth = start_authenticator(self.context, config.curve_allow_dir)
            self._monitor = HandshakeMonitor(self.metrics)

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
            self._monitor.watch(sock)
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
        monitors = set(self._monitor.sockets) if self._monitor is not None else set()
        ingest = set(self._ingest)
        while not self._stop.is_set():
            if self.health is not None:
                self.health.beat()
            self._reload_step()
            events = dict(self._poller.poll(POLL_MS))
            if monitors and monitors.intersection(events):
                assert self._monitor is not None
                self._monitor.drain(0)
            if ingest.intersection(events):
                self._pump()
            now = self.clock()
            if now >= next_evict:
                self._evict(now)
                next_evict = now + EVICT_INTERVAL
            if self._watchdog is not None and now >= self._next_watchdog:
                notify("WATCHDOG=1")
                self._next_watchdog = now + self._watchdog

    def _pump(self) -> int:
        """Receive one batch without blocking, process it; returns the messages received."""
        batch = _Batch()
        active = list(self._ingest)
        cap_frames = self.config.batch_max_frames
        received = 0
        while active and received < MAX_BATCH_MESSAGES and batch.decoded_frames < cap_frames:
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
                    batch.messages += 1
                    batch.rejected.append(
                        IngestError(
                            UNDECODABLE,
                            f"message has {parts} ZeroMQ frames: send one msgpack map as a "
                            "single-frame message (no topic frame)",
                        )
                    )
                    continue
                batch = self._accept(frame.bytes, arrival, batch)
        self._process(batch)
        return received

    def _accept(self, raw: bytes, arrival: float, batch: _Batch) -> _Batch:
        """Decode one message into ``batch`` (processing the batch first when needed)."""
        for _ in range(2):
            if batch.width is None:
                assert self.pipeline is not None
                # The pipeline's own width, unless a reload's carried declarations or a
                # declaration earlier in the batch need the checks of _width.
                batch.width = partial(self._width, batch) if self._carry else self.pipeline.width
            try:
                # Finiteness is checked once per batch (_process), not per message.
                block = decode_ingest(
                    raw,
                    width=batch.width,
                    max_frames=self.config.max_frames_per_message,
                    max_bytes=self.config.max_message_bytes,
                    check_finite=False,
                )
            except _FlushFirst:
                self._process(batch)
                batch = _Batch()
                continue
            except IngestError as err:
                batch.messages += 1
                batch.rejected.append(self._foreign(err))
                return batch
            except Exception:
                batch.messages += 1
                batch.internal_errors += 1
                self._log_exception("message", "unexpected error decoding a message; dropped")
                return batch
            # (A gap or a new rate inside one batch is the pipeline's to split.)
            if self._carry:
                block = self._redeclare(block, batch)
            batch.messages += 1
            if block.channels is not None or block.rate is not None:
                self._declares(block, batch)
            batch.blocks.append(block)
            batch.decoded_frames += block.frames.shape[0]
            batch.arrival[block.stream] = arrival
            return batch
        raise AssertionError("decode needed two flushes")  # pragma: no cover

    def _foreign(self, err: IngestError) -> IngestError:
        """``err``, or why its stream cannot open when it is the size error of such a stream.

        A stream's first message declares its channels; refused (another shard's, or
        beyond ``max_streams``), it leaves nothing declared, and its next messages would
        read as ``wrong_size``: the reason to report is the refusal's.
        """
        assert self.pipeline is not None
        if err.reason != WRONG_SIZE or err.stream is None:
            return err
        refusal = self.pipeline.refusal(err.stream)
        if refusal is None:
            return err
        return IngestError(refusal[0], refusal[1], stream=err.stream, seq=err.seq)

    def _width(self, batch: _Batch, stream: str) -> int:
        """Values per frame of ``stream``'s messages that declare no channels.

        A message declaring channels earlier in the batch may change the
        stream's width, or not (the pipeline may reject it): the pipeline
        must decide first, so the batch so far is processed (``_FlushFirst``).
        """
        if batch.unsettled and stream in batch.unsettled:
            raise _FlushFirst
        declared = self._carry.get(stream) if self._carry else None
        if declared is not None and declared.channels is not None:
            return len(declared.channels)
        assert self.pipeline is not None
        return self.pipeline.width(stream)

    def _redeclare(self, block: FrameBlock, batch: _Batch) -> FrameBlock:
        """A stream's message since a reload: what it declared before, added.

        The declaration is carried until the new pipeline holds the stream
        (:meth:`_process`): a first message it refuses must not lose it. What
        a message declares itself replaces the carried part, for the stream's
        later messages too.
        """
        old = self._carry.get(block.stream)
        if old is None:
            return block
        batch.carried.add(block.stream)
        new = _Declaration(
            block.channels if block.channels is not None else old.channels,
            block.rate if block.rate is not None else old.rate,
        )
        if new != old:
            self._carry[block.stream] = new
        return replace(block, channels=new.channels, rate=new.rate)

    def _declares(self, block: FrameBlock, batch: _Batch) -> None:
        """Note a block that declares channels or rate (it may change its stream's width)."""
        assert self.pipeline is not None
        batch.declaring.append(block)
        if block.channels is not None and (
            block.stream in batch.unsettled
            or len(block.channels) != self.pipeline.width(block.stream)
        ):
            batch.unsettled.add(block.stream)
            batch.width = partial(self._width, batch)

    def _process(self, batch: _Batch) -> None:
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
                if err.reason == TOO_MANY_STREAMS:  # relabelled by _foreign
                    metrics.refused_stream()
                self._publish(encode_error(err.event(), session=self.session), "error")
                if log.isEnabledFor(logging.DEBUG):
                    log.debug("rejected a message of stream %s: %s", err.stream, err)
            blocks, non_finite = reject_non_finite(batch.blocks)
            for err in non_finite:
                metrics.rejected(err.reason, 1, err.frames)
                self._publish(encode_error(err.event(), session=self.session), "error")
            if blocks:
                assert self.pipeline is not None
                preds, errors, stats = self.pipeline.process(blocks, now=self.clock())
                accepted = stats.frames
                self._publish_results(preds, errors, stats, batch)
                if batch.declaring:
                    kept = {id(b) for b in blocks}
                    refused = {id(b) for b in batch.declaring if id(b) not in kept}
                    refused.update(id(blocks[i]) for i in stats.refused)
                    self._remember(batch.declaring, refused)
                if batch.carried:
                    held = set(self.pipeline.stream_ids())
                    for stream in batch.carried & held:
                        self._carry.pop(stream, None)
        except Exception:
            metrics.internal_error("batch")
            self._log_exception(
                "batch",
                f"unexpected error processing a batch of {batch.messages} messages; dropped",
            )
        metrics.received(batch.messages, accepted)

    def _publish_results(
        self,
        preds: list[Prediction],
        errors: list[ErrorEvent],
        stats: BatchStats,
        batch: _Batch,
    ) -> None:
        assert self.model is not None
        assert self.pipeline is not None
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
        for reason, count in stats.rejected.items():
            metrics.rejected(reason, count, stats.rejected_frames[reason])
        if stats.refused_streams:
            metrics.refused_stream(stats.refused_streams)
        if stats.gaps:
            metrics.gaps(stats.gaps)
        if stats.windows:
            metrics.classified(stats.windows)
        for label, count in stats.labels.items():
            metrics.predicted(label, count)
        for seconds, frames in zip(stats.inference_seconds, stats.inference_frames, strict=True):
            metrics.observe_inference(seconds, frames)
        metrics.set_active_streams(self.pipeline.n_streams)

    def _remember(self, declaring: list[FrameBlock], refused: set[int]) -> None:
        """Keep the declarations the pipeline accepted (re-sent to a reloaded model).

        ``refused`` holds the ``id`` of each declaring block that was rejected: a
        rejected copy of an accepted message has the same stream and seq.
        """
        assert self.pipeline is not None
        held: set[str] | None = None
        for block in declaring:
            if id(block) in refused:
                continue
            old = self._declared.get(block.stream)
            new = _Declaration(
                block.channels if block.channels is not None else (old.channels if old else None),
                block.rate if block.rate is not None else (old.rate if old else None),
            )
            if new == old:
                continue
            if held is None:
                held = set(self.pipeline.stream_ids())
            if block.stream in held:
                self._declared[block.stream] = new
            else:
                self._declared.pop(block.stream, None)

    def _publish(self, parts: list[bytes], kind: str | None) -> None:
        assert self._pub is not None
        self._pub.send_multipart(parts)
        if kind is not None:
            self.metrics.published_messages(kind)

    def _publish_status(self, state: str, extra: dict[str, Any] | None = None) -> None:
        if self._pub is None:
            return
        model = self.model.info() if self.model is not None else None
        self._publish(
            encode_status(state, session=self.session, model=model, extra=extra), "status"
        )

    def _evict(self, now: float) -> None:
        assert self.pipeline is not None
        try:
            gone = self.pipeline.evict_idle(now)
        except Exception:
            self.metrics.internal_error("batch")
            self._log_exception("batch", "unexpected error evicting idle streams")
            return
        for stream in gone:
            self._declared.pop(stream, None)
        if gone:
            self.metrics.evicted("ttl", len(gone))
            log.info(
                "forgot %d idle streams", len(gone), extra={"event": "evicted", "count": len(gone)}
            )
        if self._carry and now > self._carry_until:
            # Streams that did not come back within the TTL after a reload are gone.
            for stream in self._carry:
                self._declared.pop(stream, None)
            self._carry.clear()
        self.metrics.set_active_streams(self.pipeline.n_streams)

    def _log_exception(self, stage: str, message: str) -> None:
        held = self._throttle.allow(stage)
        if held is None:
            return
        suffix = f" ({held} more since the last report)" if held else ""
        log.exception(message + suffix, extra={"event": "internal_error", "stage": stage})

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
        model = pipeline = None
        try:
            model, pipeline = build_pipeline(self.config, clock=self.clock)
        except Exception as err:
            problems.append(f"the model was kept: {type(err).__name__}: {err}")
        self._reload_result = (model, pipeline, problems)

    def _finish_reload(self) -> None:
        result, self._reload_result = self._reload_result, None
        model, pipeline, problems = result if result is not None else (None, None, ["no result"])
        if model is not None and pipeline is not None:
            old = self.model
            self.model, self.pipeline = model, pipeline
            # The new pipeline holds no stream: each one restarts its windows, and
            # what it declared (channels, rate) is re-declared at its next message.
            self._carry = dict(self._declared)
            self._carry_until = self.clock() + self.config.stream_ttl_seconds
            self._set_model_metrics(model)
            self.metrics.set_active_streams(0)
            log.info(
                "model %s %s replaced %s",
                model.name,
                model.sha256[:12],
                old.sha256[:12] if old is not None else "-",
                extra={
                    "event": "model_swapped",
                    "model": model.info(),
                    "streams": len(self._carry),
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
            log.info("stopped", extra={"event": "stopped"})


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
