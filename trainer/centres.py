"""Fewer back-constraint centres: a cheaper projection that stays close to the fitted one.

A back-constrained GPDM projects a pose by ``x* = k(y* - mean, Y) A`` with one
centre per training pose (N of them, 400 per class by default), and the
daemon evaluates that kernel row for every frame of every stream in every
class's space: the projection is most of the daemon's arithmetic. With the
wide pose kernel training uses, the (N, N) kernel matrix has a fast-decaying
spectrum (for the CMU classes 99.999 % of its trace lies in 60-170
eigenvalues), so far fewer centres describe the same map.

:func:`reduce_centres` keeps ``M`` of the N centres and refits their
weights:

1. the centres are chosen by greedy pivoted Cholesky of the (N, N) kernel:
   each step takes the centre the ones already kept explain worst (largest
   residual diagonal), so the kept columns span the kernel's leading
   subspace and stay well conditioned;
2. the new ``(M, Q)`` weights minimise the squared difference between the
   reduced and the full map over a set of poses (least squares). ``motiond
   train`` passes the training frames of *every* class: the daemon projects
   each window into every class's space, so the map must hold up on other
   classes' poses too, not only on the class's own.

The reduced GPDM's :meth:`~motiond.trainer.gpdm.GPDM.project` is the
reduced map; the bundle's graph, prototypes and thresholds are all built
from it, so training and serving still agree exactly. Only the fitted
latents ``X_`` (``latents.npz``) keep the full map's values.

:func:`reduce_reconstruction` does the same to the GP mean
``reconstruct(x*) = mean_ + k(x*, X_) rec_weights_`` that the ``fit``
descriptor block evaluates for every frame in every space (the graph's
``fit`` output): with all N latent centres and D output columns it would
cost about twice the projection, while the latent kernel of a 3-D curve
is spanned by a few dozen of them. Its centres are picked from ``X_`` by
greedy pivoted Cholesky of ``rbf(X_, X_)`` and the ``(M, D)`` weights refit
by least squares to the full GP mean at the (reduced) projections of the
fitting poses, the points the graph evaluates it at.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import ConfigError, NotFittedError
from motiond.trainer.gpdm import GPDM
from motiond.trainer.kernels import pose_kernel, rbf
from motiond.types import FloatArray, IntArray

__all__ = [
    "CentreReduction",
    "pivoted_cholesky_order",
    "reduce_centres",
    "reduce_reconstruction",
]

# Residual kernel diagonal (the kernel's diagonal is 1) below which the centres
# kept already span every other one to rounding: more would add nothing.
_SPANNED = 1e-12


def pivoted_cholesky_order(kernel: ArrayLike, max_pivots: int) -> IntArray:
    """Indices of the columns greedy pivoted Cholesky picks from a PSD matrix.

    Parameters
    ----------
    kernel : (N, N) float array
        Symmetric positive semi-definite (a kernel matrix).
    max_pivots : int
        Most indices returned.

    Returns
    -------
    (M,) int array
        M <= ``max_pivots`` distinct indices, in the order picked; fewer when
        the residual diagonal falls below 1e-12 of the largest diagonal
        entry (the rest is spanned).
    """
    k = np.asarray(kernel, dtype=np.float64)
    n = k.shape[0]
    if k.ndim != 2 or k.shape[1] != n:
        raise ValueError(f"expected a square (N, N) matrix, got shape {k.shape}")
    m = min(int(max_pivots), n)
    diag = k.diagonal().copy()
    floor = _SPANNED * float(diag.max()) if n else 0.0
    factor = np.zeros((n, m))
    picked: list[int] = []
    for j in range(m):
        p = int(np.argmax(diag))
        if diag[p] <= floor:
            break
        picked.append(p)
        column = (k[:, p] - factor[:, :j] @ factor[p, :j]) / np.sqrt(diag[p])
        factor[:, j] = column
        diag -= column**2
        diag[p] = 0.0  # exactly, not to rounding: a kept centre is never picked twice
    return np.array(picked, dtype=np.intp)


@dataclass(frozen=True)
class CentreReduction:
    """What :func:`reduce_centres` did to one GPDM.

    Attributes
    ----------
    centres_before, centres_after : int
        N and M.
    rms_error : float
        Root mean square of (reduced - full) projections over the fitting
        poses, divided by the standard deviation of the full projections (0
        when nothing was removed).
    max_error : float
        The largest absolute difference over those poses, on the same scale.
    """

    centres_before: int
    centres_after: int
    rms_error: float
    max_error: float


def reduce_centres(model: GPDM, poses: ArrayLike, max_centres: int) -> tuple[GPDM, CentreReduction]:
    """A copy of ``model`` whose projection uses at most ``max_centres`` centres.

    Parameters
    ----------
    model : GPDM
        Fitted; left unchanged.
    poses : (P, D) float array
        Poses the reduced map is fitted to reproduce, preprocessed like the
        training poses and not centred (what :meth:`GPDM.project` takes); P >=
        ``max_centres``. Include the GPDM's own training poses.
    max_centres : int
        M >= 1. A GPDM with at most M centres is returned as it is.

    Returns
    -------
    model : GPDM
        A shallow copy with new ``bc_centres_`` (M, D), a subset of the old
        ones, and ``bc_weights_`` (M, Q); or ``model`` itself.
    report : CentreReduction

    Raises
    ------
    ConfigError
        ``max_centres`` < 1, or fewer poses than centres to fit.
    NotFittedError
        An unfitted GPDM.
    """
    if not isinstance(max_centres, int) or isinstance(max_centres, bool) or max_centres < 1:
        raise ConfigError(f"max_centres must be a positive integer, got {max_centres!r}")
    if not hasattr(model, "bc_centres_"):
        raise NotFittedError("reduce_centres needs a fitted GPDM; call fit() first")
    centres = model.bc_centres_
    n = centres.shape[0]
    if n <= max_centres:
        return model, CentreReduction(n, n, 0.0, 0.0)
    y = _fitting_poses(poses, model.mean_.shape[0], max_centres)
    gamma = model.bc_inverse_width_
    keep = pivoted_cholesky_order(pose_kernel(centres, None, gamma), max_centres)
    full = model.project(y)
    design = pose_kernel(y - model.mean_, centres[keep], gamma)
    weights, report = _refit(design, full, n, np.ones(full.shape[1]))
    reduced = copy.copy(model)
    reduced.bc_centres_ = np.ascontiguousarray(centres[keep])
    reduced.bc_weights_ = weights
    return reduced, report


def reduce_reconstruction(
    model: GPDM, poses: ArrayLike, max_centres: int
) -> tuple[GPDM, CentreReduction]:
    """A copy of ``model`` whose GP mean uses at most ``max_centres`` latent centres.

    Parameters
    ----------
    model : GPDM
        Fitted (its projection possibly reduced by :func:`reduce_centres`
        already: the weights are fitted at ``model.project(poses)``); left
        unchanged.
    poses : (P, D) float array
        Poses, not centred, whose projections the reduced GP mean is fitted
        at; P >= ``max_centres``. Include other classes' poses: the daemon
        evaluates every space's fit on every frame.
    max_centres : int
        M >= 1. A GPDM with at most M latent centres is returned as it is.

    Returns
    -------
    model : GPDM
        A shallow copy with new ``rec_centres_`` (M, Q), a subset of ``X_``,
        and ``rec_weights_`` (M, D); or ``model`` itself.
    report : CentreReduction
        Errors of the weighted reconstruction ``w * f(x*)`` over the fitting
        poses, relative to its standard deviation.

    Raises
    ------
    ConfigError
        ``max_centres`` < 1, or fewer poses than centres to fit.
    NotFittedError
        An unfitted GPDM.
    """
    if not isinstance(max_centres, int) or isinstance(max_centres, bool) or max_centres < 1:
        raise ConfigError(f"max_centres must be a positive integer, got {max_centres!r}")
    if not hasattr(model, "rec_centres_"):
        raise NotFittedError("reduce_reconstruction needs a fitted GPDM; call fit() first")
    centres = model.rec_centres_
    n = centres.shape[0]
    if n <= max_centres:
        return model, CentreReduction(n, n, 0.0, 0.0)
    y = _fitting_poses(poses, model.mean_.shape[0], max_centres)
    beta = model.beta_
    keep = pivoted_cholesky_order(rbf(centres, None, beta), max_centres)
    x = model.project(y)
    full = rbf(x, centres, beta) @ model.rec_weights_
    design = rbf(x, centres[keep], beta)
    weights, report = _refit(design, full, n, model.w_)
    reduced = copy.copy(model)
    reduced.rec_centres_ = np.ascontiguousarray(centres[keep])
    reduced.rec_weights_ = weights
    return reduced, report


def _fitting_poses(poses: ArrayLike, width: int, max_centres: int) -> FloatArray:
    """The (P, D) poses a reduction is fitted at, with P >= the centres kept."""
    y = np.asarray(poses, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != width:
        raise ConfigError(
            f"poses must be (P, {width}) like the model's training poses, got shape {y.shape}"
        )
    if y.shape[0] < max_centres:
        raise ConfigError(
            f"{y.shape[0]} poses cannot fit the weights of {max_centres} centres; "
            "pass at least as many poses as centres"
        )
    return y


def _refit(
    design: FloatArray, full: FloatArray, before: int, channel_weights: FloatArray
) -> tuple[FloatArray, CentreReduction]:
    """Least-squares weights of the kept centres, and the report of their errors.

    Parameters
    ----------
    design : (P, M) float array
        The kept centres' kernel at the fitting points.
    full : (P, K) float array
        What the full map gives there.
    before : int
        Centres before the reduction.
    channel_weights : (K,) float array
        Scales of the K output columns in the reported errors (the solution is
        column by column, so they do not change it).

    Returns
    -------
    weights : (M, K) float array
    report : CentreReduction
        rms and largest error relative to the std of the scaled ``full``.
    """
    weights, *_ = np.linalg.lstsq(design, full, rcond=None)
    diff = (design @ weights - full) * channel_weights
    scale = float((full * channel_weights).std()) or 1.0
    report = CentreReduction(
        before,
        int(design.shape[1]),
        float(np.sqrt(np.mean(diff**2))) / scale,
        float(np.abs(diff).max()) / scale,
    )
    return np.ascontiguousarray(weights), report
