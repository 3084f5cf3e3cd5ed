"""The streaming recogniser without sockets: decoded frame blocks in, predictions out.

One :meth:`Pipeline.process` call takes every block that arrived together
and runs the stages over all their streams at once:

1. **admit**: per block, the stream's state (a slot) is found or created
   (refused beyond ``max_streams``); sequence numbers are checked
   (duplicates and older messages are dropped, a gap resets the stream's
   windows; a producer's new run, a new ``epoch`` or a declaring ``seq`` 0,
   starts the stream over); declared channels are mapped onto the model's
   order and a declared rate opens a resampler.
2. **preprocess**: all frames of all streams go through one
   :class:`~motiond.models.multistream.MultiStreamPreprocessor` call.
3. **project**: the completed feature frames of all streams are projected in
   one onnxruntime call (chunked at ``batch_max_frames``).
4. **window**: :class:`~motiond.models.recognition.WindowAccumulator` adds
   each latent frame in O(1) and returns the windows completed.
5. **classify**: descriptors of the completed windows, matched against the
   prototypes in one product.
6. **publish**: the published-label rule (:mod:`motiond.models.decoding`:
   majority of the last k windows, hysteresis, or a forward filter with a
   switching cost) over each stream's window scores, ``every`` or
   ``change`` publishing, and :class:`Prediction` values.

A rejected block never changes any stream's state: every check happens
before anything is written. ``motiond evaluate`` and ``motiond replay``-
driven tests use this class directly; ``motiond serve`` wraps it in sockets
(:mod:`motiond.daemon.server`), after :mod:`motiond.daemon.intake` decoded the
blocks, and builds it with :func:`motiond.daemon.build.build_pipeline`.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from motiond.daemon.events import ErrorEvent, Prediction
from motiond.daemon.protocol import (
    CHANNELS_MISMATCH,
    OUT_OF_ORDER,
    RATE_UNSUPPORTED,
    RESTART_DECLARED_SEQ0,
    RESTART_EPOCH,
    TOO_MANY_STREAMS,
    WRONG_SHARD,
    WRONG_SIZE,
    FrameBlock,
    shard_of,
)
from motiond.errors import ConfigError, SpecError
from motiond.models.decoding import (
    RULES,
    DecoderState,
    LabelRule,
    rule_from_dict,
    window_log_scores,
)
from motiond.models.matching import UNKNOWN
from motiond.models.multistream import MultiStreamPreprocessor
from motiond.models.recogniser import Recogniser
from motiond.models.recognition import (
    WindowAccumulator,
    WindowSums,
    window_descriptors,
    window_invariants,
)
from motiond.models.resample import StreamResampler
from motiond.types import FloatArray, IntArray

__all__ = ["MAX_STREAM_RATE", "MIN_STREAM_RATE", "BatchStats", "Pipeline", "PipelineSettings"]

#: Stream frame rates accepted (Hz). Below the lower bound a 1 s window holds
#: too few poses to describe; above the upper one the resampler's history per
#: stream (its memory) grows past what a shared daemon should hold for a client.
MIN_STREAM_RATE = 10.0
MAX_STREAM_RATE = 1000.0
# Distinct declared channel lists whose column maps are kept.
_COLUMN_MAPS = 256


@dataclass(frozen=True)
class PipelineSettings:
    """Processing settings (``motiond serve`` fills them from its config).

    Attributes
    ----------
    window, hop : int or None
        Window and hop in preprocessed frames; None: the bundle's.
    rule : str or None
        The published-label rule, one of :data:`~motiond.models.decoding.RULES`;
        None: the bundle's (``majority`` for bundles that name none).
    smoothing : int or None
        Windows of the ``majority`` rule (1: each window's own label); None:
        the bundle's.
    hysteresis_margin : float or None
        Lead (log-score) of the ``hysteresis`` rule; None: the bundle's.
    hysteresis_windows : int or None
        Windows in a row the ``hysteresis`` rule's challenger must lead;
        None: the bundle's.
    switch_cost : float or None
        Switching cost (log-score) of the ``forward`` rule; None: the bundle's.
    onset_margin : float or None
        The lead (log-score) of the window that opens a stream's first
        class (:class:`~motiond.models.decoding.OnsetRule`; 0: the first
        window's label); None: the bundle's.
    publish_mode : str
        ``"every"`` window, or only on ``"change"`` of the published label.
    top_k : int
        Classes listed in each prediction.
    rejection : bool
        Apply the bundle's per-class thresholds (``unknown`` beyond them).
    max_streams : int
        Streams held at once; new streams beyond it are refused.
    stream_ttl : float
        Seconds without a message after which a stream is evicted.
    batch_max_frames : int
        Most feature frames per onnxruntime call.
    shard_index, shard_count : int
        This daemon is shard ``shard_index`` of ``shard_count`` sharing the
        streams: messages of streams it does not hold whose
        :func:`~motiond.daemon.protocol.shard_of` is another are refused
        (:meth:`Pipeline.refusal`; 1: take every stream).
    """

    window: int | None = None
    hop: int | None = None
    smoothing: int | None = None
    rule: str | None = None
    hysteresis_margin: float | None = None
    hysteresis_windows: int | None = None
    switch_cost: float | None = None
    onset_margin: float | None = None
    publish_mode: str = "every"
    top_k: int = 3
    rejection: bool = True
    max_streams: int = 10000
    stream_ttl: float = 60.0
    batch_max_frames: int = 4096
    shard_index: int = 0
    shard_count: int = 1

    def __post_init__(self) -> None:
        if self.rule is not None and self.rule not in RULES:
            raise ConfigError(f"rule must be one of {RULES}, got {self.rule!r}")
        for name in ("hysteresis_margin", "switch_cost", "onset_margin"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.publish_mode not in ("every", "change"):
            raise ConfigError(
                f"publish_mode must be 'every' or 'change', got {self.publish_mode!r}"
            )
        for name in ("smoothing", "hysteresis_windows", "top_k", "max_streams", "batch_max_frames"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.stream_ttl <= 0:
            raise ConfigError(f"stream_ttl must be > 0 seconds, got {self.stream_ttl!r}")
        if self.shard_count < 1 or not 0 <= self.shard_index < self.shard_count:
            raise ConfigError(
                f"shard_index must be in 0..shard_count - 1 and shard_count >= 1, got "
                f"{self.shard_index!r} of {self.shard_count!r}"
            )


@dataclass
class BatchStats:
    """What one :meth:`Pipeline.process` call did (the server turns it into metrics).

    Attributes
    ----------
    messages, frames : int
        Blocks and raw frames accepted.
    rejected : Counter of reason -> (messages, frames)
    windows : int
        Windows classified.
    labels : Counter of published label -> count
    gaps : int
        Streams whose windows were reset by a sequence gap.
    restarts : Counter of reason -> count
        Streams started over because their producer began a new run, by
        reason (one of :data:`~motiond.daemon.protocol.RESTART_REASONS`).
    inference_seconds : list of float
        Wall time of each onnxruntime call.
    inference_frames : list of int
        Frames of each onnxruntime call.
    new_streams, refused_streams : int
    refused : list of int
        Indices into the blocks of those rejected, in order (one per error).
    """

    messages: int = 0
    frames: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    rejected_frames: Counter[str] = field(default_factory=Counter)
    windows: int = 0
    labels: Counter[str] = field(default_factory=Counter)
    gaps: int = 0
    restarts: Counter[str] = field(default_factory=Counter)
    inference_seconds: list[float] = field(default_factory=list)
    inference_frames: list[int] = field(default_factory=list)
    new_streams: int = 0
    refused_streams: int = 0
    refused: list[int] = field(default_factory=list)


@dataclass
class _Stream:
    slot: int
    next_seq: int
    rate: float
    columns: IntArray | None  # declared channel order -> model order; None: model order
    width: int
    t0: float  # producer time of the stream's (or the last reset's) first frame
    epoch: str | int | None = None  # the producer's run, as its messages name it
    # The message with seq 0 that began the run, if it declared: a copy of it is a
    # duplicate, not a new run (_new_run).
    first: _First | None = None
    out_seq: int = 0
    last_seen: float = 0.0
    decoder: DecoderState | None = None  # the published-label rule's state, from the first window
    # What a subscriber holds: a new stream's label is unknown (publish_mode "change"
    # sends its first class, not the opening's unknown); None after a restart, so
    # that the next window's label is sent whatever it is.
    published: str | None = UNKNOWN
    since: float | None = None  # time_end of the window that first published `published`


@dataclass(frozen=True)
class _First:
    """What identifies a run's declaring first message: its ``t``, declaration and frames.

    The frames by shape and digest: a stream keeps this for as long as it is
    held, and a message may be megabytes.
    """

    time: float
    channels: tuple[str, ...] | None
    rate: float | None
    shape: tuple[int, ...]
    digest: bytes

    @classmethod
    def of(cls, block: FrameBlock) -> _First | None:
        """The block's identity if it may begin a run by itself (seq 0, declaring), else None."""
        if block.seq != 0 or (block.channels is None and block.rate is None):
            return None
        data = np.ascontiguousarray(block.frames).data
        digest = hashlib.blake2b(data, digest_size=16).digest()
        return cls(block.time, block.channels, block.rate, block.frames.shape, digest)


class Pipeline:
    """Many streams of raw frames in, window predictions out.

    Parameters
    ----------
    model : Recogniser
    settings : PipelineSettings
    clock : callable
        Monotonic seconds (for the idle TTL); injectable for tests.
    """

    def __init__(
        self,
        model: Recogniser,
        settings: PipelineSettings | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.model = model
        self.settings = settings or PipelineSettings()
        self.clock = clock
        spec = model.spec
        self.window = int(self.settings.window or spec.window)
        self.hop = int(self.settings.hop or spec.hop)
        if self.window != spec.window:
            raise ConfigError(
                f"the bundle's prototypes describe windows of {spec.window} frames; a window "
                f"of {self.window} frames would compare unlike with like (retrain with that window)"
            )
        if self.hop < 1:
            raise ConfigError(f"hop must be >= 1 frame, got {self.hop}")
        if self.hop > self.window:
            raise ConfigError(
                f"a hop of {self.hop} frames is longer than the bundle's window of "
                f"{self.window} frames: frames between windows would never be classified; "
                "use a hop <= the window"
            )
        self.rule: LabelRule = _label_rule(self.settings, model)
        # The decoder's states: the classes, then unknown (motiond.models.decoding).
        self._states: tuple[str, ...] = (*model.classes, UNKNOWN)
        # Per class, the latent space whose invariants a prediction of it reports.
        self._space_index: IntArray = np.array(
            [self._space_of(c) for c in model.classes], dtype=np.intp
        )
        self._prep = MultiStreamPreprocessor(model.preprocessor, normalize=False)
        self._acc = WindowAccumulator(
            self.window,
            self.hop,
            len(model.spaces),
            model.n_latent,
            n_extras=spec.n_extras,
            rule=spec.rule,
        )
        self._streams: dict[str, _Stream] = {}
        self._free: list[int] = []
        self._next_slot = 0
        self._slot_stream: dict[int, str] = {}
        self._column_maps: dict[tuple[str, ...], IntArray | None] = {}

    # ------------------------------------------------------------------ streams

    @property
    def n_streams(self) -> int:
        """Streams currently held."""
        return len(self._streams)

    def stream_ids(self) -> list[str]:
        """Ids of the streams currently held."""
        return list(self._streams)

    def width(self, stream: str) -> int:
        """Values per frame expected from ``stream`` (for :func:`decode_ingest`)."""
        st = self._streams.get(stream)
        return st.width if st is not None else len(self.model.channels)

    def _columns(self, block: FrameBlock) -> IntArray | None:
        assert block.channels is not None
        # Streams declaring the same channels share one column map, so a batch of
        # them is reordered by one selection (_Parts.model_order).
        if block.channels in self._column_maps:
            return self._column_maps[block.channels]
        cols = self._column_map(block.channels)
        if len(self._column_maps) >= _COLUMN_MAPS:
            self._column_maps.clear()  # a bound on what clients can make us keep
        self._column_maps[block.channels] = cols
        return cols

    def _column_map(self, channels: tuple[str, ...]) -> IntArray | None:
        index = {c: i for i, c in enumerate(channels)}
        missing = [c for c in self.model.channels if c not in index]
        if missing:
            raise _Reject(
                CHANNELS_MISMATCH,
                f"the stream's channels lack {len(missing)} of the model's channels "
                f"(first: {missing[:3]}); send every channel listed in the bundle's manifest",
            )
        cols = np.array([index[c] for c in self.model.channels], dtype=np.intp)
        if len(channels) == len(cols) and (cols == np.arange(len(cols))).all():
            return None
        return cols

    def refusal(self, stream: str) -> tuple[str, str] | None:
        """Why a message of ``stream`` cannot open it: ``(reason, detail)``, or None.

        ``wrong_shard`` for another shard's stream, ``too_many_streams`` while
        ``max_streams`` are held; None for streams held here. The server also
        asks it for a message it could not decode, whose stream may be one of
        these: refused, it declared nothing, and its next messages would read
        as ``wrong_size``.
        """
        if stream in self._streams:
            return None
        shards = self.settings.shard_count
        if shards > 1:
            home = shard_of(stream, shards)
            if home != self.settings.shard_index:
                return WRONG_SHARD, (
                    f"stream {stream!r} belongs to shard {home} of {shards} (CRC-32 of its id "
                    f"mod {shards}); this daemon is shard {self.settings.shard_index}: send it "
                    "there"
                )
        if len(self._streams) >= self.settings.max_streams:
            return TOO_MANY_STREAMS, (
                f"the daemon holds {len(self._streams)} streams (max_streams); "
                "stop idle producers or raise max_streams"
            )
        return None

    def _open(self, stream: str, block: FrameBlock, now: float) -> _Stream:
        refusal = self.refusal(stream)
        if refusal is not None:
            raise _Reject(*refusal)
        rate = float(block.rate) if block.rate is not None else self.model.input_rate
        columns = self._columns(block) if block.channels is not None else None
        self._check_rate(rate)
        slot = self._free.pop() if self._free else self._take_slot()
        self._prep.open(slot, rate)
        self._acc.reset(slot)
        width = len(block.channels) if block.channels is not None else len(self.model.channels)
        st = _Stream(
            slot,
            block.seq,
            rate,
            columns,
            width,
            block.time,
            epoch=block.epoch,
            first=_First.of(block),
            last_seen=now,
        )
        self._streams[stream] = st
        self._slot_stream[slot] = stream
        return st

    def _check_rate(self, rate: float) -> None:
        if not MIN_STREAM_RATE <= rate <= MAX_STREAM_RATE:
            raise _Reject(
                RATE_UNSUPPORTED,
                f"a stream rate of {rate:g} Hz is outside {MIN_STREAM_RATE:g}..{MAX_STREAM_RATE:g} "
                f"Hz; send frames at a rate in that range (the model runs at {self.model.rate:g})",
            )
        try:
            StreamResampler(rate, self.model.rate, 1)
        except SpecError as exc:
            raise _Reject(RATE_UNSUPPORTED, f"cannot resample {rate:g} Hz: {exc}") from exc

    def _take_slot(self) -> int:
        slot = self._next_slot
        self._next_slot += 1
        return slot

    def _restart(self, st: _Stream, block: FrameBlock) -> None:
        """Forget a stream's windows (a gap, a new declaration, or a producer's new run)."""
        self._prep.close(st.slot)
        self._prep.open(st.slot, st.rate)
        self._acc.reset(st.slot)
        st.t0 = block.time
        st.decoder = None
        # The published label's run starts over too: its onset would be on the old clock.
        st.published = None
        st.since = None

    def close(self, stream: str) -> None:
        """Drop a stream and free its slot."""
        st = self._streams.pop(stream, None)
        if st is not None:
            self._prep.close(st.slot)
            del self._slot_stream[st.slot]
            self._free.append(st.slot)

    def evict_idle(self, now: float | None = None) -> list[str]:
        """Close streams idle for longer than ``stream_ttl``; return their ids."""
        t = self.clock() if now is None else now
        old = [s for s, st in self._streams.items() if t - st.last_seen > self.settings.stream_ttl]
        for s in old:
            self.close(s)
        return old

    # ------------------------------------------------------------------ batch

    @staticmethod
    def _new_run(st: _Stream, block: FrameBlock) -> tuple[str, _First | None] | None:
        """Whether ``block`` begins a new run of its producer on the existing stream ``st``.

        The rule of ``docs/protocol.md``: (a) an ``epoch`` other than the
        stream's; (b) without an ``epoch``, ``seq`` 0 with ``channels`` or
        ``rate`` declared, unless the message is a copy of the one that began
        the stream's run (a retransmission: a duplicate). With the stream's own
        ``epoch``, the sequence rules apply as to any message.

        Returns
        -------
        (reason, first) or None
            The restart reason (one of
            :data:`~motiond.daemon.protocol.RESTART_REASONS`) and what
            identifies the block as the new run's first message; None when
            the block continues the stream's run.
        """
        if block.epoch is not None:
            if block.epoch == st.epoch:
                return None
            return RESTART_EPOCH, _First.of(block)
        first = _First.of(block)
        if first is None or first == st.first:
            return None
        return RESTART_DECLARED_SEQ0, first

    def _restarts(self, block: FrameBlock, run: tuple[str, _First | None] | None) -> bool:
        """Whether admitting ``block`` (beginning ``run`` or not) would start its stream over."""
        st = self._streams.get(block.stream)
        if st is None:
            return False
        if run is not None:
            return True
        if block.seq < st.next_seq:
            return False
        new_rate = block.rate is not None and float(block.rate) != st.rate
        new_width = block.channels is not None and len(block.channels) != st.width
        return block.seq > st.next_seq or new_rate or new_width

    def _admit(
        self,
        block: FrameBlock,
        now: float,
        stats: BatchStats,
        restart: bool,
        run: tuple[str, _First | None] | None,
    ) -> tuple[_Stream, NDArray[np.floating[Any]]]:
        """Checks that may reject the block, then its state changes; returns its raw frames.

        ``restart`` and ``run`` are :meth:`_restarts` and :meth:`_new_run` of the block.
        """
        st = self._streams.get(block.stream)
        frames = block.frames
        declared = len(block.channels) if block.channels is not None else None
        expected = declared or (st.width if st is not None else len(self.model.channels))
        if frames.ndim != 2 or frames.shape[1] != expected:
            raise _Reject(
                WRONG_SIZE,
                f"frames have shape {frames.shape}; this stream's frames have {expected} values",
            )
        if st is None:
            st = self._open(block.stream, block, now)
            stats.new_streams += 1
        else:
            if run is None and block.seq < st.next_seq:
                raise _Reject(
                    OUT_OF_ORDER,
                    f"sequence number {block.seq} is below the next expected {st.next_seq} "
                    "(duplicate or reordered message); dropped",
                )
            new_cols = self._columns(block) if block.channels is not None else st.columns
            new_rate = st.rate
            if block.rate is not None and float(block.rate) != st.rate:
                new_rate = float(block.rate)
                self._check_rate(new_rate)
            if run is None:
                stats.gaps += int(block.seq > st.next_seq)
            else:
                # A new run: its seq numbering begins anew, whatever the old run's was.
                reason, st.first = run
                stats.restarts[reason] += 1
                if block.epoch is not None:
                    st.epoch = block.epoch
            st.columns = new_cols
            st.width = expected
            st.rate = new_rate
            if restart:
                self._restart(st, block)
        st.next_seq = block.seq + 1
        st.last_seen = now
        return st, frames

    def process(
        self, blocks: Sequence[FrameBlock], now: float | None = None
    ) -> tuple[list[Prediction], list[ErrorEvent], BatchStats]:
        """Run every stage over the blocks that arrived together.

        A block that starts its stream over (a sequence gap, a new rate or
        channel count, a new run of its producer) first completes the frames
        its stream already has in this call, so a call gives what one call per
        block would.

        Parameters
        ----------
        blocks : sequence of FrameBlock
            Decoded messages, in arrival order.
        now : float, optional
            Monotonic time of arrival (default: the clock).

        Returns
        -------
        predictions : list of Prediction
            In order of completion.
        errors : list of ErrorEvent
            One per rejected block.
        stats : BatchStats
        """
        t = self.clock() if now is None else now
        stats = BatchStats()
        errors: list[ErrorEvent] = []
        preds: list[Prediction] = []
        parts = _Parts()
        pending: set[str] = set()
        streams = self._streams
        for index, block in enumerate(blocks):
            st = streams.get(block.stream)
            frames = block.frames
            if (
                st is not None
                and block.seq == st.next_seq
                and block.channels is None
                and block.rate is None
                and (block.epoch is None or block.epoch == st.epoch)
                and frames.ndim == 2
                and frames.shape[1] == st.width
            ):
                # The common block: the stream's next message, nothing declared. No check
                # can refuse it and nothing restarts: _admit's bookkeeping, inline.
                st.next_seq += 1
                st.last_seen = t
                parts.add(st.slot, frames.shape[0], frames, st.columns)
                pending.add(block.stream)
                continue
            run = self._new_run(st, block) if st is not None else None
            restart = self._restarts(block, run)
            if restart and block.stream in pending:
                preds += self._run(parts, stats)
                parts, pending = _Parts(), set()
            try:
                st, frames = self._admit(block, t, stats, restart, run)
            except _Reject as rej:
                stats.rejected[rej.reason] += 1
                stats.rejected_frames[rej.reason] += int(block.frames.shape[0])
                if rej.reason == TOO_MANY_STREAMS:
                    stats.refused_streams += 1
                errors.append(ErrorEvent(block.stream, rej.reason, rej.detail, block.seq))
                stats.refused.append(index)
                continue
            parts.add(st.slot, frames.shape[0], frames, st.columns)
            pending.add(block.stream)
        preds += self._run(parts, stats)
        return preds, errors, stats

    def _run(self, parts: _Parts, stats: BatchStats) -> list[Prediction]:
        """Preprocess, project, window and classify admitted frames of many streams."""
        if not parts.frames:
            return []
        stats.messages += len(parts.slots)
        stats.frames += parts.n_frames
        # One array per batch, not per message: single-frame messages make
        # per-block numpy calls the dominant cost.
        slots = np.array(parts.slots, dtype=np.intp)
        if parts.n_frames != slots.size:
            slots = np.repeat(slots, parts.counts)
        raw = parts.model_order(len(self.model.channels))
        out_slots, feats = self._prep.update(slots, raw)
        if out_slots.size == 0:
            return []
        latents, fit = self._project(feats, stats)
        # `ends`: where in its stream each window ends (the window's time span).
        rows, ends, sums = self._acc.update_with_ends(out_slots, latents, fit)
        return self._classify(out_slots[rows], ends, sums, stats)

    def _classify(
        self, slots: IntArray, ends: IntArray, sums: WindowSums, stats: BatchStats
    ) -> list[Prediction]:
        """Predictions of completed windows (their ``slots`` and stream frame indices ``ends``)."""
        if slots.size == 0:
            return []
        desc = window_descriptors(self.model.spec, sums)
        match = self.model.matcher.match(desc, reject=self.settings.rejection)
        scores = window_log_scores(match.distances, [lab == UNKNOWN for lab in match.labels])
        inv = window_invariants(sums)
        stats.windows += int(slots.size)
        preds: list[Prediction] = []
        rate = self.model.rate
        n = slots.size
        nearest = match.nearest
        # Python values for all windows at once: per-element numpy access costs more.
        rows = np.arange(n)
        nearest_distance = match.distances[rows, nearest].tolist()
        invariants = inv[rows, self._space_index[nearest]].tolist()
        margins = match.margins.tolist()
        tops = match.top_all(self.settings.top_k)
        classes = self.model.classes
        change_only = self.settings.publish_mode == "change"
        for i, (slot, end, near) in enumerate(
            zip(slots.tolist(), ends.tolist(), nearest.tolist(), strict=True)
        ):
            stream = self._slot_stream[slot]
            st = self._streams[stream]
            if st.decoder is None:
                st.decoder = self.rule.start(len(self._states))
            label = self._states[st.decoder.update(scores[i])]
            time_end = st.t0 + end / rate
            changed = label != st.published
            if changed or st.since is None:
                st.since = time_end
            if change_only and not changed:
                continue
            st.published = label
            m0, m1, m2, m3 = invariants[i]
            preds.append(
                Prediction(
                    stream=stream,
                    seq=st.out_seq,
                    time_start=st.t0 + (end - self.window + 1) / rate,
                    time_end=time_end,
                    label=label,
                    raw_label=classes[near],
                    distance=nearest_distance[i],
                    margin=margins[i],
                    top=tuple(tops[i]),
                    invariants=(m0, m1, m2, m3),
                    frames=end + 1,
                    since=st.since,
                )
            )
            st.out_seq += 1
            stats.labels[label] += 1
        return preds

    def rule_info(self) -> dict[str, Any]:
        """The published-label rule and its parameters (what evaluations report)."""
        return self.rule.to_dict()

    def _space_of(self, label: str) -> int:
        spaces = self.model.spaces
        return spaces.index(label) if label in spaces else 0

    def _project(
        self, feats: FloatArray, stats: BatchStats
    ) -> tuple[FloatArray, FloatArray | None]:
        """Latents ``(N, L, Q)`` of feature frames and, with the fit block, their fit ``(N, L)``."""
        step = self.settings.batch_max_frames
        with_fit = self.model.uses_fit
        parts, fits = [], []
        for i in range(0, feats.shape[0], step):
            chunk = feats[i : i + step]
            t0 = time.perf_counter()
            if with_fit:
                lat, fit = self.model.project_with_fit(chunk)
                fits.append(fit)
            else:
                lat = self.model.project(chunk)
            parts.append(lat)
            stats.inference_seconds.append(time.perf_counter() - t0)
            stats.inference_frames.append(int(chunk.shape[0]))
        latents = parts[0] if len(parts) == 1 else np.concatenate(parts)
        if not with_fit:
            return latents, None
        return latents, fits[0] if len(fits) == 1 else np.concatenate(fits)

    def flush(self, stream: str) -> tuple[list[Prediction], BatchStats]:
        """End a stream: its resampler's last frames, their windows; then close it.

        This is what a batch run over a whole file needs at its end
        (``motiond evaluate``); a live stream just stops.
        """
        stats = BatchStats()
        st = self._streams.get(stream)
        if st is None:
            return [], stats
        tail = self._prep.flush(st.slot)
        preds: list[Prediction] = []
        if tail.shape[0]:
            latents, fit = self._project(tail, stats)
            slots = np.full(tail.shape[0], st.slot, dtype=np.intp)
            rows, ends, sums = self._acc.update_with_ends(slots, latents, fit)
            preds = self._classify(slots[rows], ends, sums, stats)
        self.close(stream)
        return preds, stats


def _label_rule(settings: PipelineSettings, model: Recogniser) -> LabelRule:
    """The settings' rule, each parameter the setting's, else the bundle's, else its default.

    A bundle names its rule in the manifest's ``label_rule``; one that names
    none (trained before rules had a choice) publishes the majority of its
    ``smoothing_windows``, as it always did. Settings of another rule than the
    one chosen are not used.
    """
    base = model.label_rule.to_dict()
    name = settings.rule or base["rule"]
    params: dict[str, Any] = dict(base) if name == base["rule"] else {"rule": name}
    # The onset is no rule's own parameter: it carries over to another rule.
    params["onset_margin"] = base.get("onset_margin", 0.0)
    if settings.onset_margin is not None:
        params["onset_margin"] = float(settings.onset_margin)
    if name == "majority":
        params.setdefault("windows", model.smoothing_windows)
    if settings.smoothing is not None and name == "majority":
        params["windows"] = int(settings.smoothing)
    if settings.hysteresis_windows is not None and name == "hysteresis":
        params["windows"] = int(settings.hysteresis_windows)
    if settings.hysteresis_margin is not None and name == "hysteresis":
        params["margin"] = float(settings.hysteresis_margin)
    if settings.switch_cost is not None and name == "forward":
        params["switch_cost"] = float(settings.switch_cost)
    try:
        return rule_from_dict(params)
    except SpecError as exc:
        raise ConfigError(str(exc)) from None


class _Parts:
    """Admitted blocks of one pipeline run, kept as lists until one concatenation."""

    __slots__ = ("columns", "counts", "frames", "n_frames", "slots")

    def __init__(self) -> None:
        self.slots: list[int] = []
        self.counts: list[int] = []
        self.frames: list[NDArray[np.floating[Any]]] = []
        # Per block, its stream's map declared -> model columns (None: model order);
        # streams declaring the same channels share one array (Pipeline._columns).
        self.columns: list[IntArray | None] = []
        self.n_frames = 0

    def add(
        self, slot: int, k: int, frames: NDArray[np.floating[Any]], columns: IntArray | None
    ) -> None:
        self.slots.append(slot)
        self.counts.append(k)
        self.frames.append(frames)
        self.columns.append(columns)
        self.n_frames += k

    def model_order(self, width: int) -> FloatArray:
        """(N, D) float64: every block's frames in the model's channel order, stacked."""
        first = self.columns[0]
        if all(c is first for c in self.columns):
            # One layout for all (the usual case): one concatenation, one column selection.
            raw = np.concatenate(self.frames)
            if first is not None:
                raw = raw[:, first]
            return raw.astype(np.float64, copy=False)
        out = np.empty((self.n_frames, width))
        start = 0
        for frames, cols, k in zip(self.frames, self.columns, self.counts, strict=True):
            out[start : start + k] = frames if cols is None else frames[:, cols]
            start += k
        return out


class _Reject(Exception):
    """A block refused by the pipeline's own checks (reason is a protocol reason)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
