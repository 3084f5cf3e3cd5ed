"""`motiond serve` on real sockets: ingest -> publish, bad input, metrics, drain, CURVE.

Each test runs a :class:`Server` in this process (its loop in a thread, or driven
by the test) on ``tcp://127.0.0.1:*`` endpoints. How messages become batches
without sockets is ``test_intake.py``; the ``motiond serve`` process, its
signals and systemd are ``tests/system/test_serve.py``.
"""

from __future__ import annotations

import contextlib
import itertools
import shutil
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
import zmq.auth
from daemon_helpers import (
    PROBE,
    WAIT,
    Subscriber,
    assert_same,
    blocks_of,
    encode,
    http_get,
    make_config,
    metric,
    offline,
    pusher,
    replay_as_fast_as_taken,
    sample,
    scrape,
    serving,
    wait_for,
    wait_subscribed,
)

from motiond.daemon.events import Prediction
from motiond.daemon.pipeline import BatchStats
from motiond.daemon.protocol import FrameBlock, encode_ingest, shard_of
from motiond.daemon.security import CurveClient, apply_client, load_curve_client
from motiond.daemon.server import Server
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.recogniser import load_recogniser

pytestmark = pytest.mark.data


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


def test_publish_mode_change_sends_each_label_change_with_its_onset(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    config = make_config(tiny_bundle, publish_mode="change", smoothing_windows=1)
    ctx = zmq.Context()
    try:
        with serving(config) as server:
            sub = Subscriber.connect(ctx, str(server.publish_endpoint))
            push = pusher(ctx, server.ingest_endpoints[0])
            wait_subscribed(server, push, sub)
            paths = [p for p, _ in tiny_held_out]
            _, blocks = replay_as_fast_as_taken(paths, server.ingest_endpoints[0], 3, 4, ctx)
            every = offline(tiny_bundle, replace(config, publish_mode="every"), blocks)
            # A stream's label starts as unknown: its opening unknown is no change.
            runs = {
                s: [w for i, w in enumerate(v) if w.label != (v[i - 1].label if i else "unknown")]
                for s, v in every.items()
            }
            runs = {s: v for s, v in runs.items() if v}
            n = sum(len(v) for v in runs.values())
            sub.collect(lambda: len(sub.motion) >= n, what=f"{n} label changes")
            got = sub.by_stream()
            assert sorted(got) == sorted(runs)
            for stream, preds in got.items():
                # Only the changes, numbered 0, 1, ...; each is its own label's onset.
                assert [p["label"] for p in preds] == [w.label for w in runs[stream]]
                assert [p["seq"] for p in preds] == list(range(len(preds)))
                assert [p["since"] for p in preds] == [p["t_end"] for p in preds]
                assert [p["frames"] for p in preds] == [w.frames for w in runs[stream]]
    finally:
        ctx.destroy(linger=0)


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


def test_a_second_replay_of_the_same_streams_is_taken(
    tiny_bundle: Path, tiny_held_out: list[tuple[Path, str]]
) -> None:
    """`motiond replay FILE --streams 2`, twice, against one daemon: the second run's
    streams come back with seq 0 (and a new epoch); the daemon starts them over instead of
    refusing every message as out_of_order, and classifies both runs."""
    path = tiny_held_out[0][0]
    config = make_config(tiny_bundle)
    ctx = zmq.Context()
    try:
        with serving(config) as server:
            sub = Subscriber.connect(ctx, str(server.publish_endpoint))
            probes = wait_subscribed(server, pusher(ctx, server.ingest_endpoints[0]), sub)
            runs = [replay_as_fast_as_taken([path], server.ingest_endpoints[0], 2, 4, ctx)]
            # A restarted producer's old connection is gone. Two live PUSH sockets would be
            # fair-queued into one another, and an epoch that comes back begins its run again.
            first = probes + runs[0][0].messages
            wait_for(
                lambda: metric(server, "motiond_messages_received_total") == first,
                what="the first replay received",
            )
            runs.append(replay_as_fast_as_taken([path], server.ingest_endpoints[0], 2, 4, ctx))
            sent = sum(stats.messages for stats, _ in runs)
            wait_for(
                lambda: metric(server, "motiond_messages_received_total") == probes + sent,
                what="both replays received",
            )
            # What one pipeline gives for the first run, then the second as a new run.
            second = [replace(b, epoch="second") for b in runs[1][1]]
            expected = offline(tiny_bundle, config, runs[0][1], second)
            n = sum(len(v) for v in expected.values())
            sub.collect(lambda: len(sub.motion) >= n, what=f"{n} predictions")
            sub.quiet()
            got = sub.by_stream()
            assert sorted(got) == ["replay-0", "replay-1"]
            for stream, preds in got.items():
                half = len(expected[stream]) // 2
                assert half > 3
                assert [p["seq"] for p in preds] == list(range(2 * half))
                assert_same(preds[:half], expected[stream][:half])
                assert_same(preds[half:], expected[stream][half:])
                # The second run's windows started over, on its own producer clock.
                assert preds[half]["frames"] == preds[0]["frames"]
                assert preds[half]["t_start"] > preds[0]["t_start"]
            assert sub.errors == []
            assert metric(server, "motiond_messages_rejected_total", reason="out_of_order") == 0
            assert metric(server, "motiond_stream_restarts_total", reason="epoch") == 2
            assert metric(server, "motiond_stream_restarts_total", reason="declared_seq0") == 0
            assert metric(server, "motiond_stream_gaps_total") == 0
            assert metric(server, "motiond_frames_received_total") == sum(
                stats.frames for stats, _ in runs
            )
    finally:
        ctx.destroy(linger=0)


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


def with_nan(stream: str, seq: int, frames: np.ndarray) -> bytes:
    """An ingest message whose frames hold a NaN (encode_ingest refuses to make one)."""
    bad = frames.copy()
    bad[-1, 3] = np.nan
    return msgpack.packb({"v": 1, "stream": stream, "seq": seq, "t": 0.0, "frames": bad.tobytes()})


def test_frame_counters_count_the_frames_of_accepted_and_refused_messages(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    declare = {"channels": list(golf.channels), "rate": 120.0}
    config = make_config(tiny_bundle, http_bind="", max_frames_per_message=8)
    with serving(config, context=context) as server:
        push = pusher(context, server.ingest_endpoints[0])
        for raw in [
            encode_ingest("g", 0, 0.0, full[:5], **declare),
            with_nan("g", 1, full[5:12]),  # 7 frames
            encode_ingest("g", 0, 0.0, full[:4]),  # seq 0 again: 4 frames
            encode_ingest("g", 2, 0.1, full[12:21]),  # 9 frames > 8
            encode_ingest("g", 3, 0.2, full[21:24]),
        ]:
            push.send(raw)
        # Counted last for each batch: once all five are, so is everything else.
        wait_for(lambda: metric(server, "motiond_messages_received_total") >= 5)
        assert metric(server, "motiond_messages_received_total") == 5
        assert metric(server, "motiond_frames_received_total") == 5 + 3
        for reason, frames in (("non_finite", 7), ("out_of_order", 4), ("too_many_frames", 9)):
            assert metric(server, "motiond_messages_rejected_total", reason=reason) == 1
            assert metric(server, "motiond_frames_rejected_total", reason=reason) == frames


def test_every_message_of_a_stream_beyond_max_streams_is_too_many_streams(
    tiny_bundle: Path, motions: dict[str, Motion], context: zmq.Context[Any]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    config = make_config(tiny_bundle, http_bind="", max_streams=1)
    with serving(config, context=context) as server:
        push = pusher(context, server.ingest_endpoints[0])

        def accept(raw: bytes) -> None:  # one message per batch: sent once the last is counted
            n = metric(server, "motiond_messages_received_total")
            push.send(raw)
            wait_for(lambda: metric(server, "motiond_messages_received_total") == n + 1)

        accept(encode_ingest("held", 0, 0.0, full[:1, model_cols]))
        # 62 declared values: once refused, its undeclared 62-value frames fit no width.
        late = [encode_ingest("late", 0, 0.0, full[:1], channels=list(golf.channels))]
        late += [encode_ingest("late", i, i / 120, full[i : i + 1]) for i in range(1, 4)]
        for raw in late:
            accept(raw)
        assert metric(server, "motiond_messages_rejected_total", reason="too_many_streams") == 4
        assert metric(server, "motiond_messages_rejected_total", reason="wrong_size") == 0
        assert metric(server, "motiond_streams_refused_total") == 4
        assert server.pipeline is not None
        assert server.pipeline.stream_ids() == ["held"]


# ------------------------------------------------------------- (d) drain, survive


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
        assert "idle" not in server.intake.declared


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


# ------------------------------------------------------------- status heartbeats


def test_a_late_subscriber_learns_the_state_from_a_heartbeat(
    tiny_bundle: Path, context: zmq.Context[Any]
) -> None:
    config = make_config(tiny_bundle, http_bind="", status_interval_seconds=0.2)
    with serving(config, context=context) as server:
        # Connected only after start() published ready: that message is gone for it.
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        sub.collect(lambda: bool(sub.statuses), timeout=WAIT, what="a status heartbeat")
        beat = sub.statuses[0]
        assert beat["heartbeat"] is True
        assert beat["state"] == "ready"
        assert beat["session"] == server.session
        assert beat["model"] == server.model.info()
        assert 0 < beat["uptime_seconds"] < WAIT + 5
        # Periodic: more follow, uptime grows, and each counts as a published status.
        sub.collect(lambda: len(sub.statuses) >= 3, timeout=WAIT, what="more heartbeats")
        uptimes = [s["uptime_seconds"] for s in sub.statuses[:3]]
        assert uptimes == sorted(uptimes)
        assert uptimes[2] - uptimes[0] >= 0.3  # two intervals of 0.2 s, less the poll
        # starting + ready + at least the three received; the loop counts a message
        # just after sending it, so the count may trail what the subscriber has.
        wait_for(
            lambda: metric(server, "motiond_published_total", kind="status") >= 5,
            what="the published statuses counted",
        )
    assert all(s["heartbeat"] for s in sub.statuses if s["state"] != "stopping")
    sub.sock.close()


def test_heartbeats_say_reloading_while_a_reload_runs(
    tiny_bundle: Path, context: zmq.Context[Any]
) -> None:
    config = make_config(tiny_bundle, http_bind="", status_interval_seconds=0.05)
    with serving(config, context=context) as server:
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        sub.collect(lambda: bool(sub.statuses), what="a first heartbeat")
        release = threading.Event()
        real = server._reload_work

        def slow_reload() -> None:
            release.wait(WAIT)
            real()

        server._reload_work = slow_reload  # type: ignore[method-assign]
        server.reload()
        try:
            sub.collect(
                lambda: any(s["state"] == "reloading" and s.get("heartbeat") for s in sub.statuses),
                what="a heartbeat during the reload",
            )
        finally:
            release.set()
        sub.collect(
            lambda: any(s.get("reload") == "ok" for s in sub.statuses), what="the reload's ready"
        )
        n = len(sub.statuses)
        sub.collect(lambda: len(sub.statuses) > n, what="a heartbeat after the reload")
        assert sub.statuses[-1]["state"] == "ready"
        assert sub.statuses[-1]["heartbeat"] is True
    sub.sock.close()


def test_status_interval_zero_sends_no_heartbeat(
    tiny_bundle: Path, context: zmq.Context[Any]
) -> None:
    config = make_config(tiny_bundle, http_bind="", status_interval_seconds=0)
    with serving(config, context=context) as server:
        sub = Subscriber.connect(context, str(server.publish_endpoint))
        push = pusher(context, server.ingest_endpoints[0])
        wait_subscribed(server, push, sub)  # the subscription works, and is emptied
        deadline = time.monotonic() + 1.0  # five intervals of the test above
        while time.monotonic() < deadline:
            sub.receive(0.1)
        assert sub.statuses == []
        assert metric(server, "motiond_published_total", kind="status") == 2  # starting, ready
        push.close()
    sub.sock.close()


def test_no_heartbeat_after_stopping(tiny_bundle: Path, context: zmq.Context[Any]) -> None:
    config = make_config(tiny_bundle, http_bind="", status_interval_seconds=0.05)
    server = Server(config, context=context)
    server.start()
    sub = Subscriber.connect(context, str(server.publish_endpoint))
    thread = threading.Thread(target=server.run, name="test-server", daemon=True)
    try:
        thread.start()
        sub.collect(lambda: len(sub.statuses) >= 2, what="heartbeats")
        server.stop()
        thread.join(WAIT)
        assert not thread.is_alive()
        sub.quiet()
        states = [s["state"] for s in sub.statuses]
        assert "stopping" in states
        assert states[states.index("stopping") + 1 :] == []
    finally:
        server.stop()
        thread.join(WAIT)
        sub.sock.close()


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
