"""``motiond replay``: send motion files to a daemon as live skeleton streams.

Stream i replays file ``i % len(files)`` over one PUSH socket connected to the
daemon's ingest endpoint; given several endpoints (daemons sharing the
streams), each stream goes to the one :func:`~motiond.daemon.protocol.shard_of`
names. Each stream's first message declares its channels and frame rate, and
so does one message every :data:`REDECLARE_SECONDS` of the stream after it, so
that a daemon that restarted (or forgot the stream) reads the stream's frames
again within that time; every message carries ``frames_per_message`` frames (the last
of a file may carry fewer) and the run's ``epoch``, a random id per call, so
that a daemon starts the streams of a second replay over instead of refusing
their sequence numbers as old. With ``rate="realtime"`` each message leaves when
its last frame would have been captured, on one monotonic schedule for all
streams (staggered across one message period so they do not arrive in
bursts); ``rate="max"`` sends as fast as PUSH accepts. Timestamps ``t`` are
the frames' capture times in the producer's wall clock either way.

Given a ``kafka://HOST:PORT/TOPIC`` URL instead, the messages go to that topic
keyed by stream id (:class:`~motiond.daemon.kafka.KafkaProducer`), and every
message declares its stream's channels and rate: a replica that takes a
partition over reads its streams from the committed offset on, not from
their first message.
"""

from __future__ import annotations

import heapq
import math
import secrets
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import zmq
from numpy.typing import NDArray

from motiond.daemon.kafka import KafkaProducer, is_kafka_url, parse_kafka_url
from motiond.daemon.protocol import MAX_EPOCH, check_stream_id, encode_ingest, shard_of
from motiond.daemon.security import CurveClient, apply_client
from motiond.errors import ConfigError, FrameError, MotiondError
from motiond.models.motion import Motion

__all__ = ["RATES", "REDECLARE_SECONDS", "DeliveryError", "ReplayStats", "format_stats", "replay"]

#: Pacing modes.
RATES: Final = ("realtime", "max")
#: Seconds of a stream's frames between two messages that declare its channels and rate.
REDECLARE_SECONDS: Final = 1.0


class DeliveryError(MotiondError, TimeoutError):
    """The daemon took no message for too long (not running, wrong address, or stuck)."""


@dataclass(frozen=True)
class ReplayStats:
    """What a replay sent.

    Attributes
    ----------
    streams, messages, frames : int
        Streams replayed, messages and frames sent.
    seconds : float
        From the start (the schedule's time 0) to the last send.
    interrupted : bool
        Whether Ctrl-C (or ``stop``) ended it early.
    """

    streams: int
    messages: int
    frames: int
    seconds: float
    interrupted: bool = False

    @property
    def frames_per_second(self) -> float:
        """Frames sent per second of replay."""
        return self.frames / self.seconds if self.seconds > 0 else math.inf


def format_stats(stats: ReplayStats) -> str:
    """The one-line summary ``motiond replay`` prints."""
    rate = f"{stats.frames_per_second:.0f}" if math.isfinite(stats.frames_per_second) else "inf"
    end = " (interrupted)" if stats.interrupted else ""
    return (
        f"replay: {stats.streams} streams, {stats.messages} messages, {stats.frames} frames "
        f"in {stats.seconds:.2f} s ({rate} frames/s){end}"
    )


@dataclass
class _Stream:
    id: str
    frames: NDArray[np.float32]
    channels: tuple[str, ...]
    rate: float
    offset: float  # seconds after the start at which this stream's first frame is captured
    shard: int  # index of the endpoint (daemon) it goes to
    pos: int = 0  # next frame of the file
    sent: int = 0  # frames sent so far (across loops): the time axis
    seq: int = 0
    declare_at: float = 0.0  # frames sent at which the next message declares again


def _motion(source: str | Path | Motion) -> Motion:
    if isinstance(source, Motion):
        return source
    from motiond.io.loader import load_motion

    return load_motion(source)


def _send(sock: zmq.Socket[Any], data: bytes, to: str, timeout: float) -> None:
    try:
        sock.send(data, zmq.NOBLOCK)
        return
    except zmq.Again:
        pass
    # PUSH blocks when the peer's queue is full: wait, but not forever.
    if not sock.poll(int(timeout * 1000), zmq.POLLOUT):
        raise DeliveryError(
            f"no receiver at {to} took a message for {timeout:g} s: is `motiond serve` running "
            "with ingest_bind at that address, and are the CURVE keys right?"
        )
    sock.send(data, zmq.NOBLOCK)


def replay(
    sources: Sequence[str | Path | Motion],
    to: str | Sequence[str],
    *,
    streams: int = 1,
    rate: str = "realtime",
    frames_per_message: int = 1,
    stream_prefix: str = "replay-",
    loop: bool = False,
    duration: float | None = None,
    curve: CurveClient | None = None,
    send_timeout: float = 10.0,
    context: zmq.Context[Any] | None = None,
    stop: threading.Event | None = None,
    epoch: str | None = None,
) -> ReplayStats:
    """Replay motion files as ``streams`` live streams to the ZeroMQ endpoint ``to``.

    Parameters
    ----------
    sources : sequence of paths or Motion
        Motion files (any format of ``load_motion``) or motions.
    to : str or sequence of str
        The daemon's ingest endpoint (``tcp://127.0.0.1:5555``), or the
        endpoints of daemons sharing the streams, in shard order: stream
        ``id`` goes to ``to[shard_of(id, len(to))]``; or one Kafka topic,
        ``kafka://HOST:PORT/TOPIC`` (messages keyed by stream id).
    streams : int
        Number of streams; stream i replays ``sources[i % len(sources)]``.
    rate : {"realtime", "max"}
        Pace of the files' frame rates, or as fast as PUSH accepts.
    frames_per_message : int
        K, frames per message.
    stream_prefix : str
        Stream ids are ``f"{stream_prefix}{i}"``.
    loop : bool
        Start each file over at its end, until ``duration``, ``stop`` or Ctrl-C.
    duration : float, optional
        Stop after this many seconds.
    curve : CurveClient, optional
        Keys for a daemon that runs CURVE.
    send_timeout : float
        Give up when the daemon takes no message for this many seconds.
    context : zmq.Context, optional
        Default: a new one, terminated at the end.
    stop : threading.Event, optional
        Set it to end the replay early.
    epoch : str, optional
        The ``epoch`` every message carries; default: 16 random hex digits,
        another for each call.

    Returns
    -------
    ReplayStats

    Raises
    ------
    ConfigError
        For bad arguments (no files, a stream prefix that makes invalid ids).
    DeliveryError
        If the daemon takes no message for ``send_timeout`` seconds.
    """
    if not sources:
        raise ConfigError("replay needs at least one motion file")
    endpoints = [to] if isinstance(to, str) else list(to)
    if not endpoints:
        raise ConfigError("replay needs at least one endpoint to send to")
    if rate not in RATES:
        raise ConfigError(f"rate must be one of {RATES}, got {rate!r}")
    if streams < 1 or frames_per_message < 1:
        raise ConfigError(
            f"streams and frames per message must be >= 1, got {streams} and {frames_per_message}"
        )
    try:
        ids = [check_stream_id(f"{stream_prefix}{i}") for i in range(streams)]
    except FrameError as err:
        raise ConfigError(f"stream prefix {stream_prefix!r}: {err.detail}") from None
    if epoch is None:
        epoch = secrets.token_hex(8)
    elif not 0 < len(epoch) <= MAX_EPOCH or not epoch.isprintable():
        raise ConfigError(
            f"epoch must be 1..{MAX_EPOCH} printable characters, got {epoch[:80]!r}; "
            "leave it out for a random one"
        )
    kafka = None
    if any(is_kafka_url(e) for e in endpoints):
        if len(endpoints) != 1:
            raise ConfigError(
                f"replay sends to one Kafka topic, or to ZeroMQ endpoints; got {endpoints}"
            )
        kafka = KafkaProducer(parse_kafka_url(endpoints[0]), timeout=send_timeout)
    motions = [_motion(s) for s in sources]
    arrays = [np.ascontiguousarray(m.frames, dtype=np.float32) for m in motions]
    state = []
    for i, stream_id in enumerate(ids):
        j = i % len(motions)
        period = frames_per_message / motions[j].frame_rate
        state.append(
            _Stream(
                id=stream_id,
                frames=arrays[j],
                channels=motions[j].channels,
                rate=motions[j].frame_rate,
                offset=period * i / streams,
                shard=shard_of(stream_id, len(endpoints)) if kafka is None else 0,
            )
        )

    ctx = context or zmq.Context()
    socks = []
    for endpoint in endpoints if kafka is None else ():
        # One socket per daemon: PUSH would round-robin one socket's messages.
        sock = ctx.socket(zmq.PUSH)
        sock.linger = int(send_timeout * 1000)  # deliver what is queued, within the timeout
        if curve is not None:
            apply_client(sock, curve.server_public, curve.client_public, curve.client_secret)
        sock.connect(endpoint)
        socks.append(sock)
    messages = frames = 0
    interrupted = False
    wall0 = time.time()
    mono0 = time.monotonic()
    # (due time after start, stream index): the schedule of every stream's next message.
    due = [
        (s.offset + (min(frames_per_message, len(s.frames)) - 1) / s.rate, i)
        for i, s in enumerate(state)
    ]
    heapq.heapify(due)
    last_send = mono0
    try:
        while due:
            if stop is not None and stop.is_set():
                interrupted = True
                break
            at, i = heapq.heappop(due)
            if duration is not None and at > duration:
                break
            s = state[i]
            if rate == "realtime":
                wait = mono0 + at - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            block = s.frames[s.pos : s.pos + frames_per_message]
            # The first message, one a second after, and every one on Kafka (a replica
            # taking a partition over reads from the committed offset).
            declare = s.sent >= s.declare_at or kafka is not None
            if declare:
                s.declare_at = s.sent + REDECLARE_SECONDS * s.rate
            data = encode_ingest(
                s.id,
                s.seq,
                wall0 + s.offset + s.sent / s.rate,
                block,
                channels=s.channels if declare else None,
                rate=s.rate if declare else None,
                epoch=epoch,
            )
            if kafka is not None:
                kafka.send(s.id, data)
            else:
                _send(socks[s.shard], data, endpoints[s.shard], send_timeout)
            last_send = time.monotonic()
            messages += 1
            frames += len(block)
            s.seq += 1
            s.sent += len(block)
            s.pos += len(block)
            if s.pos >= len(s.frames):
                if not loop:
                    continue
                s.pos = 0
            k = min(frames_per_message, len(s.frames) - s.pos)
            heapq.heappush(due, (s.offset + (s.sent + k - 1) / s.rate, i))
    except KeyboardInterrupt:
        interrupted = True
    except DeliveryError:
        for sock in socks:
            sock.linger = 0  # nobody takes the queue: do not wait for it
        raise
    finally:
        for sock in socks:
            sock.close()
        if context is None:
            ctx.term()
    if kafka is not None:
        kafka.close()  # delivers what is queued, or raises DeliveryError
    return ReplayStats(
        streams=streams,
        messages=messages,
        frames=frames,
        seconds=last_send - mono0,
        interrupted=interrupted,
    )
