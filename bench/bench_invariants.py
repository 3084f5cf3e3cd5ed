"""Throughput of the curve moment invariants (not a test).

Windows of T = 40 points, single core. Prints windows per second for

- the batch form ``curve_invariants`` on a (B, 40, 3) array;
- the prefix-sum form ``sliding_invariants`` over one long curve, hop 1 and 10;
- the one-stream form ``SlidingMoments.update`` + ``invariants`` once per hop
  (per-call cost in microseconds);
- the daemon's form, ``WindowAccumulator.update`` on 1000 streams x 1 frame
  per call (one latent space) + ``window_invariants`` of the windows it
  completes, hop 1 and 10.

The first three are library forms that no motiond command runs; the daemon
(and ``motiond evaluate``) run the last (docs/invariants.md, "What production
runs").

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
from motiond.models.recognition import WindowAccumulator, window_invariants

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)

T = 40
#: Streams of the WindowAccumulator case, each sending one frame per update call.
N_STREAMS = 1000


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


def accumulate(curve: NDArray[np.float64], hop: int, rule: str) -> int:
    """Feed ``curve`` as N_STREAMS streams, one frame of each per call; count the windows."""
    per_stream = curve.shape[0] // N_STREAMS
    # Stream i is the i-th stretch of the curve; frames[t] holds every stream's frame t.
    frames = curve[: per_stream * N_STREAMS].reshape(N_STREAMS, per_stream, 1, 3)
    frames = np.ascontiguousarray(frames.transpose(1, 0, 2, 3))
    acc = WindowAccumulator(T, hop, 1, capacity=N_STREAMS, rule=rule)
    slots = np.arange(N_STREAMS)
    for slot in slots.tolist():
        acc.reset(slot)
    windows = 0
    for tick in frames:
        _, sums = acc.update(slots, tick)
        window_invariants(sums)
        windows += sums.moments.shape[0]
    return windows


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
    for hop in (1, 10):
        windows = accumulate(curve, hop, args.rule)
        dt = best_time(partial(accumulate, curve, hop, args.rule), max(1, repeat // 2))
        case = f"{N_STREAMS} streams x {n_curve // N_STREAMS} frames hop={hop}"
        rows.append(("WindowAccumulator", case, windows, dt))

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
    print(
        f"WindowAccumulator us/window = update calls of {N_STREAMS} frames + window_invariants, "
        "per completed window"
    )


if __name__ == "__main__":
    main()
