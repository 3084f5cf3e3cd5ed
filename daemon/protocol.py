"""The motiond wire protocol, version 1: ingest messages in, predictions out.

This module is the one place where bytes from the network are validated.
Everything it returns has been checked; everything it refuses raises
:class:`IngestError` (a :class:`~motiond.errors.FrameError`) whose ``reason``
is one of :data:`REJECT_REASONS`. The reference is ``docs/protocol.md``.

Ingest (producer -> daemon, one ZeroMQ frame per message) is a msgpack map::

    {"v": 1, "stream": "cam1", "seq": 0, "t": 12.5, "frames": <K*D float32 LE>,
     "channels": ["root.tx", ...], "rate": 120.0,       # optional
     "epoch": "9f2c41d07a6be358"}                        # optional

A producer that restarts starts its stream over: with a new ``epoch``, or
with a ``seq`` 0 message that declares ``channels`` or ``rate``
(:data:`RESTART_REASONS`; the pipeline applies the rule).

A single frame is sent the same way, with K = 1: there is no separate
``"frame"`` key, so a consumer has one code path and ``"frames"`` is always
required.

Publish (daemon -> subscribers) is a two-part message ``[topic, payload]``:
``motion/<stream>/``, ``error/<stream>/`` (``error//`` when the stream could not
be read) and ``status/``. The trailing ``/`` makes subscriptions prefix-safe:
subscribing to ``motion/s1/`` does not also deliver ``motion/s10/``.

No pickle and no msgpack-numpy: frames travel as raw little-endian float32.

Several daemons share the streams by :func:`shard_of`: a stream always goes
to the same one, since its windows live in that process.
"""

from __future__ import annotations

import math
import uuid
import zlib
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, NoReturn, TypeGuard

import msgpack
import numpy as np
from numpy.typing import ArrayLike, NDArray

from motiond.daemon.events import ErrorEvent, Prediction
from motiond.errors import FrameError

__all__ = [
    "DECODE_REASONS",
    "MAX_CHANNELS",
    "MAX_EPOCH",
    "MAX_STREAM_ID",
    "PROTOCOL_VERSION",
    "PUBLISH_KINDS",
    "REJECT_REASONS",
    "RESTART_REASONS",
    "STATES",
    "STATUS_TOPIC",
    "FrameBlock",
    "IngestError",
    "check_stream_id",
    "decode_ingest",
    "decode_published",
    "encode_error",
    "encode_ingest",
    "encode_prediction",
    "encode_status",
    "error_topic",
    "is_valid_stream",
    "motion_topic",
    "new_session_id",
    "reject_non_finite",
    "shard_of",
]

PROTOCOL_VERSION: Final = 1

#: Longest stream id, in characters.
MAX_STREAM_ID: Final = 128
#: Most channel names one message may declare (also msgpack's array limit).
MAX_CHANNELS: Final = 4096
#: Longest msgpack string accepted, in bytes (stream ids, channel names, unknown keys).
MAX_STR_BYTES: Final = 1024
#: Most keys in any msgpack map (the known keys plus room for extensions).
MAX_MAP_KEYS: Final = 64
#: Longest string ``epoch``, in characters.
MAX_EPOCH: Final = 64

# Rejection reasons. They are Prometheus label values, so the set is fixed.
# Raised by decode_ingest:
UNDECODABLE: Final = "undecodable"
BAD_TYPE: Final = "bad_type"
UNSUPPORTED_VERSION: Final = "unsupported_version"
WRONG_SIZE: Final = "wrong_size"
TOO_MANY_FRAMES: Final = "too_many_frames"
NON_FINITE: Final = "non_finite"
BAD_CHANNELS: Final = "bad_channels"
BAD_RATE: Final = "bad_rate"
OVERSIZED: Final = "oversized"
# Raised by the pipeline or the server, which know the stream's state:
OUT_OF_ORDER: Final = "out_of_order"
TOO_MANY_STREAMS: Final = "too_many_streams"
CHANNELS_MISMATCH: Final = "channels_mismatch"
RATE_UNSUPPORTED: Final = "rate_unsupported"
WRONG_SHARD: Final = "wrong_shard"

#: The reasons :func:`decode_ingest` raises.
DECODE_REASONS: Final = (
    UNDECODABLE,
    BAD_TYPE,
    UNSUPPORTED_VERSION,
    WRONG_SIZE,
    TOO_MANY_FRAMES,
    NON_FINITE,
    BAD_CHANNELS,
    BAD_RATE,
    OVERSIZED,
)
#: Every reason a message can be rejected for (the ``reason`` label values).
REJECT_REASONS: Final = (
    *DECODE_REASONS,
    OUT_OF_ORDER,
    TOO_MANY_STREAMS,
    CHANNELS_MISMATCH,
    RATE_UNSUPPORTED,
    WRONG_SHARD,
)
_REASONS = frozenset(REJECT_REASONS)

# Why a stream started over because its producer restarted. They are Prometheus
# label values (motiond_stream_restarts_total), so the set is fixed.
RESTART_EPOCH: Final = "epoch"
RESTART_DECLARED_SEQ0: Final = "declared_seq0"
#: ``epoch``: a message of another epoch than the stream's; ``declared_seq0``: a
#: message without an epoch, with ``seq`` 0 and ``channels`` or ``rate``, that is
#: not a copy of the message that began the stream's run.
RESTART_REASONS: Final = (RESTART_EPOCH, RESTART_DECLARED_SEQ0)

#: Kinds of published message, the first topic element.
PUBLISH_KINDS: Final = ("motion", "error", "status")
#: Values of ``state`` in status messages.
STATES: Final = ("starting", "ready", "reloading", "stopping")
STATUS_TOPIC: Final = b"status/"

_LE_FLOAT32 = np.dtype("<f4")
_MODEL_KEYS = ("name", "version", "sha256")


class IngestError(FrameError):
    """An ingest message was rejected; says which stream and message when known.

    Parameters
    ----------
    reason : str
        One of :data:`REJECT_REASONS`.
    detail : str
        What was expected and what came.
    stream : str or None
        The message's stream id, when it could be read and was valid.
    seq : int or None
        The message's sequence number, when it could be read and was valid.
    frames : int
        Frames the message held, when they could be counted (else 0).
    """

    def __init__(
        self,
        reason: str,
        detail: str,
        *,
        stream: str | None = None,
        seq: int | None = None,
        frames: int = 0,
    ) -> None:
        if reason not in _REASONS:
            raise ValueError(
                f"unknown rejection reason {reason!r}: expected one of {REJECT_REASONS}"
            )
        super().__init__(reason, detail)
        self.stream = stream
        self.seq = seq
        self.frames = frames

    def event(self) -> ErrorEvent:
        """The :class:`ErrorEvent` that reports this rejection on ``error/<stream>/``."""
        return ErrorEvent(stream=self.stream, reason=self.reason, detail=self.detail, seq=self.seq)


@dataclass(slots=True, eq=False)
class FrameBlock:
    """One validated ingest message: K consecutive frames of one stream.

    Treat it as read-only (not frozen: a frozen dataclass costs several times
    as much to build, and one is built per message).

    Attributes
    ----------
    stream : str
        Stream id (1..128 printable characters, no ``/``).
    seq : int
        Per-stream message sequence number (>= 0).
    time : float
        Producer-clock time of the first frame, in seconds.
    frames : (K, D) float32 array
        Read-only view on the message bytes.
    channels : tuple of D str, or None
        Channel names the message declared.
    rate : float or None
        Frame rate in Hz the message declared.
    epoch : str, int or None
        The producer's run the message belongs to (None: the stream's current one).
    """

    stream: str
    seq: int
    time: float
    frames: NDArray[np.float32]
    channels: tuple[str, ...] | None = None
    rate: float | None = None
    epoch: str | int | None = None

    @property
    def n_frames(self) -> int:
        """K, the number of frames."""
        return int(self.frames.shape[0])


def _show(value: Any, limit: int = 60) -> str:
    """A bounded repr for error details: wire values can be long and hostile."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(value: Any) -> str:
    return type(value).__name__


def is_valid_stream(stream: object) -> TypeGuard[str]:
    """Whether ``stream`` is a valid stream id: 1..128 printable characters, no ``/``."""
    return (
        isinstance(stream, str)
        and 0 < len(stream) <= MAX_STREAM_ID
        and stream.isprintable()
        and "/" not in stream
    )


def check_stream_id(stream: object) -> str:
    """Return ``stream`` if it is a valid stream id.

    Raises
    ------
    IngestError
        ``bad_type``, saying what is wrong with it.
    """
    if is_valid_stream(stream):
        return stream
    if not isinstance(stream, str):
        why = f"got {_kind(stream)}"
    elif not stream or len(stream) > MAX_STREAM_ID:
        why = f"got {len(stream)} characters"
    elif "/" in stream:
        why = f"got {_show(stream)}, which contains '/' (it is a topic element)"
    else:
        why = f"got {_show(stream)}, which has unprintable characters"
    raise IngestError(
        BAD_TYPE,
        f"'stream' must be a string of 1..{MAX_STREAM_ID} printable characters without '/'; {why}",
    )


def shard_of(stream: str, shards: int) -> int:
    """The daemon, of ``shards`` sharing the streams, that holds ``stream``.

    CRC-32 (the zlib / gzip / PNG checksum) of the id's UTF-8 bytes, modulo
    ``shards``: every language has it, so producers route alike.

    Parameters
    ----------
    stream : str
        A stream id.
    shards : int
        Number of daemons, >= 1.

    Returns
    -------
    int
        In ``0 .. shards - 1``.
    """
    if shards < 1:
        raise ValueError(f"shards must be >= 1, got {shards}")
    return zlib.crc32(stream.encode("utf-8")) % shards


def _is_int(value: object) -> TypeGuard[int]:
    # msgpack decodes booleans as bool, which is an int subclass: not a number here.
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> TypeGuard[int | float]:
    return isinstance(value, float) or _is_int(value)


def _unpack(raw: bytes, what: str) -> Any:
    try:
        # Explicit limits: no field of a crafted message can make the decoder
        # allocate more than the message's own size (plus small fixed tables).
        return msgpack.unpackb(
            raw,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=MAX_STR_BYTES,
            max_bin_len=len(raw),
            max_array_len=MAX_CHANNELS,
            max_map_len=MAX_MAP_KEYS,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise IngestError(
            UNDECODABLE,
            f"{what} is not one msgpack map within the limits of protocol v{PROTOCOL_VERSION} "
            f"({type(err).__name__}: {_show(str(err))}); encode it with "
            "motiond.daemon.protocol.encode_ingest or msgpack.packb(..., use_bin_type=True)",
        ) from None


def decode_ingest(
    raw: bytes,
    *,
    width: Callable[[str], int],
    max_frames: int,
    max_bytes: int | None = None,
    check_finite: bool = True,
) -> FrameBlock:
    """Validate and decode one ingest message.

    Parameters
    ----------
    raw : bytes
        The message (one ZeroMQ frame).
    width : callable stream -> int
        D expected for a stream whose message declares no ``channels`` (the
        stream's declared channel count, else the model's). A message that
        declares ``channels`` has D = ``len(channels)``.
    max_frames : int
        Most frames K one message may hold.
    max_bytes : int, optional
        Most bytes one message may have (``oversized`` above); None skips the
        check (ZMQ_MAXMSGSIZE already bounds it on the socket).
    check_finite : bool
        Refuse NaN and inf values here (default). A caller decoding many
        messages passes False and runs :func:`reject_non_finite` once over
        all of them, which costs one pass over a batch instead of numpy
        calls per message.

    Returns
    -------
    FrameBlock
        With a read-only (K, D) float32 view on ``raw``.

    Raises
    ------
    IngestError
        With ``reason`` one of :data:`DECODE_REASONS`, and the stream id and
        seq when they could be read.
    """
    if max_bytes is not None and len(raw) > max_bytes:
        raise IngestError(
            OVERSIZED,
            f"message has {len(raw)} bytes, more than the limit of {max_bytes}; "
            "send fewer frames per message",
        )
    msg = _unpack(raw, "message")
    if type(msg) is not dict:
        raise IngestError(UNDECODABLE, f"message must be a msgpack map, got {_kind(msg)}")
    stream = msg.get("stream")
    seq = msg.get("seq")
    t = msg.get("t")
    payload = msg.get("frames")
    # The common message in exact types, checked inline (this runs per frame
    # for single-frame streams); anything else takes the path that says what
    # is wrong. msgpack yields exactly int/float/str/bytes, and bool is not int.
    if not (
        type(msg.get("v")) is int
        and msg["v"] == PROTOCOL_VERSION
        and type(stream) is str
        and 0 < len(stream) <= MAX_STREAM_ID
        and "/" not in stream
        and stream.isprintable()
        and type(seq) is int
        and seq >= 0
        and (type(t) is float or type(t) is int)
        and math.isfinite(t)
        and type(payload) is bytes
    ):
        _refuse_header(msg)
    epoch = msg.get("epoch")
    if epoch is not None and not _is_epoch(epoch):
        raise IngestError(BAD_TYPE, _epoch_problem(epoch), stream=stream, seq=seq)
    channels = msg.get("channels")
    rate = msg.get("rate")
    if channels is not None or rate is not None:
        channels, rate = _declaration(channels, rate, stream, seq)
    d = len(channels) if channels is not None else width(stream)
    row = 4 * d
    if not payload or len(payload) % row:
        raise IngestError(
            WRONG_SIZE,
            f"'frames' has {len(payload)} bytes: expected a positive multiple of {row} "
            f"(K frames of D={d} float32 values)"
            + ("" if channels is not None else "; declare 'channels' if D differs"),
            stream=stream,
            seq=seq,
        )
    k = len(payload) // row
    if k > max_frames:
        raise IngestError(
            TOO_MANY_FRAMES,
            f"message has {k} frames, more than the limit of {max_frames}; split it",
            stream=stream,
            seq=seq,
            frames=k,
        )
    frames: NDArray[np.float32] = np.ndarray((k, d), _LE_FLOAT32, payload)
    block = FrameBlock(stream, seq, float(t), frames, channels, rate, epoch)
    if check_finite:
        err = _non_finite(block)
        if err is not None:
            raise err
    return block


def _refuse_header(msg: dict[Any, Any]) -> NoReturn:
    """Raise the error of a message whose v, stream, seq, t or frames is not as required."""
    raw_stream, raw_seq = msg.get("stream"), msg.get("seq")
    # Read the stream and seq first, only to attribute the rejection.
    stream = raw_stream if is_valid_stream(raw_stream) else None
    seq = raw_seq if _is_int(raw_seq) and raw_seq >= 0 else None

    def fail(reason: str, detail: str) -> IngestError:
        return IngestError(reason, detail, stream=stream, seq=seq)

    version = msg.get("v")
    if not _is_int(version):
        raise fail(BAD_TYPE, f"'v' (protocol version) must be an integer, got {_show(version)}")
    if version != PROTOCOL_VERSION:
        raise fail(
            UNSUPPORTED_VERSION,
            f"protocol version {version} is not supported: this daemon speaks "
            f"v{PROTOCOL_VERSION}; upgrade the daemon or send v{PROTOCOL_VERSION}",
        )
    if stream is None:
        try:
            check_stream_id(raw_stream)
        except IngestError as err:
            raise fail(BAD_TYPE, err.detail) from None
    if seq is None:
        raise fail(BAD_TYPE, f"'seq' must be an integer >= 0, got {_show(raw_seq)}")
    raw_t = msg.get("t")
    if not _is_number(raw_t):
        raise fail(BAD_TYPE, f"'t' must be a number of seconds, got {_show(raw_t)}")
    if not math.isfinite(raw_t):
        raise fail(NON_FINITE, f"'t' must be finite, got {float(raw_t)}")
    payload = msg.get("frames")
    raise fail(
        BAD_TYPE,
        f"'frames' must be msgpack bin (K*D little-endian float32), got {_kind(payload)}; "
        "pack with use_bin_type=True",
    )


def _is_epoch(value: object) -> TypeGuard[str | int]:
    """Whether ``value`` is a valid ``epoch``: a msgpack integer, or 1..64 printable characters."""
    if isinstance(value, str):
        return 0 < len(value) <= MAX_EPOCH and value.isprintable()
    # The integers msgpack encodes (int64 and uint64); it decodes no other.
    return _is_int(value) and -(2**63) <= value < 2**64


def _epoch_problem(value: object) -> str:
    """What is wrong with an ``epoch`` that :func:`_is_epoch` refuses (an error detail)."""
    expected = f"'epoch' must be an integer or a string of 1..{MAX_EPOCH} printable characters"
    if _is_int(value):
        return f"{expected} (64-bit), got {value}"
    if not isinstance(value, str):
        return f"{expected}, got {_kind(value)}"
    if not 0 < len(value) <= MAX_EPOCH:
        return f"{expected}, got {len(value)} characters"
    return f"{expected}, got {_show(value)}, which has unprintable characters"


def _declaration(
    channels: Any, rate: Any, stream: str, seq: int
) -> tuple[tuple[str, ...] | None, float | None]:
    """The checked ``channels`` and ``rate`` of a message that declares either."""

    def fail(reason: str, detail: str) -> IngestError:
        return IngestError(reason, detail, stream=stream, seq=seq)

    if channels is not None:
        if not isinstance(channels, list) or not all(isinstance(c, str) for c in channels):
            raise fail(BAD_TYPE, f"'channels' must be a list of strings, got {_show(channels)}")
        if not channels:
            raise fail(BAD_CHANNELS, "'channels' is empty; declare one name per value")
        if not all(c and c.isprintable() for c in channels):
            bad = next(c for c in channels if not (c and c.isprintable()))
            raise fail(BAD_CHANNELS, f"channel name {_show(bad)} is empty or not printable")
        if len(set(channels)) != len(channels):
            # Counted once each: list.count per name is quadratic in a hostile list.
            dupes = sorted(c for c, n in Counter(channels).items() if n > 1)
            raise fail(BAD_CHANNELS, f"duplicate channel names {_show(dupes)}")
        channels = tuple(channels)
    if rate is not None:
        if not _is_number(rate):
            raise fail(BAD_TYPE, f"'rate' must be a number of Hz, got {_show(rate)}")
        rate = float(rate)
        if not (math.isfinite(rate) and rate > 0):
            raise fail(BAD_RATE, f"'rate' must be a finite number of Hz > 0, got {rate}")
    return channels, rate


def _non_finite(block: FrameBlock) -> IngestError | None:
    """The ``non_finite`` error of a block holding NaN or inf, or None."""
    frames = block.frames
    # A float64 sum is NaN or inf exactly when some value is: float32 values
    # cannot overflow it, and it needs no (K, D) temporary as isfinite does.
    if math.isfinite(float(frames.sum(dtype=np.float64))):
        return None
    row_i, col_i = np.argwhere(~np.isfinite(frames))[0]
    return IngestError(
        NON_FINITE,
        f"frame {row_i} value {col_i} is {frames[row_i, col_i]}: every value must be finite",
        stream=block.stream,
        seq=block.seq,
        frames=int(frames.shape[0]),
    )


def reject_non_finite(blocks: Sequence[FrameBlock]) -> tuple[list[FrameBlock], list[IngestError]]:
    """Split blocks decoded with ``check_finite=False`` into finite ones and rejections.

    One float64 sum per distinct frame width over all blocks of that width
    (one concatenation), then, only when it is not finite, one check per
    block of that width: what ``decode_ingest(check_finite=True)`` would do
    per message, for the cost of a pass over the batch.

    Parameters
    ----------
    blocks : sequence of FrameBlock

    Returns
    -------
    finite : list of FrameBlock
        In their order.
    errors : list of IngestError
        ``non_finite``, one per refused block, in their order.
    """
    by_width: dict[int, list[FrameBlock]] = {}
    for b in blocks:
        by_width.setdefault(b.frames.shape[1], []).append(b)
    suspects: list[FrameBlock] = []
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf: NaN, as intended
        for group in by_width.values():
            values = (
                group[0].frames if len(group) == 1 else np.concatenate([b.frames for b in group])
            )
            if not math.isfinite(float(values.sum(dtype=np.float64))):
                suspects += group
    if not suspects:
        return list(blocks), []
    refused: dict[int, IngestError] = {}
    for b in suspects:
        err = _non_finite(b)
        if err is not None:
            refused[id(b)] = err
    return [b for b in blocks if id(b) not in refused], [
        refused[id(b)] for b in blocks if id(b) in refused
    ]


def encode_ingest(
    stream: str,
    seq: int,
    t: float,
    frames: ArrayLike,
    channels: Sequence[str] | None = None,
    rate: float | None = None,
    epoch: str | int | None = None,
) -> bytes:
    """Encode one ingest message (for producers: replay, tests, benchmarks).

    Parameters
    ----------
    stream : str
        Stream id.
    seq : int
        Per-stream message sequence number, starting at 0.
    t : float
        Producer-clock time of the first frame, in seconds.
    frames : (K, D) array
        Sent as little-endian float32.
    channels : sequence of D str, optional
        Channel names; send them with a stream's first message.
    rate : float, optional
        Frame rate in Hz; send it with a stream's first message.
    epoch : str or int, optional
        The producer's run: one value per run (its start time, a random id),
        so that a restarted producer starts its stream over.

    Returns
    -------
    bytes
        A message :func:`decode_ingest` accepts (given ``max_frames >= K``).

    Raises
    ------
    IngestError
        For anything :func:`decode_ingest` would reject.
    """
    stream = check_stream_id(stream)
    if not _is_int(seq) or seq < 0:
        raise IngestError(BAD_TYPE, f"seq must be an integer >= 0, got {_show(seq)}", stream=stream)
    array = np.asarray(frames)
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise IngestError(
            WRONG_SIZE, f"frames must be a (K, D) array with K, D >= 1, got shape {array.shape}"
        )
    data = np.ascontiguousarray(array, dtype=_LE_FLOAT32)
    if not (math.isfinite(t) and np.isfinite(data).all()):
        raise IngestError(NON_FINITE, "t and every frame value must be finite", stream=stream)
    msg: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "stream": stream,
        "seq": int(seq),
        "t": float(t),
        "frames": data.tobytes(),
    }
    if channels is not None:
        names = [str(c) for c in channels]
        printable = all(n and n.isprintable() for n in names)
        if len(names) != data.shape[1] or len(set(names)) != len(names) or not printable:
            raise IngestError(
                BAD_CHANNELS,
                f"channels must be {data.shape[1]} unique printable names, got {_show(names)}",
                stream=stream,
            )
        msg["channels"] = names
    if rate is not None:
        if not (math.isfinite(rate) and rate > 0):
            raise IngestError(BAD_RATE, f"rate must be > 0 Hz, got {rate}", stream=stream)
        msg["rate"] = float(rate)
    if epoch is not None:
        if not _is_epoch(epoch):
            raise IngestError(BAD_TYPE, _epoch_problem(epoch), stream=stream)
        msg["epoch"] = epoch
    packed: bytes = msgpack.packb(msg, use_bin_type=True)
    return packed


def new_session_id() -> str:
    """A fresh session id: published with every message so subscribers see restarts."""
    return uuid.uuid4().hex


def motion_topic(stream: str) -> bytes:
    """``motion/<stream>/``, the topic of a stream's predictions."""
    return b"motion/" + check_stream_id(stream).encode() + b"/"


def error_topic(stream: str | None) -> bytes:
    """``error/<stream>/``, or ``error//`` when the stream is unknown or invalid."""
    return b"error/" + (stream.encode() if is_valid_stream(stream) else b"") + b"/"


def _model_map(model: Mapping[str, str] | None) -> dict[str, str] | None:
    if model is None:
        return None
    missing = [k for k in _MODEL_KEYS if k not in model]
    if missing:
        raise ValueError(f"model must map {_MODEL_KEYS} to strings; it lacks {missing}")
    return {k: str(model[k]) for k in _MODEL_KEYS}


def _pack(payload: Mapping[str, Any]) -> bytes:
    packed: bytes = msgpack.packb(payload, use_bin_type=True)
    return packed


def encode_prediction(pred: Prediction, *, session: str, model: Mapping[str, str]) -> list[bytes]:
    """The ``[topic, payload]`` message publishing one prediction.

    Parameters
    ----------
    pred : Prediction
        What the pipeline emitted.
    session : str
        This daemon run's id (:func:`new_session_id`).
    model : mapping with ``name``, ``version``, ``sha256``
        The model that made the prediction.
    """
    payload = {
        "v": PROTOCOL_VERSION,
        "stream": pred.stream,
        "seq": int(pred.seq),
        "session": session,
        "t_start": float(pred.time_start),
        "t_end": float(pred.time_end),
        "label": str(pred.label),
        "raw_label": str(pred.raw_label),
        "distance": float(pred.distance),
        "margin": float(pred.margin),
        "top": [[str(label), float(dist)] for label, dist in pred.top],
        "invariants": [float(m) for m in pred.invariants],
        "frames": int(pred.frames),
        "model": _model_map(model),
    }
    if pred.since is not None:
        payload["since"] = float(pred.since)
    return [motion_topic(pred.stream), _pack(payload)]


def encode_error(ev: ErrorEvent, *, session: str) -> list[bytes]:
    """The ``[topic, payload]`` message reporting a rejected input on ``error/<stream>/``."""
    stream = ev.stream if is_valid_stream(ev.stream) else None
    payload = {
        "v": PROTOCOL_VERSION,
        "stream": stream,
        "reason": ev.reason,
        "detail": ev.detail,
        "seq": ev.seq,
        "session": session,
    }
    return [error_topic(stream), _pack(payload)]


def encode_status(
    state: str,
    *,
    session: str,
    model: Mapping[str, str] | None,
    extra: Mapping[str, Any] | None = None,
) -> list[bytes]:
    """The ``[status/, payload]`` message announcing a daemon state change.

    Parameters
    ----------
    state : str
        One of :data:`STATES`.
    session : str
        This daemon run's id.
    model : mapping with ``name``, ``version``, ``sha256``, or None
        The model in use (None before one is loaded).
    extra : mapping, optional
        More msgpack-serialisable keys (counts, endpoints); they may not
        replace the standard keys.
    """
    if state not in STATES:
        raise ValueError(f"status state must be one of {STATES}, got {state!r}")
    payload: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "state": state,
        "session": session,
        "model": _model_map(model),
    }
    clash = sorted(set(payload) & set(extra or {}))
    if clash:
        raise ValueError(f"extra status keys {clash} would replace standard keys; rename them")
    payload.update(extra or {})
    return [STATUS_TOPIC, _pack(payload)]


def decode_published(parts: Sequence[bytes]) -> tuple[str, dict[str, Any]]:
    """Decode a message from the daemon's PUB socket (for subscribers).

    Parameters
    ----------
    parts : sequence of bytes
        The multipart message ``[topic, payload]``.

    Returns
    -------
    kind : str
        ``"motion"``, ``"error"`` or ``"status"``.
    payload : dict
        The decoded map; its ``stream`` agrees with the topic.

    Raises
    ------
    IngestError
        ``undecodable``, ``bad_type`` or ``unsupported_version``.
    """
    if len(parts) != 2:
        raise IngestError(
            UNDECODABLE, f"expected a 2-part message [topic, payload], got {len(parts)} parts"
        )
    topic, raw = bytes(parts[0]), bytes(parts[1])
    kind, sep, _ = topic.partition(b"/")
    name = kind.decode("ascii", "replace")
    if not sep or name not in PUBLISH_KINDS:
        raise IngestError(
            BAD_TYPE, f"topic {_show(topic)} does not start with one of motion/, error/, status/"
        )
    payload = _unpack(raw, "payload")
    if not isinstance(payload, dict):
        raise IngestError(UNDECODABLE, f"payload must be a msgpack map, got {_kind(payload)}")
    if payload.get("v") != PROTOCOL_VERSION:
        raise IngestError(
            UNSUPPORTED_VERSION,
            f"payload version {_show(payload.get('v'))}, this subscriber reads v{PROTOCOL_VERSION}",
        )
    if name == "status":
        expected_topic = STATUS_TOPIC
    elif name == "motion":
        expected_topic = motion_topic(check_stream_id(payload.get("stream")))
    else:
        expected_topic = error_topic(payload.get("stream"))
    if topic != expected_topic:
        raise IngestError(
            BAD_TYPE,
            f"topic {_show(topic)} does not match the payload (expected {_show(expected_topic)})",
        )
    return name, payload
