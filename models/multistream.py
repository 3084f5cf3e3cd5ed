"""Many preprocessing streams at once, vectorised across streams.

:class:`MultiStreamPreprocessor` computes, for every stream (an integer
*slot*), what one :class:`~motiond.models.preprocess.PreprocessStream` per
stream would compute, but one ``update`` call takes a batch of frames from
many streams and runs each step as a few numpy operations over the whole
batch. The daemon receives mostly one frame per message from ~1000 streams, so
per-stream Python calls, far dearer than a vectorised step (docs/performance.md,
"Many-stream preprocessing"), are what this avoids.

State lives in struct-of-arrays indexed by slot:

- steps 2-3 (root features, unwrapping) carry the previous frame's
  horizontal position, heading and angles, and the unwrap offsets;
- step 4 (resampling) keeps each slot's last ``R`` feature frames in a row
  ``(R, F)`` of its rate's :class:`~motiond.models.resample.HistoryRing`,
  input frame ``j`` at ``j % R``, plus the number of inputs seen and the next
  output frame number. Outputs are computed with the very weights
  (:func:`~motiond.models.resample.output_weights`, through the rate's
  :class:`~motiond.models.resample.RateGroup`) and the very ``einsum`` of
  :class:`~motiond.models.resample.StreamResampler`.

Streams may have different input rates: slots are grouped by rate, and the
resampling step loops over the (few) groups present in a batch. Each group
has a ring of its own, ``R`` sized for its rate: a fast stream's long history
costs its own rows, not every slot's. A group ends with its last slot. A slot may
appear several times in a batch; steps 2-3 handle that with segmented shifts
and sums over the slot-sorted batch, and step 4 loops over sub-rounds only when
a slot brings more frames than the smallest ring has room for (one bound for
every group keeps the rounds one loop).

Numerical equality with :class:`PreprocessStream`: with ``exact=True`` the root
rotation goes through :func:`~motiond.models.rotation.euler_to_matrix` and
:func:`~motiond.models.rotation.split_heading` as in the single-stream code, and
the outputs equal a ``PreprocessStream`` fed the same per-slot chunks bit for
bit. The default ``exact=False`` uses closed-form numpy for the rotation
(:func:`~motiond.models.rotation.heading_and_tilt`; scipy's ``Rotation``
per frame would take most of the daemon's per-frame budget: docs/decisions.md);
heading and tilts then differ by ~1e-13 deg, and the features by ~1e-12 relative.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from motiond.errors import MotiondError, SpecError
from motiond.models.preprocess import Preprocessor, is_rotation, wrap_correction
from motiond.models.resample import HistoryRing, RateGroup
from motiond.models.rotation import (
    AXIS_INDEX,
    euler_to_matrix,
    heading_and_tilt,
    horizontal_axes,
    rotate_about_up,
    split_heading,
)
from motiond.models.slots import slot_runs
from motiond.types import BoolArray, FloatArray, IntArray

#: Size of the block of gathered resampling taps (fits in L2).
_GATHER_BYTES = 1 << 19


class SlotError(MotiondError, ValueError):
    """A slot is out of range, not open, or already open."""


def _previous(
    values: FloatArray, state: FloatArray, starts: IntArray, fresh: BoolArray
) -> FloatArray:
    """Each row's previous row of the same slot in a slot-sorted batch.

    Parameters
    ----------
    values : (B, ...) float array
        Rows of the batch, slot-major.
    state : (U, ...) float array
        The slots' carried previous rows (a copy; it may be returned).
    starts : (U,) int array
        First row of each slot.
    fresh : (U,) bool array
        Slots with no history: their first row is its own previous (a zero
        difference, as in ``PreprocessStream``).
    """
    if starts.shape[0] == values.shape[0]:
        prev = state  # one row per slot: all previous rows are carried ones
    else:
        prev = np.empty_like(values)
        prev[1:] = values[:-1]
        prev[starts] = state
    if fresh.any():
        first = starts[fresh]
        prev[first] = values[first]
    return prev


class MultiStreamPreprocessor:
    """Preprocess many streams at once, as one ``PreprocessStream`` per slot would.

    Parameters
    ----------
    spec : Preprocessor
        Fitted spec.
    capacity : int
        Initial number of slots (doubled when a larger slot is opened).
    normalize : bool
        Apply the fitted mean and scale (step 5), as ``PreprocessStream``'s
        ``normalize``.
    exact : bool
        Compute the root rotation with scipy, as ``PreprocessStream`` does
        (bit-equal outputs, slower: docs/decisions.md); by default closed-form
        numpy (equal to ~1e-12 relative).

    Notes
    -----
    Slots are integers in ``[0, capacity)``; ``open`` a slot before feeding it.
    Every slot's outputs are those of ``PreprocessStream(spec, rate,
    normalize=normalize)`` fed the same frames, in time order.
    """

    def __init__(
        self,
        spec: Preprocessor,
        *,
        capacity: int = 1024,
        normalize: bool = False,
        exact: bool = False,
    ) -> None:
        spec._check_fitted()
        if capacity < 1:
            raise SlotError(f"capacity must be at least 1, got {capacity}")
        self.spec = spec
        self.normalize = normalize
        self.exact = exact
        self._n_channels = len(spec.input_channels_)
        self._width = len(spec.feature_names_)
        n_root = spec.n_root_inputs
        rotation = np.array(
            [i for i, c in enumerate(spec.input_channels_) if i >= n_root and is_rotation(c)],
            dtype=np.intp,
        )
        # Feature columns: root features first, then the non-root inputs (as PreprocessStream).
        self._root_width = {"velocity": 6, "drop": 3, "raw": 0}[spec.root]
        if spec.root == "raw":
            cols = rotation
        else:
            tilt = np.arange(self._root_width - 2, self._root_width)
            cols = np.concatenate([tilt, rotation - n_root + self._root_width])
        if not spec.unwrap:
            cols = cols[:0]
        self._n_angles = int(cols.size)
        # Most specs unwrap a contiguous run of columns: a slice spares two copies.
        contiguous = cols.size > 0 and np.array_equal(cols, np.arange(cols[0], cols[-1] + 1))
        self._unwrap_cols: slice | IntArray = (
            slice(int(cols[0]), int(cols[-1]) + 1) if contiguous else cols
        )
        up = spec.up_axis_
        u, v = horizontal_axes(up)
        self._up = AXIS_INDEX[up]
        self._horizontal = np.array([AXIS_INDEX[u], AXIS_INDEX[v]], dtype=np.intp)
        n_angles = self._n_angles

        self._capacity = int(capacity)
        cap = self._capacity
        self._group = np.full(cap, -1, dtype=np.intp)  # rate group of a slot; -1: closed
        self._rate = np.zeros(cap)
        self._n_in = np.zeros(cap, dtype=np.intp)  # inputs since open/reset
        self._next_out = np.zeros(cap, dtype=np.intp)  # next output frame number
        self._prev_horizontal = np.zeros((cap, 2))
        self._prev_heading = np.zeros(cap)
        self._prev_angles = np.zeros((cap, n_angles))
        self._offsets = np.zeros((cap, n_angles))
        self._row = np.full(cap, -1, dtype=np.intp)  # a slot's row in its group's ring
        # Rate groups by index (None: ended, the index free); rings None for identity.
        self._groups: list[RateGroup | None] = []
        self._rings: list[HistoryRing | None] = []
        self._members: list[int] = []
        self._group_of_rate: dict[float, int] = {}
        self._room: int | None = None  # the smallest ring's room; None: no ring
        self._gather = np.empty((0, self._width))  # reused by _emit

    # ------------------------------------------------------------------ slots
    @property
    def capacity(self) -> int:
        """Number of slots the state arrays hold now."""
        return self._capacity

    @property
    def n_features(self) -> int:
        """F, the width of an output frame."""
        return self._width

    def is_open(self, slot: int) -> bool:
        """Whether ``slot`` holds an open stream."""
        return 0 <= slot < self._capacity and bool(self._group[slot] >= 0)

    def _check_open(self, slot: int) -> int:
        slot = int(slot)
        if not self.is_open(slot):
            raise SlotError(f"slot {slot} is not open")
        return slot

    def open(self, slot: int, frame_rate: float) -> None:
        """Start a stream of raw frames at ``frame_rate`` Hz in ``slot``.

        Raises
        ------
        SlotError
            If ``slot`` is negative or already open.
        SpecError
            If ``frame_rate`` is not a positive rate.
        """
        slot = int(slot)
        if slot < 0:
            raise SlotError(f"slots are non-negative integers, got {slot}")
        if self.is_open(slot):
            raise SlotError(f"slot {slot} is already open; close or reset it")
        rate = float(frame_rate)
        group = self._group_of_rate.get(rate)
        created = group is None
        if group is None:
            group = self._new_group(RateGroup(rate, self.spec.rate_))  # checks the rate
        try:
            if slot >= self._capacity:
                capacity = self._capacity
                while capacity <= slot:
                    capacity *= 2
                self._grow(capacity)
            ring = self._rings[group]
            self._row[slot] = ring.take() if ring is not None else -1
        except BaseException:  # e.g. MemoryError: a group with no member must not stay
            if created:
                self._end_group(group)
            raise
        self._members[group] += 1
        self._group[slot] = group
        self._rate[slot] = rate
        self.reset(slot)

    def _new_group(self, new: RateGroup) -> int:
        ring = None if new.identity else HistoryRing(new.half, self._width)
        if None in self._groups:
            group = self._groups.index(None)
            self._groups[group], self._rings[group] = new, ring
        else:
            group = len(self._groups)
            self._groups.append(new)
            self._rings.append(ring)
            self._members.append(0)
        self._group_of_rate[new.rate_in] = group
        self._set_room()
        return group

    def _set_room(self) -> None:
        self._room = min((r.room for r in self._rings if r is not None), default=None)

    @property
    def n_rate_groups(self) -> int:
        """Distinct input rates of the open slots."""
        return len(self._group_of_rate)

    def _group_of(self, slot: int) -> tuple[RateGroup, HistoryRing | None]:
        g = int(self._group[slot])
        group = self._groups[g]
        assert group is not None  # an open slot's group is live
        return group, self._rings[g]

    def reset(self, slot: int) -> None:
        """Forget the history of ``slot`` (a gap), like ``PreprocessStream.reset``."""
        slot = self._check_open(slot)
        self._n_in[slot] = 0
        self._next_out[slot] = 0
        self._offsets[slot] = 0.0

    def close(self, slot: int) -> None:
        """End the stream in ``slot`` without flushing; the slot may be opened again.

        The last slot of a rate ends its group: the ring and weight table go.
        """
        slot = self._check_open(slot)
        self.reset(slot)
        g = int(self._group[slot])
        ring = self._rings[g]
        if ring is not None:
            ring.free.append(int(self._row[slot]))
        self._row[slot] = -1
        self._group[slot] = -1
        self._members[g] -= 1
        if self._members[g] == 0:
            self._end_group(g)

    def _end_group(self, g: int) -> None:
        group = self._groups[g]
        assert group is not None
        del self._group_of_rate[group.rate_in]
        self._groups[g] = self._rings[g] = None
        self._set_room()

    def latency_frames(self, slot: int) -> int:
        """Input frames a feature frame of ``slot`` waits for, as ``PreprocessStream``'s."""
        return self._group_of(self._check_open(slot))[0].half

    def _grow(self, capacity: int) -> None:
        """Enlarge every per-slot array to ``capacity`` slots."""

        def grown(a: NDArray[np.generic], fill: float = 0) -> NDArray[np.generic]:
            out = np.full((capacity, *a.shape[1:]), fill, dtype=a.dtype)
            out[: a.shape[0]] = a
            return out

        self._group = grown(self._group, -1).astype(np.intp, copy=False)
        self._rate = grown(self._rate).astype(np.float64, copy=False)
        self._n_in = grown(self._n_in).astype(np.intp, copy=False)
        self._next_out = grown(self._next_out).astype(np.intp, copy=False)
        self._prev_horizontal = grown(self._prev_horizontal).astype(np.float64, copy=False)
        self._prev_heading = grown(self._prev_heading).astype(np.float64, copy=False)
        self._prev_angles = grown(self._prev_angles).astype(np.float64, copy=False)
        self._offsets = grown(self._offsets).astype(np.float64, copy=False)
        self._row = grown(self._row, -1).astype(np.intp, copy=False)
        self._capacity = capacity

    # ------------------------------------------------------------------ streaming
    def update(self, slots: IntArray, frames: FloatArray) -> tuple[IntArray, FloatArray]:
        """Feed B raw frames of many streams; return the feature frames they complete.

        Parameters
        ----------
        slots : (B,) int array
            Slot of each frame. A slot may repeat; its frames are taken in
            array order.
        frames : (B, D_in) float array
            Raw frames in ``spec.input_channels_`` order.

        Returns
        -------
        out_slots : (B',) int array
            Slot of each completed feature frame.
        out_frames : (B', F) float array
            The feature frames; each slot's are in time order.

        Raises
        ------
        SpecError
            If the shapes are wrong.
        SlotError
            If a slot is not open.
        """
        slots = np.asarray(slots)
        raw = np.asarray(frames, dtype=np.float64)
        if slots.ndim != 1 or raw.ndim != 2 or raw.shape != (slots.shape[0], self._n_channels):
            raise SpecError(
                f"expected (B,) slots and (B, {self._n_channels}) frames (the spec's input "
                f"channels), got shapes {slots.shape} and {raw.shape}"
            )
        if slots.shape[0] == 0:
            return np.empty(0, dtype=np.intp), np.empty((0, self._width))
        if slots.dtype.kind not in "iu":
            raise SlotError(f"slots must be integers, got dtype {slots.dtype}")
        lo, hi = int(slots.min()), int(slots.max())
        if lo < 0 or hi >= self._capacity or np.any(self._group[slots] < 0):
            bad = [int(s) for s in np.unique(slots) if not self.is_open(int(s))]
            raise SlotError(f"slots {bad[:10]} are not open")

        s = slots.astype(np.intp, copy=False)
        if s.shape[0] > 1 and not bool(np.all(s[1:] >= s[:-1])):
            order = np.argsort(s, kind="stable")  # slot-major, arrival order within a slot
            s, raw = s[order], raw[order]
        starts, counts, su = slot_runs(s)
        features = self._features(s, raw, starts, counts, su)

        # Without a resampling rate there is no ring to overflow.
        n_round = self._room if self._room is not None else s.shape[0]
        if counts.max() <= n_round:
            out_slots, out_frames = self._resample(s, features, (starts, counts, su))
        else:
            # A slot brings more frames than the smallest ring has room for: sub-rounds of at most
            # n_round frames per slot, each slot's frames in order across rounds.
            rank = np.arange(s.shape[0]) - np.repeat(starts, counts)
            sub = rank // n_round
            by_round = np.argsort(sub, kind="stable")
            bounds = np.searchsorted(sub[by_round], np.arange(int(sub.max()) + 2))
            parts = []
            for a, b in itertools.pairwise(bounds.tolist()):
                rows = by_round[a:b]
                parts.append(self._resample(s[rows], features[rows], slot_runs(s[rows])))
            out_slots = np.concatenate([p[0] for p in parts])
            out_frames = np.concatenate([p[1] for p in parts])
        return out_slots, self._finish(out_frames)

    def flush(self, slot: int) -> FloatArray:
        """End the stream in ``slot``: its remaining (K', F) feature frames.

        As ``PreprocessStream.flush``: the last input is repeated past the end;
        the slot stays open (``reset`` or ``close`` it next).
        """
        slot = self._check_open(slot)
        group, ring = self._group_of(slot)
        n_in = self._n_in[slot : slot + 1]
        if ring is None or n_in[0] == 0:
            return np.empty((0, self._width))
        su = np.array([slot], dtype=np.intp)
        _, frames = self._emit(group, ring, su, group.n_outputs(n_in), last=n_in - 1)
        return self._finish(frames)

    def _finish(self, features: FloatArray) -> FloatArray:
        if not self.normalize:
            return features
        out: FloatArray = (features - self.spec.mean_) / self.spec.scale_
        return out

    # ------------------------------------------------------------------ steps 2-3
    def _features(
        self, s: IntArray, raw: FloatArray, starts: IntArray, counts: IntArray, su: IntArray
    ) -> FloatArray:
        """Steps 2-3 on slot-sorted (B, D_in) frames; updates the carried state.

        ``starts``, ``counts``, ``su`` are the runs of ``s``
        (:func:`~motiond.models.slots.slot_runs`).
        """
        spec = self.spec
        fresh = self._n_in[su] == 0
        last = starts + counts - 1
        if spec.root == "raw":
            out = raw.copy()
        else:
            assert spec.root_order_ is not None
            out = np.empty((raw.shape[0], self._width))
            euler = raw[:, 3:6]
            if self.exact:
                heading, tilt = split_heading(
                    euler_to_matrix(euler, spec.root_order_), spec.up_axis_
                )
            else:
                heading, tilt = heading_and_tilt(euler, spec.root_order_, spec.up_axis_)
            out[:, 0] = raw[:, self._up]
            out[:, self._root_width - 2 : self._root_width] = tilt
            out[:, self._root_width :] = raw[:, 6:]
            if spec.root == "velocity":
                rate = self._rate[s]
                horizontal = raw[:, self._horizontal]
                prev_h = _previous(horizontal, self._prev_horizontal[su], starts, fresh)
                velocity = (horizontal - prev_h) * rate[:, None]
                out[:, 1:3] = rotate_about_up(velocity, -heading, spec.up_axis_)
                prev_heading = _previous(heading, self._prev_heading[su], starts, fresh)
                turn = heading - prev_heading
                out[:, 3] = (turn + wrap_correction(turn)) * rate
                self._prev_horizontal[su] = horizontal[last]
                self._prev_heading[su] = heading[last]
        cols = self._unwrap_cols
        if self._n_angles:
            angles = out[:, cols]
            prev = _previous(angles, self._prev_angles[su], starts, fresh)
            correction = wrap_correction(angles - prev)
            offsets = self._offsets[su]
            if su.shape[0] < s.shape[0]:
                # Segmented cumsum. Corrections are multiples of 360, so these sums and
                # differences are exact and equal the single-stream per-chunk cumsum.
                total = np.cumsum(correction, axis=0)
                before = np.zeros((su.shape[0], self._n_angles))
                before[1:] = total[starts[1:] - 1]
                correction = total - np.repeat(before, counts, axis=0)
                row_offsets = np.repeat(offsets, counts, axis=0)
                self._offsets[su] = offsets + correction[last]
            else:
                row_offsets = offsets
                self._offsets[su] = offsets + correction
            self._prev_angles[su] = angles[last]  # before the write: `angles` may be a view
            # (angles + offsets) + correction: the single-stream order of operations.
            out[:, cols] = angles + row_offsets + correction
        return out

    # ------------------------------------------------------------------ step 4
    def _resample(
        self,
        s: IntArray,
        features: FloatArray,
        segments: tuple[IntArray, IntArray, IntArray],
    ) -> tuple[IntArray, FloatArray]:
        """Step 4 on slot-sorted (B, F) features, at most one ring's room per slot.

        ``segments`` are the runs of ``s`` (:func:`~motiond.models.slots.slot_runs`).
        """
        starts, counts, su = segments
        n_before = self._n_in[su]
        n_after = n_before + counts
        self._n_in[su] = n_after
        # Each row's input frame number j in its slot (ring position j % R).
        if su.shape[0] == s.shape[0]:
            frame = n_before
        else:
            frame = np.repeat(n_before - starts, counts) + np.arange(s.shape[0])

        group_of = self._group[su]
        if len(self._group_of_rate) == 1 or bool(np.all(group_of == group_of[0])):
            present = group_of[:1]
        else:
            present = np.unique(group_of)
        slot_parts: list[IntArray] = []
        frame_parts: list[FloatArray] = []
        for g in present.tolist():
            group, ring = self._groups[g], self._rings[g]
            assert group is not None
            rows: slice | BoolArray
            if present.shape[0] == 1:
                rows, sub_su, sub_after = slice(None), su, n_after
            else:
                mask = group_of == g
                rows = np.repeat(mask, counts)
                sub_su, sub_after = su[mask], n_after[mask]
            if ring is None:  # the spec's own rate
                slot_parts.append(s[rows])
                frame_parts.append(features[rows])
                continue
            # The group's frames go into its ring before any output reads them.
            size = ring.size
            flat = ring.data.reshape(-1, self._width)
            flat[self._row[s[rows]] * size + (frame[rows] & (size - 1))] = features[rows]
            # Outputs whose last tap has arrived (StreamResampler.update).
            stop = group.n_outputs(sub_after - group.half)
            out_slots, out_frames = self._emit(group, ring, sub_su, stop, last=None)
            slot_parts.append(out_slots)
            frame_parts.append(out_frames)
        if len(slot_parts) == 1:
            return slot_parts[0], frame_parts[0]
        return np.concatenate(slot_parts), np.concatenate(frame_parts)

    def _emit(
        self,
        group: RateGroup,
        ring: HistoryRing,
        su: IntArray,
        stop: IntArray,
        last: IntArray | None,
    ) -> tuple[IntArray, FloatArray]:
        """Output frames ``next_out[su] .. stop - 1`` of slots ``su`` (one rate group).

        ``last`` (U,) clamps taps past each slot's last input (flush); in
        ``update`` no tap lies past it, and only the start needs clamping.
        """
        first = self._next_out[su]
        count = np.maximum(stop - first, 0)
        total = int(count.sum())
        if total == 0:
            return np.empty(0, dtype=np.intp), np.empty((0, self._width))
        self._next_out[su] = first + count
        offset = np.cumsum(count) - count
        n = np.repeat(first - offset, count) + np.arange(total)
        out_slots = np.repeat(su, count)
        index, weight = group.weights(n)
        if last is None:
            index = np.maximum(index, 0)
        else:
            index = np.clip(index, 0, np.repeat(last, count)[:, None])
        ring_size, width, k = ring.size, self._width, index.shape[1]
        out_rows = np.repeat(self._row[su], count)
        taps = (out_rows[:, None] * ring_size + (index & (ring_size - 1))).reshape(-1)
        flat = ring.data.reshape(-1, width)
        out = np.empty((total, width))
        # Gather the taps a cache-sized block of outputs at a time into one reused buffer:
        # a fresh (N, K, F) gather is ~15 MB per 1000 outputs and costs twice as much.
        rows = max(1, _GATHER_BYTES // (k * width * 8))
        if self._gather.shape[0] < rows * k or self._gather.shape[1] != width:
            self._gather = np.empty((rows * k, width))
        for a in range(0, total, rows):
            b = min(a + rows, total)
            # mode="clip" (the taps are in range) lets take write `out=` unbuffered.
            block = np.take(
                flat, taps[a * k : b * k], axis=0, out=self._gather[: (b - a) * k], mode="clip"
            )
            # The einsum of StreamResampler._emit, so each output is bit-equal to it.
            np.einsum("nk,nkd->nd", weight[a:b], block.reshape(b - a, k, width), out=out[a:b])
        return out_slots, out
