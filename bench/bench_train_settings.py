"""Benchmark: what training settings cost after the class GPDM fits, side by side.

The nine-class bundle of ``$MOTIOND_DATA/cmu`` (box left out) is trained
with each settings file given (``--config``, repeatable; ``default`` for
the shipped defaults), the variants alternated ``--runs`` times. The class
GPDMs are fitted once and shared through ``train``'s ``model_cache`` (a
class GPDM depends only on its own trials and GPDM settings), so each timed
``train`` call is everything else: loading and preprocessing, cross-fitting
(its held-out fits are dropped from the cache before every call, so each
call fits them again), prototypes, centre reductions and the graph's
export. Those parts do not depend on the GPDM rounds, so ``--rounds`` only
sets how long the shared fits take beforehand. The whole ``motiond train``
time is this plus the class fits (``training.fits`` in the manifest).

Run from the repository root::

    .venv/bin/python bench/bench_train_settings.py --config default --config old.toml --runs 3
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from motiond.data import data_root
from motiond.trainer.labelled import find_labelled
from motiond.trainer.train import TrainConfig, train

# One BLAS/OpenMP thread in this process (fit workers limit their own); after the imports.
threadpool_limits(1)

CLASSES = ("walk", "run", "jump", "kick", "golf", "karate", "dance", "sit", "climb")


def config_of(name: str, rounds: int, n_jobs: int) -> TrainConfig:
    """``default`` or a TOML settings file, with the benchmark's rounds and workers."""
    if name == "default":
        return TrainConfig(gpdm_rounds=rounds, n_jobs=n_jobs)
    return TrainConfig.from_toml(name, gpdm_rounds=rounds, n_jobs=n_jobs)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--config",
        action="append",
        required=True,
        metavar="TOML",
        help="a settings file (docs/training.md), or default; repeat to compare",
    )
    parser.add_argument("--runs", type=int, default=3, help="timed calls per variant (3)")
    parser.add_argument("--rounds", type=int, default=20, help="GPDM rounds of the shared fits")
    parser.add_argument("--jobs", type=int, default=2, help="parallel fits (2)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")

    cmu = data_root() / "cmu"
    items = find_labelled(cmu, cmu / "INDEX.tsv", classes=CLASSES)
    configs = [config_of(c, args.rounds, args.jobs) for c in args.config]
    cache: dict[tuple[Any, ...], Any] = {}
    t0 = time.perf_counter()
    trained = train(items, configs[0], model_cache=cache)
    fits = sum(f["seconds"] for f in trained.manifest["training"]["fits"].values())
    print(
        f"{len(items)} files; the shared class fits ({args.rounds} rounds, {args.jobs} workers): "
        f"{time.perf_counter() - t0:.1f} s with everything else once, class fits {fits:.1f} s"
    )
    seconds: list[list[float]] = [[] for _ in configs]
    for r in range(args.runs):
        for i, cfg in enumerate(configs):
            # The held-out fits are part of what cross-fitting costs: fit them again.
            for key in [k for k in cache if k[0] == "crossfit"]:
                del cache[key]
            t = time.perf_counter()
            train(items, cfg, model_cache=cache)
            seconds[i].append(time.perf_counter() - t)
            print(f"  run {r + 1}: {args.config[i]}: {seconds[i][-1]:.1f} s", flush=True)
    print("\n| settings | seconds after the class fits (runs) | median | / the first's |")
    print("|---|---|---|---|")
    base = statistics.median(seconds[0])
    for name, s in zip(args.config, seconds, strict=True):
        med = statistics.median(s)
        print(
            f"| {Path(name).name} | {' / '.join(f'{x:.1f}' for x in s)} | {med:.1f} | "
            f"{med / base:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
