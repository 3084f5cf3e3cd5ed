"""One GPDM per motion class, fitted in parallel on a frame budget per class.

The recogniser keeps one latent space per class, each with its class GPDM. An exact GPDM costs
O(N^3) per objective evaluation (about 2,100 evaluations per default fit), so
a class is fitted on at most ``max_frames`` of its frames: contiguous segments
of its trials chosen by :func:`motiond.trainer.segments.select_segments`, each
segment its own sequence, so the dynamics are learnt at the preprocessed
rate and never across a gap. Classes within the budget keep every frame.

All classes share one input space: the poses must come from a single
:class:`~motiond.models.preprocess.Preprocessor` fitted on all training
motions, which is kept with the class GPDMs. The fits are independent and run
through :func:`motiond.trainer.parallel.run_parallel` (local processes or a
Dask scheduler); each worker receives plain arrays and settings and returns
the fitted :class:`~motiond.trainer.gpdm.GPDM`.

The default budget, :data:`DEFAULT_MAX_FRAMES` = 400 frames (10 s at 40 Hz),
comes from ``bench/bench_training.py``: fit time grows faster than N^2 while
each doubling of the budget buys a small gain in held-out reconstruction, and
400 keeps the whole development set well inside a 10-minute training run on
two cores (figures: docs/performance.md).
"""

from __future__ import annotations

import inspect
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import ConfigError, NotFittedError, SpecError
from motiond.models.preprocess import Preprocessor
from motiond.trainer.gpdm import GPDM
from motiond.trainer.parallel import run_parallel
from motiond.trainer.segments import (
    DEFAULT_MIN_SEGMENT_FRAMES,
    DEFAULT_SEGMENT_FRAMES,
    Segment,
    segment_frames_total,
    select_segments,
    take_segments,
)
from motiond.types import FloatArray

__all__ = [
    "CLASS_GPDM_DEFAULTS",
    "DEFAULT_MAX_FRAMES",
    "FAST_GPDM_PARAMS",
    "ClassFitSummary",
    "ClassModels",
    "fit_class_models",
    "format_summary",
]

logger = logging.getLogger("motiond.trainer.classfit")

#: Default frame budget per class (see ``bench/bench_training.py``).
DEFAULT_MAX_FRAMES = 400

#: GPDM settings of the class fits unless ``gpdm_params`` says otherwise (workers do
#: not log). :data:`FAST_GPDM_PARAMS` is the faster schedule (docs/decisions.md: why
#: it is not the default).
CLASS_GPDM_DEFAULTS: Mapping[str, Any] = {"log_every": 0}

#: SCG's search state carried across rounds (``warm_start``) and 42 rounds: they
#: end about where 100 restarted rounds (the GPDM default) do, within their
#: rounding spread and at the same latent scale, in 0.42 of the evaluations
#: (figures: docs/performance.md). Opt-in (``gpdm_params=FAST_GPDM_PARAMS``):
#: such fits amplify rounding more, so a class model refitted on inputs shifted
#: by a constant differs from the first by more than rounding after a few rounds.
FAST_GPDM_PARAMS: Mapping[str, Any] = {"warm_start": True, "n_rounds": 42}

#: GPDM constructor arguments that cannot be sent to worker processes.
_UNSENDABLE = ("callback",)


@dataclass(frozen=True)
class ClassFitSummary:
    """What one class GPDM was fitted on and how the fit went.

    Attributes
    ----------
    label : str
    n_trials : int
        Trials of the class.
    trials_used : int
        Trials with at least one segment in the training set.
    n_segments : int
        Sequences the GPDM was fitted on.
    frames_used : int
        N, frames the GPDM was fitted on (at most the budget).
    frames_available : int
        Frames of all the class's trials.
    objective : float
        Final negative log posterior of the fit.
    n_rounds : int
        Optimisation rounds completed.
    n_evaluations : int
        Objective+gradient evaluations.
    seconds : float
        Wall time of the fit in its worker.
    """

    label: str
    n_trials: int
    trials_used: int
    n_segments: int
    frames_used: int
    frames_available: int
    objective: float
    n_rounds: int
    n_evaluations: int
    seconds: float


@dataclass(frozen=True)
class ClassModels:
    """Fitted per-class GPDMs, what each was fitted on, and the shared preprocessing.

    Attributes
    ----------
    models : dict of str to GPDM
        One fitted class GPDM per class label, in the order the classes were given.
    segments : dict of str to tuple of Segment
        The training segments of each class, indices into its list of trials.
    summary : tuple of ClassFitSummary
        One row per class, in the same order.
    preprocessor : Preprocessor
        The fitted spec all class GPDMs' input poses came from.
    seconds : float
        Wall time of the whole (parallel) fit.
    """

    models: dict[str, GPDM]
    segments: dict[str, tuple[Segment, ...]]
    summary: tuple[ClassFitSummary, ...]
    preprocessor: Preprocessor
    seconds: float


@dataclass(frozen=True)
class _ClassJob:
    """Everything a worker needs for one class: plain arrays and settings (picklable)."""

    label: str
    sequences: tuple[FloatArray, ...]
    gpdm_params: dict[str, Any]
    init: GPDM | None = None


def _fit_class(job: _ClassJob) -> tuple[GPDM, float]:
    """Fit one class's GPDM; module-level so that worker processes can run it."""
    t0 = time.perf_counter()
    model = GPDM(**job.gpdm_params).fit(list(job.sequences), init=job.init)
    return model, time.perf_counter() - t0


def _gpdm_params(params: Mapping[str, Any] | None) -> dict[str, Any]:
    """GPDM constructor arguments, checked here rather than in a worker."""
    out: dict[str, Any] = dict(CLASS_GPDM_DEFAULTS)
    out.update(params or {})
    allowed = set(inspect.signature(GPDM.__init__).parameters) - {"self"}
    unknown = sorted(set(out) - allowed)
    if unknown:
        expected = sorted(allowed - set(_UNSENDABLE))
        raise ConfigError(f"unknown GPDM settings {unknown}; expected some of {expected}")
    sent = [k for k in _UNSENDABLE if out.get(k) is not None]
    if sent:
        raise ConfigError(
            f"GPDM settings {sent} cannot be sent to worker processes; "
            "leave them out of gpdm_params"
        )
    return out


def _check_inputs(
    class_poses: Mapping[str, Sequence[ArrayLike]], preprocessor: Preprocessor
) -> dict[str, list[FloatArray]]:
    if not hasattr(preprocessor, "feature_names_"):
        raise NotFittedError(
            "the Preprocessor is not fitted; fit it on all training motions first "
            "(every class GPDM must share its input space)"
        )
    width = len(preprocessor.feature_names_)
    if not class_poses:
        raise SpecError("fit_class_models needs at least one class; got none")
    out: dict[str, list[FloatArray]] = {}
    for label, trials in class_poses.items():
        arrays = [np.asarray(t, dtype=np.float64) for t in trials]
        if not arrays:
            raise SpecError(f"class {label!r} has no trials; drop it or give it poses")
        for i, a in enumerate(arrays):
            if a.ndim != 2 or a.shape[1] != width:
                raise SpecError(
                    f"class {label!r} trial {i}: expected a (T, {width}) array of the "
                    f"preprocessor's features, got shape {a.shape}; transform the motions "
                    "with the shared Preprocessor"
                )
            if not np.all(np.isfinite(a)):
                raise SpecError(f"class {label!r} trial {i} has non-finite values")
        out[str(label)] = arrays
    return out


def fit_class_models(
    class_poses: Mapping[str, Sequence[ArrayLike]],
    preprocessor: Preprocessor,
    *,
    max_frames: int = DEFAULT_MAX_FRAMES,
    segment_frames: int = DEFAULT_SEGMENT_FRAMES,
    min_segment_frames: int = DEFAULT_MIN_SEGMENT_FRAMES,
    gpdm_params: Mapping[str, Any] | None = None,
    seed: int = 0,
    n_jobs: int = 1,
    scheduler: str | None = None,
    inits: Mapping[str, GPDM] | None = None,
    groups: Mapping[str, Sequence[str]] | None = None,
) -> ClassModels:
    """Fit one GPDM per class on at most ``max_frames`` frames of each class.

    Parameters
    ----------
    class_poses : mapping of C labels to sequences of (T_i, F) float arrays
        Each class's trials, transformed by ``preprocessor``.
    preprocessor : Preprocessor
        The fitted spec shared by all classes (fit it on all training motions).
    max_frames : int
        Frame budget per class (see :func:`~motiond.trainer.segments.select_segments`).
    segment_frames, min_segment_frames : int
        Segment length and the length it may shrink to for full trial coverage.
    gpdm_params : mapping, optional
        :class:`~motiond.trainer.gpdm.GPDM` constructor arguments (default:
        its defaults with ``log_every=0``, :data:`CLASS_GPDM_DEFAULTS`; the
        faster schedule is :data:`FAST_GPDM_PARAMS`).
    seed : int
        Seed of the segment selection (the same for every class).
    n_jobs : int
        Local worker processes (1: in this process; -1: every core). Every
        fit uses one BLAS thread (:func:`~motiond.trainer.parallel.run_parallel`),
        so the result does not depend on ``n_jobs``.
    scheduler : str, optional
        Dask scheduler address instead of local processes.
    inits : mapping of label -> GPDM, optional
        Warm starts: a fitted GPDM per label (``GPDM.fit(init=...)``), e.g.
        the full class model for a fit that holds some trials out.
    groups : mapping of label -> sequence of str, optional
        Each class's trials' groups (subjects), one per trial: the segment
        selection covers the groups in turn
        (:func:`~motiond.trainer.segments.select_segments`). A class
        missing here covers its trials in a seeded order.

    Returns
    -------
    ClassModels

    Raises
    ------
    NotFittedError
        If ``preprocessor`` is not fitted.
    SpecError
        If a class has no trials or a trial is not a (T, F) array of finite features.
    ConfigError
        For unknown or unsendable GPDM settings, or a budget out of range.
    """
    t0 = time.perf_counter()
    classes = _check_inputs(class_poses, preprocessor)
    params = _gpdm_params(gpdm_params)
    probe = GPDM(**params)
    min_frames = int(probe.dynamics_order) + 1
    jobs: list[_ClassJob] = []
    chosen: dict[str, tuple[Segment, ...]] = {}
    for label, trials in classes.items():
        lengths = [a.shape[0] for a in trials]
        segs = select_segments(
            lengths,
            max_frames,
            segment_frames=segment_frames,
            min_segment_frames=min_segment_frames,
            min_frames=min_frames,
            seed=seed,
            groups=(groups or {}).get(label),
        )
        chosen[label] = segs
        init = (inits or {}).get(label)
        jobs.append(_ClassJob(label, tuple(take_segments(trials, segs)), params, init))
        logger.info(
            "class %s: %d of %d frames in %d segments from %d of %d trials",
            label,
            segment_frames_total(segs),
            sum(lengths),
            len(segs),
            len({s.trial for s in segs}),
            len(trials),
        )
    # Longest fits first, so that the last worker to finish is not left with a big one.
    order = sorted(range(len(jobs)), key=lambda j: -sum(a.shape[0] for a in jobs[j].sequences))
    logger.info("fitting %d class GPDMs (n_jobs=%s)", len(jobs), n_jobs)
    # One BLAS thread here too: a fit run in this process (n_jobs=1, or a single
    # class) then gives exactly what a worker gives.
    results = run_parallel(_fit_class, [jobs[j] for j in order], n_jobs=n_jobs, scheduler=scheduler)
    fitted: list[tuple[GPDM, float]] = [results[0]] * len(jobs)
    for j, res in zip(order, results, strict=True):
        fitted[j] = res
    models: dict[str, GPDM] = {}
    rows: list[ClassFitSummary] = []
    for job, (model, seconds) in zip(jobs, fitted, strict=True):
        segs = chosen[job.label]
        models[job.label] = model
        rows.append(
            ClassFitSummary(
                label=job.label,
                n_trials=len(classes[job.label]),
                trials_used=len({s.trial for s in segs}),
                n_segments=len(segs),
                frames_used=segment_frames_total(segs),
                frames_available=sum(a.shape[0] for a in classes[job.label]),
                objective=float(model.objective_),
                n_rounds=int(model.n_rounds_),
                n_evaluations=int(model.n_fev_),
                seconds=float(seconds),
            )
        )
        logger.info(
            "class %s: objective %.1f after %d rounds, %.1f s",
            job.label,
            model.objective_,
            model.n_rounds_,
            seconds,
        )
    wall = time.perf_counter() - t0
    logger.info("fitted %d class GPDMs in %.1f s wall", len(jobs), wall)
    return ClassModels(models, chosen, tuple(rows), preprocessor, wall)


def format_summary(models: ClassModels) -> str:
    """The per-class summary as an aligned text table."""
    header = ("class", "trials", "segments", "frames", "of", "objective", "rounds", "fit s")
    rows = [
        (
            r.label,
            f"{r.trials_used}/{r.n_trials}",
            str(r.n_segments),
            str(r.frames_used),
            str(r.frames_available),
            f"{r.objective:.1f}",
            str(r.n_rounds),
            f"{r.seconds:.1f}",
        )
        for r in models.summary
    ]
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in (header, *rows)
    ]
    lines.append(f"wall time {models.seconds:.1f} s")
    return "\n".join(lines)
