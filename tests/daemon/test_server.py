"""`motiond serve` on real sockets: ingest -> publish, bad input, metrics, reload, stop, CURVE.

In-process servers run :class:`Server` in a thread; the signal tests run
``python -m motiond.cli serve`` in a subprocess. Every endpoint is
``tcp://127.0.0.1:*`` (the server reports what it bound), every socket has a
small linger and every wait a timeout.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
import zmq.auth
from prometheus_client.parser import text_string_to_metric_families

from motiond.daemon.config import DaemonConfig, load_config
from motiond.daemon.events import Prediction
from motiond.daemon.notify import notify, watchdog_interval
from motiond.daemon.pipeline import BatchStats, Pipeline
from motiond.daemon.protocol import FrameBlock, decode_published, encode_ingest, shard_of
from motiond.daemon.replay import ReplayStats, replay
from motiond.daemon.security import CurveClient, apply_client, load_curve_client
from motiond.daemon.server import Server, pipeline_settings
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.recogniser import load_recogniser

pytestmark = pytest.mark.data

WAIT = 10.0  # seconds: the bound of every wait for something that should happen
PROBE = b"\xc1 probe"  # never valid msgpack: rejected as undecodable, published on error//


# --------------------------------------------------------------------- helpers


def make_config(bundle: Path, **overrides: Any) -> DaemonConfig:
    values: dict[str, Any] = {
        "model": str(bundle),
        "ingest_bind": "tcp://127.0.0.1:*",
        "publish_bind": "tcp://127.0.0.1:*",
        "http_bind": "127.0.0.1:0",
        "linger_ms": 100,
        "drain_seconds": 1.0,
        "log_format": "text",
    }
    values.update(overrides)
    return load_config(None, {}, values)


@contextmanager
def serving(config: DaemonConfig, **kwargs: Any) -> Iterator[Server]:
    server = Server(config, **kwargs)
    server.start()
    thread = threading.Thread(target=server.run, name="test-server", daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.stop()
        thread.join(WAIT)
        assert not thread.is_alive(), "the server did not stop"


def wait_for(condition: Callable[[], bool], timeout: float = WAIT, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or condition}")
        time.sleep(0.01)


def metric(server: Server, name: str, /, **labels: str) -> float:
    value = server.registry.get_sample_value(name, labels)
    return 0.0 if value is None else value


def pusher(ctx: zmq.Context[Any], endpoint: str) -> zmq.Socket[Any]:
    """A PUSH socket to ``endpoint`` whose sends fail after WAIT instead of blocking forever."""
    push = ctx.socket(zmq.PUSH)
    push.linger = 0
    push.sndtimeo = int(WAIT * 1000)
    push.connect(endpoint)
    return push


def http_get(port: int, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    status, text = http_get(port, "/metrics")
    assert status == 200
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def sample(samples: dict[Any, float], name: str, /, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


@dataclass
class Subscriber:
    """A SUB socket on the daemon's publish endpoint that keeps what it receives."""

    sock: zmq.Socket[Any]
    motion: list[dict[str, Any]] = field(default_factory=list)
    errors: list[tuple[bytes, dict[str, Any]]] = field(default_factory=list)
    statuses: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def connect(
        cls, ctx: zmq.Context[Any], endpoint: str, curve: CurveClient | None = None
    ) -> Subscriber:
        sock = ctx.socket(zmq.SUB)
        sock.linger = 0
        sock.rcvhwm = 0  # keep everything: the tests count
        if curve is not None:
            apply_client(sock, curve.server_public, curve.client_public, curve.client_secret)
        sock.subscribe(b"")
        sock.connect(endpoint)
        return cls(sock)

    def receive(self, timeout: float) -> bool:
        if not self.sock.poll(int(timeout * 1000)):
            return False
        parts = self.sock.recv_multipart()
        kind, payload = decode_published(parts)
        if kind == "motion":
            self.motion.append(payload)
        elif kind == "error":
            self.errors.append((parts[0], payload))
        else:
            self.statuses.append(payload)
        return True

    def collect(self, until: Callable[[], bool], timeout: float = WAIT, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while not until():
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out collecting {what or until}")
            self.receive(min(left, 0.1))

    def quiet(self, silence: float = 0.1) -> None:
        """Receive until nothing came for ``silence`` seconds (bounded)."""
        deadline = time.monotonic() + WAIT
        while self.receive(silence) and time.monotonic() < deadline:
            pass

    def forget(self) -> None:
        self.motion.clear()
        self.errors.clear()
        self.statuses.clear()

    def by_stream(self) -> dict[str, list[dict[str, Any]]]:
        out: dict[str, list[dict[str, Any]]] = {}
        for p in self.motion:
            out.setdefault(p["stream"], []).append(p)
        return out


def wait_subscribed(server: Server, sender: zmq.Socket[Any], sub: Subscriber) -> int:
    """Send probes until one comes back on error// (the subscription works); returns how many."""
    before = metric(server, "motiond_messages_received_total")
    sent = 0
    deadline = time.monotonic() + WAIT
    while not sub.errors:
        assert time.monotonic() < deadline, "no error event for a probe: no subscription?"
        sender.send(PROBE)
        sent += 1
        sub.receive(0.05)
    wait_for(lambda: metric(server, "motiond_messages_received_total") - before >= sent)
    sub.quiet()
    sub.forget()
    return sent


def blocks_of(
    motion: Motion, stream: str, k: int, *, frames: slice = slice(None), declare: bool = True
) -> list[FrameBlock]:
    """The messages a producer sends for ``motion``: K frames each, all channels, t = i / rate."""
    data = motion.frames[frames].astype(np.float32)
    out = []
    for seq, i in enumerate(range(0, len(data), k)):
        first = declare and seq == 0
        out.append(
            FrameBlock(
                stream,
                seq,
                i / motion.frame_rate,
                data[i : i + k],
                channels=motion.channels if first else None,
                rate=motion.frame_rate if first else None,
            )
        )
    return out


def replay_as_fast_as_taken(
    paths: list[Path], to: str | list[str], streams: int, k: int, ctx: zmq.Context[Any]
) -> tuple[ReplayStats, list[FrameBlock]]:
    """``motiond replay`` of ``paths`` as streams ``replay-0 ...``; also the blocks it sent."""
    stats = replay(
        paths, to, streams=streams, rate="max", frames_per_message=k, context=ctx, send_timeout=5.0
    )
    blocks = [
        b
        for i in range(streams)
        for b in blocks_of(load_motion(paths[i % len(paths)]), f"replay-{i}", k)
    ]
    return stats, blocks


def encode(block: FrameBlock) -> bytes:
    return encode_ingest(
        block.stream, block.seq, block.time, block.frames, block.channels, block.rate
    )


def offline(
    bundle: Path,
    config: DaemonConfig,
    *segments: list[FrameBlock],
    stats: list[BatchStats] | None = None,
) -> dict[str, list[Prediction]]:
    """What Pipeline.process gives without any socket, one call per segment, by stream."""
    model = load_recogniser(bundle)
    pipeline = Pipeline(model, pipeline_settings(config, model))
    out: dict[str, list[Prediction]] = {}
    for blocks in segments:
        preds, _, batch = pipeline.process(blocks)
        if stats is not None:
            stats.append(batch)
        for p in preds:
            out.setdefault(p.stream, []).append(p)
    return out


def assert_same(got: list[dict[str, Any]], want: list[Prediction]) -> None:
    """Label for label; numbers equal up to the float noise of other batch sizes."""
    assert [(p["seq"], p["label"], p["raw_label"], p["frames"]) for p in got] == [
        (w.seq, w.label, w.raw_label, w.frames) for w in want
    ]
    # The latents are float32 and onnxruntime blocks its Gemm by the batch's rows, so
    # another batching moves a latent by an ulp or two (1.2e-7); the window's moments
    # (up to cubic in the latents) and their normalisation amplify that to ~2e-6.
    distances = [w.distance for w in want]
    np.testing.assert_allclose([p["distance"] for p in got], distances, rtol=1e-5)
    # A margin is a difference of two distances, so it carries their absolute noise.
    np.testing.assert_allclose(
        [p["margin"] for p in got], [w.margin for w in want], atol=1e-5 * max(distances)
    )
    np.testing.assert_allclose(
        [p["t_start"] - got[0]["t_start"] for p in got],
        [w.time_start - want[0].time_start for w in want],
        atol=1e-6,
    )
    np.testing.assert_allclose(
        [p["t_end"] - p["t_start"] for p in got], [w.time_end - w.time_start for w in want]
    )


@pytest.fixture(scope="module")
def motions(tiny_held_out: list[tuple[Path, str]]) -> dict[str, Motion]:
    """The held-out trial of each class, by label."""
    return {label: load_motion(path) for path, label in tiny_held_out}


# ---------------------------------------------------- (a) ingest -> publish, (c) HTTP


@dataclass
class Replayed:
    server: Server
    sub: Subscriber
    expected: dict[str, list[Prediction]]
    labels: dict[str, str]
    messages: int
    probes: int
    projected: int


@pytest.fixture(scope="module")
def replayed(tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]) -> Iterator[Replayed]:
    """Three held-out trials replayed as three streams of single-frame messages."""
    config = make_config(tiny_bundle)
    ctx = zmq.Context()
    try:
        with serving(config) as server:
            sub = Subscriber.connect(ctx, str(server.publish_endpoint))
            push = pusher(ctx, server.ingest_endpoints[0])
            probes = wait_subscribed(server, push, sub)
            paths = [p for p, _ in tiny_held_out]
            stats, blocks = replay_as_fast_as_taken(paths, server.ingest_endpoints[0], 3, 1, ctx)
            stats_offline: list[BatchStats] = []
            expected = offline(tiny_bundle, config, blocks, stats=stats_offline)
            n = sum(len(v) for v in expected.values())
            sub.collect(lambda: len(sub.motion) >= n, what=f"{n} predictions")
            labels = {f"replay-{i}": label for i, (_, label) in enumerate(tiny_held_out)}
            projected = sum(stats_offline[0].inference_frames)
            yield Replayed(server, sub, expected, labels, stats.messages, probes, projected)
    finally:
        ctx.destroy(linger=0)


def test_replayed_streams_are_classified_as_offline(replayed: Replayed) -> None:
    got = replayed.sub.by_stream()
    assert sorted(got) == sorted(replayed.expected) == ["replay-0", "replay-1", "replay-2"]
    for stream, preds in got.items():
        assert [p["seq"] for p in preds] == list(range(len(preds)))
        right = sum(p["label"] == replayed.labels[stream] for p in preds)
        assert right / len(preds) >= 0.7, (stream, [p["label"] for p in preds])
        assert_same(preds, replayed.expected[stream])
        model = replayed.server.model
        assert model is not None
        assert all(p["model"] == model.info() for p in preds)
        assert all(p["session"] == replayed.server.session for p in preds)
    assert replayed.sub.errors == []


def test_metrics_and_health_over_http(replayed: Replayed) -> None:
    port = replayed.server.http_port
    assert port is not None
    assert http_get(port, "/healthz") == (200, "ok\n")
    assert http_get(port, "/readyz") == (200, "ready\n")
    assert http_get(port, "/nothing")[0] == 404
    got = scrape(port)
    n_preds = sum(len(v) for v in replayed.expected.values())
    assert sample(got, "motiond_messages_received_total") == replayed.messages + replayed.probes
    assert sample(got, "motiond_messages_rejected_total", reason="undecodable") == replayed.probes
    assert sample(got, "motiond_frames_received_total") == replayed.messages  # one frame each
    assert sample(got, "motiond_windows_classified_total") == n_preds
    by_label = Counter(p.label for v in replayed.expected.values() for p in v)
    for label in ("walk", "golf", "sit", "unknown"):
        assert sample(got, "motiond_predictions_total", label=label) == by_label[label]
    assert sample(got, "motiond_published_total", kind="motion") == n_preds
    assert sample(got, "motiond_published_total", kind="error") == replayed.probes
    assert sample(got, "motiond_end_to_end_latency_seconds_count") == n_preds
    assert 0 < sample(got, "motiond_end_to_end_latency_seconds_sum") < n_preds * 1.0
    calls = sample(got, "motiond_inference_seconds_count")
    assert calls >= 1
    assert sample(got, "motiond_batch_frames_count") == calls
    # 120 Hz -> 40 Hz: the projection sees the preprocessed frames, as offline.
    assert sample(got, "motiond_batch_frames_sum") == replayed.projected
    assert sample(got, "motiond_active_streams") == 3
    model = replayed.server.model
    assert model is not None
    assert sample(got, "motiond_model_info", **model.info()) == 1
    assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
    assert sample(got, "motiond_stream_gaps_total") == 0


# ------------------------------------------------------------------ (b) bad input


def raw_message(**fields: Any) -> bytes:
    base: dict[str, Any] = {"v": 1, "seq": 0, "t": 0.0}
    base.update(fields)
    packed: bytes = msgpack.packb(base, use_bin_type=True)
    return packed


def zeros(k: int, d: int = 50) -> bytes:
    return np.zeros((k, d), dtype="<f4").tobytes()


def test_two_shards_share_the_streams(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    """Two daemons as shards 0 and 1 of 2: replay routes each stream to its own, each
    classifies it as one daemon alone would, and a stream sent to the wrong one is refused."""
    paths = [p for p, _ in tiny_held_out]
    ids = [f"replay-{i}" for i in range(6)]
    home = {s: shard_of(s, 2) for s in ids}
    assert set(home.values()) == {0, 1}
    ctx = zmq.Context()
    try:
        with contextlib.ExitStack() as stack:
            servers = [
                stack.enter_context(serving(make_config(tiny_bundle, shard_index=i, shard_count=2)))
                for i in (0, 1)
            ]
            subs = [Subscriber.connect(ctx, str(srv.publish_endpoint)) for srv in servers]
            pushes = []
            for srv, sub in zip(servers, subs, strict=True):
                push = pusher(ctx, srv.ingest_endpoints[0])
                wait_subscribed(srv, push, sub)
                pushes.append(push)
            endpoints = [srv.ingest_endpoints[0] for srv in servers]
            _, blocks = replay_as_fast_as_taken(paths, endpoints, len(ids), 8, ctx)
            expected = offline(tiny_bundle, make_config(tiny_bundle), blocks)
            for shard, sub in enumerate(subs):
                mine = [s for s in ids if home[s] == shard]
                n = sum(len(expected[s]) for s in mine)
                sub.collect(lambda sub=sub, n=n: len(sub.motion) >= n, what=f"{n} predictions")
                sub.quiet()
                got = sub.by_stream()
                assert sorted(got) == sorted(mine)
                for stream in mine:
                    assert_same(got[stream], expected[stream])
                assert sub.errors == []
            # A stream of shard 1 sent to shard 0: refused there, with the right shard named;
            # its later messages too (they declare nothing: without the shard they would
            # read as wrong_size).
            stray = next(s for s in ids if home[s] == 1)
            for block in blocks_of(load_motion(paths[0]), stray, 8)[:3]:
                pushes[0].send(encode(block))
            subs[0].collect(lambda: len(subs[0].errors) >= 3, what="the wrong_shard errors")
            assert [p["reason"] for _, p in subs[0].errors] == ["wrong_shard"] * 3
            assert [p["seq"] for _, p in subs[0].errors] == [0, 1, 2]
            topic, payload = subs[0].errors[0]
            assert "belongs to shard 1 of 2" in payload["detail"]
            assert topic == b"error/" + payload["stream"].encode() + b"/"
            assert metric(servers[0], "motiond_messages_rejected_total", reason="wrong_shard") == 3
            assert servers[0].pipeline is not None
            assert sorted(servers[0].pipeline.stream_ids()) == [s for s in ids if home[s] == 0]
    finally:
        ctx.destroy(linger=0)


def test_bad_input_is_rejected_and_changes_no_good_stream(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    config = make_config(
        tiny_bundle,
        max_streams=3,
        max_frames_per_message=64,
        max_message_bytes=16384,
        ingest_connect=["inproc://test-producer"],
    )
    producer = context.socket(zmq.PUB)  # the SUB ingest side: no transport size check
    producer.linger = 0
    producer.bind("inproc://test-producer")
    good = {
        "good-a": blocks_of(motions["walk"], "good-a", 1),
        "good-b": blocks_of(motions["golf"], "good-b", 16),
    }
    victim = blocks_of(motions["sit"], "victim", 8, frames=slice(0, 400))
    victim = victim[:25] + victim[30:]  # five messages lost: a gap
    names = [f"x{i}" for i in range(50)]
    nan = np.full(50, np.nan, "<f4").tobytes()
    # (when, message, the expected error event's (stream, reason, seq)).
    bad: list[tuple[int, bytes | list[bytes], tuple[str | None, str, int | None]]] = [
        (5, b"\x93\x01\x02 not a map", (None, "undecodable", None)),
        (5, raw_message(stream="s-types", seq="0", frames=zeros(1)), ("s-types", "bad_type", None)),
        (5, raw_message(v=2, stream="s-v2", frames=zeros(1)), ("s-v2", "unsupported_version", 0)),
        (5, raw_message(stream="s-49", frames=zeros(1, 49)), ("s-49", "wrong_size", 0)),
        (5, raw_message(stream="s-nan", frames=nan), ("s-nan", "non_finite", 0)),
        (5, raw_message(stream="s-65", frames=zeros(65)), ("s-65", "too_many_frames", 0)),
        (5, raw_message(stream="s-aa", frames=zeros(1, 2), channels=["a", "a"]),
         ("s-aa", "bad_channels", 0)),
        (5, raw_message(stream="s-0hz", frames=zeros(1), rate=0.0), ("s-0hz", "bad_rate", 0)),
        (5, [b"motion/", raw_message(stream="s-parts", frames=zeros(1))],
         (None, "undecodable", None)),
        (5, raw_message(stream="s-x", frames=zeros(1), channels=names),
         ("s-x", "channels_mismatch", 0)),
        (5, raw_message(stream="s-5hz", frames=zeros(1), rate=5.0),
         ("s-5hz", "rate_unsupported", 0)),
        (300, raw_message(stream="intruder", frames=zeros(1)), ("intruder", "too_many_streams", 0)),
    ]  # fmt: skip
    # Interleave the good streams and the victim by frame time, the bad messages by position.
    schedule = sorted(
        [b for blocks in good.values() for b in blocks] + [replace_time(b, 0.5) for b in victim],
        key=lambda b: (b.time, b.stream),
    )
    with serving(config, context=context) as server:
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        push = pusher(context, server.ingest_endpoints[0])
        wait_subscribed(server, push, sub)
        wait_subscribed(server, producer, sub)
        before = scrape(int(server.http_port or 0))

        # A message above max_message_bytes on TCP: libzmq drops it and the peer.
        big = pusher(context, server.ingest_endpoints[0])
        big.send(raw_message(stream="huge", frames=zeros(100)))
        # On the inproc SUB side it reaches Python, which rejects it.
        producer.send(raw_message(stream="huge", frames=zeros(85)))

        expected = [want for _, _, want in bad] + [(None, "oversized", None)]
        sent = 1  # the oversized inproc one
        last: dict[str, int] = {}
        for i, block in enumerate(schedule):
            for when, message, _ in bad:
                if when == i:
                    if isinstance(message, list):
                        push.send_multipart(message)
                    else:
                        push.send(message)
                    sent += 1
            push.send(encode(block))
            sent += 1
            last[block.stream] = block.seq
            if i == 100:  # the same seq again, other content: dropped
                dup = encode_ingest("good-a", last["good-a"], 0.0, np.zeros((1, 62)))
                push.send(dup)
                expected.append(("good-a", "out_of_order", last["good-a"]))
                sent += 1
            if i == 200:  # an older seq: dropped
                old = last["good-b"] - 2
                push.send(encode_ingest("good-b", old, 0.0, np.zeros((16, 62))))
                expected.append(("good-b", "out_of_order", old))
                sent += 1

        want = offline(tiny_bundle, config, [b for blocks in good.values() for b in blocks])
        # One call per side of the gap: a gap inside one call is not restarted by Pipeline.
        want["victim"] = offline(tiny_bundle, config, victim[:25], victim[25:])["victim"]
        n = sum(len(v) for v in want.values())
        sub.collect(
            lambda: len(sub.motion) >= n and len(sub.errors) >= len(expected),
            what=f"{n} predictions and {len(expected)} errors",
        )
        port = int(server.http_port or 0)
        wait_for(
            lambda: (
                metric(server, "motiond_messages_received_total")
                - sample(before, "motiond_messages_received_total")
                >= sent
            )
        )
        sub.quiet()
        after = scrape(port)

    got = sub.by_stream()
    assert sorted(got) == ["good-a", "good-b", "victim"]
    for stream in ("good-a", "good-b"):
        assert_same(got[stream], want[stream])
    assert_same(got["victim"], want["victim"])
    frames = [p["frames"] for p in got["victim"]]
    assert any(b < a for a, b in itertools.pairwise(frames)), "the gap did not restart windows"

    events = [(e["stream"], e["reason"], e["seq"]) for _, e in sub.errors]
    assert Counter(events) == Counter(expected)
    for topic, e in sub.errors:
        assert topic == f"error/{e['stream'] or ''}/".encode()
        assert e["detail"]

    def delta(name: str, /, **labels: str) -> float:
        return sample(after, name, **labels) - sample(before, name, **labels)

    reasons = Counter(reason for _, reason, _ in expected)
    for reason in set(reasons) | {"undecodable", "oversized"}:
        assert delta("motiond_messages_rejected_total", reason=reason) == reasons[reason], reason
    assert delta("motiond_frames_rejected_total", reason="out_of_order") == 1 + 16
    assert delta("motiond_frames_rejected_total", reason="too_many_streams") == 1
    assert delta("motiond_frames_rejected_total", reason="undecodable") == 0
    # Everything sent was received, except the message libzmq dropped.
    assert delta("motiond_messages_received_total") == sent
    assert delta("motiond_streams_refused_total") == 1
    assert delta("motiond_stream_gaps_total") == 1
    assert sample(after, "motiond_active_streams") == 3
    assert sample(after, "motiond_internal_errors_total", stage="message") == 0
    assert sample(after, "motiond_internal_errors_total", stage="batch") == 0
    big.close(linger=0)


def replace_time(block: FrameBlock, offset: float) -> FrameBlock:
    """The block scheduled ``offset`` seconds later (its stream starts later)."""
    return FrameBlock(
        block.stream, block.seq, block.time + offset, block.frames, block.channels, block.rate
    )


@contextmanager
def started(
    bundle: Path, clock: Callable[[], float] | None = None, **overrides: Any
) -> Iterator[Server]:
    """A started server that the test drives itself (no loop thread)."""
    server = Server(make_config(bundle, http_bind="", **overrides))
    if clock is not None:
        server.clock = clock
    server.start()
    try:
        yield server
    finally:
        server.stop()
        server._close()


def test_a_declaration_inside_a_batch_sets_the_width_of_what_follows(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """One received batch (the loop's own batching, driven directly): declare 62 channels, then
    send undeclared 62-value frames; and a stream that keeps the model's 50 beside it."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    with started(tiny_bundle) as server:
        from motiond.daemon.server import _Batch

        batch = _Batch()
        for i in range(30):
            first = {"channels": list(golf.channels), "rate": 120.0} if i == 0 else {}
            for stream, frames in (
                ("wide", full[i : i + 1]),
                ("narrow", full[i : i + 1, model_cols]),
            ):
                raw = encode_ingest(
                    stream, i, i / 120, frames, **(first if stream == "wide" else {})
                )
                batch = server._accept(raw, time.perf_counter(), batch)
        server._process(batch)
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 0
        assert metric(server, "motiond_frames_received_total") == 60
        assert server.pipeline is not None
        assert server.pipeline.width("wide") == 62
        assert server.pipeline.width("narrow") == 50


def test_a_refused_declaration_is_not_remembered_for_reloads(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """A message that re-declares channels but holds NaN is refused as a whole: what the
    stream declared before is what a reload re-declares."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    with started(tiny_bundle) as server:
        from motiond.daemon.server import _Batch

        first = encode_ingest("s", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)
        server._process(server._accept(first, time.perf_counter(), _Batch()))
        bad = full[1:2].copy()
        bad[0, 3] = np.nan
        renamed = list(reversed(golf.channels))
        second = msgpack.packb(
            {
                "v": 1,
                "stream": "s",
                "seq": 1,
                "t": 1 / 120,
                "frames": np.ascontiguousarray(bad[:, ::-1]).tobytes(),
                "channels": renamed,
                "rate": 100.0,
            }
        )
        other = encode_ingest("t", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)
        batch = server._accept(second, time.perf_counter(), _Batch())
        # With another stream's good message in the same batch, the pipeline runs.
        server._process(server._accept(other, time.perf_counter(), batch))
        assert metric(server, "motiond_messages_rejected_total", reason="non_finite") == 1
        assert server._declared["t"].channels == tuple(golf.channels)
        declared = server._declared["s"]
        assert declared.channels == tuple(golf.channels)
        assert declared.rate == 120.0


def accept_all(server: Server, messages: list[bytes]) -> None:
    """One received batch of ``messages``, as the loop takes them (no socket)."""
    from motiond.daemon.server import _Batch

    batch = _Batch()
    for raw in messages:
        batch = server._accept(raw, time.perf_counter(), batch)
    server._process(batch)


def reload_now(server: Server) -> None:
    """The reload the loop runs in a thread, run here: load, smoke-test, swap."""
    server._reload_work()
    server._finish_reload()


def with_nan(stream: str, seq: int, frames: np.ndarray) -> bytes:
    """An ingest message whose frames hold a NaN (encode_ingest refuses to make one)."""
    bad = frames.copy()
    bad[-1, 3] = np.nan
    return msgpack.packb({"v": 1, "stream": stream, "seq": seq, "t": 0.0, "frames": bad.tobytes()})


def test_frame_counters_count_the_frames_of_accepted_and_refused_messages(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    declare = {"channels": list(golf.channels), "rate": 120.0}
    with started(tiny_bundle, max_frames_per_message=8) as server:
        accept_all(
            server,
            [
                encode_ingest("g", 0, 0.0, full[:5], **declare),
                with_nan("g", 1, full[5:12]),  # 7 frames
                encode_ingest("g", 0, 0.0, full[:4]),  # seq 0 again: 4 frames
                encode_ingest("g", 2, 0.1, full[12:21]),  # 9 frames > 8
                encode_ingest("g", 3, 0.2, full[21:24]),
            ],
        )
        assert metric(server, "motiond_messages_received_total") == 5
        assert metric(server, "motiond_frames_received_total") == 5 + 3
        for reason, frames in (("non_finite", 7), ("out_of_order", 4), ("too_many_frames", 9)):
            assert metric(server, "motiond_messages_rejected_total", reason=reason) == 1
            assert metric(server, "motiond_frames_rejected_total", reason=reason) == frames


def golf_declared(motions: dict[str, Motion]) -> tuple[np.ndarray, bytes]:
    """Golf's frames (all 62 channels), and stream s's first message, which declares them."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    return full, encode_ingest("s", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)


def test_a_refused_first_message_after_a_reload_keeps_the_declaration(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    full, first = golf_declared(motions)
    with started(tiny_bundle) as server:
        accept_all(server, [first])
        reload_now(server)
        # The stream's first message to the new model is refused, then it goes on sending
        # its 62 declared values per frame, as it would after any hiccup.
        accept_all(server, [with_nan("s", 1, full[1:2])])
        accept_all(server, [encode_ingest("s", i, i / 120, full[i : i + 1]) for i in range(2, 6)])
        assert metric(server, "motiond_messages_rejected_total", reason="non_finite") == 1
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 0
        assert server.pipeline is not None
        assert server.pipeline.width("s") == 62
        assert not server._carry  # held again: nothing more to carry


def test_a_declaration_after_a_reload_is_what_the_streams_next_messages_get(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    model_channels = list(load_recogniser(tiny_bundle).channels)
    reordered = model_channels[::-1]  # as many as the model's: no flush splits the batch
    frames = golf.frames[:, [golf.channels.index(c) for c in reordered]].astype(np.float32)
    with started(tiny_bundle) as server:
        first = encode_ingest("s", 0, 0.0, frames[:1], channels=reordered, rate=120.0)
        accept_all(server, [first])
        reload_now(server)
        # One batch: a new rate declared, then a message that declares nothing.
        accept_all(
            server,
            [
                encode_ingest("s", 1, 0.01, frames[1:2], rate=100.0),
                encode_ingest("s", 2, 0.02, frames[2:3]),
            ],
        )
        assert server.pipeline is not None
        held = server.pipeline._streams["s"]
        assert (held.rate, held.next_seq) == (100.0, 3)
        assert server._declared["s"] == type(server._declared["s"])(tuple(reordered), 100.0)
        assert metric(server, "motiond_stream_gaps_total") == 0


def test_a_rejected_copy_does_not_hide_the_accepted_declaration(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    full, first = golf_declared(motions)
    with started(tiny_bundle) as server:
        accept_all(server, [first, first])  # a retransmission: the copy is out_of_order
        assert metric(server, "motiond_messages_rejected_total", reason="out_of_order") == 1
        assert server._declared["s"].channels == tuple(motions["golf"].channels)
        reload_now(server)
        accept_all(server, [encode_ingest("s", 1, 1 / 120, full[1:2])])
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 0
        assert server.pipeline is not None
        assert server.pipeline.width("s") == 62


def test_every_message_of_a_stream_beyond_max_streams_is_too_many_streams(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    with started(tiny_bundle, max_streams=1) as server:
        accept_all(server, [encode_ingest("held", 0, 0.0, full[:1, model_cols])])
        # 62 declared values: once refused, its undeclared 62-value frames fit no width.
        late = [encode_ingest("late", 0, 0.0, full[:1], channels=list(golf.channels))]
        late += [encode_ingest("late", i, i / 120, full[i : i + 1]) for i in range(1, 4)]
        for raw in late:
            accept_all(server, [raw])
        assert metric(server, "motiond_messages_rejected_total", reason="too_many_streams") == 4
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 0
        assert metric(server, "motiond_streams_refused_total") == 4
        assert server.pipeline is not None
        assert server.pipeline.stream_ids() == ["held"]


def test_stop_classifies_what_was_already_received(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    blocks = blocks_of(motions["walk"], "d", 256)  # the first alone completes windows
    config = make_config(tiny_bundle, http_bind="", drain_seconds=5.0)
    server = Server(config, context=context)
    server.start()
    try:
        push = pusher(context, server.ingest_endpoints[0])
        for block in blocks:
            push.send(encode(block))
        wait_for(lambda: bool(server._ingest_poller.poll(10)), what="messages queued")
        server.stop()
        server.run()  # stopped: the loop exits at once, and only the drain receives
        # What was queued when the drain unbound (at least the first message) is
        # classified as a whole, as the socket-free pipeline classifies it.
        n = int(metric(server, "motiond_messages_received_total"))
        assert n >= 1
        want = offline(tiny_bundle, config, blocks[:n])["d"]
        assert len(want) > 0
        assert metric(server, "motiond_windows_classified_total") == len(want)
    finally:
        server._close()


def test_stop_drains_what_the_sub_socket_queued_within_drain_seconds(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    endpoint = f"inproc://producer-{uuid.uuid4().hex}"
    producer = context.socket(zmq.PUB)
    producer.linger = 0
    producer.bind(endpoint)
    config = make_config(tiny_bundle, ingest_bind="", ingest_connect=[endpoint], drain_seconds=1.0)
    server = Server(config, context=context)
    server.start()
    try:
        deadline = time.monotonic() + WAIT
        while metric(server, "motiond_messages_received_total") == 0:  # subscribed
            assert time.monotonic() < deadline, "the SUB socket never received"
            producer.send(PROBE)
            server._pump()
        queued = [encode(b) for b in blocks_of(motions["walk"], "q", 16)[:40]]
        for raw in queued:  # inproc: in the SUB socket's queue once sent
            producer.send(raw)
        stop = threading.Event()

        def keep_sending() -> None:  # a producer that goes on publishing
            for block in itertools.cycle(blocks_of(motions["walk"], "live", 8)):
                if stop.is_set():
                    return
                producer.send(encode(block))
                time.sleep(0.001)

        sender = threading.Thread(target=keep_sending, daemon=True)
        sender.start()
        started_at = time.monotonic()
        server.stop()
        server.run()  # the drain: what was queued, then live input until drain_seconds
        took = time.monotonic() - started_at
        stop.set()
        sender.join(WAIT)
        assert server.pipeline is not None
        assert server.pipeline._streams["q"].next_seq == len(queued)  # every one taken
        assert took < 1.0 + WAIT / 4, took
    finally:
        server._close()
        producer.close()


def test_a_second_stop_skips_the_drain(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    server = Server(make_config(tiny_bundle, http_bind="", drain_seconds=WAIT), context=context)
    server.start()
    try:
        push = pusher(context, server.ingest_endpoints[0])
        for block in blocks_of(motions["walk"], "d", 64):
            push.send(encode(block))
        wait_for(lambda: bool(server._ingest_poller.poll(10)), what="messages queued")
        server.stop()
        server.stop()  # a second signal
        started_at = time.monotonic()
        server.run()
        assert time.monotonic() - started_at < WAIT / 2
        assert metric(server, "motiond_messages_received_total") == 0  # queued, not drained
    finally:
        server._close()


def test_declarations_not_claimed_within_the_ttl_after_a_reload_are_dropped(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    clock = [100.0]
    with started(tiny_bundle, lambda: clock[0], stream_ttl_seconds=5.0) as server:
        for stream in ("back", "gone"):
            declare = {"channels": list(golf.channels), "rate": 120.0}
            accept_all(server, [encode_ingest(stream, 0, 0.0, full[:1], **declare)])
        reload_now(server)
        assert set(server._carry) == {"back", "gone"}
        clock[0] = 104.0
        accept_all(server, [encode_ingest("back", 1, 1 / 120, full[1:2])])
        server._evict(clock[0])
        assert set(server._carry) == {"gone"}  # within the TTL: still carried
        clock[0] = 105.5
        server._evict(clock[0])
        assert server._carry == {}
        assert set(server._declared) == {"back"}
        accept_all(server, [encode_ingest("gone", 1, 1 / 120, full[1:2])])
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 1


def test_the_watchdog_is_fed_while_serving(
    tiny_bundle: Path, monkeypatch: pytest.MonkeyPatch, context: zmq.Context[Any]
) -> None:
    address = f"@motiond-test-{uuid.uuid4().hex}"
    listener = NotifyListener(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # a ping every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    try:
        with serving(make_config(tiny_bundle, http_bind=""), context=context):
            listener.wait("READY=1")
            listener.wait("WATCHDOG=1")
            listener.wait("WATCHDOG=1")
    finally:
        listener.close()


def test_the_running_daemon_evicts_idle_streams(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    with serving(make_config(tiny_bundle, stream_ttl_seconds=0.3), context=context) as server:
        push = pusher(context, server.ingest_endpoints[0])
        for block in blocks_of(motions["walk"], "idle", 8)[:3]:
            push.send(encode(block))
        wait_for(lambda: metric(server, "motiond_stream_evictions_total", reason="ttl") == 1)
        assert server.pipeline is not None
        assert server.pipeline.stream_ids() == []
        assert metric(server, "motiond_active_streams") == 0
        assert "idle" not in server._declared


def test_the_smoke_test_refuses_a_bundle_that_cannot_classify(
    tiny_bundle: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from motiond.daemon.pipeline import PipelineSettings
    from motiond.daemon.server import smoke_test
    from motiond.errors import BundleError
    from motiond.models.recogniser import Recogniser

    model = load_recogniser(tiny_bundle)
    settings = PipelineSettings(shard_count=2, shard_index=1)
    smoke_test(model, settings)  # a good bundle passes, on any shard

    def nan(self: Recogniser, features: Any) -> np.ndarray:
        return np.full((len(features), len(self.spaces), self.n_latent), np.nan)

    monkeypatch.setattr(Recogniser, "project", nan)
    with pytest.raises(BundleError, match="smoke test failed: SpecError: latents contain NaN"):
        smoke_test(model, settings)
    monkeypatch.undo()

    def nothing(self: Pipeline, blocks: Any, now: Any = None) -> Any:
        return [], [], BatchStats()

    monkeypatch.setattr(Pipeline, "process", nothing)
    with pytest.raises(BundleError, match="no prediction"):
        smoke_test(model, settings)


def test_an_exception_in_a_batch_is_counted_and_survived(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    config = make_config(tiny_bundle)
    with serving(config, context=context) as server:
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        push = pusher(context, server.ingest_endpoints[0])
        wait_subscribed(server, push, sub)
        pipeline = server.pipeline
        assert pipeline is not None
        real = pipeline.process
        calls = {"n": 0}

        def flaky(blocks: Any, now: Any = None) -> Any:
            calls["n"] += 1
            if calls["n"] == 1:
                raise RuntimeError("injected failure")
            return real(blocks, now)

        pipeline.process = flaky  # type: ignore[method-assign]
        push.send(encode(blocks_of(motions["walk"], "lost", 200)[0]))
        wait_for(lambda: metric(server, "motiond_internal_errors_total", stage="batch") == 1)
        for block in blocks_of(motions["walk"], "after", 32):
            push.send(encode(block))
        sub.collect(lambda: len(sub.motion) >= 16, what="predictions after the failure")
        assert {p["stream"] for p in sub.motion} == {"after"}


# ------------------------------------------------------------------------ (f) CURVE


def test_curve_admits_allowed_keys_only(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any], tmp_path: Path
) -> None:
    allow = tmp_path / "clients"
    allow.mkdir()
    for name in ("server", "alice", "bob"):
        zmq.auth.create_certificates(tmp_path, name)
    shutil.copy(tmp_path / "alice.key", allow)
    config = make_config(
        tiny_bundle,
        curve_secret_key=str(tmp_path / "server.key_secret"),
        curve_allow_dir=str(allow),
    )
    alice = load_curve_client(tmp_path / "server.key", tmp_path / "alice.key_secret")
    bob = load_curve_client(tmp_path / "server.key", tmp_path / "bob.key_secret")
    assert alice is not None
    assert bob is not None

    def push_for(keys: CurveClient | None, endpoint: str) -> zmq.Socket[Any]:
        sock = context.socket(zmq.PUSH)
        sock.linger = 0
        sock.sndtimeo = int(WAIT * 1000)
        if keys is not None:
            apply_client(sock, keys.server_public, keys.client_public, keys.client_secret)
        sock.connect(endpoint)
        return sock

    with serving(config, context=context) as server:
        endpoint = server.ingest_endpoints[0]
        sub = Subscriber.connect(context, str(server.publish_endpoint), curve=alice)
        bob_sub = Subscriber.connect(context, str(server.publish_endpoint), curve=bob)
        push = push_for(alice, endpoint)
        probes = wait_subscribed(server, push, sub)
        intruder = push_for(bob, endpoint)
        plain = push_for(None, endpoint)
        for block in blocks_of(motions["walk"], "bob", 32):
            # Once a refused handshake closes the pipe, PUSH has no peer and a
            # non-blocking send raises Again: either way nothing reaches the daemon.
            for sock in (intruder, plain):
                with contextlib.suppress(zmq.Again):
                    sock.send(encode(block), zmq.NOBLOCK)
        blocks = blocks_of(motions["walk"], "alice", 32)
        for block in blocks:
            push.send(encode(block))
        want = offline(tiny_bundle, config, blocks)["alice"]
        sub.collect(lambda: len(sub.motion) >= len(want), what="alice's predictions")
        assert_same(sub.motion, want)
        port = int(server.http_port or 0)
        # bob's PUSH and SUB are refused by the authenticator, the plain PUSH by the protocol.
        wait_for(
            lambda: (
                sample(scrape(port), "motiond_curve_handshake_failures_total", kind="auth") >= 2
            ),
            what="two refused handshakes",
        )
        wait_for(
            lambda: (
                sample(scrape(port), "motiond_curve_handshake_failures_total", kind="protocol") >= 1
            ),
            what="a plain-text handshake failure",
        )
        sub.quiet()
        assert {p["stream"] for p in sub.motion} == {"alice"}
        assert not bob_sub.receive(0.1)
        assert bob_sub.motion == bob_sub.statuses == []
        assert metric(server, "motiond_messages_received_total") == probes + len(blocks)

        # Allow bob and reload. libzmq does not retry a refused handshake: bob reconnects.
        shutil.copy(tmp_path / "bob.key", allow)
        server.reload()
        wait_for(lambda: metric(server, "motiond_reloads_total", result="ok") == 1)
        intruder.close(linger=0)
        welcome = push_for(bob, endpoint)
        for block in blocks_of(motions["walk"], "bob", 32):
            welcome.send(encode(block))
        sub.collect(
            lambda: sum(p["stream"] == "bob" for p in sub.motion) >= len(want),
            what="bob's predictions after the reload",
        )
        assert metric(server, "motiond_reloads_total", result="failed") == 0


# ------------------------------------------------------ subprocess: signals, notify


def subprocess_env(notify_socket: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOTIOND_")}
    env.update(NOTIFY_SOCKET=notify_socket, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


class Daemon:
    """``python -m motiond.cli serve`` with JSON logs read from its stderr."""

    def __init__(self, bundle: Path, env: dict[str, str], *extra: str) -> None:
        args = [
            sys.executable,
            "-m",
            "motiond.cli",
            "serve",
            "--model",
            str(bundle),
            "--ingest-bind",
            "tcp://127.0.0.1:*",
            "--publish-bind",
            "tcp://127.0.0.1:*",
            "--http-bind",
            "127.0.0.1:0",
            "--linger-ms",
            "200",
            "--drain-seconds",
            "1",
            "--log-format",
            "json",
            *extra,
        ]
        self.proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True, env=env,
        )  # fmt: skip
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.log: list[dict[str, Any]] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self.wait_log("ready", timeout=30)

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                record = json.loads(line)
            except ValueError:
                record = {"message": line.rstrip()}
            self.log.append(record)
            self.lines.put(record)

    def wait_log(self, event: str, timeout: float = WAIT) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or (self.proc.poll() is not None and self.lines.empty()):
                raise AssertionError(f"no {event!r} log line; log: {self.log[-5:]}")
            try:
                record = self.lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            if record.get("event") == event:
                return record

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(WAIT)


class NotifyListener:
    """The AF_UNIX datagram socket systemd would listen on."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def wait(self, state: str, timeout: float = WAIT) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                message = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append(message)
            if state in message.split("\n"):
                return message
        raise AssertionError(f"no {state} notification; got {self.messages}")

    def close(self) -> None:
        self.sock.close()


@contextmanager
def traffic(paths: list[Path], to: str, ctx: zmq.Context[Any]) -> Iterator[threading.Thread]:
    """Two streams replayed in real time, looping, until the block ends."""
    stop = threading.Event()
    errors: list[BaseException] = []

    def run() -> None:
        try:
            replay(paths, to, streams=2, rate="realtime", frames_per_message=4, loop=True,
                   context=ctx, stop=stop, send_timeout=1.0)  # fmt: skip
        except BaseException as err:  # reported below
            errors.append(err)

    thread = threading.Thread(target=run, name="test-traffic", daemon=True)
    thread.start()
    try:
        yield thread
    finally:
        stop.set()
        thread.join(WAIT)
    assert not errors, errors


def test_sighup_reloads_under_traffic_and_systemd_hears_it(
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    cmu_dir: Path,
    tmp_path: Path,
    context: zmq.Context[Any],
) -> None:
    from motiond.trainer.train import TrainConfig, find_labelled, train_bundle

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    daemon = Daemon(bundle, subprocess_env(str(tmp_path / "notify.sock")))
    try:
        assert listener.wait("READY=1")
        ready = daemon.ready
        first_sha = ready["model"]["sha256"]
        sub = Subscriber.connect(context, ready["publish"])
        paths = [p for p, label in tiny_held_out if label in ("walk", "golf")]
        with traffic(paths, ready["ingest"][0], context):
            sub.collect(lambda: len(sub.motion) >= 4, what="predictions before the reload")

            # Retrain into the same path (another GPDM budget: another sha256), then SIGHUP.
            items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=("walk", "golf", "sit"))
            held = {str(p) for p, _ in tiny_held_out}
            retrained = tmp_path / "retrained"
            train_items = [it for it in items if str(it.path) not in held]
            train_bundle(retrained, train_items, TrainConfig(gpdm_rounds=3, max_frames=150))
            bundle.rename(tmp_path / "old")
            retrained.rename(bundle)
            daemon.signal(signal.SIGHUP)
            reloading = listener.wait("RELOADING=1")
            assert any(line.startswith("MONOTONIC_USEC=") for line in reloading.split("\n"))
            listener.wait("READY=1")
            swapped = daemon.wait_log("model_swapped")
            second_sha = swapped["model"]["sha256"]
            assert second_sha != first_sha
            # Both streams go on under the new model (their declarations carried over).
            sub.collect(
                lambda: (
                    {p["stream"] for p in sub.motion if p["model"]["sha256"] == second_sha}
                    == {"replay-0", "replay-1"}
                ),
                what="predictions of the new model for both streams",
            )
            states = [(s["state"], s.get("reload")) for s in sub.statuses]
            assert ("reloading", None) in states
            assert ("ready", "ok") in states

            # A corrupt bundle: the reload fails, the old model keeps serving.
            target = bundle / "prototypes.npz"
            data = bytearray(target.read_bytes())
            data[len(data) // 2] ^= 0xFF
            target.write_bytes(bytes(data))
            daemon.signal(signal.SIGHUP)
            listener.wait("RELOADING=1")
            listener.wait("READY=1")
            failure = daemon.wait_log("reload_failed")
            assert "prototypes.npz" in failure["message"] or "sha256" in failure["message"]
            sub.collect(
                lambda: (
                    ("ready", "failed") in [(s["state"], s.get("reload")) for s in sub.statuses]
                ),
                what="the failed reload's status",
            )
            n = len(sub.motion)
            sub.collect(lambda: len(sub.motion) >= n + 4, what="predictions after the failure")
            assert {p["model"]["sha256"] for p in sub.motion[n:]} == {second_sha}
            got = scrape(ready["http_port"])
            assert sample(got, "motiond_reloads_total", result="ok") == 1
            assert sample(got, "motiond_reloads_total", result="failed") == 1
            assert sample(got, "motiond_model_info", **swapped["model"]) == 1
            assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
            assert sub.errors == []  # no stream was refused after the swap

            daemon.signal(signal.SIGTERM)
            assert daemon.proc.wait(WAIT) == 0
        listener.wait("STOPPING=1")
        sub.collect(
            lambda: any(s["state"] == "stopping" for s in sub.statuses),
            timeout=2,
            what="status/ stopping",
        )
    finally:
        daemon.close()
        listener.close()


def test_sigterm_drains_and_exits_0_in_bounded_time(
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    context: zmq.Context[Any],
) -> None:
    address = f"@motiond-test-{uuid.uuid4().hex}"  # the abstract namespace
    listener = NotifyListener(address)
    daemon = Daemon(tiny_bundle, subprocess_env(address))
    try:
        listener.wait("READY=1")
        sub = Subscriber.connect(context, daemon.ready["publish"])
        paths = [p for p, label in tiny_held_out if label in ("walk", "golf")]
        with traffic(paths, daemon.ready["ingest"][0], context):
            sub.collect(lambda: len(sub.motion) >= 2, what="predictions")
            started = time.monotonic()
            daemon.signal(signal.SIGTERM)
            code = daemon.proc.wait(WAIT)
            elapsed = time.monotonic() - started
        assert code == 0
        # drain_seconds (1) + linger (0.2) + closing, with room for a loaded machine.
        assert elapsed < 4.0, elapsed
        listener.wait("STOPPING=1")
        sub.collect(
            lambda: any(s["state"] == "stopping" for s in sub.statuses),
            timeout=2,
            what="status/ stopping",
        )
        assert any(r.get("event") == "stopped" for r in daemon.log)
    finally:
        daemon.close()
        listener.close()


def test_a_broken_bundle_stops_the_start_with_status_2(tmp_path: Path) -> None:
    env = subprocess_env("")
    args = [sys.executable, "-m", "motiond.cli", "serve", "--model", str(tmp_path / "none"),
            "--http-bind", "127.0.0.1:0", "--ingest-bind", "tcp://127.0.0.1:*",
            "--publish-bind", "tcp://127.0.0.1:*"]  # fmt: skip
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "motiond serve: error:" in done.stderr
    assert "manifest.json" in done.stderr


def test_the_deployment_example_is_a_valid_configuration() -> None:
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    config = load_config(deploy / "motiond.toml", {}, {})
    assert config.curve
    unit = (deploy / "motiond.service").read_text()
    for line in ("Type=notify", "ExecReload=/bin/kill -HUP $MAINPID", "WatchdogSec="):
        assert line in unit


# ------------------------------------------------------------------ notify, unit


def test_notify_without_systemd_does_nothing() -> None:
    assert notify("READY=1", env={}) is False
    assert notify("READY=1", env={"NOTIFY_SOCKET": "vsock:2:1234"}) is False
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "4000000"}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None


def test_notify_sends_one_datagram(tmp_path: Path) -> None:
    path = str(tmp_path / "n.sock")
    listener = NotifyListener(path)
    try:
        assert notify("RELOADING=1", "MONOTONIC_USEC=5", env={"NOTIFY_SOCKET": path})
        assert listener.wait("RELOADING=1") == "RELOADING=1\nMONOTONIC_USEC=5"
    finally:
        listener.close()
    # Nobody listening any more: reported, not raised.
    assert notify("READY=1", env={"NOTIFY_SOCKET": path}) is False
