"""Per-frame cost of preprocessing many streams (not a test).

Raw CMU frames (the paper's 50 DOFs; ``$MOTIOND_DATA/cmu``), 120 Hz in, 40 Hz
out, normalised, one core. Prints the cost per input frame of

- one ``PreprocessStream`` per stream, fed one frame per ``update`` call;
- ``MultiStreamPreprocessor.update`` on batches of 1000 streams x 1 frame
  (the daemon's common case) and of 100 streams x 32 frames, streams in a
  shuffled order, with the default closed-form rotation and with ``exact=True``
  (scipy's, as PreprocessStream). Target: under 3 us for 1000 x 1.

Usage::

    .venv/bin/python bench/bench_multistream.py [--quick] [--repeat 5]
"""

from __future__ import annotations

import argparse
import importlib
import platform
import sys
import time

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.io.loader import load_motion
from motiond.models.multistream import MultiStreamPreprocessor
from motiond.models.preprocess import Preprocessor

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far: this follows the imports, and loads scipy's BLAS
# build (the exact mode's scipy would load it later) first.
importlib.import_module("scipy.linalg")
threadpool_limits(1)

RATE = 120.0
TRIALS = ["35/35_01", "64/64_01", "05/05_06", "14/14_32", "16/16_15"]


def frames_of(raw: NDArray[np.float64], n_streams: int, n_frames: int) -> NDArray[np.float64]:
    """(n_streams, n_frames, D_in): each stream starts at a different place of ``raw``."""
    start = (np.arange(n_streams) * 37) % (raw.shape[0] - n_frames)
    return np.stack([raw[a : a + n_frames] for a in start])


def per_stream(spec: Preprocessor, x: NDArray[np.float64], repeat: int) -> float:
    """Microseconds per frame: one PreprocessStream per stream, one frame per call."""
    n_streams, n_frames, _ = x.shape
    best = np.inf
    for _ in range(repeat):
        streams = [spec.stream(RATE) for _ in range(n_streams)]
        start = time.perf_counter()
        for t in range(n_frames):
            for i, stream in enumerate(streams):
                stream.update(x[i, t : t + 1])
        best = min(best, time.perf_counter() - start)
    return best / (n_streams * n_frames) * 1e6


def batched(
    spec: Preprocessor, x: NDArray[np.float64], chunk: int, repeat: int, exact: bool
) -> tuple[float, int]:
    """Microseconds per frame and outputs: batches of every stream x ``chunk`` frames."""
    n_streams, n_frames, width = x.shape
    # One batch per chunk: every stream's next `chunk` frames, the streams in a shuffled
    # order (messages do not arrive sorted by slot).
    perm = np.random.default_rng(0).permutation(n_streams)
    slots = np.repeat(perm, chunk)
    batches = [
        x[perm, t : t + chunk].reshape(-1, width) for t in range(0, n_frames - chunk + 1, chunk)
    ]
    best, n_out = np.inf, 0
    for _ in range(repeat):
        ms = MultiStreamPreprocessor(spec, capacity=n_streams, normalize=True, exact=exact)
        for slot in range(n_streams):
            ms.open(slot, RATE)
        # Warm-up past the stream start, stream i by 1 + i % 3 frames: output phases differ,
        # so every batch completes about a third of the streams' outputs.
        warm = np.repeat(perm, 1 + perm % 3)
        ms.update(warm, x[warm, 0])
        n_out = 0
        start = time.perf_counter()
        for batch in batches[1:]:
            n_out += ms.update(slots, batch)[0].shape[0]
        best = min(best, time.perf_counter() - start)
    return best / (n_streams * chunk * (len(batches) - 1)) * 1e6, n_out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    cmu = data_root() / "cmu"
    paths = [cmu / f"{name}.amc" for name in TRIALS]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        print(f"missing {missing[0]}: set MOTIOND_DATA to the folder holding cmu/", file=sys.stderr)
        sys.exit(2)
    motions = [load_motion(p) for p in paths]
    assert all(m.frame_rate == RATE for m in motions)
    spec = Preprocessor(target_rate=40.0, scale="std").fit(motions)
    raw = np.concatenate([spec.inputs(m) for m in motions])
    seconds = 1.0 if args.quick else 3.0
    n_frames = int(seconds * RATE)
    print(
        f"motiond preprocess, {len(spec.input_channels_)} inputs -> {len(spec.feature_names_)} "
        f"features, {RATE:g} -> {spec.rate_:g} Hz; numpy {np.__version__}, "
        f"Python {platform.python_version()}, {platform.machine()}; best of {args.repeat}"
    )
    x_one = frames_of(raw, 1000, n_frames)
    x_32 = frames_of(raw, 100, n_frames)
    # Per-stream calls are slow: time 100 streams (the per-frame cost does not depend on it).
    single = per_stream(spec, x_one[:100, : n_frames // 3], max(1, args.repeat // 2))
    print(f"{'case':<52} {'us/frame':>9} {'frames/s':>11}")
    print(f"{'PreprocessStream.update, 1 frame per call':<52} {single:9.2f} {1e6 / single:11.0f}")
    for label, x, chunk in (("1000 streams x 1 frame", x_one, 1), ("100 streams x 32", x_32, 32)):
        for exact in (False, True):
            cost, _ = batched(spec, x, chunk, args.repeat, exact)
            name = f"MultiStream.update, {label}" + (", exact" if exact else "")
            print(f"{name:<52} {cost:9.2f} {1e6 / cost:11.0f}")


if __name__ == "__main__":
    main()
