"""Gradient-based minimisers for the GPDM fit: scaled conjugate gradients and L-BFGS-B.

Both minimise any ``fun(x) -> (value, gradient)`` over a flat parameter
vector and know nothing of the GPDM; :class:`~motiond.trainer.gpdm.GPDM`
runs one of them for ``iters_per_round`` iterations per round. :func:`scg`
is Moller's (1993) method as the reference GPDM code runs it (netlab's
``scg``); :func:`lbfgsb` wraps scipy's L-BFGS-B with box bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from motiond.errors import KernelMatrixError
from motiond.types import FloatArray

__all__ = ["ScgResult", "lbfgsb", "scg"]


@dataclass(frozen=True)
class ScgResult:
    """Outcome of :func:`scg` or :func:`lbfgsb`.

    Attributes
    ----------
    x : (P,) float array
        Final point (the last accepted one).
    fun : float
        Objective there.
    n_iter : int
        Iterations run.
    n_fev : int
        Calls of the objective (each returns value and gradient).
    converged : bool
        The step and the decrease both fell below the tolerances, or the
        gradient vanished.
    d, beta, n_success
        SCG's search direction, Levenberg-Marquardt scale and successes since
        the last restart: what ``scg(..., warm=result)`` carries on from.
    """

    x: FloatArray
    fun: float
    n_iter: int
    n_fev: int
    converged: bool
    d: FloatArray | None = None
    beta: float = 1.0
    n_success: int = 0


def scg(
    fun: Callable[[FloatArray], tuple[float, FloatArray]],
    x0: ArrayLike,
    n_iter: int,
    tol_x: float = 1e-4,
    tol_f: float = 1e-4,
    warm: ScgResult | None = None,
) -> ScgResult:
    """Scaled conjugate gradients (Moller 1993), minimising ``fun``.

    Steps as netlab's ``scg``, which the reference GPDM code uses: a
    finite-difference curvature along the search direction (relative step
    ``1e-4``), a Levenberg-Marquardt scale that starts at 1 and is raised 4x
    after a poor step and halved after a good one, Polak-Ribiere directions
    restarted at the negative gradient after P successful steps, and only
    steps that do not increase ``fun`` accepted.

    Parameters
    ----------
    fun : callable
        ``x (P,) -> (value, gradient (P,))``. May return a non-finite value
        (treated as a failed step).
    x0 : (P,) float array
    n_iter : int
        Iterations (each costs two calls of ``fun``).
    tol_x, tol_f : float
        Stop when an accepted step moves no coordinate by ``tol_x`` or more
        and changes ``fun`` by less than ``tol_f``; 0 disables.
    warm : ScgResult, optional
        A previous run to continue: its direction, scale and success count
        (when the direction has P entries) replace the steepest-descent start.

    Returns
    -------
    ScgResult
    """
    sigma0 = 1e-4
    beta_min, beta_max = 1e-15, 1e100
    x = np.array(x0, dtype=np.float64)
    f_old, g_new = fun(x)
    n_fev = 1
    if not math.isfinite(f_old):
        raise KernelMatrixError("the objective is not finite at the starting point")
    n_params = x.size
    d = -g_new
    g_old = g_new
    success, n_success, beta = True, 0, 1.0
    if warm is not None and warm.d is not None and warm.d.shape == d.shape:
        d, beta, n_success = warm.d.copy(), warm.beta, warm.n_success
    mu = kap = theta = 0.0
    converged = False
    j = 0
    while j < n_iter:
        if success:
            mu = float(d @ g_new)
            if mu >= 0.0:
                d = -g_new
                mu = float(d @ g_new)
            kap = float(d @ d)
            if kap < np.finfo(float).eps:
                converged = True
                break
            sigma = sigma0 / math.sqrt(kap)
            _, g_plus = fun(x + sigma * d)
            n_fev += 1
            theta = float(d @ (g_plus - g_new)) / sigma
        delta = theta + beta * kap
        if delta <= 0.0:
            delta = beta * kap
            beta = beta - theta / kap
        step = -mu / delta
        x_new = x + step * d
        f_new, g_xnew = fun(x_new)
        n_fev += 1
        ratio = 2.0 * (f_new - f_old) / (step * mu) if math.isfinite(f_new) else -math.inf
        j += 1
        success = ratio >= 0.0
        if success:
            n_success += 1
            x = x_new
            small_step = float(np.max(np.abs(step * d))) < tol_x
            if small_step and abs(f_new - f_old) < tol_f:
                f_old = f_new
                converged = True
                break
            f_old = f_new
            g_old, g_new = g_new, g_xnew
            if float(g_new @ g_new) == 0.0:
                converged = True
                break
        if ratio < 0.25:
            beta = min(4.0 * beta, beta_max)
        if ratio > 0.75:
            beta = max(0.5 * beta, beta_min)
        if n_success == n_params:
            d = -g_new
            n_success = 0
        elif success:
            gamma = float((g_old - g_new) @ g_new) / mu
            d = gamma * d - g_new
    return ScgResult(
        x=x,
        fun=float(f_old),
        n_iter=j,
        n_fev=n_fev,
        converged=converged,
        d=d,
        beta=beta,
        n_success=n_success,
    )


def lbfgsb(
    fun: Callable[[FloatArray], tuple[float, FloatArray]],
    x0: FloatArray,
    n_iter: int,
    *,
    bounds: Sequence[tuple[float | None, float | None]],
    tol_f: float,
) -> ScgResult:
    """scipy's L-BFGS-B, minimising ``fun`` within box bounds.

    Parameters
    ----------
    fun : callable
        ``x (P,) -> (value, gradient (P,))``.
    x0 : (P,) float array
    n_iter : int
        Iterations at most.
    bounds : sequence of P (low, high) pairs
        None for no bound on that side.
    tol_f : float
        0 disables the relative-decrease stop; any other value sets scipy's
        ``ftol`` to 1e-12.

    Returns
    -------
    ScgResult
        Without the SCG state (``d`` is None).
    """
    from scipy.optimize import minimize

    res = minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=list(bounds),
        options={"maxiter": n_iter, "ftol": 0.0 if tol_f == 0 else 1e-12, "gtol": 1e-9},
    )
    return ScgResult(
        x=np.asarray(res.x, dtype=np.float64),
        fun=float(res.fun),
        n_iter=int(res.nit),
        n_fev=int(res.nfev),
        converged=bool(res.success and res.nit < n_iter),
    )
