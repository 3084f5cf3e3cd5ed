"""Benchmark: per-class GPDM training on the whole CMU development set, and its budget trade-off.

Every labelled AMC of ``$MOTIOND_DATA/cmu/INDEX.tsv`` (labels from the
index) is loaded and preprocessed at 40 Hz by one Preprocessor fitted on all
of them. Then:

(a) **Whole development set.** One GPDM per class (default GPDM settings: Q = 3,
    100 rounds x 10 SCG iterations) on at most ``--max-frames`` frames per
    class (contiguous segments, :mod:`motiond.trainer.segments`), two worker
    processes. The wall time counts everything from the start of the script:
    loading, preprocessing and fitting. For each class, the frames *not* used in
    training are projected (``GPDM.project``, the default projection) and
    reconstructed (``GPDM.reconstruct``); the table shows the RMSE relative to
    the class's spread, ``sqrt(sum |y - y_hat|^2 / sum |y - mean|^2)`` (1 is no
    better than the class mean pose), beside the same on the training frames.

(b) **Budget sweep.** A few long classes are fitted at several budgets with
    fewer rounds (``--sweep-rounds``, to keep the benchmark short), and scored
    on the frames that *none* of the budgets trained on, so every budget faces
    the same test frames. A PCA(3) model of the same training frames is the
    linear reference.

(c) **Why a budget.** One exact objective+gradient evaluation (of the free
    GPDM's objective; the back-constrained one adds an N x N x Q product) is
    timed at growing N; the cubic law through the largest measured N, times
    the evaluations of a default fit in (a), extrapolates an exact fit on all
    frames.

(d) **Objective against time** (``--curve LABEL``, instead of the above):
    one class at the budget, fitted with the GPDM default schedule (SCG
    restarted every round, 100 rounds) and with the faster schedule
    (``classfit.FAST_GPDM_PARAMS``: ``warm_start=True``, 42 rounds),
    printing objective, evaluations and the latent scale against time.
    Runs with older code too, for side-by-side timings of two checkouts.

Run from the repository root (about 6-9 minutes on two cores, depending on load)::

    .venv/bin/python bench/bench_training.py
    .venv/bin/python bench/bench_training.py --skip-sweep          # (a) and (c) only
    .venv/bin/python bench/bench_training.py --max-frames 400 --sweep-budgets 200 400
    .venv/bin/python bench/bench_training.py --curve jump                # (d) only

BLAS is pinned to one thread per process (workers get one from joblib).
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.io.labels import read_index
from motiond.io.loader import load_motion
from motiond.models.preprocess import Preprocessor
from motiond.trainer.classfit import (
    DEFAULT_MAX_FRAMES,
    ClassModels,
    fit_class_models,
    format_summary,
)
from motiond.trainer.gpdm import ALPHA_INIT, BETA_INIT, GPDM, RoundInfo
from motiond.trainer.gpdm_objective import GPDMProblem, neg_log_posterior, pack_params
from motiond.trainer.segments import Segment, held_out_masks, select_segments, take_segments

# One BLAS/OpenMP thread in this process (the fit workers limit their own, see
# motiond.trainer.parallel). threadpoolctl reaches the libraries loaded so far, so
# this follows the imports.
threadpool_limits(1)
# The wall time counts from here: loading, preprocessing and fitting.
_T_START = time.perf_counter()

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

LIMIT_SECONDS = 600.0


def load_development_set(cmu: Path) -> tuple[dict[str, list[FloatArray]], Preprocessor, int]:
    """Every labelled AMC of INDEX.tsv, preprocessed at 40 Hz, grouped by label.

    Returns ``({label: [(T_i, F) arrays]}, fitted Preprocessor, raw frames)``.
    """
    rows = [r for r in read_index(cmu / "INDEX.tsv") if r.file.lower().endswith(".amc") and r.label]
    motions = [load_motion(cmu / r.file) for r in rows]
    prep = Preprocessor(target_rate=40.0).fit(motions)
    classes: dict[str, list[FloatArray]] = {}
    for row, motion in zip(rows, motions, strict=True):
        classes.setdefault(row.label, []).append(prep.transform(motion))
    return classes, prep, sum(m.n_frames for m in motions)


def relative_rmse(y: FloatArray, y_hat: FloatArray, mean: FloatArray) -> float:
    """``sqrt(sum |y - y_hat|^2 / sum |y - mean|^2)`` over all frames and channels."""
    return math.sqrt(float(np.sum((y - y_hat) ** 2)) / float(np.sum((y - mean) ** 2)))


def projected_rmse(model: GPDM, y: FloatArray) -> float:
    """Relative RMSE of ``reconstruct(project(y))`` for poses ``y`` (M, F)."""
    return relative_rmse(y, model.reconstruct(model.project(y)), model.mean_)


def fit_rmse(model: GPDM, train: FloatArray) -> float:
    """Relative RMSE of ``reconstruct(X_)`` against the training frames (the fit itself)."""
    return relative_rmse(train, model.reconstruct(model.X_), model.mean_)


def nearest_latent_rmse(model: GPDM, y: FloatArray, chunk: int = 2048) -> float:
    """Relative RMSE of the best of the training latents for each pose (no projection map).

    Each pose is reconstructed at the training latent whose reconstruction is
    nearest to it: what the latent curve already covers, independent of how
    new poses are projected.
    """
    rec = model.reconstruct(model.X_)
    sq = np.einsum("nd,nd->n", rec, rec)
    best = np.empty_like(y)
    for i in range(0, y.shape[0], chunk):
        part = y[i : i + chunk]
        best[i : i + chunk] = rec[np.argmin(sq[None, :] - 2.0 * part @ rec.T, axis=1)]
    return relative_rmse(y, best, model.mean_)


def pca_rmse(train: FloatArray, y: FloatArray, q: int = 3) -> float:
    """Relative RMSE of a PCA(q) of ``train`` reconstructing ``y``."""
    mean = train.mean(axis=0)
    _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
    v = vt[:q].T
    return relative_rmse(y, mean + (y - mean) @ v @ v.T, mean)


def frames_of(trials: Sequence[FloatArray], masks: Sequence[BoolArray]) -> FloatArray:
    """The frames where ``masks`` are True, stacked."""
    return np.vstack([t[m] for t, m in zip(trials, masks, strict=True)])


def used_masks(trials: Sequence[FloatArray], segments: Sequence[Segment]) -> list[BoolArray]:
    return [~m for m in held_out_masks([t.shape[0] for t in trials], segments)]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]
    return "\n".join(
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in (header, *rows)
    )


def eval_seconds(y: FloatArray, n: int) -> float:
    """Seconds of one exact objective+gradient evaluation on the first ``n`` frames."""
    yc = y[:n] - y[:n].mean(axis=0)
    problem = GPDMProblem(y=yc, lengths=(n,), n_latent=3, order=2)
    x = np.random.default_rng(0).standard_normal((n, 3))
    params = pack_params(x, BETA_INIT, ALPHA_INIT)
    neg_log_posterior(params, problem)
    reps = max(1, 800 // n)
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        for _ in range(reps):
            neg_log_posterior(params, problem)
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def scores(model: GPDM, train: FloatArray, test: FloatArray) -> tuple[float, float, float, float]:
    """(fit, projected held-out, nearest-latent held-out, PCA3 held-out) relative RMSEs."""
    return (
        fit_rmse(model, train),
        projected_rmse(model, test),
        nearest_latent_rmse(model, test),
        pca_rmse(train, test),
    )


SCORE_HEADER = ("fit", "projected", "nearest X", "PCA3")


def whole_set(
    classes: dict[str, list[FloatArray]], prep: Preprocessor, budget: int, n_jobs: int
) -> ClassModels:
    fitted = fit_class_models(classes, prep, max_frames=budget, n_jobs=n_jobs)
    print(format_summary(fitted))
    rows = []
    for label, trials in classes.items():
        model = fitted.models[label]
        used = used_masks(trials, fitted.segments[label])
        train, test = frames_of(trials, used), frames_of(trials, [~m for m in used])
        row = (label, str(train.shape[0]), str(test.shape[0]))
        if test.shape[0]:
            rows.append(row + tuple(f"{v:.3f}" for v in scores(model, train, test)))
        else:
            rows.append((*row, f"{fit_rmse(model, train):.3f}", "-", "-", "-"))
    print()
    print(
        "Reconstruction error relative to the class spread: fit = reconstruct(X_) on the "
        "training frames; held-out frames:\n  projected = reconstruct(project(y)) "
        f"(projection: {_projection_name(fitted)}), nearest X = best training latent, "
        "PCA3 = PCA of the training frames"
    )
    print(_table(("class", "train N", "held-out N", *SCORE_HEADER), rows))
    return fitted


def _projection_name(fitted: ClassModels) -> str:
    model = next(iter(fitted.models.values()))
    kind = getattr(model, "projection_", "bc" if model.back_constraint else "kr")
    return {"bc": "back-constraint", "kr": "kernel regression onto X_"}.get(kind, str(kind))


def sweep(
    classes: dict[str, list[FloatArray]],
    prep: Preprocessor,
    labels: Sequence[str],
    budgets: Sequence[int],
    rounds: int,
    n_jobs: int,
) -> None:
    subset = {label: classes[label] for label in labels}
    runs: dict[int, ClassModels] = {}
    for budget in budgets:
        runs[budget] = fit_class_models(
            subset, prep, max_frames=budget, gpdm_params={"n_rounds": rounds}, n_jobs=n_jobs
        )
        print(f"  budget {budget}: {runs[budget].seconds:.1f} s wall", flush=True)
    rows = []
    per_budget: dict[int, list[tuple[float, ...]]] = {b: [] for b in budgets}
    for label in labels:
        trials = subset[label]
        # The common test set: frames no budget trained on.
        common = [np.ones(t.shape[0], dtype=bool) for t in trials]
        for run in runs.values():
            for c, u in zip(common, used_masks(trials, run.segments[label]), strict=True):
                c &= ~u
        test = frames_of(trials, common)
        for budget, run in runs.items():
            info = next(r for r in run.summary if r.label == label)
            train = frames_of(trials, used_masks(trials, run.segments[label]))
            values = scores(run.models[label], train, test)
            per_budget[budget].append((info.seconds, *values))
            rows.append(
                (
                    label,
                    str(budget),
                    str(info.frames_used),
                    f"{info.trials_used}/{info.n_trials}",
                    str(test.shape[0]),
                    f"{info.seconds:.1f}",
                    str(info.n_evaluations),
                    *(f"{v:.3f}" for v in values),
                )
            )
    print()
    print(
        f"Budget sweep: {len(labels)} classes, {rounds} rounds x 10 SCG iterations; "
        "held-out = the frames no budget trained on"
    )
    header = ("class", "budget", "N", "trials", "test N", "fit s", "evals", *SCORE_HEADER)
    print(_table(header, rows))
    print()
    print("Mean over the sweep classes")
    summary = []
    means = {b: [statistics.fmean(v) for v in zip(*per_budget[b], strict=True)] for b in budgets}
    first = means[budgets[0]][0]
    for budget in budgets:
        secs, *values = means[budget]
        summary.append(
            (str(budget), f"{secs:.1f}", f"{secs / first:.1f}x", *(f"{v:.3f}" for v in values))
        )
    print(_table(("budget", "fit s", "vs first", *SCORE_HEADER), summary))
    if len(budgets) > 1:
        b = np.log(np.array(budgets, dtype=float))
        s = np.log([means[x][0] for x in budgets])
        print(f"fit time ~ N^{np.polyfit(b, s, 1)[0]:.2f} over budgets {list(budgets)}")


def extrapolate(classes: dict[str, list[FloatArray]], evaluations: float) -> None:
    big = max(classes, key=lambda k: sum(t.shape[0] for t in classes[k]))
    y = np.vstack(classes[big])
    sizes = [n for n in (200, 400, 800, 1600) if n <= y.shape[0]]
    cost = {n: eval_seconds(y, n) for n in sizes}
    print()
    print("Exact GPDM: one objective+gradient evaluation (one BLAS thread)")
    print(_table(("N", "ms"), [(str(n), f"{1e3 * c:.1f}") for n, c in cost.items()]))
    ns = np.log(np.array(sizes, dtype=float))
    slope = np.polyfit(ns[-2:], np.log([cost[n] for n in sizes[-2:]]), 1)[0]
    print(f"measured exponent between N={sizes[-2]} and {sizes[-1]}: {slope:.2f}")
    top = sizes[-1]

    def fit_hours(n: int) -> float:
        return cost[top] * (n / top) ** 3 * evaluations / 3600.0

    rows = []
    for label, trials in sorted(classes.items(), key=lambda kv: -sum(t.shape[0] for t in kv[1])):
        n = sum(t.shape[0] for t in trials)
        rows.append((label, str(n), f"{fit_hours(n):.2f}", f"{8 * n * n / 2**30:.2f}"))
    total = sum(sum(t.shape[0] for t in v) for v in classes.values())
    per_class = sum(fit_hours(sum(t.shape[0] for t in v)) for v in classes.values())
    rows.append(("(all classes, one per class)", "", f"{per_class:.1f}", ""))
    rows.append(("(one model of all frames)", str(total), f"{fit_hours(total):.0f}", ""))
    print(
        f"Exact fit on all frames, extrapolated as N^3 from N={top} "
        f"x {evaluations:.0f} evaluations (a default fit here)"
    )
    print(_table(("class", "frames", "hours (1 core)", "GiB per N x N"), rows))
    print(
        f"(the whole-set exact fit would need {8 * total * total / 2**30:.1f} GiB per N x N matrix)"
    )


#: (d): the GPDM default schedule and the faster one (``classfit.FAST_GPDM_PARAMS``).
CURVE_MODES: dict[str, dict[str, object]] = {
    "reference": {"warm_start": False, "n_rounds": 100},
    "fast": {"warm_start": True, "n_rounds": 42},
}
CURVE_ROUNDS = (10, 20, 30, 40, 42, 50, 60, 80, 100)


def curve(trials: list[FloatArray], budget: int, modes: Sequence[str]) -> None:
    """Objective against time of one class's fit, for each schedule in ``modes``."""
    from motiond import trainer

    segs = select_segments([t.shape[0] for t in trials], budget, min_frames=3, seed=0)
    seqs = take_segments(trials, segs)
    n = sum(s.shape[0] for s in seqs)
    print(f"code: {Path(trainer.__file__).resolve().parent}")
    print(f"N = {n} frames in {len(seqs)} segments, back-constrained, bc_width_scale 0.25")
    for mode in modes:
        rows: list[tuple[int, float, int, float, float]] = []

        def record(
            info: RoundInfo, rows: list[tuple[int, float, int, float, float]] = rows
        ) -> None:
            rows.append((info.round, info.seconds, info.n_fev, info.objective, float(info.x.std())))

        t0 = time.perf_counter()
        model = GPDM(bc_width_scale=0.25, log_every=0, callback=record, **CURVE_MODES[mode])  # type: ignore[arg-type]
        model.fit(seqs)
        wall = time.perf_counter() - t0
        print(
            f"\n[{mode}] {CURVE_MODES[mode]}: {wall:.1f} s, {model.n_fev_} evaluations "
            f"({wall / model.n_fev_ * 1e3:.2f} ms each), objective {model.objective_:.1f}, "
            f"std X {model.X_.std():.3f}"
        )
        print("  round, seconds, evaluations, objective, std X")
        for rnd, sec, fev, obj, scale in rows:
            if rnd in CURVE_ROUNDS:
                print(f"  {rnd:4d} {sec:8.2f} {fev:6d} {obj:12.1f} {scale:6.3f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES)
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--sweep-budgets", type=int, nargs="+", default=[200, 400, 600, 800])
    parser.add_argument("--sweep-classes", nargs="+", default=["karate", "dance", "jump", "sit"])
    parser.add_argument("--sweep-rounds", type=int, default=30)
    parser.add_argument("--skip-sweep", action="store_true")
    parser.add_argument("--verbose", action="store_true", help="log the per-class progress")
    parser.add_argument("--curve", metavar="LABEL", help="(d) only: objective against time")
    parser.add_argument(
        "--curve-modes", nargs="+", choices=sorted(CURVE_MODES), default=["reference", "fast"]
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(message)s",
    )

    cmu = data_root() / "cmu"
    if not (cmu / "INDEX.tsv").is_file():
        print(
            f"missing {cmu}/INDEX.tsv: set MOTIOND_DATA to the folder holding cmu/", file=sys.stderr
        )
        return 2
    classes, prep, raw = load_development_set(cmu)
    loaded = time.perf_counter() - _T_START
    n_all = sum(t.shape[0] for v in classes.values() for t in v)
    print(
        f"development set: {sum(len(v) for v in classes.values())} trials, {len(classes)} classes, "
        f"{raw} frames at 120 Hz -> {n_all} at 40 Hz, F = {len(prep.feature_names_)}; "
        f"loaded and preprocessed in {loaded:.1f} s"
    )
    if args.curve:
        curve(classes[args.curve], args.max_frames, args.curve_modes)
        return 0
    print()
    print(
        f"(a) whole development set: one GPDM per class, at most {args.max_frames} frames each, "
        f"default GPDM (100 rounds x 10 SCG), n_jobs={args.n_jobs}"
    )
    fitted = whole_set(classes, prep, args.max_frames, args.n_jobs)
    total = time.perf_counter() - _T_START
    verdict = "within" if total <= LIMIT_SECONDS else "OVER"
    print(
        f"whole-set training wall time including loading: {total:.1f} s "
        f"({verdict} the {LIMIT_SECONDS:.0f} s limit); fits alone {fitted.seconds:.1f} s"
    )
    evaluations = statistics.median(r.n_evaluations for r in fitted.summary)

    if not args.skip_sweep:
        print()
        print(f"(b) budget sweep on {', '.join(args.sweep_classes)}")
        sweep(classes, prep, args.sweep_classes, args.sweep_budgets, args.sweep_rounds, args.n_jobs)
    extrapolate(classes, evaluations)
    print(f"\nbenchmark total {time.perf_counter() - _T_START:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
