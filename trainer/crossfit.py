"""Cross-fitted training descriptors: each training trial described by models that never saw it.

A class GPDM reproduces the latents of its own training poses exactly (the
back-constraint interpolates them) and reconstructs them almost perfectly, so
prototypes computed with the very models that were fitted on them describe a
cleaner world than any unseen window lives in: a new person's window lands
farther from every prototype of its class than the training windows lie from
each other, and the class with the widest spread of prototypes wins. The
remedy is the cross-fitting of statistics: split each class's trials into
folds, fit the class model again without each fold, and describe the fold's
trials in that space with the model that did not see them.

The folds (:func:`crossfit_plan`) hold out *people* where a class has several
subjects: the held-out fit then leaves out every trial of those subjects, and
their trials of every class are described by it in that space (a walk of
subject 16 in the run space comes from a run model without subject 16's runs).
A class of one subject holds out trials instead. A class of one trial has no
fold: its trial keeps the full model's descriptors.

A held-out fit starts from the full class model (``GPDM.fit(init=...)``) and
runs ``rounds`` optimisation rounds (0: the full model's hyperparameters and
latent layout, with the back-constraint weights and the reconstruction refitted
without the held-out poses). Starting there keeps each held-out space aligned
with the full one, which is the space the daemon projects into: descriptors of
two different fits are comparable only when their latent layouts agree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from motiond.errors import ConfigError
from motiond.trainer.labelled import LabelledFile

__all__ = ["CROSSFIT_INITS", "HeldOut", "crossfit_plan"]

#: Where a held-out fit starts (the ``crossfit_init`` setting): the full class
#: model, or the usual initialisation of a class fit.
CROSSFIT_INITS = ("full", "scratch")


@dataclass(frozen=True)
class HeldOut:
    """One held-out fit of a class space.

    Attributes
    ----------
    space : str
        The class whose model is fitted again.
    fold : int
        Index of the fold within the space.
    held : tuple of Path
        Trials of the class left out of this fit.
    describes : tuple of Path
        Training trials (of any class) whose descriptors in ``space`` come from
        this fit: the held subjects' trials (or the held trials themselves).
    """

    space: str
    fold: int
    held: tuple[Path, ...]
    describes: tuple[Path, ...]


def crossfit_plan(
    by_space: Mapping[str, Sequence[LabelledFile]],
    items: Sequence[LabelledFile],
    n_folds: int,
) -> list[HeldOut]:
    """The held-out fits of every class space.

    Parameters
    ----------
    by_space : mapping of C class labels to their training files
    items : sequence of LabelledFile
        Every training file (a subject's trials of other classes are
        described by the fit that holds that subject out).
    n_folds : int
        Most folds per class (>= 2); a class with fewer units (subjects, or
        trials for a single-subject class) gets one fold per unit. Units are
        dealt to folds in sorted order, round robin.

    Returns
    -------
    list of HeldOut
        Class by class, fold by fold. A trial is described by at most one fit
        per space.
    """
    if isinstance(n_folds, bool) or not isinstance(n_folds, int) or n_folds < 2:
        raise ConfigError(f"crossfit folds must be an integer >= 2, got {n_folds!r}")
    plan: list[HeldOut] = []
    for space, its in by_space.items():
        groups = sorted({it.group for it in its})
        if len(groups) >= 2:
            k = min(n_folds, len(groups))
            for j in range(k):
                chosen = set(groups[j::k])
                # dict.fromkeys: the spans of one file are one trial.
                held = tuple(dict.fromkeys(it.path for it in its if it.group in chosen))
                describes = tuple(dict.fromkeys(it.path for it in items if it.group in chosen))
                plan.append(HeldOut(space, j, held, describes))
        else:
            paths = sorted({it.path for it in its})
            if len(paths) < 2:
                continue
            k = min(n_folds, len(paths))
            for j in range(k):
                held = tuple(paths[j::k])
                plan.append(HeldOut(space, j, held, held))
    return plan
