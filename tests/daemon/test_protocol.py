"""The wire protocol: round trips, every rejection reason, and decode never crashes."""

from __future__ import annotations

import math
import re
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motiond.daemon import protocol as p
from motiond.daemon.events import ErrorEvent, Prediction
from motiond.errors import FrameError

DOCS_PROTOCOL = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

D = 3
MODEL = {"name": "cmu9", "version": "3", "sha256": "ab" * 32}


def frames(k: int = 2, d: int = D) -> np.ndarray:
    return np.arange(k * d, dtype=np.float32).reshape(k, d) / 7


def good(**change: Any) -> dict[str, Any]:
    msg: dict[str, Any] = {"v": 1, "stream": "s1", "seq": 3, "t": 1.5, "frames": frames().tobytes()}
    for key, value in change.items():
        if value is _DROP:
            del msg[key]
        else:
            msg[key] = value
    return msg


_DROP = object()


def pack(msg: Any) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def decode(raw: bytes, **kw: Any) -> p.FrameBlock:
    kw.setdefault("max_frames", 4)
    return p.decode_ingest(raw, width=lambda stream: D, **kw)


def test_decodes_a_minimal_message() -> None:
    block = decode(pack(good()))
    assert (block.stream, block.seq, block.time) == ("s1", 3, 1.5)
    assert block.channels is None
    assert block.rate is None
    assert block.frames.dtype == np.float32
    assert block.frames.shape == (2, D)
    assert block.n_frames == 2
    assert not block.frames.flags.writeable
    np.testing.assert_array_equal(block.frames, frames())


def test_declared_channels_set_the_width_and_unknown_keys_are_ignored() -> None:
    raw = pack(
        good(
            frames=frames(3, 2).tobytes(),
            channels=["root.tx", "root.ty"],
            rate=120,
            extra={"nested": [1, 2, {"x": None}]},
            frame=b"\x00" * 4,  # not an alias of "frames": just an unknown key
        )
    )
    block = decode(raw)
    assert block.channels == ("root.tx", "root.ty")
    assert block.rate == 120.0
    assert block.frames.shape == (3, 2)


def test_epoch_is_an_integer_or_a_short_string() -> None:
    assert decode(pack(good())).epoch is None
    assert decode(pack(good(epoch=None))).epoch is None  # nil: no epoch
    for epoch in ("9f2c41d07a6be358", "x" * p.MAX_EPOCH, "é", 0, -(2**63), 2**64 - 1):
        assert decode(pack(good(epoch=epoch))).epoch == epoch
    block = decode(pack(good(epoch=7)))
    assert type(block.epoch) is int


def test_a_bad_epoch_says_what_is_wrong_and_names_the_message() -> None:
    for epoch, why in (
        (2.0, "got float"),
        ("x" * 65, "got 65 characters"),
        ("a\tb", "unprintable"),
    ):
        with pytest.raises(p.IngestError) as info:
            decode(pack(good(epoch=epoch)))
        assert (info.value.reason, info.value.stream, info.value.seq) == ("bad_type", "s1", 3)
        assert "'epoch' must be an integer or a string of 1..64 printable characters" in (
            info.value.detail
        )
        assert why in info.value.detail


def test_t_may_be_an_integer_and_frames_are_little_endian() -> None:
    big = frames().astype(">f4").tobytes()
    block = decode(pack(good(t=2, frames=big)))
    assert block.time == 2.0
    assert not np.array_equal(block.frames, frames())  # big-endian bytes are not read as such
    np.testing.assert_array_equal(block.frames, np.frombuffer(big, "<f4").reshape(2, D))


def _long_array() -> bytes:
    return pack(good(channels=["c"] * (p.MAX_CHANNELS + 1)))


REJECTIONS: list[tuple[str, bytes, dict[str, Any]]] = [
    ("undecodable", b"", {}),
    ("undecodable", b"\xc1", {}),
    ("undecodable", pack(good()) + b"\x00", {}),
    ("undecodable", pack([1, 2, 3]), {}),
    ("undecodable", pack("just a string"), {}),
    ("undecodable", pack({1: 2}), {}),
    ("undecodable", pack({"v": 1, "stream": "x" * (p.MAX_STR_BYTES + 1)}), {}),
    ("undecodable", _long_array(), {}),
    ("undecodable", pack({f"k{i}": i for i in range(p.MAX_MAP_KEYS + 1)}), {}),
    ("undecodable", b"\x81\xa1v\xa2\xff\xfe", {}),  # invalid UTF-8 string
    ("undecodable", b"\x81\xa1v\xd4\x01\x00", {}),  # an ext type
    ("undecodable", b"\x91" * 100_000, {}),  # nested too deep
    ("undecodable", b"\xdb\xff\xff\xff\xff", {}),  # claims a 4 GiB string
    ("bad_type", pack(good(v=_DROP)), {}),
    ("bad_type", pack(good(v="1")), {}),
    ("bad_type", pack(good(v=True)), {}),
    ("bad_type", pack(good(stream=_DROP)), {}),
    ("bad_type", pack(good(stream=5)), {}),
    ("bad_type", pack(good(stream="")), {}),
    ("bad_type", pack(good(stream="a/b")), {}),
    ("bad_type", pack(good(stream="x" * 129)), {}),
    ("bad_type", pack(good(stream="a\nb")), {}),
    ("bad_type", pack(good(stream=b"s1")), {}),
    ("bad_type", pack(good(seq=_DROP)), {}),
    ("bad_type", pack(good(seq=-1)), {}),
    ("bad_type", pack(good(seq=1.0)), {}),
    ("bad_type", pack(good(seq=True)), {}),
    ("bad_type", pack(good(t=_DROP)), {}),
    ("bad_type", pack(good(t="now")), {}),
    ("bad_type", pack(good(t=False)), {}),
    ("bad_type", pack(good(frames=_DROP)), {}),
    ("bad_type", pack(good(frames="\x00" * 24)), {}),
    ("bad_type", pack(good(frames=[0.0] * 6)), {}),
    ("bad_type", pack(good(channels="abc")), {}),
    ("bad_type", pack(good(channels=[1, 2, 3])), {}),
    ("bad_type", pack(good(rate="fast")), {}),
    ("bad_type", pack(good(epoch=1.5)), {}),
    ("bad_type", pack(good(epoch=True)), {}),
    ("bad_type", pack(good(epoch="")), {}),
    ("bad_type", pack(good(epoch="x" * (p.MAX_EPOCH + 1))), {}),
    ("bad_type", pack(good(epoch="run\n1")), {}),
    ("bad_type", pack(good(epoch=b"run-1")), {}),
    ("bad_type", pack(good(epoch=["run-1"])), {}),
    ("unsupported_version", pack(good(v=2)), {}),
    ("unsupported_version", pack(good(v=0)), {}),
    ("wrong_size", pack(good(frames=b"")), {}),
    ("wrong_size", pack(good(frames=b"\x00" * 5)), {}),
    ("wrong_size", pack(good(frames=frames(4, 1).tobytes())), {}),  # 16 bytes, D = 3
    ("wrong_size", pack(good(channels=["a", "b", "c", "d"])), {}),  # 24 bytes, D = 4
    ("too_many_frames", pack(good(frames=frames(5).tobytes())), {}),
    ("too_many_frames", pack(good()), {"max_frames": 1}),
    ("non_finite", pack(good(frames=np.array([[0, np.nan, 0]], "<f4").tobytes())), {}),
    ("non_finite", pack(good(frames=np.array([[0, 0, -np.inf]], "<f4").tobytes())), {}),
    ("non_finite", pack(good(t=math.nan)), {}),
    ("non_finite", pack(good(t=math.inf)), {}),
    ("bad_channels", pack(good(channels=[])), {}),
    ("bad_channels", pack(good(channels=["a", "a", "b"])), {}),
    ("bad_channels", pack(good(channels=["a", "", "b"])), {}),
    ("bad_channels", pack(good(channels=["a", "b\x00", "c"])), {}),
    ("bad_rate", pack(good(rate=0)), {}),
    ("bad_rate", pack(good(rate=-120.0)), {}),
    ("bad_rate", pack(good(rate=math.nan)), {}),
    ("bad_rate", pack(good(rate=math.inf)), {}),
    ("oversized", pack(good()), {"max_bytes": 10}),
]


@pytest.mark.parametrize(
    ("reason", "raw", "kw"), REJECTIONS, ids=[f"{r}-{i}" for i, (r, _, _) in enumerate(REJECTIONS)]
)
def test_rejections(reason: str, raw: bytes, kw: dict[str, Any]) -> None:
    with pytest.raises(p.IngestError) as info:
        decode(raw, **kw)
    assert info.value.reason == reason, info.value.detail
    assert isinstance(info.value, FrameError)
    assert info.value.detail
    assert reason in p.DECODE_REASONS


@given(
    widths=st.lists(st.sampled_from([2, 3, 5]), min_size=1, max_size=12),
    bad=st.lists(st.tuples(st.integers(0, 11), st.sampled_from([math.nan, math.inf, -math.inf]))),
)
@settings(max_examples=80, deadline=None)
def test_batch_finiteness_equals_the_per_message_check(
    widths: list[int], bad: list[tuple[int, float]]
) -> None:
    raws, blocks = [], []
    for i, d in enumerate(widths):
        f = frames(k=1 + i % 3, d=d).copy()
        for j, value in bad:
            if j == i:
                f.flat[(j * 7) % f.size] = value
        raws.append((pack(good(seq=i, frames=f.tobytes())), d))
        # With the per-message check off, as serve decodes.
        blocks.append(
            p.decode_ingest(raws[-1][0], width=lambda s, d=d: d, max_frames=4, check_finite=False)
        )
    refused: list[p.IngestError] = []  # what the per-message check refuses
    for raw, d in raws:
        try:
            p.decode_ingest(raw, width=lambda s, d=d: d, max_frames=4)
        except p.IngestError as err:
            refused.append(err)
    assert all(err.reason == "non_finite" for err in refused)
    per_message = [err.seq for err in refused]
    kept, errors = p.reject_non_finite(blocks)
    assert [b.seq for b in kept] == [b.seq for b in blocks if b.seq not in per_message]
    assert [e.seq for e in errors] == per_message
    assert all(e.reason == "non_finite" and e.stream == "s1" for e in errors)
    assert len(per_message) == len({j for j, _ in bad if j < len(widths)})


def test_every_decode_reason_is_exercised() -> None:
    assert {r for r, _, _ in REJECTIONS} == set(p.DECODE_REASONS)


def test_reason_sets() -> None:
    assert len(set(p.REJECT_REASONS)) == len(p.REJECT_REASONS)
    assert set(p.DECODE_REASONS) < set(p.REJECT_REASONS)
    for reason in (
        "out_of_order",
        "too_many_streams",
        "channels_mismatch",
        "rate_unsupported",
        "wrong_shard",
    ):
        assert reason in p.REJECT_REASONS
    with pytest.raises(ValueError, match="unknown rejection reason"):
        p.IngestError("whatever", "x")


def test_rejections_carry_stream_and_seq_when_readable() -> None:
    with pytest.raises(p.IngestError) as info:
        decode(pack(good(frames=b"\x00" * 5)))
    assert (info.value.stream, info.value.seq) == ("s1", 3)
    assert info.value.event() == ErrorEvent("s1", "wrong_size", info.value.detail, 3)
    with pytest.raises(p.IngestError) as info:
        decode(pack(good(stream="a/b")))
    assert (info.value.stream, info.value.seq) == (None, 3)
    with pytest.raises(p.IngestError) as info:
        decode(pack(good(seq=-4, v=7)))
    assert (info.value.reason, info.value.stream, info.value.seq) == (
        "unsupported_version",
        "s1",
        None,
    )
    with pytest.raises(p.IngestError) as info:
        decode(b"\xc1")
    assert (info.value.stream, info.value.seq) == (None, None)


def test_error_details_are_bounded() -> None:
    with pytest.raises(p.IngestError) as info:
        decode(pack(good(t="x" * 1000)))
    assert len(info.value.detail) < 200


stream_ids = st.text(
    st.characters(blacklist_categories=("Cs",)), min_size=1, max_size=p.MAX_STREAM_ID
).filter(p.is_valid_stream)


@st.composite
def blocks(draw: st.DrawFn) -> dict[str, Any]:
    k = draw(st.integers(1, 8))
    d = draw(st.integers(1, 12))
    values = draw(
        st.lists(
            st.floats(width=32, allow_nan=False, allow_infinity=False),
            min_size=k * d,
            max_size=k * d,
        )
    )
    channels = draw(
        st.none() | st.lists(st.text(min_size=1, max_size=8), min_size=d, max_size=d, unique=True)
    )
    if channels is not None and not all(c.isprintable() for c in channels):
        channels = [f"c{i}" for i in range(d)]
    return {
        "stream": draw(stream_ids),
        "seq": draw(st.integers(0, 2**64 - 1)),
        "t": draw(st.floats(allow_nan=False, allow_infinity=False)),
        "frames": np.array(values, dtype=np.float32).reshape(k, d),
        "channels": channels,
        "rate": draw(st.none() | st.floats(1e-3, 1e4)),
        "epoch": draw(
            st.none()
            | st.integers(-(2**63), 2**64 - 1)
            | st.text(min_size=1, max_size=p.MAX_EPOCH).filter(str.isprintable)
        ),
    }


@settings(max_examples=150, deadline=None)
@given(blocks())
def test_round_trip(spec: dict[str, Any]) -> None:
    raw = p.encode_ingest(**spec)
    k, d = spec["frames"].shape
    block = p.decode_ingest(raw, width=lambda stream: d, max_frames=k)
    assert block.stream == spec["stream"]
    assert block.seq == spec["seq"]
    assert block.time == spec["t"]
    np.testing.assert_array_equal(block.frames, spec["frames"])
    assert block.channels == (None if spec["channels"] is None else tuple(spec["channels"]))
    assert block.rate == spec["rate"]
    assert block.epoch == spec["epoch"]


def test_encode_refuses_what_decode_would_reject() -> None:
    cases = [
        ("bad_type", {"stream": "a/b"}),
        ("bad_type", {"seq": -1}),
        ("wrong_size", {"frames": np.zeros((0, 3))}),
        ("wrong_size", {"frames": np.zeros(3)}),
        ("non_finite", {"frames": np.array([[np.nan]])}),
        ("non_finite", {"t": math.inf}),
        ("bad_channels", {"channels": ["a", "b"]}),
        ("bad_channels", {"channels": ["a", "a", "b"]}),
        ("bad_channels", {"channels": ["a", "b", "c\n"]}),
        ("bad_rate", {"rate": 0.0}),
        ("bad_type", {"epoch": ""}),
        ("bad_type", {"epoch": "x" * (p.MAX_EPOCH + 1)}),
        ("bad_type", {"epoch": 2**64}),
        ("bad_type", {"epoch": 1.0}),
        ("bad_type", {"epoch": True}),
    ]
    for reason, change in cases:
        args: dict[str, Any] = {"stream": "s", "seq": 0, "t": 0.0, "frames": frames(), **change}
        with pytest.raises(p.IngestError) as info:
            p.encode_ingest(**args)
        assert info.value.reason == reason, change


# Anything msgpack can carry, to build maps that get past the decoder.
msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
field_values = {
    "v": st.sampled_from([1, 1, 2, "1", None]) | msgpack_values,
    "stream": stream_ids | msgpack_values,
    "seq": st.integers(-2, 2**64 - 1) | msgpack_values,
    "t": st.floats() | msgpack_values,
    "frames": st.binary(max_size=64) | msgpack_values,
    "channels": st.lists(st.sampled_from(["a", "b", "c", ""]), max_size=4) | msgpack_values,
    "rate": st.floats() | msgpack_values,
    "epoch": st.text(max_size=70) | msgpack_values,
}
messages = st.fixed_dictionaries({}, optional=field_values)


def _only_frame_errors(raw: bytes) -> None:
    # Anything but an IngestError (a FrameError) propagates and fails the test.
    try:
        p.decode_ingest(raw, width=lambda stream: 2, max_frames=4, max_bytes=4096)
    except p.IngestError as err:
        reason = err.reason
    else:
        return
    assert reason in p.DECODE_REASONS


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_arbitrary_bytes_only_raise_frame_errors(raw: bytes) -> None:
    _only_frame_errors(raw)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages)
def test_arbitrary_maps_only_raise_frame_errors(msg: dict[str, Any]) -> None:
    _only_frame_errors(pack(msg))


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_corrupted_messages_only_raise_frame_errors(data: st.DataObject) -> None:
    raw = bytearray(pack(good(frames=frames(2, 2).tobytes(), channels=["a", "b"], rate=50.0)))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    _only_frame_errors(bytes(raw[:cut]))


def test_shard_of_matches_the_documented_vectors() -> None:
    # The table in docs/protocol.md is what producers in other languages check against.
    text = DOCS_PROTOCOL.read_text()
    rows = re.findall(r"^\| `([^`]+)` \| (\d+) \| (\d) \| (\d) \|$", text, re.MULTILINE)
    assert len(rows) >= 4
    for stream, crc, of2, of3 in rows:
        assert zlib.crc32(stream.encode()) == int(crc)
        assert (p.shard_of(stream, 2), p.shard_of(stream, 3)) == (int(of2), int(of3))


@given(st.text(min_size=1, max_size=40), st.integers(1, 64))
def test_shard_of_is_in_range_and_one_shard_takes_all(stream: str, n: int) -> None:
    assert 0 <= p.shard_of(stream, n) < n
    assert p.shard_of(stream, 1) == 0


def test_shard_of_spreads_streams() -> None:
    counts = np.bincount([p.shard_of(f"cam-{i}", 4) for i in range(4000)], minlength=4)
    assert counts.min() > 900, counts  # 1000 expected per shard
    with pytest.raises(ValueError, match="shards must be >= 1"):
        p.shard_of("x", 0)


@given(stream_ids, stream_ids)
def test_topics_are_prefix_safe(a: str, b: str) -> None:
    if a == b:
        return
    for topic in (p.motion_topic, p.error_topic):
        assert not topic(b).startswith(topic(a))
    assert not p.error_topic(a).startswith(p.error_topic(None))
    assert not p.motion_topic(a).startswith(p.STATUS_TOPIC)


def test_topics() -> None:
    assert p.motion_topic("s1") == b"motion/s1/"
    assert p.error_topic("s1") == b"error/s1/"
    assert p.error_topic(None) == b"error//"
    assert p.error_topic("bad/id") == b"error//"
    assert p.STATUS_TOPIC == b"status/"
    with pytest.raises(p.IngestError):
        p.motion_topic("a/b")


def prediction(stream: str = "s1", seq: int = 0) -> Prediction:
    return Prediction(
        stream=stream,
        seq=seq,
        time_start=1.0,
        time_end=2.0,
        label="walk",
        raw_label="walk",
        distance=np.float32(0.25),  # type: ignore[arg-type]  # numpy scalars must encode too
        margin=0.5,
        top=(("walk", 0.25), ("run", 0.75)),
        invariants=(1.0, 2.0, 3.0, 4.0),
        frames=np.int64(120),  # type: ignore[arg-type]
    )


def test_prediction_round_trip() -> None:
    parts = p.encode_prediction(prediction(), session="abc", model=MODEL)
    assert parts[0] == b"motion/s1/"
    kind, payload = p.decode_published(parts)
    assert kind == "motion"
    assert payload == {
        "v": 1,
        "stream": "s1",
        "seq": 0,
        "session": "abc",
        "t_start": 1.0,
        "t_end": 2.0,
        "label": "walk",
        "raw_label": "walk",
        "distance": 0.25,
        "margin": 0.5,
        "top": [["walk", 0.25], ["run", 0.75]],
        "invariants": [1.0, 2.0, 3.0, 4.0],
        "frames": 120,
        "model": MODEL,
    }


def test_error_round_trip() -> None:
    parts = p.encode_error(ErrorEvent("s1", "out_of_order", "seq 3 after 5", 3), session="abc")
    assert parts[0] == b"error/s1/"
    assert p.decode_published(parts) == (
        "error",
        {
            "v": 1,
            "stream": "s1",
            "reason": "out_of_order",
            "detail": "seq 3 after 5",
            "seq": 3,
            "session": "abc",
        },
    )
    parts = p.encode_error(ErrorEvent(None, "undecodable", "not msgpack"), session="abc")
    assert parts[0] == b"error//"
    kind, payload = p.decode_published(parts)
    assert (kind, payload["stream"], payload["seq"]) == ("error", None, None)


def test_status_round_trip() -> None:
    parts = p.encode_status("ready", session="abc", model=MODEL, extra={"streams": 4})
    assert p.decode_published(parts) == (
        "status",
        {"v": 1, "state": "ready", "session": "abc", "model": MODEL, "streams": 4},
    )
    _, payload = p.decode_published(p.encode_status("starting", session="a", model=None))
    assert payload["model"] is None
    with pytest.raises(ValueError, match="state"):
        p.encode_status("sleeping", session="a", model=MODEL)
    with pytest.raises(ValueError, match="replace standard keys"):
        p.encode_status("ready", session="a", model=MODEL, extra={"session": "b"})
    with pytest.raises(ValueError, match="lacks"):
        p.encode_status("ready", session="a", model={"name": "x"})


_ERROR_S1 = p.encode_error(ErrorEvent("s1", "bad_type", "x", 3), session="a")[1]


@pytest.mark.parametrize(
    ("parts", "reason"),
    [
        ([b"motion/s1/"], "undecodable"),
        ([b"motion/s1/", b"\xc1"], "undecodable"),
        (
            [b"motion/s2/", p.encode_prediction(prediction(), session="a", model=MODEL)[1]],
            "bad_type",
        ),
        (
            [b"motion/s1", p.encode_prediction(prediction(), session="a", model=MODEL)[1]],
            "bad_type",
        ),
        (
            [b"other/s1/", p.encode_prediction(prediction(), session="a", model=MODEL)[1]],
            "bad_type",
        ),
        ([b"motion/s1/", pack({"v": 2, "stream": "s1"})], "unsupported_version"),
        ([b"status/", pack([1])], "undecodable"),
        ([b"error/s2/", _ERROR_S1], "bad_type"),
        ([b"error//", _ERROR_S1], "bad_type"),
    ],
)
def test_decode_published_rejects_mismatches(parts: list[bytes], reason: str) -> None:
    with pytest.raises(p.IngestError) as err:
        p.decode_published(parts)
    assert err.value.reason == reason
    assert p.decode_published([b"error/s1/", _ERROR_S1])[1]["stream"] == "s1"


def test_session_ids_differ() -> None:
    assert p.new_session_id() != p.new_session_id()
