"""Benchmark: the published label on continuous streams, per label rule (latency vs flicker).

Builds continuous streams by joining held-back CMU trials of different
classes, one subject per stream, writes them with their labels table (spans)
to an output folder, trains a bundle on every other trial of both data
folders (or takes ``--model``), and runs
:func:`motiond.trainer.continuous.evaluate_continuous` (``motiond evaluate
--continuous``) once per label rule and parameter. Printed: one row per rule
with frame accuracy, macro-F1, segmental F1@0.10/0.25/0.50, edit score,
change latency (median, p90, misses) and spurious changes per minute.

**Joining trials.** Trial B follows trial A with a blend of ``--blend``
seconds (0.25): B is re-based so that its root continues from A's root at the
start of the blend (B's horizontal root path is rotated about the vertical
axis by the heading difference and moved to start at A's position; B's root
rotation is turned by the same heading; its height is kept), then the last
``blend`` seconds of A and the first of B are cross-faded linearly, every
channel (angles unwrapped to B's nearest turn of A's first). Without this the
root would jump (a spike of velocity and yaw rate) at every join. The true
change is annotated at the middle of the blend; every frame is annotated.

The streams use trials of subjects 14 (climb, sit) and 16 (walk, run,
jump); ``box`` is left out of training and streams as in ``make demo``. The
bundle never sees a held-back trial.

Run from the repository root (training ~4-5 min on 2 cores)::

    nice -n 10 .venv/bin/python bench/bench_continuous.py               # default rules grid
    .venv/bin/python bench/bench_continuous.py --model build/bench-continuous/bundle --plot
    .venv/bin/python bench/bench_continuous.py --rounds 20 --max-frames 150   # quick look
    .venv/bin/python bench/bench_continuous.py --model M --onset 0,0.5,1   # with onsets
    .venv/bin/python bench/bench_continuous.py --metric within --out build/bc-within
    .venv/bin/python bench/bench_continuous.py --metric within --metric-shrinkage 0.3
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from motiond.daemon.pipeline import PipelineSettings
from motiond.data import data_root
from motiond.io.arrays import write_npz
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.recogniser import load_recogniser
from motiond.models.rotation import (
    euler_to_matrix,
    horizontal_axes,
    matrix_to_euler,
    rotate_about_up,
    split_heading,
)
from motiond.trainer.continuous import ContinuousEvaluation, evaluate_continuous
from motiond.trainer.labelled import find_labelled
from motiond.trainer.train import TrainConfig, train_bundle

threadpool_limits(1)

#: Each stream: its trials in order, (file in cmu/, label). One subject per stream.
STREAMS: dict[str, list[tuple[str, str]]] = {
    "s14-climb-sit": [
        ("14/14_22.amc", "climb"),
        ("14/14_32.amc", "sit"),
        ("14/14_34.amc", "climb"),
        ("14/14_30.amc", "sit"),
    ],
    "s16-walk-run-jump": [
        ("16/16_31.amc", "walk"),
        ("16/16_55.amc", "run"),
        ("16/16_07.amc", "jump"),
        ("16/16_22.amc", "walk"),
        ("16/16_45.amc", "run"),
        ("16/16_06.amc", "jump"),
    ],
    "s16-walk-jump-run": [
        ("16/16_21.amc", "walk"),
        ("16/16_01.amc", "jump"),
        ("16/16_36.amc", "run"),
        ("16/16_15.amc", "walk"),
    ],
}
LEFT_OUT_CLASSES = ("box",)

#: The rules compared: (rule, parameters).
GRID: list[dict[str, Any]] = [
    *({"rule": "majority", "windows": k} for k in (1, 3, 5, 7, 9)),
    *(
        {"rule": "hysteresis", "margin": m, "windows": k}
        for m, k in ((0.5, 2), (1.0, 2), (1.0, 3), (2.0, 2), (2.0, 3))
    ),
    *({"rule": "forward", "switch_cost": c} for c in (1.0, 2.0, 4.0, 6.0, 8.0, 12.0)),
]


def _root_columns(motion: Motion, root: str) -> tuple[list[int], list[int], str]:
    """Indices of the root's translation (tx ty tz) and rotation channels, and its order."""
    order = motion.rotation_orders[root]
    pos = [int(i) for i in motion.index([f"{root}.t{a}" for a in "xyz"])]
    rot = [int(i) for i in motion.index([f"{root}.r{a}" for a in order])]
    return pos, rot, order


def _heading(frames: np.ndarray, rot: list[int], order: str, up: str) -> np.ndarray:
    heading, _ = split_heading(euler_to_matrix(frames[:, rot], order), up)
    return heading


def rebase(a_frame: np.ndarray, b: Motion, root: str) -> np.ndarray:
    """B's frames with its root continuing from ``a_frame`` (one frame of A): position, heading."""
    frames = np.array(b.frames)
    pos, rot, order = _root_columns(b, root)
    up = b.up_axis
    turn = float(
        _heading(a_frame[None], rot, order, up)[0] - _heading(frames[:1], rot, order, up)[0]
    )
    u, v = horizontal_axes(up)
    hz = [pos["xyz".index(u)], pos["xyz".index(v)]]
    rel = frames[:, hz] - frames[0, hz]
    frames[:, hz] = rotate_about_up(rel, np.full(len(frames), turn), up) + a_frame[hz]
    # The same turn of the root rotation: R' = R_up(turn) @ R.
    yaw = euler_to_matrix(np.array([[turn if ax == up else 0.0 for ax in "xyz"]]), "xyz")[0]
    mats = np.einsum("ij,tjk->tik", yaw, euler_to_matrix(frames[:, rot], order))
    frames[:, rot] = matrix_to_euler(mats, order)
    return frames


def join(trials: Sequence[Motion], blend_seconds: float, root: str) -> tuple[Motion, list[float]]:
    """The trials as one motion, each blended into the next; the boundary times (seconds)."""
    first = trials[0]
    rate = first.frame_rate
    n = max(1, round(blend_seconds * rate))
    out = np.array(first.frames)
    bounds = [0.0]
    for b in trials[1:]:
        if b.channels != first.channels or b.frame_rate != rate:
            raise SystemExit(f"{b.source}: another skeleton or rate than {first.source}")
        a0 = out.shape[0] - n
        nb = rebase(out[a0], b, root)
        # Angles to the turn nearest A's, so the cross-fade never sweeps through 360 deg.
        angular = [i for i, c in enumerate(b.channels) if c.split(".")[-1].startswith("r")]
        shift = np.round((out[a0, angular] - nb[0, angular]) / 360.0) * 360.0
        nb[:, angular] += shift
        w = (np.arange(n) + 0.5)[:, None] / n
        out = np.concatenate([out[:a0], (1 - w) * out[a0:] + w * nb[:n], nb[n:]])
        bounds.append((a0 + n / 2) / rate)
    bounds.append(out.shape[0] / rate)
    return first.replace(frames=out, source="joined"), bounds


def build_streams(data: Path, out: Path, blend: float) -> Path:
    """Write the joined streams (``.npz``) and ``labels.tsv`` with their spans; return the table."""
    out.mkdir(parents=True, exist_ok=True)
    rows = ["file\tlabel\tsubject\tstart\tend"]
    for name, trials in STREAMS.items():
        motions = [load_motion(data / "cmu" / f) for f, _ in trials]
        joined, bounds = join(motions, blend, "root")
        write_npz(out / f"{name}.npz", joined)
        subject = trials[0][0].split("/")[0]
        for (_, label), a, b in zip(trials, bounds[:-1], bounds[1:], strict=True):
            rows.append(f"{name}.npz\t{label}\t{subject}\t{a:.4f}\t{b:.4f}")
    table = out / "labels.tsv"
    table.write_text("\n".join(rows) + "\n")
    return table


def training_tables(data: Path, out: Path) -> list[Path]:
    """Both INDEX.tsv without the held-back trials and the left-out classes."""
    held = {f for trials in STREAMS.values() for f, _ in trials}
    tables = []
    for folder in ("cmu", "cmu-more"):
        lines = (data / folder / "INDEX.tsv").read_text().splitlines()
        header, body = lines[0], lines[1:]
        cols = header.split("\t")
        fi, li = cols.index("file"), cols.index("label")
        keep = [
            r
            for r in body
            if r.strip()
            and not (folder == "cmu" and r.split("\t")[fi] in held)
            and r.split("\t")[li] not in LEFT_OUT_CLASSES
        ]
        path = out / f"train-{folder}.tsv"
        path.write_text("\n".join([header, *keep]) + "\n")
        tables.append(path)
    return tables


@dataclass
class Row:
    rule: dict[str, Any]
    ev: ContinuousEvaluation

    @property
    def name(self) -> str:
        params = ", ".join(f"{k}={v:g}" for k, v in self.rule.items() if k != "rule")
        return f"{self.rule['rule']} {params}"


def _f(x: float | None, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def table(rows: Sequence[Row]) -> str:
    head = (
        "| rule | frame acc | macro-F1 | F1@0.10 | F1@0.25 | F1@0.50 | edit | "
        "latency median s | p90 s | missed | spurious/min |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        d = r.ev.summary()
        f1, lat = d["segmental_f1"], d["latency"]
        lines.append(
            f"| {r.name} | {_f(d['frame_accuracy'], 3)} | {_f(d['macro_f1'], 3)} | "
            f"{_f(f1['0.10'], 1)} | {_f(f1['0.25'], 1)} | {_f(f1['0.50'], 1)} | "
            f"{_f(d['edit'], 1)} | {_f(lat['median_s'], 2)} | {_f(lat['p90_s'], 2)} | "
            f"{lat['misses']}/{lat['changes']} | {_f(d['spurious_per_minute'], 2)} |"
        )
    return "\n".join(lines)


def plot(rows: Sequence[Row], out: Path) -> Path:
    from motiond.trainer.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = {"majority": "tab:blue", "hysteresis": "tab:orange", "forward": "tab:green"}
    for rule in colours:
        mine = [r for r in rows if r.rule["rule"] == rule]
        xs = [r.ev.summary()["spurious_per_minute"] for r in mine]
        ys = [r.ev.summary()["latency"]["median_s"] or math.nan for r in mine]
        ax.plot(xs, ys, "o-", color=colours[rule], label=rule)
        for r, x, y in zip(mine, xs, ys, strict=True):
            ax.annotate(
                r.name.split(" ", 1)[1],
                (x, y),
                fontsize=6,
                xytext=(3, 3),
                textcoords="offset points",
            )
    ax.set_xlabel("spurious changes per minute")
    ax.set_ylabel("median change latency (s)")
    ax.set_title("Published-label rules on joined held-back trials")
    ax.legend()
    fig.tight_layout()
    path = out / "latency_vs_flicker.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="folder of cmu/ and cmu-more/")
    ap.add_argument("--out", type=Path, default=Path("build/bench-continuous"))
    ap.add_argument("--model", type=Path, help="a bundle to use instead of training one")
    ap.add_argument("--rounds", type=int, default=100, help="GPDM rounds when training (100)")
    ap.add_argument("--max-frames", type=int, default=400, help="GPDM frames per class (400)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel GPDM fits (2)")
    ap.add_argument("--blend", type=float, default=0.25, help="seconds of cross-fade (0.25)")
    ap.add_argument(
        "--plot",
        action="store_true",
        help="write latency_vs_flicker.png and the timelines of every rule's best into --out",
    )
    ap.add_argument("--rules", help="only these rules (comma-separated)")
    ap.add_argument(
        "--metric",
        default="euclidean",
        help="the trained bundle's matcher metric (euclidean, the training default, or within)",
    )
    ap.add_argument(
        "--neighbours",
        type=int,
        default=1,
        help="the trained bundle's nearest prototypes per class (1, the training default)",
    )
    ap.add_argument(
        "--metric-shrinkage",
        type=float,
        default=0.0,
        help="the within metric's shrinkage in the trained bundle (0, the training default)",
    )
    ap.add_argument(
        "--hop",
        type=float,
        default=None,
        help="seconds between a stream's windows in the pipeline (default: the bundle's)",
    )
    ap.add_argument(
        "--onset",
        default="0",
        help="comma-separated onset_margin values, each with every rule of the grid "
        "(0: the first window's label; e.g. 0,0.5,1)",
    )
    args = ap.parse_args(argv)
    data = args.data or data_root()
    out = args.out
    table_path = build_streams(data, out / "streams", args.blend)
    print(f"streams and their labels table: {table_path}")
    if args.model is None:
        tables = training_tables(data, out)
        items = find_labelled([data / "cmu", data / "cmu-more"], tables)
        bundle = out / "bundle"
        t0 = time.perf_counter()
        cfg = TrainConfig(
            gpdm_rounds=args.rounds,
            max_frames=args.max_frames,
            n_jobs=args.jobs,
            metric=args.metric,
            neighbours=args.neighbours,
            metric_shrinkage=args.metric_shrinkage,
        )
        train_bundle(bundle, items, cfg, overwrite=True)
        print(f"trained {bundle} on {len(items)} trials in {time.perf_counter() - t0:.0f} s")
    else:
        bundle = args.model
    model = load_recogniser(bundle)
    streams = find_labelled(table_path.parent, table_path)
    minutes = 0.0
    rows = []
    wanted = set(args.rules.split(",")) if args.rules else None
    onsets = [float(v) for v in args.onset.split(",")]
    for base, onset in itertools.product(GRID, onsets):
        if wanted is not None and base["rule"] not in wanted:
            continue
        rule = {**base, "onset_margin": onset} if len(onsets) > 1 or onset else base
        settings = PipelineSettings(
            max_streams=len(STREAMS) + 1,
            rule=rule["rule"],
            smoothing=rule.get("windows") if rule["rule"] == "majority" else None,
            hysteresis_margin=rule.get("margin"),
            hysteresis_windows=rule.get("windows") if rule["rule"] == "hysteresis" else None,
            switch_cost=rule.get("switch_cost"),
            onset_margin=onset,
            hop=None if args.hop is None else max(1, round(args.hop * model.rate)),
        )
        ev = evaluate_continuous(model, streams, settings=settings)
        rows.append(Row(rule, ev))
        minutes = ev.summary()["minutes"]
        print(f"  {rows[-1].name}: done", file=sys.stderr)
    changes = rows[0].ev.total.changes if rows else 0
    print(
        f"model {model.name} ({model.sha256[:12]}), {len(STREAMS)} streams, {minutes:.2f} min, "
        f"{changes} true changes, classes {', '.join(model.classes)}"
    )
    print(table(rows))
    if args.plot and rows:
        from motiond.trainer.plots import plot_timelines

        print(f"wrote {plot(rows, out)}")
        for rule in ("majority", "hysteresis", "forward"):
            mine = [r for r in rows if r.rule["rule"] == rule]
            if mine:
                best = max(mine, key=lambda r: r.ev.summary()["segmental_f1"]["0.50"] or 0.0)
                path = plot_timelines(best.ev, out / f"timelines-{rule}")
                print(f"wrote {path} ({best.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
