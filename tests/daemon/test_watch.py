"""`motiond watch`: prints predictions, filters streams, reports sequence gaps."""

from __future__ import annotations

import io
import json
import threading
from typing import Any

import pytest
import zmq

from motiond.cli import main
from motiond.daemon.events import ErrorEvent, Prediction
from motiond.daemon.protocol import encode_error, encode_prediction, encode_status
from motiond.daemon.watch import WatchStats, watch
from motiond.errors import ConfigError

MODEL = {"name": "cmu9", "version": "3", "sha256": "ab" * 32}
WAIT_MS = 3000


def prediction(
    stream: str, seq: int, label: str = "walk", since: float | None = None
) -> list[bytes]:
    pred = Prediction(
        stream=stream,
        seq=seq,
        time_start=seq * 0.25,
        time_end=seq * 0.25 + 1.0,
        label=label,
        raw_label="run" if label == "unknown" else label,
        distance=0.125,
        margin=0.5,
        top=((label, 0.125),),
        invariants=(1.0, 2.0, 3.0, 4.0),
        frames=40 + seq * 10,
        since=since,
    )
    return encode_prediction(pred, session="s-1", model=MODEL)


@pytest.fixture
def xpub(bind) -> tuple[zmq.Socket[Any], str]:
    # XPUB shows the subscriptions, so the test publishes only once watch listens.
    return bind(zmq.XPUB)


def start_watch(address: str | list[str], **kwargs: Any) -> tuple[threading.Thread, dict[str, Any]]:
    out, err = io.StringIO(), io.StringIO()
    result: dict[str, Any] = {"out": out, "err": err}
    kwargs.setdefault("timeout", 5.0)

    def target() -> None:
        result["stats"] = watch(address, out=out, err=err, **kwargs)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, result


def wait_for_subscriptions(sock: zmq.Socket[Any], n: int) -> list[bytes]:
    topics = []
    for _ in range(n):
        assert sock.poll(WAIT_MS), f"only {topics} subscribed"
        message = sock.recv()
        assert message[0] == 1
        topics.append(message[1:])
    return sorted(topics)


def finish(thread: threading.Thread, result: dict[str, Any]) -> tuple[WatchStats, str, str]:
    thread.join(6)
    assert not thread.is_alive()
    return result["stats"], result["out"].getvalue(), result["err"].getvalue()


def test_prints_predictions_and_reports_gaps(xpub) -> None:
    sock, address = xpub
    thread, result = start_watch(address, count=5, errors=True)
    assert wait_for_subscriptions(sock, 3) == [b"error/", b"motion/", b"status/"]
    sock.send_multipart(encode_status("ready", session="s-1", model=MODEL))
    for parts in (
        prediction("s1", 0),
        prediction("s1", 1),
        prediction("s2", 0),
        encode_error(ErrorEvent("s2", "out_of_order", "seq 4 after 9", 4), session="s-1"),
        prediction("s1", 4, label="unknown"),  # seq 2 and 3 were dropped
        prediction("s2", 1),
    ):
        sock.send_multipart(parts)
    stats, out, err = finish(thread, result)
    lines = out.splitlines()
    assert lines[0] == "s1 seq=0 [0.000, 1.000] walk distance=0.1250 margin=0.5000"
    assert lines[3] == "s2 error seq=4 out_of_order: seq 4 after 9"
    assert lines[4] == "s1 seq=4 [1.000, 2.000] unknown distance=0.1250 margin=0.5000 (nearest run)"
    assert len(lines) == 6
    assert "gap in stream s1: seq 4 after 1 (2 missed)" in err
    assert "daemon s-1 ready (model cmu9 3)" in err
    assert (stats.predictions, stats.errors, stats.statuses) == (5, 1, 1)
    assert (stats.gaps, stats.missed, stats.gaps_by_stream) == (1, 2, {"s1": 2})
    assert stats.streams == {"s1", "s2"}
    assert not stats.timed_out
    assert "5 predictions from 2 streams, 1 errors, 1 gap (2 missed)" in stats.summary()


def test_one_stream_json_and_restarts(xpub) -> None:
    sock, address = xpub
    thread, result = start_watch(address, stream="s1", json_lines=True, count=3)
    assert wait_for_subscriptions(sock, 2) == [b"motion/s1/", b"status/"]
    sock.send_multipart(prediction("s10", 0))  # not s1: the topic ends with '/'
    sock.send_multipart(prediction("s1", 5))
    sock.send_multipart(prediction("s1", 0))  # the daemon forgot s1 and saw it again
    sock.send_multipart([b"motion/s1/", b"\xc1"])
    restarted = prediction("s1", 0)
    sock.send_multipart(restarted)
    stats, out, err = finish(thread, result)
    objects = [json.loads(line) for line in out.splitlines()]
    assert [(o["kind"], o["stream"], o["seq"]) for o in objects] == [("motion", "s1", 5)] + [
        ("motion", "s1", 0)
    ] * 2
    assert objects[0]["model"] == MODEL
    assert "started over at seq 0 (after 5)" in err
    assert "skipped a message" in err
    assert stats.undecodable == 1
    assert stats.gaps == 0


def test_watches_several_daemons(bind, xpub) -> None:
    first, a = xpub
    second, b = bind(zmq.XPUB)
    thread, result = start_watch([a, b], count=4)
    for sock in (first, second):
        assert wait_for_subscriptions(sock, 2) == [b"motion/", b"status/"]
    first.send_multipart(prediction("s1", 0))
    second.send_multipart(prediction("s2", 0))
    first.send_multipart(prediction("s1", 1))
    second.send_multipart(prediction("s2", 1))
    stats, out, _ = finish(thread, result)
    second.close()
    assert sorted(line.split()[0] for line in out.splitlines()) == ["s1", "s1", "s2", "s2"]
    assert (stats.predictions, stats.gaps, stats.streams) == (4, 0, {"s1", "s2"})
    with pytest.raises(ConfigError, match="at least one endpoint"):
        watch([], timeout=0.1)


def test_timeout(xpub) -> None:
    _, address = xpub
    stats = watch(address, timeout=0.2, count=1, out=io.StringIO(), err=io.StringIO())
    assert stats.timed_out
    assert stats.predictions == 0
    stats = watch(address, timeout=0.1, out=io.StringIO(), err=io.StringIO())
    assert not stats.timed_out  # no --count: the timeout is the plan


def test_cli_exit_status(xpub, capsys) -> None:
    _, address = xpub
    assert main(["watch", "--from", address, "--timeout", "0.1", "--count", "2"]) == 1
    assert "watch: 0 predictions" in capsys.readouterr().err
    assert main(["watch", "--from", address, "--timeout", "0.1"]) == 0


@pytest.mark.parametrize("json_lines", [False, True])
def test_a_malformed_v1_prediction_is_skipped(xpub, json_lines: bool) -> None:
    import msgpack

    sock, address = xpub
    thread, result = start_watch(address, count=1, json_lines=json_lines)
    wait_for_subscriptions(sock, 2)
    good = msgpack.unpackb(prediction("s1", 0)[1])
    lacking = {k: v for k, v in good.items() if k != "distance"}
    binary = {**good, "label": b"walk", "distance": b"\x00"}
    for payload in (lacking, binary):
        sock.send_multipart([b"motion/s1/", msgpack.packb(payload, use_bin_type=True)])
    sock.send_multipart(prediction("s1", 1))
    stats, out, err = finish(thread, result)
    assert stats.undecodable == 2
    assert stats.predictions == 1
    assert len(out.splitlines()) == 1
    assert "seq" in out
    assert err.count("skipped a message") == stats.undecodable


@pytest.mark.parametrize("json_lines", [False, True])
def test_heartbeats_print_in_text_only_when_they_tell_something_new(xpub, json_lines: bool) -> None:
    sock, address = xpub
    thread, result = start_watch(address, count=1, json_lines=json_lines)
    wait_for_subscriptions(sock, 2)

    def beat(state: str, session: str = "s-1") -> list[bytes]:
        extra = {"heartbeat": True, "uptime_seconds": 1.5}
        return encode_status(state, session=session, model=MODEL, extra=extra)

    for parts in (
        beat("ready"),  # a late watch: the first state heard of s-1
        beat("ready"),
        beat("ready"),
        beat("reloading"),  # the reloading change itself was missed
        beat("reloading"),
        encode_status("ready", session="s-1", model=MODEL, extra={"reload": "ok"}),
        beat("ready"),
        beat("ready", session="s-2"),  # another daemon run
        prediction("s1", 0),
    ):
        sock.send_multipart(parts)
    stats, out, err = finish(thread, result)
    assert stats.statuses == 8
    if json_lines:
        statuses = [json.loads(line) for line in out.splitlines()][:-1]
        assert [(s["kind"], s["state"], s.get("heartbeat")) for s in statuses] == [
            ("status", "ready", True),
            ("status", "ready", True),
            ("status", "ready", True),
            ("status", "reloading", True),
            ("status", "reloading", True),
            ("status", "ready", None),
            ("status", "ready", True),
            ("status", "ready", True),
        ]
        assert statuses[0]["uptime_seconds"] == 1.5
    else:
        assert [line for line in err.splitlines() if "daemon" in line] == [
            "watch: daemon s-1 ready (model cmu9 3)",
            "watch: daemon s-1 reloading (model cmu9 3)",
            "watch: daemon s-1 ready (model cmu9 3)",
            "watch: daemon s-2 ready (model cmu9 3)",
        ]


def test_lines_show_the_labels_onset_and_how_long_the_one_before_held(xpub) -> None:
    sock, address = xpub
    thread, result = start_watch(address, count=3)
    wait_for_subscriptions(sock, 2)
    # seq 0 at t_end 1.0, seq 4 at 2.0, seq 8 at 3.0 (t_end = 0.25 seq + 1).
    for parts in (
        prediction("cam", 0, "walk", since=1.0),
        prediction("cam", 4, "walk", since=1.0),
        prediction("cam", 8, "sit", since=3.0),
    ):
        sock.send_multipart(parts)
    stats, out, _ = finish(thread, result)
    assert stats.predictions == 3
    lines = out.splitlines()
    assert "walk since=1.000 (0.00 s)" in lines[0]
    assert "walk since=1.000 (1.00 s)" in lines[1]
    assert "after" not in lines[0] + lines[1]
    assert "sit since=3.000 (0.00 s)" in lines[2]
    assert lines[2].endswith("after walk for 2.00 s")
    # A daemon that sends no since: no onset on the line.
    from motiond.daemon.watch import format_prediction

    assert "since" not in format_prediction(
        {
            "stream": "a",
            "seq": 0,
            "t_start": 0.0,
            "t_end": 1.0,
            "label": "walk",
            "distance": 0.1,
            "margin": 0.2,
        }
    )
