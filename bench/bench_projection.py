"""Benchmark: projecting unseen frames into a GPDM's latent space, on real CMU data.

Compares the two projections of :mod:`motiond.trainer.gpdm`:

* ``bc``: the kernel back-constrained GPDM (``GPDM(back_constraint=True)``,
  the default), ``x* = k(y*, Y_c) A`` with A the fitted parameters;
* ``kr``: a freely fitted GPDM (``back_constraint=False``, the paper's and
  the reference code's model) projected by kernel regression onto its
  latents, ``A = (K + ridge I)^-1 X``;
* ``+ref``: either one followed by :meth:`GPDM.refine` (5 Levenberg-Marquardt
  steps on the reconstruction cost), and two baselines that need no latent
  space: the training mean pose, and the nearest training pose (1-NN in pose
  space: how well the training poses cover the held-back ones at all).

Protocols, per case (class, subject, fit trials, held-back trials of the
same class and subject):

* ``trial``: fit on the fit trials, project every frame of each held-back trial;
* ``stretch``: fit on the fit trials without the middle 20 % of the first
  one (its two sides become two sequences), project that stretch.

Every fit: :class:`~motiond.models.preprocess.Preprocessor` defaults (50
features at 40 Hz, fitted on the fit trials), Q = 3, the GPDM defaults
(second-order dynamics, 100 rounds x 10 SCG iterations unless ``--rounds``).

Reported per held-back trial and method:

* ``rmse``: RMSE of ``reconstruct(project(y))`` against y over the 45 angle
  channels, in degrees (root height, root velocities and yaw rate are
  left out: not angles, and the yaw rate in deg/s would dominate);
* ``mse/var``: the same mean squared error divided by the mean variance of
  those channels over the training frames (the mean pose scores about 1);
* ``rough``: mean squared second difference of the projected latent curve
  divided by the curve's variance (trial protocol; ``train`` gives the
  fitted curve's own value), and ``jump``: the largest latent step over the
  median step.

Then: training-latent reproduction (``max |project(Y) - X_|`` over ``max |X_|``),
projection cost in numpy (microseconds per frame, batches of 1 and 40, one
BLAS thread), and the sensitivity to the pose kernel's inverse width and ridge.

Run from the repository root (about 2 minutes on 2 cores)::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/bench_projection.py
    .venv/bin/python bench/bench_projection.py --rounds 30 --no-sensitivity   # quick look
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.errors import ConfigError
from motiond.io.labels import read_index
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.preprocess import Preprocessor
from motiond.trainer.gpdm import GPDM, REFINE_STEPS
from motiond.trainer.kernels import (
    kernel_regression_weights,
    median_inverse_width,
    pose_kernel,
    sq_dists,
)

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)

FloatArray = NDArray[np.float64]

#: Share of the first fit trial held back, in its middle, by the stretch protocol.
STRETCH = 0.2


@dataclass(frozen=True)
class Case:
    """One class of one subject: trials to fit on and trials to hold back."""

    label: str
    subject: str
    fit: tuple[str, ...]
    held: tuple[str, ...]


# Run trials are short (~50 frames at 40 Hz, one or two strides): fit on two of them.
CASES = (
    Case("walk", "16", ("16_15",), ("16_16", "16_21")),
    Case("run", "09", ("09_01", "09_02"), ("09_03", "09_04")),
    Case("golf", "64", ("64_01",), ("64_02", "64_03")),
    Case("kick", "10", ("10_05",), ("10_02", "10_06")),
    Case("jump", "118", ("118_03",), ("118_02", "118_04")),
)


@dataclass
class Data:
    """A case's preprocessed trials (features at 40 Hz) and its angle-channel mask."""

    case: Case
    fit: list[FloatArray]
    held: dict[str, FloatArray]
    angles: NDArray[np.bool_]
    angle_var: float


def load_case(cmu: Path, case: Case, labels: dict[str, tuple[str, str]]) -> Data:
    """Read and preprocess a case's trials, checking them against ``INDEX.tsv``."""
    for trial in case.fit + case.held:
        got = labels.get(trial)
        if got != (case.label, case.subject):
            raise ConfigError(
                f"{trial}: INDEX.tsv says (label, subject) = {got}, the bench case expects "
                f"({case.label!r}, {case.subject!r}); update CASES in {Path(__file__).name}"
            )

    def motion(trial: str) -> Motion:
        return load_motion(cmu / trial.split("_")[0] / f"{trial}.amc")

    fit_motions = [motion(t) for t in case.fit]
    spec = Preprocessor().fit(fit_motions)
    fit = [spec.transform(m) for m in fit_motions]
    held = {t: spec.transform(motion(t)) for t in case.held}
    names = spec.feature_names_
    angles = np.array(
        [not (n.startswith(("root.t", "root.v")) or n == "root.yaw_rate") for n in names]
    )
    y = np.vstack(fit)[:, angles]
    return Data(case, fit, held, angles, float(y.var(axis=0).mean()))


# --------------------------------------------------------------------------- metrics


def pose_errors(y_hat: FloatArray, y: FloatArray, data: Data) -> tuple[float, float]:
    """(RMSE in degrees, MSE / training variance) over the angle channels."""
    mse = float(np.mean((y_hat - y)[:, data.angles] ** 2))
    return float(np.sqrt(mse)), mse / data.angle_var


def roughness(x: FloatArray) -> float:
    """Mean squared second difference of a latent curve (T, Q) over its variance."""
    d2 = np.diff(x, 2, axis=0)
    spread = float(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1)))
    return float(np.mean(np.sum(d2**2, axis=1))) / spread


def jump_ratio(x: FloatArray) -> float:
    """Largest latent step over the median step."""
    steps = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return float(steps.max() / np.median(steps))


def reproduction(model: GPDM, y: FloatArray) -> float:
    """``max |project(Y) - X_| / max |X_|`` on the training poses."""
    return float(np.abs(model.project(y) - model.X_).max() / np.abs(model.X_).max())


def us_per_frame(fn: Callable[[FloatArray], object], poses: FloatArray, batch: int) -> float:
    """Best-of-5 wall time of ``fn(poses[:batch])``, in microseconds per frame."""
    y = np.ascontiguousarray(poses[:batch])
    loops = max(1, 4000 // batch) if batch < 40 else 100
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn(y)
        best = min(best, (time.perf_counter() - t0) / loops)
    return best / batch * 1e6


# --------------------------------------------------------------------------- running


@dataclass
class Row:
    """One held-back trial (or stretch) under one method."""

    case: str
    protocol: str
    trial: str
    method: str
    rmse: float
    rel: float
    rough: float = math.nan
    jump: float = math.nan


def fit(seqs: Sequence[FloatArray], rounds: int, **kwargs: object) -> GPDM:
    return GPDM(n_rounds=rounds, log_every=0, **kwargs).fit(list(seqs))  # type: ignore[arg-type]


def evaluate(
    data: Data, protocol: str, trial: str, y: FloatArray, train: FloatArray, fits: dict[str, GPDM]
) -> list[Row]:
    """Rows of every method for held-back poses ``y`` (train: the fitted poses)."""
    c = data.case.label
    rows = []
    mean_pose = np.broadcast_to(train.mean(axis=0), y.shape)
    rows.append(Row(c, protocol, trial, "mean pose", *pose_errors(mean_pose, y, data)))
    nearest = train[np.argmin(sq_dists(y, train), axis=1)]
    rows.append(Row(c, protocol, trial, "nearest pose", *pose_errors(nearest, y, data)))
    for name, model in fits.items():
        x = model.project(y)
        xr = model.refine(y, x, REFINE_STEPS)
        for label, lat in ((name, x), (f"{name}+ref", xr)):
            row = Row(c, protocol, trial, label, *pose_errors(model.reconstruct(lat), y, data))
            if protocol == "trial":
                row.rough, row.jump = roughness(lat), jump_ratio(lat)
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=100, help="GPDM rounds (default 100)")
    parser.add_argument(
        "--cases", nargs="+", default=[c.label for c in CASES], help="subset of the case labels"
    )
    parser.add_argument("--no-sensitivity", action="store_true", help="skip the width/ridge study")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()

    cmu = data_root() / "cmu"
    index = read_index(cmu / "INDEX.tsv")
    labels = {Path(r.file).stem: (r.label, r.subject) for r in index}
    cases = [c for c in CASES if c.label in args.cases]
    print(f"GPDM: Q=3, second-order dynamics, {args.rounds} rounds x 10 SCG, 40 Hz features\n")

    rows: list[Row] = []
    repro: list[tuple[str, str, int, float, float, float, float]] = []
    datas: list[Data] = []
    main_fits: dict[str, dict[str, GPDM]] = {}
    for case in cases:
        data = load_case(cmu, case, labels)
        datas.append(data)
        train = np.vstack(data.fit)
        fits = {
            "bc": fit(data.fit, args.rounds, back_constraint=True),
            "kr": fit(data.fit, args.rounds, back_constraint=False),
        }
        main_fits[case.label] = fits
        for name, model in fits.items():
            repro.append(
                (
                    case.label,
                    name,
                    train.shape[0],
                    reproduction(model, train),
                    roughness(model.X_),
                    model.objective_,
                    model.fit_seconds_,
                )
            )
        for trial, y in data.held.items():
            rows += evaluate(data, "trial", trial, y, train, fits)
        # Stretch: the middle of the first fit trial is held back.
        first = data.fit[0]
        s0, s1 = int((0.5 - STRETCH / 2) * len(first)), int((0.5 + STRETCH / 2) * len(first))
        seqs = [first[:s0], first[s1:], *data.fit[1:]]
        stretch_fits = {
            "bc": fit(seqs, args.rounds, back_constraint=True),
            "kr": fit(seqs, args.rounds, back_constraint=False),
        }
        label = f"{case.fit[0]}[{s0}:{s1}]"
        rows += evaluate(data, "stretch", label, first[s0:s1], np.vstack(seqs), stretch_fits)
        print(f"  {case.label}: fitted ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)

    print("## Held-back reconstruction: reconstruct(project(y)) vs y, 45 angle channels\n")
    print("| case | protocol | held back | method | rmse (deg) | mse/var | rough | jump |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r.case} | {r.protocol} | {r.trial} | {r.method} | {r.rmse:.2f} | {r.rel:.3f} "
            f"| {r.rough:.4f} | {r.jump:.1f} |".replace("nan", "-")
        )

    print("\n## Summary over held-back trials and stretches (mean; median in brackets)\n")
    print("| protocol | method | rmse (deg) | mse/var | rough | jump |")
    print("|---|---|---:|---:|---:|---:|")
    methods = list(dict.fromkeys(r.method for r in rows))
    for protocol in ("trial", "stretch"):
        for m in methods:
            sel = [r for r in rows if r.protocol == protocol and r.method == m]
            rel = [r.rel for r in sel]
            cols = [
                f"{statistics.mean(r.rmse for r in sel):.2f}",
                f"{statistics.mean(rel):.3f} [{statistics.median(rel):.3f}]",
            ]
            if protocol == "trial" and m not in ("mean pose", "nearest pose"):
                cols += [
                    f"{statistics.mean(r.rough for r in sel):.4f}",
                    f"{statistics.mean(r.jump for r in sel):.1f}",
                ]
            else:
                cols += ["-", "-"]
            print(f"| {protocol} | {m} | " + " | ".join(cols) + " |")
    for protocol in ("trial", "stretch"):
        pairs = [
            (a.rel, b.rel)
            for a in rows
            for b in rows
            if a.protocol == b.protocol == protocol
            and a.trial == b.trial
            and a.case == b.case
            and (a.method, b.method) == ("bc", "kr")
        ]
        wins = sum(a < b for a, b in pairs)
        print(f"\n{protocol}: bc reconstructs better than kr on {wins}/{len(pairs)}")

    print("\n## Training latents: reproduction by project(), fitted curve, fit\n")
    print("| case | method | N | max err / max abs X | rough of X_ | objective | fit s |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for c, name, n, err, rough, obj, sec in repro:
        print(f"| {c} | {name} | {n} | {err:.1e} | {rough:.4f} | {obj:.0f} | {sec:.1f} |")

    # Cost, on the case with the most training frames (M = N centres).
    big = max(datas, key=lambda d: sum(len(s) for s in d.fit))
    poses = next(iter(big.held.values()))
    print(f"\n## Projection cost, numpy, 1 BLAS thread (case {big.case.label})\n")
    print("| method | centres | us/frame, 1 frame | us/frame, 40 frames |")
    print("|---|---:|---:|---:|")
    for name, model in main_fits[big.case.label].items():
        n = model.bc_centres_.shape[0]
        for label, fn in (
            (name, model.project),
            (f"{name}+ref ({REFINE_STEPS} steps)", model.refine),
        ):
            t1, t40 = us_per_frame(fn, poses, 1), us_per_frame(fn, poses, 40)
            print(f"| {label} | {n} | {t1:.1f} | {t40:.2f} |")
    # The same kernel-row map with as many centres as a multi-trial class model has.
    rng = np.random.default_rng(0)
    centres = rng.standard_normal((900, poses.shape[1]))
    weights = rng.standard_normal((900, 3))

    def row_map(y: FloatArray) -> FloatArray:
        out: FloatArray = pose_kernel(y, centres, 1e-2) @ weights
        return out

    t1, t40 = us_per_frame(row_map, poses, 1), us_per_frame(row_map, poses, 40)
    print(f"| kernel row x A (synthetic) | 900 | {t1:.1f} | {t40:.2f} |")

    if not args.no_sensitivity:
        sensitivity(datas, main_fits, args.rounds)
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s", file=sys.stderr)
    return 0


def sensitivity(datas: list[Data], main_fits: dict[str, dict[str, GPDM]], rounds: int) -> None:
    """Held-back trial error against the pose kernel's inverse width and ridge."""
    print(
        "\n## Sensitivity: pose-kernel inverse width (x median heuristic) and ridge "
        "(trial protocol, mean over held-back trials)\n"
    )
    print("| method | width factor | ridge | mse/var | rough | max err / max abs X |")
    print("|---|---:|---:|---:|---:|---:|")

    def summary(models: dict[str, GPDM]) -> tuple[float, float, float]:
        rel, rough, rep = [], [], []
        for data in datas:
            model, train = models[data.case.label], np.vstack(data.fit)
            rep.append(reproduction(model, train))
            for y in data.held.values():
                x = model.project(y)
                rel.append(pose_errors(model.reconstruct(x), y, data)[1])
                rough.append(roughness(x))
        return statistics.mean(rel), statistics.mean(rough), max(rep)

    # bc: the width and ridge shape the fit itself, so each setting is a refit.
    for factor, ridge in ((0.25, 1e-3), (1.0, 1e-3), (4.0, 1e-3), (1.0, 1e-6), (1.0, 1e-1)):
        if (factor, ridge) == (1.0, 1e-3):
            models = {c: f["bc"] for c, f in main_fits.items()}
        else:
            models = {}
            for data in datas:
                yc = np.vstack(data.fit)
                width = factor * median_inverse_width(yc - yc.mean(axis=0))
                models[data.case.label] = fit(
                    data.fit, rounds, back_constraint=True, bc_inverse_width=width, bc_ridge=ridge
                )
        rel, rough, rep = summary(models)
        print(f"| bc | {factor:g} | {ridge:g} | {rel:.3f} | {rough:.4f} | {rep:.1e} |")
    # kr: the fit does not depend on them; only the regression weights are recomputed.
    for factor in (0.25, 1.0, 4.0):
        for ridge in (1e-6, 1e-3, 1e-1):
            models = {}
            for c, f in main_fits.items():
                width = factor * median_inverse_width(f["kr"].bc_centres_)
                models[c] = _with_kr_weights(f["kr"], width, ridge)
            rel, rough, rep = summary(models)
            print(f"| kr | {factor:g} | {ridge:g} | {rel:.3f} | {rough:.4f} | {rep:.1e} |")


def _with_kr_weights(model: GPDM, width: float, ridge: float) -> GPDM:
    """A shallow copy of a free GPDM whose projection uses another width and ridge."""
    out = copy.copy(model)
    out.bc_inverse_width_ = width
    out.bc_weights_ = kernel_regression_weights(model.bc_centres_, model.X_, width, ridge)
    return out


if __name__ == "__main__":
    sys.exit(main())
