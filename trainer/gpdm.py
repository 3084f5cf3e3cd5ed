"""The Gaussian Process Dynamical Model estimator (Wang, Fleet & Hertzmann, TPAMI 2008).

The GPDM maps poses ``Y`` (N frames, D channels) to latent points ``X``
(N, Q): a GP regression from X to Y (the *reconstruction*) and a GP over the
latent trajectory (the *dynamics*). Training is MAP estimation of X and the
kernel hyperparameters, with per-channel scales ``w`` updated in closed form
between optimisation rounds. This is the model the paper
(``gpdm-curve-moment-invariants``) fits before computing curve invariants;
the trainer fits one per latent space (a *class GPDM*).

This module holds :class:`GPDM`: fitting, projection of new poses and their
refinement. The objective and its gradient are
:mod:`motiond.trainer.gpdm_objective`'s, the optimisers
:mod:`motiond.trainer.scg`'s; the kernels, the order of their
hyperparameters and the pose kernel of the projection are in
:mod:`motiond.trainer.kernels`.

Fitting: each of ``n_rounds`` rounds first sets ``w`` to the exact
minimiser of E for fixed X and beta
(:func:`~motiond.trainer.gpdm_objective.optimal_w`), then runs
``iters_per_round`` iterations of scaled conjugate gradients (as the
reference's netlab ``scg``) or L-BFGS-B; neither step can increase E, so
the per-round objective never increases. The log hyperparameters are
projected into ``[ln 1e-6, ln 1e6]`` after each round.

Initial hyperparameters (:data:`BETA_INIT`, :data:`ALPHA_INIT`): beta
``(1, 1, e)`` as the reference; alpha ``(0.1, 1, 0.9, e)``, the reference
code's example, which stores (linear, inverse width, RBF variance, noise
precision) = (0.9, 1, 0.1, e). (TPAMI's Algorithm 1 lists (0.9, 1, 0.1, e)
in alpha_1..alpha_4 order, which would put 0.9 on the RBF variance; we
follow the code, which made the measured reference run.) The RBF variance
beta_2 is held fixed by default (its gradient, prior term included, is
zero), because ``w`` absorbs the output scale.

Projection: the daemon maps every incoming pose y* to ``x* = k(y* - mean,
Y_c) A``, one row of the pose kernel against the centred training poses
``Y_c`` times an (N, Q) matrix. With ``back_constraint=True`` (the default,
:data:`DEFAULT_BACK_CONSTRAINT`; Lawrence & Quinonero-Candela 2006) the fit
optimises A in ``X = K_bc A``, so :meth:`GPDM.project` is the very map that
made ``X_``; a free GPDM (the paper's) is projected by kernel regression
onto its latents. :meth:`GPDM.refine` optionally follows with a few
Levenberg-Marquardt steps per frame on the reconstruction cost.
docs/gpdm.md explains the choice; figures: docs/performance.md.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from motiond.errors import KernelMatrixError, NotFittedError, SpecError
from motiond.trainer.gpdm_objective import (
    LOG_MAX,
    LOG_MIN,
    GPDMProblem,
    back_constrained_objective,
    neg_log_posterior,
    objective_terms,
    optimal_w,
    pack_params,
    unpack_params,
)
from motiond.trainer.kernels import (
    kernel_regression_weights,
    median_inverse_width,
    pose_kernel,
    rbf,
    ridge_solve,
)
from motiond.trainer.pca import PCALatent
from motiond.trainer.scg import ScgResult, lbfgsb, scg
from motiond.types import FloatArray

__all__ = [
    "ALPHA_INIT",
    "BETA_INIT",
    "DEFAULT_BACK_CONSTRAINT",
    "GPDM",
    "REFINE_STEPS",
    "RTOL_ROUNDS",
    "RoundInfo",
    "fit_costs",
]

logger = logging.getLogger("motiond.trainer.gpdm")

#: Initial beta of the reconstruction kernel (order: :mod:`motiond.trainer.kernels`).
BETA_INIT = (1.0, 1.0, math.e)
#: Initial alpha of the dynamics kernel (order: :mod:`motiond.trainer.kernels`; the
#: reference code's example values).
ALPHA_INIT = (0.1, 1.0, 0.9, math.e)
#: Default of ``GPDM(back_constraint=...)``, which decides how new poses are projected.
#: True (the kernel back-constrained GPDM) measured better than kernel regression onto
#: a freely fitted GPDM on held-back CMU trials (figures: docs/performance.md).
DEFAULT_BACK_CONSTRAINT = True
#: Rounds over which ``GPDM(rtol=...)`` averages the objective's relative decrease.
RTOL_ROUNDS = 5
#: Levenberg-Marquardt steps of :meth:`GPDM.refine` (most of the gain comes in 3-5).
REFINE_STEPS = 5
#: Initial Marquardt damping of :meth:`GPDM.refine`, relative to the mean curvature;
#: divided by 3 after an accepted step and multiplied by 10 after a rejected one.
_REFINE_DAMPING = 1e-2


#: Settings that define the objective: a warm start (``GPDM.fit(..., init=)``) needs
#: them equal in ``init``. The optimiser's settings (rounds, iterations, tol) may differ.
_WARM_SETTINGS = (
    "n_latent",
    "dynamics_order",
    "balanced",
    "kappa",
    "fix_rbf_variance",
    "back_constraint",
)


def _least_squares_weights(k_bc: FloatArray, x: FloatArray) -> FloatArray:
    """A minimising ``|K_bc A - X|`` (minimum norm), the back-constraint closest to given latents.

    Parameters
    ----------
    k_bc : (N, N) float array
        Pose kernel of the training poses.
    x : (N, Q) float array

    Returns
    -------
    (N, Q) float array
    """
    # LAPACK gelsd (SVD): a pose kernel is often numerically singular; of the A
    # that fit equally well it takes the smallest.
    a, _, _, _ = scipy.linalg.lstsq(k_bc, x, lapack_driver="gelsd")
    out: FloatArray = np.ascontiguousarray(a)
    return out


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
                value, grad = neg_log_posterior(params, self.problem)
            else:
                value, grad = back_constrained_objective(params, self.problem, self.k_bc)
        except KernelMatrixError:
            return math.inf, np.full(params.shape, np.nan)
        if self.n_fev == 1:
            self.first = value
        if math.isfinite(value) and (self.best is None or value < self.best[0]):
            self.best = (value, params.copy())
        return value, grad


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

    Every parameter after ``n_latent`` is keyword-only.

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
    rtol : float
        Relative-change stop for the outer rounds: the fit ends
        (``converged_``) once E fell by less than ``rtol * |E|`` per round
        on average over the last :data:`RTOL_ROUNDS` rounds, that is once
        the objective stops moving. 0 disables it (every round runs unless
        ``tol`` stops the fit).
    init : {"pca", "random"}
        "pca": the paper's ``X = Y' u(:, 1:Q) diag(1/sqrt(v(1:Q)))``
        (:class:`~motiond.trainer.pca.PCALatent`; fully deterministic);
        "random": standard normal points drawn with ``seed``.
    beta_init : (3,) floats
        Initial beta (order: :mod:`motiond.trainer.kernels`), default
        :data:`BETA_INIT`.
    alpha_init : (4,) floats
        Initial alpha (order: :mod:`motiond.trainer.kernels`), default
        :data:`ALPHA_INIT` (see the module docstring).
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
        of rounds (figures: docs/performance.md), mostly by shrinking the
        latent scale while the kernel widths follow (the GPDM MAP objective
        keeps falling that way; the reference's 100 restarted rounds stop
        early on that path).
    back_constraint : bool
        True (the default, :data:`DEFAULT_BACK_CONSTRAINT`): the kernel
        back-constrained GPDM (Lawrence & Quinonero-Candela 2006),
        ``X = K_bc A`` with ``K_bc`` the pose kernel
        (:func:`~motiond.trainer.kernels.pose_kernel`)
        between the centred training poses as centres; A is optimised
        instead of X (initialised so that ``K_bc A`` fits the PCA latents),
        and :meth:`project` maps new poses exactly as the training ones.
        False: the free GPDM of the paper and the reference code (X
        optimised directly), projected by kernel regression onto ``X_``
        (figures of the comparison: docs/performance.md).
    bc_inverse_width : float, optional
        Inverse width of the pose kernel; default the median heuristic
        (:func:`~motiond.trainer.kernels.median_inverse_width` of the
        centred training poses) times
        ``bc_width_scale``.
    bc_width_scale : float
        Multiplier of the median heuristic when ``bc_inverse_width`` is not
        given (< 1: a wider kernel, a smoother map that reaches further from
        the training poses).
    bc_ridge : float
        Ridge of the kernel solves, relative to the pose kernel's unit
        diagonal: the back-constraint initialisation and, for a free GPDM,
        the kernel regression behind :meth:`project`
        (:func:`~motiond.trainer.kernels.kernel_regression_weights`).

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
        Hyperparameters of K_Y (order: :mod:`motiond.trainer.kernels`).
    alpha_ : (4,) float array
        Hyperparameters of K_X (order: :mod:`motiond.trainer.kernels`).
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
        The reference's stopping test (``tol``) or the relative-change stop
        (``rtol``) ended the fit before ``n_rounds``.
    fit_seconds_ : float
        Wall time of the fit.
    params_ : (N Q + 7,) float array
        ``[X_.ravel(), ln beta_, ln alpha_]``; with ``problem_`` (the
        :class:`~motiond.trainer.gpdm_objective.GPDMProblem` with ``w_``) it
        reproduces ``objective_`` through
        :func:`~motiond.trainer.gpdm_objective.neg_log_posterior`.
    bc_centres_ : (N, D) float array
        Centred training poses, the centres of the projection.
    bc_weights_ : (N, Q) float array
        A of the projection ``x* = k(y* - mean_, bc_centres_) A``.
    bc_inverse_width_ : float
        Inverse width of the projection's pose kernel.
    projection_ : {"bc", "kr"}
        How :meth:`project` was made: "bc", the back-constraint that made
        ``X_`` (exact on training poses); "kr", kernel regression onto ``X_``.
    rec_centres_ : (N, Q) float array
        The latent centres of the GP mean: ``X_`` after a fit, a subset of it
        after :func:`~motiond.trainer.centres.reduce_reconstruction`.
    rec_weights_ : (N, D) float array
        ``K_Y^-1 Y`` (Y centred) of the GP mean ``reconstruct(x*) = mean_ +
        k(x*, rec_centres_) rec_weights_``.
    """

    # Declared for the type checker: a warm start reads another fit's learned state.
    beta_: FloatArray
    alpha_: FloatArray
    w_: FloatArray

    def __init__(
        self,
        n_latent: int = 3,
        *,
        dynamics_order: int = 2,
        balanced: bool = False,
        n_rounds: int = 100,
        iters_per_round: int = 10,
        optimizer: Literal["scg", "lbfgsb"] = "scg",
        kappa: float = 1e3,
        fix_rbf_variance: bool = True,
        tol: float = 1e-4,
        rtol: float = 0.0,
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
        self.rtol = rtol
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
        if not (np.isfinite(self.rtol) and self.rtol >= 0):
            raise SpecError(f"rtol must be a number >= 0, got {self.rtol}")
        if not (np.isfinite(self.bc_width_scale) and self.bc_width_scale > 0):
            raise SpecError(f"bc_width_scale must be a number > 0, got {self.bc_width_scale}")

    def _initial_latents(self, yc: FloatArray) -> FloatArray:
        if self.init == "random":
            rng = np.random.default_rng(self.seed)
            return rng.standard_normal((yc.shape[0], self.n_latent))
        x: FloatArray = PCALatent(self.n_latent).fit_transform(yc)
        return x

    def _check_init(self, init: GPDM, d: int) -> None:
        """A warm start needs a fitted GPDM of the same pose width and objective."""
        if not isinstance(init, GPDM):
            raise SpecError(f"init must be a fitted GPDM or None, got {type(init).__name__}")
        init._check_fitted()
        theirs = (init.mean_.shape[0], init.X_.shape[1])
        if theirs != (d, self.n_latent):
            raise SpecError(
                f"init has D = {theirs[0]}, Q = {theirs[1]}; this fit has D = {d}, "
                f"Q = {self.n_latent}: warm-start from a GPDM fitted on the same features"
            )
        differ = [name for name in _WARM_SETTINGS if getattr(init, name) != getattr(self, name)]
        if differ:
            pairs = ", ".join(f"{k}={getattr(init, k)!r} vs {getattr(self, k)!r}" for k in differ)
            raise SpecError(
                f"init was fitted with other settings ({pairs}); warm-start only from a "
                "GPDM with the same objective settings"
            )

    def fit(self, sequences: ArrayLike | Sequence[ArrayLike], init: GPDM | None = None) -> GPDM:
        """Fit on one pose sequence or several sharing one latent space.

        Parameters
        ----------
        sequences : (T, D) float array, or list of (T_i, D) float arrays
            Preprocessed poses (the model subtracts their common mean). Each
            sequence needs at least ``dynamics_order + 1`` frames.
        init : GPDM, optional
            A warm start: an already fitted GPDM with the same D, Q and
            objective settings (``n_latent``, ``dynamics_order``, ``balanced``,
            ``kappa``, ``fix_rbf_variance``, ``back_constraint``), typically
            fitted on a superset of ``sequences`` (one subject held out). The
            fit starts from its hyperparameters (beta, alpha, w) and from its
            projection of the new poses, ``X = init.project(poses)``; with
            back-constraints, from the A whose ``K_bc A`` fits that X in least
            squares (``K_bc`` this fit's own pose kernel). ``mean_`` is the
            mean of ``sequences``; ``init`` is not modified. Deterministic
            like a cold fit.

        Returns
        -------
        self
        """
        seqs = _as_sequences(sequences)
        y = np.vstack(seqs)
        n, d = y.shape
        self._check_params(n, d)
        if init is not None:
            self._check_init(init, d)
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
        x_init = self._initial_latents(yc) if init is None else init.project(y)
        if self.back_constraint:
            k_bc = pose_kernel(yc, None, gamma_bc)
            if init is None:
                x_init = ridge_solve(k_bc, x_init, self.bc_ridge)  # A with K_bc A ~ X_init
            else:
                x_init = _least_squares_weights(k_bc, x_init)

        def to_x(p: FloatArray) -> FloatArray:
            if k_bc is None:
                return p
            out = p.copy()
            out[: n * q] = (k_bc @ p[: n * q].reshape(n, q)).ravel()
            return out

        if init is None:
            params = pack_params(x_init, self.beta_init, self.alpha_init)
            w = np.ones(d)
        else:
            params = pack_params(x_init, init.beta_, init.alpha_)
            w = init.w_.copy()
            problem = problem.with_w(w)
        params[n * q :] = np.clip(params[n * q :], LOG_MIN, LOG_MAX)
        state_f = objective_terms(to_x(params), problem)["total"]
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
                    bounds = [(None, None)] * (n * q) + [(LOG_MIN, LOG_MAX)] * (params.size - n * q)
                    res = lbfgsb(tracker, params, iters, bounds=bounds, tol_f=tol)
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
                # The objective stopped moving: the last rounds gained too little.
                if self.rtol > 0 and len(history) > RTOL_ROUNDS:
                    gained = history[-RTOL_ROUNDS - 1] - res.fun
                    if gained < self.rtol * RTOL_ROUNDS * abs(res.fun):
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
        self.rec_weights_ = ridge_solve(rbf(x, None, beta), yc, 1.0 / beta[2])
        self.rec_centres_ = x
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
        """The fitted objective split into parts (see
        :func:`~motiond.trainer.gpdm_objective.objective_terms`)."""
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

        That is ``mean_ + k(x*, rec_centres_) rec_weights_``: the fitted
        ``X_`` and weights, or the fewer ones of
        :func:`~motiond.trainer.centres.reduce_reconstruction`.

        Parameters
        ----------
        latents : (M, Q) float array

        Returns
        -------
        (M, D) float array
        """
        self._check_fitted()
        xs = self._latents(latents)
        out: FloatArray = rbf(xs, self.rec_centres_, self.beta_) @ self.rec_weights_ + self.mean_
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
        one kernel row times a matrix); figures: docs/performance.md.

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
        centres = self.rec_centres_
        cost, grad, hess = _refine_terms(x, target, centres, self.beta_, bw)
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
                c_new, g_new, h_new = _refine_terms(trial, target, centres, self.beta_, bw)
            ok = c_new < cost  # False for NaN: a failed step is simply rejected
            x[ok], cost[ok], grad[ok], hess[ok] = trial[ok], c_new[ok], g_new[ok], h_new[ok]
            damping = np.where(ok, damping / 3.0, damping * 10.0)
        return x


def fit_costs(model: GPDM, poses: ArrayLike) -> FloatArray:
    """Per-frame fit cost ``e(t) = reconstruction_cost(y_t, project(y_t))`` of a fitted GPDM.

    How badly the GPDM explains each pose through its own projection and GP
    mean: the ``fit`` descriptor block's per-frame value, what the
    projection graph's ``fit`` output computes in float32 (with the GPDM's
    centres as they are, reduced or not), here in float64.

    Parameters
    ----------
    model : GPDM
        Fitted.
    poses : (T, D) float array
        Preprocessed like the training poses, not centred (what
        :meth:`GPDM.project` takes).

    Returns
    -------
    (T,) float array
        ``1/2 sum_d w_d^2 (y_td - f_d(project(y_t)))^2``, >= 0.
    """
    return model.reconstruction_cost(poses, model.project(poses))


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
