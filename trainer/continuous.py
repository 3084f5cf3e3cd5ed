"""``motiond evaluate --continuous``: what a live subscriber sees on whole streams, scored.

Each file is streamed once, whole and in order, through the daemon's own
socket-free :class:`~motiond.daemon.pipeline.Pipeline` (all files
concurrently, one frame per stream per call, as ``motiond evaluate`` does),
and the label it *publishes* is held from each prediction to the next, as a
subscriber holds it. That label, sampled at the bundle's feature rate (step
k at ``k / rate`` seconds of the stream), is scored against the file's
annotation (the labels table's spans; a row without a span is the whole
file) by :mod:`motiond.trainer.segmental`.

- A prediction whose window ends at feature frame k is held from step k on.
  Before a stream's first prediction (its first window) nothing is published
  (:data:`~motiond.trainer.segmental.NOTHING`, wrong wherever annotated), and
  nor is it before the stream's first class: the ``unknown`` a stream opens
  with (the rule's onset, or rejected opening windows) is not a change, so a
  ``publish_mode = "change"`` subscriber never receives it (docs/protocol.md).
  It is wrong wherever annotated, no predicted segment, and the first class
  is no published change.
- Steps no span annotates are not scored.
- A span of a class the bundle does not know is scored against ``unknown``:
  rejecting it is the right answer.
- The pipeline publishes every window here whatever ``publish_mode`` says
  (the held label is the same; the raw window labels and confidences need
  every window).

The JSON form (``--json``) is documented in docs/evaluation.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from motiond.daemon.events import Prediction
from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.models.matching import UNKNOWN
from motiond.models.motion import Motion
from motiond.models.recogniser import Recogniser
from motiond.trainer.evaluate import _check_scorable, _stream_frames, stream_files
from motiond.trainer.labelled import LabelledFile, by_file
from motiond.trainer.segmental import (
    IOU_THRESHOLDS,
    NOTHING,
    StreamScores,
    pool,
    score_stream,
    segments,
)

__all__ = [
    "CONTINUOUS_FORMAT",
    "CONTINUOUS_VERSION",
    "ContinuousEvaluation",
    "Timeline",
    "evaluate_continuous",
    "timeline",
]

CONTINUOUS_FORMAT = "motiond-continuous-evaluation"
#: Version of the ``--continuous --json`` layout (docs/evaluation.md).
CONTINUOUS_VERSION = 1


@dataclass(frozen=True)
class Timeline:
    """One stream on the feature-rate grid: step k is ``k / rate`` seconds into the file.

    Attributes
    ----------
    file : str
    rate : float
        Steps per second (the bundle's feature rate).
    truth : list of T (str or None)
        The annotation; None where no span covers the step.
    published : list of T str
        The label a subscriber holds; :data:`NOTHING` before the first class.
    raw : list of T str
        The latest window's own nearest class (before the published-label
        rule and rejection).
    confidence : list of T float
        The latest window's margin: distance to the second-nearest class
        minus the nearest (NaN before the first window).
    """

    file: str
    rate: float
    truth: list[str | None]
    published: list[str]
    raw: list[str]
    confidence: list[float]


def timeline(
    file: str,
    spans: Sequence[tuple[float, float, str]],
    predictions: Sequence[Prediction],
    steps: int,
    rate: float,
) -> Timeline:
    """Sample the annotation and the held predictions on ``steps`` steps at ``rate``.

    Parameters
    ----------
    spans : sequence of (start, end, label)
        Annotated spans in seconds, ``[start, end)``.
    predictions : sequence of Prediction
        One stream's, in order; ``frames - 1`` is the feature step its window ends at.
    """
    truth: list[str | None] = [None] * steps
    for start, end, label in spans:
        first = max(math.ceil(start * rate - 1e-9), 0)
        last = min(math.ceil(end * rate - 1e-9), steps)
        for k in range(first, last):
            truth[k] = label
    published, raw, confidence = [NOTHING] * steps, [NOTHING] * steps, [math.nan] * steps
    opened = False
    for i, p in enumerate(predictions):
        first = min(max(p.frames - 1, 0), steps)
        last = steps if i + 1 == len(predictions) else min(predictions[i + 1].frames - 1, steps)
        opened = opened or p.label != UNKNOWN
        label = p.label if opened else NOTHING
        for k in range(first, last):
            published[k], raw[k], confidence[k] = label, p.raw_label, p.margin
    return Timeline(file, rate, truth, published, raw, confidence)


@dataclass
class ContinuousEvaluation:
    """Scores of the published label over whole streams.

    Attributes
    ----------
    model : dict
        ``name``, ``version``, ``sha256`` of the bundle.
    rule : dict
        The published-label rule and its parameters.
    timelines : list of Timeline
    scores : list of StreamScores
        Per stream, in the order of ``timelines``.
    """

    model: dict[str, str]
    rule: dict[str, Any]
    timelines: list[Timeline]
    scores: list[StreamScores]

    @property
    def total(self) -> StreamScores:
        """The streams' counts pooled."""
        return pool(self.scores)

    @property
    def rate(self) -> float:
        """Steps per second."""
        return self.timelines[0].rate if self.timelines else math.nan

    def summary(self, s: StreamScores | None = None) -> dict[str, Any]:
        """The headline figures of ``s`` (default: all streams pooled)."""
        s = s or self.total
        rate = self.rate
        return {
            "frame_accuracy": _num(s.frame_accuracy),
            "macro_f1": _num(s.macro_f1),
            "segmental_f1": {f"{tau:.2f}": _num(s.segmental_f1(tau)) for tau in IOU_THRESHOLDS},
            "edit": _num(s.edit_score),
            "latency": {
                "median_s": _num(s.latency_seconds(rate, 50)),
                "p90_s": _num(s.latency_seconds(rate, 90)),
                "changes": s.changes,
                "caught": len(s.latencies),
                "misses": s.misses,
            },
            "published_changes": s.published_changes,
            "spurious_changes": s.spurious,
            "spurious_per_minute": _num(s.spurious_per_minute(rate)),
            "minutes": s.steps / rate / 60.0 if rate else 0.0,
        }

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` document (docs/evaluation.md)."""
        streams = []
        for tl, s in zip(self.timelines, self.scores, strict=True):
            streams.append(
                {
                    "file": tl.file,
                    "steps": len(tl.truth),
                    **self.summary(s),
                    "latencies_s": [lat / tl.rate for lat in s.latencies],
                    "truth": _segments_s(
                        [NOTHING if x is None else x for x in tl.truth], tl.rate, skip=True
                    ),
                    "published": _segments_s(tl.published, tl.rate, skip=True),
                }
            )
        return {
            "format": CONTINUOUS_FORMAT,
            "version": CONTINUOUS_VERSION,
            "model": self.model,
            "rule": self.rule,
            "rate": self.rate,
            "streams_scored": len(self.timelines),
            **self.summary(),
            "streams": streams,
        }

    def dump_json(self) -> str:
        """The ``--json`` document as text."""
        return json.dumps(self.to_dict(), indent=1)

    def format(self) -> str:
        """Human-readable summary: the pooled figures, then one line per stream."""
        d = self.summary()
        f1 = d["segmental_f1"]
        lat = d["latency"]
        rule = ", ".join(f"{k}={v}" for k, v in self.rule.items())
        lines = [
            f"model {self.model['name']} (sha256 {self.model['sha256'][:12]}); rule {rule}",
            f"{len(self.timelines)} streams, {d['minutes']:.2f} min at {self.rate:g} steps/s",
            f"frame accuracy {_fmt(d['frame_accuracy'], 3)}  macro-F1 {_fmt(d['macro_f1'], 3)}",
            "segmental F1@0.10/0.25/0.50 "
            + " / ".join(_fmt(f1[k], 1) for k in ("0.10", "0.25", "0.50"))
            + f"  edit {_fmt(d['edit'], 1)}",
            f"latency median {_fmt(lat['median_s'], 2)} s, p90 {_fmt(lat['p90_s'], 2)} s "
            f"({lat['caught']} of {lat['changes']} changes caught, {lat['misses']} missed)",
            f"spurious changes {d['spurious_changes']} of {d['published_changes']} published "
            f"({_fmt(d['spurious_per_minute'], 2)} per minute)",
        ]
        for tl, s in zip(self.timelines, self.scores, strict=True):
            one = self.summary(s)
            lines.append(
                f"  {tl.file}: accuracy {_fmt(one['frame_accuracy'], 3)}, "
                f"F1@0.50 {_fmt(one['segmental_f1']['0.50'], 1)}, edit {_fmt(one['edit'], 1)}, "
                f"{one['spurious_changes']} spurious, {one['latency']['misses']} missed"
            )
        return "\n".join(lines)


def _num(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def _fmt(x: float | None, digits: int) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _segments_s(labels: Sequence[str], rate: float, *, skip: bool) -> list[list[Any]]:
    return [
        [s.label, s.start / rate, s.end / rate]
        for s in segments(labels)
        if not (skip and s.label == NOTHING)
    ]


def _steps(motion: Motion, rate: float) -> int:
    """Feature frames of the whole motion: steps at ``k / rate`` up to its last frame."""
    return math.floor(motion.duration * rate + 1e-9) + 1 if motion.n_frames else 0


def evaluate_continuous(
    model: Recogniser,
    items: Sequence[LabelledFile],
    *,
    settings: PipelineSettings | None = None,
    motions: Mapping[Path, Motion] | None = None,
    rule: Mapping[str, Any] | None = None,
) -> ContinuousEvaluation:
    """Stream every file once, whole, and score the published label against its spans.

    Parameters
    ----------
    model : Recogniser
    items : sequence of LabelledFile
        The spans (rows) of the files; the files are streamed in the order
        they first appear.
    settings : PipelineSettings, optional
        Default: the bundle's window, hop and published-label rule, rejection
        on, room for every file. ``publish_mode`` is ignored (module docstring).
    motions : mapping of path -> Motion, optional
        Whole files already loaded.
    rule : mapping, optional
        What to report as the rule (default: the pipeline's own description).
    """
    files = by_file(items)
    cfg = replace(
        settings or PipelineSettings(max_streams=max(len(files), 1)),
        publish_mode="every",
    )
    pipe = Pipeline(model, cfg)
    loaded = {path: (motions or {}).get(path) or its[0].load_file() for path, its in files.items()}
    known = set(model.classes)
    spans: dict[Path, list[tuple[float, float, str]]] = {}
    for path, its in files.items():
        motion = loaded[path]
        _check_scorable(model, path, motion)
        spans[path] = []
        for it in its:
            i0, i1 = it.frame_range(motion)
            label = it.label if it.label in known else UNKNOWN
            spans[path].append((i0 / motion.frame_rate, i1 / motion.frame_rate, label))
    names = [f"{i}:{path.name}" for i, path in enumerate(files)]
    data = [_stream_frames(loaded[p]) for p in files]
    rates = [float(loaded[p].frame_rate) for p in files]
    preds, _, _, _ = stream_files(pipe, names, [str(p) for p in files], data, rates)
    timelines = [
        timeline(str(path), spans[path], preds[name], _steps(loaded[path], model.rate), model.rate)
        for name, path in zip(names, files, strict=True)
    ]
    scores = [score_stream(tl.truth, tl.published) for tl in timelines]
    return ContinuousEvaluation(
        model=model.info(),
        rule=dict(rule) if rule is not None else pipe.rule_info(),
        timelines=timelines,
        scores=scores,
    )
