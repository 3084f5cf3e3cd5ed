"""Scale-out on a real Kafka broker: two replicas in one group, one killed mid-run.

A single-node Apache Kafka broker (KRaft, jars from Maven Central:
``tests/kafka_broker.py``) holds a 4-partition topic; two ``motiond serve
--ingest kafka://...`` processes share it in one consumer group; ``replay``
produces 40 streams keyed by stream id in real time. One replica is killed
with SIGKILL while the streams run. The test checks that

- every stream is classified by the survivor within a bounded time after
  the kill (the group's session timeout, a rebalance, one window);
- every message was processed: at the end the group's committed offsets
  (committed only after processing) are the partitions' ends;
- the survivor's metrics account for exactly the messages and frames of the
  offset ranges it logged it read (assignment start to revocation, the
  rewound window included): received, or rejected with a reason.

Under ``CI=true`` it fails when the broker cannot start; elsewhere it skips.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zmq
from daemon_helpers import sample, scrape
from kafka_broker import Broker, kafka_libs, unavailable

from motiond.daemon.protocol import decode_ingest, decode_published
from motiond.daemon.replay import replay

pytestmark = pytest.mark.data

TOPIC = "frames"
GROUP = "motiond"
PARTITIONS = 4
STREAMS = 40
#: Seconds the streams go on after the survivor classified every one of them.
AFTER = 3.0
#: The longest a stream may go unclassified by the survivor after the kill:
#: the 6 s session timeout, the rebalance, and the rewound window read again.
RECOVERY = 30.0
WAIT = 30.0


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    try:
        import confluent_kafka  # noqa: F401
    except ImportError:
        unavailable("confluent-kafka is not installed: pip install -e '.[kafka]'")
    libs = kafka_libs()
    with Broker(tmp_path_factory.mktemp("kafka"), libs) as running:
        yield running


def create_topic(bootstrap: str) -> None:
    from confluent_kafka.admin import AdminClient, NewTopic

    admin = AdminClient({"bootstrap.servers": bootstrap})
    futures = admin.create_topics(
        [NewTopic(TOPIC, num_partitions=PARTITIONS, replication_factor=1)], operation_timeout=30
    )
    for future in futures.values():
        future.result(timeout=30)
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        topic = admin.list_topics(topic=TOPIC, timeout=10).topics.get(TOPIC)
        if (
            topic is not None
            and topic.error is None
            and len(topic.partitions) == PARTITIONS
            and all(p.leader >= 0 for p in topic.partitions.values())
        ):
            return
        time.sleep(0.2)
    raise AssertionError(f"topic {TOPIC} has no leaders after {WAIT:g} s")


class Replica:
    """``python -m motiond.cli serve --ingest kafka://...`` with its JSON log kept."""

    def __init__(self, name: str, bundle: Path, url: str, logfile: Path) -> None:
        self.name = name
        env = {k: v for k, v in os.environ.items() if not k.startswith("MOTIOND_")}
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        args = [
            sys.executable, "-m", "motiond.cli", "serve", "--model", str(bundle),
            "--ingest", url, "--publish-bind", "tcp://127.0.0.1:*",
            "--http-bind", "127.0.0.1:0", "--linger-ms", "200", "--drain-seconds", "1",
            "--log-format", "json",
        ]  # fmt: skip
        self.logfile = logfile
        self.proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True, env=env,
        )  # fmt: skip
        self.log: list[dict[str, Any]] = []
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.owned: set[int] = set()
        self.ready: dict[str, Any] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        with open(self.logfile, "w") as out:
            for line in self.proc.stderr:
                out.write(line)
                try:
                    record = json.loads(line)
                except ValueError:
                    record = {"message": line.rstrip()}
                if "owned" in record:
                    self.owned = set(record["owned"])
                self.log.append(record)
                self.lines.put(record)

    def wait_ready(self) -> dict[str, Any]:
        deadline = time.monotonic() + WAIT
        while not self.ready:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"replica {self.name} not ready: {self.log[-5:]}")
            try:
                record = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            if record.get("event") == "ready":
                self.ready = record
        return self.ready

    def events(self, *names: str) -> list[dict[str, Any]]:
        return [r for r in list(self.log) if r.get("event") in names]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT)


class Predictions:
    """One SUB socket on every replica's PUB; (arrival, session, stream) of each prediction."""

    def __init__(self, endpoints: list[str]) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.linger = 0
        self.sock.rcvhwm = 0
        self.sock.subscribe(b"motion/")
        for endpoint in endpoints:
            self.sock.connect(endpoint)
        self.got: list[tuple[float, str, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sock.poll(100):
                _, payload = decode_published(self.sock.recv_multipart())
                self.got.append((time.monotonic(), payload["session"], payload["stream"]))

    def first_after(self, t: float, session: str) -> dict[str, float]:
        """Per stream, the first prediction of ``session`` that arrived after ``t``."""
        out: dict[str, float] = {}
        for at, who, stream in list(self.got):
            if at > t and who == session and stream not in out:
                out[stream] = at
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(WAIT)
        self.sock.close()
        self.ctx.term()


def wait_until(condition: Any, what: str, timeout: float = WAIT) -> float:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.1)
    return time.monotonic() - t0


def topic_frames(bootstrap: str) -> dict[int, list[int]]:
    """Frames of every message of the topic, per partition, in offset order."""
    from confluent_kafka import Consumer, TopicPartition

    consumer = Consumer(
        {"bootstrap.servers": bootstrap, "group.id": "test-reader", "enable.auto.commit": False}
    )
    try:
        ends = {
            p: consumer.get_watermark_offsets(TopicPartition(TOPIC, p), timeout=10)
            for p in range(PARTITIONS)
        }
        assert all(low == 0 for low, _ in ends.values()), ends
        consumer.assign([TopicPartition(TOPIC, p, 0) for p in range(PARTITIONS)])
        frames: dict[int, list[int]] = {p: [] for p in range(PARTITIONS)}
        deadline = time.monotonic() + WAIT
        while any(len(frames[p]) < ends[p][1] for p in frames):
            assert time.monotonic() < deadline, "could not read the topic back"
            for msg in consumer.consume(num_messages=10000, timeout=0.5):
                assert msg.error() is None, msg.error()
                assert msg.offset() == len(frames[msg.partition()])
                block = decode_ingest(msg.value(), width=lambda s: 0, max_frames=4096)
                assert msg.key() == block.stream.encode()  # keyed by stream id
                frames[msg.partition()].append(block.n_frames)
        return frames
    finally:
        consumer.close()


def committed_and_ends(bootstrap: str) -> tuple[dict[int, int], dict[int, int]]:
    from confluent_kafka import Consumer, TopicPartition

    consumer = Consumer({"bootstrap.servers": bootstrap, "group.id": GROUP})
    try:
        parts = [TopicPartition(TOPIC, p) for p in range(PARTITIONS)]
        committed = {tp.partition: tp.offset for tp in consumer.committed(parts, timeout=10)}
        ends = {p: consumer.get_watermark_offsets(parts[p], timeout=10)[1] for p in committed}
        return committed, ends
    finally:
        consumer.close()


def read_ranges(replica: Replica, ends: dict[int, int]) -> list[tuple[int, int, int]]:
    """The (partition, first, stop) offset ranges a replica logged it read."""
    ranges: list[tuple[int, int, int]] = []
    open_at: dict[int, int] = {}
    for record in replica.events("kafka_assigned", "kafka_revoked", "kafka_lost"):
        if record["event"] == "kafka_assigned":
            for p, _committed, start in record["partitions"]:
                assert start >= 0, record
                open_at[p] = start
        else:
            for p, stop in record["partitions"]:
                first = open_at.pop(p)
                ranges.append((p, first, stop if stop >= 0 else first))
    ranges += [(p, first, ends[p]) for p, first in open_at.items()]
    return ranges


def test_two_replicas_share_a_topic_and_the_survivor_takes_over_after_sigkill(
    broker: Broker,
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    tmp_path: Path,
) -> None:
    create_topic(broker.bootstrap)
    url = (
        f"kafka://{broker.bootstrap}/{TOPIC}?group={GROUP}"
        "&session.timeout.ms=6000&heartbeat.interval.ms=1000"
    )
    survivor = Replica("a", tiny_bundle, url, tmp_path / "a.log")
    victim = Replica("b", tiny_bundle, url, tmp_path / "b.log")
    replicas = [survivor, victim]
    preds: Predictions | None = None
    stop = threading.Event()
    sent: list[Any] = []
    errors: list[BaseException] = []
    producer: threading.Thread | None = None
    try:
        for r in replicas:
            r.wait_ready()
        assert survivor.ready["ingest"] == []
        # The ready line leaves the client properties out (they may hold credentials).
        assert survivor.ready["ingest_kafka"] == f"kafka://{broker.bootstrap}/{TOPIC}?group={GROUP}"
        preds = Predictions([r.ready["publish"] for r in replicas])
        joined = wait_until(
            lambda: (
                survivor.owned
                and victim.owned
                and survivor.owned.isdisjoint(victim.owned)
                and survivor.owned | victim.owned == set(range(PARTITIONS))
            ),
            "both replicas to own partitions",
        )
        print(f"group formed {joined:.1f} s after both were ready: "
              f"a={sorted(survivor.owned)} b={sorted(victim.owned)}")  # fmt: skip

        def produce() -> None:
            try:
                sent.append(
                    replay(
                        [p for p, _ in tiny_held_out],
                        f"kafka://{broker.bootstrap}/{TOPIC}",
                        streams=STREAMS,
                        rate="realtime",
                        frames_per_message=4,
                        loop=True,
                        stop=stop,
                    )
                )
            except BaseException as err:  # reported below
                errors.append(err)

        producer = threading.Thread(target=produce, name="test-replay", daemon=True)
        producer.start()
        ids = {f"replay-{i}" for i in range(STREAMS)}
        sessions = {r.ready["session"]: r.name for r in replicas}
        wait_until(
            lambda: {s for _, _, s in preds.got} == ids,  # type: ignore[union-attr]
            "predictions of every stream",
        )
        by_replica = {
            name: {s for _, who, s in preds.got if sessions[who] == name} for name in ("a", "b")
        }
        assert by_replica["a"], by_replica  # both classify streams
        assert by_replica["b"], by_replica
        assert by_replica["a"].isdisjoint(by_replica["b"])
        time.sleep(2.0)
        before = scrape(victim.ready["http_port"])
        assert sample(before, "motiond_frames_received_total") > 0

        victim.proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        victim.proc.wait(WAIT)
        assert producer.is_alive(), "the streams must still run when the replica dies"

        wait_until(lambda: survivor.owned == set(range(PARTITIONS)), "the takeover", RECOVERY)
        takeover = time.monotonic() - t_kill
        session = survivor.ready["session"]
        wait_until(
            lambda: set(preds.first_after(t_kill, session)) == ids,  # type: ignore[union-attr]
            "the survivor to classify every stream",
            RECOVERY,
        )
        first = preds.first_after(t_kill, session)
        moved = by_replica["b"]
        worst = max(first[s] - t_kill for s in moved)
        print(f"takeover {takeover:.1f} s after SIGKILL; every stream of the killed replica "
              f"classified by the survivor within {worst:.1f} s")  # fmt: skip
        assert worst < RECOVERY

        time.sleep(AFTER)
        stop.set()
        producer.join(WAIT)
        assert not producer.is_alive()
        assert not errors, errors
        (stats,) = sent
        assert stats.streams == STREAMS
        assert stats.messages > 0

        # Every message was processed by a replica: offsets commit only after processing.
        def all_committed() -> bool:
            committed, ends = committed_and_ends(broker.bootstrap)
            return committed == ends

        wait_until(all_committed, "the committed offsets to reach the partitions' ends")
        _, ends = committed_and_ends(broker.bootstrap)
        frames = topic_frames(broker.bootstrap)
        assert sum(len(f) for f in frames.values()) == stats.messages
        assert sum(sum(f) for f in frames.values()) == stats.frames

        # The survivor's metrics account for each message and frame of what it read.
        ranges = read_ranges(survivor, ends)
        messages = sum(stop_ - first_ for _, first_, stop_ in ranges)
        frames_read = sum(sum(frames[p][first_:stop_]) for p, first_, stop_ in ranges)
        got = scrape(survivor.ready["http_port"])
        rejected = {
            labels[0][1]: value
            for (name, labels), value in got.items()
            if name == "motiond_frames_rejected_total" and value
        }
        print(f"survivor read {messages} messages / {frames_read} frames in {len(ranges)} "
              f"ranges; rejected frames by reason: {rejected}; the topic holds "
              f"{stats.messages} messages / {stats.frames} frames")  # fmt: skip
        assert sample(got, "motiond_messages_received_total") == messages
        assert sample(got, "motiond_frames_received_total") + sum(rejected.values()) == (
            frames_read
        )
        assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
        assert sample(got, "motiond_internal_errors_total", stage="message") == 0
        assert sample(got, "motiond_kafka_assigned_partitions") == PARTITIONS
        assert sample(got, "motiond_kafka_rebalance_partitions_total", event="assigned") >= 3
        assert sample(got, "motiond_stream_evictions_total", reason="rebalance") > 0
        # The ranges of the killed replica's partitions start where it had committed, or
        # up to one window earlier: nothing between is skipped.
        last = {p: first_ for p, first_, _ in ranges}
        for record in survivor.events("kafka_assigned")[-1:]:
            for p, done, start in record["partitions"]:
                assert start <= done <= ends[p]
                assert last[p] == start

        survivor.proc.send_signal(signal.SIGTERM)
        assert survivor.proc.wait(WAIT) == 0
    finally:
        stop.set()
        if producer is not None:
            producer.join(WAIT)
        if preds is not None:
            preds.close()
        for r in replicas:
            r.close()
