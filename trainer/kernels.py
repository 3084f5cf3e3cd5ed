"""Kernel matrices and Cholesky helpers shared by the GPDM trainer and its projections.

Two kernels, named as in Wang, Fleet & Hertzmann (TPAMI 2008):

* the reconstruction kernel, RBF plus noise, with ``beta = (inverse width,
  RBF variance, noise precision)``::

      k_Y(x, x') = beta_2 exp(-beta_1 / 2 |x - x'|^2) + beta_3^-1 delta(x, x')

* the dynamics kernel, "Linear+RBF" plus noise (TPAMI eq. 12), with
  ``alpha = (RBF variance, inverse width, linear variance, noise precision)``::

      k_X(x, x') = alpha_1 exp(-alpha_2 / 2 |x - x'|^2) + alpha_3 x^T x' + alpha_4^-1 delta(x, x')

The functions here return the noise-free part (cross-covariances); the noise
term only ever enters the diagonal of a training matrix.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from motiond.errors import KernelMatrixError

FloatArray = NDArray[np.float64]

__all__ = [
    "KernelMatrixError",
    "cholesky_jittered",
    "cholesky_upper",
    "linear_rbf",
    "rbf",
    "sq_dists",
]

#: Jitter tries of :func:`cholesky_upper`: the first adds ``1e-6 * mean(diag)``,
#: each further try ten times more.
JITTER_TRIES = 8
JITTER_START = 1e-6

_potrf = lapack.dpotrf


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
