"""Kernel matrices and Cholesky helpers shared by the GPDM trainer and its projections.

This is the one place that states the hyperparameter order: every ``beta``
and ``alpha`` in the trainer (initial values, fitted attributes, the flat
parameter vector) follows it. Two kernels over latent points, named as in
Wang, Fleet & Hertzmann (TPAMI 2008):

* the reconstruction kernel, RBF plus noise, with ``beta = (inverse width,
  RBF variance, noise precision)``::

      k_Y(x, x') = beta_2 exp(-beta_1 / 2 |x - x'|^2) + beta_3^-1 delta(x, x')

* the dynamics kernel, "Linear+RBF" plus noise (TPAMI eq. 12), with
  ``alpha = (RBF variance, inverse width, linear variance, noise precision)``::

      k_X(x, x') = alpha_1 exp(-alpha_2 / 2 |x - x'|^2) + alpha_3 x^T x' + alpha_4^-1 delta(x, x')

The functions here return the noise-free part (cross-covariances); the noise
term only ever enters the diagonal of a training matrix.

One kernel over poses, the *pose kernel* ``exp(-gamma / 2 |y - y'|^2)``
(:func:`pose_kernel`, an RBF of unit variance), makes the projection of new
poses ``x* = k(y*, centres) A``: the back-constraint of a back-constrained
GPDM, or the kernel regression onto a free GPDM's latents
(:func:`kernel_regression_weights`); its inverse width ``gamma`` is the
median heuristic by default (:func:`median_inverse_width`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from motiond.errors import KernelMatrixError, SpecError
from motiond.types import FloatArray

__all__ = [
    "KernelMatrixError",
    "cholesky_jittered",
    "cholesky_upper",
    "kernel_regression_weights",
    "linear_rbf",
    "median_inverse_width",
    "pose_kernel",
    "rbf",
    "ridge_solve",
    "sq_dists",
]

#: Jitter tries of :func:`cholesky_upper`: the first adds ``1e-6 * mean(diag)``,
#: each further try ten times more.
JITTER_TRIES = 8
JITTER_START = 1e-6

_potrf = lapack.dpotrf
_potrs = lapack.dpotrs


def sq_dists(a: FloatArray, b: FloatArray | None = None) -> FloatArray:
    """Squared Euclidean distances.

    Parameters
    ----------
    a : (N, Q) float array
    b : (M, Q) float array, optional
        Defaults to ``a``; then the diagonal is exactly zero.

    Returns
    -------
    (N, M) float array
        ``|a_i - b_j|^2``, clipped at zero against rounding.
    """
    same = b is None
    bb = a if b is None else b
    na = np.einsum("ij,ij->i", a, a)
    nb = na if same else np.einsum("ij,ij->i", bb, bb)
    r = a @ bb.T
    r *= -2.0
    r += na[:, None]
    r += nb[None, :]
    np.maximum(r, 0.0, out=r)
    if same:
        r.flat[:: r.shape[0] + 1] = 0.0
    return r


def rbf(a: FloatArray, b: FloatArray | None, beta: FloatArray) -> FloatArray:
    """Noise-free reconstruction kernel ``beta_2 exp(-beta_1/2 |a_i - b_j|^2)``.

    Parameters
    ----------
    a : (N, Q) float array
    b : (M, Q) float array or None (None: ``a``)
    beta : (3,) float array
        (inverse width, RBF variance, noise precision); the noise precision is
        not used here.

    Returns
    -------
    (N, M) float array
    """
    k = sq_dists(a, b)
    k *= -0.5 * float(beta[0])
    np.exp(k, out=k)
    k *= float(beta[1])
    return k


def linear_rbf(a: FloatArray, b: FloatArray | None, alpha: FloatArray) -> FloatArray:
    """Noise-free dynamics kernel ``alpha_1 exp(-alpha_2/2 |a-b|^2) + alpha_3 a^T b``.

    Parameters
    ----------
    a : (N, Qin) float array
    b : (M, Qin) float array or None (None: ``a``)
    alpha : (4,) float array
        (RBF variance, inverse width, linear variance, noise precision); the
        noise precision is not used here.

    Returns
    -------
    (N, M) float array
    """
    bb = a if b is None else b
    k = sq_dists(a, b)
    k *= -0.5 * float(alpha[1])
    np.exp(k, out=k)
    k *= float(alpha[0])
    k += float(alpha[2]) * (a @ bb.T)
    return k


def cholesky_jittered(k: FloatArray, *, lower: bool = False) -> tuple[FloatArray, float]:
    """Cholesky factor of a kernel matrix, with jitter on the diagonal only if needed.

    Parameters
    ----------
    k : (N, N) float array
        Symmetric; only one triangle is read. Not modified.
    lower : bool
        Return the lower factor ``l`` (``l @ l.T``) instead of the upper ``u``
        (``u.T @ u``).

    Returns
    -------
    factor : (N, N) float array
        Triangular; the other triangle is zero.
    jitter : float
        What was added to the diagonal: 0.0 when ``k`` factored as it was,
        else ``1e-6 * mean(diag(k))`` times a power of ten.

    Raises
    ------
    KernelMatrixError
        If the matrix has non-finite entries or does not factor even with
        the largest jitter tried.
    """
    flag = int(lower)
    factor, info = _potrf(k, lower=flag, clean=1, overwrite_a=0)
    if info == 0 and np.all(np.isfinite(factor.diagonal())):
        return factor, 0.0
    if not np.all(np.isfinite(k)):
        raise KernelMatrixError("kernel matrix has non-finite entries; the latent points diverged")
    n = k.shape[0]
    scale = float(np.mean(np.abs(np.diag(k)))) or 1.0
    jitter = JITTER_START * scale
    for _ in range(JITTER_TRIES):
        kj = k.copy()
        kj.flat[:: n + 1] += jitter
        factor, info = _potrf(kj, lower=flag, clean=1, overwrite_a=1)
        if info == 0:
            return factor, jitter
        jitter *= 10.0
    raise KernelMatrixError(
        f"a {n}x{n} kernel matrix is not positive definite even with jitter "
        f"{jitter / 10.0:.3g} on its diagonal"
    )


def cholesky_upper(k: FloatArray) -> tuple[FloatArray, float]:
    """Upper Cholesky factor ``u`` (``u.T @ u = k + jitter I``) and the jitter used."""
    return cholesky_jittered(k, lower=False)


def ridge_solve(k: FloatArray, rhs: FloatArray, ridge: float) -> FloatArray:
    """``(k + ridge I)^-1 rhs`` by Cholesky (more jitter only if ``k + ridge I`` does not factor).

    Parameters
    ----------
    k : (M, M) float array
        Symmetric kernel matrix (not modified).
    rhs : (M, Q) float array
    ridge : float
        Added to the diagonal.

    Returns
    -------
    (M, Q) float array
    """
    kk = k.copy()
    kk.flat[:: k.shape[0] + 1] += ridge
    u, _ = cholesky_upper(kk)
    out, info = _potrs(u, rhs, lower=0)
    if info != 0:  # pragma: no cover
        raise KernelMatrixError(f"LAPACK dpotrs failed (info={info})")
    return np.ascontiguousarray(out)


# --------------------------------------------------------------------------- poses


def median_inverse_width(poses: ArrayLike) -> float:
    """Inverse width ``1 / median |y_i - y_j|^2`` (i < j) of a pose kernel: the median heuristic.

    Parameters
    ----------
    poses : (N, D) float array

    Returns
    -------
    float
        1.0 if all poses coincide.
    """
    y = np.asarray(poses, dtype=np.float64)
    r = sq_dists(y)[np.triu_indices(y.shape[0], 1)]
    r = r[r > 0]
    return 1.0 / float(np.median(r)) if r.size else 1.0


def pose_kernel(a: ArrayLike, b: ArrayLike | None, inverse_width: float) -> FloatArray:
    """Back-constraint kernel ``exp(-inverse_width / 2 |a_i - b_j|^2)`` between poses.

    Parameters
    ----------
    a : (M, D) float array
    b : (N, D) float array or None (None: ``a``)
    inverse_width : float

    Returns
    -------
    (M, N) float array
    """
    aa = np.asarray(a, dtype=np.float64)
    bb = None if b is None else np.asarray(b, dtype=np.float64)
    k: FloatArray = rbf(aa, bb, np.array([inverse_width, 1.0, 1.0]))
    return k


def kernel_regression_weights(
    centres: ArrayLike, latents: ArrayLike, inverse_width: float, ridge: float
) -> FloatArray:
    """Weights A of the kernel regression ``x* = k(y*, centres) A`` onto given latents.

    ``A = (K + ridge I)^-1 X`` with ``K`` the pose kernel (:func:`pose_kernel`)
    between the centres: the projection of a freely fitted GPDM. The pose
    kernel has a unit diagonal, so ``ridge`` is relative to it; as ridge -> 0
    the map interpolates (``K A -> X``) as far as K's conditioning allows.

    Parameters
    ----------
    centres : (M, D) float array
        Centred training poses.
    latents : (M, Q) float array
        Their latent points.
    inverse_width : float
        Of the pose kernel.
    ridge : float
        Non-negative; added to K's diagonal (more jitter only if K + ridge I
        does not factor).

    Returns
    -------
    (M, Q) float array
    """
    c = np.asarray(centres, dtype=np.float64)
    x = np.asarray(latents, dtype=np.float64)
    if c.ndim != 2 or x.ndim != 2 or x.shape[0] != c.shape[0]:
        raise SpecError(
            f"need centres (M, D) and latents (M, Q) with the same M, got {c.shape} and {x.shape}"
        )
    if not ridge >= 0:
        raise SpecError(f"ridge must be non-negative, got {ridge}")
    return ridge_solve(pose_kernel(c, None, inverse_width), x, ridge)
