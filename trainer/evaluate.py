"""``motiond evaluate``: stream labelled files through the daemon's pipeline and score it.

Every file becomes one stream of raw frames at its own rate, declaring its
channel names like a producer would; all files are streamed *concurrently*,
one frame per stream per :meth:`~motiond.daemon.pipeline.Pipeline.process`
call, so the windowing, the batched projection, the invariants and the
matching are exactly what ``motiond serve`` runs. Each file's stream is
flushed at its end (the resampler's last frames).

This module is the trainer's one documented edge into the daemon: it imports
:mod:`motiond.daemon.pipeline` (with the ``events`` and ``protocol`` types the
pipeline takes and returns) because it scores the daemon's own socket-free
:class:`~motiond.daemon.pipeline.Pipeline`, not a re-implementation of it,
so an evaluation measures what production runs. Nothing else in
``motiond.trainer`` imports the daemon (``tests/system/test_layering.py``
checks it).

A window's true label is its file's. Files of classes the recogniser does not
know (``motiond train --exclude-class X``) are scored apart, as the rejection
test: the fraction of their windows published as ``unknown``.

The JSON form (``--json``) is documented in docs/evaluation.md.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from motiond.daemon.events import Prediction
from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.daemon.protocol import FrameBlock
from motiond.errors import MotiondError, SpecError
from motiond.models.matching import UNKNOWN
from motiond.models.motion import Motion
from motiond.models.recogniser import Recogniser
from motiond.trainer.labelled import LabelledFile, load_items
from motiond.trainer.scores import Report, classification_report, file_accuracy, majority_vote

__all__ = ["EVALUATION_FORMAT", "EVALUATION_VERSION", "Evaluation", "evaluate", "stream_files"]

EVALUATION_FORMAT = "motiond-evaluation"
#: Version of the ``--json`` layout (docs/evaluation.md).
EVALUATION_VERSION = 1


@dataclass
class Evaluation:
    """Scores of one model on labelled files.

    Attributes
    ----------
    model : dict
        ``name``, ``version``, ``sha256`` of the model.
    report : Report
        Window-level scores on files of known classes.
    file_accuracy : float
        Majority vote per file (known classes).
    files : list of dict
        Per file: ``file``, ``label``, ``predicted`` (majority), ``windows``,
        ``correct`` (windows), ``unknown`` (windows rejected).
    unseen : dict of class -> dict
        Classes the model does not know: ``windows`` and ``unknown_rate``.
    known_rejected : float
        Fraction of known-class windows published as ``unknown``.
    seconds : float
        Wall time in the pipeline (all stages, all files).
    inference_seconds : float
        Of which onnxruntime calls.
    frames : int
        Raw frames streamed.
    windows : int
        Windows classified (all files).
    predictions : dict of file -> list of Prediction
    """

    model: dict[str, str]
    report: Report
    file_accuracy: float
    files: list[dict[str, Any]]
    unseen: dict[str, dict[str, float]]
    known_rejected: float
    seconds: float
    inference_seconds: float
    frames: int
    windows: int
    predictions: dict[str, list[Prediction]] = field(repr=False, default_factory=dict)

    @property
    def ms_per_window(self) -> float:
        """Pipeline time per classified window (ms), preprocessing included."""
        return 1000.0 * self.seconds / max(self.windows, 1)

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` document (docs/evaluation.md)."""
        rep = self.report.to_dict()
        return {
            "format": EVALUATION_FORMAT,
            "version": EVALUATION_VERSION,
            "model": self.model,
            "windows": rep["n"],
            "accuracy": rep["accuracy"],
            "macro_f1": rep["macro_f1"],
            "rejection_rate": rep["rejection_rate"],
            "file_accuracy": self.file_accuracy,
            "per_class": rep["per_class"],
            "confusion": rep["confusion"],
            "files": self.files,
            "rejection": {"known_rejected": self.known_rejected, "unseen": self.unseen},
            "cost": {
                "frames": self.frames,
                "windows_all": self.windows,
                "seconds": self.seconds,
                "ms_per_window": self.ms_per_window,
                "inference_ms_per_window": 1000.0 * self.inference_seconds / max(self.windows, 1),
                "us_per_frame": 1e6 * self.seconds / max(self.frames, 1),
            },
        }

    def format(self) -> str:
        """Human-readable summary."""
        lines = [
            f"model {self.model['name']} (sha256 {self.model['sha256'][:12]})",
            self.report.format(),
            f"file accuracy {self.file_accuracy:.3f} "
            f"({sum(f['label'] == f['predicted'] for f in self.files if f['known'])}"
            f"/{sum(f['known'] for f in self.files)} files)",
            f"known windows rejected {self.known_rejected:.3f}",
        ]
        for c, u in self.unseen.items():
            lines.append(
                f"unseen class {c}: {u['windows']:.0f} windows, {u['unknown_rate']:.3f} unknown"
            )
        lines.append(
            f"cost {self.ms_per_window:.3f} ms per window in the pipeline "
            f"({1e6 * self.seconds / max(self.frames, 1):.1f} us per raw frame; "
            f"{1000.0 * self.inference_seconds / max(self.windows, 1):.3f} ms of it onnxruntime)"
        )
        return "\n".join(lines)

    def dump_json(self) -> str:
        """The ``--json`` document as text."""
        return json.dumps(self.to_dict(), indent=1)


def _stream_frames(motion: Motion) -> tuple[NDArray[np.float32], tuple[str, ...]]:
    """The motion's raw frames as float32, all its channels (the stream declares them)."""
    return np.ascontiguousarray(motion.frames, dtype=np.float32), tuple(motion.channels)


def _check_scorable(model: Recogniser, path: Path, motion: Motion) -> None:
    """Refuse a file whose conventions the bundle was not trained with, naming it.

    The pipeline takes channels by name only; a file of another root rotation
    order, up axis or length unit would be scored, wrongly, without this.
    """
    try:
        model.preprocessor.inputs(motion)
    except MotiondError as err:
        detail = str(err).removeprefix(f"{motion.source}: ").removeprefix(f"{path}: ")
        raise SpecError(f"{path}: cannot be scored with this bundle: {detail}") from None
    trained = (model.manifest.get("units") or {}).get("length_unit_m")
    unit = motion.length_unit_m
    if trained is not None and unit is not None and not math.isclose(unit, trained):
        raise SpecError(
            f"{path}: its lengths are in units of {unit:g} m, the bundle was trained on "
            f"{trained:g} m; convert the file's translations first"
        )


def stream_files(
    pipe: Pipeline,
    names: Sequence[str],
    sources: Sequence[str],
    data: Sequence[tuple[NDArray[np.float32], tuple[str, ...]]],
    rates: Sequence[float],
) -> tuple[dict[str, list[Prediction]], float, float, int]:
    """Stream every motion through ``pipe`` concurrently, one frame per stream per call.

    Each stream declares its channels and rate in its first message, its
    frame t has the time ``t / rate``, and it is flushed after its last frame.

    Parameters
    ----------
    pipe : Pipeline
    names : sequence of S str
        Stream ids.
    sources : sequence of S str
        What each stream is (a path), for errors.
    data : sequence of S ((T_i, D_i) float32 array, channels)
    rates : sequence of S float

    Returns
    -------
    predictions : dict of stream -> list of Prediction
    seconds, inference_seconds : float
        Wall time in the pipeline, and of it in onnxruntime.
    windows : int
    """
    path_of = dict(zip(names, sources, strict=True))
    preds: dict[str, list[Prediction]] = {n: [] for n in names}
    seconds = 0.0
    inference = 0.0
    n_windows = 0
    longest = max((d[0].shape[0] for d in data), default=0)
    for t in range(longest):
        blocks = []
        for name, (frames, channels), rate in zip(names, data, rates, strict=True):
            if t < frames.shape[0]:
                first = t == 0
                blocks.append(
                    FrameBlock(
                        name,
                        t,
                        t / rate,
                        frames[t : t + 1],
                        channels if first else None,
                        rate if first else None,
                    )
                )
        t0 = time.perf_counter()
        out, errors, stats = pipe.process(blocks)
        seconds += time.perf_counter() - t0
        if errors:
            refused = errors[0]
            raise SpecError(
                f"{path_of[str(refused.stream)]}: the pipeline refused its frames "
                f"({refused.reason}: {refused.detail})"
            )
        inference += sum(stats.inference_seconds)
        n_windows += stats.windows
        for p in out:
            preds[p.stream].append(p)
        for name, (frames, _), _rate in zip(names, data, rates, strict=True):
            if t == frames.shape[0] - 1:
                t0 = time.perf_counter()
                tail, st = pipe.flush(name)
                seconds += time.perf_counter() - t0
                inference += sum(st.inference_seconds)
                n_windows += st.windows
                preds[name] += tail
    return preds, seconds, inference, n_windows


def evaluate(
    model: Recogniser,
    items: Sequence[LabelledFile],
    *,
    settings: PipelineSettings | None = None,
    motions: Mapping[Path, Motion] | None = None,
) -> Evaluation:
    """Stream every file through a fresh :class:`Pipeline` and score the windows.

    Parameters
    ----------
    model : Recogniser
    items : sequence of LabelledFile
    settings : PipelineSettings, optional
        Default: the bundle's window, hop and smoothing, rejection on, and
        room for every file as its own stream.
    motions : mapping of path -> Motion, optional
        Already loaded whole files. An item with a span is its own clip (its
        part of the file).
    """
    cfg = settings or PipelineSettings(max_streams=max(len(items), 1))
    pipe = Pipeline(model, cfg)
    loaded = load_items(items, motions)
    for it in items:
        _check_scorable(model, it.path, loaded[it])
    names = [f"{i}:{it.path.name}" for i, it in enumerate(items)]
    path_of = dict(zip(names, (it.path for it in items), strict=True))
    data = [_stream_frames(loaded[it]) for it in items]
    rates = [float(loaded[it].frame_rate) for it in items]
    preds, seconds, inference, n_windows = stream_files(
        pipe, names, [str(p) for p in path_of.values()], data, rates
    )

    classes = model.classes
    y_true: list[str] = []
    y_pred: list[str] = []
    files: list[str] = []
    per_file: list[dict[str, Any]] = []
    unseen: dict[str, list[str]] = {}
    for name, it in zip(names, items, strict=True):
        labels = [p.label for p in preds[name]]
        known = it.label in classes
        if known:
            y_true += [it.label] * len(labels)
            y_pred += labels
            files += [str(it)] * len(labels)
        else:
            unseen.setdefault(it.label, []).extend(labels)
        per_file.append(
            {
                "file": str(it),
                "label": it.label,
                "known": known,
                "predicted": majority_vote([name] * len(labels), labels)[name] if labels else None,
                "windows": len(labels),
                "correct": sum(lab == it.label for lab in labels),
                "unknown": sum(lab == UNKNOWN for lab in labels),
            }
        )
    report = classification_report(y_true, y_pred, classes)
    facc = file_accuracy(files, y_true, y_pred)[0] if files else float("nan")
    known_rejected = float(np.mean([p == UNKNOWN for p in y_pred])) if y_pred else float("nan")
    unseen_scores = {
        c: {"windows": float(len(v)), "unknown_rate": float(np.mean([p == UNKNOWN for p in v]))}
        for c, v in unseen.items()
        if v
    }
    return Evaluation(
        model=model.info(),
        report=report,
        file_accuracy=float(facc),
        files=per_file,
        unseen=unseen_scores,
        known_rejected=known_rejected,
        seconds=seconds,
        inference_seconds=inference,
        frames=int(sum(d[0].shape[0] for d in data)),
        windows=n_windows,
        predictions={str(it): preds[n] for n, it in zip(names, items, strict=True)},
    )
