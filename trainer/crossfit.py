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

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import ConfigError, SpecError
from motiond.trainer.gpdm import GPDM
from motiond.trainer.labelled import LabelledFile
from motiond.types import FloatArray

__all__ = ["CROSSFIT_INITS", "Alignment", "HeldOut", "HeldOutFit", "crossfit_plan", "procrustes"]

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


@dataclass(frozen=True)
class Alignment:
    """A similarity map of latent points, ``x -> scale * x @ rotation.T + shift``.

    Attributes
    ----------
    scale : float
    rotation : (Q, Q) float array
        Orthogonal (a reflection is allowed: a GPDM's latent space is defined
        up to any orthogonal map, and the curve moment invariants do not
        change under one).
    shift : (Q,) float array
    rms : float
        Root mean square distance of the aligned source points from the
        target points they were fitted to, relative to the target's RMS
        spread about its centroid (0: the two layouts agree up to the map).
    """

    scale: float
    rotation: FloatArray
    shift: FloatArray
    rms: float = 0.0

    def apply(self, x: ArrayLike) -> FloatArray:
        """(N, Q) points mapped into the target's frame."""
        out: FloatArray = self.scale * np.asarray(x, dtype=np.float64) @ self.rotation.T
        out += self.shift
        return out

    @classmethod
    def identity(cls, q: int) -> Alignment:
        """The map that changes nothing, in Q dims."""
        return cls(1.0, np.eye(q), np.zeros(q))


def procrustes(source: ArrayLike, target: ArrayLike) -> Alignment:
    """The similarity map that brings ``source`` closest to ``target`` in least squares.

    Orthogonal Procrustes with scale and shift (the SVD of the centred
    cross-covariance).

    Parameters
    ----------
    source, target : (N, Q) float arrays
        The same N poses' latent points in two spaces (N > Q).

    Raises
    ------
    SpecError
        Shapes that do not match, too few points, or a source with no spread.
    """
    a = np.asarray(source, dtype=np.float64)
    b = np.asarray(target, dtype=np.float64)
    if a.ndim != 2 or a.shape != b.shape or a.shape[0] <= a.shape[1]:
        raise SpecError(
            f"procrustes needs two (N, Q) arrays of one shape with N > Q, got {a.shape} "
            f"and {b.shape}"
        )
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    ac, bc = a - ma, b - mb
    spread = float((ac * ac).sum())
    if not spread > 0.0:
        raise SpecError("procrustes: the source points do not spread; nothing to align")
    u, sv, vt = np.linalg.svd(bc.T @ ac)
    rotation = u @ vt
    scale = float(sv.sum()) / spread
    shift = mb - scale * rotation @ ma
    resid = scale * ac @ rotation.T - bc
    denom = float((bc * bc).sum())
    rms = float(np.sqrt((resid * resid).sum() / denom)) if denom > 0 else 0.0
    return Alignment(scale, rotation, shift, rms)


@dataclass(frozen=True)
class HeldOutFit:
    """A held-out class model and the map of its latents into the full model's frame.

    Attributes
    ----------
    model : GPDM
        The class model fitted without the fold's trials.
    alignment : Alignment
        Applied to its projections (identity when the setting is off).
    """

    model: GPDM
    alignment: Alignment

    def project(self, poses: ArrayLike) -> FloatArray:
        """(M, Q) latent points of (M, D) preprocessed poses, in the full model's frame."""
        return self.alignment.apply(self.model.project(poses))
