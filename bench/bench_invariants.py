"""Throughput of the curve moment invariants (not a test).

Windows of T = 40 points, single core. Prints windows per second for

- the batch form ``curve_invariants`` on a (B, 40, 3) array;
- the prefix-sum form ``sliding_invariants`` over one long curve, hop 1 and 10;
- the streaming form ``SlidingMoments.update`` + ``invariants`` once per hop
  (per-call cost in microseconds).

Usage::

    .venv/bin/python bench/bench_invariants.py [--quick] [--rule exact] [--repeat 5]
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable
from functools import partial

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from motiond.models.invariants import (
    RULES,
    SlidingMoments,
    curve_invariants,
    sliding_invariants,
)

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)

T = 40


def best_time(fn: Callable[[], object], repeat: int) -> float:
    """Smallest wall time of ``repeat`` runs (after one warm-up run)."""
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def stream(curve: NDArray[np.float64], hop: int, rule: str) -> int:
    """Feed ``curve`` hop points at a time, querying after each full window."""
    sm = SlidingMoments(T, rule=rule)
    calls = 0
    if hop == 1:
        for point in curve:
            sm.update(point)
            if sm.ready:
                sm.invariants()
                calls += 1
    else:
        for i in range(0, len(curve), hop):
            sm.update(curve[i : i + hop])
            if sm.ready:
                sm.invariants()
                calls += 1
    return calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    parser.add_argument("--rule", default="exact", choices=RULES)
    parser.add_argument("--repeat", type=int, default=None, help="timed runs per case (best)")
    args = parser.parse_args()
    repeat = args.repeat or (2 if args.quick else 5)
    n_batch = 10_000 if args.quick else 100_000
    n_curve = 100_000 if args.quick else 1_000_000
    n_stream = 20_000 if args.quick else 200_000

    rng = np.random.default_rng(0)
    batch = rng.normal(size=(n_batch, T, 3)).cumsum(axis=1)
    curve = rng.normal(size=(n_curve, 3)).cumsum(axis=0)
    short = curve[:n_stream]

    rows: list[tuple[str, str, int, float]] = []
    dt = best_time(lambda: curve_invariants(batch, rule=args.rule), repeat)
    rows.append(("curve_invariants", f"B={n_batch}", n_batch, dt))
    for hop in (1, 10):
        n_win = (n_curve - T) // hop + 1
        dt = best_time(partial(sliding_invariants, curve, T, hop, rule=args.rule), repeat)
        rows.append(("sliding_invariants", f"T={n_curve} hop={hop}", n_win, dt))
    for hop in (1, 10):
        calls = stream(short, hop, args.rule)
        dt = best_time(partial(stream, short, hop, args.rule), max(1, repeat // 2))
        rows.append(("SlidingMoments", f"{n_stream} pts hop={hop}", calls, dt))

    print(
        f"motiond invariants bench: W = {T} points, rule {args.rule!r}, single thread, "
        f"numpy {np.__version__}, Python {platform.python_version()}, best of {repeat}"
    )
    head = ("form", "case", "windows", "seconds", "windows/s", "us/window")
    table = [
        (form, case, f"{n:,}", f"{dt:.4f}", f"{n / dt:,.0f}", f"{dt / n * 1e6:.2f}")
        for form, case, n, dt in rows
    ]
    widths = [max(len(r[i]) for r in [head, *table]) for i in range(len(head))]
    for i, r in enumerate([head, *table]):
        print(
            "  ".join(
                c.ljust(w) if j < 2 else c.rjust(w)
                for j, (c, w) in enumerate(zip(r, widths, strict=True))
            )
        )
        if i == 0:
            print("  ".join("-" * w for w in widths))
    print("SlidingMoments us/window = one update(hop points) + one invariants() call")


if __name__ == "__main__":
    main()
