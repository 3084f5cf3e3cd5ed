"""``motiond watch``: subscribe to a daemon and print its predictions.

A SUB socket connects to the daemon's publish endpoint (or to those of
several daemons sharing the streams) and subscribes to
``motion/<stream>/`` (or every ``motion/``), ``status/``, and with ``errors``
``error/``. Each prediction is one line (or one JSON object). Predictions
carry a per-stream ``seq``; a jump means PUB dropped messages for this
subscriber (it was too slow, past the daemon's ``sndhwm``), which is reported
on stderr with the number missed. A new ``session`` (the daemon restarted) or a
``seq`` that starts over (the stream was forgotten and came back) resets the
count for that stream.

A prediction's line shows its label's onset (``since``) and how long the
label has held; when a stream's label changes, also how long the one before
held (with ``publish_mode = "change"`` every line is such a change).

Status messages go to stderr as one line each, except the daemon's periodic
heartbeats (``"heartbeat": true``): in text, a heartbeat is printed only when
it says something new, the first state heard of a daemon run (a watch started
after the daemon) or a state that differs from the last one heard of it; with
``json_lines`` every status message is printed.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

import zmq

from motiond.daemon.protocol import STATUS_TOPIC, decode_published, motion_topic
from motiond.daemon.security import CurveClient, apply_client
from motiond.errors import ConfigError, FrameError

__all__ = ["WatchStats", "format_error", "format_prediction", "watch"]


@dataclass
class WatchStats:
    """What a watch saw.

    Attributes
    ----------
    predictions, errors, statuses : int
        Messages received of each kind.
    gaps : int
        Sequence jumps seen (each one or more dropped predictions).
    missed : int
        Predictions missing in those jumps.
    undecodable : int
        Messages that were not protocol v1.
    gaps_by_stream : dict
        Stream id -> predictions missed.
    streams : set of str
        Streams that sent predictions.
    timed_out : bool
        Whether ``timeout`` ended the watch before ``count`` was reached.
    """

    predictions: int = 0
    errors: int = 0
    statuses: int = 0
    gaps: int = 0
    missed: int = 0
    undecodable: int = 0
    gaps_by_stream: dict[str, int] = field(default_factory=dict)
    streams: set[str] = field(default_factory=set)
    timed_out: bool = False

    def summary(self) -> str:
        """One line for stderr."""
        gaps = f"{self.gaps} gap{'s' * (self.gaps != 1)} ({self.missed} missed)"
        text = (
            f"watch: {self.predictions} predictions from {len(self.streams)} streams, "
            f"{self.errors} errors, {gaps}"
        )
        if self.gaps_by_stream:
            worst = sorted(self.gaps_by_stream.items(), key=lambda kv: -kv[1])[:5]
            text += "; missed by stream: " + ", ".join(f"{s} {n}" for s, n in worst)
        return text


def format_prediction(p: dict[str, Any], previous: tuple[str, float] | None = None) -> str:
    """``stream seq=N [t_start, t_end] label since=S (D s) distance=... margin=...``.

    ``since`` is the label's onset and D how long it has held (``t_end -
    since``), when the daemon sends ``since``. ``previous``, the stream's
    last label heard and its onset, adds ``after <label> for D s`` when the
    label changed.
    """
    line = f"{p['stream']} seq={p['seq']} [{p['t_start']:.3f}, {p['t_end']:.3f}] {p['label']}"
    since = p.get("since")
    if since is not None:
        line += f" since={float(since):.3f} ({float(p['t_end']) - float(since):.2f} s)"
    line += f" distance={p['distance']:.4f} margin={p['margin']:.4f}"
    if p.get("raw_label") not in (None, p["label"]):
        line += f" (nearest {p['raw_label']})"
    if previous is not None and since is not None and previous[0] != p["label"]:
        line += f" after {previous[0]} for {float(since) - previous[1]:.2f} s"
    return line


def format_error(e: dict[str, Any]) -> str:
    """``stream error seq=N reason: detail``."""
    seq = "-" if e.get("seq") is None else e["seq"]
    return f"{e.get('stream') or '-'} error seq={seq} {e.get('reason')}: {e.get('detail')}"


def _topics(stream: str | None, errors: bool) -> Iterable[bytes]:
    yield motion_topic(stream) if stream is not None else b"motion/"
    if errors:
        yield b"error/" + (stream.encode() + b"/" if stream is not None else b"")
    yield STATUS_TOPIC


def watch(
    address: str | Sequence[str],
    *,
    stream: str | None = None,
    errors: bool = False,
    json_lines: bool = False,
    count: int | None = None,
    timeout: float | None = None,
    curve: CurveClient | None = None,
    out: TextIO | None = None,
    err: TextIO | None = None,
    context: zmq.Context[Any] | None = None,
    stop: threading.Event | None = None,
) -> WatchStats:
    """Print a daemon's predictions until ``count``, ``timeout``, ``stop`` or Ctrl-C.

    Parameters
    ----------
    address : str or sequence of str
        The daemon's publish endpoint (``tcp://127.0.0.1:5556``), or several.
    stream : str, optional
        Only this stream (default: every stream).
    errors : bool
        Also print rejected inputs (``error/`` topics).
    json_lines : bool
        Print each message as one JSON object (with a ``kind`` key) instead of
        a text line; status messages then go to ``out`` too, heartbeats
        included (in text, a heartbeat repeating the last state heard of its
        daemon run is not printed).
    count : int, optional
        Stop after this many predictions.
    timeout : float, optional
        Stop after this many seconds.
    curve : CurveClient, optional
        Keys for a daemon that runs CURVE.
    out, err : text files
        Where lines and reports go (default stdout, stderr).
    context : zmq.Context, optional
        Default: a new one, terminated at the end.
    stop : threading.Event, optional
        Set it to end the watch.

    Returns
    -------
    WatchStats
    """
    endpoints = [address] if isinstance(address, str) else list(address)
    if not endpoints:
        raise ConfigError("watch needs at least one endpoint to subscribe to")
    out = out or sys.stdout
    err = err or sys.stderr
    stats = WatchStats()
    # stream -> (session, last seq): gaps are counted within one daemon session.
    last: dict[str, tuple[str, int]] = {}
    # session -> last state heard: a heartbeat repeating it is not printed in text.
    states: dict[str, Any] = {}
    # stream -> (label, since) last heard: how long the label before a change held.
    onsets: dict[str, tuple[str, float]] = {}
    ctx = context or zmq.Context()
    sock = ctx.socket(zmq.SUB)
    sock.linger = 0
    if curve is not None:
        apply_client(sock, curve.server_public, curve.client_public, curve.client_secret)
    for topic in _topics(stream, errors):
        sock.subscribe(topic)
    for endpoint in endpoints:
        sock.connect(endpoint)
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        while count is None or stats.predictions < count:
            if stop is not None and stop.is_set():
                break
            wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if wait <= 0:
                stats.timed_out = count is not None
                break
            if not sock.poll(int(wait * 1000) + 1):
                continue
            parts = sock.recv_multipart()
            try:
                kind, payload = decode_published(parts)
                if kind != "status":
                    # A v1 payload lacking a field, or one of another type, is skipped
                    # like an undecodable one: watch reads any daemon, or impostor.
                    line = _line(kind, payload, json_lines, onsets)
            except (FrameError, KeyError, TypeError, ValueError) as bad:
                stats.undecodable += 1
                print(f"watch: skipped a message: {type(bad).__name__}: {bad}", file=err)
                continue
            if kind == "motion":
                stats.predictions += 1
                _check_seq(payload, last, stats, err)
                print(line, file=out)
            elif kind == "error":
                stats.errors += 1
                print(line, file=out)
            else:
                stats.statuses += 1
                session, state = str(payload.get("session")), payload.get("state")
                repeated = (
                    payload.get("heartbeat") is True
                    and session in states
                    and states[session] == state
                )
                states[session] = state
                if json_lines:
                    print(_dump(kind, payload), file=out)
                elif not repeated:
                    model = payload.get("model") or {}
                    print(
                        f"watch: daemon {str(payload.get('session'))[:8]} {payload.get('state')}"
                        + (f" (model {model.get('name')} {model.get('version')})" if model else ""),
                        file=err,
                    )
            out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        sock.close(linger=0)
        if context is None:
            ctx.term()
    return stats


def _line(
    kind: str, payload: dict[str, Any], json_lines: bool, onsets: dict[str, tuple[str, float]]
) -> str:
    # The text form is made either way: it is what checks the fields.
    if kind != "motion":
        text = format_error(payload)
    else:
        stream = str(payload["stream"])
        text = format_prediction(payload, onsets.get(stream))
        if payload.get("since") is not None:
            onsets[stream] = (str(payload["label"]), float(payload["since"]))
    return _dump(kind, payload) if json_lines else text


def _dump(kind: str, payload: dict[str, Any]) -> str:
    return json.dumps({"kind": kind, **payload}, separators=(",", ":"))


def _check_seq(
    payload: dict[str, Any], last: dict[str, tuple[str, int]], stats: WatchStats, err: TextIO
) -> None:
    stream, seq, session = payload["stream"], payload.get("seq"), str(payload.get("session"))
    stats.streams.add(stream)
    if not isinstance(seq, int):
        return
    previous = last.get(stream)
    last[stream] = (session, seq)
    if previous is None or previous[0] != session:
        return
    expected = previous[1] + 1
    if seq > expected:
        missed = seq - expected
        stats.gaps += 1
        stats.missed += missed
        stats.gaps_by_stream[stream] = stats.gaps_by_stream.get(stream, 0) + missed
        print(
            f"watch: gap in stream {stream}: seq {seq} after {previous[1]} ({missed} missed)",
            file=err,
        )
    elif seq < expected:
        print(f"watch: stream {stream} started over at seq {seq} (after {previous[1]})", file=err)
