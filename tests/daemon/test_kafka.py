"""The Kafka pieces without a broker: URLs, settings, and the ingest's order of work.

The real thing (a broker, two replicas, a SIGKILL) is tests/system/test_kafka.py.
Here :class:`StandIn` plays the few client calls :class:`KafkaIngest` makes, and
runs its rebalance callbacks inside ``consume`` as the client does, to check
what the ingest does in which order: process, then store the offsets; start a
partition's streams over when it is assigned or revoked.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import make_config
from prometheus_client import CollectorRegistry

from motiond.daemon.build import build_pipeline
from motiond.daemon.config import load_config
from motiond.daemon.intake import Batch, Intake
from motiond.daemon.kafka import KafkaIngest, KafkaURL, is_kafka_url, parse_kafka_url
from motiond.daemon.metrics import DaemonMetrics
from motiond.daemon.protocol import UNDECODABLE, encode_ingest
from motiond.daemon.replay import replay
from motiond.errors import ConfigError

ck = pytest.importorskip("confluent_kafka")  # the dev extra has it

BASE = {"model": "bundle"}


def test_urls_parse() -> None:
    url = parse_kafka_url("kafka://k1:9092,k2:9093/frames?group=motiond", need_group=True)
    assert url == KafkaURL("k1:9092,k2:9093", "frames", "motiond", None, {})
    url = parse_kafka_url(
        "kafka://[::1]:9092/cams.v1?group=g&rewind=0&session.timeout.ms=6000&group.protocol=consumer"
    )
    assert (url.bootstrap, url.topic, url.rewind) == ("[::1]:9092", "cams.v1", 0.0)
    assert url.options == {"session.timeout.ms": "6000", "group.protocol": "consumer"}
    assert url.display() == "kafka://[::1]:9092/cams.v1?group=g"
    assert parse_kafka_url("kafka://k:9092/t").group is None  # producers need none
    assert is_kafka_url("kafka://k:9092/t")
    assert not is_kafka_url("tcp://127.0.0.1:5555")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("tcp://k:9092/t?group=g", "expected a Kafka URL"),
        ("kafka:///t?group=g", "HOST:PORT brokers"),
        ("kafka://k/t?group=g", "HOST:PORT brokers"),
        ("kafka://k:9092/?group=g", "expected a topic"),
        ("kafka://k:9092/a b?group=g", "expected a topic"),
        ("kafka://k:9092/t", "names no consumer group"),
        ("kafka://k:9092/t?group=", "names no consumer group"),
        ("kafka://k:9092/t?group=g&rewind=-1", "rewind must be a number of seconds"),
        ("kafka://k:9092/t?group=g&rewind=soon", "rewind must be a number of seconds"),
        ("kafka://k:9092/t?group=g&group=h", "given twice"),
        ("kafka://k:9092/t?group=g&enable.auto.commit=false", "motiond sets these itself"),
        ("kafka://k:9092/t?group=g&bootstrap.servers=x:1", "motiond sets these itself"),
    ],
)
def test_bad_urls_say_what_is_wrong(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_kafka_url(text, need_group=True)


def test_the_ingest_setting_and_its_rules() -> None:
    url = "kafka://127.0.0.1:9092/frames?group=motiond"
    config = load_config(None, {"MOTIOND_INGEST": url}, BASE)
    assert config.ingest == url
    assert config.ingest_bind == ""  # the default PULL socket is off with Kafka
    assert load_config(None, {}, BASE).ingest == ""
    with pytest.raises(ConfigError, match=r"setting ingest .*names no consumer group"):
        load_config(None, {"MOTIOND_INGEST": "kafka://127.0.0.1:9092/frames"}, BASE)
    with pytest.raises(ConfigError, match="leave ingest_bind and ingest_connect empty"):
        load_config(None, {"MOTIOND_INGEST_BIND": "tcp://127.0.0.1:5555"}, {**BASE, "ingest": url})
    with pytest.raises(ConfigError, match="leave ingest_bind and ingest_connect empty"):
        load_config(None, {"MOTIOND_INGEST_CONNECT": "tcp://cam:7000"}, {**BASE, "ingest": url})
    with pytest.raises(ConfigError, match="shard_count at 1"):
        load_config(None, {}, {**BASE, "ingest": url, "shard_count": 2})


def test_replay_sends_to_one_topic_or_to_zeromq() -> None:
    with pytest.raises(ConfigError, match="one Kafka topic, or to ZeroMQ endpoints"):
        replay([Path("unused.amc")], ["kafka://127.0.0.1:9/t", "tcp://127.0.0.1:5555"], streams=1)


# ------------------------------------------------------------------ the ingest


class Message:
    """What the client's ``consume`` returns (the calls the ingest makes)."""

    def __init__(self, partition: int, offset: int, value: bytes | None) -> None:
        self._p, self._o, self._v = partition, offset, value

    def error(self) -> None:
        return None

    def partition(self) -> int:
        return self._p

    def offset(self) -> int:
        return self._o

    def value(self) -> bytes | None:
        return self._v


Step = list[Message] | tuple[str, list[int]]


class StandIn:
    """The client calls of :class:`KafkaIngest`, in a script; records what it was told."""

    def __init__(self, steps: list[Step], committed: dict[int, int]) -> None:
        self.steps = list(steps)
        self.committed_offsets = dict(committed)
        self.calls: list[Any] = []
        self.callbacks: dict[str, Callable[..., None]] = {}

    def subscribe(self, topics: list[str], **callbacks: Callable[..., None]) -> None:
        self.callbacks = callbacks

    def consume(self, num_messages: int, timeout: float) -> list[Message]:
        step = self.steps.pop(0) if self.steps else []
        if isinstance(step, tuple):  # a rebalance runs inside consume, as in the client
            event, partitions = step
            self.callbacks[f"on_{event}"](self, [ck.TopicPartition("t", p) for p in partitions])
            return []
        self.calls.append(("consume", [(m.partition(), m.offset()) for m in step]))
        return step

    def store_offsets(self, offsets: list[Any]) -> None:
        self.calls.append(("store", sorted((tp.partition, tp.offset) for tp in offsets)))

    def commit(self, offsets: list[Any], asynchronous: bool) -> None:
        self.calls.append(("commit", sorted((tp.partition, tp.offset) for tp in offsets)))

    def committed(self, parts: list[Any], timeout: float) -> list[Any]:
        return [
            ck.TopicPartition("t", tp.partition, self.committed_offsets.get(tp.partition, -1001))
            for tp in parts
        ]

    def offsets_for_times(self, parts: list[Any], timeout: float) -> list[Any]:
        return [ck.TopicPartition("t", tp.partition, 2) for tp in parts]  # 2: a window ago

    def get_watermark_offsets(self, tp: Any, timeout: float = 0, cached: bool = False) -> Any:
        return (0, 100)

    def assign(self, parts: list[Any]) -> None:
        self.calls.append(("assign", sorted((tp.partition, tp.offset) for tp in parts)))

    def unassign(self) -> None:
        self.calls.append(("unassign",))

    def close(self) -> None:
        self.calls.append(("close",))


def frames_message(stream: str, seq: int, motion: Any, rows: slice) -> bytes:
    return encode_ingest(
        stream,
        seq,
        seq * 0.05,
        np.asarray(motion.frames[rows], dtype=np.float32),
        channels=motion.channels,
        rate=motion.frame_rate,
    )


@pytest.mark.data
def test_offsets_are_stored_after_processing_and_moved_partitions_start_over(
    tiny_bundle: Path, motions: dict[str, Any]
) -> None:
    motion = next(iter(motions.values()))
    config = make_config(tiny_bundle, http_bind="")
    intake = Intake(
        build_pipeline(config),
        max_frames=config.max_frames_per_message,
        max_bytes=config.max_message_bytes,
        ttl=config.stream_ttl_seconds,
    )
    metrics = DaemonMetrics(CollectorRegistry())
    good = [frames_message("cam0", i, motion, slice(4 * i, 4 * i + 4)) for i in range(3)]
    other = frames_message("cam1", 0, motion, slice(0, 4))
    steps: list[Step] = [
        ("assign", [0, 1]),
        [Message(0, 5, good[0]), Message(1, 7, other), Message(0, 6, b"\xc1 junk")],
        [Message(0, 7, good[1]), Message(3, 9, good[2])],  # 3: not this replica's
        ("revoke", [0]),
    ]
    client = StandIn(steps, committed={0: 5})
    ingest = KafkaIngest(
        parse_kafka_url("kafka://k:9092/t?group=g"), metrics=metrics, max_messages=100,
        max_frames=4096,
    )  # fmt: skip
    ingest.start(consumer=client)
    processed: list[list[str]] = []
    rejected: list[str] = []

    def process(batch: Batch) -> None:
        if not batch:
            return
        client.calls.append(("process", [b.stream for b in batch.blocks]))
        processed.append([b.stream for b in batch.blocks])
        rejected.extend(e.reason for e in batch.rejected)
        intake.pipeline.process(batch.blocks)

    ingest.pump(intake, process, 0.0)
    # Partition 0 had a commit at 5 and a message at 2 a window ago: it starts at 2;
    # partition 1 had none: it starts at its beginning.
    assert client.calls == [("assign", [(0, 2), (1, 0)])]
    assert ingest.assigned == [0, 1]
    client.calls.clear()

    ingest.pump(intake, process, 0.0)
    ingest.pump(intake, process, 0.0)
    assert client.calls == [
        ("consume", [(0, 5), (1, 7), (0, 6)]),
        ("process", ["cam0", "cam1"]),
        ("store", [(0, 7), (1, 8)]),  # after processing, the undecodable one included
        ("consume", [(0, 7), (3, 9)]),
        ("process", ["cam0"]),  # partition 3's message is left to its owner
        ("store", [(0, 8)]),
    ]
    assert rejected == [UNDECODABLE]
    assert set(intake.pipeline.stream_ids()) == {"cam0", "cam1"}
    client.calls.clear()

    ingest.pump(intake, process, 0.0)  # the revocation of partition 0
    assert client.calls == [("commit", [(0, 8)]), ("unassign",)]
    assert intake.pipeline.stream_ids() == ["cam1"]  # cam0 is another replica's now
    assert ingest.assigned == [1]
    sample = metrics.registry.get_sample_value
    assert sample("motiond_stream_evictions_total", {"reason": "rebalance"}) == 1
    assert sample("motiond_kafka_rebalance_partitions_total", {"event": "assigned"}) == 2
    assert sample("motiond_kafka_rebalance_partitions_total", {"event": "revoked"}) == 1
    assert sample("motiond_kafka_assigned_partitions", {}) == 1

    ingest.close()
    assert client.calls[-1] == ("close",)
    assert sample("motiond_kafka_assigned_partitions", {}) == 0
