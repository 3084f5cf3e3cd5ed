"""Scores of a published label over time against an annotation (continuous streams).

Pure functions over two label sequences sampled at one rate (the feature
rate of ``motiond evaluate --continuous``):

- ``truth`` : T labels, None where no span annotates the time step;
- ``published`` : T labels, what a subscriber holds at each step, or
  :data:`NOTHING` before the stream's first prediction.

The definitions are the action-segmentation conventions (Lea et al., CVPR
2017; MS-TCN):

- **frame accuracy**: share of annotated steps whose published label is the
  annotation (:data:`NOTHING` is wrong);
- **macro-F1 over frames**: per class of the annotation, F1 of the steps
  published as it; their mean;
- **segments**: maximal runs of one label, after the unannotated steps are
  dropped from both sequences; runs of :data:`NOTHING` are no predicted
  segment (nothing was claimed);
- **segmental F1@tau**: a predicted segment is a true positive when its IoU
  with the ground-truth segment *of the same label* it overlaps most is
  >= tau and that segment is not matched yet (each ground-truth segment is
  matched at most once); other predicted segments are false positives,
  unmatched ground-truth segments false negatives; F1 = 2PR / (P + R), x100;
- **edit score**: (1 - Levenshtein(predicted segment labels, true segment
  labels) / max of their lengths) x 100;
- **latency** of a true change (a step where an annotated segment of another
  label than the previous annotated segment begins): from the change to the
  first step of the new segment at which the published label is the new
  label (0 when it already is); a **miss** when that never happens before the
  segment ends;
- **spurious changes**: published changes (from one label to another;
  the first prediction is none) that match no true change. A true change is
  matched by the published change that brought its first correct step,
  when that change came after the previous true change.

Pooling over streams follows MS-TCN: frame counts and segment tp/fp/fn are
summed over streams, the edit score is the mean over streams, latencies are
pooled.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "IOU_THRESHOLDS",
    "NOTHING",
    "Segment",
    "StreamScores",
    "change_latencies",
    "edit_score",
    "f1_score",
    "frame_accuracy",
    "pool",
    "published_changes",
    "score_stream",
    "segment_counts",
    "segments",
]

#: The published label before a stream's first prediction.
NOTHING = ""
#: The IoU thresholds of the segmental F1 (the papers' 0.10, 0.25, 0.50).
IOU_THRESHOLDS = (0.10, 0.25, 0.50)

Labels = Sequence[str | None]


@dataclass(frozen=True)
class Segment:
    """A maximal run of one label: steps ``[start, end)``."""

    label: str
    start: int
    end: int


def segments(labels: Sequence[str]) -> list[Segment]:
    """The maximal runs of one label of ``labels`` (T labels), in order."""
    out: list[Segment] = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            if len(labels):
                out.append(Segment(labels[start], start, i))
            start = i
    return out


def _annotated(truth: Labels, published: Sequence[str]) -> tuple[list[str], list[str]]:
    if len(truth) != len(published):
        raise ValueError(f"{len(truth)} true labels but {len(published)} published ones")
    keep = [i for i, t in enumerate(truth) if t is not None]
    return [str(truth[i]) for i in keep], [published[i] for i in keep]


def frame_accuracy(truth: Labels, published: Sequence[str]) -> tuple[int, int]:
    """(correct, annotated) steps."""
    t, p = _annotated(truth, published)
    return sum(a == b for a, b in zip(t, p, strict=True)), len(t)


def segment_counts(truth: Labels, published: Sequence[str], tau: float) -> tuple[int, int, int]:
    """(tp, fp, fn) of the segmental F1 at IoU threshold ``tau`` (module docstring)."""
    t, p = _annotated(truth, published)
    true_segs = segments(t)
    pred_segs = [s for s in segments(p) if s.label != NOTHING]
    hit = [False] * len(true_segs)
    tp = fp = 0
    for ps in pred_segs:
        best, best_iou = -1, -1.0
        for j, ts in enumerate(true_segs):
            if ts.label != ps.label:
                continue
            inter = min(ps.end, ts.end) - max(ps.start, ts.start)
            union = max(ps.end, ts.end) - min(ps.start, ts.start)
            iou = max(inter, 0) / union
            if iou > best_iou:
                best, best_iou = j, iou
        if best >= 0 and best_iou >= tau and not hit[best]:
            tp += 1
            hit[best] = True
        else:
            fp += 1
    return tp, fp, len(true_segs) - sum(hit)


def f1_score(tp: int, fp: int, fn: int) -> float:
    """2PR / (P + R) x 100; 0 when nothing was found; NaN with nothing to find and no claim."""
    if tp + fp + fn == 0:
        return float("nan")
    if tp == 0:
        return 0.0
    precision, recall = tp / (tp + fp), tp / (tp + fn)
    return 100.0 * 2 * precision * recall / (precision + recall)


def _levenshtein(a: Sequence[str], b: Sequence[str]) -> int:
    row = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, y in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (x != y))
    return row[-1]


def edit_score(truth: Labels, published: Sequence[str]) -> float:
    """(1 - Levenshtein / max length) x 100 over segment labels; 100 when both have none."""
    t, p = _annotated(truth, published)
    a = [s.label for s in segments(t)]
    b = [s.label for s in segments(p) if s.label != NOTHING]
    longest = max(len(a), len(b))
    if longest == 0:
        return 100.0
    return 100.0 * (1.0 - _levenshtein(b, a) / longest)


def published_changes(published: Sequence[str]) -> list[int]:
    """Steps where the published label changes from one label to another (not the first)."""
    return [
        i
        for i in range(1, len(published))
        if published[i] != published[i - 1] and published[i - 1] != NOTHING
    ]


def _true_changes(truth: Labels) -> list[tuple[int, int, str]]:
    """(start, end, label) of each annotated segment whose label differs from the previous one's."""
    runs = [s for s in segments([NOTHING if x is None else x for x in truth]) if s.label != NOTHING]
    return [(s.start, s.end, s.label) for a, s in itertools.pairwise(runs) if s.label != a.label]


def change_latencies(truth: Labels, published: Sequence[str]) -> tuple[list[int], int, set[int]]:
    """Latency (steps) of every true change that was caught, the misses, the changes matched.

    Returns
    -------
    latencies : list of int
        Steps from each caught true change to its first correct step.
    misses : int
        True changes whose new label was never published within their segment.
    matched : set of int
        Steps (of :func:`published_changes`) that match a true change.
    """
    if len(truth) != len(published):
        raise ValueError(f"{len(truth)} true labels but {len(published)} published ones")
    changes = published_changes(published)
    latencies: list[int] = []
    matched: set[int] = set()
    misses = 0
    previous = 0
    for start, end, label in _true_changes(truth):
        first = next((k for k in range(start, end) if published[k] == label), None)
        if first is None:
            misses += 1
        else:
            latencies.append(first - start)
            brought = [c for c in changes if c <= first]
            if brought and brought[-1] > previous and published[brought[-1]] == label:
                matched.add(brought[-1])
        previous = start
    return latencies, misses, matched


@dataclass
class StreamScores:
    """The counts of one stream (or of many, pooled by :func:`pool`).

    Attributes
    ----------
    steps : int
        Time steps of the stream (annotated or not).
    correct, annotated : int
        Steps published right, steps annotated.
    classes : dict of label -> [tp, fp, fn]
        Frame counts per label annotated or published (macro-F1 over frames
        averages the labels with annotated steps).
    segments : dict of tau -> [tp, fp, fn]
    edit : list of float
        Edit score of each stream.
    latencies : list of int
        Steps, pooled.
    misses, changes, published_changes, spurious : int
        True changes missed, true changes, published changes, spurious ones.
    """

    steps: int = 0
    correct: int = 0
    annotated: int = 0
    classes: dict[str, list[int]] = field(default_factory=dict)
    segments: dict[float, list[int]] = field(default_factory=dict)
    edit: list[float] = field(default_factory=list)
    latencies: list[int] = field(default_factory=list)
    misses: int = 0
    changes: int = 0
    published_changes: int = 0
    spurious: int = 0

    @property
    def frame_accuracy(self) -> float:
        """Correct over annotated steps (NaN with none annotated)."""
        return self.correct / self.annotated if self.annotated else float("nan")

    @property
    def macro_f1(self) -> float:
        """Mean frame F1 over the classes of the annotation (0..1)."""
        f1 = [f1_score(*c) / 100.0 for c in self.classes.values() if c[0] + c[2] > 0]
        return float(np.mean(f1)) if f1 else float("nan")

    def segmental_f1(self, tau: float) -> float:
        """F1@tau x 100 of the summed counts."""
        return f1_score(*self.segments[tau])

    @property
    def edit_score(self) -> float:
        """Mean edit score over streams."""
        return float(np.mean(self.edit)) if self.edit else float("nan")

    def latency_seconds(self, rate: float, q: float) -> float:
        """The q-th percentile (0..100, linear) of the latencies, in seconds; NaN with none."""
        if not self.latencies:
            return float("nan")
        return float(np.percentile(np.asarray(self.latencies, dtype=float), q)) / rate

    def spurious_per_minute(self, rate: float) -> float:
        """Spurious changes per minute of streamed time."""
        return 60.0 * self.spurious * rate / self.steps if self.steps else float("nan")


def score_stream(
    truth: Labels, published: Sequence[str], *, taus: Sequence[float] = IOU_THRESHOLDS
) -> StreamScores:
    """Every count of one stream (module docstring), for :func:`pool`.

    Parameters
    ----------
    truth : sequence of T str or None
        The annotation per step; None where unannotated.
    published : sequence of T str
        The published label per step; :data:`NOTHING` before the first.
    """
    t, p = _annotated(truth, published)
    correct, annotated = frame_accuracy(truth, published)
    classes: dict[str, list[int]] = {}
    for c in dict.fromkeys(x for x in [*t, *p] if x != NOTHING):
        tp = sum(a == c and b == c for a, b in zip(t, p, strict=True))
        classes[c] = [tp, sum(b == c for b in p) - tp, sum(a == c for a in t) - tp]
    latencies, misses, matched = change_latencies(truth, published)
    n_changes = len(published_changes(published))
    return StreamScores(
        steps=len(truth),
        correct=correct,
        annotated=annotated,
        classes=classes,
        segments={tau: list(segment_counts(truth, published, tau)) for tau in taus},
        edit=[edit_score(truth, published)],
        latencies=latencies,
        misses=misses,
        changes=len(latencies) + misses,
        published_changes=n_changes,
        spurious=n_changes - len(matched),
    )


def pool(scores: Sequence[StreamScores]) -> StreamScores:
    """Counts of several streams summed (the edit scores and latencies listed)."""
    out = StreamScores()
    for s in scores:
        out.steps += s.steps
        out.correct += s.correct
        out.annotated += s.annotated
        for c, v in s.classes.items():
            acc = out.classes.setdefault(c, [0, 0, 0])
            for i in range(3):
                acc[i] += v[i]
        for tau, v in s.segments.items():
            acc = out.segments.setdefault(tau, [0, 0, 0])
            for i in range(3):
                acc[i] += v[i]
        out.edit += s.edit
        out.latencies += s.latencies
        out.misses += s.misses
        out.changes += s.changes
        out.published_changes += s.published_changes
        out.spurious += s.spurious
    return out
