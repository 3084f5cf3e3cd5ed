"""Tests of the GPDM objective: value against a direct computation, gradient, numerics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motiond.trainer.gpdm_objective import (
    HYPER_MAX,
    HYPER_MIN,
    GPDMProblem,
    back_constrained_objective,
    dynamics_io,
    neg_log_posterior,
    objective_terms,
    optimal_w,
    pack_params,
    unpack_params,
)
from motiond.trainer.kernels import KernelMatrixError, cholesky_upper, linear_rbf, pose_kernel, rbf

LOG_2PI = math.log(2 * math.pi)


def _random_problem(
    rng: np.random.Generator,
    lengths: tuple[int, ...],
    d: int,
    q: int,
    order: int,
    balanced: bool,
    fix: bool,
) -> tuple[np.ndarray, GPDMProblem]:
    n = sum(lengths)
    y = rng.standard_normal((n, d))
    y -= y.mean(axis=0)
    problem = GPDMProblem(
        y=y,
        lengths=lengths,
        n_latent=q,
        order=order,
        w=rng.uniform(0.5, 2.0, d),
        balance=d / q if balanced else 1.0,
        fix_rbf_variance=fix,
    )
    params = pack_params(
        rng.standard_normal((n, q)), rng.uniform(0.3, 3.0, 3), rng.uniform(0.3, 3.0, 4)
    )
    return params, problem


def _central_differences(params: np.ndarray, problem: GPDMProblem, h: float = 1e-6) -> np.ndarray:
    num = np.empty_like(params)
    for i in range(params.size):
        step = np.zeros_like(params)
        step[i] = h
        hi = neg_log_posterior(params + step, problem)[0]
        lo = neg_log_posterior(params - step, problem)[0]
        num[i] = (hi - lo) / (2 * h)
    return num


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


# --------------------------------------------------------------------------- gradient


@pytest.mark.parametrize(
    ("lengths", "d", "q", "order", "balanced", "fix"),
    [
        ((15,), 5, 3, 1, False, False),
        ((16,), 4, 2, 2, False, False),
        ((12,), 6, 3, 2, True, False),
        ((14,), 5, 3, 1, True, True),
        ((8, 9), 4, 2, 1, False, True),
        ((7, 6, 7), 5, 3, 2, False, True),
        ((9, 11), 6, 2, 2, True, False),
        ((10, 10), 4, 3, 1, True, False),
    ],
)
def test_gradient_matches_central_differences(
    lengths: tuple[int, ...], d: int, q: int, order: int, balanced: bool, fix: bool
) -> None:
    rng = np.random.default_rng(sum(lengths) * 31 + d * 7 + q + order)
    params, problem = _random_problem(rng, lengths, d, q, order, balanced, fix)
    _, grad = neg_log_posterior(params, problem)
    num = _central_differences(params, problem)
    nq = sum(lengths) * q
    assert _rel_err(grad[:nq], num[:nq]) < 1e-5
    assert _rel_err(grad[nq + 3 :], num[nq + 3 :]) < 1e-5  # ln alpha
    free = [0, 2] if fix else [0, 1, 2]
    lb = slice(nq, nq + 3)
    assert _rel_err(grad[lb][free], num[lb][free]) < 1e-5  # ln beta
    if fix:
        assert grad[nq + 1] == 0.0
        assert abs(num[nq + 1]) > 1e-3  # the held variance does have a slope


@pytest.mark.parametrize("order", [1, 2])
def test_back_constrained_gradient_matches_central_differences(order: int) -> None:
    rng = np.random.default_rng(20 + order)
    params, problem = _random_problem(rng, (9, 8), 5, 2, order, False, True)
    k_bc = pose_kernel(problem.y, problem.y[::2], 0.3)  # 17 poses, 9 centres
    p = np.concatenate([rng.standard_normal(9 * 2), params[17 * 2 :]])
    value, grad = back_constrained_objective(p, problem, k_bc)
    x = (k_bc @ p[:18].reshape(9, 2)).ravel()
    assert value == pytest.approx(
        neg_log_posterior(np.concatenate([x, p[18:]]), problem)[0], rel=1e-12
    )
    num = np.empty_like(p)
    for i in range(p.size):
        step = np.zeros_like(p)
        step[i] = 1e-6
        hi = back_constrained_objective(p + step, problem, k_bc)[0]
        lo = back_constrained_objective(p - step, problem, k_bc)[0]
        num[i] = (hi - lo) / 2e-6
    assert _rel_err(grad[:18], num[:18]) < 1e-5
    hyper = [18, 20, 21, 22, 23, 24]  # all but the held RBF variance (index 19)
    assert _rel_err(grad[hyper], num[hyper]) < 1e-5
    assert grad[19] == 0.0


def test_gradient_of_clipped_hyperparameter_is_zero_and_value_uses_the_bound() -> None:
    rng = np.random.default_rng(3)
    params, problem = _random_problem(rng, (12,), 4, 2, 2, False, False)
    nq = 24
    inside = params.copy()
    inside[nq + 6] = math.log(HYPER_MAX)
    outside = params.copy()
    outside[nq + 6] = math.log(HYPER_MAX) + 2.0
    f_in, _ = neg_log_posterior(inside, problem)
    f_out, g_out = neg_log_posterior(outside, problem)
    assert f_out == pytest.approx(f_in, rel=1e-12)
    assert g_out[nq + 6] == 0.0
    _, _, alpha = unpack_params(outside, 12, 2)
    assert alpha[3] == pytest.approx(HYPER_MAX)


# --------------------------------------------------------------------------- objective


def _direct_dynamics(x: np.ndarray, lengths: list[int], order: int, alpha: np.ndarray, lam: float):
    """Dynamics term from pairs built sequence by sequence, with a dense solve."""
    ins, outs, starts = [], [], []
    pos = 0
    for t in lengths:
        seq = x[pos : pos + t]
        if order == 1:
            ins.append(seq[:-1])
            outs.append(seq[1:])
        else:
            ins.append(np.hstack([seq[1:-1], seq[:-2]]))
            outs.append(seq[2:] - seq[1:-1])
        starts.append(seq)
        pos += t
    xin, xout = np.vstack(ins), np.vstack(outs)
    q = x.shape[1]
    k = linear_rbf(xin, None, alpha) + np.eye(len(xin)) / alpha[3]
    _, logdet = np.linalg.slogdet(k)
    fit = np.sum(xout * np.linalg.solve(k, xout))
    inner = 0.5 * q * len(xin) * LOG_2PI + 0.5 * q * logdet + 0.5 * fit
    for seq in starts:
        inner += 0.5 * q * LOG_2PI + 0.5 * seq[0] @ seq[0]
        if order == 2:
            dx = seq[1] - seq[0]
            inner += 0.5 * q * LOG_2PI + 0.5 * dx @ dx
    return lam * inner


@pytest.mark.parametrize("order", [1, 2])
def test_dynamics_pairs_never_cross_a_sequence_boundary(order: int) -> None:
    rng = np.random.default_rng(order)
    lengths = [6, 9, 5]
    x = rng.standard_normal((sum(lengths), 3))
    xin, xout = dynamics_io(x, lengths, order)
    parts = []
    pos = 0
    for t in lengths:
        parts.append(dynamics_io(x[pos : pos + t], [t], order))
        pos += t
    assert np.array_equal(xin, np.vstack([p[0] for p in parts]))
    assert np.array_equal(xout, np.vstack([p[1] for p in parts]))
    assert len(xin) == sum(lengths) - order * len(lengths)
    # Concatenated as one sequence there would be pairs across the joins.
    xin_joined, _ = dynamics_io(x, [sum(lengths)], order)
    assert len(xin_joined) == len(xin) + order * (len(lengths) - 1)


@pytest.mark.parametrize(("order", "balanced"), [(1, False), (2, False), (2, True)])
def test_objective_terms_match_a_direct_computation(order: int, balanced: bool) -> None:
    rng = np.random.default_rng(10 + order)
    lengths = (9, 7)
    params, problem = _random_problem(rng, lengths, 5, 3, order, balanced, True)
    n, d, q = 16, 5, 3
    x, beta, alpha = unpack_params(params, n, q)
    terms = objective_terms(params, problem)

    ky = rbf(x, None, beta) + np.eye(n) / beta[2]
    yw = problem.y * problem.w
    _, logdet = np.linalg.slogdet(ky)
    w, kappa = problem.w, problem.kappa
    rec = (
        0.5 * d * n * LOG_2PI
        + 0.5 * d * logdet
        + 0.5 * np.sum(yw * np.linalg.solve(ky, yw))
        - n * np.sum(np.log(w))
        - d * math.log(2)
        + 0.5 * d * math.log(2 * math.pi * kappa**2)
        + 0.5 * np.sum(w**2) / kappa**2
    )
    lam = d / q if balanced else 1.0
    dyn = _direct_dynamics(x, list(lengths), order, alpha, lam)
    prior = np.sum(np.log(beta)) + np.sum(np.log(alpha))
    assert terms["reconstruction"] == pytest.approx(rec, rel=1e-10)
    assert terms["dynamics"] == pytest.approx(dyn, rel=1e-10)
    assert terms["prior"] == pytest.approx(prior, rel=1e-12)
    assert terms["total"] == pytest.approx(rec + dyn + prior, rel=1e-10)
    assert neg_log_posterior(params, problem)[0] == pytest.approx(terms["total"], rel=1e-12)


def test_moving_one_sequence_changes_the_dynamics_only_through_the_shared_kernel() -> None:
    # With the RBF and linear parts switched off (alpha_1 = alpha_3 = 1e-6) K_X is
    # almost diagonal, so the dynamics term must split into per-sequence sums.
    rng = np.random.default_rng(5)
    lengths = [8, 10]
    x = rng.standard_normal((18, 2))
    alpha = np.array([HYPER_MIN, 1.0, HYPER_MIN, 4.0])
    joint = _direct_dynamics(x, lengths, 2, alpha, 1.0)
    y = rng.standard_normal((18, 3))
    y -= y.mean(axis=0)
    problem = GPDMProblem(y=y, lengths=tuple(lengths), n_latent=2, order=2, fix_rbf_variance=True)
    params = pack_params(x, [1.0, 1.0, math.e], alpha)
    ours = objective_terms(params, problem)["dynamics"]
    split = _direct_dynamics(x[:8], [8], 2, alpha, 1.0) + _direct_dynamics(
        x[8:], [10], 2, alpha, 1.0
    )
    assert ours == pytest.approx(joint, rel=1e-10)
    assert ours == pytest.approx(split, rel=1e-5)


def test_optimal_w_is_the_closed_form_minimiser() -> None:
    rng = np.random.default_rng(7)
    params, problem = _random_problem(rng, (14,), 5, 3, 2, False, True)
    x, beta, _ = unpack_params(params, 14, 3)
    w = optimal_w(params, problem)
    ky = rbf(x, None, beta) + np.eye(14) / beta[2]
    quad = np.einsum("nd,nd->d", problem.y, np.linalg.solve(ky, problem.y))
    assert np.allclose(w, np.sqrt(14 / (quad + 1 / problem.kappa**2)), rtol=1e-10)
    best = neg_log_posterior(params, problem.with_w(w))[0]
    for factor in (0.98, 1.02):
        for k in range(5):
            other = w.copy()
            other[k] *= factor
            assert neg_log_posterior(params, problem.with_w(other))[0] > best


# --------------------------------------------------------------------------- numerics


def test_cholesky_adds_jitter_to_a_singular_matrix() -> None:
    x = np.repeat(np.linspace(0, 1, 6)[:, None], 2, axis=0)  # every frame twice
    k = rbf(x, None, np.array([1.0, 1.0, 1.0]))  # no noise: exactly singular
    u, jitter = cholesky_upper(k)
    assert jitter > 0
    assert np.allclose(u.T @ u, k + jitter * np.eye(len(k)), atol=1e-10)
    with pytest.raises(KernelMatrixError):
        cholesky_upper(np.full((3, 3), np.nan))


def test_objective_survives_a_near_singular_dynamics_kernel() -> None:
    rng = np.random.default_rng(11)
    base = rng.standard_normal((6, 2)) * 1e3
    x = np.repeat(base, 3, axis=0)  # frames repeated: K_X nearly rank deficient
    y = rng.standard_normal((18, 4))
    y -= y.mean(axis=0)
    problem = GPDMProblem(y=y, lengths=(18,), n_latent=2, order=2)
    params = pack_params(x, [1.0, 1.0, math.e], [HYPER_MAX, HYPER_MIN, HYPER_MAX, HYPER_MAX])
    terms = objective_terms(params, problem)
    assert terms["jitter_x"] > 0
    value, grad = neg_log_posterior(params, problem)
    assert math.isfinite(value)
    assert np.all(np.isfinite(grad))
