"""Benchmark: the exported multi-class projection graph in onnxruntime against numpy.

Times microseconds per frame for batches of 1, 40 and 400 frames, one
thread on both sides (onnxruntime: one intra-op thread, no spinning, as
:func:`~motiond.trainer.onnx_export.load_session` sets it; numpy: one BLAS
thread), of projecting frames into C class latent spaces of M centres each
(default 9 x 400, F = 50, Q = 3: the default training budget).

The models are real :class:`~motiond.trainer.gpdm.GPDM` fits (one round: only
the shapes matter for timing) on synthetic smooth 50-channel sequences; the
Preprocessor is fitted on CMU 16_15 so the graph has the real F = 50 input.
The numpy path is :func:`~motiond.trainer.onnx_export.project_reference` (the
models' own ``project``).

The latest figures, with the date measured, are in docs/performance.md
("ONNX projection").

Run from the repository root (about 6 s)::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_onnx.py
    .venv/bin/python bench/bench_onnx.py --classes 3 --centres 900
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.io.loader import load_motion
from motiond.models.preprocess import Preprocessor
from motiond.models.projection import load_session, run_projection
from motiond.trainer.gpdm import GPDM
from motiond.trainer.onnx_export import build_projection_graph, project_reference, save_projection

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)


def per_frame_us(fn: Callable[[], object], frames: int, budget: float = 0.5) -> float:
    """Median over 5 timed blocks of a call, in microseconds per frame."""
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    reps = max(1, int(budget / 5 / once))
    blocks = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        blocks.append((time.perf_counter() - t0) / reps)
    return statistics.median(blocks) / frames * 1e6


def synthetic_sequence(rng: np.random.Generator, n: int, f: int) -> np.ndarray:
    """(n, f) smooth cyclic poses: a few random harmonics per channel, plus a little noise."""
    t = np.linspace(0, 4 * np.pi, n)[:, None]
    phase = rng.uniform(0, 2 * np.pi, (3, f))
    amp = rng.uniform(2, 20, (3, f))
    y = sum(amp[k] * np.sin((k + 1) * t + phase[k]) for k in range(3))
    return np.asarray(y + rng.normal(0, 0.5, (n, f)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--classes", type=int, default=9)
    ap.add_argument("--centres", type=int, default=400, help="M per class")
    args = ap.parse_args()

    spec = Preprocessor(target_rate=40.0).fit(load_motion(data_root() / "cmu/16/16_15.amc"))
    f = len(spec.feature_names_)
    rng = np.random.default_rng(0)
    models = {
        f"class{c}": GPDM(n_rounds=1, log_every=0).fit(synthetic_sequence(rng, args.centres, f))
        for c in range(args.classes)
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = save_projection(Path(tmp) / "projection.onnx", build_projection_graph(spec, models))
        session = load_session(path)
    frames = spec.mean_ + rng.normal(0, 10, (400, f))
    ref = project_reference(spec, models, frames)
    err = float(np.abs(run_projection(session, frames) - ref).max())
    print(
        f"C={args.classes} classes x M={args.centres} centres, F={f}, Q=3; "
        f"max |onnx - numpy| = {err:.2e} (max |latent| {np.abs(ref).max():.2f})"
    )
    print(f"{'batch':>6} {'onnxruntime us/frame':>22} {'numpy us/frame':>16}")
    for n in (1, 40, 400):
        x = frames[:n]
        x32 = np.ascontiguousarray(x, dtype=np.float32)
        t_ort = per_frame_us(lambda x32=x32: session.run(None, {"features": x32}), n)
        t_np = per_frame_us(lambda x=x: project_reference(spec, models, x), n)
        print(f"{n:>6} {t_ort:>22.2f} {t_np:>16.2f}")


if __name__ == "__main__":
    main()
