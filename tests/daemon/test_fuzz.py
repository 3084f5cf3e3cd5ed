"""Fuzzing what parses untrusted bytes, end to end: the daemon's ingest path and the bundle loader.

The decoder alone is fuzzed in ``test_protocol.py``. Here hypothesis drives

- the whole ingest path of a started :class:`Server` (receive, decode, intake,
  pipeline, publish) with hostile but mostly decodable messages: odd rates,
  channel lists, epochs, sequence numbers, extreme values, junk bytes and
  multi-part messages; every message is accounted for, nothing is an
  internal error, and a good stream sent alongside is classified exactly as
  alone;
- the bundle loader and the daemon's build (``build_pipeline``: load, settings,
  smoke test) with mutated ``manifest.json``, ``preprocess.json``,
  ``prototypes.npz`` and ``projection.onnx``: each either builds a pipeline or
  raises a :class:`~motiond.errors.MotiondError`, nothing else.

Longer runs of the same targets, with atheris, are ``bench/fuzz.py``.
"""

from __future__ import annotations

import io
import itertools
import json
import math
import struct
import tempfile
import uuid
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from daemon_helpers import Subscriber, blocks_of, encode, make_config, metric, offline
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motiond.daemon.build import build_pipeline
from motiond.daemon.pipeline import Pipeline
from motiond.daemon.protocol import REJECT_REASONS, FrameBlock, decode_published
from motiond.daemon.server import Server
from motiond.errors import MotiondError
from motiond.models.bundle import MANIFEST, read_bundle, sha256_bytes
from motiond.models.motion import Motion

pytestmark = pytest.mark.data

# ------------------------------------------------------------------ the ingest path

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=24),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=8,
)
rates = st.sampled_from(
    [10.0, 1000.0, 9.999, 1000.001, 120.0, 119.88, 33.333, 7.77, 999.999, 1e-300, 1e300, 60]
) | st.floats(1.0, 2000.0)
epochs = st.none() | st.integers(-(2**63), 2**64 - 1) | st.text(min_size=1, max_size=8)
extreme = st.sampled_from([0.0, -0.0, 1e-45, 3.4e38, -3.4e38, 1e20, -1e20, math.nan, math.inf])


@dataclass
class Ingest:
    server: Server
    push: zmq.Socket[Any]
    sub: Subscriber
    channels: tuple[str, ...]  # the model's
    motion: Motion  # a held-out trial: real frames (its own 62 channels)
    canary: list[dict[str, Any]]  # what the canary stream gives alone (seq, label, frames)
    canary_blocks: list[FrameBlock]
    counter: Iterator[int]


@pytest.fixture(scope="module")
def ingest(tiny_bundle: Path, motions: dict[str, Motion]) -> Iterator[Ingest]:
    """A started server on inproc endpoints whose loop the test drives (``_pump``)."""
    ctx = zmq.Context()
    name = uuid.uuid4().hex
    config = make_config(
        tiny_bundle,
        ingest_bind=f"inproc://fuzz-in-{name}",
        publish_bind=f"inproc://fuzz-out-{name}",
        http_bind="",
        max_frames_per_message=64,
        max_message_bytes=65536,
        status_interval_seconds=0,
    )
    server = Server(config, context=ctx)
    server.start()
    try:
        sub = Subscriber.connect(ctx, f"inproc://fuzz-out-{name}")
        push = ctx.socket(zmq.PUSH)
        push.linger = 0
        push.sndtimeo = 1000
        push.connect(f"inproc://fuzz-in-{name}")
        walk = motions["walk"]
        blocks = blocks_of(walk, "canary", 64, frames=slice(0, 256))
        alone = offline(tiny_bundle, config, blocks)["canary"]
        assert len(alone) >= 3
        canary = [{"seq": p.seq, "label": p.label, "frames": p.frames} for p in alone]
        yield Ingest(
            server,
            push,
            sub,
            server.model.channels,
            walk,
            canary,
            blocks,
            itertools.count(),
        )
    finally:
        server._close()
        ctx.destroy(linger=0)


@st.composite
def hostile(draw: st.DrawFn, model_channels: tuple[str, ...], motion: Motion) -> list[bytes]:
    """One message, mostly decodable, often refused by the pipeline; sometimes junk."""
    kind = draw(st.integers(0, 9))
    if kind == 0:
        return [draw(st.binary(max_size=300))]
    if kind == 1:
        return [b"motion/", draw(st.binary(max_size=40))]  # two ZeroMQ frames
    own = motion.channels
    channels = draw(
        st.sampled_from(
            [
                None,
                None,
                list(model_channels),
                list(reversed(model_channels)),
                list(own),
                list(own[:-1]),
                [*own, "extra.rx"],
                [*model_channels[:-1], model_channels[0]],
                ["a", "b"],
            ]
        )
    )
    d = len(channels) if channels is not None else draw(st.sampled_from([len(model_channels), 3]))
    k = draw(st.integers(1, 8))
    start = draw(st.integers(0, len(motion.frames) - 64))
    values = np.zeros((k, d), np.float32)
    m = min(d, motion.frames.shape[1])
    values[:, :m] = motion.frames[start : start + k, :m]
    for _ in range(draw(st.integers(0, 2))):
        values[draw(st.integers(0, k - 1)), draw(st.integers(0, d - 1))] = draw(extreme)
    msg: dict[str, Any] = {
        "v": draw(st.sampled_from([1, 1, 1, 1, 2])),
        "stream": draw(st.sampled_from(["h0", "h1", "h2", "h/3", ""]) | st.text(max_size=4)),
        "seq": draw(st.integers(0, 6) | st.sampled_from([2**63, 2**64 - 1])),
        "t": draw(st.floats(-1e9, 1e9) | st.sampled_from([0, 1e300, -1e300, math.nan])),
        "frames": values.astype("<f4").tobytes()[: draw(st.sampled_from([None, None, None, 7]))],
    }
    if channels is not None:
        msg["channels"] = channels
    if draw(st.booleans()):
        msg["rate"] = draw(rates)
    epoch = draw(epochs)
    if epoch is not None:
        msg["epoch"] = epoch
    if kind == 2:
        msg[draw(st.sampled_from(["v", "stream", "seq", "t", "frames", "epoch", "x"]))] = draw(
            msgpack_values
        )
    return [msgpack.packb(msg, use_bin_type=True)]


def _pump_all(ing: Ingest, sent: int, before: float) -> None:
    server = ing.server
    for _ in range(1000):
        if metric(server, "motiond_messages_received_total") - before >= sent:
            return
        if server._ingest_poller.poll(10):
            server._pump()
    raise AssertionError("the server did not receive what was sent")


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_hostile_input_is_accounted_for_and_touches_no_other_stream(
    ingest: Ingest, data: st.DataObject
) -> None:
    server, sub = ingest.server, ingest.sub
    messages = data.draw(
        st.lists(hostile(ingest.channels, ingest.motion), min_size=1, max_size=30),
        label="hostile",
    )
    canary = f"canary-{next(ingest.counter)}"
    good = [encode(replace(b, stream=canary)) for b in ingest.canary_blocks]
    # The canary's messages at random places among the hostile ones, in their order.
    at = sorted(data.draw(st.lists(st.integers(0, len(messages)), min_size=3, max_size=3)))
    schedule: list[list[bytes]] = []
    for i, parts in enumerate(messages):
        schedule += [[good[j]] for j in range(len(at)) if at[j] == i]
        schedule.append(parts)
    schedule += [[good[j]] for j in range(len(at)) if at[j] == len(messages)]
    schedule += [[raw] for raw in good[len(at) :]]

    names = ("motiond_messages_received_total", "motiond_frames_received_total")
    before = {n: metric(server, n) for n in names}
    rejected_before = {
        r: metric(server, "motiond_messages_rejected_total", reason=r) for r in REJECT_REASONS
    }
    errors_before = metric(server, "motiond_published_total", kind="error")
    for parts in schedule:
        ingest.push.send_multipart(parts)
    _pump_all(ingest, len(schedule), before["motiond_messages_received_total"])

    assert metric(server, "motiond_internal_errors_total", stage="message") == 0
    assert metric(server, "motiond_internal_errors_total", stage="batch") == 0
    rejected = sum(
        metric(server, "motiond_messages_rejected_total", reason=r) - rejected_before[r]
        for r in REJECT_REASONS
    )
    received = metric(server, "motiond_messages_received_total") - before[names[0]]
    assert received == len(schedule)
    # Every canary message is taken, so at least its frames count as received.
    assert rejected <= received - len(good)
    frames = metric(server, "motiond_frames_received_total") - before[names[1]]
    assert frames >= 256
    # Each rejection is reported on error/.
    assert metric(server, "motiond_published_total", kind="error") - errors_before == rejected

    got: list[dict[str, Any]] = []
    while sub.sock.poll(0):
        kind, payload = decode_published(sub.sock.recv_multipart())
        if kind == "motion" and payload["stream"] == canary:
            got.append({k: payload[k] for k in ("seq", "label", "frames")})
    assert got == ingest.canary
    server.pipeline.close(canary)


# ------------------------------------------------------------------ the bundle loader

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=8,
)


@dataclass(frozen=True)
class Original:
    manifest: dict[str, Any] = field(repr=False)
    files: dict[str, bytes] = field(repr=False)
    root: Path = field(repr=False)


@pytest.fixture(scope="module")
def original(tiny_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> Original:
    bundle = read_bundle(tiny_bundle)
    files = {name: bundle.read_bytes(name) for name in bundle.files}
    return Original(json.loads(json.dumps(bundle.manifest)), files, tmp_path_factory.mktemp("fz"))


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path into a JSON document (lists by index), the root's included."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value[:4]):
            out += _paths(v, (*prefix, i))
    return out


def _replace(doc: Any, path: tuple[Any, ...], value: Any, drop: bool) -> Any:
    if not path:
        return value
    doc = json.loads(json.dumps(doc))
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if drop and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


@st.composite
def json_mutation(draw: st.DrawFn, doc: Any) -> Any:
    """``doc`` with one value (or the root) replaced or dropped."""
    path = draw(st.sampled_from(_paths(doc)))
    return _replace(doc, path, draw(json_values), draw(st.booleans()))


@st.composite
def byte_mutation(draw: st.DrawFn, data: bytes) -> bytes:
    """``data`` with a few bytes set, a range deleted or inserted, or cut short."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.integers(0, 3))
        pos = draw(st.integers(0, max(len(out) - 1, 0)))
        if op == 0 and out:
            out[pos] = draw(st.integers(0, 255))
        elif op == 1:
            del out[pos : pos + draw(st.integers(1, 64))]
        elif op == 2:
            out[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        else:
            del out[pos:]
    return bytes(out)


def _write_and_build(
    original: Original, manifest: Any, files: dict[str, bytes], *, rehash: bool
) -> Pipeline:
    """Write a bundle (with the files' true sha256 when ``rehash``), build a pipeline from it."""
    if rehash and isinstance(manifest, dict):
        manifest = dict(manifest)
        manifest["files"] = {
            n: {"sha256": sha256_bytes(d), "bytes": len(d)} for n, d in files.items()
        }
    with tempfile.TemporaryDirectory(dir=original.root) as tmp:
        root = Path(tmp)
        for name, data in files.items():
            (root / name).write_bytes(data)
        text = manifest if isinstance(manifest, bytes) else json.dumps(manifest).encode()
        (root / MANIFEST).write_bytes(text)
        return build_pipeline(make_config(root))


def _build(original: Original, manifest: Any, files: dict[str, bytes], *, rehash: bool) -> None:
    """Passes when the bundle builds or raises a MotiondError; anything else fails the test."""
    try:
        pipeline = _write_and_build(original, manifest, files, rehash=rehash)
    except MotiondError:
        return
    assert isinstance(pipeline, Pipeline)


FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@FUZZ
@given(data=st.data())
def test_a_mutated_manifest_is_refused_with_a_bundle_error(
    original: Original, data: st.DataObject
) -> None:
    manifest = data.draw(json_mutation(original.manifest))
    _build(original, manifest, original.files, rehash=data.draw(st.booleans()))


@FUZZ
@given(data=st.data())
def test_manifest_bytes_that_are_not_json_are_refused(
    original: Original, data: st.DataObject
) -> None:
    text = json.dumps(original.manifest).encode()
    raw = data.draw(byte_mutation(text) | st.sampled_from([b"[" * 100000, b"\xff\xfe", b""]))
    _build(original, raw, original.files, rehash=False)


@FUZZ
@given(data=st.data())
def test_a_mutated_preprocess_json_is_refused_with_a_bundle_error(
    original: Original, data: st.DataObject
) -> None:
    doc = json.loads(original.files["preprocess.json"])
    text = json.dumps(data.draw(json_mutation(doc))).encode()
    if data.draw(st.booleans()):
        text = data.draw(byte_mutation(text))
    _build(original, original.manifest, {**original.files, "preprocess.json": text}, rehash=True)


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


odd_arrays = st.sampled_from(
    [
        np.zeros(0),
        np.zeros((2, 3)),
        np.full(3, np.nan),
        np.array(["a", "b"]),
        np.array([1, 2], dtype=np.int8),
        np.zeros((1, 1, 1)),
        np.array(3.0),
        np.array([True]),
        np.array([-1, 5]),
    ]
)


@FUZZ
@given(data=st.data())
def test_mutated_prototypes_are_refused_with_a_bundle_error(
    original: Original, data: st.DataObject
) -> None:
    raw = original.files["prototypes.npz"]
    if data.draw(st.booleans()):
        with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
        key = data.draw(st.sampled_from(sorted(arrays)))
        if data.draw(st.booleans()):
            del arrays[key]
        else:
            arrays[key] = data.draw(odd_arrays)
        new = _npz(arrays)
    else:
        new = data.draw(byte_mutation(raw) | st.sampled_from([b"", b"PK\x03\x04", b"\x93NUMPY"]))
    _build(original, original.manifest, {**original.files, "prototypes.npz": new}, rehash=True)


@FUZZ
@given(data=st.data())
def test_a_mutated_projection_graph_is_refused_with_a_bundle_error(
    original: Original, data: st.DataObject
) -> None:
    import onnx

    raw = original.files["projection.onnx"]
    if data.draw(st.booleans()):
        graph = onnx.load_from_string(raw)
        props = graph.metadata_props
        prop = props[data.draw(st.integers(0, len(props) - 1))]
        if data.draw(st.booleans()):
            prop.value = json.dumps(data.draw(json_values))
        else:
            props.remove(prop)
        new = graph.SerializeToString()
    else:
        new = data.draw(byte_mutation(raw))
    _build(original, original.manifest, {**original.files, "projection.onnx": new}, rehash=True)


def _npz_of_npy(header: bytes, payload: bytes = b"\0" * 24) -> bytes:
    """An .npz archive of one .npy member with a hand-made (version 1.0) header."""
    header = header + b" " * (118 - len(header)) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + payload
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("prototypes.npy", npy)
    return buffer.getvalue()


def test_bundle_files_that_cannot_be_read_are_refused(original: Original, tmp_path: Path) -> None:
    """Targeted cases the fuzzers found or might not reach: each is a BundleError."""
    deep = {**original.manifest, "features": json.loads("[" * 50 + "]" * 50)}
    head = b"{'descr': '<f8', 'fortran_order': False, 'shape': "
    # A string left open in the header: numpy's tokenizer raises (found by bench/fuzz.py).
    untokenizable = _npz_of_npy(head + b"(3,), " + b"'" * 3)
    # A header that declares 2**61 float64 values: more than any memory.
    enormous = _npz_of_npy(head + b"(2305843009213693952,), }")
    cases: list[tuple[Any, dict[str, bytes]]] = [
        (b"[" * 100000 + b"]" * 100000, original.files),  # nesting beyond the recursion limit
        ({**original.manifest, "latent_dims": 1e308 * 10}, original.files),  # inf: no int
        ({**original.manifest, "latent_dims": -1}, original.files),
        (deep, original.files),
        ({**original.manifest, "files": {"x" * 300: {"sha256": "0"}}}, original.files),
        (original.manifest, {**original.files, "prototypes.npz": b""}),
        (original.manifest, {**original.files, "prototypes.npz": b"PK\x03\x04junk"}),
        (original.manifest, {**original.files, "prototypes.npz": untokenizable}),
        (original.manifest, {**original.files, "prototypes.npz": enormous}),
        (original.manifest, {**original.files, "preprocess.json": b"[]"}),
        (original.manifest, {**original.files, "preprocess.json": b"[" * 100000}),
    ]
    for manifest, files in cases:
        rehash = not isinstance(manifest, bytes) and "x" * 300 not in manifest.get("files", {})
        with pytest.raises(MotiondError):
            _write_and_build(original, manifest, files, rehash=rehash)
