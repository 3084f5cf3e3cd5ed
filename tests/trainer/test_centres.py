"""Fewer back-constraint centres (``motiond.trainer.centres``) on synthetic motions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motiond.errors import ConfigError, NotFittedError
from motiond.trainer.centres import pivoted_cholesky_order, reduce_centres, reduce_reconstruction
from motiond.trainer.gpdm import GPDM, fit_costs
from motiond.trainer.kernels import pose_kernel


def _motion(n: int, d: int = 8, seed: int = 0, phase: float = 0.0) -> np.ndarray:
    """A smooth periodic pose sequence with a little noise (T=n, D=d)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6 * np.pi, n) + phase
    cols = [np.sin(t * (1 + k % 3) + k) * (1 + k) for k in range(d)]
    return np.column_stack(cols) + 0.05 * rng.standard_normal((n, d))


@pytest.fixture(scope="module")
def fitted() -> tuple[GPDM, np.ndarray]:
    """A short GPDM fit on 120 poses, and poses of the same motion it never saw."""
    model = GPDM(n_rounds=2, log_every=0, bc_width_scale=0.25).fit(_motion(120))
    other = _motion(300, seed=1, phase=0.3)
    return model, other


@given(
    n=st.integers(3, 25),
    rank=st.integers(1, 6),
    seed=st.integers(0, 2**16),
)
@settings(max_examples=60, deadline=None)
def test_pivoted_cholesky_stops_at_the_rank_and_never_repeats(n: int, rank: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    factor = rng.standard_normal((n, rank))
    k = factor @ factor.T
    order = pivoted_cholesky_order(k, n)
    r = np.linalg.matrix_rank(k)
    assert len(set(order.tolist())) == order.size
    assert order.size == r
    assert order[0] == int(np.argmax(k.diagonal()))
    # The picked columns span the matrix: projecting onto them reproduces it.
    cols = k[:, order]
    coef = np.linalg.lstsq(cols, k, rcond=None)[0]
    np.testing.assert_allclose(cols @ coef, k, atol=1e-8 * np.abs(k).max())
    assert pivoted_cholesky_order(k, 1).tolist() == order[:1].tolist()


def test_pivoted_cholesky_refuses_a_non_square_matrix() -> None:
    with pytest.raises(ValueError, match="square"):
        pivoted_cholesky_order(np.ones((3, 4)), 2)


def test_a_model_within_the_budget_is_returned_as_it_is(fitted: tuple[GPDM, np.ndarray]) -> None:
    model, other = fitted
    same, report = reduce_centres(model, other, 500)
    assert same is model
    assert (report.centres_before, report.centres_after, report.rms_error) == (120, 120, 0.0)


def test_reduced_projection_is_close_and_the_original_unchanged(
    fitted: tuple[GPDM, np.ndarray],
) -> None:
    model, other = fitted
    before = model.bc_centres_.copy(), model.bc_weights_.copy()
    poses = np.vstack([model.bc_centres_ + model.mean_, other])
    reduced, report = reduce_centres(model, poses, 40)
    assert reduced is not model
    np.testing.assert_array_equal(model.bc_centres_, before[0])
    np.testing.assert_array_equal(model.bc_weights_, before[1])
    assert reduced.bc_centres_.shape == (40, model.bc_centres_.shape[1])
    assert reduced.bc_weights_.shape == (40, model.X_.shape[1])
    # A subset of the training poses, each kept once.
    rows = {r.tobytes() for r in model.bc_centres_}
    assert all(r.tobytes() in rows for r in reduced.bc_centres_)
    assert len({r.tobytes() for r in reduced.bc_centres_}) == 40
    # The report is what the reduced map does on the poses it was fitted to.
    full, mine = model.project(poses), reduced.project(poses)
    scale = full.std()
    err = np.abs(mine - full)
    assert err.max() <= report.max_error * scale * (1 + 1e-9) + 1e-12
    np.testing.assert_allclose(np.sqrt(np.mean(err**2)) / scale, report.rms_error, rtol=1e-9)
    assert report.rms_error < 0.05
    # Fitted latents: the training poses keep (nearly) their latent points.
    np.testing.assert_allclose(
        reduced.project(model.bc_centres_ + model.mean_),
        model.X_,
        atol=0.1 * np.abs(model.X_).max(),
    )


def test_more_centres_never_fit_worse(fitted: tuple[GPDM, np.ndarray]) -> None:
    model, other = fitted
    poses = np.vstack([model.bc_centres_ + model.mean_, other])
    errors = [reduce_centres(model, poses, m)[1].rms_error for m in (5, 10, 20, 40, 80)]
    # Nested centre sets (greedy pivots) and one least-squares fit each.
    assert all(b <= a * (1 + 1e-6) + 1e-12 for a, b in itertools.pairwise(errors))
    assert errors[-1] < errors[0]


def test_kernel_of_kept_centres_is_well_conditioned(fitted: tuple[GPDM, np.ndarray]) -> None:
    model, other = fitted
    reduced, _ = reduce_centres(model, other, 30)
    k = pose_kernel(reduced.bc_centres_, None, reduced.bc_inverse_width_)
    assert np.linalg.cond(k) < 1e12


def test_bad_arguments_say_what_was_expected(fitted: tuple[GPDM, np.ndarray]) -> None:
    model, other = fitted
    with pytest.raises(ConfigError, match="positive integer"):
        reduce_centres(model, other, 0)
    with pytest.raises(ConfigError, match=r"\(P, 8\)"):
        reduce_centres(model, other[:, :5], 10)
    with pytest.raises(ConfigError, match="at least as many poses"):
        reduce_centres(model, other[:20], 50)
    with pytest.raises(NotFittedError):
        reduce_centres(GPDM(), other, 10)


def test_reduced_reconstruction_is_close_and_the_original_unchanged(
    fitted: tuple[GPDM, np.ndarray],
) -> None:
    model, other = fitted
    poses = np.vstack([model.bc_centres_ + model.mean_, other])
    before = model.rec_weights_.copy()
    costs = fit_costs(model, other)
    assert model.rec_centres_ is model.X_
    reduced, rep = reduce_reconstruction(model, poses, 20)
    assert rep.centres_before == 120
    assert rep.centres_after == 20
    assert 0 < rep.rms_error <= rep.max_error
    assert reduced.rec_centres_.shape == (20, model.X_.shape[1])
    assert reduced.rec_weights_.shape == (20, 8)
    # The kept centres are fitted latent points; the projection and X_ are untouched.
    assert all(any(np.array_equal(c, x) for x in model.X_) for c in reduced.rec_centres_)
    assert reduced.X_ is model.X_
    assert reduced.bc_weights_ is model.bc_weights_
    np.testing.assert_array_equal(model.rec_weights_, before)
    np.testing.assert_array_equal(fit_costs(model, other), costs)
    # fit_costs runs the reduced GP mean, close to the full one on the fitting poses.
    np.testing.assert_array_equal(
        fit_costs(reduced, other), reduced.reconstruction_cost(other, reduced.project(other))
    )
    rel = np.abs(fit_costs(reduced, other) - costs) / costs
    assert np.median(rel) < 0.05, np.median(rel)
    # Nested centre sets: more of them never fit worse.
    errors = [reduce_reconstruction(model, poses, m)[1].rms_error for m in (4, 8, 16, 32)]
    assert all(b <= a * (1 + 1e-6) + 1e-12 for a, b in itertools.pairwise(errors))
    assert reduce_reconstruction(model, poses, 120)[0] is model
    with pytest.raises(ConfigError, match="positive integer"):
        reduce_reconstruction(model, poses, 0)
    with pytest.raises(ConfigError, match="at least as many poses"):
        reduce_reconstruction(model, poses[:10], 20)
    with pytest.raises(NotFittedError):
        reduce_reconstruction(GPDM(), poses, 10)
