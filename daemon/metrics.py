"""The daemon's Prometheus metrics, created on an injected registry.

Naming follows Prometheus practice: base units (``_seconds``), counters end in
``_total``, and no label takes an unbounded value (no stream ids: per-stream
detail goes to the ``error/<stream>/`` topic instead). Label values of the
fixed sets (reasons, kinds, results) are created at start so every series
exists at 0 and ``rate()`` sees the first increment. The hot path counts per
batch, not per frame. The reference is ``docs/metrics.md``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Final

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

from motiond.daemon.protocol import PUBLISH_KINDS, REJECT_REASONS, RESTART_REASONS

if TYPE_CHECKING:
    from motiond.daemon.pipeline import BatchStats

__all__ = [
    "BATCH_FRAME_BUCKETS",
    "EVICTION_REASONS",
    "HANDSHAKE_KINDS",
    "INFERENCE_BUCKETS",
    "INTERNAL_ERROR_STAGES",
    "KAFKA_REBALANCE_EVENTS",
    "LATENCY_BUCKETS",
    "RELOAD_RESULTS",
    "DaemonMetrics",
]

#: End-to-end latency buckets, seconds: 50 us .. 1 s.
LATENCY_BUCKETS: Final = (
    50e-6,
    100e-6,
    250e-6,
    500e-6,
    1e-3,
    2.5e-3,
    5e-3,
    10e-3,
    25e-3,
    50e-3,
    100e-3,
    250e-3,
    500e-3,
    1.0,
)
#: One onnxruntime call, seconds: 10 us .. 1 s.
INFERENCE_BUCKETS: Final = (10e-6, 25e-6, *LATENCY_BUCKETS)
#: Frames per onnxruntime call: powers of two up to 65536.
BATCH_FRAME_BUCKETS: Final = tuple(float(2**i) for i in range(17))

#: ``ttl``: idle for ``stream_ttl_seconds``; ``rebalance``: its Kafka partition moved.
EVICTION_REASONS: Final = ("ttl", "rebalance")
#: What a Kafka consumer-group rebalance did to this replica's partitions.
KAFKA_REBALANCE_EVENTS: Final = ("assigned", "revoked", "lost")
#: Where an unexpected exception was caught: handling one message, or a batch.
INTERNAL_ERROR_STAGES: Final = ("message", "batch")
RELOAD_RESULTS: Final = ("ok", "failed")
#: ``auth``: the client key is not allowed; ``protocol``: the peer does not
#: speak CURVE with this server's key (wrong server key, plain-text client).
HANDSHAKE_KINDS: Final = ("auth", "protocol", "other")


class DaemonMetrics:
    """Every metric of one daemon, registered on ``registry``.

    Parameters
    ----------
    registry : CollectorRegistry
        Where the metrics live (never the global default registry, so tests
        and several daemons in one process do not collide).
    """

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.messages_received = Counter(
            "motiond_messages_received_total",
            "Ingest messages received, before validation.",
            registry=registry,
        )
        self.frames_received = Counter(
            "motiond_frames_received_total",
            "Frames in ingest messages accepted by the decoder.",
            registry=registry,
        )
        self.messages_rejected = Counter(
            "motiond_messages_rejected_total",
            "Ingest messages rejected, by reason.",
            ["reason"],
            registry=registry,
        )
        self.frames_rejected = Counter(
            "motiond_frames_rejected_total",
            "Frames in rejected ingest messages (0 when the message could not be read), by reason.",
            ["reason"],
            registry=registry,
        )
        self.windows_classified = Counter(
            "motiond_windows_classified_total",
            "Windows classified.",
            registry=registry,
        )
        self.predictions = Counter(
            "motiond_predictions_total",
            "Predictions published, by published label (a model class or unknown).",
            ["label"],
            registry=registry,
        )
        self.active_streams = Gauge(
            "motiond_active_streams",
            "Streams currently held.",
            registry=registry,
        )
        self.stream_evictions = Counter(
            "motiond_stream_evictions_total",
            "Streams forgotten, by reason (ttl: no message for stream_ttl_seconds; "
            "rebalance: their Kafka partition was assigned or revoked).",
            ["reason"],
            registry=registry,
        )
        self.streams_refused = Counter(
            "motiond_streams_refused_total",
            "Messages of new streams refused because max_streams were held.",
            registry=registry,
        )
        self.stream_gaps = Counter(
            "motiond_stream_gaps_total",
            "Sequence gaps in ingest streams (messages lost before the daemon); each "
            "restarts the stream's windows.",
            registry=registry,
        )
        self.stream_restarts = Counter(
            "motiond_stream_restarts_total",
            "Streams started over because their producer began a new run, by reason "
            "(epoch: a new epoch; declared_seq0: a new seq 0 declaring channels or rate).",
            ["reason"],
            registry=registry,
        )
        self.internal_errors = Counter(
            "motiond_internal_errors_total",
            "Unexpected exceptions caught by the server loop (a bug: see the logs), by stage.",
            ["stage"],
            registry=registry,
        )
        self.end_to_end_latency = Histogram(
            "motiond_end_to_end_latency_seconds",
            "From receiving the message that completed a window to publishing its prediction.",
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.inference = Histogram(
            "motiond_inference_seconds",
            "Duration of one onnxruntime call.",
            buckets=INFERENCE_BUCKETS,
            registry=registry,
        )
        self.batch_frames = Histogram(
            "motiond_batch_frames",
            "Frames in one onnxruntime call.",
            buckets=BATCH_FRAME_BUCKETS,
            registry=registry,
        )
        self.model_info = Info(
            "motiond_model",
            "The model in use (one series; its labels change on reload).",
            registry=registry,
        )
        self.reloads = Counter(
            "motiond_reloads_total",
            "Model reloads, by result.",
            ["result"],
            registry=registry,
        )
        self.curve_handshake_failures = Counter(
            "motiond_curve_handshake_failures_total",
            "Failed CURVE handshakes on ingest and publish sockets, by kind.",
            ["kind"],
            registry=registry,
        )
        self.ingest_disconnects = Counter(
            "motiond_ingest_disconnects_total",
            "Ingest connections closed after their handshake: by the producer, or by libzmq "
            "because a message exceeded max_message_bytes.",
            registry=registry,
        )
        self.ingest_connections = Gauge(
            "motiond_ingest_connections",
            "Ingest connections open (producers connected to the PULL socket, producers the "
            "SUB socket is connected to).",
            registry=registry,
        )
        self.published = Counter(
            "motiond_published_total",
            "Messages published, by kind (motion, error, status).",
            ["kind"],
            registry=registry,
        )
        self.kafka_partitions = Gauge(
            "motiond_kafka_assigned_partitions",
            "Kafka partitions this replica consumes (ingest kafka:// only).",
            registry=registry,
        )
        self.kafka_rebalances = Counter(
            "motiond_kafka_rebalance_partitions_total",
            "Kafka partitions assigned to, revoked from or lost by this replica, by event.",
            ["event"],
            registry=registry,
        )
        self.kafka_lag = Gauge(
            "motiond_kafka_lag_messages",
            "Messages in this replica's partitions not yet processed (from the client's "
            "latest high watermarks).",
            registry=registry,
        )
        self.kafka_errors = Counter(
            "motiond_kafka_client_errors_total",
            "Errors the Kafka client reported (brokers unreachable, topic missing, ...).",
            registry=registry,
        )
        for event in KAFKA_REBALANCE_EVENTS:
            self.kafka_rebalances.labels(event)
        for reason in REJECT_REASONS:
            self.messages_rejected.labels(reason)
            self.frames_rejected.labels(reason)
        for reason in EVICTION_REASONS:
            self.stream_evictions.labels(reason)
        for reason in RESTART_REASONS:
            self.stream_restarts.labels(reason)
        for result in RELOAD_RESULTS:
            self.reloads.labels(result)
        for stage in INTERNAL_ERROR_STAGES:
            self.internal_errors.labels(stage)
        for kind in HANDSHAKE_KINDS:
            self.curve_handshake_failures.labels(kind)
        for kind in PUBLISH_KINDS:
            self.published.labels(kind)

    @staticmethod
    def _check(value: str, allowed: Iterable[str], what: str) -> str:
        # A typo would otherwise create a new series silently.
        if value not in allowed:
            raise ValueError(f"unknown {what} {value!r}: expected one of {tuple(allowed)}")
        return value

    def received(self, messages: int, frames: int) -> None:
        """Count ``messages`` received, of which the accepted ones held ``frames`` frames."""
        self.messages_received.inc(messages)
        self.frames_received.inc(frames)

    def rejected(self, reason: str, messages: int = 1, frames: int = 0) -> None:
        """Count rejected messages (and their frames, when known) under ``reason``."""
        reason = self._check(reason, REJECT_REASONS, "rejection reason")
        self.messages_rejected.labels(reason).inc(messages)
        if frames:
            self.frames_rejected.labels(reason).inc(frames)

    def classified(self, windows: int) -> None:
        """Count ``windows`` classified in one batch."""
        self.windows_classified.inc(windows)

    def predicted(self, label: str, count: int = 1) -> None:
        """Count ``count`` predictions published with ``label``."""
        self.predictions.labels(label).inc(count)

    def set_active_streams(self, count: int) -> None:
        """Set the number of streams held."""
        self.active_streams.set(count)

    def evicted(self, reason: str = "ttl", count: int = 1) -> None:
        """Count streams forgotten."""
        self.stream_evictions.labels(self._check(reason, EVICTION_REASONS, "eviction reason")).inc(
            count
        )

    def refused_stream(self, count: int = 1) -> None:
        """Count ``count`` messages of new streams refused at ``max_streams``."""
        self.streams_refused.inc(count)

    def gaps(self, count: int) -> None:
        """Count sequence gaps (streams whose windows restarted because messages were missing)."""
        self.stream_gaps.inc(count)

    def restarted(self, reason: str, count: int = 1) -> None:
        """Count streams started over because their producer began a new run (``reason``)."""
        self.stream_restarts.labels(self._check(reason, RESTART_REASONS, "restart reason")).inc(
            count
        )

    def internal_error(self, stage: str) -> None:
        """Count an unexpected exception caught while handling a ``message`` or a ``batch``."""
        self.internal_errors.labels(self._check(stage, INTERNAL_ERROR_STAGES, "stage")).inc()

    def observe_latency(self, seconds: Iterable[float]) -> None:
        """Record the end-to-end latency of each prediction of a batch."""
        observe = self.end_to_end_latency.observe
        for value in seconds:
            observe(value)

    def observe_inference(self, seconds: float, frames: int) -> None:
        """Record one onnxruntime call: its duration and its number of frames."""
        self.inference.observe(seconds)
        self.batch_frames.observe(frames)

    def pipeline_batch(self, stats: BatchStats) -> None:
        """Count what one :meth:`Pipeline.process` call did, from its ``stats``.

        Its rejections, refused streams, gaps, restarts, windows classified, published
        labels and onnxruntime calls (duration and frames of each).
        """
        for reason, count in stats.rejected.items():
            self.rejected(reason, count, stats.rejected_frames[reason])
        if stats.refused_streams:
            self.refused_stream(stats.refused_streams)
        if stats.gaps:
            self.gaps(stats.gaps)
        for reason, count in stats.restarts.items():
            self.restarted(reason, count)
        if stats.windows:
            self.classified(stats.windows)
        for label, count in stats.labels.items():
            self.predicted(label, count)
        for seconds, frames in zip(stats.inference_seconds, stats.inference_frames, strict=True):
            self.observe_inference(seconds, frames)

    def set_model(self, name: str, version: str, sha256: str, labels: Iterable[str] = ()) -> None:
        """Describe the model in use and create its label series at 0.

        Parameters
        ----------
        name, version, sha256 : str
            The bundle's identity (``motiond_model_info``).
        labels : iterable of str
            Every label a prediction can have (the classes and ``unknown``).
        """
        self.model_info.info({"name": name, "version": version, "sha256": sha256})
        for label in labels:
            self.predictions.labels(label)

    def reloaded(self, ok: bool) -> None:
        """Count a model reload, successful or not."""
        self.reloads.labels("ok" if ok else "failed").inc()

    def handshake_failed(self, kind: str = "other", count: int = 1) -> None:
        """Count failed CURVE handshakes of ``kind`` (one of :data:`HANDSHAKE_KINDS`)."""
        self.curve_handshake_failures.labels(
            self._check(kind, HANDSHAKE_KINDS, "handshake failure kind")
        ).inc(count)

    def ingest_disconnected(self, count: int = 1) -> None:
        """Count ingest connections that closed after their handshake."""
        self.ingest_disconnects.inc(count)

    def published_messages(self, kind: str, count: int = 1) -> None:
        """Count messages published on the PUB socket under ``kind``."""
        self.published.labels(self._check(kind, PUBLISH_KINDS, "publish kind")).inc(count)

    def kafka_assigned(self, count: int) -> None:
        """Set the number of Kafka partitions this replica consumes."""
        self.kafka_partitions.set(count)

    def kafka_rebalanced(self, event: str, count: int) -> None:
        """Count ``count`` partitions of one rebalance ``event`` (assigned, revoked, lost)."""
        self.kafka_rebalances.labels(
            self._check(event, KAFKA_REBALANCE_EVENTS, "rebalance event")
        ).inc(count)

    def set_kafka_lag(self, messages: int) -> None:
        """Set the messages not yet processed in this replica's partitions."""
        self.kafka_lag.set(messages)

    def kafka_error(self) -> None:
        """Count one error the Kafka client reported."""
        self.kafka_errors.inc()
