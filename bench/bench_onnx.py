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

With ``--fit`` it times, side by side in one run, the graph without and
with the ``fit`` output (per-frame fit cost in every space, the ``fit``
descriptor block), the latter with the GP mean on all N latent centres and
on ``--fit-centres`` of them (:func:`~motiond.trainer.centres.reduce_reconstruction`),
the projections first reduced to ``--projection-centres`` as ``motiond
train`` ships them, and prints the fit output's parity against
:func:`~motiond.trainer.onnx_export.fit_reference`.

The latest figures, with the date measured, are in docs/performance.md
("ONNX projection").

Run from the repository root (about 6 s)::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_onnx.py
    .venv/bin/python bench/bench_onnx.py --classes 3 --centres 900
    .venv/bin/python bench/bench_onnx.py --fit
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
from motiond.models.projection import load_session, run_projection, run_projection_fit
from motiond.trainer.centres import reduce_centres, reduce_reconstruction
from motiond.trainer.gpdm import GPDM
from motiond.trainer.onnx_export import (
    build_projection_graph,
    fit_reference,
    project_reference,
    save_projection,
)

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
    ap.add_argument("--fit", action="store_true", help="time the graph with the fit output")
    ap.add_argument("--projection-centres", type=int, default=200, help="with --fit")
    ap.add_argument("--fit-centres", type=int, nargs="+", default=[8, 16, 32], help="with --fit")
    args = ap.parse_args()

    spec = Preprocessor(target_rate=40.0).fit(load_motion(data_root() / "cmu/16/16_15.amc"))
    f = len(spec.feature_names_)
    rng = np.random.default_rng(0)
    models = {
        f"class{c}": GPDM(n_rounds=1, log_every=0).fit(synthetic_sequence(rng, args.centres, f))
        for c in range(args.classes)
    }
    if args.fit:
        fit_bench(spec, models, rng, args.projection_centres, args.fit_centres)
        return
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


def fit_bench(
    spec: Preprocessor,
    models: dict[str, GPDM],
    rng: np.random.Generator,
    projection_centres: int,
    fit_centres: list[int],
) -> None:
    """Graph time per frame without and with the fit output, side by side."""
    f = len(spec.feature_names_)
    poses = np.vstack([m.bc_centres_ + m.mean_ for m in models.values()])
    models = {k: reduce_centres(m, poses, projection_centres)[0] for k, m in models.items()}
    variants: dict[str, dict[str, GPDM]] = {"all N": models}
    rms: dict[str, float] = {"all N": 0.0}
    for m_r in fit_centres:
        reduced = {k: reduce_reconstruction(m, poses, m_r) for k, m in models.items()}
        variants[str(m_r)] = {k: r[0] for k, r in reduced.items()}
        rms[str(m_r)] = max(r[1].rms_error for r in reduced.values())
    sessions = {"latents": load_session(build_projection_graph(spec, models).SerializeToString())}
    for tag, ms in variants.items():
        graph = build_projection_graph(spec, ms, fit_output=True)
        sessions[f"+fit {tag}"] = load_session(graph.SerializeToString())
    frames = spec.mean_ + rng.normal(0, 10, (400, f))
    centres = [m.rec_centres_.shape[0] for m in models.values()]
    print(
        f"C={len(models)} classes, projection on {projection_centres} centres, GP mean on "
        f"N={min(centres)}-{max(centres)} latent centres or fewer, F={f}, Q=3"
    )
    ref_all = fit_reference(spec, models, frames)
    print(
        f"{'GP mean centres':>15} {'rms error':>9} {'onnx rel err':>12} {'onnx |dlog|':>11} "
        f"{'|dlog| vs all N: median':>23} {'max':>8}"
    )
    for tag, ms in variants.items():
        ref = fit_reference(spec, ms, frames)
        out = run_projection_fit(sessions[f"+fit {tag}"], frames)[1]
        rel = float((np.abs(out - ref) / ref).max())
        log = float(np.abs(np.log(out + 1e-6) - np.log(ref + 1e-6)).max())
        dlog = np.abs(np.log(ref + 1e-6) - np.log(ref_all + 1e-6))
        print(
            f"{tag:>15} {rms[tag]:>9.3g} {rel:>12.2e} {log:>11.2e} "
            f"{np.median(dlog):>23.2e} {dlog.max():>8.2e}"
        )
    print(f"{'batch':>6} " + " ".join(f"{k:>12}" for k in sessions) + "   (us/frame)")
    for n in (1, 40, 400):
        x32 = np.ascontiguousarray(frames[:n], dtype=np.float32)
        # Interleaved rounds, the median of each: load on a shared machine hits all alike.
        rounds = [
            [
                per_frame_us(lambda s=s, x32=x32: s.run(None, {"features": x32}), n, 0.2)
                for s in sessions.values()
            ]
            for _ in range(5)
        ]
        times = np.median(np.array(rounds), axis=0)
        ratios = " ".join(f"{t / times[0]:.2f}" for t in times[1:])
        print(f"{n:>6} " + " ".join(f"{t:>12.2f}" for t in times) + f"   x latents: {ratios}")


if __name__ == "__main__":
    main()
