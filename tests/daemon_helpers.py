"""Helpers of the daemon tests: configs, servers in threads, sockets, subscribers, systemd.

Imported by name (``tests/`` is on the path) by ``tests/daemon/*`` and
``tests/system/*`` (which run ``motiond serve`` processes with :class:`Daemon`).
Every endpoint is ``tcp://127.0.0.1:*`` (the server reports what it bound),
every socket has a small linger and every wait a timeout (:data:`WAIT`).
"""

from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zmq
from prometheus_client.parser import text_string_to_metric_families

from motiond.daemon.build import pipeline_settings
from motiond.daemon.config import DaemonConfig, load_config
from motiond.daemon.events import Prediction
from motiond.daemon.pipeline import BatchStats, Pipeline
from motiond.daemon.protocol import FrameBlock, decode_published, encode_ingest
from motiond.daemon.replay import REDECLARE_SECONDS, ReplayStats, replay
from motiond.daemon.security import CurveClient, apply_client
from motiond.daemon.server import Server
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.recogniser import load_recogniser

WAIT = 10.0  # seconds: the bound of every wait for something that should happen
PROBE = b"\xc1 probe"  # never valid msgpack: rejected as undecodable, published on error//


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
    motion: Motion,
    stream: str,
    k: int,
    *,
    frames: slice = slice(None),
    declare: bool = True,
    every: float | None = None,
) -> list[FrameBlock]:
    """The messages a producer sends for ``motion``: K frames each, all channels, t = i / rate.

    The first declares channels and rate (with ``declare``), and with ``every`` also
    the first after each ``every`` seconds of frames, as ``motiond replay`` does.
    """
    data = motion.frames[frames].astype(np.float32)
    out = []
    declare_at = 0.0
    for seq, i in enumerate(range(0, len(data), k)):
        first = declare and (seq == 0 or (every is not None and i >= declare_at))
        if first and every is not None:
            declare_at = i + every * motion.frame_rate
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
        for b in blocks_of(
            load_motion(paths[i % len(paths)]), f"replay-{i}", k, every=REDECLARE_SECONDS
        )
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
    # (up to cubic in the latents) and their normalisation amplify that to ~2e-6 of
    # a typical distance, and to ~1e-5 absolute on a window whose log-invariants sit
    # near their floor (seen: 1.4e-5 on a distance of 0.85 among distances up to 5):
    # the noise is absolute, on the scale of the largest distances, as for margins.
    distances = [w.distance for w in want]
    np.testing.assert_allclose(
        [p["distance"] for p in got], distances, rtol=1e-5, atol=1e-5 * max(distances)
    )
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
    # The label's onset, in the same producer clock as t_end.
    assert all(w.since is not None for w in want)
    np.testing.assert_allclose(
        [p["since"] - p["t_end"] for p in got],
        [w.since - w.time_end for w in want if w.since is not None],
        atol=1e-6,
    )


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

    def rss_kib(self) -> int:
        """The process's resident memory (``VmRSS`` of ``/proc/PID/status``), in KiB."""
        with open(f"/proc/{self.proc.pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        raise AssertionError(f"no VmRSS for process {self.proc.pid}")
