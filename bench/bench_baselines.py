"""Benchmark: raw-pose 1-NN and DTW 1-NN baselines on the subject-grouped folds.

The reference numbers any learnt recogniser has to beat, on the same folds it is
developed against (:func:`motiond.trainer.folds.subject_folds`; nine classes,
``box`` left out as in the issue's evaluation):

- every labelled AMC of ``$MOTIOND_DATA/cmu/INDEX.tsv`` of the nine classes is
  loaded once;
- per fold, one ``Preprocessor(target_rate=40)`` is fitted on the fold's
  training files only and applied to its training and test files;
- each trial is cut into 1 s windows (40 frames) every 0.25 s (10 frames),
  exactly the windows a stream would classify (window j holds frames
  ``j*hop .. j*hop + W - 1``, the rule of the models' ``window_sums``);
- **raw 1-NN**: a window is the flattened (40 x 50) vector; its label is the
  training window at the smallest Euclidean distance, all test windows of a
  fold at once via ``|a|^2 - 2 a.b + |b|^2`` (one matmul);
- **DTW 1-NN**: the same, with the multivariate DTW distance of tslearn
  (``cdist_dtw``, squared-Euclidean local cost, Sakoe-Chiba band of
  ``--dtw-radius`` frames). ``--dtw-stride k`` scores only every k-th test
  window of each test file (window 0, k, 2k, ...), to bound its cost;
  the raw 1-NN is also reported on that same subset so the two compare
  like for like.

Per fold and overall (pooled windows of all folds): window accuracy, macro-F1
(over classes with test windows), file accuracy (majority vote of a file's
windows), the mean cost per test window in ms (distance computation and arg-min
against the fold's training windows, one thread; for the raw 1-NN batched per
fold, plus the latency of single-window calls, which is what a daemon pays), and
the pooled confusion matrices. Subject folds (unseen person) and trial folds
(single-subject classes, person seen in training) are also summarised apart.

Run from the repository root (needs the bench extra: ``pip install -e '.[bench]'``)::

    .venv/bin/python bench/bench_baselines.py                  # about 3 minutes
    .venv/bin/python bench/bench_baselines.py --dtw-stride 4   # faster, DTW on 1/4
    .venv/bin/python bench/bench_baselines.py --no-dtw
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.io.labels import read_index
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.preprocess import Preprocessor
from motiond.trainer.folds import Fold, subject_folds
from motiond.trainer.scores import classification_report, file_accuracy

# One BLAS/OpenMP thread: per-window costs are then those of a single-threaded
# daemon. threadpoolctl reaches the libraries loaded so far: this follows the
# imports, and loads tslearn (DTW, the bench extra) first, with the BLAS build and
# OpenMP runtime it brings.
with contextlib.suppress(ImportError):
    importlib.import_module("tslearn.metrics")
threadpool_limits(1)

FloatArray = NDArray[np.float64]

CLASSES = ("walk", "run", "jump", "kick", "golf", "karate", "dance", "sit", "climb")
RATE = 40.0
WINDOW = 40  # 1.0 s at 40 Hz
HOP = 10  # 0.25 s


@dataclass
class Pooled:
    """Predictions of one method, pooled over folds."""

    y_true: list[str] = field(default_factory=list)
    y_pred: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, y_true: Sequence[str], y_pred: Sequence[str], files: Sequence[str]) -> None:
        self.y_true += list(y_true)
        self.y_pred += list(y_pred)
        self.files += list(files)


def sliding_windows(frames: FloatArray, window: int, hop: int) -> FloatArray:
    """(n, W, F) windows ``frames[j*hop : j*hop + W]`` of (T, F) frames, as a stream cuts them.

    ``n = (T - W) // hop + 1`` (0 when T < W): a trailing partial hop is
    dropped, as a stream would not have classified it yet. A read-only view.
    """
    if frames.shape[0] < window:
        return np.empty((0, window, frames.shape[1]), dtype=frames.dtype)
    # sliding_window_view gives (T - W + 1, F, W); move the window axis before F.
    return np.swapaxes(sliding_window_view(frames, window, axis=0)[::hop], 1, 2)


def windows_of(
    spec: Preprocessor, motions: dict[str, Motion], files: Sequence[str], labels: dict[str, str]
) -> tuple[FloatArray, list[str], list[str]]:
    """(n, W, F) windows of ``files`` through ``spec``, with each window's label and file."""
    chunks, ys, fs = [], [], []
    for f in files:
        w = sliding_windows(spec.transform(motions[f]), WINDOW, HOP)
        chunks.append(w)
        ys += [labels[f]] * len(w)
        fs += [f] * len(w)
    width = len(spec.feature_names_)
    x = np.concatenate(chunks) if chunks else np.empty((0, WINDOW, width))
    return x, ys, fs


def nn_euclidean(train: FloatArray, train_sq: FloatArray, test: FloatArray) -> NDArray[np.intp]:
    """Index of the nearest (flattened, Euclidean) training window of each test window.

    ``train`` is (N, W*F) flattened training windows and ``train_sq`` their (N,)
    squared norms, computed once per fold like a model's stored state.
    """
    a = test.reshape(len(test), -1)
    # |a|^2 is the same for every candidate of a row, so the arg-min needs only -2ab + |b|^2.
    d2 = train_sq[None, :] - 2.0 * (a @ train.T)
    nearest: NDArray[np.intp] = np.argmin(d2, axis=1)
    return nearest


def nn_dtw(train: FloatArray, test: FloatArray, radius: int) -> NDArray[np.intp]:
    """Index of the nearest training window of each test window under banded DTW."""
    from tslearn.metrics import cdist_dtw

    d = cdist_dtw(test, train, global_constraint="sakoe_chiba", sakoe_chiba_radius=radius, n_jobs=1)
    nearest: NDArray[np.intp] = np.argmin(np.asarray(d), axis=1)
    return nearest


def subset_mask(files: Sequence[str], stride: int) -> NDArray[np.bool_]:
    """Every ``stride``-th window of each file, from its first (deterministic)."""
    mask = np.zeros(len(files), dtype=bool)
    k, prev = 0, None
    for i, f in enumerate(files):
        k = 0 if f != prev else k + 1
        prev = f
        mask[i] = k % stride == 0
    return mask


def summarise(name: str, pooled: Pooled, labels: Sequence[str]) -> dict[str, float]:
    rep = classification_report(pooled.y_true, pooled.y_pred, labels)
    facc, _ = file_accuracy(pooled.files, pooled.y_true, pooled.y_pred)
    return {
        "windows": rep.n,
        "accuracy": rep.accuracy,
        "macro_f1": rep.macro_f1,
        "file_acc": facc,
        "ms": 1000.0 * pooled.seconds / max(rep.n, 1),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="folder holding cmu/")
    parser.add_argument("--dtw-stride", type=int, default=1, help="DTW on every k-th window")
    parser.add_argument("--dtw-radius", type=int, default=8, help="Sakoe-Chiba radius (frames)")
    parser.add_argument("--no-dtw", action="store_true", help="skip the DTW baseline")
    parser.add_argument(
        "--latency-windows", type=int, default=10, help="single-window timings per fold (raw)"
    )
    args = parser.parse_args(argv)
    if args.dtw_stride < 1 or args.dtw_radius < 0:
        parser.error("--dtw-stride must be >= 1 and --dtw-radius >= 0")
    if not args.no_dtw:
        try:
            import tslearn  # noqa: F401
        except ImportError:
            parser.error("DTW needs tslearn: pip install -e '.[bench]' (or pass --no-dtw)")

    t_start = time.perf_counter()
    cmu = (args.data or data_root()) / "cmu"
    rows = read_index(cmu / "INDEX.tsv")
    folds: list[Fold] = subject_folds(rows, classes=CLASSES)
    labels = {r.file: r.label for r in rows if r.label in CLASSES}
    motions = {f: load_motion(cmu / f) for f in sorted(labels)}
    print(
        f"{len(motions)} trials, {len(CLASSES)} classes, {len(folds)} folds "
        f"({sum(f.kind == 'subject' for f in folds)} subject, "
        f"{sum(f.kind == 'trial' for f in folds)} trial); windows {WINDOW} frames at "
        f"{RATE:g} Hz, hop {HOP}; DTW radius {args.dtw_radius}, stride {args.dtw_stride}"
    )

    if not args.no_dtw:
        # Compile tslearn's numba kernels now, so that no fold's timing includes it.
        nn_dtw(np.zeros((2, WINDOW, 2)), np.zeros((1, WINDOW, 2)), args.dtw_radius)
    single_ms: list[float] = []

    methods = ["raw", "raw@dtw-subset", "dtw"] if not args.no_dtw else ["raw"]
    pooled = {kind: {m: Pooled() for m in methods} for kind in ("all", "subject", "trial")}
    header = f"{'fold':<22} {'train':>5} {'test':>5}  {'raw acc':>7} {'raw ms':>6}" + (
        "" if args.no_dtw else f"  {'dtw n':>5} {'dtw acc':>7} {'dtw ms':>6}"
    )
    print(header)
    for fold in folds:
        spec = Preprocessor(target_rate=RATE).fit([motions[f] for f in fold.train_files])
        x_tr, y_tr, _ = windows_of(spec, motions, fold.train_files, labels)
        x_te, y_te, f_te = windows_of(spec, motions, fold.test_files, labels)
        y_tr_arr = np.asarray(y_tr)
        flat_tr = np.ascontiguousarray(x_tr.reshape(len(x_tr), -1))
        sq_tr = (flat_tr * flat_tr).sum(axis=1)
        t0 = time.perf_counter()
        raw_pred = y_tr_arr[nn_euclidean(flat_tr, sq_tr, x_te)].tolist() if len(x_te) else []
        raw_s = time.perf_counter() - t0
        # What a daemon pays per window: one query against all training windows.
        for i in range(min(args.latency_windows, len(x_te))):
            t0 = time.perf_counter()
            nn_euclidean(flat_tr, sq_tr, x_te[i : i + 1])
            single_ms.append(1000.0 * (time.perf_counter() - t0))
        results = {"raw": (y_te, raw_pred, f_te, raw_s)}
        line = (
            f"{fold.name:<22} {len(x_tr):>5} {len(x_te):>5}  "
            f"{np.mean(np.asarray(raw_pred) == y_te) if y_te else float('nan'):>7.3f} "
            f"{1000 * raw_s / max(len(x_te), 1):>6.2f}"
        )
        if not args.no_dtw:
            mask = subset_mask(f_te, args.dtw_stride)
            sub = np.flatnonzero(mask)
            ys = [y_te[i] for i in sub]
            fs = [f_te[i] for i in sub]
            t0 = time.perf_counter()
            dtw_pred = (
                y_tr_arr[nn_dtw(x_tr, x_te[sub], args.dtw_radius)].tolist() if len(sub) else []
            )
            dtw_s = time.perf_counter() - t0
            results["dtw"] = (ys, dtw_pred, fs, dtw_s)
            results["raw@dtw-subset"] = (ys, [raw_pred[i] for i in sub], fs, 0.0)
            line += (
                f"  {len(sub):>5} "
                f"{np.mean(np.asarray(dtw_pred) == ys) if ys else float('nan'):>7.3f} "
                f"{1000 * dtw_s / max(len(sub), 1):>6.2f}"
            )
        print(line, flush=True)
        for kind in ("all", fold.kind):
            for m, (yt, yp, fs_, secs) in results.items():
                pooled[kind][m].add(yt, yp, fs_)
                pooled[kind][m].seconds += secs

    print("\nPooled over folds (macro-F1 over classes with test windows)")
    print(
        f"{'folds':<8} {'method':<15} {'windows':>7} {'win acc':>7} {'macro-F1':>8} "
        f"{'file acc':>8} {'ms/win':>7}"
    )
    for kind in ("all", "subject", "trial"):
        for m in methods:
            s = summarise(m, pooled[kind][m], CLASSES)
            ms = "-" if m == "raw@dtw-subset" else f"{s['ms']:.2f}"
            print(
                f"{kind:<8} {m:<15} {s['windows']:>7d} {s['accuracy']:>7.3f} "
                f"{s['macro_f1']:>8.3f} {s['file_acc']:>8.3f} {ms:>7}"
            )
    if single_ms:
        q = np.percentile(single_ms, [50, 90])
        print(
            f"raw 1-NN, one window per call ({len(single_ms)} calls): "
            f"median {q[0]:.2f} ms, p90 {q[1]:.2f} ms"
        )
    for m in methods:
        if m == "raw@dtw-subset":
            continue
        p = pooled["all"][m]
        print(f"\n{m} 1-NN, all folds pooled")
        print(classification_report(p.y_true, p.y_pred, CLASSES).format())
    print(f"\ntotal wall time {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
