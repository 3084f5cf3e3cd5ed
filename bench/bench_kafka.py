"""A ``motiond serve`` replica fed from Kafka, beside one fed over ZeroMQ (not a test).

On a single-node Apache Kafka broker (KRaft, the jars of ``tests/kafka/pom.xml``,
started by ``tests/kafka_broker.py``), for single-frame and 32-frame messages of
100 streams (raw 120 Hz CMU frames, every message declaring its channels and
rate, as ``motiond replay --to kafka://`` sends them):

- **kafka**: the messages are produced to a 4-partition topic first; then one
  replica (``--ingest kafka://...``) consumes them as fast as it can:
  frames/s from its first counted frame to its last
  (``motiond_frames_received_total``, polled every 50 ms);
- **zeromq**: the same message bytes pushed by this process to a daemon's
  PULL socket as fast as it takes them, frames/s the same way.

Beside them, **zeromq, first**: the messages declaring only each stream's first
(as ``motiond replay`` sends to a ZeroMQ daemon): what declaring in every
message costs. RSS: the daemon's, holding the 100 streams at the end.

All in one sitting, alternated, ``--runs`` times. Then the **takeover**: two
replicas in one group (client ``session.timeout.ms=6000``,
``heartbeat.interval.ms=1000``), one stopped with SIGKILL or SIGTERM: seconds
until the other logs that it owns every partition.

The machine is shared: broker, daemon(s) and this process on its cores.

Usage::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_kafka.py [--model DIR] [--runs 2]

Java and Maven must be on PATH (the broker's jars are resolved into
build/kafka on first use). Without ``--model`` a quick bundle is trained first.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from bench_daemon import train_quick  # noqa: E402
from kafka_broker import Broker, kafka_libs  # noqa: E402

from motiond.daemon.protocol import encode_ingest  # noqa: E402

TRIAL = "14/14_32"
STREAMS = 100
PARTITIONS = 4


def messages(k: int, frames_per_stream: int, declare_all: bool = True) -> list[tuple[str, bytes]]:
    """(stream, message) in send order: the streams interleaved, each in seq order.

    Each message declares its channels and rate, or (``declare_all`` False) each
    stream's first message only, as ``motiond replay`` sends to a ZeroMQ daemon.
    """
    from motiond.data import data_root
    from motiond.io.loader import load_motion

    m = load_motion(data_root() / "cmu" / f"{TRIAL}.amc")
    data = np.ascontiguousarray(m.frames, dtype="<f4")
    per_stream = []
    for s in range(STREAMS):
        idx = ((s * 37) + np.arange(frames_per_stream)) % len(data)
        rows = data[idx]
        per_stream.append(
            [
                encode_ingest(
                    f"cam{s}",
                    seq,
                    i / m.frame_rate,
                    rows[i : i + k],
                    channels=m.channels if declare_all or seq == 0 else None,
                    rate=m.frame_rate if declare_all or seq == 0 else None,
                )
                for seq, i in enumerate(range(0, frames_per_stream, k))
            ]
        )
    out = []
    for seq in range(len(per_stream[0])):
        out += [(f"cam{s}", per_stream[s][seq]) for s in range(STREAMS)]
    return out


class Daemon:
    def __init__(self, bundle: str, *flags: str) -> None:
        args = [
            sys.executable, "-m", "motiond.cli", "serve", "--model", bundle,
            "--publish-bind", "tcp://127.0.0.1:*", "--http-bind", "127.0.0.1:0",
            "--linger-ms", "0", "--drain-seconds", "0", "--log-format", "json", *flags,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.owned: set[int] = set()
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self.wait("ready", 60)

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if "owned" in rec:
                self.owned = set(rec["owned"])
            self.events.put(rec)

    def wait(self, event: str, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                rec = self.events.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"no {event} from the daemon") from None
            if rec.get("event") == event:
                return rec

    def frames(self) -> float:
        url = f"http://127.0.0.1:{self.ready['http_port']}/metrics"
        with urllib.request.urlopen(url, timeout=10) as r:
            for line in r.read().decode().splitlines():
                if line.startswith("motiond_frames_received_total "):
                    return float(line.split()[1])
        raise RuntimeError("no motiond_frames_received_total")

    def rss_mib(self) -> float:
        with open(f"/proc/{self.proc.pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        raise RuntimeError("no VmRSS")

    def stop(self, signum: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signum)
        self.proc.wait(30)


def rate_until(daemon: Daemon, total: float, timeout: float = 300) -> float:
    """frames/s from the first counted frame to the last."""
    t0 = time.monotonic()
    first = last = None
    while True:
        got = daemon.frames()
        now = time.monotonic()
        if got > 0 and first is None:
            first = (now, got)
        if got >= total:
            last = (now, got)
            break
        if now - t0 > timeout:
            raise RuntimeError(f"{got} of {total} frames in {timeout} s")
        time.sleep(0.05)
    assert first is not None
    if last[0] == first[0]:
        return float("inf")
    return (last[1] - first[1]) / (last[0] - first[0])


def create_topic(bootstrap: str, name: str) -> None:
    from confluent_kafka.admin import AdminClient, NewTopic

    admin = AdminClient({"bootstrap.servers": bootstrap})
    for f in admin.create_topics([NewTopic(name, PARTITIONS, 1)]).values():
        f.result(30)
    time.sleep(1.0)  # leaders elected (a single node: at once)


def produce(bootstrap: str, topic: str, msgs: list[tuple[str, bytes]]) -> float:
    from confluent_kafka import Producer

    p = Producer({"bootstrap.servers": bootstrap, "linger.ms": 5, "acks": "all"})
    t0 = time.monotonic()
    for stream, data in msgs:
        while True:
            try:
                p.produce(topic, value=data, key=stream.encode())
                break
            except BufferError:
                p.poll(0.01)
    assert p.flush(60) == 0
    return len(msgs) / (time.monotonic() - t0)


def kafka_run(bundle: str, bootstrap: str, msgs: list[tuple[str, bytes]], total: int, tag: str):
    topic = f"bench-{tag}"
    create_topic(bootstrap, topic)
    msg_rate = produce(bootstrap, topic, msgs)
    d = Daemon(bundle, "--ingest", f"kafka://{bootstrap}/{topic}?group=g-{tag}")
    try:
        return rate_until(d, total), msg_rate, d.rss_mib()
    finally:
        d.stop()


def zmq_run(bundle: str, msgs: list[tuple[str, bytes]], total: int) -> tuple[float, float]:
    d = Daemon(bundle, "--ingest-bind", "tcp://127.0.0.1:*")
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.linger = 0
    push.connect(d.ready["ingest"][0])
    try:
        done = threading.Event()

        def send() -> None:
            for _, data in msgs:
                push.send(data)
            done.set()

        t = threading.Thread(target=send, daemon=True)
        t.start()
        rate = rate_until(d, total)
        t.join(60)
        return rate, d.rss_mib()
    finally:
        push.close()
        ctx.term()
        d.stop()


def takeover(bundle: str, bootstrap: str, signum: int, tag: str) -> float:
    topic = f"takeover-{tag}"
    create_topic(bootstrap, topic)
    url = (
        f"kafka://{bootstrap}/{topic}?group=g-{tag}"
        "&session.timeout.ms=6000&heartbeat.interval.ms=1000"
    )
    a, b = Daemon(bundle, "--ingest", url), Daemon(bundle, "--ingest", url)
    try:
        deadline = time.monotonic() + 60
        while not (a.owned and b.owned and a.owned | b.owned == set(range(PARTITIONS))):
            if time.monotonic() > deadline:
                raise RuntimeError("the group did not form")
            time.sleep(0.05)
        time.sleep(2.0)  # a settled group: heartbeats going
        t0 = time.monotonic()
        b.proc.send_signal(signum)
        while a.owned != set(range(PARTITIONS)):
            if time.monotonic() - t0 > 120:
                raise RuntimeError("no takeover in 120 s")
            time.sleep(0.02)
        return time.monotonic() - t0
    finally:
        b.stop(signal.SIGKILL)
        a.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", help="bundle directory (default: train a quick one)")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--frames", type=int, default=1200, help="frames per stream")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bundle = args.model or str(train_quick(Path(tmp) / "bundle"))
        with Broker(Path(tmp) / "kafka", kafka_libs()) as broker:
            print(f"broker up in {broker.start_seconds:.1f} s", file=sys.stderr)
            print("| K | transport | declares | run | daemon frames/s | RSS MiB | produce msgs/s |")
            print("|---|---|---|---|---|---|---|")
            for k in (1, 32):
                every = messages(k, args.frames)
                once = messages(k, args.frames, declare_all=False)
                total = STREAMS * args.frames
                for run in range(args.runs):
                    n = run + 1
                    rate, made, rss = kafka_run(bundle, broker.bootstrap, every, total, f"{k}-{n}")
                    print(f"| {k} | kafka | every | {n} | {rate:,.0f} | {rss:.0f} | {made:,.0f} |")
                    rate, rss = zmq_run(bundle, every, total)
                    print(f"| {k} | zeromq | every | {n} | {rate:,.0f} | {rss:.0f} | |")
                    rate, rss = zmq_run(bundle, once, total)
                    print(f"| {k} | zeromq | first | {n} | {rate:,.0f} | {rss:.0f} | |", flush=True)
            print()
            print("| stop | run | takeover s |")
            print("|---|---|---|")
            for run in range(args.runs):
                for name, signum in (("SIGKILL", signal.SIGKILL), ("SIGTERM", signal.SIGTERM)):
                    took = takeover(bundle, broker.bootstrap, signum, f"{name}-{run}")
                    print(f"| {name} | {run + 1} | {took:.1f} |", flush=True)


if __name__ == "__main__":
    main()
