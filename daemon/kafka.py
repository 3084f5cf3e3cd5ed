"""Kafka as the ingest of ``motiond serve`` and the transport of ``motiond replay``.

``motiond serve --ingest kafka://HOST:PORT/TOPIC?group=NAME`` reads the same
msgpack ingest messages as the ZeroMQ sockets, from a topic keyed by stream
id: Kafka keeps each stream's messages in order in one partition, and the
replicas of one consumer group share the partitions (a rebalance moves them
when replicas come and go). The reference is ``docs/scaling.md``.

The server drives :class:`KafkaIngest` from its loop thread (the client's
callbacks run inside :meth:`KafkaIngest.pump`, so they may touch the
pipeline):

- **pump**: the messages the client has fetched go through the same
  :class:`~motiond.daemon.intake.Intake` (and decoder) as ZeroMQ messages,
  then through the server's ``process``; only then are their offsets stored,
  and the client commits stored offsets every ``auto.commit.interval.ms``, on
  a revocation and on close: at-least-once delivery. A replica that dies
  loses at most the uncommitted tail, which the next owner reads again.
- **assignment**: the replica starts the streams of a newly assigned
  partition over (what it held of them is stale) and starts reading at the
  committed offset, or up to ``rewind`` seconds earlier (default: the
  model's window), so that predictions resume about when the first full
  window has been read again.
- **revocation**: it commits what it processed and forgets the partition's
  streams (another replica holds them now).

``confluent_kafka`` is imported only when a Kafka URL is used (the ``kafka``
extra: ``pip install 'motiond[kafka]'``).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Any, Final
from urllib.parse import parse_qsl, urlsplit

from motiond.daemon.logs import ThrottledLog
from motiond.errors import ConfigError, MotiondError

if TYPE_CHECKING:
    from motiond.daemon.intake import Batch, Intake
    from motiond.daemon.metrics import DaemonMetrics

__all__ = [
    "KAFKA_SCHEME",
    "KafkaIngest",
    "KafkaProducer",
    "KafkaURL",
    "is_kafka_url",
    "parse_kafka_url",
]

log = logging.getLogger(__name__)

KAFKA_SCHEME: Final = "kafka://"
#: Query keys of the URL that are not client properties.
_OWN_KEYS: Final = ("group", "rewind")
#: Client properties the ingest relies on; the URL may not change them.
_FIXED: Final = frozenset(
    {"bootstrap.servers", "group.id", "enable.auto.offset.store", "enable.auto.commit"}
)
_TOPIC = re.compile(r"^[A-Za-z0-9._-]{1,249}$")
_HOST_PORT = re.compile(r"^[^\s,/:]+:\d{1,5}$|^\[[0-9A-Fa-f:.]+\]:\d{1,5}$")
#: How often the lag gauge and the partition-to-streams table are refreshed (s).
_HOUSEKEEPING: Final = 1.0


@dataclass(frozen=True)
class KafkaURL:
    """A parsed ``kafka://HOST:PORT[,HOST:PORT...]/TOPIC?group=NAME[&rewind=S][&prop=value...]``.

    Attributes
    ----------
    bootstrap : str
        The brokers, comma-separated ``HOST:PORT`` (``bootstrap.servers``).
    topic : str
        The topic of the ingest messages.
    group : str or None
        The consumer group of the replicas (required by ``serve``).
    rewind : float or None
        Seconds read again before the committed offset of a newly assigned
        partition; None: the model's window.
    options : mapping of str to str
        Further client (librdkafka) properties, such as ``session.timeout.ms``
        or ``security.protocol``.
    """

    bootstrap: str
    topic: str
    group: str | None = None
    rewind: float | None = None
    options: Mapping[str, str] = field(default_factory=dict)

    def display(self) -> str:
        """The URL without the client properties (which may hold credentials), for logs."""
        group = f"?group={self.group}" if self.group else ""
        return f"{KAFKA_SCHEME}{self.bootstrap}/{self.topic}{group}"


def is_kafka_url(text: str) -> bool:
    """Whether ``text`` names a Kafka topic (``kafka://...``) rather than a ZeroMQ endpoint."""
    return text.startswith(KAFKA_SCHEME)


def parse_kafka_url(text: str, *, need_group: bool = False) -> KafkaURL:
    """Parse and check a ``kafka://`` URL.

    Parameters
    ----------
    text : str
        ``kafka://HOST:PORT/TOPIC?group=NAME``; more brokers comma-separated;
        ``rewind=SECONDS`` (0: none); any other ``key=value`` is a client
        property.
    need_group : bool
        Whether ``group`` must be given (consumers; producers need none).

    Raises
    ------
    ConfigError
        Saying what part is wrong and what was expected.
    """
    example = "kafka://HOST:PORT/TOPIC?group=NAME"
    if not is_kafka_url(text):
        raise ConfigError(f"expected a Kafka URL like {example}, got {text[:80]!r}")
    parts = urlsplit(text)
    brokers = [b.strip() for b in parts.netloc.split(",") if b.strip()]
    if not brokers or not all(_HOST_PORT.match(b) for b in brokers):
        raise ConfigError(
            f"Kafka URL {text[:80]!r}: expected HOST:PORT brokers (comma-separated) after "
            f"kafka://, like {example}"
        )
    topic = parts.path.lstrip("/")
    if not _TOPIC.match(topic):
        raise ConfigError(
            f"Kafka URL {text[:80]!r}: expected a topic of 1..249 characters from "
            f"[A-Za-z0-9._-] after the brokers, got {topic[:80]!r}"
        )
    query: dict[str, str] = {}
    for key, value in parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False):
        if key in query:
            raise ConfigError(f"Kafka URL {text[:80]!r}: {key!r} is given twice")
        query[key] = value
    group = query.pop("group", None)
    if need_group and not group:
        raise ConfigError(
            f"Kafka URL {text[:80]!r} names no consumer group: add ?group=NAME (the replicas "
            "that share the topic's partitions use one group)"
        )
    rewind: float | None = None
    if "rewind" in query:
        raw = query.pop("rewind")
        try:
            rewind = float(raw)
        except ValueError:
            rewind = -1.0
        if not (rewind >= 0 and rewind < 1e6):
            raise ConfigError(
                f"Kafka URL {text[:80]!r}: rewind must be a number of seconds >= 0, got {raw!r}"
            )
    fixed = sorted(_FIXED & set(query))
    if fixed:
        raise ConfigError(
            f"Kafka URL {text[:80]!r} sets {fixed}: motiond sets these itself (the brokers and "
            "group come from the URL, offsets are stored after processing); remove them"
        )
    return KafkaURL(
        ",".join(brokers), topic, group or None, rewind, dict(query)
    )  # fmt: skip


def _confluent() -> ModuleType:
    """``confluent_kafka``, imported on first use only."""
    try:
        import confluent_kafka
    except ImportError:
        raise ConfigError(
            "a kafka:// URL needs the confluent-kafka client: pip install 'motiond[kafka]'"
        ) from None
    return confluent_kafka


class KafkaIngest:
    """A consumer of one topic in one group, feeding the server's intake.

    Parameters
    ----------
    url : KafkaURL
        The topic, group and client properties (``group`` required).
    metrics : DaemonMetrics
        Where partitions, rebalances, lag and client errors are counted.
    max_messages : int
        Most messages taken from the client per :meth:`pump`.
    max_frames : int
        Most frames per batch (``batch_max_frames``): a batch is processed
        when it reaches them.

    Call :meth:`start`, then :meth:`pump` from the server loop, then :meth:`close`.
    """

    def __init__(
        self,
        url: KafkaURL,
        *,
        metrics: DaemonMetrics,
        max_messages: int,
        max_frames: int,
    ) -> None:
        if not url.group:
            raise ConfigError("a Kafka ingest needs a consumer group: add ?group=NAME to the URL")
        self.url = url
        self.metrics = metrics
        self.max_messages = max_messages
        self.max_frames = max_frames
        self._ck: ModuleType | None = None
        self._consumer: Any = None
        self._incremental = False
        self._intake: Intake | None = None  # the intake of the current pump, for callbacks
        #: Next offset to process, per partition this replica owns.
        self._next: dict[int, int] = {}
        #: Streams seen per partition, to start them over when the partition moves.
        self._streams: dict[int, set[str]] = {}
        self._errors = ThrottledLog(log)
        self._housekeeping = 0.0

    # ------------------------------------------------------------ control

    @property
    def assigned(self) -> list[int]:
        """The partitions this replica owns, sorted."""
        return sorted(self._next)

    def start(self, consumer: Any = None) -> None:
        """Make the client and subscribe (the group join happens in later pumps).

        Parameters
        ----------
        consumer : confluent_kafka.Consumer, optional
            A client to use instead of making one from the URL (tests).

        Raises
        ------
        ConfigError
            Without confluent-kafka, or with a client property it refuses.
        """
        ck = self._ck = _confluent()
        conf: dict[str, Any] = {
            "auto.offset.reset": "earliest",
            "auto.commit.interval.ms": 1000,
            "client.id": "motiond",
        }
        conf.update(self.url.options)
        conf.update(
            {
                "bootstrap.servers": self.url.bootstrap,
                "group.id": self.url.group,
                # Offsets are stored after their frames are processed, and only those commit.
                "enable.auto.offset.store": False,
                "enable.auto.commit": True,
                "error_cb": self._on_error,
            }
        )
        strategy = str(conf.get("partition.assignment.strategy", ""))
        self._incremental = (
            str(conf.get("group.protocol", "classic")) == "consumer" or "cooperative" in strategy
        )
        try:
            self._consumer = ck.Consumer(conf) if consumer is None else consumer
            self._consumer.subscribe(
                [self.url.topic],
                on_assign=self._on_assign,
                on_revoke=self._on_revoke,
                on_lost=self._on_lost,
            )
        except ck.KafkaException as err:
            raise ConfigError(f"cannot consume {self.url.topic}: {err}") from None
        log.info(
            "consuming Kafka topic %s in group %s",
            self.url.topic,
            self.url.group,
            extra={"event": "kafka_subscribed", "topic": self.url.topic, "group": self.url.group},
        )

    def close(self) -> None:
        """Commit what was processed and leave the group (its partitions move at once)."""
        consumer, self._consumer = self._consumer, None
        if consumer is None:
            return
        try:
            consumer.close()
        except Exception as err:  # the broker may be gone: nothing more to save
            log.warning("closing the Kafka consumer: %s", err)
        self._next.clear()
        self.metrics.kafka_assigned(0)

    # --------------------------------------------------------------- pump

    def pump(self, intake: Intake, process: Callable[[Batch], None], timeout: float) -> int:
        """Take the messages fetched within ``timeout`` seconds, process them, store offsets.

        Parameters
        ----------
        intake : Intake
            The server's intake (the decoder, the pipeline).
        process : callable
            The server's ``process(batch)``: one pipeline call, publish, count.
        timeout : float
            The longest wait for a first message (s).

        Returns
        -------
        int
            Messages taken (also the client's errors, which carry no frames).
        """
        from motiond.daemon.intake import Batch

        consumer = self._consumer
        if consumer is None:
            return 0
        self._intake = intake
        try:
            messages = consumer.consume(num_messages=self.max_messages, timeout=timeout)
        except Exception as failure:  # a fatal client error, or one raised by a callback
            self._client_error(failure)
            return 0
        finally:
            self._intake = None
        arrival = time.perf_counter()
        batch = Batch()
        done: dict[int, int] = {}  # partition -> next offset, once processed
        for msg in messages:
            err = msg.error()
            if err is not None:
                self._client_error(err)
                continue
            partition, offset = msg.partition(), msg.offset()
            if partition not in self._next:
                continue  # fetched before a revocation: its new owner reads it
            n = len(batch.blocks)
            before = batch
            batch = intake.add(batch, msg.value() or b"", arrival, process)
            if batch.blocks and (batch is not before or len(batch.blocks) > n):
                self._streams.setdefault(partition, set()).add(batch.blocks[-1].stream)
            done[partition] = offset + 1
            if batch.frames >= self.max_frames:
                process(batch)
                batch = Batch()
        process(batch)
        if done:
            self._store(done)
        now = time.monotonic()
        if now >= self._housekeeping:
            self._housekeeping = now + _HOUSEKEEPING
            self._tidy(intake)
        return len(messages)

    def _store(self, done: dict[int, int]) -> None:
        assert self._ck is not None
        tp = self._ck.TopicPartition
        offsets = [tp(self.url.topic, p, o) for p, o in done.items() if p in self._next]
        for p, o in done.items():
            if p in self._next:
                self._next[p] = o
        if not offsets:
            return
        try:
            self._consumer.store_offsets(offsets=offsets)
        except self._ck.KafkaException as err:
            # A partition lost meanwhile: its new owner reads the messages again.
            self._client_error(err.args[0] if err.args else err)

    def _tidy(self, intake: Intake) -> None:
        """Refresh the lag gauge; keep only held streams in the partition table."""
        held = set(intake.pipeline.stream_ids())
        for streams in self._streams.values():
            streams &= held
        consumer, ck = self._consumer, self._ck
        assert ck is not None
        lag = 0
        for p, next_offset in self._next.items():
            try:
                _, high = consumer.get_watermark_offsets(
                    ck.TopicPartition(self.url.topic, p), cached=True
                )
            except Exception:
                continue
            if high is not None and high >= 0 and next_offset >= 0:
                lag += max(0, high - next_offset)
        self.metrics.set_kafka_lag(lag)

    # ---------------------------------------------------------- callbacks

    def _forget(self, partitions: list[int]) -> None:
        """Start over (forget) the streams last read from ``partitions``."""
        streams: set[str] = set()
        for p in partitions:
            streams |= self._streams.pop(p, set())
        intake = self._intake
        if intake is None or not streams:
            return
        held = set(intake.pipeline.stream_ids())
        gone = sorted(streams & held)
        for stream in gone:
            intake.pipeline.close(stream)
        intake.forget(gone)
        if gone:
            self.metrics.evicted("rebalance", len(gone))
            self.metrics.set_active_streams(intake.pipeline.n_streams)

    def _rewind_seconds(self) -> float:
        if self.url.rewind is not None:
            return self.url.rewind
        intake = self._intake
        if intake is None:
            return 0.0
        pipeline = intake.pipeline
        return float(pipeline.window) / float(pipeline.model.rate)

    def _start_offsets(self, consumer: Any, parts: list[Any]) -> dict[int, tuple[int, int]]:
        """Per partition: (committed offset, where to start reading), both resolved."""
        ck = self._ck
        assert ck is not None
        timeout = 10.0
        committed = {tp.partition: tp.offset for tp in consumer.committed(parts, timeout=timeout)}
        reset_earliest = str(self.url.options.get("auto.offset.reset", "earliest")) in (
            "earliest",
            "smallest",
            "beginning",
        )
        rewind = self._rewind_seconds()
        times: dict[int, int] = {}
        if rewind > 0:
            ts = int((time.time() - rewind) * 1000)
            query = [ck.TopicPartition(self.url.topic, tp.partition, ts) for tp in parts]
            for tp in consumer.offsets_for_times(query, timeout=timeout):
                if tp.error is None and tp.offset >= 0:
                    times[tp.partition] = tp.offset
        out: dict[int, tuple[int, int]] = {}
        for tp in parts:
            p = tp.partition
            low, high = consumer.get_watermark_offsets(
                ck.TopicPartition(self.url.topic, p), timeout=timeout
            )
            done = committed.get(p, -1001)
            if done < 0:
                done = low if reset_earliest else high
            start = min(done, times.get(p, done))
            out[p] = (done, max(start, low))
        return out

    def _on_assign(self, consumer: Any, parts: list[Any]) -> None:
        try:
            starts = self._start_offsets(consumer, parts)
        except Exception as err:
            # The committed offsets cannot be read: let the client start where it would.
            log.warning("cannot look up start offsets (%s); reading from the committed ones", err)
            starts = {}
        for tp in parts:
            if tp.partition in starts:
                tp.offset = starts[tp.partition][1]
        self._forget([tp.partition for tp in parts])
        if self._incremental:
            consumer.incremental_assign(parts)
        else:
            consumer.assign(parts)
        for tp in parts:
            self._next[tp.partition] = starts.get(tp.partition, (-1, -1))[1]
        self.metrics.kafka_rebalanced("assigned", len(parts))
        self.metrics.kafka_assigned(len(self._next))
        shown = [[p, *starts.get(p, (-1, -1))] for p in sorted(tp.partition for tp in parts)]
        log.info(
            "assigned partitions %s of %s (partition, committed, start)",
            shown,
            self.url.topic,
            extra={"event": "kafka_assigned", "partitions": shown, "owned": self.assigned},
        )

    def _release(self, consumer: Any, parts: list[Any], lost: bool) -> None:
        ids = sorted(tp.partition for tp in parts)
        ends = [[p, self._next.get(p, -1)] for p in ids]
        if not lost:
            ck = self._ck
            assert ck is not None
            offsets = [ck.TopicPartition(self.url.topic, p, o) for p, o in ends if o >= 0]
            if offsets:
                try:
                    consumer.commit(offsets=offsets, asynchronous=False)
                except Exception as err:
                    log.warning("cannot commit the revoked partitions %s: %s", ids, err)
        self._forget(ids)
        for p in ids:
            self._next.pop(p, None)
        if self._incremental:
            consumer.incremental_unassign(parts)
        else:
            consumer.unassign()
        kind = "lost" if lost else "revoked"
        self.metrics.kafka_rebalanced(kind, len(ids))
        self.metrics.kafka_assigned(len(self._next))
        log.info(
            "%s partitions %s of %s (partition, next offset)",
            kind,
            ends,
            self.url.topic,
            extra={"event": f"kafka_{kind}", "partitions": ends, "owned": self.assigned},
        )

    def _on_revoke(self, consumer: Any, parts: list[Any]) -> None:
        self._release(consumer, parts, lost=False)

    def _on_lost(self, consumer: Any, parts: list[Any]) -> None:
        self._release(consumer, parts, lost=True)

    def _on_error(self, err: Any) -> None:
        self._client_error(err)

    def _client_error(self, err: Any) -> None:
        self.metrics.kafka_error()
        held = self._errors.allow("kafka")
        if held is None:
            return
        suffix = f" ({held} more since the last report)" if held else ""
        log.warning("Kafka client: %s%s", err, suffix, extra={"event": "kafka_error"})


class KafkaProducer:
    """Keyed ingest messages to a topic (``motiond replay --to kafka://...``).

    Parameters
    ----------
    url : KafkaURL
        The brokers, the topic, and client properties (``group`` is ignored).
    timeout : float
        The longest wait for the client to take or deliver messages (s).
    """

    def __init__(self, url: KafkaURL, *, timeout: float = 10.0) -> None:
        ck = self._ck = _confluent()
        self.url = url
        self.timeout = timeout
        self.failed = 0
        self._first_error: str | None = None
        conf: dict[str, Any] = {"linger.ms": 5, "acks": "all", "client.id": "motiond-replay"}
        conf.update(url.options)
        conf["bootstrap.servers"] = url.bootstrap
        try:
            self._producer = ck.Producer(conf)
        except ck.KafkaException as err:
            raise ConfigError(f"cannot produce to {url.topic}: {err}") from None

    def _delivered(self, err: Any, msg: Any) -> None:
        if err is not None:
            self.failed += 1
            if self._first_error is None:
                self._first_error = str(err)

    def send(self, stream: str, data: bytes) -> None:
        """Queue one message keyed by its stream id (waits while the client's queue is full)."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                self._producer.produce(
                    self.url.topic, value=data, key=stream.encode(), on_delivery=self._delivered
                )
                break
            except BufferError:
                if time.monotonic() > deadline:
                    raise _delivery_error(
                        f"Kafka at {self.url.bootstrap} took no message for {self.timeout:g} s"
                    ) from None
                self._producer.poll(0.05)
        self._producer.poll(0)

    def close(self) -> None:
        """Deliver what is queued (within ``timeout``).

        Raises
        ------
        DeliveryError
            When messages were not delivered.
        """
        left = self._producer.flush(self.timeout)
        if left or self.failed:
            raise _delivery_error(
                f"{left} messages not delivered to {self.url.topic} at {self.url.bootstrap} "
                f"within {self.timeout:g} s, {self.failed} refused"
                + (f" (first: {self._first_error})" if self._first_error else "")
            )


def _delivery_error(text: str) -> MotiondError:
    from motiond.daemon.replay import DeliveryError

    return DeliveryError(text)
