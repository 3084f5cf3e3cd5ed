"""Benchmark: cost of each pipeline stage per frame and per window, many streams at once.

S concurrent streams (CMU trials, 120 Hz, all 50 model channels) feed one
frame each per batch, the way a daemon sees single-frame messages from S
producers. For every batch the stages run as in
:class:`motiond.daemon.pipeline.Pipeline`, timed apart:

- **preprocess**: ``MultiStreamPreprocessor.update`` (root features, unwrapping,
  resampling 120 -> 40 Hz) over the batch;
- **project**: one onnxruntime call on the feature frames completed (1 thread;
  with the ``fit`` descriptor block the same call also returns the graph's
  ``fit`` output);
- **window**: ``WindowAccumulator.update`` (O(1) prefix sums per frame, the
  fit costs among them with the ``fit`` block);
- **classify**: ``window_descriptors`` + ``PrototypeMatcher.match`` of the windows
  completed.

Then the same frames go through ``Pipeline.process`` as a whole (stream
bookkeeping, sequence checks and Prediction values included). Printed: us per
raw frame of each stage, and ms per window of projection + window + classify
(what the issue's 0.2 ms per window budget covers; each frame is projected
once and a window of a stream completes every hop = 10 feature frames = 30 raw
frames) and of the whole pipeline.

Run from the repository root::

    .venv/bin/python bench/bench_pipeline.py --model bundles/cmu9          # a trained bundle
    .venv/bin/python bench/bench_pipeline.py --streams 1000 --seconds 5    # trains a quick one
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.daemon.protocol import FrameBlock
from motiond.data import data_root
from motiond.io.loader import load_motion
from motiond.models.multistream import MultiStreamPreprocessor
from motiond.models.recogniser import Recogniser, load_recogniser
from motiond.models.recognition import WindowAccumulator, window_descriptors
from motiond.trainer.labelled import find_labelled
from motiond.trainer.train import TrainConfig, train_bundle

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)

CLASSES = ("walk", "run", "jump", "kick", "golf", "karate", "dance", "sit", "climb")


def quick_bundle(out: Path) -> Path:
    """A nine-class bundle with the default frame budget (what sets the cost) but few rounds."""
    cmu = data_root() / "cmu"
    items = find_labelled(cmu, cmu / "INDEX.tsv", classes=CLASSES)
    train_bundle(out, items, TrainConfig(gpdm_rounds=3, n_jobs=2))
    return out


def stream_frames(model: Recogniser, n_streams: int, n_frames: int) -> np.ndarray:
    """(S, T, D) float32: S streams cycling through CMU trials, each looped to T frames."""
    cmu = data_root() / "cmu"
    items = find_labelled(cmu, cmu / "INDEX.tsv", classes=CLASSES)
    trials = []
    for it in items:
        m = load_motion(it.path)
        cols = [m.channels.index(c) for c in model.channels]
        trials.append(m.frames[:, cols].astype(np.float32))
    out = np.empty((n_streams, n_frames, len(model.channels)), dtype=np.float32)
    for s in range(n_streams):
        t = trials[s % len(trials)]
        start = (37 * s) % len(t)  # different phases
        idx = (start + np.arange(n_frames)) % len(t)
        out[s] = t[idx]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, help="bundle (default: train a quick one)")
    parser.add_argument("--streams", type=int, default=100, help="concurrent streams (100)")
    parser.add_argument("--seconds", type=float, default=5.0, help="stream seconds at 120 Hz (5)")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        model = load_recogniser(args.model or quick_bundle(Path(tmp) / "bundle"))
    n_frames = int(args.seconds * 120)
    data = stream_frames(model, args.streams, n_frames)
    s_count = args.streams
    print(
        f"model {model.name}: {len(model.spaces)} latent spaces, "
        f"{model.matcher.prototypes_.shape[0]} prototypes of {model.matcher.prototypes_.shape[1]} "
        f"numbers (blocks {', '.join(model.spec.blocks)}); "
        f"{s_count} streams x {n_frames} frames (1 frame per stream per batch)"
    )

    prep = MultiStreamPreprocessor(model.preprocessor, capacity=s_count, normalize=False)
    acc = WindowAccumulator(
        model.spec.window,
        model.spec.hop,
        len(model.spaces),
        model.n_latent,
        n_extras=model.spec.n_extras,
        capacity=s_count,
    )
    slots = np.arange(s_count)
    for s in slots:
        prep.open(int(s), 120.0)
        acc.reset(int(s))
    cost = dict.fromkeys(("preprocess", "project", "window", "classify"), 0.0)
    windows = 0
    for t in range(n_frames):
        t0 = time.perf_counter()
        out_slots, feats = prep.update(slots, data[:, t].astype(np.float64))
        t1 = time.perf_counter()
        cost["preprocess"] += t1 - t0
        if out_slots.size == 0:
            continue
        if model.uses_fit:
            lat, fit = model.project_with_fit(feats)
        else:
            lat, fit = model.project(feats), None
        t2 = time.perf_counter()
        rows, sums = acc.update(out_slots, lat, fit)
        t3 = time.perf_counter()
        cost["project"] += t2 - t1
        cost["window"] += t3 - t2
        if rows.size:
            model.matcher.match(window_descriptors(model.spec, sums))
            cost["classify"] += time.perf_counter() - t3
            windows += int(rows.size)

    pipe = Pipeline(model, PipelineSettings(max_streams=s_count))
    names = [f"s{s}" for s in range(s_count)]
    total = 0.0
    n_pred = 0
    for t in range(n_frames):
        blocks = [
            FrameBlock(n, t, t / 120.0, data[s, t : t + 1], None, None) for s, n in enumerate(names)
        ]
        t0 = time.perf_counter()
        preds, errors, _ = pipe.process(blocks)
        total += time.perf_counter() - t0
        n_pred += len(preds)
        assert not errors

    raw = s_count * n_frames
    print(f"\n{'stage':<12} {'us/raw frame':>12} {'ms/window':>10}")
    for name, sec in cost.items():
        print(f"{name:<12} {1e6 * sec / raw:>12.2f} {1e3 * sec / max(windows, 1):>10.4f}")
    budget = cost["project"] + cost["window"] + cost["classify"]
    print(
        f"{'proj+win+cls':<12} {1e6 * budget / raw:>12.2f} {1e3 * budget / max(windows, 1):>10.4f}"
    )
    print(f"{'pipeline':<12} {1e6 * total / raw:>12.2f} {1e3 * total / max(n_pred, 1):>10.4f}")
    print(
        f"\n{windows} windows; whole pipeline {raw / total:,.0f} raw frames/s on one core "
        f"({s_count} streams x 120 Hz = {120 * s_count:,} frames/s needed)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
