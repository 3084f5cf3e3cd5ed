"""Reliability on real sockets: a mixed flood accounted for exactly, a stalled subscriber, CURVE.

A :class:`Server` runs in this process (its loop in a thread) on
``tcp://127.0.0.1:*``; producers and subscribers are real ZeroMQ sockets.
The ``motiond serve`` process under faults (kill -9, SIGTERM, vanished
producers, churn, soak) is ``tests/system/test_faults.py``; the figures of
longer runs are ``bench/bench_reliability.py``.
"""

from __future__ import annotations

import itertools
import random
import shutil
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
import zmq.auth
from daemon_helpers import (
    WAIT,
    Subscriber,
    assert_same,
    blocks_of,
    encode,
    make_config,
    metric,
    offline,
    pusher,
    serving,
    wait_for,
    wait_subscribed,
)

from motiond.daemon.protocol import REJECT_REASONS, FrameBlock
from motiond.daemon.security import CurveClient, apply_client, load_curve_client
from motiond.models.motion import Motion

pytestmark = pytest.mark.data

# ------------------------------------------------------------ a mixed flood, exactly


def _raw(**fields: Any) -> bytes:
    msg: dict[str, Any] = {"v": 1, "seq": 0, "t": 0.0}
    msg.update(fields)
    packed: bytes = msgpack.packb(msg, use_bin_type=True)
    return packed


# Each maker: (producer index, its good stream, i) -> (message parts, reason, frames counted).
Bad = Callable[[int, str, int], tuple[list[bytes], str, int]]


def _bad_makers(width: int, model_width: int, max_frames: int) -> dict[str, Bad]:
    """``width``: the good streams' declared channel count; ``model_width``: the model's."""

    def frames(k: int, d: int = width, value: float = 0.0) -> bytes:
        return np.full((k, d), value, "<f4").tobytes()

    huge = 10**9  # above any seq of the good streams: checked past the sequence rule
    return {
        "undecodable": lambda p, s, i: ([b"\xc1 not msgpack"], "undecodable", 0),
        "undecodable-parts": lambda p, s, i: ([b"motion/", _raw(stream=s)], "undecodable", 0),
        "bad_type": lambda p, s, i: ([_raw(stream=s, seq="7", frames=frames(1))], "bad_type", 0),
        "unsupported_version": lambda p, s, i: (
            [_raw(v=2, stream=s, frames=frames(1))],
            "unsupported_version",
            0,
        ),
        "wrong_size": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(1, width + 1))],
            "wrong_size",
            0,
        ),
        "too_many_frames": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(max_frames + 1))],
            "too_many_frames",
            max_frames + 1,
        ),
        "non_finite": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(3, value=np.nan))],
            "non_finite",
            3,
        ),
        "bad_channels": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(1, 2), channels=["a", "a"])],
            "bad_channels",
            0,
        ),
        "bad_rate": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(1), rate=-1.0)],
            "bad_rate",
            0,
        ),
        "channels_mismatch": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(2, 3), channels=["x0", "x1", "x2"])],
            "channels_mismatch",
            2,
        ),
        "rate_unsupported": lambda p, s, i: (
            [_raw(stream=s, seq=huge, frames=frames(2), rate=5.0)],
            "rate_unsupported",
            2,
        ),
        "too_many_streams": lambda p, s, i: (
            [_raw(stream=f"intruder-{p}-{i}", frames=frames(4, model_width))],
            "too_many_streams",
            4,
        ),
    }


def test_a_mixed_flood_is_accounted_for_exactly(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    """Four producers flood at once: good streams and every kind of bad message, in random
    order. Messages sent = taken + rejected by reason, exactly; frames too; every good
    stream is classified as alone, its predictions numbered without a gap."""
    producers, per_producer, bad_per_kind, k = 4, 2, 15, 4
    config = make_config(
        tiny_bundle,
        max_streams=producers * per_producer,
        max_frames_per_message=64,
        status_interval_seconds=0,
    )
    labels = sorted(motions)
    good: dict[str, list[FrameBlock]] = {}
    for p in range(producers):
        for j in range(per_producer):
            motion = motions[labels[(p * per_producer + j) % len(labels)]]
            good[f"good-{p}-{j}"] = blocks_of(motion, f"good-{p}-{j}", k, frames=slice(0, 720))
    rng = random.Random(14)
    with serving(config, context=context) as server:
        widths = {len(m.channels) for m in motions.values()}
        assert len(widths) == 1
        makers = _bad_makers(widths.pop(), len(server.model.channels), 64)
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        wait_subscribed(server, pusher(context, server.ingest_endpoints[0]), sub)
        base = {
            r: metric(server, "motiond_messages_rejected_total", reason=r) for r in REJECT_REASONS
        }
        received0 = metric(server, "motiond_messages_received_total")

        schedules: list[list[list[bytes]]] = []
        expected: Counter[str] = Counter()
        expected_frames: Counter[str] = Counter()
        duplicates = 0
        for p in range(producers):
            mine = [f"good-{p}-{j}" for j in range(per_producer)]
            # The producer's streams interleaved, each in its order.
            rest = [
                [encode(b)]
                for blocks in itertools.zip_longest(*(good[s][1:] for s in mine))
                for b in blocks
                if b is not None
            ]
            bad: list[list[bytes]] = []
            for make in makers.values():
                for i in range(bad_per_kind):
                    parts, reason, counted = make(p, rng.choice(mine), i)
                    bad.append(parts)
                    expected[reason] += 1
                    expected_frames[reason] += counted
            # The bad ones at random places among the good ones, whose order is kept.
            merged = rest + bad
            rng.shuffle(merged)
            schedule = _keep_stream_order(merged, rest)
            good_ids = {id(m) for m in rest}
            # Duplicates: a good message again, right after it (same socket, so in order).
            with_dups: list[list[bytes]] = []
            for parts in schedule:
                with_dups.append(parts)
                if id(parts) in good_ids and rng.random() < 0.05:
                    with_dups.append(parts)
                    duplicates += 1
            schedules.append(with_dups)
        expected["out_of_order"] += duplicates
        # (A duplicate's frames count: it decodes, and the pipeline refuses it.)
        expected_frames["out_of_order"] += duplicates * k

        socks = [pusher(context, server.ingest_endpoints[0]) for _ in range(producers)]
        # Every good stream opens first, so that the intruders find max_streams held.
        for p, sock in enumerate(socks):
            for j in range(per_producer):
                sock.send(encode(good[f"good-{p}-{j}"][0]))
        wait_for(lambda: server.pipeline.n_streams == len(good), what="the good streams open")
        barrier = threading.Barrier(producers)
        errors: list[BaseException] = []

        def flood(sock: zmq.Socket[Any], schedule: list[list[bytes]]) -> None:
            try:
                barrier.wait(WAIT)
                for parts in schedule:
                    sock.send_multipart(parts)
            except BaseException as err:  # reported below
                errors.append(err)

        threads = [
            threading.Thread(target=flood, args=(sock, sched), daemon=True)
            for sock, sched in zip(socks, schedules, strict=True)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(WAIT)
        assert not errors, errors
        sent = len(good) + sum(len(s) for s in schedules)
        wait_for(
            lambda: metric(server, "motiond_messages_received_total") - received0 == sent,
            what=f"{sent} messages received",
        )
        want = offline(tiny_bundle, config, [b for blocks in good.values() for b in blocks])
        n = sum(len(v) for v in want.values())
        total_bad = sum(expected.values())
        sub.collect(
            lambda: len(sub.motion) >= n and len(sub.errors) >= total_bad,
            what=f"{n} predictions and {total_bad} errors",
        )
        sub.quiet()

        rejected = {
            r: metric(server, "motiond_messages_rejected_total", reason=r) - base[r]
            for r in REJECT_REASONS
        }
        taken = sum(len(v) for v in good.values())
        assert metric(server, "motiond_messages_received_total") - received0 == sent
        assert sent == taken + sum(rejected.values())
        assert {r: c for r, c in rejected.items() if c} == dict(expected)
        for reason in REJECT_REASONS:
            assert (
                metric(server, "motiond_frames_rejected_total", reason=reason)
                == (expected_frames[reason])
            ), reason
        good_frames = sum(b.n_frames for v in good.values() for b in v)
        assert metric(server, "motiond_frames_received_total") == good_frames
        assert metric(server, "motiond_streams_refused_total") == expected["too_many_streams"]
        assert metric(server, "motiond_internal_errors_total", stage="message") == 0
        assert metric(server, "motiond_internal_errors_total", stage="batch") == 0
        assert metric(server, "motiond_stream_gaps_total") == 0
        assert Counter(e["reason"] for _, e in sub.errors) == expected
        got = sub.by_stream()
        assert sorted(got) == sorted(good)
        for stream, preds in got.items():
            assert [p["seq"] for p in preds] == list(range(len(preds)))
            assert_same(preds, want[stream])
    print(f"\nflood: {sent} messages ({taken} good, {sent - taken} rejected), {good_frames} frames")


def _keep_stream_order(shuffled: list[list[bytes]], good: list[list[bytes]]) -> list[list[bytes]]:
    """``shuffled`` with its good messages put back in their original order, in the same slots."""
    good_ids = {id(m) for m in good}
    slots = iter(good)
    return [next(slots) if id(m) in good_ids else m for m in shuffled]


# ---------------------------------------------------------- a subscriber that stops reading


def _flood_and_time(
    context: zmq.Context[Any],
    endpoint: str,
    blocks: list[FrameBlock],
    server: Any,
) -> float:
    before = metric(server, "motiond_messages_received_total")
    push = pusher(context, endpoint)
    raws = [encode(b) for b in blocks]
    started = time.perf_counter()
    for raw in raws:
        push.send(raw)
    wait_for(
        lambda: metric(server, "motiond_messages_received_total") - before == len(raws),
        what="the flood received",
    )
    took = time.perf_counter() - started
    push.close()
    return took


def test_a_subscriber_that_stops_reading_slows_neither_ingest_nor_other_subscribers(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    """One window per preprocessed frame (hop 1) makes megabytes of predictions, more than
    the stalled subscriber's socket buffers and ``sndhwm``: PUB drops its messages instead
    of blocking, the ingest takes as long as without it, and a reading subscriber gets all."""
    config = make_config(
        tiny_bundle, hop_seconds=0.025, sndhwm=5000, status_interval_seconds=0, http_bind=""
    )
    # 12 s of each trial (looped where it is shorter): 441 windows a stream at hop 1.
    long = [
        Motion(np.tile(m.frames, (-(-1440 // len(m.frames)), 1))[:1440], m.channels, m.frame_rate)
        for m in motions.values()
    ]

    def run(round_: int) -> list[FrameBlock]:
        return [b for i in range(32) for b in blocks_of(long[i % 3], f"r{round_}-{i}", 16)]

    with serving(config, context=context) as server:
        push = pusher(context, server.ingest_endpoints[0])
        reader = Subscriber.connect(context, str(server.publish_endpoint))
        wait_subscribed(server, push, reader)
        stop = threading.Event()

        def read() -> None:
            while not stop.is_set():
                reader.receive(0.05)

        thread = threading.Thread(target=read, daemon=True)
        thread.start()
        try:
            # Round 0: no stalled subscriber.
            baseline = _flood_and_time(context, server.ingest_endpoints[0], run(0), server)
            wait_for(
                lambda: (
                    len(reader.motion) >= metric(server, "motiond_published_total", kind="motion")
                ),
                what="round 0's predictions read",
            )
            # Round 1: a subscriber that reads one message, then never again.
            stalled = context.socket(zmq.SUB)
            stalled.linger = 0
            stalled.rcvhwm = 10
            stalled.setsockopt(zmq.RCVBUF, 4096)
            stalled.subscribe(b"")
            stalled.connect(str(server.publish_endpoint))
            deadline = time.monotonic() + WAIT
            while not stalled.poll(20):
                assert time.monotonic() < deadline, "the stalled subscriber never subscribed"
                push.send(b"\xc1 probe")
            stalled.recv_multipart()
            published0 = metric(server, "motiond_published_total", kind="motion")
            read0 = len(reader.motion)
            with_stalled = _flood_and_time(context, server.ingest_endpoints[0], run(1), server)
            published = metric(server, "motiond_published_total", kind="motion") - published0
            wait_for(
                lambda: len(reader.motion) - read0 >= published,
                what="round 1's predictions read by the reading subscriber",
            )
            time.sleep(0.2)
            held = 0
            while stalled.poll(0):
                stalled.recv_multipart()
                held += 1
        finally:
            stop.set()
            thread.join(WAIT)
    round1 = [p for p in reader.motion if p["stream"].startswith("r1-")]
    assert len(round1) == published > 12000  # megabytes of predictions, above sndhwm
    by_stream: dict[str, list[int]] = {}
    for p in round1:
        by_stream.setdefault(p["stream"], []).append(p["seq"])
    assert all(seqs == list(range(len(seqs))) for seqs in by_stream.values())  # no drop
    # The stalled one got what its buffers and sndhwm held, far from everything.
    assert held < published / 2, (held, published)
    # Same work both rounds; a generous bound for a shared machine.
    assert with_stalled < 2 * baseline + 1.0, (baseline, with_stalled)
    print(
        f"\nslow subscriber: ingest {baseline:.2f} s without, {with_stalled:.2f} s with a "
        f"stalled subscriber; {published} predictions, the reader got all, the stalled one {held}"
    )


# ------------------------------------------------------------------------------ CURVE


def test_curve_an_unauthorised_client_gets_nothing_and_keys_rotate_on_reload(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any], tmp_path: Path
) -> None:
    """Without an allowed key a client can neither send frames nor receive predictions
    (plain-text, unknown-key and wrong-server-key clients alike). Rotating a client's key
    (the new one added, the old one removed, SIGHUP) admits the new key and refuses new
    connections with the old one; a connection made before stays."""
    allow = tmp_path / "clients"
    allow.mkdir()
    for name in ("server", "alice", "alice2", "eve", "other-server"):
        zmq.auth.create_certificates(tmp_path, name)
    shutil.copy(tmp_path / "alice.key", allow)
    config = make_config(
        tiny_bundle,
        curve_secret_key=str(tmp_path / "server.key_secret"),
        curve_allow_dir=str(allow),
        status_interval_seconds=0.2,
    )

    def keys(client: str, server: str = "server") -> CurveClient:
        curve = load_curve_client(tmp_path / f"{server}.key", tmp_path / f"{client}.key_secret")
        assert curve is not None
        return curve

    def push_for(curve: CurveClient | None, endpoint: str) -> zmq.Socket[Any]:
        sock = context.socket(zmq.PUSH)
        sock.linger = 0
        if curve is not None:
            apply_client(sock, curve.server_public, curve.client_public, curve.client_secret)
        sock.connect(endpoint)
        return sock

    def send_stream(sock: zmq.Socket[Any], stream: str) -> int:
        sent = 0
        for block in blocks_of(motions["walk"], stream, 32, frames=slice(0, 480)):
            try:
                sock.send(encode(block), zmq.NOBLOCK)
                sent += 1
            except zmq.Again:  # a refused pipe: PUSH has no peer to queue for
                pass
        return sent

    with serving(config, context=context) as server:
        ingest, publish = server.ingest_endpoints[0], str(server.publish_endpoint)
        alice = Subscriber.connect(context, publish, curve=keys("alice"))
        alice_push = push_for(keys("alice"), ingest)
        probes = wait_subscribed(server, alice_push, alice)
        outsiders = {
            "plain": None,
            "eve": keys("eve"),
            "wrong server key": keys("alice", server="other-server"),
        }
        subs = {
            name: Subscriber.connect(context, publish, curve=c) for name, c in outsiders.items()
        }
        pushes = {name: push_for(c, ingest) for name, c in outsiders.items()}
        for name, sock in pushes.items():
            send_stream(sock, f"outsider-{name.replace(' ', '-')}")
        send_stream(alice_push, "alice")
        alice.collect(
            lambda: sum(p["stream"] == "alice" for p in alice.motion) >= 9,
            what="alice's predictions",
        )
        # Heartbeats go out every 0.2 s: two more reach alice, none the outsiders.
        alice.collect(lambda: len(alice.statuses) >= 2, what="heartbeats for alice")
        # Nothing of the outsiders reached the pipeline, nothing of the daemon reached them.
        assert {p["stream"] for p in alice.motion} == {"alice"}
        assert server.pipeline.stream_ids() == ["alice"]
        for name, sub in subs.items():
            assert not sub.receive(0.05), name
            assert sub.motion == sub.statuses == sub.errors == [], name
        wait_for(
            lambda: (
                metric(server, "motiond_curve_handshake_failures_total", kind="auth") >= 2
                and metric(server, "motiond_curve_handshake_failures_total", kind="protocol") >= 4
            ),
            what="the refused handshakes counted",
        )
        received = metric(server, "motiond_messages_received_total")
        assert received == probes + 15  # alice's 480 frames in 32-frame messages

        # Rotate alice's key: the new one in, the old one out, reload.
        shutil.copy(tmp_path / "alice2.key", allow)
        (allow / "alice.key").unlink()
        server.reload()
        wait_for(lambda: metric(server, "motiond_reloads_total", result="ok") == 1)
        rotated = Subscriber.connect(context, publish, curve=keys("alice2"))
        rotated_push = push_for(keys("alice2"), ingest)
        wait_subscribed(server, rotated_push, rotated)
        send_stream(rotated_push, "alice2")
        rotated.collect(
            lambda: sum(p["stream"] == "alice2" for p in rotated.motion) >= 9,
            what="predictions for the rotated key",
        )
        auth_failures = metric(server, "motiond_curve_handshake_failures_total", kind="auth")
        old_sub = Subscriber.connect(context, publish, curve=keys("alice"))
        old_push = push_for(keys("alice"), ingest)
        send_stream(old_push, "alice-old-key")
        wait_for(
            lambda: (
                metric(server, "motiond_curve_handshake_failures_total", kind="auth")
                >= auth_failures + 2
            ),
            what="the old key refused",
        )
        time.sleep(0.3)
        assert "alice-old-key" not in server.pipeline.stream_ids()
        assert not old_sub.receive(0.05)
        assert old_sub.motion == old_sub.statuses == []
        # ZAP checks a key at the handshake only: a connection made before the rotation
        # stays until it closes (docs/security.md: restart the daemon to cut it off).
        alice.forget()
        alice.collect(lambda: len(alice.statuses) >= 1, what="the old connection's heartbeat")
        send_stream(alice_push, "alice-connected-before")
        wait_for(
            lambda: "alice-connected-before" in server.pipeline.stream_ids(),
            what="the old connection's frames",
        )
