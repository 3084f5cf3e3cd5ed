"""Reliability figures of ``motiond serve`` under faults and over time (not a test).

The long forms of ``tests/system/test_faults.py`` and
``tests/daemon/test_reliability.py``, each against ``motiond serve``
processes on 127.0.0.1, printing one table:

- **kill -9 recovery** (``--restarts`` times): two streams replayed in real time
  (``motiond replay``'s code, looping) and a subscriber; the daemon is killed
  with SIGKILL and started again on the same ports. Time from the kill to the
  new daemon's ``ready``, and to the first prediction of the new session for
  every stream (the producer and the subscriber reconnect by themselves; a
  stream is read again once it declares its channels, at most a second later,
  then needs one window of frames).
- **stalled subscriber**: 32 streams of 12 s of frames each, one window per
  preprocessed frame (a prediction per frame), sent as fast as the daemon takes
  them, in alternating rounds without and with a subscriber that never reads;
  a second subscriber reads everything. Ingest seconds per round (median of
  ``--rounds`` each), and whether the reader got every prediction.
- **stream churn**: ``--churn-waves`` waves of 1,000 streams of two messages
  each, every wave forgotten (TTL) before the next; the daemon's RSS after each
  wave.
- **declaring pairs**: the same 10,000 two-message streams when each stream's
  second message follows its declaring first one at once: messages per second
  the daemon takes, against the waves above (the intake decodes such a
  message only after the pipeline took the declaration, one pipeline call each).
- **soak** (``--soak-seconds``): 16 streams at 120 Hz; per minute (or per
  sixth of a shorter soak) the daemon's RSS and the age of each window at its
  prediction (now minus the window's last frame time in the producer's clock),
  p50 and p99.

Usage::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_reliability.py \\
        [--model DIR] [--restarts 5] [--soak-seconds 600] [--churn-waves 100]

Without ``--model`` a quick three-class bundle is trained first (a few seconds).
The daemon runner and helpers are the tests' (``tests/daemon_helpers.py``).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import signal
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from daemon_helpers import (
    Daemon,
    Subscriber,
    blocks_of,
    encode,
    sample,
    scrape,
    subprocess_env,
    wait_for,
)

from motiond.daemon.protocol import decode_published, encode_ingest
from motiond.daemon.replay import replay
from motiond.data import data_root
from motiond.io.loader import load_motion
from motiond.models.motion import Motion

HELD_OUT = ("05/05_01.amc", "64/64_07.amc", "14/14_32.amc")  # walk, golf, sit: not trained on


def train_small(out: Path) -> Path:
    from motiond.trainer.labelled import find_labelled
    from motiond.trainer.train import TrainConfig, train_bundle

    cmu = data_root() / "cmu"
    items = find_labelled(cmu, cmu / "INDEX.tsv", classes=("walk", "golf", "sit"))
    held = {it.label: it for it in items}
    train = [it for it in items if it not in held.values()]
    train_bundle(out, train, TrainConfig(gpdm_rounds=5, max_frames=150, n_jobs=1))
    return out


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class Replaying:
    """``replay`` in real time, looping, in a thread, until :meth:`stop`."""

    def __init__(self, paths: list[Path], to: str, ctx: zmq.Context[Any], streams: int) -> None:
        self._stop = threading.Event()
        self.errors: list[BaseException] = []

        def run() -> None:
            try:
                replay(paths, to, streams=streams, rate="realtime", frames_per_message=4,
                       loop=True, context=ctx, stop=self._stop, send_timeout=30.0)  # fmt: skip
            except BaseException as err:
                self.errors.append(err)

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(30)


def kill9(bundle: Path, paths: list[Path], ctx: zmq.Context[Any], times: int) -> dict[str, Any]:
    ports = [free_port(), free_port()]
    ingest, publish = (f"tcp://127.0.0.1:{p}" for p in ports)
    args = ("--ingest-bind", ingest, "--publish-bind", publish, "--status-interval-seconds", "0.5")
    env = subprocess_env("")
    daemon = Daemon(bundle, env, *args)
    sub = Subscriber.connect(ctx, publish)
    producer = Replaying(paths[:2], ingest, ctx, streams=2)
    streams = {"replay-0", "replay-1"}
    to_ready, to_classified = [], []
    try:
        session = daemon.ready["session"]
        sub.collect(
            lambda: {p["stream"] for p in sub.motion if p["session"] == session} == streams,
            timeout=30,
        )
        for _ in range(times):
            daemon.proc.kill()
            killed = time.monotonic()
            daemon.proc.wait(10)
            daemon = Daemon(bundle, env, *args)
            to_ready.append(time.monotonic() - killed)
            session = daemon.ready["session"]
            sub.motion.clear()
            sub.collect(
                lambda s=session: {p["stream"] for p in sub.motion if p["session"] == s} == streams,
                timeout=60,
            )
            to_classified.append(time.monotonic() - killed)
            time.sleep(1.0)
        assert not producer.errors, producer.errors
    finally:
        producer.stop()
        daemon.close()
        sub.sock.close()
    return {"ready": to_ready, "classified": to_classified}


def looped(motion: Motion, frames: int) -> Motion:
    reps = -(-frames // len(motion.frames))
    return Motion(np.tile(motion.frames, (reps, 1))[:frames], motion.channels, motion.frame_rate)


def stalled_subscriber(
    bundle: Path, motions: list[Motion], ctx: zmq.Context[Any], rounds: int
) -> dict[str, Any]:
    daemon = Daemon(bundle, subprocess_env(""), "--hop-seconds", "0.025", "--sndhwm", "5000")
    port = daemon.ready["http_port"]
    long = [looped(m, 1440) for m in motions]
    reader = Subscriber.connect(ctx, daemon.ready["publish"])
    stop = threading.Event()
    counts: dict[str, int] = {}

    def read() -> None:
        while not stop.is_set():
            if reader.sock.poll(50):
                kind, p = decode_published(reader.sock.recv_multipart())
                if kind == "motion":
                    counts[p["stream"]] = counts.get(p["stream"], 0) + 1

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    time.sleep(0.5)
    times: dict[bool, list[float]] = {False: [], True: []}
    complete = True
    stalled = None
    try:
        for r in range(2 * rounds):
            with_stalled = bool(r % 2)
            if with_stalled and stalled is None:
                stalled = ctx.socket(zmq.SUB)
                stalled.linger = 0
                stalled.rcvhwm = 10
                stalled.setsockopt(zmq.RCVBUF, 4096)
                stalled.subscribe(b"")
                stalled.connect(daemon.ready["publish"])
                time.sleep(0.5)
            if not with_stalled and stalled is not None:
                stalled.close(linger=0)
                stalled = None
                time.sleep(0.5)
            blocks = [b for i in range(32) for b in blocks_of(long[i % 3], f"r{r}-{i}", 16)]
            raws = [encode(b) for b in blocks]
            push = ctx.socket(zmq.PUSH)
            push.linger = 0
            push.connect(daemon.ready["ingest"][0])
            target = sample(scrape(port), "motiond_messages_received_total") + len(raws)
            published0 = sample(scrape(port), "motiond_published_total", kind="motion")
            started = time.perf_counter()
            for raw in raws:
                push.send(raw)
            wait_for(
                lambda t=target: sample(scrape(port), "motiond_messages_received_total") == t,
                timeout=120,
            )
            times[with_stalled].append(time.perf_counter() - started)
            push.close()
            published = sample(scrape(port), "motiond_published_total", kind="motion") - published0
            time.sleep(1.0)
            got = sum(n for s, n in counts.items() if s.startswith(f"r{r}-"))
            complete = complete and got == published
    finally:
        stop.set()
        thread.join(10)
        daemon.close()
    return {
        "without": statistics.median(times[False]),
        "with": statistics.median(times[True]),
        "times": times,
        "reader_complete": complete,
        "predictions_per_round": published,
    }


def churn(bundle: Path, walk: Motion, ctx: zmq.Context[Any], waves: int) -> dict[str, Any]:
    daemon = Daemon(bundle, subprocess_env(""), "--stream-ttl-seconds", "0.2")
    port = daemon.ready["http_port"]
    frames = walk.frames[:16].astype(np.float32)
    push = ctx.socket(zmq.PUSH)
    push.linger = 0
    push.connect(daemon.ready["ingest"][0])
    rss = []
    try:
        for wave in range(waves):
            ids = [f"c{wave}-{i}" for i in range(1000)]
            for s in ids:
                push.send(encode_ingest(s, 0, 0.0, frames[:8], walk.channels, 120.0))
            for s in ids:
                push.send(encode_ingest(s, 1, 8 / 120, frames[8:]))
            wait_for(
                lambda done=(wave + 1) * 1000: (
                    sample(scrape(port), "motiond_stream_evictions_total", reason="ttl") == done
                ),
                timeout=60,
            )
            rss.append(daemon.rss_kib())
        # The same streams' messages, each declaring first followed at once by its second.
        n = 10_000
        before = sample(scrape(port), "motiond_messages_received_total")
        started = time.perf_counter()
        for i in range(n):
            push.send(encode_ingest(f"pair-{i}", 0, 0.0, frames[:8], walk.channels, 120.0))
            push.send(encode_ingest(f"pair-{i}", 1, 8 / 120, frames[8:]))
        wait_for(
            lambda: sample(scrape(port), "motiond_messages_received_total") - before == 2 * n,
            timeout=300,
        )
        pairs_rate = 2 * n / (time.perf_counter() - started)
        # Grouped: the first messages, then the second ones (as the waves).
        before = sample(scrape(port), "motiond_messages_received_total")
        started = time.perf_counter()
        for i in range(n):
            push.send(encode_ingest(f"grouped-{i}", 0, 0.0, frames[:8], walk.channels, 120.0))
        for i in range(n):
            push.send(encode_ingest(f"grouped-{i}", 1, 8 / 120, frames[8:]))
        wait_for(
            lambda: sample(scrape(port), "motiond_messages_received_total") - before == 2 * n,
            timeout=300,
        )
        grouped_rate = 2 * n / (time.perf_counter() - started)
        daemon.signal(signal.SIGTERM)
        daemon.proc.wait(30)
    finally:
        daemon.close()
    return {"rss": rss, "pairs_rate": pairs_rate, "grouped_rate": grouped_rate}


def soak(bundle: Path, paths: list[Path], ctx: zmq.Context[Any], seconds: float) -> list[tuple]:
    daemon = Daemon(bundle, subprocess_env(""))
    sub = ctx.socket(zmq.SUB)
    sub.linger = 0
    sub.subscribe(b"motion/")
    sub.connect(daemon.ready["publish"])
    time.sleep(0.3)
    period = 60.0 if seconds >= 360 else seconds / 6
    rows = []
    producer = Replaying(paths, daemon.ready["ingest"][0], ctx, streams=16)
    try:
        start = time.monotonic()
        ages: list[float] = []
        end_of_period = start + period
        while time.monotonic() - start < seconds:
            if sub.poll(50):
                _, p = decode_published(sub.recv_multipart())
                ages.append(time.time() - p["t_end"])
            if time.monotonic() >= end_of_period:
                rows.append(
                    (
                        end_of_period - start,
                        daemon.rss_kib() / 1024,
                        statistics.median(ages) * 1e3,
                        float(np.quantile(ages, 0.99)) * 1e3,
                        len(ages),
                    )
                )
                ages = []
                end_of_period += period
        assert not producer.errors, producer.errors
    finally:
        producer.stop()
        daemon.close()
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", help="bundle directory (default: train a quick one)")
    parser.add_argument("--restarts", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3, help="stalled-subscriber rounds each")
    parser.add_argument("--churn-waves", type=int, default=100)
    parser.add_argument("--soak-seconds", type=float, default=600.0)
    parser.add_argument(
        "--only", choices=("kill9", "stalled", "churn", "soak"), help="run one part only"
    )
    args = parser.parse_args()
    bundle = Path(args.model) if args.model else train_small(Path(tempfile.mkdtemp()) / "b")
    paths = [data_root() / "cmu" / p for p in HELD_OUT]
    motions = [load_motion(p) for p in paths]
    ctx = zmq.Context()
    if args.only in (None, "kill9"):
        report_kill9(kill9(bundle, paths, ctx, args.restarts), args.restarts)
    if args.only in (None, "stalled"):
        report_stalled(stalled_subscriber(bundle, motions, ctx, args.rounds), args.rounds)
    if args.only in (None, "churn"):
        report_churn(churn(bundle, motions[0], ctx, args.churn_waves))
    if args.only in (None, "soak"):
        report_soak(soak(bundle, paths, ctx, args.soak_seconds), args.soak_seconds)
    ctx.destroy(linger=0)
    return 0


def report_kill9(k: dict[str, Any], restarts: int) -> None:
    print(
        f"kill -9 x{restarts}: kill -> ready {min(k['ready']):.2f} / "
        f"{statistics.median(k['ready']):.2f} / {max(k['ready']):.2f} s (min / median / max); "
        f"kill -> both streams classified {min(k['classified']):.2f} / "
        f"{statistics.median(k['classified']):.2f} / {max(k['classified']):.2f} s",
        flush=True,
    )


def report_stalled(s: dict[str, Any], rounds: int) -> None:
    print(
        f"stalled subscriber: ingest {s['without']:.2f} s without, {s['with']:.2f} s with "
        f"(ratio {s['with'] / s['without']:.2f}, median of {rounds} rounds each, "
        f"{s['predictions_per_round']:.0f} predictions a round); the reader got every "
        f"prediction: {s['reader_complete']}; rounds without "
        + " ".join(f"{t:.2f}" for t in s["times"][False])
        + ", with "
        + " ".join(f"{t:.2f}" for t in s["times"][True]),
        flush=True,
    )


def report_churn(c: dict[str, Any]) -> None:
    rss = c["rss"]
    print(
        f"churn: {len(rss) * 1000} streams in waves of 1,000; RSS (MiB) after wave 1 "
        f"{rss[0] / 1024:.0f}, 10 {rss[min(9, len(rss) - 1)] / 1024:.0f}, "
        f"{len(rss) // 2} {rss[len(rss) // 2 - 1] / 1024:.0f}, {len(rss)} {rss[-1] / 1024:.0f}; "
        f"peak {max(rss) / 1024:.0f}",
        flush=True,
    )
    print(
        f"declaring pairs: {c['pairs_rate']:.0f} messages/s when each stream's second message "
        f"follows its declaring first, {c['grouped_rate']:.0f} when grouped",
        flush=True,
    )


def report_soak(rows: list[tuple[Any, ...]], seconds: float) -> None:
    print(f"soak {seconds:.0f} s, 16 streams at 120 Hz:")
    print("| until s | RSS MiB | window age p50 ms | p99 ms | predictions |")
    print("|---|---|---|---|---|")
    for until, mib, p50, p99, n in rows:
        print(f"| {until:.0f} | {mib:.1f} | {p50:.1f} | {p99:.1f} | {n} |")


if __name__ == "__main__":
    sys.exit(main())
