"""What a per-class GPDM trains on when its class has more frames than a budget.

An exact GPDM costs O(N^3) per objective evaluation, so a class with thousands
of frames cannot be fitted whole (``bench/bench_training.py`` measures it).
Instead of thinning frames in time -- which would change the frame rate the
dynamics are learnt at, and the daemon streams at the preprocessed rate -- a
class is trained on a few contiguous *segments* of its trials, each its own
sequence in ``GPDM.fit([...])``: the dynamics pairs stay consecutive frames at
the stream's rate and never jump between frames that were not adjacent.

The rule (:func:`select_segments`)
----------------------------------
Given the trial lengths ``T_1..T_S`` of one class (frames at the preprocessed
rate), a budget ``max_frames`` B, a segment length L (``segment_frames``) and
a seed:

1. Trials shorter than ``min_frames`` cannot be a sequence and are never used.
   If the usable trials have at most B frames in all, every one is kept whole
   (one segment per trial): short classes keep every frame.
2. Otherwise the window length is ``L = segment_frames``, shortened to
   ``max(min_segment_frames, B // S_usable)`` when B has no room for one
   L-frame window per usable trial (so that coverage can still be complete).
   Each usable trial is cut into candidate windows: ``c_i = T_i // L``
   non-overlapping windows of L frames on a grid whose start is shifted by a
   seeded offset in ``[0, T_i mod L]``; a trial shorter than L is one candidate,
   the whole trial.
3. Coverage first: the trials are visited in a seeded random order and each
   gets one window while the budget allows, so every usable trial is
   represented whenever ``B >= S_usable * min_segment_frames``. Given the
   trials' groups (their subjects, ``segment_coverage = "subject"``), the
   order goes round the groups instead: the groups in a seeded order, each
   group's trials in a seeded order, one trial of every group before a second
   of any. When the budget covers only some trials, the people are then
   spread as evenly as the budget allows, not in proportion to their trials
   (a class of 43 dance trials, 28 of them of two dancers, covers 10 trials
   at 400 frames).
4. Then in proportion to duration: the next window goes to the trial with the
   largest ``c_i / (k_i + 1)`` (``k_i`` windows chosen so far; D'Hondt's rule,
   ties to the earlier trial) that still has a free window that fits the
   budget, until none does. Longer trials thus get proportionally more windows.
5. Within a trial the ``k_i`` windows are spread evenly in time: window indices
   ``floor((j + u) c_i / k_i)``, ``j = 0..k_i-1``, for one seeded ``u`` in
   ``[0, 1)`` (stratified sampling).
6. Chosen windows that touch (consecutive grid cells) are merged into one
   segment, since the frames between them are adjacent anyway.

The result has at most B frames, never crosses a trial boundary, and depends
only on the lengths, the budget, the three length parameters and the seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from motiond.errors import ConfigError, SpecError
from motiond.types import BoolArray, FloatArray
from motiond.validation import check_int

__all__ = [
    "DEFAULT_MIN_SEGMENT_FRAMES",
    "DEFAULT_SEGMENT_FRAMES",
    "Segment",
    "held_out_masks",
    "segment_frames_total",
    "select_segments",
    "take_segments",
]

#: Default segment length: 60 frames, 1.5 s at the paper's 40 Hz.
DEFAULT_SEGMENT_FRAMES = 60
#: Segments may shrink to 40 frames (1 s at 40 Hz) so that every trial gets one.
DEFAULT_MIN_SEGMENT_FRAMES = 40


@dataclass(frozen=True, order=True)
class Segment:
    """A contiguous run of frames ``start:stop`` of trial ``trial`` (0-based, stop exclusive)."""

    trial: int
    start: int
    stop: int

    @property
    def n_frames(self) -> int:
        """Frames in the segment, ``stop - start``."""
        return self.stop - self.start


def _check_lengths(lengths: Sequence[int]) -> list[int]:
    out = []
    for i, t in enumerate(lengths):
        if isinstance(t, bool) or not isinstance(t, int | np.integer) or t < 0:
            raise SpecError(f"trial lengths must be integers >= 0; trial {i} has {t!r}")
        out.append(int(t))
    if not out:
        raise SpecError("select_segments needs at least one trial length; got none")
    return out


def select_segments(
    lengths: Sequence[int],
    max_frames: int,
    *,
    segment_frames: int = DEFAULT_SEGMENT_FRAMES,
    min_segment_frames: int = DEFAULT_MIN_SEGMENT_FRAMES,
    min_frames: int = 3,
    seed: int = 0,
    groups: Sequence[str] | None = None,
) -> tuple[Segment, ...]:
    """Contiguous segments of a class's trials with at most ``max_frames`` frames in all.

    See the module docstring for the rule.

    Parameters
    ----------
    lengths : sequence of S int
        Frames ``T_i`` of each trial of one class, at the rate the model runs at.
    max_frames : int
        Budget B: the segments have at most this many frames together.
    segment_frames : int
        L, frames per candidate window (default 60: 1.5 s at 40 Hz).
    min_segment_frames : int
        Shortest window length L may shrink to so that every trial gets one
        (default 40: 1 s at 40 Hz); at most ``segment_frames``.
    min_frames : int
        Shortest usable sequence (a GPDM of dynamics order p needs p + 1).
    seed : int
        Seeds the grid offsets, the coverage order and the in-trial phases.
    groups : sequence of S str, optional
        Each trial's group (its subject). Given, the coverage order goes
        round the groups (rule 3); None: every trial is its own group, in a
        seeded order.

    Returns
    -------
    tuple of Segment
        Sorted by trial, then start; disjoint, each within its trial.

    Raises
    ------
    ConfigError
        If a parameter is out of range, or the budget leaves room for no
        segment at all.
    SpecError
        If no trial has ``min_frames`` frames.
    """
    t_all = _check_lengths(lengths)
    if groups is not None and len(groups) != len(t_all):
        raise SpecError(
            f"groups must name one group per trial: {len(t_all)} trials, {len(groups)} groups"
        )
    budget = check_int("max_frames", max_frames, 1, error=ConfigError)
    min_len = check_int("min_frames", min_frames, 1, error=ConfigError)
    check_int("seed", seed, 0, error=ConfigError)
    seg_max = check_int("segment_frames", segment_frames, min_len, error=ConfigError)
    seg_min = check_int("min_segment_frames", min_segment_frames, min_len, error=ConfigError)
    if seg_min > seg_max:
        raise ConfigError(
            f"min_segment_frames ({seg_min}) must not exceed segment_frames ({seg_max})"
        )
    usable = [i for i, t in enumerate(t_all) if t >= min_len]
    if not usable:
        raise SpecError(
            f"no trial has the {min_len} frames a sequence needs (lengths {t_all}); "
            "give longer trials or lower min_frames"
        )
    if sum(t_all[i] for i in usable) <= budget:
        return tuple(Segment(i, 0, t_all[i]) for i in usable)

    seg_len = min(seg_max, max(seg_min, budget // len(usable)))
    rng = np.random.default_rng(seed)
    # Candidate windows of each usable trial: count, length and grid offset.
    count: dict[int, int] = {}
    width: dict[int, int] = {}
    offset: dict[int, int] = {}
    for i in usable:
        t = t_all[i]
        if t >= seg_len:
            count[i], width[i] = t // seg_len, seg_len
            offset[i] = int(rng.integers(0, t - count[i] * seg_len + 1))
        else:
            count[i], width[i], offset[i] = 1, t, 0
    shortest = min(width.values())
    if shortest > budget:
        raise ConfigError(
            f"max_frames={budget} leaves no room for one segment: the shortest candidate has "
            f"{shortest} frames; raise max_frames to at least {shortest} or lower segment_frames"
        )

    chosen = dict.fromkeys(usable, 0)
    used = 0
    for i in _coverage_order(usable, groups, rng):
        if used + width[i] <= budget:
            chosen[i] = 1
            used += width[i]
    open_trials = [i for i in usable if 0 < chosen[i] < count[i]]
    while True:
        open_trials = [i for i in open_trials if chosen[i] < count[i] and used + width[i] <= budget]
        if not open_trials:
            break
        best = max(open_trials, key=lambda i: (count[i] / (chosen[i] + 1), -i))
        chosen[best] += 1
        used += width[best]

    segments: list[Segment] = []
    for i in usable:
        k = chosen[i]
        phase = float(rng.random())
        if k == 0:
            continue
        cells = np.floor((np.arange(k) + phase) * count[i] / k).astype(int)
        run_start = run_end = int(cells[0])
        for cell in [*cells[1:].tolist(), None]:
            if cell is not None and cell == run_end + 1:
                run_end = cell
                continue
            start = offset[i] + run_start * width[i]
            segments.append(Segment(i, start, offset[i] + (run_end + 1) * width[i]))
            if cell is not None:
                run_start = run_end = cell
    return tuple(segments)


def _coverage_order(
    usable: list[int], groups: Sequence[str] | None, rng: np.random.Generator
) -> list[int]:
    """The order in which rule 3 gives trials their first window."""
    if groups is None:
        return [usable[int(j)] for j in rng.permutation(len(usable))]
    members: dict[str, list[int]] = {}
    for i in usable:
        members.setdefault(str(groups[i]), []).append(i)
    # Names sorted before the seeded shuffle: the groups' order depends on the seed alone.
    names = sorted(members)
    queues = [
        [members[names[g]][int(j)] for j in rng.permutation(len(members[names[g]]))]
        for g in rng.permutation(len(names))
    ]
    order: list[int] = []
    for rank in range(max(len(q) for q in queues)):
        order += [q[rank] for q in queues if rank < len(q)]
    return order


def _check_segments(lengths: Sequence[int], segments: Sequence[Segment]) -> None:
    for s in segments:
        if not 0 <= s.trial < len(lengths):
            raise SpecError(f"{s} names trial {s.trial}, but there are {len(lengths)} trials")
        if not 0 <= s.start < s.stop <= lengths[s.trial]:
            raise SpecError(
                f"{s} is not a non-empty run within trial {s.trial} of {lengths[s.trial]} frames"
            )


def take_segments(trials: Sequence[FloatArray], segments: Sequence[Segment]) -> list[FloatArray]:
    """The frames of each segment, as separate sequences for ``GPDM.fit``.

    Parameters
    ----------
    trials : sequence of S (T_i, F) float arrays
        The trials the segments were selected from.
    segments : sequence of Segment

    Returns
    -------
    list of (T_s, F) float arrays
        Contiguous copies ``trials[s.trial][s.start:s.stop]``, in the order given.
    """
    arrays = [np.asarray(t, dtype=np.float64) for t in trials]
    _check_segments([a.shape[0] for a in arrays], segments)
    return [np.ascontiguousarray(arrays[s.trial][s.start : s.stop]) for s in segments]


def held_out_masks(lengths: Sequence[int], segments: Sequence[Segment]) -> list[BoolArray]:
    """Per trial, which frames no segment uses (the frames a model did not train on).

    Parameters
    ----------
    lengths : sequence of S int
    segments : sequence of Segment

    Returns
    -------
    list of S (T_i,) bool arrays
        True where the frame is in no segment.
    """
    t_all = _check_lengths(lengths)
    _check_segments(t_all, segments)
    masks = [np.ones(t, dtype=bool) for t in t_all]
    for s in segments:
        masks[s.trial][s.start : s.stop] = False
    return masks


def segment_frames_total(segments: Sequence[Segment]) -> int:
    """Frames in all segments together."""
    return sum(s.n_frames for s in segments)
