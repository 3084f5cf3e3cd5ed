"""Benchmark: how each published-label rule opens a stream, with and without an onset margin.

Reads the window evidence that ``bench_recognition.py --dump`` writes (every
held-out test file's per-window class distances and rejections, per variant)
and replays each file through every rule of the grid with each onset margin
(:class:`motiond.models.decoding.OnsetRule`), exactly as the daemon's
pipeline would publish it. Printed per variant, one row per rule and onset:

- ``first right``: share of files whose first published class is their own
  (a file that never publishes a class counts as wrong);
- ``clean``: share whose first published class is their own and that publish
  no other class after it (``unknown`` allowed): what ``make demo`` asks of
  each stream;
- ``never``: files that publish no class at all;
- ``open s``: median and 90th percentile of the time from a file's first
  window to its first class (files that publish one);
- ``window acc``: share of all windows whose published label is the file's.

Run from the repository root (the dump takes one ``bench_recognition`` run)::

    .venv/bin/python bench/bench_recognition.py --modes motiond --folders cmu,cmu-more \\
        --folds 19 --augment none,mirror --dump build/windows.npz
    .venv/bin/python bench/bench_onset.py build/windows.npz
    .venv/bin/python bench/bench_onset.py build/windows.npz --onsets 0,0.25,0.5,0.75,1
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from motiond.models.decoding import (
    ForwardRule,
    HysteresisRule,
    LabelRule,
    MajorityRule,
    decode,
    rule_from_dict,
    window_log_scores,
)

#: The rules each onset margin is tried with.
RULES: tuple[MajorityRule | HysteresisRule | ForwardRule, ...] = (
    MajorityRule(1),
    MajorityRule(5),
    MajorityRule(9),
    HysteresisRule(1.0, 2),
    HysteresisRule(0.5, 2),
    ForwardRule(4.0),
)


def opening(
    rule: LabelRule, files: Sequence[tuple[np.ndarray, int]], hop_s: float
) -> dict[str, float]:
    """The opening figures of ``rule`` over files of (T, C + 1) window scores and their label."""
    first_right = clean = never = right = windows = 0
    delays = []
    for scores, label in files:
        unknown = scores.shape[1] - 1
        published = decode(rule, scores)
        right += int((published == label).sum())
        windows += len(published)
        opened = np.flatnonzero(published != unknown)
        if opened.size == 0:
            never += 1
            continue
        classes = published[opened]
        first_right += int(classes[0] == label)
        clean += int(bool((classes == label).all()))
        delays.append(hop_s * opened[0])
    n = max(len(files), 1)
    d = np.array(delays) if delays else np.array([np.nan])
    return {
        "first_right": first_right / n,
        "clean": clean / n,
        "never": never,
        "open_median": float(np.median(d)),
        "open_p90": float(np.quantile(d, 0.9)),
        "window_acc": right / max(windows, 1),
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path, help="npz written by bench_recognition.py --dump")
    ap.add_argument("--onsets", default="0,0.25,0.5,0.75,1", help="onset margins (comma-separated)")
    args = ap.parse_args(argv)
    d = np.load(args.dump, allow_pickle=False)
    classes = [str(c) for c in d["classes"]]
    start = d["start"]
    onsets = [float(v) for v in args.onsets.split(",")]
    for variant in sorted(set(d["variant"].tolist())):
        files = []
        hops = []
        for f in np.flatnonzero(d["variant"] == variant):
            a, b = start[f], start[f + 1]
            if b == a:
                continue
            scores = window_log_scores(d["distances"][a:b], d["rejected"][a:b])
            files.append((scores, classes.index(str(d["label"][f]))))
            hops += np.diff(d["t_end"][a:b]).tolist()
        hop_s = float(np.median(hops)) if hops else float("nan")
        print(f"\n{variant}: {len(files)} files, windows every {hop_s:g} s")
        print("| rule | onset | first right | clean | never | open s median | p90 | window acc |")
        print("|---|---|---|---|---|---|---|---|")
        for base in RULES:
            for onset in onsets:
                rule = rule_from_dict({**base.to_dict(), "onset_margin": onset})
                r = opening(rule, files, hop_s)
                params = ", ".join(f"{k}={v:g}" for k, v in base.to_dict().items() if k != "rule")
                print(
                    f"| {base.name} {params} | {onset:g} | {r['first_right']:.3f} | "
                    f"{r['clean']:.3f} | {r['never']} | {r['open_median']:.2f} | "
                    f"{r['open_p90']:.2f} | {r['window_acc']:.3f} |"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
