"""Benchmark: our GPDM against the reference MATLAB GPDM code (GNU Octave) on CMU 35_01.

The setting is the reference code's own measured run:
CMU 35_01, every 4th frame (N = 90), the 50 DOFs left after dropping the
hand/finger/thumb/toe channels, root translations as forward frame
differences after downsampling, mean subtracted, Q = 3, second-order
dynamics with difference outputs, Linear+RBF dynamics kernel, 100 rounds x
10 SCG iterations.

The script prints absolute figures only: wall seconds per fit, objective
evaluations and the cost of one objective+gradient evaluation, the objective
against time, and the latent scale (std of X). The reference's figures
beside them were measured once, not by this script (Wang's MATLAB GPDM code
under GNU Octave 7.3, on the project's 2-core development machine, side by
side with motiond on 2026-12-17; see docs/performance.md): a ratio holds
only when both sides ran in one sitting, so none is printed.

Modes: ``reference`` restarts SCG every round, as the reference code;
``warm`` carries SCG's direction and scale across the rounds
(``warm_start=True``); ``fast`` is the faster schedule of
``motiond.trainer.classfit.FAST_GPDM_PARAMS`` (``warm_start=True``, 42
rounds).

Run from the repository root::

    .venv/bin/python bench/bench_gpdm.py            # 5 fits per mode
    .venv/bin/python bench/bench_gpdm.py --repeat 3 --modes reference fast
    .venv/bin/python bench/bench_gpdm.py --repeat 1 --spread 10   # rounding sensitivity

BLAS is pinned to one thread (threadpoolctl) around the timed fits.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from reference_gpdm import reference_poses
from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.io.loader import load_motion
from motiond.trainer import gpdm as gpdm_module
from motiond.trainer.gpdm import GPDM, RoundInfo
from motiond.trainer.gpdm_objective import (
    GPDMProblem,
    neg_log_posterior,
    objective_terms,
)

# The reference's run of this setting: Wang's GPDM code under GNU Octave 7.3 on the
# project's 2-core development machine, six fits alternated with motiond's on
# 2026-12-17 (not measured by this script; the machine's speed varies by day).
REFERENCE_MEASURED = "GNU Octave 7.3, 2-core development machine, 2026-12-17"
REFERENCE_SECONDS = "50-82 s per fit"
REFERENCE_OBJECTIVE = -1423.4
REFERENCE_EVALS = "1,100 objective + ~2,100 gradient evaluations"
REFERENCE_EVAL_COST = "objective 5.3-8.1 ms + gradient 15.7-25.5 ms"

# The reference fits X freely: no back-constraint (motiond's default) in any mode.
MODES: dict[str, dict[str, object]] = {
    "reference": {"warm_start": False, "back_constraint": False, "n_rounds": 100},
    "warm": {"warm_start": True, "back_constraint": False, "n_rounds": 100},
    "fast": {"warm_start": True, "back_constraint": False, "n_rounds": 42},
}
#: Rounds at which the objective-against-time curve is printed.
CURVE_ROUNDS = (10, 20, 30, 40, 42, 50, 60, 80, 100)


def _blas_one_thread() -> contextlib.AbstractContextManager[object]:
    limits: contextlib.AbstractContextManager[object] = threadpool_limits(limits=1, user_api="blas")
    return limits


def load_setting(path: Path) -> np.ndarray:
    """The reference's (90, 50) pose matrix of 35_01 (not yet centred)."""
    motion = load_motion(path)
    return reference_poses(motion.frames, motion.channels, step=4)


class _PerturbedInit(GPDM):
    """GPDM whose PCA start is multiplied by ``1 + eps * N(0, 1)`` (rounding-sized)."""

    def __init__(self, eps: float, seed: int) -> None:
        super().__init__(back_constraint=False)
        self.eps, self.perturb_seed = eps, seed

    def _initial_latents(self, yc: np.ndarray) -> np.ndarray:
        x = super()._initial_latents(yc)
        rng = np.random.default_rng(self.perturb_seed)
        return x * (1.0 + self.eps * rng.standard_normal(x.shape))


def eval_cost(params: np.ndarray, problem: GPDMProblem, batches: int = 10, per: int = 200) -> float:
    """Seconds per objective+gradient call (minimum over batches)."""
    best = float("inf")
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(per):
            neg_log_posterior(params, problem)
        best = min(best, (time.perf_counter() - t0) / per)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5, help="fits per mode (default 5)")
    parser.add_argument(
        "--modes",
        nargs="+",
        choices=sorted(MODES),
        default=["reference", "fast"],
        help="reference: SCG restarted every round (as the reference), 100 rounds; "
        "warm: warm_start=True, 100 rounds; fast: warm_start=True, 42 rounds",
    )
    parser.add_argument(
        "--spread",
        type=int,
        default=0,
        help="also run this many reference-mode fits from starts perturbed by 1e-12 (relative)",
    )
    parser.add_argument(
        "--amc", type=Path, default=None, help="default $MOTIOND_DATA/cmu/35/35_01.amc"
    )
    args = parser.parse_args(argv)

    path = args.amc or data_root() / "cmu" / "35" / "35_01.amc"
    if not path.is_file():
        print(f"missing {path}: set MOTIOND_DATA to the folder holding cmu/", file=sys.stderr)
        return 2
    y = load_setting(path)
    print(f"data: {path}  N = {y.shape[0]}, D = {y.shape[1]}, Q = 3, second order, 10 SCG/round")
    print(f"code: {Path(gpdm_module.__file__).resolve().parent.parent}")
    print(
        f"reference (not measured by this run; {REFERENCE_MEASURED}): {REFERENCE_SECONDS}, "
        f"objective about {REFERENCE_OBJECTIVE}, {REFERENCE_EVALS}, {REFERENCE_EVAL_COST}"
    )
    model = None
    with _blas_one_thread():
        for mode in args.modes:
            walls: list[float] = []
            curve: list[tuple[int, float, int, float, float]] = []
            for _ in range(args.repeat):
                curve = []

                def record(
                    info: RoundInfo, curve: list[tuple[int, float, int, float, float]] = curve
                ) -> None:
                    curve.append(
                        (info.round, info.seconds, info.n_fev, info.objective, float(info.x.std()))
                    )

                t0 = time.perf_counter()
                model = GPDM(
                    n_latent=3, dynamics_order=2, iters_per_round=10, callback=record, **MODES[mode]
                ).fit(y)  # type: ignore[arg-type]
                walls.append(time.perf_counter() - t0)
            assert model is not None
            med = statistics.median(walls)
            terms = objective_terms(model.params_, model.problem_)
            print(f"\n[{mode}] " + ", ".join(f"{k}={v}" for k, v in MODES[mode].items()))
            print("  wall s per fit: " + ", ".join(f"{w:.3f}" for w in walls))
            print(f"  min {min(walls):.3f} s, median {med:.3f} s")
            print(
                f"  {model.n_fev_} objective+gradient evaluations: "
                f"{med / model.n_fev_ * 1e3:.3f} ms of fit wall time per evaluation"
            )
            print(
                f"  objective {model.objective_:.4f}, latent scale (std of X) {model.X_.std():.3f}"
            )
            print(
                f"  reconstruction {terms['reconstruction']:.4f}, "
                f"dynamics {terms['dynamics']:.4f}, prior {terms['prior']:.4f}"
            )
            print(
                f"  rounds {model.n_rounds_}, SCG iterations {model.n_iter_}, "
                f"objective+gradient evaluations {model.n_fev_}"
            )
            print(f"  beta {np.array2string(model.beta_, precision=4)}")
            print(f"  alpha {np.array2string(model.alpha_, precision=4)}")
            print(
                "  objective against time (last fit): round, seconds, evaluations, objective, std X"
            )
            for rnd, sec, fev, obj, scale in curve:
                if rnd in CURVE_ROUNDS:
                    print(f"    {rnd:4d} {sec:8.3f} {fev:6d} {obj:11.4f} {scale:6.3f}")
        if args.spread:
            finals = [_PerturbedInit(1e-12, seed).fit(y).objective_ for seed in range(args.spread)]
            print(
                f"\n[spread] {args.spread} reference-mode fits from starts perturbed by 1e-12: "
                f"objective min {min(finals):.4f}, median {statistics.median(finals):.4f}, "
                f"max {max(finals):.4f}; at or below {REFERENCE_OBJECTIVE}: "
                f"{sum(f <= REFERENCE_OBJECTIVE for f in finals)}/{len(finals)}"
            )
        # Per-evaluation cost at the start and at the end of the last fit above.
        start = GPDM(n_rounds=0, back_constraint=False).fit(y)
        points = [("initial", start)] + ([(f"{args.modes[-1]} fit's end", model)] if model else [])
        for label, m in points:
            cost = eval_cost(m.params_, m.problem_)
            print(f"\nobjective+gradient, {label} point: {cost * 1e6:.0f} us per evaluation")
        print(f"(reference, not measured by this run: {REFERENCE_EVAL_COST}; {REFERENCE_MEASURED})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
