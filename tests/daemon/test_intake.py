"""How received messages become batches, and what each stream declared, without sockets.

:class:`Feed` drives an :class:`Intake` and its pipeline in the order the server
does (``add`` each message of a batch, flushing when asked; reject the non-finite
blocks; one ``Pipeline.process`` call; ``settle``) and counts what the server's
metrics count: rejected messages by reason, frames taken, gaps, restarts.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from daemon_helpers import make_config

from motiond.daemon.build import build_pipeline
from motiond.daemon.intake import Batch, Declaration, Intake
from motiond.daemon.protocol import encode_ingest, reject_non_finite
from motiond.models.motion import Motion
from motiond.models.recogniser import load_recogniser

pytestmark = pytest.mark.data


class Feed:
    """An intake fed as the server feeds it, with the counts of the server's metrics."""

    def __init__(
        self, bundle: Path, clock: Callable[[], float] = time.monotonic, **overrides: Any
    ) -> None:
        self.config = make_config(bundle, http_bind="", **overrides)
        self.clock = clock
        config = self.config
        self.intake = Intake(
            build_pipeline(config, clock=clock),
            max_frames=config.max_frames_per_message,
            max_bytes=config.max_message_bytes,
            ttl=config.stream_ttl_seconds,
        )
        #: Rejected messages by reason (motiond_messages_rejected_total).
        self.rejected: Counter[str] = Counter()
        #: Frames of the messages the pipeline took (motiond_frames_received_total).
        self.frames = 0
        #: Sequence gaps (motiond_stream_gaps_total).
        self.gaps = 0
        #: Producers' new runs by reason (motiond_stream_restarts_total).
        self.restarts: Counter[str] = Counter()

    def receive(self, messages: list[bytes]) -> None:
        """One received batch of ``messages``, as the loop takes them."""
        batch = Batch()
        for raw in messages:
            batch = self.intake.add(batch, raw, time.perf_counter(), self.process)
        self.process(batch)

    def process(self, batch: Batch) -> None:
        """What the server does with a batch, without publishing it."""
        self.rejected.update(err.reason for err in batch.rejected)
        blocks, non_finite = reject_non_finite(batch.blocks)
        self.rejected.update(err.reason for err in non_finite)
        if blocks:
            _, _, stats = self.intake.pipeline.process(blocks, now=self.clock())
            self.rejected.update(stats.rejected)
            self.frames += stats.frames
            self.gaps += stats.gaps
            self.restarts.update(stats.restarts)
            self.intake.settle(batch, blocks, stats)

    def reload(self) -> None:
        """What a reload does: load, smoke-test, swap."""
        self.intake.swap(build_pipeline(self.config, clock=self.clock), self.clock())


def with_nan(stream: str, seq: int, frames: np.ndarray) -> bytes:
    """An ingest message whose frames hold a NaN (encode_ingest refuses to make one)."""
    bad = frames.copy()
    bad[-1, 3] = np.nan
    return msgpack.packb({"v": 1, "stream": stream, "seq": seq, "t": 0.0, "frames": bad.tobytes()})


def golf_declared(motions: dict[str, Motion]) -> tuple[np.ndarray, bytes]:
    """Golf's frames (all 62 channels), and stream s's first message, which declares them."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    return full, encode_ingest("s", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)


def test_a_declaration_inside_a_batch_sets_the_width_of_what_follows(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """One received batch: declare 62 channels, then send undeclared 62-value frames; and a
    stream that keeps the model's 50 beside it."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    feed = Feed(tiny_bundle)
    batch = []
    for i in range(30):
        first = {"channels": list(golf.channels), "rate": 120.0} if i == 0 else {}
        for stream, frames in (
            ("wide", full[i : i + 1]),
            ("narrow", full[i : i + 1, model_cols]),
        ):
            batch.append(
                encode_ingest(stream, i, i / 120, frames, **(first if stream == "wide" else {}))
            )
    feed.receive(batch)
    assert feed.rejected["wrong_size"] == 0
    assert feed.frames == 60
    assert feed.intake.pipeline.width("wide") == 62
    assert feed.intake.pipeline.width("narrow") == 50


def test_a_refused_declaration_is_not_remembered_for_reloads(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """A message that re-declares channels but holds NaN is refused as a whole: what the
    stream declared before is what a reload re-declares."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    feed = Feed(tiny_bundle)
    first = encode_ingest("s", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)
    feed.receive([first])
    bad = full[1:2].copy()
    bad[0, 3] = np.nan
    renamed = list(reversed(golf.channels))
    second = msgpack.packb(
        {
            "v": 1,
            "stream": "s",
            "seq": 1,
            "t": 1 / 120,
            "frames": np.ascontiguousarray(bad[:, ::-1]).tobytes(),
            "channels": renamed,
            "rate": 100.0,
        }
    )
    other = encode_ingest("t", 0, 0.0, full[:1], channels=list(golf.channels), rate=120.0)
    # With another stream's good message in the same batch, the pipeline runs.
    feed.receive([second, other])
    assert feed.rejected["non_finite"] == 1
    assert feed.intake.declared["t"].channels == tuple(golf.channels)
    declared = feed.intake.declared["s"]
    assert declared.channels == tuple(golf.channels)
    assert declared.rate == 120.0


def test_a_refused_first_message_after_a_reload_keeps_the_declaration(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    full, first = golf_declared(motions)
    feed = Feed(tiny_bundle)
    feed.receive([first])
    feed.reload()
    # The stream's first message to the new model is refused, then it goes on sending
    # its 62 declared values per frame, as it would after any hiccup.
    feed.receive([with_nan("s", 1, full[1:2])])
    feed.receive([encode_ingest("s", i, i / 120, full[i : i + 1]) for i in range(2, 6)])
    assert feed.rejected["non_finite"] == 1
    assert feed.rejected["wrong_size"] == 0
    assert feed.intake.pipeline.width("s") == 62
    assert not feed.intake.carried  # held again: nothing more to carry


def test_a_declaration_after_a_reload_is_what_the_streams_next_messages_get(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    model_channels = list(load_recogniser(tiny_bundle).channels)
    reordered = model_channels[::-1]  # as many as the model's: no flush splits the batch
    frames = golf.frames[:, [golf.channels.index(c) for c in reordered]].astype(np.float32)
    feed = Feed(tiny_bundle)
    first = encode_ingest("s", 0, 0.0, frames[:1], channels=reordered, rate=120.0)
    feed.receive([first])
    feed.reload()
    # One batch: a new rate declared, then a message that declares nothing.
    feed.receive(
        [
            encode_ingest("s", 1, 0.01, frames[1:2], rate=100.0),
            encode_ingest("s", 2, 0.02, frames[2:3]),
        ]
    )
    held = feed.intake.pipeline._streams["s"]
    assert (held.rate, held.next_seq) == (100.0, 3)
    assert feed.intake.declared["s"] == Declaration(tuple(reordered), 100.0)
    assert feed.gaps == 0


def test_a_rejected_copy_does_not_hide_the_accepted_declaration(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    full, first = golf_declared(motions)
    feed = Feed(tiny_bundle)
    feed.receive([first, first])  # a retransmission: the copy is out_of_order
    assert feed.rejected["out_of_order"] == 1
    assert feed.intake.declared["s"].channels == tuple(motions["golf"].channels)
    feed.reload()
    feed.receive([encode_ingest("s", 1, 1 / 120, full[1:2])])
    assert feed.rejected["wrong_size"] == 0
    assert feed.intake.pipeline.width("s") == 62


def test_declarations_not_claimed_within_the_ttl_after_a_reload_are_dropped(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    clock = [100.0]
    feed = Feed(tiny_bundle, lambda: clock[0], stream_ttl_seconds=5.0)
    for stream in ("back", "gone"):
        declare = {"channels": list(golf.channels), "rate": 120.0}
        feed.receive([encode_ingest(stream, 0, 0.0, full[:1], **declare)])
    feed.reload()
    assert set(feed.intake.carried) == {"back", "gone"}
    clock[0] = 104.0
    feed.receive([encode_ingest("back", 1, 1 / 120, full[1:2])])
    feed.intake.evict(clock[0])
    assert set(feed.intake.carried) == {"gone"}  # within the TTL: still carried
    clock[0] = 105.5
    feed.intake.evict(clock[0])
    assert feed.intake.carried == {}
    assert set(feed.intake.declared) == {"back"}
    feed.receive([encode_ingest("gone", 1, 1 / 120, full[1:2])])
    assert feed.rejected["wrong_size"] == 1


def test_add_flushes_the_batch_before_a_message_whose_width_a_declaration_decides(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """Only a stream whose declared width differs from the pipeline's makes a flush, and only
    at that stream's next message; the message then goes into a new batch."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    feed = Feed(tiny_bundle)
    flushed: list[int] = []

    def flush(batch: Batch) -> None:
        flushed.append(batch.messages)
        feed.process(batch)

    declare = {"channels": list(golf.channels), "rate": 120.0}
    batch = feed.intake.add(Batch(), encode_ingest("s", 0, 0.0, full[:1], **declare), 0.0, flush)
    batch = feed.intake.add(batch, encode_ingest("n", 0, 0.0, full[:1, model_cols]), 0.0, flush)
    batch = feed.intake.add(batch, encode_ingest("n", 1, 0.1, full[1:2, model_cols]), 0.0, flush)
    assert flushed == []
    assert (batch.messages, batch.frames, len(batch.blocks)) == (3, 3, 3)
    after = feed.intake.add(batch, encode_ingest("s", 1, 1 / 120, full[1:2]), 0.0, flush)
    assert flushed == [3]
    assert after is not batch
    assert (after.messages, len(after.blocks), after.rejected) == (1, 1, [])
    assert after.blocks[0].frames.shape == (1, 62)
    feed.process(after)
    assert feed.intake.declared["s"] == Declaration(tuple(golf.channels), 120.0)
    assert feed.rejected == Counter()


def test_a_restarted_producer_is_taken_again_with_its_new_declaration(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    """Stream s sent the model's 50 channels up to seq 400; its producer restarts and
    declares all 62 of the file at seq 0, followed by undeclared 62-value frames in the
    same received batch."""
    golf = motions["golf"]
    full = golf.frames.astype(np.float32)
    model_cols = [golf.channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    narrow = full[:, model_cols]
    feed = Feed(tiny_bundle)
    feed.receive(
        [encode_ingest("s", i, i / 120, narrow[i % 100 : i % 100 + 1]) for i in range(401)]
    )
    assert feed.intake.pipeline._streams["s"].next_seq == 401
    declare = {"channels": list(golf.channels), "rate": 120.0}
    run = [encode_ingest("s", 0, 90.0, full[:1], **declare)]
    run += [encode_ingest("s", i, 90 + i / 120, full[i : i + 1]) for i in range(1, 30)]
    feed.receive(run)
    assert feed.rejected == Counter()
    assert feed.restarts == Counter({"declared_seq0": 1})
    assert feed.frames == 401 + 30
    held = feed.intake.pipeline._streams["s"]
    assert (held.next_seq, held.width, held.t0) == (30, 62, 90.0)
    assert feed.intake.declared["s"] == Declaration(tuple(golf.channels), 120.0)
    # A copy of the new run's first message is a retransmission, still refused.
    feed.receive(run[:1])
    assert feed.rejected == Counter({"out_of_order": 1})
    assert feed.restarts == Counter({"declared_seq0": 1})


def test_a_bad_epoch_is_refused_and_leaves_the_stream_as_it_was(
    tiny_bundle: Path, motions: dict[str, Motion]
) -> None:
    full, _ = golf_declared(motions)
    model_cols = [motions["golf"].channels.index(c) for c in load_recogniser(tiny_bundle).channels]
    frames = full[:, model_cols]
    feed = Feed(tiny_bundle)
    feed.receive([encode_ingest("s", i, i / 120, frames[i : i + 1], epoch="a") for i in range(4)])
    bad: list[Any] = [1.5, True, None, "", "x" * 65, "a\nb", [1], {"run": 1}, b"a"]
    raws = []
    for epoch in bad:
        msg = {"v": 1, "stream": "s", "seq": 4, "t": 4 / 120, "frames": frames[4:5].tobytes()}
        raws.append(msgpack.packb({**msg, "epoch": epoch}, use_bin_type=True))
    feed.receive(raws[:2] + raws[3:])
    # nil is no epoch (as for channels and rate): seq 4 of the stream's run, taken.
    assert feed.rejected == Counter({"bad_type": len(bad) - 1})
    feed.receive(raws[2:3])
    assert feed.rejected == Counter({"bad_type": len(bad) - 1})
    held = feed.intake.pipeline._streams["s"]
    assert (held.next_seq, held.epoch) == (5, "a")
    assert feed.restarts == Counter()
    # The longest string and the widest integers are epochs.
    for seq, epoch in enumerate(("x" * 64, -(2**63), 2**64 - 1, "a"), start=5):
        feed.receive([encode_ingest("s", 0, seq / 120, frames[seq : seq + 1], epoch=epoch)])
    assert feed.restarts == Counter({"epoch": 4})
    assert feed.rejected == Counter({"bad_type": len(bad) - 1})
