"""Window- and file-level scores of a motion classifier.

Definitions (C known labels, n windows):

- **accuracy**: fraction of windows with ``y_pred == y_true``. A window
  predicted ``unknown`` (rejected) counts as an error.
- **confusion**: (C, C + 1) counts; row = true label (in ``labels`` order),
  column = predicted label, the last column being ``unknown``.
- **recall** of class c: ``confusion[c, c] / support[c]`` -- rejected windows
  of c lower it. NaN when c has no test window.
- **precision** of class c: ``confusion[c, c] / (windows predicted c)``;
  rejections are predictions of no class, so they never lower a precision.
  0 when c was never predicted but has support (nothing right was found), NaN
  when c has neither support nor predictions.
- **F1** of class c: ``2 P R / (P + R)`` (0 when P + R = 0), NaN when recall is.
- **macro-F1**: mean F1 over the known labels *with support* (> 0 test
  windows). Classes absent from the test set are left out rather than counted as
  0, so that a fold that tests three classes is scored on those three; their
  wrongly predicted windows still count through the true classes' recall.
- **rejection rate**: fraction of windows predicted ``unknown``.
- **file accuracy** (:func:`file_accuracy`): each file's label is the
  :func:`majority_vote` of its windows; the fraction of files whose vote equals
  their true label.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import SpecError
from motiond.types import FloatArray, IntArray

__all__ = ["Report", "classification_report", "file_accuracy", "majority_vote"]


@dataclass(frozen=True)
class Report:
    """Scores of one set of window predictions (see the module docstring).

    Attributes
    ----------
    labels : tuple of str
        The C known labels, in row order of ``confusion``.
    unknown : str
        The rejection label (last column of ``confusion``).
    n : int
        Windows scored.
    accuracy, macro_f1, rejection_rate : float
    support : (C,) int array
        Test windows per true label.
    recall, precision, f1 : (C,) float arrays
        Per label, NaN where undefined.
    confusion : (C, C + 1) int array
    """

    labels: tuple[str, ...]
    unknown: str
    n: int
    accuracy: float
    macro_f1: float
    rejection_rate: float
    support: IntArray
    recall: FloatArray
    precision: FloatArray
    f1: FloatArray
    confusion: IntArray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form with a fixed key order; NaN becomes None."""

        def num(v: float) -> float | None:
            return None if np.isnan(v) else float(v)

        return {
            "labels": list(self.labels),
            "unknown": self.unknown,
            "n": self.n,
            "accuracy": num(self.accuracy),
            "macro_f1": num(self.macro_f1),
            "rejection_rate": num(self.rejection_rate),
            "per_class": {
                label: {
                    "support": int(self.support[i]),
                    "recall": num(self.recall[i]),
                    "precision": num(self.precision[i]),
                    "f1": num(self.f1[i]),
                }
                for i, label in enumerate(self.labels)
            },
            "confusion": {
                "rows": list(self.labels),
                "columns": [*self.labels, self.unknown],
                "counts": self.confusion.tolist(),
            },
        }

    def format(self) -> str:
        """Aligned text: the summary line, per-class table, then the confusion matrix."""

        def pct(v: float) -> str:
            return "   -" if np.isnan(v) else f"{v:.2f}"

        width = max(len(s) for s in [*self.labels, self.unknown, "class"])
        lines = [
            f"windows {self.n}  accuracy {pct(self.accuracy)}  macro-F1 {pct(self.macro_f1)}  "
            f"rejected {pct(self.rejection_rate)}",
            f"{'class':<{width}}  support  recall  precision    f1",
        ]
        for i, label in enumerate(self.labels):
            lines.append(
                f"{label:<{width}}  {self.support[i]:>7d}  {pct(self.recall[i]):>6}  "
                f"{pct(self.precision[i]):>9}  {pct(self.f1[i]):>4}"
            )
        columns = [*self.labels, self.unknown]
        cell = max(max(len(c) for c in columns), len(str(int(self.confusion.max(initial=0)))))
        lines.append("confusion (rows true, columns predicted)")
        lines.append(" " * width + "  " + " ".join(f"{c:>{cell}}" for c in columns))
        for i, label in enumerate(self.labels):
            row = " ".join(f"{int(v):>{cell}d}" for v in self.confusion[i])
            lines.append(f"{label:<{width}}  {row}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()


def _as_labels(name: str, values: ArrayLike) -> list[str]:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise SpecError(f"{name} must be a 1-D sequence of labels, got shape {arr.shape}")
    return [str(v) for v in arr.tolist()]


def classification_report(
    y_true: ArrayLike, y_pred: ArrayLike, labels: Sequence[str], *, unknown: str = "unknown"
) -> Report:
    """Score window predictions against true labels.

    Parameters
    ----------
    y_true : (n,) sequence of str
        True label of each window; each must be one of ``labels``.
    y_pred : (n,) sequence of str
        Predicted label of each window: one of ``labels`` or ``unknown``.
    labels : sequence of C str
        The known classes, in the order of the report's rows.
    unknown : str
        The label a classifier emits when it rejects a window.

    Returns
    -------
    Report

    Raises
    ------
    SpecError
        On length mismatch, duplicate labels, ``unknown`` among ``labels``, or a
        label outside the allowed set (the message lists the offenders).
    """
    labels = tuple(str(c) for c in labels)
    if len(set(labels)) != len(labels) or not labels:
        raise SpecError(f"labels must be a non-empty list of distinct names, got {list(labels)}")
    if unknown in labels:
        raise SpecError(f"the rejection label {unknown!r} must not be one of the known labels")
    true = _as_labels("y_true", y_true)
    pred = _as_labels("y_pred", y_pred)
    if len(true) != len(pred):
        raise SpecError(
            f"y_true has {len(true)} labels and y_pred {len(pred)}; expected one pair per window"
        )
    index = {c: i for i, c in enumerate(labels)}
    bad_true = sorted(set(true) - set(labels))
    if bad_true:
        raise SpecError(f"y_true has labels {bad_true} outside labels {list(labels)}")
    columns = {**index, unknown: len(labels)}
    bad_pred = sorted(set(pred) - set(columns))
    if bad_pred:
        raise SpecError(
            f"y_pred has labels {bad_pred}; expected one of {list(labels)} or {unknown!r}"
        )

    n_cls = len(labels)
    confusion = np.zeros((n_cls, n_cls + 1), dtype=np.int64)
    if true:
        np.add.at(confusion, ([index[t] for t in true], [columns[p] for p in pred]), 1)
    n = len(true)
    hits = np.diag(confusion[:, :n_cls]).astype(np.float64)
    support = confusion.sum(axis=1)
    predicted = confusion[:, :n_cls].sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(support > 0, hits / support, np.nan)
        precision = np.where(predicted > 0, hits / predicted, np.where(support > 0, 0.0, np.nan))
        denom = precision + recall
        f1 = np.where(denom > 0, 2 * precision * recall / denom, 0.0)
    f1 = np.where(np.isnan(recall), np.nan, f1)
    present = support > 0
    return Report(
        labels=labels,
        unknown=unknown,
        n=n,
        accuracy=float(hits.sum() / n) if n else float("nan"),
        macro_f1=float(f1[present].mean()) if present.any() else float("nan"),
        rejection_rate=float(confusion[:, n_cls].sum() / n) if n else float("nan"),
        support=support,
        recall=recall,
        precision=precision,
        f1=f1,
        confusion=confusion,
    )


def majority_vote(
    file_ids: ArrayLike, y_pred: ArrayLike, *, unknown: str = "unknown"
) -> dict[Hashable, str]:
    """Each file's label by majority vote of its windows.

    Parameters
    ----------
    file_ids : (n,) sequence
        File (or trial) id of each window.
    y_pred : (n,) sequence of str
        Predicted label of each window.
    unknown : str
        Rejected windows do not vote; a file whose windows were all rejected
        gets ``unknown``.

    Returns
    -------
    dict
        File id -> voted label, files in order of first appearance. A tie goes
        to the tied label whose first vote came earliest (what a streaming
        tally that only switches on a strict majority would show).
    """
    ids = np.asarray(file_ids).tolist()
    pred = _as_labels("y_pred", y_pred)
    if len(ids) != len(pred):
        raise SpecError(
            f"file_ids has {len(ids)} entries and y_pred {len(pred)}; expected one per window"
        )
    # dicts keep insertion order, so each tally also records first-vote order.
    tallies: dict[Hashable, dict[str, int]] = {}
    for f, p in zip(ids, pred, strict=True):
        tally = tallies.setdefault(f, {})
        if p != unknown:
            tally[p] = tally.get(p, 0) + 1
    out: dict[Hashable, str] = {}
    for f, tally in tallies.items():
        if not tally:
            out[f] = unknown
            continue
        best = max(tally.values())
        out[f] = next(label for label, count in tally.items() if count == best)
    return out


def file_accuracy(
    file_ids: ArrayLike,
    y_true: ArrayLike,
    y_pred: ArrayLike,
    *,
    unknown: str = "unknown",
) -> tuple[float, dict[Hashable, str]]:
    """Fraction of files whose :func:`majority_vote` equals their true label.

    Parameters
    ----------
    file_ids, y_true, y_pred : (n,) sequences
        Per window: file id, true label (constant within a file), prediction.

    Returns
    -------
    accuracy : float
        NaN for no windows.
    votes : dict
        File id -> voted label.

    Raises
    ------
    SpecError
        If one file has windows with different true labels.
    """
    ids = np.asarray(file_ids).tolist()
    true = _as_labels("y_true", y_true)
    truth: dict[Hashable, str] = {}
    for f, t in zip(ids, true, strict=True):
        if truth.setdefault(f, t) != t:
            raise SpecError(f"file {f!r} has windows labelled {truth[f]!r} and {t!r}; expected one")
    votes = majority_vote(ids, y_pred, unknown=unknown)
    if not votes:
        return float("nan"), votes
    return float(np.mean([votes[f] == truth[f] for f in votes])), votes
