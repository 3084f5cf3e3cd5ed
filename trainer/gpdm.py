"""Gaussian Process Dynamical Model (Wang, Fleet & Hertzmann, NIPS 2006 / TPAMI 2008).

The GPDM maps poses ``Y`` (N frames, D channels) to latent points ``X``
(N, Q): a GP regression from X to Y (the *reconstruction*) and a GP over the
latent trajectory (the *dynamics*). Training is MAP estimation of X and the
kernel hyperparameters, with per-channel scales ``w`` updated in closed form
between optimisation rounds. This is the model the paper
(``gpdm-curve-moment-invariants``) fits before computing curve invariants.

Objective
---------
:func:`neg_log_posterior` returns ``E = -ln p(Y, X, w, beta, alpha)``
exactly as the reference MATLAB code's ``gpdmlikelihood`` computes it (Wang's
GPDM code with ``M_CONST = 1``, ``W_VARIANCE = kappa^2``, ``BALANCE =
lambda``): the same terms and the same constants (the improper ``1/theta``
priors contribute ``ln theta`` with no constant), so values are directly
comparable with the reference's ``-log Posterior``::

    E = E_rec + E_dyn + E_prior

    E_rec   = D N / 2 ln(2 pi) + D / 2 ln|K_Y| + 1/2 tr(K_Y^-1 Y W^2 Y^T) - N sum_d ln w_d
              - D ln 2 + D / 2 ln(2 pi kappa^2) + 1 / (2 kappa^2) sum_d w_d^2
    E_dyn   = lambda * [ Q Np / 2 ln(2 pi) + Q / 2 ln|K_X| + 1/2 tr(K_X^-1 X_out X_out^T)
                         + sum_s (Q / 2 ln(2 pi) + 1/2 |x_s|^2)                    (every start s)
                         + sum_s (Q / 2 ln(2 pi) + 1/2 |x_{s+1} - x_s|^2) ]        (order 2 only)
    E_prior = sum_i ln beta_i + sum_i ln alpha_i                     (p(theta) ~ 1/theta)

``K_Y = beta_2 exp(-beta_1/2 |x - x'|^2) + beta_3^-1 I`` over all N latent
points; ``K_X`` is the Linear+RBF kernel of :mod:`motiond.trainer.kernels`
over the Np dynamics inputs, plus ``alpha_4^-1 I``. Dynamics pairs never
cross a sequence boundary:

* order 1: inputs ``x_{t-1}``, outputs ``x_t`` (t = 2..T of each sequence);
* order 2: inputs ``[x_{t-1}, x_{t-2}]``, outputs ``x_t - x_{t-1}`` (t = 3..T).

The order-2 start prior is the reference's: a unit Gaussian on the first
point and on the first *difference* ``x_2 - x_1`` of each sequence (not on
``x_2`` itself). The balanced GPDM (Urtasun et al. 2006) sets
``lambda = D / Q``; like the reference, lambda multiplies the whole dynamics
bracket (its constants and start priors included) but not the alpha prior.

Hyperparameter order and initial values
---------------------------------------
* ``beta = (inverse width, RBF variance, noise precision)`` of ``K_Y``,
  initial ``(1, 1, e)`` as the reference. The RBF variance is held fixed by
  default (its gradient, prior term included, is zero), because ``w`` absorbs
  the output scale.
* ``alpha = (alpha_1, alpha_2, alpha_3, alpha_4)`` in TPAMI eq. 12 order:
  ``alpha_1 exp(-alpha_2/2 |x - x'|^2) + alpha_3 x^T x' + alpha_4^-1 delta``,
  i.e. (RBF variance, inverse width, linear variance, noise precision).
  Initial ``(0.1, 1, 0.9, e)``: the reference code's example, which stores
  (linear, inverse width, RBF variance, noise precision) = (0.9, 1, 0.1, e).
  (TPAMI's Algorithm 1 lists (0.9, 1, 0.1, e) in alpha_1..alpha_4 order,
  which would put 0.9 on the RBF variance; we follow the code, which made
  the measured reference run.)

The optimiser works on ``[X.ravel(), ln beta, ln alpha]`` (on A instead of X under
the back-constraint, the default: see below); hyperparameters
are clipped to ``[1e-6, 1e6]`` (the reference's ``thetaConstrain`` range)
inside the objective, with zero gradient for a clipped component, and the
parameter vector is projected into that box after each round.

Fitting
-------
Each of ``n_rounds`` rounds first sets ``w_d^2 = N / (y_d^T K_Y^-1 y_d +
1/kappa^2)`` (the exact minimiser of E over w for fixed X and beta), then
runs ``iters_per_round`` iterations of scaled conjugate gradients (Moller
1993, as the reference's netlab ``scg``) or L-BFGS-B. Neither step can
increase E, so the per-round objective never increases.

Projection of new poses
-----------------------
The daemon maps every incoming pose y* to ``x* = k(y* - mean, Y_c) A``: one
row of the pose kernel (:func:`pose_kernel`, an RBF on the centred poses)
against the M = N centred training poses ``Y_c``, times an (M, Q) matrix.
Two ways to get A:

* ``GPDM(back_constraint=True)``, **the default** (:data:`DEFAULT_BACK_CONSTRAINT`):
  the kernel back-constrained GPDM (Lawrence & Quinonero-Candela 2006),
  ``X = K_bc A`` optimised over A (:func:`back_constrained_objective`,
  gradient by the chain rule; A starts at ``(K_bc + bc_ridge I)^-1 X_pca``).
  :meth:`GPDM.project` is then the very map that made ``X_``.
* ``GPDM(back_constraint=False)``: the free GPDM of the paper and the
  reference code, projected by kernel regression onto its fitted latents,
  ``A = (K_bc + bc_ridge I)^-1 X`` (:func:`kernel_regression_weights`).

Either can be followed by :meth:`GPDM.refine`: a few Levenberg-Marquardt
steps per frame on the reconstruction cost ``1/2 |W (y* - f(x*))|^2`` (the
GP mean f, the per-channel scales W; the likelihood at fixed variance: with
the predictive variance, the minimum for a poorly explained pose lies far
from the training latents, where the reconstruction is the mean pose).

The pose kernel's inverse width is the median heuristic,
``1 / median |y_i - y_j|^2`` over the centred training poses
(:func:`median_inverse_width`); ``bc_ridge = 1e-3`` (relative to the kernel's
unit diagonal).

Measured (``bench/bench_projection.py``: CMU walk, run, golf, kick and jump,
one subject each, fit on one trial (two for run), 10 held-back trials of the
same class and subject and 5 held-back mid-trial stretches; 40 Hz features,
Q = 3, default settings, 100 rounds; errors of ``reconstruct(project(y))``
over the 45 angle channels; mean over the 10 held-back trials):

===============  =========  ========  =========  ==========
projection       RMSE deg   MSE/var   roughness  jump ratio
===============  =========  ========  =========  ==========
mean pose        11.4       1.30      -          -
nearest pose     4.8        0.32      -          -
bc (default)     5.3        0.45      0.009      5
kr               6.1        0.57      0.059      8
bc + refine      4.3        0.29      0.045      17
kr + refine      4.6        0.32      0.150      17
===============  =========  ========  =========  ==========

(MSE/var: over the training poses' variance; roughness: mean squared second
difference of the projected curve over its variance; jump ratio: largest
latent step over the median step.) bc reconstructs better than kr on 9 of
the 10 held-back trials and 4 of the 5 stretches (jump is the exception; the
stretches' mean MSE/var is 0.69 for both, their median 0.14 vs 0.33),
gives 6x smoother curves, and reproduces the training latents exactly
(``max |project(Y) - X_| / max |X_|`` below 1e-14, against 0.04-0.21 for
kr), which is what keeps the daemon's curves and the trained ones the same.
Cost in numpy with one thread, 166 centres: about 16 us for one frame, 1.4 us
per frame in batches of 40, the same for both (900 centres: 5 us per frame;
refine, 5 steps: about 400 and 40 us).
Sensitivity (MSE/var of held-back trials): bc with 0.25x, 1x, 4x the median
width 0.46, 0.45, 0.63; bc_ridge 1e-6 to 1e-1 (it only sets the start)
0.42-0.45; kr depends on the ridge (1e-6: 0.99, near-interpolation
overfits; 1e-1: 0.48 with 37 % training-latent error). Refinement lowers the
held-back MSE by about a third (RMSE by a sixth) but makes the curves 5x
rougher with 3x larger jumps, and it is iterative, so it is an option, not
part of :meth:`GPDM.project`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import blas, lapack

from motiond.errors import KernelMatrixError, NotFittedError, SpecError
from motiond.trainer.kernels import cholesky_jittered, cholesky_upper, rbf, sq_dists
from motiond.trainer.pca import PCALatent

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

__all__ = [
    "ALPHA_INIT",
    "BETA_INIT",
    "DEFAULT_BACK_CONSTRAINT",
    "GPDM",
    "REFINE_STEPS",
    "GPDMProblem",
    "RoundInfo",
    "ScgResult",
    "back_constrained_objective",
    "dynamics_io",
    "kernel_regression_weights",
    "median_inverse_width",
    "neg_log_posterior",
    "objective_terms",
    "optimal_w",
    "pack_params",
    "pose_kernel",
    "reference_poses",
    "scg",
    "unpack_params",
]

logger = logging.getLogger("motiond.trainer.gpdm")

#: Initial (inverse width, RBF variance, noise precision) of the reconstruction kernel.
BETA_INIT = (1.0, 1.0, math.e)
#: Initial (RBF variance, inverse width, linear variance, noise precision) of the
#: dynamics kernel (TPAMI eq. 12 order; the reference code's example values).
ALPHA_INIT = (0.1, 1.0, 0.9, math.e)
#: Hyperparameters stay in ``[HYPER_MIN, HYPER_MAX]``.
HYPER_MIN = 1e-6
HYPER_MAX = 1e6
LOG_MIN = math.log(HYPER_MIN)
LOG_MAX = math.log(HYPER_MAX)
N_BETA = 3
N_ALPHA = 4
#: Default of ``GPDM(back_constraint=...)``, which decides how new poses are projected.
#: True (the kernel back-constrained GPDM) measured better than kernel regression onto
#: a freely fitted GPDM on held-back CMU trials (MSE/var 0.45 vs 0.57, 6x smoother
#: curves, training latents reproduced exactly); figures in the module docstring.
DEFAULT_BACK_CONSTRAINT = True
#: Levenberg-Marquardt steps of :meth:`GPDM.refine` (most of the gain comes in 3-5).
REFINE_STEPS = 5
#: Initial Marquardt damping of :meth:`GPDM.refine`, relative to the mean curvature;
#: divided by 3 after an accepted step and multiplied by 10 after a rejected one.
_REFINE_DAMPING = 1e-2
_LOG_2PI = math.log(2.0 * math.pi)

_potrf = lapack.dpotrf
_gemm = blas.dgemm
_potrs = lapack.dpotrs
_potri = lapack.dpotri


# --------------------------------------------------------------------------- problem


def _index(a: IntArray) -> IntArray | slice:
    """``a`` as a slice when it is a contiguous increasing range (views beat copies)."""
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


@dataclass(frozen=True, eq=False)
class GPDMProblem:
    """The fixed data of one GPDM objective: centred poses, scales and layout.

    Parameters
    ----------
    y : (N, D) float array
        Centred poses of all sequences, stacked in order.
    lengths : sequence of S int
        Frames per sequence (T_1 + ... + T_S = N); each at least ``order + 1``.
    n_latent : int
        Q, latent dimensions.
    order : {1, 2}
        Markov order of the dynamics.
    w : (D,) float array, optional
        Per-channel scales (default ones).
    balance : float
        lambda, the weight of the dynamics term (1: plain GPDM; D/Q: balanced).
    kappa : float
        Scale of the Gaussian prior on w (the reference's ``W_VARIANCE`` is kappa^2).
    fix_rbf_variance : bool
        Hold beta_2 fixed (zero gradient), as the reference does.
    """

    y: FloatArray
    lengths: tuple[int, ...]
    n_latent: int
    order: int = 2
    w: FloatArray | None = None
    balance: float = 1.0
    kappa: float = 1e3
    fix_rbf_variance: bool = True
    # derived
    starts: IntArray = field(init=False, repr=False)
    yw: FloatArray = field(init=False, repr=False)
    const_rec: float = field(init=False, repr=False)
    const_dyn: float = field(init=False, repr=False)
    n_dyn: int = field(init=False, repr=False)
    _out: Any = field(init=False, repr=False)
    _in1: Any = field(init=False, repr=False)
    _in2: Any = field(init=False, repr=False)
    _s0: Any = field(init=False, repr=False)
    _s1: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        y = np.ascontiguousarray(self.y, dtype=np.float64)
        if y.ndim != 2:
            raise SpecError(f"poses must be a (N, D) array, got shape {y.shape}")
        n, d = y.shape
        lengths = tuple(int(t) for t in self.lengths)
        if self.order not in (1, 2):
            raise SpecError(f"dynamics order must be 1 or 2, got {self.order}")
        if sum(lengths) != n:
            raise SpecError(f"sequence lengths {lengths} sum to {sum(lengths)}, not N = {n}")
        short = [t for t in lengths if t < self.order + 1]
        if short:
            raise SpecError(
                f"order-{self.order} dynamics need at least {self.order + 1} frames per "
                f"sequence; got lengths {short}"
            )
        if not self.n_latent >= 1:
            raise SpecError(f"n_latent must be at least 1, got {self.n_latent}")
        if not (self.kappa > 0 and self.balance > 0):
            raise SpecError(f"kappa and balance must be positive, got {self.kappa}, {self.balance}")
        w = np.ones(d) if self.w is None else np.asarray(self.w, dtype=np.float64).copy()
        if w.shape != (d,) or not np.all(w > 0):
            raise SpecError(f"w must be {d} positive scales, got shape {w.shape}")
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.intp)
        outs = np.concatenate(
            [s + np.arange(self.order, t) for s, t in zip(starts, lengths, strict=True)]
        )
        outs = outs.astype(np.intp)
        q, lam, k2 = self.n_latent, float(self.balance), float(self.kappa) ** 2
        n_dyn = int(outs.size)
        const_rec = (
            0.5 * d * n * _LOG_2PI
            - n * float(np.log(w).sum())
            - d * math.log(2.0)
            + 0.5 * d * math.log(2.0 * math.pi * k2)
            + 0.5 / k2 * float(w @ w)
        )
        const_dyn = lam * 0.5 * q * _LOG_2PI * (n_dyn + self.order * len(lengths))
        for name, value in [
            ("y", y),
            ("lengths", lengths),
            ("w", w),
            ("starts", starts),
            ("yw", np.asfortranarray(y * w)),
            ("const_rec", const_rec),
            ("const_dyn", const_dyn),
            ("n_dyn", n_dyn),
            ("_out", _index(outs)),
            ("_in1", _index(outs - 1)),
            ("_in2", _index(outs - 2)),
            ("_s0", _index(starts)),
            ("_s1", _index(starts + 1)),
        ]:
            object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        """N, frames of all sequences."""
        return int(self.y.shape[0])

    @property
    def n_channels(self) -> int:
        """D, pose channels."""
        return int(self.y.shape[1])

    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector: N Q + 3 + 4."""
        return self.n_frames * self.n_latent + N_BETA + N_ALPHA

    def with_w(self, w: ArrayLike) -> GPDMProblem:
        """The same problem with other per-channel scales (layout reused, not rebuilt)."""
        wa = np.asarray(w, dtype=np.float64).copy()
        d, n = self.n_channels, self.n_frames
        if wa.shape != (d,) or not np.all(wa > 0):
            raise SpecError(f"w must be {d} positive scales, got shape {wa.shape}")
        new = copy.copy(self)
        k2 = float(self.kappa) ** 2
        const_rec = (
            0.5 * d * n * _LOG_2PI
            - n * float(np.log(wa).sum())
            - d * math.log(2.0)
            + 0.5 * d * math.log(2.0 * math.pi * k2)
            + 0.5 / k2 * float(wa @ wa)
        )
        object.__setattr__(new, "w", wa)
        object.__setattr__(new, "yw", np.asfortranarray(self.y * wa))
        object.__setattr__(new, "const_rec", const_rec)
        return new


def pack_params(x: ArrayLike, beta: ArrayLike, alpha: ArrayLike) -> FloatArray:
    """Flat parameter vector ``[X.ravel(), ln beta, ln alpha]``.

    Parameters
    ----------
    x : (N, Q) float array
    beta : (3,) float array, (inverse width, RBF variance, noise precision)
    alpha : (4,) float array, (RBF variance, inverse width, linear variance, noise precision)

    Returns
    -------
    (N Q + 7,) float array
    """
    xa = np.asarray(x, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    if b.shape != (N_BETA,) or a.shape != (N_ALPHA,) or np.any(b <= 0) or np.any(a <= 0):
        raise SpecError(f"beta needs 3 and alpha 4 positive values, got {b} and {a}")
    return np.concatenate([xa.ravel(), np.log(b), np.log(a)])


def unpack_params(
    params: ArrayLike, n_frames: int, n_latent: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Inverse of :func:`pack_params`: ``(X (N, Q), beta (3,), alpha (4,))``.

    The hyperparameters are returned clipped to ``[1e-6, 1e6]``, as the
    objective uses them.
    """
    p = np.asarray(params, dtype=np.float64)
    nq = n_frames * n_latent
    if p.shape != (nq + N_BETA + N_ALPHA,):
        raise SpecError(f"expected {nq + 7} parameters for N={n_frames}, Q={n_latent}")
    logs = np.clip(p[nq:], LOG_MIN, LOG_MAX)
    return p[:nq].reshape(n_frames, n_latent).copy(), np.exp(logs[:N_BETA]), np.exp(logs[N_BETA:])


def dynamics_io(
    x: ArrayLike, lengths: Sequence[int], order: int = 2
) -> tuple[FloatArray, FloatArray]:
    """Inputs and outputs of the latent dynamics, never across a sequence boundary.

    Parameters
    ----------
    x : (N, Q) float array
        Latent points of all sequences, stacked.
    lengths : sequence of int
        Frames per sequence.
    order : {1, 2}
        1: inputs ``x_{t-1}``, outputs ``x_t``; 2: inputs ``[x_{t-1}, x_{t-2}]``,
        outputs ``x_t - x_{t-1}``.

    Returns
    -------
    x_in : (Np, order Q) float array
    x_out : (Np, Q) float array
        ``Np = N - order * S`` rows, sequence by sequence.
    """
    xa = np.asarray(x, dtype=np.float64)
    prob = GPDMProblem(
        y=np.zeros((xa.shape[0], 1)), lengths=tuple(lengths), n_latent=xa.shape[1], order=order
    )
    return _dyn_io(xa, prob)


def _dyn_io(x: FloatArray, prob: GPDMProblem) -> tuple[FloatArray, FloatArray]:
    if prob.order == 1:
        return x[prob._in1], x[prob._out]
    x1 = x[prob._in1]
    return np.hstack([x1, x[prob._in2]]), x[prob._out] - x1


# --------------------------------------------------------------------------- objective


def _factor_inverse(base: FloatArray, noise: float) -> tuple[float, FloatArray, float]:
    """Cholesky of ``base + noise I`` (jittered if needed): log-determinant and full inverse.

    Parameters
    ----------
    base : (M, M) float array
        Symmetric noise-free kernel matrix (not modified).
    noise : float
        Added to the diagonal.

    Returns
    -------
    logdet : float
        ``ln|base + (noise + jitter) I|``.
    inverse : (M, M) float array
        Its inverse, symmetric (from the Cholesky factor, LAPACK ``dpotri``).
    jitter : float
        Extra diagonal added so that the matrix factored (0.0 normally).

    Raises
    ------
    KernelMatrixError
        If the matrix has non-finite entries or stays indefinite under jitter.
    """
    m = base.shape[0]
    k = base.copy()
    k.flat[:: m + 1] += noise
    low, jitter = cholesky_jittered(k, lower=True)
    logdet = 2.0 * float(np.log(low.diagonal()).sum())
    if not math.isfinite(logdet):  # NaN entries can slip through dpotrf
        raise KernelMatrixError("kernel matrix has non-finite entries; the latent points diverged")
    inv, info = _potri(low, lower=1, overwrite_c=1)
    if info != 0:  # pragma: no cover - the factor came from a successful dpotrf
        raise KernelMatrixError(f"LAPACK dpotri failed (info={info})")
    full: FloatArray = inv + inv.T  # the other triangle of inv is zero (clean=1)
    full.flat[:: m + 1] *= 0.5
    return logdet, full, jitter


def _clip_log(v: float) -> float:
    return LOG_MIN if v < LOG_MIN else LOG_MAX if v > LOG_MAX else v


def _rbf_exponent(
    x: FloatArray, sq_norms: FloatArray, gamma: float, log_scale: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The exponent ``e_ij = log_scale - gamma/2 |x_i - x_j|^2`` of an RBF kernel, by one gemm.

    ``e_ij = [gamma x_i, -h_i, 1] . [x_j, 1, -h_j]`` with ``h = gamma/2 |x|^2 -
    log_scale/2``; the diagonal is set to ``log_scale`` exactly.

    Parameters
    ----------
    x : (M, Q) float array
    sq_norms : (M,) float array
        ``|x_i|^2`` (callers often have it already).

    Returns
    -------
    e : (M, M) float array
    h : (M,) float array
    left : (M, Q + 2) float array
        ``[gamma x, -h, 1]``; the gradient reuses it (``G @ left`` gives
        ``gamma G x`` and the row sums of G in one product).
    """
    m, q = x.shape
    h = sq_norms * (0.5 * gamma)
    h -= 0.5 * log_scale
    left = np.empty((m, q + 2))
    left[:, :q] = x
    left[:, :q] *= gamma
    left[:, q] = -h
    left[:, q + 1] = 1.0
    right = np.empty((q + 2, m))
    right[:q] = x.T
    right[q] = 1.0
    right[q + 1] = -h
    e: FloatArray = left @ right
    e.flat[:: m + 1] = log_scale
    return e, h, left


def _evaluate(
    params: FloatArray, prob: GPDMProblem, want_grad: bool, detail: dict[str, float] | None = None
) -> tuple[float, FloatArray | None]:
    """Objective (and gradient) of the module docstring; see :func:`neg_log_posterior`.

    Written for speed on N ~ 100: every N x N pass counts, BLAS gemm is cheap,
    small LAPACK calls are not. The RBF exponent ``-gamma/2 |x_i - x_j|^2``
    is built from one Gram matrix, and it doubles as the width derivative.
    """
    n, q, d = prob.n_frames, prob.n_latent, prob.n_channels
    nq = n * q
    x = params[:nq].reshape(n, q)
    raw = params[nq:].tolist()
    logs = [_clip_log(v) for v in raw]
    gam, _, prec, _, a2, a3, a4 = (math.exp(v) for v in logs)
    lam = float(prob.balance)

    # Reconstruction: K_Y = exp(e) + I / prec with e_ij = ln sig - gam/2 |x_i - x_j|^2.
    ls = logs[1]
    kr, h, left = _rbf_exponent(x, np.einsum("ij,ij->i", x, x), gam, ls)
    np.exp(kr, out=kr)
    logdet_y, kinv, jit_y = _factor_inverse(kr, 1.0 / prec)
    # BLAS directly on Fortran-ordered operands (kinv is symmetric: either view will
    # do); numpy's matmul picks slower kernels for these shapes.
    a = _gemm(1.0, kinv if kinv.flags.f_contiguous else kinv.T, prob.yw)  # (N, D), F order
    fit_y = float(np.vdot(a.T, prob.yw.T))
    e_rec = 0.5 * d * logdet_y + 0.5 * fit_y + prob.const_rec

    # Dynamics: K_X = exp(ed) + a3 P + I / a4, P = X_in X_in^T, ed = ln a1 - a2/2 |.|^2.
    if prob.order == 1:
        xin = x[prob._in1]
        xout = x[prob._out]
    else:
        x1 = x[prob._in1]
        xin = np.concatenate((x1, x[prob._in2]), axis=1)
        xout = x[prob._out] - x1
    qin = xin.shape[1]
    la1 = logs[3]
    pm = xin @ xin.T.copy()  # the linear kernel's Gram matrix; its diagonal is |x|^2
    kdr, hd, left_d = _rbf_exponent(xin, pm.diagonal(), a2, la1)
    np.exp(kdr, out=kdr)
    base = pm
    base *= a3
    base += kdr
    logdet_x, kdinv, jit_x = _factor_inverse(base, 1.0 / a4)
    b = kdinv @ xout
    fit_x = float(np.vdot(b, xout))
    x0 = x[prob._s0]
    e_start = 0.5 * float(np.vdot(x0, x0))
    if prob.order == 2:
        dx0 = x[prob._s1] - x0
        e_start += 0.5 * float(np.vdot(dx0, dx0))
    e_dyn = lam * (0.5 * q * logdet_x + 0.5 * fit_x + e_start) + prob.const_dyn

    e_prior = math.fsum(logs)
    value = e_rec + e_dyn + e_prior
    if detail is not None:
        detail.update(
            reconstruction=e_rec, dynamics=e_dyn, prior=e_prior, jitter_y=jit_y, jitter_x=jit_x
        )
    if not want_grad:
        return value, None

    grad = np.empty(prob.n_params)
    gx = grad[:nq].reshape(n, q)

    # dE_rec/dK_Y = c (K^-1 - A A^T / D), c = D/2, A = K^-1 Y W. The factor c is
    # applied to the small results, not to the N x N matrices (one pass less).
    c = 0.5 * d
    tr_kinv = float(kinv.trace())
    a_sq = float(np.vdot(a.T, a.T))
    m = kinv
    aat = _gemm(1.0 / d, a, a, trans_b=1)  # symmetric, F order
    m -= aat if m.flags.f_contiguous else aat.T
    m *= kr  # M / c = (dE/dK o K_rbf) / c
    # M @ [gam x, -h, 1] gives gam M x and the row sums of M in one gemm.
    ml = m @ left
    msum = ml[:, q + 1]
    np.subtract(ml[:, :q], msum[:, None] * left[:, :q], out=gx)
    gx *= 2.0 * c
    msum_all = c * float(msum.sum())
    # dK_rbf/d ln gam = K_rbf o (e - ln sig), and sum(M o e) = sum_i x_i . (gam M x)_i
    # - 2 h . rowsum(M) by the form of e, so e need not be kept.
    m_e = float(np.vdot(x, ml[:, :q])) - 2.0 * float(h @ msum)
    g_gam = c * m_e - ls * msum_all + 1.0
    g_sig = 0.0 if prob.fix_rbf_variance else msum_all + 1.0
    g_prec = -(c * tr_kinv - 0.5 * a_sq) / prec + 1.0

    # dE_dyn/dK_X = cd (K_X^-1 - B B^T / Q), cd = lam Q / 2, B = K_X^-1 X_out.
    cd = 0.5 * q * lam
    tr_kdinv = float(kdinv.trace())
    b_sq = float(np.vdot(b, b))
    gd = kdinv
    gd -= b @ (b * (1.0 / q)).T.copy()
    gxin = gd @ xin
    g_a3 = a3 * cd * float(np.vdot(gxin, xin)) + 1.0
    g_a4 = -(cd * tr_kdinv - 0.5 * lam * b_sq) / a4 + 1.0
    gxin *= 2.0 * a3 * cd
    md = gd
    md *= kdr
    mdl = md @ left_d
    mdsum = mdl[:, qin + 1]
    gxin += (mdl[:, :qin] - mdsum[:, None] * left_d[:, :qin]) * (2.0 * cd)
    mdsum_all = cd * float(mdsum.sum())
    g_a1 = mdsum_all + 1.0
    md_e = float(np.vdot(xin, mdl[:, :qin])) - 2.0 * float(hd @ mdsum)
    g_a2 = cd * md_e - la1 * mdsum_all + 1.0
    gxout = b * lam
    if prob.order == 1:
        gx[prob._in1] += gxin
        gx[prob._out] += gxout
    else:
        gx[prob._in1] += gxin[:, :q] - gxout
        gx[prob._in2] += gxin[:, q:]
        gx[prob._out] += gxout
    gx[prob._s0] += lam * x0
    if prob.order == 2:
        gx[prob._s1] += lam * dx0
        gx[prob._s0] -= lam * dx0

    ghyp = [g_gam, g_sig, g_prec, g_a1, g_a2, g_a3, g_a4]
    for i, v in enumerate(raw):
        if v < LOG_MIN or v > LOG_MAX:
            ghyp[i] = 0.0
    grad[nq:] = ghyp
    return value, grad


def neg_log_posterior(params: ArrayLike, problem: GPDMProblem) -> tuple[float, FloatArray]:
    """Negative log posterior of a GPDM and its gradient.

    Parameters
    ----------
    params : (N Q + 7,) float array
        ``[X.ravel(), ln beta (3), ln alpha (4)]`` (see :func:`pack_params`);
        ``X`` is (N, Q) in row-major order.
    problem : GPDMProblem
        Centred poses, per-channel scales w, sequence lengths and options.

    Returns
    -------
    value : float
        The objective E of the module docstring (reference constants included).
    grad : (N Q + 7,) float array
        dE/dparams, analytic. Zero for the RBF variance when
        ``problem.fix_rbf_variance``, and for any log-hyperparameter outside
        ``[ln 1e-6, ln 1e6]`` (where E uses the clipped value).

    Raises
    ------
    KernelMatrixError
        If a kernel matrix does not factor even with jitter (non-finite X).
    """
    p = np.ascontiguousarray(params, dtype=np.float64)
    if p.shape != (problem.n_params,):
        raise SpecError(f"expected {problem.n_params} parameters, got shape {p.shape}")
    value, grad = _evaluate(p, problem, True)
    assert grad is not None
    return value, grad


def objective_terms(params: ArrayLike, problem: GPDMProblem) -> dict[str, float]:
    """The objective split into its parts.

    Returns
    -------
    dict
        ``reconstruction``, ``dynamics`` (lambda-weighted, start priors
        included), ``prior`` (sum of log hyperparameters), ``total``, and the
        jitter added to the diagonals of K_Y and K_X (``jitter_y``, ``jitter_x``).
    """
    p = np.ascontiguousarray(params, dtype=np.float64)
    detail: dict[str, float] = {}
    value, _ = _evaluate(p, problem, False, detail)
    detail["total"] = value
    return detail


def optimal_w(params: ArrayLike, problem: GPDMProblem) -> FloatArray:
    """Closed-form per-channel scales ``w_d = sqrt(N / (y_d^T K_Y^-1 y_d + 1/kappa^2))``.

    The exact minimiser of the objective over w for the X and beta in
    ``params`` (the reference's update at the start of each round).

    Returns
    -------
    (D,) float array
    """
    p = np.asarray(params, dtype=np.float64)
    n = problem.n_frames
    x, beta, _ = unpack_params(p, n, problem.n_latent)
    k = rbf(x, None, beta)
    k.flat[:: n + 1] += 1.0 / beta[2]
    u, _ = cholesky_upper(k)
    a, _ = _potrs(u, problem.y, lower=0)
    quad = np.einsum("nd,nd->d", problem.y, a)
    w: FloatArray = np.sqrt(n / (quad + 1.0 / problem.kappa**2))
    return w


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
    return _ridge_solve(pose_kernel(c, None, inverse_width), x, ridge)


def back_constrained_objective(
    params: ArrayLike, problem: GPDMProblem, k_bc: FloatArray
) -> tuple[float, FloatArray]:
    """Negative log posterior of a back-constrained GPDM and its gradient.

    The latent points are a kernel function of the poses, ``X = K_bc A``
    (Lawrence & Quinonero-Candela 2006), and the optimiser works on A::

        E(A, beta, alpha) = E(X = K_bc A, beta, alpha),   dE/dA = K_bc^T dE/dX.

    Parameters
    ----------
    params : (M Q + 7,) float array
        ``[A.ravel(), ln beta, ln alpha]``, A (M, Q) in row-major order.
    problem : GPDMProblem
    k_bc : (N, M) float array
        Pose kernel between the N training poses and the M centres.

    Returns
    -------
    value : float
        As :func:`neg_log_posterior` at ``X = K_bc A``.
    grad : (M Q + 7,) float array
    """
    p = np.ascontiguousarray(params, dtype=np.float64)
    n, q = problem.n_frames, problem.n_latent
    m = k_bc.shape[1]
    if k_bc.shape[0] != n or p.shape != (m * q + N_BETA + N_ALPHA,):
        raise SpecError(
            f"expected k_bc (N={n}, M) and M Q + 7 parameters, got {k_bc.shape}, {p.shape}"
        )
    full = np.empty(problem.n_params)
    full[: n * q] = (k_bc @ p[: m * q].reshape(m, q)).ravel()
    full[n * q :] = p[m * q :]
    value, grad = _evaluate(full, problem, True)
    assert grad is not None
    out = np.empty_like(p)
    out[: m * q] = (k_bc.T @ grad[: n * q].reshape(n, q)).ravel()
    out[m * q :] = grad[n * q :]
    return value, out


# --------------------------------------------------------------------------- optimisers


@dataclass(frozen=True)
class ScgResult:
    """Outcome of :func:`scg`.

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


def _lbfgsb(
    fun: Callable[[FloatArray], tuple[float, FloatArray]],
    x0: FloatArray,
    n_iter: int,
    n_x: int,
    tol_f: float,
) -> ScgResult:
    from scipy.optimize import minimize

    bounds = [(None, None)] * n_x + [(LOG_MIN, LOG_MAX)] * (x0.size - n_x)
    res = minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": n_iter, "ftol": 0.0 if tol_f == 0 else 1e-12, "gtol": 1e-9},
    )
    return ScgResult(
        x=np.asarray(res.x, dtype=np.float64),
        fun=float(res.fun),
        n_iter=int(res.nit),
        n_fev=int(res.nfev),
        converged=bool(res.success and res.nit < n_iter),
    )


class _Tracker:
    """Wraps the objective for one round: counts calls, keeps the best point seen."""

    def __init__(self, problem: GPDMProblem, k_bc: FloatArray | None = None) -> None:
        self.problem = problem
        self.k_bc = k_bc
        self.w: FloatArray = np.asarray(problem.w, dtype=np.float64)
        self.n_fev = 0
        self.first = math.nan
        self.best: tuple[float, FloatArray] | None = None

    def __call__(self, params: FloatArray) -> tuple[float, FloatArray]:
        self.n_fev += 1
        try:
            if self.k_bc is None:
                value, grad = _evaluate(params, self.problem, True)
            else:
                value, grad = back_constrained_objective(params, self.problem, self.k_bc)
        except KernelMatrixError:
            return math.inf, np.full(params.shape, np.nan)
        assert grad is not None
        if self.n_fev == 1:
            self.first = value
        if math.isfinite(value) and (self.best is None or value < self.best[0]):
            self.best = (value, params.copy())
        return value, grad


# --------------------------------------------------------------------------- model


def _ridge_solve(k: FloatArray, rhs: FloatArray, ridge: float) -> FloatArray:
    """``(k + ridge I)^-1 rhs`` by Cholesky (jittered if needed)."""
    kk = k.copy()
    kk.flat[:: k.shape[0] + 1] += ridge
    u, _ = cholesky_upper(kk)
    out, info = _potrs(u, rhs, lower=0)
    if info != 0:  # pragma: no cover
        raise KernelMatrixError(f"LAPACK dpotrs failed (info={info})")
    return np.ascontiguousarray(out)


@dataclass(frozen=True)
class RoundInfo:
    """What a fit reports after each round (to the callback and the log).

    Attributes
    ----------
    round : int
        1-based round number.
    objective : float
        Negative log posterior at the end of the round.
    seconds : float
        Wall time since the fit started.
    n_iter, n_fev : int
        Optimiser iterations and objective calls so far.
    x : (N, Q) float array
        Latent points at the end of the round (a copy).
    """

    round: int
    objective: float
    seconds: float
    n_iter: int
    n_fev: int
    x: FloatArray


def _as_sequences(sequences: ArrayLike | Sequence[ArrayLike]) -> list[FloatArray]:
    if isinstance(sequences, np.ndarray) and sequences.ndim == 2:
        seqs = [sequences]
    elif isinstance(sequences, np.ndarray):
        raise SpecError(f"a pose array must be (T, D), got shape {sequences.shape}")
    else:
        seqs = list(sequences)  # type: ignore[arg-type]
    if not seqs:
        raise SpecError("fit needs at least one sequence")
    out = []
    for i, s in enumerate(seqs):
        a = np.asarray(s, dtype=np.float64)
        if a.ndim != 2:
            raise SpecError(f"sequence {i} must be a (T, D) array, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SpecError(f"sequence {i} has non-finite values")
        if a.shape[1] != np.asarray(seqs[0]).shape[1]:
            raise SpecError(
                f"sequence {i} has {a.shape[1]} channels, sequence 0 has {np.shape(seqs[0])[1]}"
            )
        out.append(a)
    return out


class GPDM:
    """Gaussian Process Dynamical Model fitted by MAP (scikit-learn style).

    Parameters
    ----------
    n_latent : int
        Q, latent dimensions (the paper: 3).
    dynamics_order : {1, 2}
        1: ``x_t`` from ``x_{t-1}``; 2: ``x_t - x_{t-1}`` from
        ``[x_{t-1}, x_{t-2}]`` (the reference's example).
    balanced : bool
        Balanced GPDM: weight the dynamics term by ``lambda = D / Q``.
    n_rounds : int
        Outer rounds (w update + optimiser run); the paper's "100 iterations".
    iters_per_round : int
        Optimiser iterations per round (the reference: 10 SCG iterations).
    optimizer : {"scg", "lbfgsb"}
        Scaled conjugate gradients (as the reference) or scipy's L-BFGS-B.
    kappa : float
        Scale of the Gaussian prior on w (kappa^2 = 1e6 in the reference).
    fix_rbf_variance : bool
        Hold beta_2 at its initial value (the reference does).
    tol : float
        The reference's stopping test (netlab ``foptions`` 2 and 3): a round
        of SCG ends when an accepted step moves no coordinate by ``tol`` and
        changes E by less than ``tol``; the fit stops when, in addition, X,
        w and the log hyperparameters moved less than ``tol`` and E fell by
        less than ``tol`` over a round that ended early. 0 always runs every
        iteration.
    init : {"pca", "random"}
        "pca": the paper's ``X = Y' u(:, 1:Q) diag(1/sqrt(v(1:Q)))``
        (:class:`~motiond.trainer.pca.PCALatent`; fully deterministic);
        "random": standard normal points drawn with ``seed``.
    beta_init : (3,) floats
        Initial (inverse width, RBF variance, noise precision), default (1, 1, e).
    alpha_init : (4,) floats
        Initial (RBF variance, inverse width, linear variance, noise
        precision), default (0.1, 1, 0.9, e) (see the module docstring).
    seed : int
        Seed of the only random choice (``init="random"``); fits are
        deterministic for a given seed and data.
    log_every : int
        Log a line every this many rounds (and the last); 0: never.
    callback : callable, optional
        Called as ``callback(info: RoundInfo)`` after every round. It may
        raise KeyboardInterrupt to stop the fit (the state is kept).
    warm_start : bool
        SCG only. False (the reference): every round restarts SCG from the
        steepest-descent direction with scale 1, as netlab's ``scg`` called
        once per round does. True: carry the conjugate direction and the
        scale across the w updates, so the rounds form one SCG run; same
        cost per round, much further down the objective in the same number
        of rounds (on CMU 35_01: about -1960 instead of -1423 after 100
        rounds), mostly by shrinking the latent scale while the kernel
        widths follow (the GPDM MAP objective keeps falling that way; the
        reference's 100 restarted rounds stop early on that path).
    back_constraint : bool
        True (the default, :data:`DEFAULT_BACK_CONSTRAINT`): the kernel
        back-constrained GPDM (Lawrence & Quinonero-Candela 2006),
        ``X = K_bc A`` with ``K_bc`` the pose kernel (:func:`pose_kernel`)
        between the centred training poses as centres; A is optimised
        instead of X (initialised so that ``K_bc A`` fits the PCA latents),
        and :meth:`project` maps new poses exactly as the training ones.
        False: the free GPDM of the paper and the reference code (X
        optimised directly), projected by kernel regression onto ``X_``.
        The module docstring has the measured comparison.
    bc_inverse_width : float, optional
        Inverse width of the pose kernel; default the median heuristic
        (:func:`median_inverse_width` of the centred training poses) times
        ``bc_width_scale``.
    bc_width_scale : float
        Multiplier of the median heuristic when ``bc_inverse_width`` is not
        given (< 1: a wider kernel, a smoother map that reaches further from
        the training poses).
    bc_ridge : float
        Ridge of the kernel solves, relative to the pose kernel's unit
        diagonal: the back-constraint initialisation and, for a free GPDM,
        the kernel regression behind :meth:`project`
        (:func:`kernel_regression_weights`).

    Attributes
    ----------
    X_ : (N, Q) float array
        Latent points of all training frames, sequences stacked in order.
    segments_ : (S,) int array
        Start row of each sequence in ``X_``; ``lengths_`` (S,) their lengths.
    mean_ : (D,) float array
        Mean pose subtracted before fitting.
    w_ : (D,) float array
        Per-channel scales.
    beta_ : (3,) float array
        (inverse width, RBF variance, noise precision) of K_Y.
    alpha_ : (4,) float array
        (RBF variance, inverse width, linear variance, noise precision) of K_X.
    objective_ : float
        Negative log posterior at the returned state (the reference's
        ``-log Posterior``, constants included).
    history_ : list of float
        Objective at the end of each completed round (non-increasing).
    n_rounds_, n_iter_, n_fev_ : int
        Rounds completed, optimiser iterations, objective+gradient calls.
    interrupted_ : bool
        True when a KeyboardInterrupt stopped the fit; the state is then the
        best one reached (lowest objective for its w).
    converged_ : bool
        The reference's stopping test ended the fit before ``n_rounds``.
    fit_seconds_ : float
        Wall time of the fit.
    params_ : (N Q + 7,) float array
        ``[X_.ravel(), ln beta_, ln alpha_]``; with ``problem_`` (the
        :class:`GPDMProblem` with ``w_``) it reproduces ``objective_`` through
        :func:`neg_log_posterior`.
    bc_centres_ : (N, D) float array
        Centred training poses, the centres of the projection.
    bc_weights_ : (N, Q) float array
        A of the projection ``x* = k(y* - mean_, bc_centres_) A``.
    bc_inverse_width_ : float
        Inverse width of the projection's pose kernel.
    projection_ : {"bc", "kr"}
        How :meth:`project` was made: "bc", the back-constraint that made
        ``X_`` (exact on training poses); "kr", kernel regression onto ``X_``.
    rec_weights_ : (N, D) float array
        ``K_Y^-1 Y`` (Y centred) of the GP mean ``reconstruct(x*) = mean_ +
        k(x*, X_) rec_weights_``.
    """

    def __init__(
        self,
        n_latent: int = 3,
        dynamics_order: int = 2,
        balanced: bool = False,
        n_rounds: int = 100,
        iters_per_round: int = 10,
        optimizer: Literal["scg", "lbfgsb"] = "scg",
        kappa: float = 1e3,
        fix_rbf_variance: bool = True,
        tol: float = 1e-4,
        init: Literal["pca", "random"] = "pca",
        beta_init: Sequence[float] = BETA_INIT,
        alpha_init: Sequence[float] = ALPHA_INIT,
        seed: int = 0,
        log_every: int = 10,
        callback: Callable[[RoundInfo], None] | None = None,
        warm_start: bool = False,
        back_constraint: bool = DEFAULT_BACK_CONSTRAINT,
        bc_inverse_width: float | None = None,
        bc_width_scale: float = 1.0,
        bc_ridge: float = 1e-3,
    ) -> None:
        self.n_latent = n_latent
        self.dynamics_order = dynamics_order
        self.balanced = balanced
        self.n_rounds = n_rounds
        self.iters_per_round = iters_per_round
        self.optimizer = optimizer
        self.kappa = kappa
        self.fix_rbf_variance = fix_rbf_variance
        self.tol = tol
        self.init = init
        self.beta_init = beta_init
        self.alpha_init = alpha_init
        self.seed = seed
        self.log_every = log_every
        self.callback = callback
        self.warm_start = warm_start
        self.back_constraint = back_constraint
        self.bc_inverse_width = bc_inverse_width
        self.bc_width_scale = bc_width_scale
        self.bc_ridge = bc_ridge

    # ----------------------------------------------------------------- fitting

    def _check_params(self, n: int, d: int) -> None:
        if self.optimizer not in ("scg", "lbfgsb"):
            raise SpecError(f"optimizer must be 'scg' or 'lbfgsb', got {self.optimizer!r}")
        if self.init not in ("pca", "random"):
            raise SpecError(f"init must be 'pca' or 'random', got {self.init!r}")
        if self.n_rounds < 0 or self.iters_per_round < 1:
            raise SpecError(
                f"n_rounds must be >= 0 and iters_per_round >= 1, got "
                f"{self.n_rounds}, {self.iters_per_round}"
            )
        if not 1 <= self.n_latent <= min(n, d):
            raise SpecError(
                f"n_latent must be between 1 and min(N, D) = {min(n, d)}, got {self.n_latent}"
            )
        if not (np.isfinite(self.bc_width_scale) and self.bc_width_scale > 0):
            raise SpecError(f"bc_width_scale must be a number > 0, got {self.bc_width_scale}")

    def _initial_latents(self, yc: FloatArray) -> FloatArray:
        if self.init == "random":
            rng = np.random.default_rng(self.seed)
            return rng.standard_normal((yc.shape[0], self.n_latent))
        x: FloatArray = PCALatent(self.n_latent).fit_transform(yc)
        return x

    def fit(self, sequences: ArrayLike | Sequence[ArrayLike]) -> GPDM:
        """Fit on one pose sequence or several sharing one latent space.

        Parameters
        ----------
        sequences : (T, D) float array, or list of (T_i, D) float arrays
            Preprocessed poses (the model subtracts their common mean). Each
            sequence needs at least ``dynamics_order + 1`` frames.

        Returns
        -------
        self
        """
        seqs = _as_sequences(sequences)
        y = np.vstack(seqs)
        n, d = y.shape
        self._check_params(n, d)
        t0 = time.perf_counter()
        mean = y.mean(axis=0)
        yc = y - mean
        q = self.n_latent
        problem = GPDMProblem(
            y=yc,
            lengths=tuple(s.shape[0] for s in seqs),
            n_latent=q,
            order=self.dynamics_order,
            balance=d / q if self.balanced else 1.0,
            kappa=self.kappa,
            fix_rbf_variance=self.fix_rbf_variance,
        )
        gamma_bc = (
            float(self.bc_inverse_width)
            if self.bc_inverse_width is not None
            else median_inverse_width(yc) * float(self.bc_width_scale)
        )
        k_bc: FloatArray | None = None
        x_init = self._initial_latents(yc)
        if self.back_constraint:
            k_bc = pose_kernel(yc, None, gamma_bc)
            x_init = _ridge_solve(k_bc, x_init, self.bc_ridge)  # A with K_bc A ~ X_init

        def to_x(p: FloatArray) -> FloatArray:
            if k_bc is None:
                return p
            out = p.copy()
            out[: n * q] = (k_bc @ p[: n * q].reshape(n, q)).ravel()
            return out

        params = pack_params(x_init, self.beta_init, self.alpha_init)
        params[n * q :] = np.clip(params[n * q :], LOG_MIN, LOG_MAX)
        w = np.ones(d)
        state_f = _evaluate(to_x(params), problem, False)[0]
        state: tuple[FloatArray, FloatArray, float] = (params, w, state_f)

        history: list[float] = []
        n_iter = n_fev = 0
        interrupted = converged = False
        tracker: _Tracker | None = None
        warm: ScgResult | None = None
        iters = self.iters_per_round
        tol = float(self.tol)
        try:
            for rnd in range(1, self.n_rounds + 1):
                tracker = None
                w_new = optimal_w(to_x(params), problem)
                problem = problem.with_w(w_new)
                tracker = _Tracker(problem, k_bc)
                if self.optimizer == "scg":
                    res = scg(tracker, params, iters, tol_x=tol, tol_f=tol, warm=warm)
                    if self.warm_start:
                        warm = res
                else:
                    res = _lbfgsb(tracker, params, iters, n * q, tol)
                new = res.x.copy()
                new[n * q :] = np.clip(new[n * q :], LOG_MIN, LOG_MAX)
                done, tracker = tracker, None
                prev_params, prev_w, prev_f = state
                state = (new, w_new, res.fun)
                n_iter += res.n_iter
                n_fev += done.n_fev
                params = new
                history.append(res.fun)
                elapsed = time.perf_counter() - t0
                if self.log_every and (rnd % self.log_every == 0 or rnd == self.n_rounds):
                    logger.info(
                        "GPDM round %d/%d objective %.4f (%.2f s, %d evaluations)",
                        rnd,
                        self.n_rounds,
                        res.fun,
                        elapsed,
                        n_fev,
                    )
                if self.callback is not None:
                    self.callback(
                        RoundInfo(
                            rnd, res.fun, elapsed, n_iter, n_fev, to_x(new)[: n * q].reshape(n, q)
                        )
                    )
                # The reference's outer stopping test.
                if tol > 0 and len(history) > 1 and res.n_iter < iters:
                    moved = max(
                        float(np.max(np.abs(new - prev_params))),
                        float(np.max(np.abs(w_new - prev_w))),
                    )
                    if prev_f - res.fun < tol and moved < tol:
                        converged = True
                        break
                # The reference grants 10 more iterations after a round without progress.
                no_progress = res.n_iter == iters and res.fun == done.first
                iters = self.iters_per_round + 10 if no_progress else self.iters_per_round
        except KeyboardInterrupt:
            interrupted = True
            if tracker is not None and tracker.best is not None and tracker.best[0] <= state[2]:
                state = (tracker.best[1], tracker.w, tracker.best[0])
                n_fev += tracker.n_fev
            logger.warning(
                "GPDM fit interrupted after %d rounds; keeping the best state (objective %.4f)",
                len(history),
                state[2],
            )

        params, w, value = state
        logger.info(
            "GPDM fit %s after %d rounds: objective %.4f, %d iterations, %d evaluations, %.2f s",
            "interrupted" if interrupted else "converged" if converged else "done",
            len(history),
            value,
            n_iter,
            n_fev,
            time.perf_counter() - t0,
        )
        weights = params[: n * q].reshape(n, q).copy()
        params = to_x(params)
        x, beta, alpha = unpack_params(params, n, q)
        self.problem_ = problem.with_w(w)
        # Projection of new poses: x* = k(y* - mean, centres) bc_weights_. Back-constrained:
        # the very map that made X_; free: kernel regression onto X_.
        self.bc_inverse_width_ = gamma_bc
        self.bc_centres_ = yc
        self.bc_weights_ = (
            weights
            if k_bc is not None
            else kernel_regression_weights(yc, x, gamma_bc, self.bc_ridge)
        )
        self.projection_ = "bc" if k_bc is not None else "kr"
        # The GP mean's weights, once: reconstruct() and refine() then cost a kernel row.
        k_y = rbf(x, None, beta)
        k_y.flat[:: n + 1] += 1.0 / beta[2]
        u_y, _ = cholesky_upper(k_y)
        self.rec_weights_ = np.ascontiguousarray(_potrs(u_y, yc, lower=0)[0])
        self.X_ = x
        self.beta_ = beta
        self.alpha_ = alpha
        self.w_ = np.asarray(w, dtype=np.float64).copy()
        self.mean_ = mean
        self.segments_ = problem.starts.copy()
        self.lengths_ = np.array(problem.lengths, dtype=np.intp)
        self.objective_ = float(value)
        self.history_ = history
        self.n_rounds_ = len(history)
        self.n_iter_ = n_iter
        self.n_fev_ = n_fev
        self.interrupted_ = interrupted
        self.converged_ = converged
        self.fit_seconds_ = time.perf_counter() - t0
        self.params_ = params.copy()
        return self

    # ----------------------------------------------------------------- fitted use

    def _check_fitted(self) -> None:
        if not hasattr(self, "X_"):
            raise NotFittedError("GPDM is not fitted yet; call fit(sequences) first")

    def latent_for(self, sequence_index: int) -> FloatArray:
        """Latent points ``(T_i, Q)`` of training sequence ``sequence_index`` (0-based)."""
        self._check_fitted()
        s = len(self.lengths_)
        if not -s <= sequence_index < s:
            raise SpecError(f"sequence index {sequence_index} out of range for {s} sequences")
        i = sequence_index % s
        start = int(self.segments_[i])
        return self.X_[start : start + int(self.lengths_[i])].copy()

    def objective_terms(self) -> dict[str, float]:
        """The fitted objective split into parts (see :func:`objective_terms`)."""
        self._check_fitted()
        return objective_terms(self.params_, self.problem_)

    def _poses(self, poses: ArrayLike) -> FloatArray:
        ys = np.asarray(poses, dtype=np.float64)
        d = self.mean_.shape[0]
        if ys.ndim != 2 or ys.shape[1] != d:
            raise SpecError(
                f"poses must be (M, {d}) like the training poses, got shape {ys.shape}; "
                "pass one frame as poses[None, :]"
            )
        return ys

    def _latents(self, latents: ArrayLike) -> FloatArray:
        xs = np.asarray(latents, dtype=np.float64)
        q = self.X_.shape[1]
        if xs.ndim != 2 or xs.shape[1] != q:
            raise SpecError(f"latents must be (M, {q}), got shape {xs.shape}")
        return xs

    def reconstruct(self, latents: ArrayLike) -> FloatArray:
        """GP mean poses of latent points: ``mean_ + k(x*, X) K_Y^-1 Y``.

        Parameters
        ----------
        latents : (M, Q) float array

        Returns
        -------
        (M, D) float array
        """
        self._check_fitted()
        xs = self._latents(latents)
        out: FloatArray = rbf(xs, self.X_, self.beta_) @ self.rec_weights_ + self.mean_
        return out

    def project(self, poses: ArrayLike) -> FloatArray:
        """Latent points of new poses by the pose-kernel map ``k(y* - mean_, centres) A``.

        With ``back_constraint=True`` (the default) this is exactly how the
        training latents were made (``project(training poses) == X_`` to
        rounding); for a freely fitted GPDM it is kernel regression onto
        ``X_`` (``A = (K + bc_ridge I)^-1 X_``), which reproduces ``X_`` only
        approximately. One (M, N) kernel and an (M, N) x (N, Q) product.

        Parameters
        ----------
        poses : (M, D) float array
            Preprocessed like the training poses (not centred: ``mean_`` is
            subtracted here).

        Returns
        -------
        (M, Q) float array
        """
        self._check_fitted()
        ys = self._poses(poses)
        k = pose_kernel(ys - self.mean_, self.bc_centres_, self.bc_inverse_width_)
        out: FloatArray = k @ self.bc_weights_
        return out

    def reconstruction_cost(self, poses: ArrayLike, latents: ArrayLike) -> FloatArray:
        """Per-frame cost ``E(x*) = 1/2 sum_d w_d^2 (y*_d - f_d(x*))^2`` that :meth:`refine` lowers.

        ``f = reconstruct``: the data term of ``-ln p(y* | x*, X, Y)`` with the
        GP's per-channel scales w, at a fixed variance (see :meth:`refine`).

        Parameters
        ----------
        poses : (M, D) float array
            Not centred, as for :meth:`project`.
        latents : (M, Q) float array

        Returns
        -------
        (M,) float array
        """
        self._check_fitted()
        ys, xs = self._poses(poses), self._latents(latents)
        if xs.shape[0] != ys.shape[0]:
            raise SpecError(f"{ys.shape[0]} poses but {xs.shape[0]} latent points")
        r = (ys - self.reconstruct(xs)) * self.w_
        cost: FloatArray = 0.5 * np.einsum("md,md->m", r, r)
        return cost

    def refine(
        self, poses: ArrayLike, latents: ArrayLike | None = None, n_steps: int = REFINE_STEPS
    ) -> FloatArray:
        """Latent points of new poses, improved by a few Levenberg-Marquardt steps.

        Starts from ``latents`` (default :meth:`project` of the poses) and
        lowers :meth:`reconstruction_cost` frame by frame, the training
        latents and hyperparameters held fixed; a step is kept only if it
        lowers the frame's cost, so the cost never increases, and no step is
        longer than the reconstruction kernel's length scale
        ``1 / sqrt(beta_1)``, so points stay near the training curve. This is the
        reconstruction likelihood at a fixed variance: the full
        ``-ln p(y*|x*)`` with the GP's predictive variance is *not* used,
        because for a pose the model explains poorly (a held-back trial) it
        is lowest far from the training latents, where the variance is
        largest and the mean is the mean pose (measured: it made held-back
        reconstructions worse than the mean pose).

        Not the default projection: it lowers held-back reconstruction error
        but makes projected curves rougher, and it is iterative (no longer
        one kernel row times a matrix); see the module docstring.

        Parameters
        ----------
        poses : (M, D) float array
            Not centred, as for :meth:`project`.
        latents : (M, Q) float array, optional
            Starting points; default ``project(poses)``.
        n_steps : int
            Levenberg-Marquardt steps (0 returns the start).

        Returns
        -------
        (M, Q) float array
        """
        self._check_fitted()
        ys = self._poses(poses)
        x = self.project(ys) if latents is None else self._latents(latents).copy()
        if x.shape[0] != ys.shape[0]:
            raise SpecError(f"{ys.shape[0]} poses but {x.shape[0]} starting latent points")
        if n_steps < 0:
            raise SpecError(f"n_steps must be >= 0, got {n_steps}")
        target = (ys - self.mean_) * self.w_
        bw = self.rec_weights_ * self.w_  # weighted residual r = target - k(x, X) bw
        cost, grad, hess = _refine_terms(x, target, self.X_, self.beta_, bw)
        q = x.shape[1]
        damping = np.full(x.shape[0], _REFINE_DAMPING)
        eye = np.eye(q)
        tiny = np.finfo(np.float64).tiny
        max_step = 1.0 / math.sqrt(float(self.beta_[0]))
        for _ in range(n_steps):
            # Marquardt damping scaled by the mean curvature keeps the step size-free.
            curv = np.maximum(np.trace(hess, axis1=1, axis2=2) / q, tiny)
            lhs = hess + (damping * curv)[:, None, None] * eye
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                step = np.linalg.solve(lhs, -grad[:, :, None])[:, :, 0]
                # At most one length scale of K_Y per step: where the curvature vanishes
                # (far from X_) an undamped step would throw the point out to where the
                # reconstruction is the mean pose, a point lost to the daemon's curve.
                length = np.linalg.norm(step, axis=1)
                step *= np.minimum(1.0, max_step / length)[:, None]
                trial = x + step
                c_new, g_new, h_new = _refine_terms(trial, target, self.X_, self.beta_, bw)
            ok = c_new < cost  # False for NaN: a failed step is simply rejected
            x[ok], cost[ok], grad[ok], hess[ok] = trial[ok], c_new[ok], g_new[ok], h_new[ok]
            damping = np.where(ok, damping / 3.0, damping * 10.0)
        return x


def _refine_terms(
    x: FloatArray, target: FloatArray, centres: FloatArray, beta: FloatArray, bw: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Cost, gradient and Gauss-Newton curvature of ``1/2 |target - k(x, centres) bw|^2``.

    Parameters
    ----------
    x : (M, Q) float array
    target : (M, D) float array
        Weighted centred poses ``(y* - mean) w``.
    centres : (N, Q) float array
        Training latents.
    beta : (3,) float array
        Reconstruction kernel hyperparameters.
    bw : (N, D) float array
        ``K_Y^-1 Y`` times w.

    Returns
    -------
    cost : (M,) float array
    grad : (M, Q) float array
    hess : (M, Q, Q) float array
        ``J^T J`` with ``J = d f / d x`` (M, D, Q), positive semi-definite.
    """
    k = rbf(x, centres, beta)  # (M, N)
    kb = k @ bw
    r = target - kb
    cost = 0.5 * np.einsum("md,md->m", r, r)
    # d k_mn / d x_mq = -beta_1 (x_mq - X_nq) k_mn, so column q of J is
    # -beta_1 (x_q kb - (k X_q) bw): Q products of the (M, N) kernel, no (M, N, Q) array.
    q = x.shape[1]
    jac = np.empty((x.shape[0], bw.shape[1], q))
    for j in range(q):
        jac[:, :, j] = -float(beta[0]) * (x[:, j, None] * kb - (k * centres[:, j]) @ bw)
    grad = -np.einsum("md,mdq->mq", r, jac)
    hess = np.einsum("mdq,mdp->mqp", jac, jac)
    return cost, grad, hess


def reference_poses(frames: ArrayLike, channels: Sequence[str], step: int = 4) -> FloatArray:
    """Poses prepared the way the reference code's ``loadMocapData`` prepares CMU AMC data.

    For comparisons with the reference (the benchmark, the regression test),
    not for production (which uses :mod:`motiond.models.preprocess`):

    1. drop the channels of rhand, rfingers, rthumb, lhand, lfingers,
       lthumb, rtoes, ltoes (62 -> 50 values);
    2. keep every ``step``-th frame, starting with the first;
    3. replace root.tx, root.ty, root.tz by forward frame differences
       ``p_{t+1} - p_t`` of the downsampled frames, the last row repeating
       the one before (as the reference does);

    angles stay in degrees. The mean is not subtracted (GPDM.fit does that).

    Parameters
    ----------
    frames : (T, C) float array
        CMU AMC frames (62 channels for the standard skeleton).
    channels : sequence of C str
        Their ``joint.axis`` names; must include root.tx, root.ty, root.tz.
    step : int
        Downsampling step (4: 120 -> 30 Hz).

    Returns
    -------
    (ceil(T / step), C - dropped) float array
        The kept channels in their original order.
    """
    excluded = ("rhand", "rfingers", "rthumb", "lhand", "lfingers", "lthumb", "rtoes", "ltoes")
    f = np.asarray(frames, dtype=np.float64)
    names = list(channels)
    keep = [i for i, c in enumerate(names) if c.rpartition(".")[0] not in excluded]
    kept = [names[i] for i in keep]
    try:
        root = [kept.index(c) for c in ("root.tx", "root.ty", "root.tz")]
    except ValueError as exc:
        raise SpecError("reference_poses needs root.tx, root.ty and root.tz channels") from exc
    y = f[::step][:, keep].copy()
    if y.shape[0] < 3:
        raise SpecError(f"need at least 3 frames after downsampling, got {y.shape[0]}")
    diff = np.diff(y[:, root], axis=0)
    y[:-1, root] = diff
    y[-1, root] = diff[-1]
    return y
