"""Tests of projecting unseen frames: back-constraint, kernel regression, refinement.

The back-constraint's objective gradient is checked in ``test_gpdm_objective.py``
(``test_back_constrained_gradient_matches_central_differences``), and its
exact reproduction on synthetic data in ``test_gpdm.py``; these tests use real CMU
trials at 40 Hz: a walk of subject 16 fitted on 16_15, with 16_16 (same
subject, same class) held back.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from motiond.errors import SpecError
from motiond.io.loader import load_motion
from motiond.models.preprocess import Preprocessor
from motiond.trainer import gpdm
from motiond.trainer.gpdm import DEFAULT_BACK_CONSTRAINT, GPDM
from motiond.trainer.kernels import kernel_regression_weights, median_inverse_width, pose_kernel

# Fewer rounds than the default 100 keep the file fast; the bench uses 100.
ROUNDS = 20


Poses = tuple[np.ndarray, np.ndarray, np.ndarray]


def _poses(cmu_dir: Path, fit: str, held: str) -> Poses:
    """Training and held-back 40 Hz features of two trials (preprocessed by the first),
    and the mask of their angle channels (all but root height, velocities, yaw rate)."""
    subject = fit.split("_")[0]
    a = load_motion(cmu_dir / subject / f"{fit}.amc")
    b = load_motion(cmu_dir / subject / f"{held}.amc")
    spec = Preprocessor().fit(a)
    angles = np.array(
        [
            not (n.startswith(("root.t", "root.v")) or n == "root.yaw_rate")
            for n in spec.feature_names_
        ]
    )
    return spec.transform(a), spec.transform(b), angles


@pytest.fixture(scope="module")
def walk(cmu_dir: Path) -> Poses:
    return _poses(cmu_dir, "16_15", "16_16")


@pytest.fixture(scope="module")
def walk_models(walk: Poses) -> dict[str, GPDM]:
    y = walk[0]
    return {
        "default": GPDM(n_rounds=ROUNDS, log_every=0).fit(y),
        "kr": GPDM(n_rounds=ROUNDS, back_constraint=False, log_every=0).fit(y),
    }


def _mse(a: np.ndarray, b: np.ndarray, channels: np.ndarray) -> float:
    return float(np.mean((a - b)[:, channels] ** 2))


# --------------------------------------------------------------------------- back-constraint


@pytest.mark.data
def test_the_default_projection_is_the_back_constraint(walk_models: dict[str, GPDM]) -> None:
    assert DEFAULT_BACK_CONSTRAINT is True
    assert GPDM().back_constraint is True
    assert walk_models["default"].projection_ == "bc"
    assert walk_models["kr"].projection_ == "kr"


@pytest.mark.data
def test_back_constrained_projection_reproduces_the_training_latents(
    walk: Poses, walk_models: dict[str, GPDM]
) -> None:
    y = walk[0]
    model = walk_models["default"]
    assert np.abs(model.X_).max() > 0.1  # not a collapsed curve, so the check means something
    assert np.allclose(model.project(y), model.X_, rtol=0, atol=1e-10)
    # One frame at a time gives the same points (the daemon projects frame by frame).
    one = np.vstack([model.project(y[i : i + 1]) for i in range(0, len(y), 17)])
    assert np.allclose(one, model.X_[::17], rtol=0, atol=1e-10)
    # X_ is the kernel map of the centres: the map, not just the fitted points.
    k = pose_kernel(y - model.mean_, model.bc_centres_, model.bc_inverse_width_)
    assert np.allclose(k @ model.bc_weights_, model.X_, rtol=0, atol=1e-10)


# --------------------------------------------------------------------------- kernel regression


#: Stated tolerance of kernel regression on its own training poses, at the default
#: ridge (1e-3) and median-heuristic width: ``max |project(Y) - X_| / max |X_|``.
#: Measured 0.04-0.21 on the bench's CMU fits (bench/bench_projection.py).
KR_TOLERANCE = 0.3


@pytest.mark.data
def test_kernel_regression_reproduces_training_latents_within_the_stated_tolerance(
    walk: Poses, walk_models: dict[str, GPDM]
) -> None:
    y = walk[0]
    model = walk_models["kr"]
    err = np.abs(model.project(y) - model.X_).max() / np.abs(model.X_).max()
    assert 1e-6 < err < KR_TOLERANCE  # approximate, unlike the back-constraint
    expected = kernel_regression_weights(
        y - model.mean_, model.X_, model.bc_inverse_width_, model.bc_ridge
    )
    assert np.allclose(model.bc_weights_, expected, rtol=1e-10, atol=1e-12)
    assert model.bc_inverse_width_ == pytest.approx(median_inverse_width(y - model.mean_))


def test_kernel_regression_interpolates_as_the_ridge_vanishes() -> None:
    rng = np.random.default_rng(3)
    centres = rng.standard_normal((40, 8))
    latents = rng.standard_normal((40, 3))
    width = median_inverse_width(centres)
    k = pose_kernel(centres, None, width)
    errs = [
        float(np.abs(k @ kernel_regression_weights(centres, latents, width, r) - latents).max())
        for r in (1e-2, 1e-4, 1e-6, 1e-10)
    ]
    assert all(b < 0.1 * a for a, b in itertools.pairwise(errs))
    assert errs[-1] < 1e-6
    with pytest.raises(SpecError):
        kernel_regression_weights(centres, latents[:5], width, 1e-3)
    with pytest.raises(SpecError):
        kernel_regression_weights(centres, latents, width, -1.0)


# --------------------------------------------------------------------------- refinement


def test_refinement_gradient_matches_central_differences() -> None:
    rng = np.random.default_rng(5)
    t = np.linspace(0, 4 * np.pi, 30)
    y = np.column_stack([np.sin(t + k) * (1 + k) for k in range(5)])
    y += 0.05 * rng.standard_normal(y.shape)
    model = GPDM(n_rounds=3, log_every=0).fit(y)
    poses = y[::7] + 0.3 * rng.standard_normal((5, 5))
    x = model.project(poses) + 0.1 * rng.standard_normal((5, 3))
    target = (poses - model.mean_) * model.w_
    cost, grad, hess = gpdm._refine_terms(
        x, target, model.X_, model.beta_, model.rec_weights_ * model.w_
    )
    assert np.allclose(cost, model.reconstruction_cost(poses, x), rtol=1e-10)
    num = np.empty_like(grad)
    h = 1e-6
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        hi = model.reconstruction_cost(poses, x + step)
        lo = model.reconstruction_cost(poses, x - step)
        num[:, j] = (hi - lo) / (2 * h)
    assert np.linalg.norm(grad - num) < 1e-5 * np.linalg.norm(num)
    assert np.all(np.linalg.eigvalsh(hess) > -1e-10)  # Gauss-Newton: PSD


@pytest.mark.data
@pytest.mark.parametrize("method", ["kr", "default"])
def test_refinement_never_raises_the_cost_and_improves_held_back_reconstruction(
    walk: Poses, walk_models: dict[str, GPDM], method: str
) -> None:
    _, held, angles = walk
    model = walk_models[method]
    x0 = model.project(held)
    x1 = model.refine(held)
    c0, c1 = model.reconstruction_cost(held, x0), model.reconstruction_cost(held, x1)
    assert np.all(c1 <= c0)  # frame by frame
    assert c1.sum() < 0.95 * c0.sum()
    before = _mse(model.reconstruct(x0), held, angles)
    after = _mse(model.reconstruct(x1), held, angles)
    assert after < 0.9 * before  # measured about 0.72 (kr) and 0.76 (bc)
    assert np.array_equal(model.refine(held, x0, n_steps=0), x0)
    with pytest.raises(SpecError):
        model.refine(held, x0[:3])
    with pytest.raises(SpecError):
        model.refine(held[:, :7])


# --------------------------------------------------------------------------- held-back trials


@pytest.mark.data
@pytest.mark.parametrize(("fit", "held"), [("16_15", "16_16"), ("64_01", "64_02")])
def test_default_projection_of_a_held_back_trial_beats_the_mean_pose(
    cmu_dir: Path, fit: str, held: str
) -> None:
    y, y_held, angles = _poses(cmu_dir, fit, held)
    model = GPDM(n_rounds=ROUNDS, log_every=0).fit(y)
    rec = model.reconstruct(model.project(y_held))
    baseline = _mse(np.broadcast_to(model.mean_, y_held.shape), y_held, angles)
    # Generous: measured about 0.10 (walk) and 0.04 (golf) of the baseline.
    assert _mse(rec, y_held, angles) < 0.5 * baseline
