"""``motiond serve`` processes under faults and over time: kill -9, vanished producers, SIGTERM
under load, stream churn, a soak.

Each test runs ``python -m motiond.cli serve`` (:class:`Daemon`) on 127.0.0.1 and
measures what an operator would: recovery time, resident memory (``/proc``),
latency drift. The figures are printed (``pytest -s``); longer runs are
``bench/bench_reliability.py``. Reload under traffic, a corrupt bundle on
SIGHUP and SIGTERM's exit status are ``test_serve.py``.
"""

from __future__ import annotations

import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq
from daemon_helpers import (
    WAIT,
    Daemon,
    Subscriber,
    assert_same,
    blocks_of,
    encode,
    make_config,
    offline,
    sample,
    scrape,
    subprocess_env,
    wait_for,
)

from motiond.daemon.protocol import decode_published, encode_ingest
from motiond.daemon.replay import replay
from motiond.daemon.server import EVICT_INTERVAL
from motiond.io.loader import load_motion
from motiond.models.motion import Motion

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def motions(tiny_held_out: list[tuple[Path, str]]) -> dict[str, Motion]:
    """The held-out trial of each class, by label."""
    return {label: load_motion(path) for path, label in tiny_held_out}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@contextmanager
def replaying(
    paths: list[Path], to: str, ctx: zmq.Context[Any], *, streams: int = 2, prefix: str = "replay-"
) -> Iterator[list[BaseException]]:
    """``motiond replay`` in real time, looping, in a thread; yields the errors it raised."""
    stop = threading.Event()
    errors: list[BaseException] = []

    def run() -> None:
        try:
            replay(paths, to, streams=streams, rate="realtime", frames_per_message=4, loop=True,
                   context=ctx, stop=stop, send_timeout=WAIT, stream_prefix=prefix)  # fmt: skip
        except BaseException as err:  # reported by the test
            errors.append(err)

    thread = threading.Thread(target=run, name="test-replay", daemon=True)
    thread.start()
    try:
        yield errors
    finally:
        stop.set()
        thread.join(WAIT)


# ------------------------------------------------------------------ kill -9 and restart


def test_kill_9_and_restart_producers_and_subscribers_carry_on(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]], context: zmq.Context[Any]
) -> None:
    """SIGKILL the daemon under traffic and start it again on the same ports: the producer
    and the subscriber reconnect by themselves, the subscriber sees the new session in a
    heartbeat and in predictions, and both streams are classified again within seconds."""
    ports = [free_port(), free_port()]
    ingest, publish = (f"tcp://127.0.0.1:{p}" for p in ports)
    args = ("--ingest-bind", ingest, "--publish-bind", publish, "--status-interval-seconds", "0.5")
    env = subprocess_env("")
    first = Daemon(tiny_bundle, env, *args)
    second: Daemon | None = None
    try:
        sub = Subscriber.connect(context, publish)
        paths = [p for p, label in tiny_held_out if label in ("walk", "golf")]
        streams = {"replay-0", "replay-1"}
        with replaying(paths, ingest, context) as errors:

            def predicted(session: str) -> set[str]:
                return {p["stream"] for p in sub.motion if p["session"] == session}

            sub.collect(lambda: predicted(first.ready["session"]) == streams, what="predictions")
            first.proc.kill()
            killed = time.monotonic()
            first.proc.wait(WAIT)
            second = Daemon(tiny_bundle, env, *args)
            ready = time.monotonic()
            session = second.ready["session"]
            assert session != first.ready["session"]
            seen: dict[str, float] = {}

            def resumed() -> bool:
                for p in sub.motion:
                    if p["session"] == session:
                        seen.setdefault(p["stream"], time.monotonic())
                return set(seen) == streams and any(
                    s["session"] == session and s.get("heartbeat") for s in sub.statuses
                )

            sub.collect(resumed, timeout=20, what="both streams and a heartbeat of the new daemon")
            assert errors == []  # the producer never gave up: PUSH queued and reconnected
        new = [p for p in sub.motion if p["session"] == session]
        for stream in streams:
            # PUB drops what it publishes before the subscriber is back (on a loaded machine
            # its first prediction or two); from the first one received, none is missing.
            seqs = [p["seq"] for p in new if p["stream"] == stream]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            assert seqs[0] <= 3
        got = scrape(second.ready["http_port"])
        # Until a stream re-declares its channels (once a second) the new daemon cannot read it.
        assert sample(got, "motiond_messages_rejected_total", reason="wrong_size") <= 2 * 35
        assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
        recovery = max(seen.values()) - killed
        assert recovery < 15.0, recovery
        print(
            f"\nkill -9: restarted daemon ready {ready - killed:.2f} s after the kill, both "
            f"streams classified again after {recovery:.2f} s "
            f"({recovery - (ready - killed):.2f} s after ready)"
        )
        second.signal(signal.SIGTERM)
        assert second.proc.wait(WAIT) == 0
    finally:
        first.close()
        if second is not None:
            second.close()


# ------------------------------------------------------------------ a producer that vanishes


def test_a_producer_that_vanishes_is_evicted_after_the_ttl(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]], context: zmq.Context[Any]
) -> None:
    """A producer process killed with SIGKILL: its stream is forgotten stream_ttl_seconds
    later (to the sweep's second), a live producer's stream is not."""
    ttl = 1.0
    daemon = Daemon(tiny_bundle, subprocess_env(""), "--stream-ttl-seconds", str(ttl))
    producer = None
    try:
        ingest, port = daemon.ready["ingest"][0], daemon.ready["http_port"]
        sub = Subscriber.connect(context, daemon.ready["publish"])
        walk = next(p for p, label in tiny_held_out if label == "walk")
        producer = subprocess.Popen(
            [sys.executable, "-m", "motiond.cli", "replay", str(walk), "--to", ingest,
             "--frames-per-message", "4", "--loop", "--stream-prefix", "gone-"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=subprocess_env(""),
        )  # fmt: skip
        with replaying([walk], ingest, context, streams=1, prefix="live-") as errors:
            sub.collect(
                lambda: {p["stream"] for p in sub.motion} == {"gone-0", "live-0"},
                timeout=30,
                what="predictions of both producers",
            )
            producer.kill()
            killed = time.monotonic()
            producer.wait(WAIT)
            wait_for(
                lambda: sample(scrape(port), "motiond_stream_evictions_total", reason="ttl") >= 1,
                what="the eviction",
            )
            took = time.monotonic() - killed
            got = scrape(port)
            assert sample(got, "motiond_stream_evictions_total", reason="ttl") == 1
            assert sample(got, "motiond_active_streams") == 1
            n = len(sub.motion)
            sub.collect(lambda: len(sub.motion) > n + 2, what="the live stream goes on")
            assert {p["stream"] for p in sub.motion[n:]} == {"live-0"}
            assert errors == []
        # The last message left at most a message period before the kill; the sweep runs
        # every EVICT_INTERVAL; the scrape polls.
        assert ttl - 0.1 < took < ttl + EVICT_INTERVAL + 1.0, took
        print(f"\nvanished producer: evicted {took:.2f} s after its kill (ttl {ttl:g} s)")
    finally:
        if producer is not None and producer.poll() is None:
            producer.kill()
        daemon.close()


# ------------------------------------------------------------------ SIGTERM under load


def test_sigterm_under_load_exits_in_bounded_time_having_handled_what_it_received(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    """A producer floods as fast as the daemon takes messages; SIGTERM. The daemon exits 0
    within drain + linger + a margin, and every message it received (its stopped line says
    how many) was classified and published as the socket-free pipeline does."""
    drain = 2.0
    daemon = Daemon(
        tiny_bundle, subprocess_env(""), "--drain-seconds", str(drain), "--linger-ms", "1000",
        "--status-interval-seconds", "0.2",
    )  # fmt: skip
    try:
        sub = Subscriber.connect(context, daemon.ready["publish"])
        sub.collect(lambda: bool(sub.statuses), what="a heartbeat: subscribed")
        # More than the daemon takes before the signal: the producer is still sending.
        long = [
            Motion(np.tile(m.frames, (40, 1)), m.channels, m.frame_rate) for m in motions.values()
        ]
        per_stream = [blocks_of(long[i % 3], f"load-{i}", 4) for i in range(8)]
        schedule = [b for group in zip(*per_stream, strict=False) for b in group]
        push = context.socket(zmq.PUSH)
        push.linger = 0
        push.sndtimeo = 500  # once the drain unbinds, sends stop being taken
        push.connect(daemon.ready["ingest"][0])
        sent = 0
        stop = threading.Event()

        def flood() -> None:
            nonlocal sent
            for block in schedule:
                if stop.is_set():
                    return
                try:
                    push.send(encode(block))
                except zmq.Again:
                    return
                sent += 1

        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        sub.collect(lambda: len(sub.motion) >= 50, what="predictions under load")
        started = time.monotonic()
        daemon.signal(signal.SIGTERM)
        code = daemon.proc.wait(WAIT)
        took = time.monotonic() - started
        stop.set()
        thread.join(WAIT)
        assert code == 0
        assert took < drain + 1.0 + 3.0, took
        stopped = daemon.wait_log("stopped")
        received = stopped["messages_received"]
        assert 0 < received <= sent < len(schedule)
        assert stopped["frames_received"] == sum(b.n_frames for b in schedule[:received])
        want = offline(tiny_bundle, make_config(tiny_bundle), schedule[:received])
        n = sum(len(v) for v in want.values())
        sub.collect(lambda: len(sub.motion) >= n, timeout=5, what=f"all {n} predictions")
        sub.quiet()
        got = sub.by_stream()
        assert sorted(got) == sorted(want)
        for stream, preds in got.items():
            assert_same(preds, want[stream])
        print(
            f"\nSIGTERM under load: exit 0 after {took:.2f} s; {received} of {sent} messages sent "
            f"were received, and all {n} of their predictions published"
        )
    finally:
        daemon.close()


# ------------------------------------------------------------------ resources


def test_ten_thousand_short_lived_streams_leave_memory_flat(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    """10,000 streams, each two messages and gone, in ten waves of 1,000: the daemon forgets
    every one (TTL) and holds no state for them after; its resident memory in the last five
    waves stays within a margin of the first five's peak (the per-slot arrays and the
    allocator's pools are as large as one wave needs, then reused)."""
    daemon = Daemon(tiny_bundle, subprocess_env(""), "--stream-ttl-seconds", "0.2")
    try:
        port = daemon.ready["http_port"]
        walk = motions["walk"]
        frames = walk.frames[:16].astype(np.float32)
        push = context.socket(zmq.PUSH)
        push.linger = 0
        push.sndtimeo = int(WAIT * 1000)
        push.connect(daemon.ready["ingest"][0])
        waves, per_wave = 10, 1000
        rss: list[int] = []
        for wave in range(waves):
            ids = [f"churn-{wave}-{i}" for i in range(per_wave)]
            # First messages, then second ones: a stream's second message in the batch of
            # its declaring first one would cost a pipeline call of its own (the intake
            # decodes it only after the pipeline took the declaration).
            for stream in ids:
                push.send(encode_ingest(stream, 0, 0.0, frames[:8], walk.channels, 120.0))
            for stream in ids:
                push.send(encode_ingest(stream, 1, 8 / 120, frames[8:]))
            done = (wave + 1) * per_wave
            wait_for(
                lambda done=done: (
                    sample(scrape(port), "motiond_stream_evictions_total", reason="ttl") == done
                ),
                what=f"wave {wave} forgotten",
            )
            rss.append(daemon.rss_kib())
        got = scrape(port)
        sent = 2 * waves * per_wave
        assert sample(got, "motiond_messages_received_total") == sent
        assert sample(got, "motiond_frames_received_total") == sent * 8
        assert sample(got, "motiond_active_streams") == 0
        rejected = [v for (name, _), v in got.items() if name == "motiond_messages_rejected_total"]
        assert sum(rejected) == 0
        first, last = max(rss[:5]), max(rss[5:])
        assert last - first < 16 * 1024, rss  # KiB
        print(
            f"\nchurn: {waves * per_wave} streams in waves of {per_wave}; RSS after each wave "
            "(MiB): " + " ".join(f"{r / 1024:.0f}" for r in rss) + f"; peak of the last five "
            f"waves - peak of the first five: {(last - first) / 1024:+.1f} MiB"
        )
        daemon.signal(signal.SIGTERM)
        assert daemon.proc.wait(WAIT) == 0
    finally:
        daemon.close()


@dataclass
class Soak:
    latencies: list[tuple[float, float]] = field(default_factory=list)  # (since start, seconds)
    rss: list[tuple[float, int]] = field(default_factory=list)


@pytest.mark.soak
def test_a_bounded_soak_shows_no_growth_in_memory_or_latency(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]], context: zmq.Context[Any]
) -> None:
    """24 s of 16 real-time streams: resident memory and the latency from a window's last
    frame to its prediction are the same in the last third as in the first (after warm-up)."""
    seconds, streams = 24.0, 16
    daemon = Daemon(tiny_bundle, subprocess_env(""))
    try:
        sub = context.socket(zmq.SUB)
        sub.linger = 0
        sub.subscribe(b"motion/")
        sub.connect(daemon.ready["publish"])
        time.sleep(0.3)  # the subscription reaches the daemon before any prediction
        soak = Soak()
        paths = [p for p, _ in tiny_held_out]
        start = time.monotonic()
        with replaying(paths, daemon.ready["ingest"][0], context, streams=streams) as errors:
            next_rss = start
            while (now := time.monotonic()) - start < seconds:
                if now >= next_rss:
                    soak.rss.append((now - start, daemon.rss_kib()))
                    next_rss += 1.0
                if sub.poll(50):
                    _, p = decode_published(sub.recv_multipart())
                    # Replay's t is the producer's wall clock: this is the window's age.
                    soak.latencies.append((now - start, time.time() - p["t_end"]))
            assert errors == []
        got = scrape(daemon.ready["http_port"])
        assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
        assert (
            sum(v for (name, _), v in got.items() if name == "motiond_messages_rejected_total") == 0
        )

        def third(values: list[tuple[float, Any]], k: int) -> list[Any]:
            lo, hi = seconds * k / 3, seconds * (k + 1) / 3
            return [v for t, v in values if lo <= t < hi]

        early, late = third(soak.latencies, 0), third(soak.latencies, 2)
        assert len(early) > 100
        assert len(late) > 100
        p50 = [statistics.median(x) for x in (early, late)]
        p99 = [float(np.quantile(x, 0.99)) for x in (early, late)]
        mem_early, mem_late = statistics.median(third(soak.rss, 0)[3:]), max(third(soak.rss, 2))
        assert mem_late - mem_early < 4 * 1024, soak.rss  # KiB
        assert p50[1] < p50[0] * 1.5 + 0.005, p50
        assert p99[1] < p99[0] * 1.5 + 0.020, p99
        print(
            f"\nsoak {seconds:.0f} s, {streams} streams at 120 Hz: window age p50 "
            f"{p50[0] * 1e3:.1f} -> {p50[1] * 1e3:.1f} ms, p99 {p99[0] * 1e3:.1f} -> "
            f"{p99[1] * 1e3:.1f} ms (first third -> last third); RSS {mem_early / 1024:.1f} -> "
            f"{mem_late / 1024:.1f} MiB"
        )
    finally:
        daemon.close()
