"""`motiond replay`: what it sends is the files' frames, stream by stream, in order."""

from __future__ import annotations

import re
import threading
import time
from typing import Any

import numpy as np
import pytest
import zmq

from motiond.cli import main
from motiond.daemon.protocol import FrameBlock, decode_ingest, shard_of
from motiond.daemon.replay import DeliveryError, ReplayStats, format_stats, replay
from motiond.errors import ConfigError
from motiond.io.loader import load_motion
from motiond.models.motion import Motion

WAIT_MS = 3000


@pytest.fixture
def pull(bind) -> tuple[zmq.Socket[Any], str]:
    return bind(zmq.PULL)


def run_in_thread(**kwargs: Any) -> tuple[threading.Thread, dict[str, Any]]:
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["stats"] = replay(**kwargs)
        except Exception as err:  # reported by the test
            result["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, result


def receive_all(sock: zmq.Socket[Any], thread: threading.Thread, width: int) -> list[FrameBlock]:
    blocks = []
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline:
        if sock.poll(50):
            blocks.append(decode_ingest(sock.recv(), width=lambda s: width, max_frames=4096))
        elif not thread.is_alive() and not sock.poll(200):
            break  # the sender is done and nothing more is in flight
    return blocks


def by_stream(blocks: list[FrameBlock]) -> dict[str, list[FrameBlock]]:
    out: dict[str, list[FrameBlock]] = {}
    for b in blocks:
        out.setdefault(b.stream, []).append(b)
    return out


@pytest.mark.data
def test_replays_a_cmu_file_as_three_streams(cmu_dir, pull) -> None:
    sock, address = pull
    path = cmu_dir / "35" / "35_01.amc"
    motion = load_motion(path)
    thread, result = run_in_thread(
        sources=[path], to=address, streams=3, rate="max", frames_per_message=16
    )
    blocks = receive_all(sock, thread, len(motion.channels))
    thread.join(5)
    assert "error" not in result, result.get("error")
    stats: ReplayStats = result["stats"]
    streams = by_stream(blocks)
    assert sorted(streams) == ["replay-0", "replay-1", "replay-2"]
    expected = motion.frames.astype(np.float32)
    for stream_blocks in streams.values():
        assert [b.seq for b in stream_blocks] == list(range(len(stream_blocks)))
        # The first message declares, and the first after each further second (120 frames).
        declaring = [b.seq for b in stream_blocks if b.channels is not None]
        assert declaring == [0, 8, 16]  # frames 0, 128, 256
        for b in stream_blocks:
            if b.seq in declaring:
                assert b.channels == motion.channels
                assert b.rate == 120.0
            else:
                assert b.channels is None
                assert b.rate is None
        assert all(b.n_frames == 16 for b in stream_blocks[:-1])
        np.testing.assert_array_equal(np.concatenate([b.frames for b in stream_blocks]), expected)
        # t is each message's first frame time on the file's 120 Hz clock.
        starts = np.cumsum([0] + [b.n_frames for b in stream_blocks[:-1]])
        times = np.array([b.time for b in stream_blocks])
        np.testing.assert_allclose(times - times[0], starts / 120.0, atol=1e-6)
    assert stats.messages == len(blocks) == 3 * 23  # ceil(358 / 16) per stream
    assert stats.frames == 3 * 358
    assert stats.streams == 3
    assert "3 streams, 69 messages, 1074 frames" in format_stats(stats)


def short_motion(frames: int = 20, rate: float = 100.0) -> Motion:
    values = np.arange(frames * 2, dtype=float).reshape(frames, 2)
    return Motion(values, ("root.tx", "root.ty"), rate, source="synthetic")


def test_realtime_pacing_interleaves_streams(pull) -> None:
    sock, address = pull
    thread, result = run_in_thread(
        sources=[short_motion()], to=address, streams=2, rate="realtime", frames_per_message=5
    )
    blocks = receive_all(sock, thread, 2)
    thread.join(5)
    stats: ReplayStats = result["stats"]
    # The last of 20 frames at 100 Hz is due at 0.19 s (plus the second stream's stagger).
    assert 0.15 <= stats.seconds < 1.0
    assert [b.stream for b in blocks] == ["replay-0", "replay-1"] * 4
    assert stats.frames == 40


def test_every_message_of_a_replay_carries_its_epoch(pull) -> None:
    """One epoch per replay, on every message of every stream: a daemon tells a second
    replay from the first by it (their seq numbers are the same)."""
    sock, address = pull
    epochs = []
    for given in (None, None, "run-7"):
        thread, result = run_in_thread(
            sources=[short_motion()],
            to=address,
            streams=2,
            rate="max",
            frames_per_message=5,
            epoch=given,
        )
        blocks = receive_all(sock, thread, 2)
        thread.join(5)
        assert "error" not in result, result.get("error")
        assert len(blocks) == 8
        assert [b.seq for b in blocks if b.stream == "replay-0"] == [0, 1, 2, 3]
        assert len({b.epoch for b in blocks}) == 1
        epochs.append(blocks[0].epoch)
    first, second, given = epochs
    assert isinstance(first, str)
    assert re.fullmatch("[0-9a-f]{16}", first)
    assert first != second
    assert given == "run-7"


def test_streams_go_to_their_shard(bind, pull) -> None:
    first, a = pull
    second, b = bind(zmq.PULL)
    thread, result = run_in_thread(
        sources=[short_motion()], to=[a, b], streams=8, rate="max", frames_per_message=5
    )
    got = [by_stream(receive_all(sock, thread, 2)) for sock in (first, second)]
    thread.join(5)
    second.close()
    assert "error" not in result, result.get("error")
    ids = [f"replay-{i}" for i in range(8)]
    for shard in (0, 1):
        assert sorted(got[shard]) == sorted(s for s in ids if shard_of(s, 2) == shard)
        assert all(len(blocks) == 4 for blocks in got[shard].values())  # 20 frames, 5 each
    assert min(len(got[0]), len(got[1])) > 0  # these ids fall on both shards


def test_loop_runs_for_the_duration(pull) -> None:
    sock, address = pull
    thread, result = run_in_thread(
        sources=[short_motion(10)],
        to=address,
        rate="realtime",
        frames_per_message=2,
        loop=True,
        duration=0.3,
    )
    blocks = receive_all(sock, thread, 2)
    thread.join(5)
    assert result["stats"].frames == sum(b.n_frames for b in blocks)
    frames = np.concatenate([b.frames for b in blocks])
    assert 25 <= len(frames) <= 32  # about 30 frames at 100 Hz, past the file's 10
    np.testing.assert_array_equal(frames[10:20], frames[:10])
    assert [b.seq for b in blocks] == list(range(len(blocks)))


def test_gives_up_when_nobody_takes_messages(context) -> None:
    # Nobody listens: PUSH queues up to its high-water mark (1000), then blocks.
    gone = context.socket(zmq.PULL)
    port = gone.bind_to_random_port("tcp://127.0.0.1")
    gone.close(linger=0)
    start = time.monotonic()
    with pytest.raises(DeliveryError, match="no receiver at"):
        replay(
            [short_motion(1500)],
            f"tcp://127.0.0.1:{port}",
            rate="max",
            send_timeout=0.2,
            context=context,
        )
    assert time.monotonic() - start < 3


def test_argument_errors() -> None:
    with pytest.raises(ConfigError, match="at least one"):
        replay([], "tcp://127.0.0.1:1")
    with pytest.raises(ConfigError, match="stream prefix"):
        replay([short_motion()], "tcp://127.0.0.1:1", stream_prefix="a/b")
    with pytest.raises(ConfigError, match="rate"):
        replay([short_motion()], "tcp://127.0.0.1:1", rate="fast")
    with pytest.raises(ConfigError, match="at least one endpoint"):
        replay([short_motion()], [])
    with pytest.raises(ConfigError, match=r"epoch must be 1\.\.64 printable characters"):
        replay([short_motion()], "tcp://127.0.0.1:1", epoch="")


@pytest.mark.data
def test_cli(cmu_dir, pull, capsys) -> None:
    sock, address = pull
    path = str(cmu_dir / "35" / "35_01.amc")
    args = ["replay", path, "--to", address, "--rate", "max", "--frames-per-message", "100"]
    assert main([*args, "--stream-prefix", "cam"]) == 0
    assert "replay: 1 streams, 4 messages, 358 frames" in capsys.readouterr().out
    assert sock.poll(WAIT_MS)
    first = decode_ingest(sock.recv(), width=lambda s: 0, max_frames=100)
    assert first.stream == "cam0"
    assert main([*args, "--curve-server-key", path]) == 2
    assert "give both or neither" in capsys.readouterr().err
