"""Benchmark: recognition accuracy on the subject-grouped folds, through the real code paths.

For every fold of :func:`motiond.trainer.folds.subject_folds` (nine classes,
``box`` left out as in the issue's evaluation):

- :func:`motiond.trainer.train.train` fits a bundle on the fold's training files
  (preprocessing, GPDMs, the ONNX graph, prototypes, thresholds), exactly as
  ``motiond train`` does;
- :func:`motiond.trainer.evaluate.evaluate` streams the fold's test files
  through the daemon's pipeline, frame by frame, as ``motiond evaluate`` does.

Class GPDMs are reused across folds when a class's training files are the
same (``model_cache``): a class model depends only on its own trials (its
mean is moved to the fold's preprocessing mean), so the reuse changes no
number beyond float32 rounding and saves most of the fits. The paper's mode fits its
shared GPDM on every fold.

Printed: per fold the window accuracy of each mode; pooled over all folds
the window accuracy, macro-F1, file accuracy (majority vote), rejection rate
and per-window cost; subject folds (unseen person) and trial folds
(single-subject classes) apart; the pooled confusion matrix of each mode.

Run from the repository root::

    .venv/bin/python bench/bench_recognition.py                    # both modes, ~20 min
    .venv/bin/python bench/bench_recognition.py --modes motiond --rounds 100
    .venv/bin/python bench/bench_recognition.py --no-rejection     # accuracy without 'unknown'
    .venv/bin/python bench/bench_recognition.py --modes motiond --rounds 100 --folders cmu,cmu-more
    .venv/bin/python bench/bench_recognition.py --modes motiond --crossfit-folds 0,4   # ablation
    .venv/bin/python bench/bench_recognition.py --modes motiond --crossfit-rounds 0,10
    .venv/bin/python bench/bench_recognition.py --modes motiond --crossfit-init full,scratch
    .venv/bin/python bench/bench_recognition.py --crossfit-init scratch --crossfit-align off,on
    .venv/bin/python bench/bench_recognition.py --blocks default,invariants+centroid+fit
    .venv/bin/python bench/bench_recognition.py --modes motiond --augment none,mirror,mirror+speed
    .venv/bin/python bench/bench_recognition.py --folders cmu,cmu-more --split cmu:cmu-more
    .venv/bin/python bench/bench_recognition.py --modes motiond --metric euclidean,within
    .venv/bin/python bench/bench_recognition.py --modes motiond --neighbours 1,5
    .venv/bin/python bench/bench_recognition.py --modes motiond --metric within --shrinkage 0,0.3
    .venv/bin/python bench/bench_recognition.py --modes motiond --schedule restarted,carried:42
    .venv/bin/python bench/bench_recognition.py --modes motiond --dump build/windows.npz

``--dump`` writes every test file's window evidence (per window the distance
to each class and the matcher's rejection, before any label rule) with its
variant, fold, subject and label, so that published-label rules can be
compared offline on every file's opening and changes (``np.load`` it with
``allow_pickle=False``: the arrays are documented in :func:`write_dump`).

Printed besides: the recall of each class and the window accuracy of each
test subject, one column per variant (``--augment`` asks what changes for
which person).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from motiond.daemon.pipeline import PipelineSettings
from motiond.data import data_root
from motiond.io.labels import IndexRow, read_index
from motiond.models.motion import Motion
from motiond.models.recogniser import Recogniser
from motiond.trainer.evaluate import evaluate
from motiond.trainer.folds import Fold, subject_folds
from motiond.trainer.labelled import LabelledFile, find_labelled
from motiond.trainer.scores import classification_report, file_accuracy
from motiond.trainer.train import TrainConfig, train

# One BLAS/OpenMP thread: the figures are those of one core. threadpoolctl reaches
# the libraries loaded so far, so this follows the imports.
threadpool_limits(1)

CLASSES = ("walk", "run", "jump", "kick", "golf", "karate", "dance", "sit", "climb")


@dataclass
class Pooled:
    y_true: list[str] = field(default_factory=list)
    y_pred: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    seconds: float = 0.0
    windows: int = 0

    def add(self, other: Pooled) -> None:
        self.y_true += other.y_true
        self.y_pred += other.y_pred
        self.files += other.files
        self.seconds += other.seconds
        self.windows += other.windows


def summary(p: Pooled) -> str:
    if not p.y_true:
        return "no windows"
    rep = classification_report(p.y_true, p.y_pred, CLASSES)
    facc, _ = file_accuracy(p.files, p.y_true, p.y_pred)
    n_files = len(set(p.files))
    return (
        f"windows {rep.n:5d}  acc {rep.accuracy:.3f}  macro-F1 {rep.macro_f1:.3f}  "
        f"files {facc:.3f} of {n_files}  rejected {rep.rejection_rate:.3f}  "
        f"{1000 * p.seconds / max(p.windows, 1):.3f} ms/window"
    )


def window_evidence(
    model: Recogniser,
    items: Sequence[LabelledFile],
    settings: PipelineSettings,
    motions: dict[Path, Motion],
    variant: str,
    fold: Fold,
) -> list[dict[str, Any]]:
    """Each file's windows before any label rule: class distances and rejections.

    The files are streamed again with each window's own label published
    (majority of 1) and every class listed, so ``label == unknown`` is the
    matcher's rejection and ``top`` holds the distance to every class.
    """
    own = replace(settings, rule="majority", smoothing=1, top_k=len(model.classes))
    ev = evaluate(model, items, settings=own, motions=motions)
    out = []
    for it in items:
        preds = ev.predictions[str(it.path)]
        dist = np.full((len(preds), len(CLASSES)), np.inf)
        for i, p in enumerate(preds):
            for name, d in p.top:
                dist[i, CLASSES.index(name)] = d
        out.append(
            {
                "variant": variant,
                "fold": fold.name,
                "kind": fold.kind,
                "path": str(it.path),
                "subject": str(it.group),
                "label": it.label,
                "distances": dist,
                "rejected": np.array([p.label == "unknown" for p in preds]),
                "t_end": np.array([p.time_end for p in preds]),
            }
        )
    return out


def write_dump(path: Path, files: list[dict[str, Any]], classes: Sequence[str]) -> None:
    """Write :func:`window_evidence` of every file to one npz.

    Arrays: ``classes`` (C,) str; per file f (F files) ``variant``, ``fold``,
    ``kind``, ``path``, ``subject``, ``label`` (F,) str and ``start`` (F + 1,)
    int, the rows of file f being ``start[f]:start[f + 1]`` of the (W,)
    stacked windows ``distances`` (W, C) float (inf: a class the fold did not
    train), ``rejected`` (W,) bool and ``t_end`` (W,) float seconds.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    start = np.cumsum([0] + [len(f["rejected"]) for f in files])
    keys = ("variant", "fold", "kind", "path", "subject", "label")
    np.savez_compressed(
        path,
        classes=np.array(classes),
        start=start,
        distances=np.concatenate([f["distances"] for f in files]),
        rejected=np.concatenate([f["rejected"] for f in files]),
        t_end=np.concatenate([f["t_end"] for f in files]),
        **{k: np.array([f[k] for f in files]) for k in keys},
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="folder holding cmu/")
    parser.add_argument(
        "--folders",
        default="cmu",
        help="comma-separated data folders under --data whose trials are pooled into the "
        "subject folds (default cmu; cmu,cmu-more: both)",
    )
    parser.add_argument("--modes", default="motiond,paper", help="comma-separated modes")
    parser.add_argument("--rounds", type=int, default=30, help="GPDM rounds per fit")
    parser.add_argument("--max-frames", type=int, default=400, help="GPDM frame budget")
    parser.add_argument("--jobs", type=int, default=2, help="parallel GPDM fits")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="segment selection seed of the fits (another seed: another draw of the "
        "frames each class is fitted on, the spread of the fit itself)",
    )
    parser.add_argument("--no-rejection", action="store_true", help="never predict unknown")
    parser.add_argument("--folds", type=int, default=0, help="only the first N folds (0: all)")
    parser.add_argument(
        "--exclude-class",
        action="append",
        default=[],
        metavar="X",
        help="never train class X; its windows measure rejection (repeatable)",
    )
    parser.add_argument("--bc-width-scale", type=float, default=None, help="GPDM setting")
    parser.add_argument(
        "--crossfit-folds",
        default=None,
        help="comma-separated held-out fits per class for the prototypes, each a variant "
        "sharing the class fits (0: off; default: the training default only)",
    )
    parser.add_argument(
        "--crossfit-rounds",
        default=None,
        help="comma-separated rounds of each held-out fit, each a variant sharing the class "
        "fits (default: the training default only)",
    )
    parser.add_argument(
        "--crossfit-init",
        default=None,
        help="comma-separated starts of the held-out fits (full, scratch), each a variant "
        "sharing the class fits (default: the training default only)",
    )
    parser.add_argument(
        "--crossfit-align",
        default=None,
        help="comma-separated off,on: held-out fits aligned to the full model "
        "(crossfit_align), each a variant sharing the class fits",
    )
    parser.add_argument(
        "--blocks",
        default=None,
        help="comma-separated descriptor block sets, each a variant sharing the class fits "
        "(e.g. default,invariants+centroid+fit)",
    )
    parser.add_argument(
        "--split",
        default=None,
        metavar="TRAIN:TEST",
        help="instead of the subject folds, one split: train on every trial of data folder "
        "TRAIN, test on those of TEST (e.g. cmu:cmu-more, new people only)",
    )
    parser.add_argument(
        "--augment",
        default=None,
        help="comma-separated augmentation sets of the prototypes, each a variant sharing "
        "the class fits (none, mirror, speed, mirror+speed; default: the training default); "
        "+fits also fits the class GPDMs on the copies (augment_fits)",
    )
    parser.add_argument(
        "--centres",
        default=None,
        help="comma-separated projection_centres values, each a variant of every mode "
        "sharing its GPDM fits (default: the training default only)",
    )
    parser.add_argument(
        "--metric",
        default=None,
        help="comma-separated matcher metrics (euclidean, within), each a variant sharing "
        "every fit (default: the training default only)",
    )
    parser.add_argument(
        "--neighbours",
        default=None,
        help="comma-separated matcher neighbours (k nearest prototypes per class), each a "
        "variant sharing every fit (default: the training default only)",
    )
    parser.add_argument(
        "--shrinkage",
        default=None,
        help="comma-separated metric_shrinkage values of the within metric, each a variant "
        "sharing every fit (default: the training default only)",
    )
    parser.add_argument(
        "--schedule",
        default=None,
        help="comma-separated GPDM schedules, each a variant with fits of its own: "
        "'restarted' (SCG restarted every round, --rounds rounds) or 'carried:N' "
        "(gpdm_warm_start, N rounds); e.g. restarted,carried:42",
    )
    parser.add_argument(
        "--coverage",
        default=None,
        help="comma-separated segment_coverage values (trial, subject), each a variant "
        "with fits of its own (default: the training default only)",
    )
    parser.add_argument(
        "--dump",
        type=Path,
        default=None,
        metavar="NPZ",
        help="write every test file's per-window class distances and rejections (npz)",
    )
    args = parser.parse_args(argv)
    mode_names = [m.strip() for m in args.modes.split(",") if m.strip()]

    # Each option is an axis of choices (name suffix, training-setting overrides); a
    # variant, one column of the tables, takes one choice per axis.
    def axis(
        raw: str | None, choice: Callable[[str], tuple[str, dict[str, Any]]]
    ) -> list[tuple[str, dict[str, Any]]]:
        return [choice(v.strip()) for v in raw.split(",")] if raw else [("", {})]

    def augment_choice(v: str) -> tuple[str, dict[str, Any]]:
        names = [] if v == "none" else v.split("+")
        # "fits": the copies also in the class fits (augment_fits; fits of its own).
        return f"/{v}", {
            "augment_fits": "fits" in names,
            "augment": tuple(n for n in names if n != "fits"),
        }

    def schedule_choice(v: str) -> tuple[str, dict[str, Any]]:
        if v == "restarted":
            return "/restarted", {"gpdm_warm_start": False}
        kind, _, rounds = v.partition(":")
        if kind != "carried" or not rounds.isdigit():
            parser.error(f"--schedule takes restarted or carried:N, got {v!r}")
        return f"/carried{rounds}", {"gpdm_warm_start": True, "gpdm_rounds": int(rounds)}

    axes = [
        axis(args.centres, lambda v: (f"/c{v}", {"projection_centres": int(v)})),
        axis(args.crossfit_folds, lambda v: (f"/cf{v}", {"crossfit_folds": int(v)})),
        axis(args.crossfit_rounds, lambda v: (f"/cr{v}", {"crossfit_rounds": int(v)})),
        axis(args.crossfit_init, lambda v: (f"/{v}", {"crossfit_init": v})),
        axis(
            args.crossfit_align,
            lambda v: ("/aligned" if v == "on" else "/unaligned", {"crossfit_align": v == "on"}),
        ),
        axis(
            args.blocks,
            lambda v: (
                ("", {})
                if v == "default"
                else (f"/{v}", {"descriptor_blocks": tuple(v.split("+"))})
            ),
        ),
        axis(args.augment, augment_choice),
        axis(args.metric, lambda v: (f"/{v}", {"metric": v})),
        axis(args.neighbours, lambda v: (f"/k{v}", {"neighbours": int(v)})),
        axis(args.shrinkage, lambda v: (f"/s{v}", {"metric_shrinkage": float(v)})),
        axis(args.schedule, schedule_choice),
        axis(args.coverage, lambda v: (f"/{v}", {"segment_coverage": v})),
    ]
    # Variant name -> (mode, its training-setting overrides).
    variants: dict[str, tuple[str, dict[str, Any]]] = {
        m + "".join(name for name, _ in combo): (
            m,
            {k: v for _, over in combo for k, v in over.items()},
        )
        for m in mode_names
        for combo in itertools.product(*axes)
    }
    modes = list(variants)

    t_start = time.perf_counter()
    root = args.data or data_root()
    # Files are keyed "folder/path" so that the folds of several folders never mix two files.
    rows: list[IndexRow] = []
    items: dict[str, LabelledFile] = {}
    for name in (f.strip() for f in args.folders.split(",") if f.strip()):
        folder = root / name
        index = folder / "INDEX.tsv"
        rows += [replace(r, file=f"{name}/{r.file}") for r in read_index(index)]
        present = {r.label for r in read_index(index)}
        for it in find_labelled(folder, index, classes=[c for c in CLASSES if c in present]):
            items[f"{name}/{it.path.relative_to(folder)}"] = it
    folds = subject_folds(rows, classes=CLASSES)
    if args.split:
        train_folder, test_folder = args.split.split(":")
        keys = sorted(items)
        folds = [
            Fold(
                f"{train_folder}->{test_folder}",
                tuple(k for k in keys if k.startswith(f"{train_folder}/")),
                tuple(k for k in keys if k.startswith(f"{test_folder}/")),
            )
        ]
    if args.folds:
        folds = folds[: args.folds]
    motions = {it.path: it.load() for it in items.values()}
    print(
        f"{len(items)} trials, {len(folds)} folds; modes {modes}; GPDM {args.rounds} rounds, "
        f"{args.max_frames} frames; rejection {'off' if args.no_rejection else 'on'}",
        flush=True,
    )
    caches: dict[str, dict] = {m: {} for m in mode_names}
    feature_cache: dict = {}  # the augmented copies' features, shared by every variant
    excluded = set(args.exclude_class)
    unseen = {m: [0, 0] for m in modes}  # windows of excluded classes, of which unknown
    # Per window: (excluded?, distance, calibration mean, std) for other rejection_k.
    margins: dict[str, list[tuple[bool, float, float, float]]] = {m: [] for m in modes}
    pooled = {m: {k: Pooled() for k in ("all", "subject", "trial")} for m in modes}
    # Per test subject: windows right, windows (known classes only).
    by_subject: dict[str, dict[str, list[int]]] = {m: {} for m in modes}
    subject_of = {it.path: f"{it.group} {it.label}" for it in items.values()}
    # The same windows' own nearest class: no smoothing, no rejection.
    raw = {m: {k: Pooled() for k in ("all", "subject", "trial")} for m in modes}
    dumped: list[dict[str, Any]] = []
    print(f"{'fold':<22} {'kind':<7} {'test':>4} " + " ".join(f"{m:>8}" for m in modes))
    for fold in folds:
        train_items: list[LabelledFile] = [
            items[f] for f in fold.train_files if items[f].label not in excluded
        ]
        test_items: list[LabelledFile] = [items[f] for f in fold.test_files]
        accs = []
        for mode in modes:
            extra: dict[str, Any] = {}
            if args.bc_width_scale is not None:
                extra["bc_width_scale"] = args.bc_width_scale
            base_mode, overrides = variants[mode]
            extra.update(overrides)
            cfg = TrainConfig(
                **{
                    "mode": base_mode,
                    "gpdm_rounds": args.rounds,
                    "max_frames": args.max_frames,
                    "n_jobs": args.jobs,
                    "seed": args.seed,
                    **extra,
                }
            )
            trained = train(
                train_items,
                cfg,
                motions=motions,
                model_cache=caches[base_mode],
                feature_cache=feature_cache,
            )
            settings = PipelineSettings(
                max_streams=len(test_items) + 1, rejection=not args.no_rejection
            )
            ev = evaluate(trained.model, test_items, settings=settings, motions=motions)
            if args.dump is not None:
                dumped += window_evidence(trained.model, test_items, settings, motions, mode, fold)
            fold_pool = Pooled(seconds=ev.seconds, windows=ev.windows)
            raw_pool = Pooled(seconds=ev.seconds, windows=ev.windows)
            calib = trained.model.matcher.calibration_
            classes = trained.model.classes
            for it in test_items:
                for p in ev.predictions[str(it.path)]:
                    mean, std = calib[classes.index(p.raw_label)]
                    margins[mode].append((it.label in excluded, p.distance, mean, std))
                labels = [p.label for p in ev.predictions[str(it.path)]]
                if it.label not in excluded:
                    raw_labels = [p.raw_label for p in ev.predictions[str(it.path)]]
                    raw_pool.y_true += [it.label] * len(raw_labels)
                    raw_pool.y_pred += raw_labels
                    raw_pool.files += [str(it.path)] * len(raw_labels)
                if it.label in excluded:
                    unseen[mode][0] += len(labels)
                    unseen[mode][1] += sum(lab == "unknown" for lab in labels)
                    continue
                fold_pool.y_true += [it.label] * len(labels)
                fold_pool.y_pred += labels
                fold_pool.files += [str(it.path)] * len(labels)
                right = sum(lab == it.label for lab in labels)
                by_subject[mode].setdefault(subject_of[it.path], [0, 0])
                by_subject[mode][subject_of[it.path]][0] += right
                by_subject[mode][subject_of[it.path]][1] += len(labels)
            pooled[mode]["all"].add(fold_pool)
            pooled[mode][fold.kind].add(fold_pool)
            raw[mode]["all"].add(raw_pool)
            raw[mode][fold.kind].add(raw_pool)
            n = len(fold_pool.y_true)
            accs.append(
                sum(a == b for a, b in zip(fold_pool.y_true, fold_pool.y_pred, strict=True))
                / max(n, 1)
            )
        print(
            f"{fold.name:<22} {fold.kind:<7} {len(test_items):>4} "
            + " ".join(f"{a:>8.3f}" for a in accs),
            flush=True,
        )
    print()
    for mode in modes:
        for kind in ("all", "subject", "trial"):
            print(f"{mode:<8} {kind:<8} {summary(pooled[mode][kind])}")
        for kind in ("all", "subject", "trial"):
            own = summary(raw[mode][kind])
            print(f"{mode:<8} {kind:<8} {own}  (own window: no smoothing, no rejection)")
    for mode in modes:
        n, u = unseen[mode]
        known = pooled[mode]["all"]
        wrong = sum(p == "unknown" for p in known.y_pred) / max(len(known.y_pred), 1)
        if excluded:
            print(
                f"{mode:<8} rejection: {u}/{n} windows of never-trained {sorted(excluded)} "
                f"-> unknown ({u / max(n, 1):.3f}); known windows rejected {wrong:.3f}"
            )
        # Other thresholds from the same distances (mean + k std per class).
        rows = margins[mode]
        for k in (1.0, 2.0, 3.0, 4.0, 5.0):
            out = [d > m + k * sd for _, d, m, sd in rows]
            ex = [o for (e, *_), o in zip(rows, out, strict=True) if e]
            kn = [o for (e, *_), o in zip(rows, out, strict=True) if not e]
            u_rate, k_rate = sum(ex) / max(len(ex), 1), sum(kn) / max(len(kn), 1)
            print(
                f"{mode:<8} rejection_k {k:.0f}: known windows rejected {k_rate:.3f}"
                + (f", never-trained -> unknown {u_rate:.3f}" if excluded else "")
            )
    print("\nrecall per class (pooled windows)")
    print(f"{'class':<12} " + " ".join(f"{m:>16}" for m in modes))
    reports = {
        m: classification_report(pooled[m]["all"].y_true, pooled[m]["all"].y_pred, CLASSES)
        for m in modes
    }
    for i, c in enumerate(CLASSES):
        print(f"{c:<12} " + " ".join(f"{reports[m].recall[i]:>16.3f}" for m in modes))
    print("\nwindow accuracy per test subject and class (windows right / windows)")
    print(f"{'subject class':<16} " + " ".join(f"{m:>16}" for m in modes))
    for key in sorted(set().union(*(by_subject[m] for m in modes))):
        cells = []
        for m in modes:
            right, n = by_subject[m].get(key, (0, 0))
            cells.append(f"{right / max(n, 1):.3f} ({right:>4}/{n:<4})")
        print(f"{key:<16} " + " ".join(f"{c:>16}" for c in cells))
    for mode in modes:
        p = pooled[mode]["all"]
        print(f"\n{mode}: pooled over all folds")
        print(classification_report(p.y_true, p.y_pred, CLASSES).format())
        r = raw[mode]["all"]
        print(f"\n{mode}: pooled over all folds, own windows (no smoothing, no rejection)")
        print(classification_report(r.y_true, r.y_pred, CLASSES).format())
    if args.dump is not None:
        write_dump(args.dump, dumped, CLASSES)
        print(f"\nwrote {len(dumped)} files' window evidence to {args.dump}")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
