"""The GPDM's MAP objective and its analytic gradient, over an explicit :class:`GPDMProblem`.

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

``K_Y`` is the reconstruction kernel over all N latent points and ``K_X`` the
Linear+RBF dynamics kernel over the Np dynamics inputs, each with its noise
on the diagonal; :mod:`motiond.trainer.kernels` defines both and the order
of ``beta`` (3 values) and ``alpha`` (4 values). Dynamics pairs never cross
a sequence boundary:

* order 1: inputs ``x_{t-1}``, outputs ``x_t`` (t = 2..T of each sequence);
* order 2: inputs ``[x_{t-1}, x_{t-2}]``, outputs ``x_t - x_{t-1}`` (t = 3..T).

The order-2 start prior is the reference's: a unit Gaussian on the first
point and on the first *difference* ``x_2 - x_1`` of each sequence (not on
``x_2`` itself). The balanced GPDM (Urtasun et al. 2006) sets
``lambda = D / Q``; like the reference, lambda multiplies the whole dynamics
bracket (its constants and start priors included) but not the alpha prior.

The parameter vector is ``[X.ravel(), ln beta, ln alpha]`` (:func:`pack_params`);
the back-constrained GPDM optimises ``[A.ravel(), ln beta, ln alpha]`` with
``X = K_bc A`` instead (:func:`back_constrained_objective`). Hyperparameters
are clipped to ``[HYPER_MIN, HYPER_MAX] = [1e-6, 1e6]`` (the reference's
``thetaConstrain`` range) inside the objective, with zero gradient for a
clipped component.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas, lapack

from motiond.errors import KernelMatrixError, SpecError
from motiond.trainer.kernels import cholesky_jittered, cholesky_upper, rbf
from motiond.types import FloatArray, IntArray

__all__ = [
    "HYPER_MAX",
    "HYPER_MIN",
    "LOG_MAX",
    "LOG_MIN",
    "N_ALPHA",
    "N_BETA",
    "GPDMProblem",
    "back_constrained_objective",
    "dynamics_io",
    "neg_log_posterior",
    "objective_terms",
    "optimal_w",
    "pack_params",
    "unpack_params",
]

#: Hyperparameters stay in ``[HYPER_MIN, HYPER_MAX]``.
HYPER_MIN = 1e-6
HYPER_MAX = 1e6
LOG_MIN = math.log(HYPER_MIN)
LOG_MAX = math.log(HYPER_MAX)
#: Lengths of beta (reconstruction kernel) and alpha (dynamics kernel).
N_BETA = 3
N_ALPHA = 4
_LOG_2PI = math.log(2.0 * math.pi)

_gemm = blas.dgemm
_symm = blas.dsymm
_syrk = blas.dsyrk
_potrf = lapack.dpotrf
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
    beta : (3,) float array
        Positive; in the order of :mod:`motiond.trainer.kernels`.
    alpha : (4,) float array
        Positive; in the order of :mod:`motiond.trainer.kernels`.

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


def _exp_upper(e: FloatArray) -> None:
    """``exp`` in place on the upper triangle (diagonal included) of an F-ordered matrix.

    The symmetric routines below read one triangle only, so the other is left
    as it is; column blocks keep the passes contiguous.
    """
    m = e.shape[0]
    step = max(128, -(-m // 8))
    for j0 in range(0, m, step):
        j1 = min(m, j0 + step)
        blk = e[:j1, j0:j1]
        np.exp(blk, out=blk)


def _factor_inverse(
    k: FloatArray, noise: float, rebuild: Callable[[], FloatArray]
) -> tuple[float, FloatArray, float]:
    """Cholesky of ``k + noise I`` in place: log-determinant and the inverse's upper triangle.

    Parameters
    ----------
    k : (M, M) F-ordered float array
        Symmetric noise-free kernel matrix; only its upper triangle is read,
        and it is overwritten (by the inverse).
    noise : float
        Added to the diagonal.
    rebuild : callable
        Returns a fresh copy of ``k`` (any order), for the jittered retry
        when ``k + noise I`` does not factor.

    Returns
    -------
    logdet : float
        ``ln|k + (noise + jitter) I|``.
    inverse : (M, M) F-ordered float array
        ``k``'s buffer: the inverse in the upper triangle, zeros below.
    jitter : float
        Extra diagonal added so that the matrix factored (0.0 normally).

    Raises
    ------
    KernelMatrixError
        If the matrix has non-finite entries or stays indefinite under jitter.
    """
    m = k.shape[0]
    k.flat[:: m + 1] += noise
    up, info = _potrf(k, lower=0, clean=1, overwrite_a=1)
    jitter = 0.0
    logdet = 2.0 * float(np.log(up.diagonal()).sum()) if info == 0 else math.nan
    if not math.isfinite(logdet):
        fresh = np.asfortranarray(rebuild())
        fresh.flat[:: m + 1] += noise
        up, jitter = cholesky_jittered(fresh, lower=False)
        logdet = 2.0 * float(np.log(up.diagonal()).sum())
        if not math.isfinite(logdet):  # NaN entries can slip through dpotrf
            raise KernelMatrixError(
                "kernel matrix has non-finite entries; the latent points diverged"
            )
    inv, info = _potri(up, lower=0, overwrite_c=1)
    if info != 0:  # pragma: no cover - the factor came from a successful dpotrf
        raise KernelMatrixError(f"LAPACK dpotri failed (info={info})")
    return logdet, inv, jitter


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
    e : (M, M) F-ordered float array
    h : (M,) float array
    left : (M, Q + 2) float array
        ``[gamma x, -h, 1]``; the gradient reuses it (``G @ left`` gives
        ``gamma G x`` and the row sums of G in one product).
    """
    m, q = x.shape
    h = sq_norms * (0.5 * gamma)
    h -= 0.5 * log_scale
    left = np.empty((m, q + 2), order="F")
    left[:, :q] = x
    left[:, :q] *= gamma
    left[:, q] = -h
    left[:, q + 1] = 1.0
    right = np.empty((m, q + 2), order="F")
    right[:, :q] = x
    right[:, q] = 1.0
    right[:, q + 1] = -h
    e: FloatArray = _gemm(1.0, left, right, trans_b=1)
    e.flat[:: m + 1] = log_scale
    return e, h, left


def _evaluate(
    params: FloatArray, prob: GPDMProblem, want_grad: bool, detail: dict[str, float] | None = None
) -> tuple[float, FloatArray | None]:
    """Objective (and gradient) of the module docstring; see :func:`neg_log_posterior`.

    Written for speed at N ~ 100-400: each kernel matrix is factored once per
    point and its inverse (``dpotri``) serves the value and the gradient;
    every N x N matrix lives in one F-ordered buffer of which only the upper
    triangle is formed and read (``dsymm``, ``dsyrk``); the RBF exponent
    ``-gamma/2 |x_i - x_j|^2`` is built from one Gram matrix, and it doubles
    as the width derivative.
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
    _exp_upper(kr)

    def rebuild_y() -> FloatArray:
        return np.exp(_rbf_exponent(x, np.einsum("ij,ij->i", x, x), gam, ls)[0])

    logdet_y, kinv, jit_y = _factor_inverse(kr.copy(order="F"), 1.0 / prec, rebuild_y)
    a = _symm(1.0, kinv, prob.yw)  # (N, D) = K^-1 Y W, F order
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
    xin_f = np.asfortranarray(xin)
    base = _syrk(a3, xin_f)  # a3 P, upper triangle, F order
    kdr, hd, left_d = _rbf_exponent(xin, np.einsum("ij,ij->i", xin, xin), a2, la1)
    _exp_upper(kdr)
    base += kdr

    def rebuild_x() -> FloatArray:
        out: FloatArray = np.exp(_rbf_exponent(xin, np.einsum("ij,ij->i", xin, xin), a2, la1)[0])
        out += a3 * (xin @ xin.T)
        return out

    logdet_x, kdinv, jit_x = _factor_inverse(base, 1.0 / a4, rebuild_x)
    b = _symm(1.0, kdinv, xout)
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
    m = _syrk(-1.0 / d, a, beta=1.0, c=kinv, overwrite_c=1)  # upper triangle
    m *= kr  # M / c = (dE/dK o K_rbf) / c
    # M @ [gam x, -h, 1] gives gam M x and the row sums of M in one product.
    ml = _symm(1.0, m, left)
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
    gd = _syrk(-1.0 / q, b, beta=1.0, c=kdinv, overwrite_c=1)
    gxin = _symm(1.0, gd, xin_f)
    g_a3 = a3 * cd * float(np.vdot(gxin, xin_f)) + 1.0
    g_a4 = -(cd * tr_kdinv - 0.5 * lam * b_sq) / a4 + 1.0
    gxin *= 2.0 * a3 * cd
    md = gd
    md *= kdr
    mdl = _symm(1.0, md, left_d)
    mdsum = mdl[:, qin + 1]
    gxin += (mdl[:, :qin] - mdsum[:, None] * left_d[:, :qin]) * (2.0 * cd)
    mdsum_all = cd * float(mdsum.sum())
    g_a1 = mdsum_all + 1.0
    md_e = float(np.vdot(xin_f, mdl[:, :qin])) - 2.0 * float(hd @ mdsum)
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
