"""Received messages into batches of frame blocks, and what each stream declared.

The daemon's first step (**decode**) without sockets: :class:`Intake` turns the
raw messages the server received together into one :class:`Batch` of
:class:`~motiond.daemon.protocol.FrameBlock` values for one
:meth:`Pipeline.process <motiond.daemon.pipeline.Pipeline.process>` call, and
keeps what each stream declared (its channels and rate), so that a reloaded
model, whose new pipeline holds no stream, reads the stream's later messages
as the old one did.

The server drives it like this, per batch::

    batch = Batch()
    for raw in received:
        batch = intake.add(batch, raw, arrival, flush)  # flush: the call below
    # flush(batch): count and publish batch.rejected, then
    blocks, non_finite = reject_non_finite(batch.blocks)
    preds, errors, stats = intake.pipeline.process(blocks)
    intake.settle(batch, blocks, stats)

and at a reload :meth:`Intake.swap`, once a second :meth:`Intake.evict`.

Rules the server relies on:

- A message that declares channels may change the width of its stream's later
  messages, or not (the pipeline may refuse it). Such a later message in the
  same batch is decoded only after the batch so far went through the pipeline:
  :meth:`~Intake.add` hands that batch to ``flush`` first and goes on in a new one.
- A declaration is kept once the pipeline took the message that made it
  (:meth:`~Intake.settle`); a refused one is not, and a refused retransmission
  of an accepted declaring message does not hide the accepted original.
- After a reload, a stream's kept declaration is added to its messages until
  the new pipeline holds the stream (a first message that is refused does not
  lose it). What a message declares itself replaces the carried part, for the
  stream's later messages too, in the same batch and after. Streams that do not
  come back within ``ttl`` seconds of the reload are forgotten.

Downstream of this module, :mod:`motiond.daemon.pipeline` windows, projects,
computes the invariants and classifies; :mod:`motiond.daemon.server` publishes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from functools import partial
from types import MappingProxyType

from motiond.daemon.pipeline import BatchStats, Pipeline
from motiond.daemon.protocol import WRONG_SIZE, FrameBlock, IngestError, decode_ingest

__all__ = ["Batch", "Declaration", "Intake"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Declaration:
    """What a stream declared: its channel names (in frame order) and its frame rate (Hz).

    None where the stream never declared it (the model's channels, the model's
    input rate).
    """

    channels: tuple[str, ...] | None
    rate: float | None


class _FlushFirst(Exception):
    """Decoding this message needs the state the batch so far will leave (see ``_width``)."""


@dataclass
class Batch:
    """Messages received together, decoded, waiting for one pipeline call.

    Attributes
    ----------
    messages : int
        Messages received into the batch, decoded or not.
    frames : int
        Frames of the decoded messages (the server caps a batch at
        ``batch_max_frames``).
    blocks : list of FrameBlock
        The decoded messages, in arrival order (finiteness not checked yet).
    rejected : list of IngestError
        The messages the decoder rejected.
    internal_errors : int
        Messages dropped by an unexpected exception in the decoder (a bug).
    arrival : dict of str to float
        ``perf_counter`` arrival of each stream's last message (for latency).
    """

    messages: int = 0
    frames: int = 0
    blocks: list[FrameBlock] = field(default_factory=list)
    rejected: list[IngestError] = field(default_factory=list)
    internal_errors: int = 0
    arrival: dict[str, float] = field(default_factory=dict)
    # blocks that declare channels or rate, and streams whose width they may change
    _declaring: list[FrameBlock] = field(default_factory=list, init=False, repr=False)
    _unsettled: set[str] = field(default_factory=set, init=False, repr=False)
    # streams whose blocks got the declarations carried over a reload
    _carried: set[str] = field(default_factory=set, init=False, repr=False)
    # decode_ingest's width callback, bound to this batch (made once, not per message)
    _width: Callable[[str], int] | None = field(default=None, init=False, repr=False)

    def __bool__(self) -> bool:
        return self.messages > 0

    def reject(self, error: IngestError) -> None:
        """Count a received message that was rejected before decoding (``error`` says why)."""
        self.messages += 1
        self.rejected.append(error)


class Intake:
    """Decode received messages into batches and keep each stream's declarations.

    Parameters
    ----------
    pipeline : Pipeline
        The pipeline the batches are for (replaced by :meth:`swap`).
    max_frames : int
        Most frames in one message (``max_frames_per_message``).
    max_bytes : int
        Largest message, in bytes (``max_message_bytes``).
    ttl : float
        Seconds after a reload during which a stream's declaration is carried
        (``stream_ttl_seconds``).
    log_exception : callable, optional
        ``log_exception(stage, message)``, called while handling an unexpected
        exception in the decoder (stage ``"message"``); default: log it.

    Attributes
    ----------
    declared : mapping of str to Declaration
        The declarations of the streams the pipeline took (read-only view).
    carried : mapping of str to Declaration
        The declarations carried over the last reload, for the streams the new
        pipeline does not hold yet (read-only view).
    """

    def __init__(
        self,
        pipeline: Pipeline,
        *,
        max_frames: int,
        max_bytes: int,
        ttl: float,
        log_exception: Callable[[str, str], None] | None = None,
    ) -> None:
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        self.ttl = ttl
        self._pipeline = pipeline
        self._log_exception = log_exception or _log_exception
        self._declared: dict[str, Declaration] = {}
        self._carry: dict[str, Declaration] = {}
        self._carry_until = 0.0

    @property
    def pipeline(self) -> Pipeline:
        """The pipeline the batches are for."""
        return self._pipeline

    @property
    def declared(self) -> Mapping[str, Declaration]:
        return MappingProxyType(self._declared)

    @property
    def carried(self) -> Mapping[str, Declaration]:
        return MappingProxyType(self._carry)

    # ------------------------------------------------------------ decode

    def add(
        self, batch: Batch, raw: bytes, arrival: float, flush: Callable[[Batch], None]
    ) -> Batch:
        """Decode one received message into ``batch``.

        Parameters
        ----------
        batch : Batch
            The batch being received.
        raw : bytes
            The message, as received (one ZeroMQ frame).
        arrival : float
            Its ``perf_counter`` arrival time.
        flush : callable
            ``flush(batch)`` runs a batch through the pipeline and
            :meth:`settle`. Called with the batch so far when this message
            cannot be decoded before (its width depends on a declaration
            earlier in the batch).

        Returns
        -------
        Batch
            ``batch``, or the new batch the message went into after a flush.
            A rejected message is counted in the batch, never raised.
        """
        for _ in range(2):
            if batch._width is None:
                # The pipeline's own width, unless a reload's carried declarations or a
                # declaration earlier in the batch need the checks of _width.
                batch._width = partial(self._width, batch) if self._carry else self._pipeline.width
            try:
                # Finiteness is checked once per batch (reject_non_finite), not per message.
                block = decode_ingest(
                    raw,
                    width=batch._width,
                    max_frames=self.max_frames,
                    max_bytes=self.max_bytes,
                    check_finite=False,
                )
            except _FlushFirst:
                flush(batch)
                batch = Batch()
                continue
            except IngestError as err:
                batch.reject(self._foreign(err))
                return batch
            except Exception:
                batch.messages += 1
                batch.internal_errors += 1
                self._log_exception("message", "unexpected error decoding a message; dropped")
                return batch
            # (A gap or a new rate inside one batch is the pipeline's to split.)
            if self._carry:
                block = self._redeclare(block, batch)
            batch.messages += 1
            if block.channels is not None or block.rate is not None:
                self._declares(block, batch)
            batch.blocks.append(block)
            batch.frames += block.frames.shape[0]
            batch.arrival[block.stream] = arrival
            return batch
        raise AssertionError("decode needed two flushes")  # pragma: no cover

    def _foreign(self, err: IngestError) -> IngestError:
        """``err``, or why its stream cannot open when it is the size error of such a stream.

        A stream's first message declares its channels; refused (another shard's, or
        beyond ``max_streams``), it leaves nothing declared, and its next messages would
        read as ``wrong_size``: the reason to report is the refusal's.
        """
        if err.reason != WRONG_SIZE or err.stream is None:
            return err
        refusal = self._pipeline.refusal(err.stream)
        if refusal is None:
            return err
        return IngestError(refusal[0], refusal[1], stream=err.stream, seq=err.seq)

    def _width(self, batch: Batch, stream: str) -> int:
        """Values per frame of ``stream``'s messages that declare no channels.

        A message declaring channels earlier in the batch may change the
        stream's width, or not (the pipeline may reject it): the pipeline
        must decide first, so the batch so far is processed (``_FlushFirst``).
        """
        if batch._unsettled and stream in batch._unsettled:
            raise _FlushFirst
        declared = self._carry.get(stream) if self._carry else None
        if declared is not None and declared.channels is not None:
            return len(declared.channels)
        return self._pipeline.width(stream)

    def _redeclare(self, block: FrameBlock, batch: Batch) -> FrameBlock:
        """A stream's message since a reload: what it declared before, added.

        The declaration is carried until the new pipeline holds the stream
        (:meth:`settle`): a first message it refuses must not lose it. What
        a message declares itself replaces the carried part, for the stream's
        later messages too.
        """
        old = self._carry.get(block.stream)
        if old is None:
            return block
        batch._carried.add(block.stream)
        new = Declaration(
            block.channels if block.channels is not None else old.channels,
            block.rate if block.rate is not None else old.rate,
        )
        if new != old:
            self._carry[block.stream] = new
        return replace(block, channels=new.channels, rate=new.rate)

    def _declares(self, block: FrameBlock, batch: Batch) -> None:
        """Note a block that declares channels or rate (it may change its stream's width)."""
        batch._declaring.append(block)
        if block.channels is not None and (
            block.stream in batch._unsettled
            or len(block.channels) != self._pipeline.width(block.stream)
        ):
            batch._unsettled.add(block.stream)
            batch._width = partial(self._width, batch)

    # ------------------------------------------------------------ settle

    def settle(self, batch: Batch, blocks: list[FrameBlock], stats: BatchStats) -> None:
        """Keep what the pipeline's call on ``batch`` decided about declarations.

        Parameters
        ----------
        batch : Batch
            The batch whose blocks went through the pipeline.
        blocks : list of FrameBlock
            The blocks passed to :meth:`Pipeline.process` (the batch's finite
            ones: the same objects).
        stats : BatchStats
            What that call returned; ``stats.refused`` indexes ``blocks``.
        """
        if batch._declaring:
            kept = {id(b) for b in blocks}
            refused = {id(b) for b in batch._declaring if id(b) not in kept}
            refused.update(id(blocks[i]) for i in stats.refused)
            self._remember(batch._declaring, refused)
        if batch._carried:
            held = set(self._pipeline.stream_ids())
            for stream in batch._carried & held:
                self._carry.pop(stream, None)

    def _remember(self, declaring: list[FrameBlock], refused: set[int]) -> None:
        """Keep the declarations the pipeline accepted (re-sent to a reloaded model).

        ``refused`` holds the ``id`` of each declaring block that was rejected: a
        rejected copy of an accepted message has the same stream and seq.
        """
        held: set[str] | None = None
        for block in declaring:
            if id(block) in refused:
                continue
            old = self._declared.get(block.stream)
            new = Declaration(
                block.channels if block.channels is not None else (old.channels if old else None),
                block.rate if block.rate is not None else (old.rate if old else None),
            )
            if new == old:
                continue
            if held is None:
                held = set(self._pipeline.stream_ids())
            if block.stream in held:
                self._declared[block.stream] = new
            else:
                self._declared.pop(block.stream, None)

    # ------------------------------------------------------ reload, evict

    def swap(self, pipeline: Pipeline, now: float) -> int:
        """Go on with ``pipeline`` (a reload's); returns how many declarations are carried.

        The new pipeline holds no stream: each one restarts its windows, and
        what it declared is added to its messages until the new pipeline holds
        it, or until ``now + ttl`` (:meth:`evict`).
        """
        self._pipeline = pipeline
        self._carry = dict(self._declared)
        self._carry_until = now + self.ttl
        return len(self._carry)

    def evict(self, now: float) -> list[str]:
        """Forget the pipeline's idle streams, and the carried declarations past their TTL.

        Returns
        -------
        list of str
            The streams the pipeline forgot (:meth:`Pipeline.evict_idle`).
        """
        gone = self._pipeline.evict_idle(now)
        self.forget(gone)
        if self._carry and now > self._carry_until:
            # Streams that did not come back within the TTL after a reload are gone.
            self.forget(self._carry)
            self._carry.clear()
        return gone

    def forget(self, streams: Iterable[str]) -> None:
        """Drop the declarations of ``streams`` (streams the pipeline no longer holds)."""
        for stream in streams:
            self._declared.pop(stream, None)


def _log_exception(stage: str, message: str) -> None:
    log.exception(message, extra={"event": "internal_error", "stage": stage})
