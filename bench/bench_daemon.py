"""Throughput, latency and memory of ``motiond serve`` on this machine (not a test).

Side by side, for 1, 100 and 1000 concurrent streams of single-frame and
32-frame messages (raw 120 Hz CMU frames, all 62 channels declared, as
``motiond replay`` sends them):

- **raw ceiling**: a bare PUSH -> PULL loop over 127.0.0.1 TCP that only
  receives and msgpack-decodes the same messages (``msgpack.unpackb`` and a
  view of the frames; frames/s): what the transport and the decoder allow
  one Python process. Beside it, the same loop with the daemon's own
  validation (``decode_ingest`` without the per-message finiteness check,
  then ``reject_non_finite`` over each drained batch, as ``serve`` does);
- **daemon, as fast as it takes them**: a sender process -> ``motiond serve``
  (a subprocess, so it has its own core) -> frames/s the daemon accepted
  (its ``motiond_frames_received_total``), from the first send to the last
  frame counted;
- **daemon, real time**: every stream sends at 120 Hz (the streams staggered
  over one message period) for ``--duration`` seconds; a SUB receiver
  timestamps each prediction. Latency is from sending the message whose
  frame completed the window to receiving its prediction, on the one
  monotonic clock of this machine (the completing frame of each window is
  found offline by feeding the same frames to a ``Pipeline``). It includes
  the daemon's queueing and batching, not the producer's own wait for K
  frames nor the preprocessing filter's delay. ``daemon p99`` is the upper
  bound of the bucket of ``motiond_end_to_end_latency_seconds`` holding the
  99th percentile. ``offered`` is 120 x streams frames/s; ``achieved`` is
  the rate the sender kept times the share of the frames the daemon had
  taken when the last one was sent (below ``offered``: the daemon fell
  behind, its queue grew, and once it is full PUSH blocks the sender, whose
  ``sender lag``, how late it sent, 99th percentile, then grows);
- **memory per stream**: daemon RSS with the real-time streams held, minus
  its RSS before any stream, divided by the number of streams.

The machine is shared: three processes (sender, daemon, receiver) on its cores.

With ``--daemons N`` the daemon is N ``serve`` processes as shards
(``shard_count`` N), the sender routing each stream to its own as
``motiond replay`` does; the daemon columns are then their sums. It measures
scaling out only where the machine has a core per daemon beside the sender's.

Usage::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_daemon.py [--model DIR] [--quick]
    .venv/bin/python bench/bench_daemon.py --model A B --runs 2   # A, B, A, B

Without ``--model`` a quick ten-class bundle is trained into a temporary
directory first (a few seconds). With several bundles every row of the
table is measured for each bundle in turn (A, B, A, B, ...: on a shared
machine only figures measured side by side compare), the whole table
``--runs`` times, and a last table puts each
row's daemon max frames/s, real-time achieved frames/s and p99 of every run
side by side, with the ratio of each bundle's median daemon max to the first
bundle's.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread in every process (the daemon batches instead). Set in the
# environment, not with threadpoolctl: the `motiond serve` subprocesses and the
# spawned sender and receiver inherit it and size their pools from it at start.
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import json
import multiprocessing as mp
import platform
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from motiond.daemon.protocol import shard_of

RATE = 120.0
TRIAL = "14/14_32"  # 2637 frames: streams start at different places of it
PROBE = b"\xc1 probe"


# ------------------------------------------------------------------ messages


def load_trial(path: str) -> tuple[np.ndarray, list[str]]:
    from motiond.io.loader import load_motion

    m = load_motion(path)
    assert m.frame_rate == RATE, m.frame_rate
    return np.ascontiguousarray(m.frames, dtype="<f4"), list(m.channels)


def stream_messages(
    frames: np.ndarray, channels: list[str], stream: str, start: int, n: int, k: int
) -> list[bytes]:
    """The messages of one stream: ``n`` frames from ``start`` (wrapping), ``k`` per message."""
    idx = (start + np.arange(n)) % len(frames)
    data = frames[idx]
    out = []
    for seq, i in enumerate(range(0, n, k)):
        msg: dict[str, Any] = {
            "v": 1,
            "stream": stream,
            "seq": seq,
            "t": i / RATE,
            "frames": data[i : i + k].tobytes(),
        }
        if seq == 0:
            msg["channels"] = channels
            msg["rate"] = RATE
        out.append(msgpack.packb(msg, use_bin_type=True))
    return out


def build(
    frames: np.ndarray, channels: list[str], prefix: str, n_streams: int, n: int, k: int
) -> list[list[bytes]]:
    span = max(1, len(frames) - n)
    return [
        stream_messages(frames, channels, f"{prefix}{i}", (i * 37) % span, n, k)
        for i in range(n_streams)
    ]


# -------------------------------------------------------------------- sender


def sender_main(conn: Connection, trial: str) -> None:
    """A process that builds and sends message sets on command."""
    frames, channels = load_trial(trial)
    ctx = zmq.Context()
    while True:
        cmd = conn.recv()
        if cmd is None:
            break
        kind, endpoints, prefix, n_streams, n, k, out_file = cmd
        streams = build(frames, channels, prefix, n_streams, n, k)
        m = len(streams[0])
        socks = []
        for endpoint in endpoints:  # one per daemon; stream i goes to its shard's
            sock = ctx.socket(zmq.PUSH)
            sock.linger = 30_000
            sock.sndtimeo = 30_000
            sock.connect(endpoint)
            socks.append(sock)
        route = [socks[shard_of(f"{prefix}{i}", len(socks))] for i in range(n_streams)]
        time.sleep(0.2)  # the connection
        sent_at = np.zeros((n_streams, m))
        conn.send("ready")
        conn.recv()  # go
        start = time.monotonic()
        lag = np.zeros(0)
        if kind == "max":
            for j in range(m):  # round-robin: every stream's message j, then j + 1
                for i, s in enumerate(streams):
                    route[i].send(s[j])
        else:
            # Message j of stream i leaves when its last frame is captured.
            period = k / RATE
            offset = period * np.arange(n_streams) / n_streams
            due = offset[:, None] + (np.arange(m)[None, :] * k + k - 1) / RATE
            order = np.argsort(due, axis=None, kind="stable")
            t0 = start + 0.05
            flat = due.ravel()
            sent = sent_at.ravel()
            for index in order.tolist():
                at = t0 + flat[index]
                now = time.monotonic()
                if at - now > 0.0005:
                    time.sleep(at - now)
                # Stamp before sending: the send wakes the I/O thread, which may
                # preempt this one before a stamp taken after it.
                sent[index] = time.monotonic()
                route[index // m].send(streams[index // m][index % m])
            lag = sent - (t0 + flat)
        end = time.monotonic()
        for sock in socks:
            sock.close()
        np.save(out_file, sent_at)
        if lag.size:
            # Real time kept: the sends spanned the schedule (< 1: the sender fell behind).
            ratio = float((flat.max() - flat.min()) / (sent.max() - sent.min()))
            conn.send((start, end, float(np.percentile(lag, 99)), ratio))
        else:
            conn.send((start, end, 0.0, 1.0))
    ctx.term()


class Sender:
    def __init__(self, trial: str) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=sender_main, args=(child, trial), daemon=True)
        self.proc.start()
        self.tmp = tempfile.mkdtemp(prefix="motiond-bench-")

    def run(
        self, kind: str, endpoints: list[str], prefix: str, n_streams: int, n: int, k: int
    ) -> str:
        """Have the sender build the messages and connect; returns its result file.

        With several endpoints (daemons as shards) stream ``{prefix}{i}`` goes to
        ``endpoints[shard_of(id, len(endpoints))]``, as ``motiond replay`` sends it.
        """
        out = os.path.join(self.tmp, f"{prefix}.npy")
        self.conn.send((kind, endpoints, prefix, n_streams, n, k, out))
        if not self.conn.poll(600):
            raise RuntimeError("the sender did not get ready")
        assert self.conn.recv() == "ready"
        return out

    def go(self) -> None:
        self.conn.send("go")

    def result(self, out: str, timeout: float = 600) -> tuple[float, float, float, float, Any]:
        """(start, end, lag p99, schedule/actual span, send times) once everything is sent."""
        if not self.conn.poll(timeout):
            raise RuntimeError("the sender did not finish")
        start, end, lag, ratio = self.conn.recv()
        return start, end, lag, ratio, np.load(out)

    def close(self) -> None:
        self.conn.send(None)
        self.proc.join(10)


# ------------------------------------------------------------- raw ceiling


def raw_ceiling(sender: Sender, n_streams: int, n: int, k: int, validate: bool) -> float:
    """Frames/s through a bare PULL socket and msgpack decoding (``validate``: serve's checks)."""
    from motiond.daemon.protocol import decode_ingest, reject_non_finite

    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.linger = 0
    pull.rcvhwm = 10000
    pull.setsockopt(zmq.MAXMSGSIZE, 1 << 20)
    pull.bind("tcp://127.0.0.1:*")
    endpoint = pull.getsockopt(zmq.LAST_ENDPOINT).decode()
    out = sender.run("max", [endpoint], "v" if validate else "m", n_streams, n, k)
    total = n_streams * n
    got = 0
    width: dict[str, int] = {}

    def w(stream: str) -> int:
        return width.get(stream, 62)

    sender.go()
    first = last = 0.0
    while got < total:
        if not pull.poll(10_000):
            raise RuntimeError(f"raw ceiling: {got} of {total} frames came")
        blocks = []
        while len(blocks) < 4096:
            try:
                raw = pull.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            if not first:
                first = time.monotonic()
            if validate:
                blocks.append(
                    decode_ingest(
                        raw, width=w, max_frames=256, max_bytes=1 << 20, check_finite=False
                    )
                )
            else:
                msg = msgpack.unpackb(raw)
                got += np.frombuffer(msg["frames"], dtype="<f4").size // 62
        if validate:
            kept, _ = reject_non_finite(blocks)
            got += sum(b.n_frames for b in kept)
        last = time.monotonic()
    sender.result(out)
    pull.close()
    ctx.term()
    return total / (last - first)


# ------------------------------------------------------------------ daemon


class Daemon:
    def __init__(self, bundle: str, shard: int = 0, shards: int = 1) -> None:
        args = [
            sys.executable, "-m", "motiond.cli", "serve", "--model", bundle,
            "--ingest-bind", "tcp://127.0.0.1:*", "--publish-bind", "tcp://127.0.0.1:*",
            "--http-bind", "127.0.0.1:0", "--linger-ms", "0", "--drain-seconds", "0",
            "--log-format", "json", "--shard-index", str(shard), "--shard-count", str(shards),
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + 60
        while True:
            try:
                rec = self.events.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError("the daemon did not get ready") from None
            if rec.get("event") == "ready":
                break
        self.ingest = rec["ingest"][0]
        self.publish = rec["publish"]
        self.http = rec["http_port"]

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                self.events.put(json.loads(line))
            except ValueError:
                print(line, end="", file=sys.stderr)

    def rss_kb(self) -> int:
        with open(f"/proc/{self.proc.pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        raise RuntimeError("no VmRSS")

    def metrics(self) -> dict[str, float]:
        from prometheus_client.parser import text_string_to_metric_families

        with urllib.request.urlopen(f"http://127.0.0.1:{self.http}/metrics", timeout=10) as r:
            text = r.read().decode()
        out = {}
        for fam in text_string_to_metric_families(text):
            for s in fam.samples:
                key = s.name + "".join(f",{k}={v}" for k, v in sorted(s.labels.items()))
                out[key] = s.value
        return out

    def received(self) -> float:
        return self.metrics().get("motiond_frames_received_total", 0.0)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def completion_counts(bundle: str, trial: str, n: int) -> dict[int, int]:
    """For each prediction's ``frames``: how many raw frames its stream had sent then."""
    from motiond.daemon.pipeline import Pipeline
    from motiond.daemon.protocol import FrameBlock
    from motiond.models.recogniser import load_recogniser

    frames, channels = load_trial(trial)
    pipeline = Pipeline(load_recogniser(bundle))
    out = {}
    for j in range(n):
        block = FrameBlock(
            "s", j, j / RATE, frames[j : j + 1],
            channels=tuple(channels) if j == 0 else None, rate=RATE if j == 0 else None,
        )  # fmt: skip
        for p in pipeline.process([block])[0]:
            out[p.frames] = j + 1
    return out


def bucket_quantile(m: dict[str, float], name: str, q: float) -> float:
    buckets = sorted(
        (float(key.split("le=")[1]), v)
        for key, v in m.items()
        if key.startswith(name + "_bucket,") and "le=+Inf" not in key
    )
    total = m.get(name + "_count", 0.0)
    for le, count in buckets:
        if count >= q * total:
            return le
    return float("inf")


@dataclass
class Row:
    streams: int
    k: int
    ceiling: float = 0.0
    validated: float = 0.0
    daemon_max: float = 0.0
    offered: float = 0.0
    achieved: float = 0.0
    p50: float = 0.0
    p99: float = 0.0
    daemon_p99: float = 0.0
    lag99: float = 0.0
    kb_per_stream: float = 0.0
    predictions: int = 0


def paced(
    daemons: list[Daemon], sender: Sender, n_streams: int, n: int, k: int, done: dict[int, int]
) -> tuple[float, float, float, float, int]:
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.linger = 0
    sub.rcvhwm = 0
    sub.subscribe(b"")
    pushes = []
    for d in daemons:
        sub.connect(d.publish)
        push = ctx.socket(zmq.PUSH)
        push.linger = 0
        push.connect(d.ingest)
        pushes.append(push)
    deadline = time.monotonic() + 10
    heard: set[str] = set()  # sessions whose probe errors came: subscribed to every daemon
    while len(heard) < len(daemons):
        if time.monotonic() > deadline:
            raise RuntimeError("no subscription")
        for push in pushes:
            push.send(PROBE)
        while sub.poll(50):
            parts = sub.recv_multipart()
            if parts[0] == b"error//":
                heard.add(msgpack.unpackb(parts[1])["session"])
    while sub.poll(100):
        sub.recv_multipart()
    expected = n_streams * sum(1 for c in done.values() if c <= n)
    out = sender.run("paced", [d.ingest for d in daemons], "p", n_streams, n, k)
    base = sum(d.received() for d in daemons)
    taken = 0.0
    sender.go()
    received: list[tuple[float, bytes]] = []
    finished = None
    result = None
    while len(received) < expected:
        if sub.poll(50):
            parts = sub.recv_multipart()
            now = time.monotonic()
            if parts[0].startswith(b"motion/"):
                received.append((now, parts[1]))
        if result is None and sender.conn.poll():
            result = sender.result(out)
            finished = time.monotonic()
            # What the daemons had taken when the last frame left the sender.
            taken = sum(d.received() for d in daemons) - base
        if finished is not None and time.monotonic() - finished > 5:
            break
    if result is None:
        result = sender.result(out)
        taken = sum(d.received() for d in daemons) - base
    _, _, lag, ratio, sent_at = result
    latencies = []
    for now, payload in received:
        p = msgpack.unpackb(payload)
        i = int(p["stream"][1:])
        j = done[p["frames"]]
        latencies.append(now - sent_at[i, (j - 1) // k])
    for push in pushes:
        push.close()
    sub.close()
    ctx.term()
    lat = np.array(latencies) * 1e3
    if (lat <= 0).any():  # the completing message was sent after its prediction came?
        print(f"warning: {(lat <= 0).sum()} latencies <= 0: the completion map is wrong")
    # Real time as the sender kept it, times the share of it the daemons had taken.
    achieved = n_streams * RATE * min(1.0, ratio) * taken / (n_streams * n)
    return (
        achieved,
        float(np.percentile(lat, 50)),
        float(np.percentile(lat, 99)),
        lag * 1e3,
        len(received),
    )


def daemon_max(daemons: list[Daemon], sender: Sender, n_streams: int, n: int, k: int) -> float:
    before = sum(d.received() for d in daemons)
    total = n_streams * n
    out = sender.run("max", [d.ingest for d in daemons], "m", n_streams, n, k)
    sender.go()
    t_go = time.monotonic()
    prev = time.monotonic()
    while True:
        time.sleep(0.05)
        got = sum(d.received() for d in daemons) - before
        now = time.monotonic()
        if got >= total:
            break
        if now - t_go > 300:
            raise RuntimeError(f"daemon: {got} of {total} frames in 300 s")
        prev = now
    start = sender.result(out)[0]
    return total / ((prev + now) / 2 - start)


def train_quick(out: Path) -> Path:
    from motiond.data import data_root
    from motiond.trainer.labelled import find_labelled
    from motiond.trainer.train import TrainConfig, train_bundle

    cmu = data_root() / "cmu"
    items = find_labelled(cmu, cmu / "INDEX.tsv")
    print(f"training a quick bundle on {len(items)} CMU trials ...", file=sys.stderr)
    train_bundle(out, items, TrainConfig(gpdm_rounds=5, max_frames=150, n_jobs=1))
    return out


def measure_row(
    bundle: str,
    done: dict[int, int],
    args: argparse.Namespace,
    sender: Sender,
    n_streams: int,
    k: int,
) -> Row:
    """One row of the table: ``n_streams`` streams of ``k``-frame messages against one bundle."""
    n_paced = round(args.duration * RATE)
    row = Row(n_streams, k)
    total = args.max_frames * (3 if k > 1 else 1)
    per_stream = max(k, total // n_streams // k * k)
    row.ceiling = raw_ceiling(sender, n_streams, per_stream, k, validate=False)
    row.validated = raw_ceiling(sender, n_streams, per_stream, k, validate=True)
    daemons = [Daemon(bundle, i, args.daemons) for i in range(args.daemons)]
    try:
        rss0 = sum(d.rss_kb() for d in daemons)
        row.offered = n_streams * RATE
        row.achieved, row.p50, row.p99, row.lag99, row.predictions = paced(
            daemons, sender, n_streams, n_paced, k, done
        )
        row.daemon_p99 = max(
            bucket_quantile(d.metrics(), "motiond_end_to_end_latency_seconds", 0.99)
            for d in daemons
        )
        row.kb_per_stream = (sum(d.rss_kb() for d in daemons) - rss0) / n_streams
        row.daemon_max = daemon_max(daemons, sender, n_streams, per_stream, k)
    finally:
        for d in daemons:
            d.stop()
    print(
        f"  {Path(bundle).name}: {n_streams} streams, K={k}: ceiling {row.ceiling:,.0f}, "
        f"daemon {row.daemon_max:,.0f} frames/s, p99 {row.p99:.1f} ms",
        file=sys.stderr,
    )
    return row


def print_table(rows: list[Row]) -> None:
    head = (
        "| streams | K | raw ceiling frames/s | + validation frames/s | daemon max frames/s | "
        "daemon / ceiling | real time: offered | "
        "achieved frames/s | p50 ms | p99 ms | daemon p99 <= ms | sender lag p99 ms | "
        "predictions | RSS KiB/stream |"
    )
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for r in rows:
        print(
            f"| {r.streams} | {r.k} | {r.ceiling:,.0f} | {r.validated:,.0f} | "
            f"{r.daemon_max:,.0f} | {r.daemon_max / r.ceiling:.2f} | {r.offered:,.0f} | "
            f"{r.achieved:,.0f} | {r.p50:.2f} | {r.p99:.2f} | {r.daemon_p99 * 1e3:g} | "
            f"{r.lag99:.1f} | {r.predictions:,} | {r.kb_per_stream:.1f} |"
        )


def print_comparison(names: list[str], runs: list[list[list[Row]]]) -> None:
    """Per table row: each bundle's daemon max, real-time achieved frames/s and p99 of every
    run, and the ratio of its median daemon max to the first bundle's (``runs[r][m]``: run r
    of bundle m)."""
    head = (
        "| streams | K | bundle | daemon max frames/s (runs) | achieved frames/s (runs) | "
        "p99 ms (runs) | max / first's |"
    )
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for i, first in enumerate(runs[0][0]):
        base = float(np.median([run[0][i].daemon_max for run in runs]))
        for m, name in enumerate(names):
            rows = [run[m][i] for run in runs]
            med = float(np.median([r.daemon_max for r in rows]))
            print(
                f"| {first.streams} | {first.k} | {name} | "
                + " / ".join(f"{r.daemon_max:,.0f}" for r in rows)
                + " | "
                + " / ".join(f"{r.achieved:,.0f}" for r in rows)
                + " | "
                + " / ".join(f"{r.p99:.1f}" for r in rows)
                + f" | {med / base:.3f} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--model",
        nargs="+",
        metavar="DIR",
        help="bundle directory (default: train a quick one); several: compare them, each "
        "row measured for each in turn, the table --runs times",
    )
    parser.add_argument(
        "--runs", type=int, default=1, help="runs of the whole table per bundle, alternated (1)"
    )
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 100, 1000])
    parser.add_argument("--frames-per-message", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--duration", type=float, default=3.0, help="real-time run, seconds")
    parser.add_argument(
        "--max-frames", type=int, default=100_000, help="frames of a K=1 throughput run (x3 K>1)"
    )
    parser.add_argument("--quick", action="store_true", help="1 and 100 streams, shorter runs")
    parser.add_argument(
        "--daemons",
        type=int,
        default=1,
        metavar="N",
        help="serve as N shards (shard_count N), each stream sent to its own",
    )
    args = parser.parse_args()
    if args.quick:
        args.streams = [s for s in args.streams if s <= 100]
        args.duration = min(args.duration, 2.0)
        args.max_frames //= 4
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")

    from motiond.data import data_root

    trial = str(data_root() / "cmu" / f"{TRIAL}.amc")
    tmp = tempfile.TemporaryDirectory(prefix="motiond-bench-bundle-")
    bundles = args.model or [str(train_quick(Path(tmp.name) / "quick"))]
    names = [Path(b).name for b in bundles]
    if len(set(names)) < len(names):
        names = bundles  # tell apart bundles whose folders share a name

    n_paced = round(args.duration * RATE)
    done = [completion_counts(b, trial, n_paced) for b in bundles]
    sender = Sender(trial)
    runs: list[list[list[Row]]] = []  # runs[r][m]: run r of bundle m, row by row
    try:
        for _ in range(args.runs):
            run: list[list[Row]] = [[] for _ in bundles]
            for k in args.frames_per_message:
                for n_streams in args.streams:
                    # Bundle after bundle within each row: the runs compared are minutes
                    # apart at most, whatever else the machine does meanwhile.
                    for m, b in enumerate(bundles):
                        run[m].append(measure_row(b, done[m], args, sender, n_streams, k))
            runs.append(run)
    finally:
        sender.close()
        tmp.cleanup()

    print(
        f"motiond serve, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, pyzmq {zmq.__version__} (libzmq "
        f"{zmq.zmq_version()}); trial {TRIAL} at 120 Hz, 62 channels"
    )
    print(f"real-time runs: {args.duration:g} s; throughput runs: {args.max_frames:,} frames (K=1)")
    if args.daemons > 1:
        print(
            f"{args.daemons} daemons as shards: daemon columns are their sum (latency: all "
            "predictions; daemon p99: the largest of theirs); the ceilings are one process"
        )
    for r, run in enumerate(runs):
        for name, rows in zip(names, run, strict=True):
            print(f"\nmodel {name}, run {r + 1} of {args.runs}\n")
            print_table(rows)
    if len(bundles) > 1:
        print(f"\nside by side, runs alternated ({', '.join(names)}, ...)\n")
        print_comparison(names, runs)


if __name__ == "__main__":
    main()
