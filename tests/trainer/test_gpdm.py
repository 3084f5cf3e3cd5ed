"""Tests of the GPDM estimator: fitting, projection, interruption, real data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from reference_gpdm import reference_poses

from motiond.errors import NotFittedError, SpecError
from motiond.trainer import gpdm, gpdm_objective
from motiond.trainer.gpdm import GPDM
from motiond.trainer.gpdm_objective import HYPER_MAX, HYPER_MIN, neg_log_posterior
from motiond.trainer.kernels import pose_kernel


def _smooth_motion(n: int = 40, d: int = 6, seed: int = 0, phase: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, n) + phase
    cols = [np.sin(t * (1 + k % 3) + k) * (1 + k) for k in range(d)]
    return np.column_stack(cols) + 0.05 * rng.standard_normal((n, d))


def test_fit_on_duplicated_frames_finishes_with_finite_objective() -> None:
    y = np.repeat(_smooth_motion(15, 5), 2, axis=0)
    model = GPDM(n_rounds=10).fit(y)
    assert math.isfinite(model.objective_)
    assert np.all(np.isfinite(model.X_))


# --------------------------------------------------------------------------- fitting


def test_fit_decreases_the_objective_every_round_and_keeps_hyperparameters_in_range() -> None:
    y = _smooth_motion()
    model = GPDM(n_rounds=15, balanced=True).fit(y)
    hist = np.array(model.history_)
    assert len(hist) == 15 == model.n_rounds_
    assert np.all(np.diff(hist) <= 1e-9 * np.abs(hist[1:]))
    assert hist[-1] < hist[0] - 1.0
    assert model.objective_ == hist[-1]
    for value in (*model.beta_, *model.alpha_):
        assert HYPER_MIN <= value <= HYPER_MAX
    assert model.beta_[1] == 1.0  # held RBF variance
    assert model.X_.shape == (40, 3)
    assert model.w_.shape == (6,)
    assert np.allclose(model.mean_, y.mean(axis=0))
    assert model.n_iter_ == 150
    assert not model.interrupted_
    # The stored objective is the objective of the stored state.
    assert neg_log_posterior(model.params_, model.problem_)[0] == pytest.approx(
        model.objective_, rel=1e-12
    )


def test_fit_starts_from_the_pca_latents() -> None:
    from motiond.trainer.pca import PCALatent

    y = _smooth_motion()
    model = GPDM(n_rounds=0, back_constraint=False).fit(y)
    assert np.allclose(model.X_, PCALatent(3).fit_transform(y - y.mean(axis=0)))
    assert model.n_rounds_ == 0


def test_fit_is_deterministic() -> None:
    y = _smooth_motion(seed=4)
    first = GPDM(n_rounds=8).fit(y)
    second = GPDM(n_rounds=8).fit(y)
    assert np.array_equal(first.X_, second.X_)
    assert first.objective_ == second.objective_
    r1 = GPDM(n_rounds=4, init="random", seed=3).fit(y)
    r2 = GPDM(n_rounds=4, init="random", seed=3).fit(y)
    r3 = GPDM(n_rounds=4, init="random", seed=4).fit(y)
    assert np.array_equal(r1.X_, r2.X_)
    assert not np.array_equal(r1.X_, r3.X_)


@pytest.mark.parametrize("kwargs", [{"optimizer": "lbfgsb"}, {"warm_start": True}])
def test_other_optimiser_settings_also_descend(kwargs: dict[str, object]) -> None:
    y = _smooth_motion(seed=2)
    model = GPDM(n_rounds=6, **kwargs).fit(y)  # type: ignore[arg-type]
    hist = np.array(model.history_)
    assert np.all(np.diff(hist) <= 1e-9 * np.abs(hist[1:]))
    start = GPDM(n_rounds=0).fit(y)
    assert model.objective_ < start.objective_ - 1.0


def test_rtol_stops_the_rounds_once_the_objective_stops_moving() -> None:
    y = _smooth_motion(seed=5)
    full = GPDM(n_rounds=30, tol=0.0).fit(y)
    hist = np.array(full.history_)
    rtol = 1e-2
    # The first round r (> RTOL_ROUNDS) whose last RTOL_ROUNDS rounds gained < rtol |E| each.
    window = gpdm.RTOL_ROUNDS
    slow = [
        r
        for r in range(window + 1, len(hist) + 1)
        if hist[r - 1 - window] - hist[r - 1] < rtol * window * abs(hist[r - 1])
    ]
    assert slow, "the test needs a fit whose objective flattens within 30 rounds"
    stopped = GPDM(n_rounds=30, tol=0.0, rtol=rtol).fit(y)
    assert stopped.converged_
    assert stopped.n_rounds_ == slow[0] < 30
    assert stopped.history_ == full.history_[: slow[0]]
    assert not full.converged_
    with pytest.raises(SpecError, match="rtol"):
        GPDM(rtol=-1.0).fit(y)


def test_several_sequences_share_one_latent_space() -> None:
    seqs = [_smooth_motion(20, 5, seed=1), _smooth_motion(25, 5, seed=2, phase=1.0)]
    model = GPDM(n_rounds=5, dynamics_order=1).fit(seqs)
    assert model.X_.shape == (45, 3)
    assert list(model.segments_) == [0, 20]
    assert list(model.lengths_) == [20, 25]
    assert np.array_equal(model.latent_for(1), model.X_[20:])
    assert np.array_equal(model.latent_for(-2), model.X_[:20])
    with pytest.raises(SpecError):
        model.latent_for(2)


def test_reconstruct_follows_the_training_poses() -> None:
    y = _smooth_motion()
    model = GPDM(n_rounds=20).fit(y)
    rec = model.reconstruct(model.X_)
    resid = np.mean((rec - y) ** 2) / np.mean((y - y.mean(axis=0)) ** 2)
    assert resid < 0.05


def test_back_constrained_fit_projects_training_poses_exactly() -> None:
    y = _smooth_motion(seed=12)
    model = GPDM(n_rounds=8, back_constraint=True).fit(y)
    hist = np.array(model.history_)
    assert np.all(np.diff(hist) <= 1e-9 * np.abs(hist[1:]))
    assert np.allclose(model.project(y), model.X_, rtol=0, atol=1e-10)
    k_bc = pose_kernel(y - y.mean(axis=0), None, model.bc_inverse_width_)
    assert np.allclose(k_bc @ model.bc_weights_, model.X_, atol=1e-10)
    assert neg_log_posterior(model.params_, model.problem_)[0] == pytest.approx(
        model.objective_, rel=1e-12
    )


def test_free_gpdm_projection_is_a_kernel_regression_onto_the_latents() -> None:
    y = _smooth_motion(seed=13)
    model = GPDM(n_rounds=8, back_constraint=False, bc_ridge=1e-6).fit(y)
    err = np.abs(model.project(y) - model.X_).max() / np.abs(model.X_).max()
    assert err < 0.05
    # New poses between training frames land between their latents.
    mid = 0.5 * (y[10] + y[11])
    x_mid = model.project(mid[None, :])[0]
    assert np.linalg.norm(x_mid - 0.5 * (model.X_[10] + model.X_[11])) < 0.5 * np.linalg.norm(
        model.X_[10] - model.X_[20]
    )
    with pytest.raises(SpecError):
        model.project(y[:, :3])


def test_interrupt_from_the_callback_keeps_the_last_round() -> None:
    y = _smooth_motion(seed=6)
    seen: list[int] = []

    def stop_at_three(info: gpdm.RoundInfo) -> None:
        seen.append(info.round)
        if info.round == 3:
            raise KeyboardInterrupt

    model = GPDM(n_rounds=10, callback=stop_at_three).fit(y)
    assert model.interrupted_
    assert seen == [1, 2, 3]
    assert model.n_rounds_ == 3
    assert model.objective_ == model.history_[-1]
    clean = GPDM(n_rounds=3).fit(y)
    assert np.array_equal(model.X_, clean.X_)


def test_interrupt_inside_a_round_keeps_the_best_point_seen(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    y = _smooth_motion(seed=8)
    start = GPDM(n_rounds=0).fit(y).objective_
    calls = {"n": 0}
    real = gpdm_objective._evaluate

    def flaky(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 70:  # in the middle of the fourth round
            raise KeyboardInterrupt
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(gpdm_objective, "_evaluate", flaky)
    model = GPDM(n_rounds=10).fit(y)
    monkeypatch.undo()
    assert model.interrupted_
    assert model.n_rounds_ == 3
    assert model.objective_ <= model.history_[-1]
    assert model.objective_ < start
    value, _ = neg_log_posterior(model.params_, model.problem_)
    assert value == pytest.approx(model.objective_, rel=1e-12)


def test_progress_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    y = _smooth_motion(seed=9)
    with caplog.at_level("INFO", logger="motiond.trainer.gpdm"):
        GPDM(n_rounds=4, log_every=2).fit(y)
    rounds = [r.getMessage() for r in caplog.records if "round" in r.getMessage()]
    assert any("round 2/4 objective" in m for m in rounds)
    assert any("round 4/4 objective" in m for m in rounds)


# --------------------------------------------------------------------------- validation


def test_invalid_inputs_are_rejected() -> None:
    y = _smooth_motion()
    with pytest.raises(SpecError):
        GPDM().fit(y[:, 0])
    with pytest.raises(SpecError):
        GPDM().fit([y, y[:, :4]])
    with pytest.raises(SpecError):
        GPDM(dynamics_order=2, n_rounds=1).fit([y, y[:2]])
    with pytest.raises(SpecError):
        GPDM(n_latent=7).fit(y)
    with pytest.raises(SpecError):
        GPDM(optimizer="adam").fit(y)  # type: ignore[arg-type]
    with pytest.raises(SpecError):
        GPDM().fit(np.where(np.arange(6) == 2, np.nan, y))
    with pytest.raises(NotFittedError):
        GPDM().latent_for(0)


# --------------------------------------------------------------------------- warm start


def _subjects(n_subjects: int = 4, n: int = 24) -> list[np.ndarray]:
    """One motion performed by several "subjects": shifted in phase, scaled, own noise."""
    return [
        _smooth_motion(n, 6, seed=s, phase=0.1 * s) * (1.0 + 0.05 * s) for s in range(n_subjects)
    ]


def test_warm_start_on_its_own_data_starts_at_its_objective() -> None:
    seqs = _subjects()
    init = GPDM(n_rounds=12).fit(seqs)
    start = GPDM(n_rounds=0).fit(seqs, init=init)
    # Back-constrained: the least-squares A reproduces init's latents, hence its objective.
    assert np.allclose(start.X_, init.X_, atol=1e-8)
    assert start.objective_ == pytest.approx(init.objective_, rel=1e-9)
    assert np.array_equal(start.beta_, init.beta_)
    assert np.array_equal(start.alpha_, init.alpha_)
    assert np.array_equal(start.w_, init.w_)
    # The rounds go on from there: never above init's objective.
    more = GPDM(n_rounds=3).fit(seqs, init=init)
    assert more.objective_ <= init.objective_ + 1e-9 * abs(init.objective_)
    assert more.history_[0] < init.objective_


def test_free_warm_start_starts_from_the_projection() -> None:
    seqs = _subjects()
    init = GPDM(n_rounds=3, back_constraint=False).fit(seqs)
    start = GPDM(n_rounds=0, back_constraint=False).fit(seqs[1:], init=init)
    assert np.array_equal(start.X_, init.project(np.vstack(seqs[1:])))
    assert np.array_equal(start.alpha_, init.alpha_)


def test_warm_start_on_a_subset_reaches_a_cold_fit_in_few_rounds() -> None:
    seqs = _subjects()
    init = GPDM(n_rounds=30).fit(seqs)
    held_out = seqs[1:]  # one subject removed, as in cross-fitting
    cold = GPDM(n_rounds=30).fit(held_out)
    warm = GPDM(n_rounds=8).fit(held_out, init=init)
    again = GPDM(n_rounds=8).fit(held_out, init=init)
    assert warm.objective_ <= cold.objective_
    assert warm.objective_ < warm.history_[0]
    assert np.array_equal(warm.X_, again.X_)  # deterministic
    assert warm.X_.shape == (72, 3)
    assert np.allclose(warm.mean_, np.vstack(held_out).mean(axis=0))


def test_warm_start_needs_a_fitted_gpdm_of_the_same_kind() -> None:
    seqs = _subjects(2)
    init = GPDM(n_rounds=1).fit(seqs)
    with pytest.raises(NotFittedError):
        GPDM().fit(seqs, init=GPDM())
    with pytest.raises(SpecError, match="D = 6"):
        GPDM().fit([s[:, :5] for s in seqs], init=init)
    with pytest.raises(SpecError, match="Q = 3"):
        GPDM(n_latent=2).fit(seqs, init=init)
    with pytest.raises(SpecError, match="dynamics_order=2 vs 1"):
        GPDM(dynamics_order=1).fit(seqs, init=init)
    with pytest.raises(SpecError, match="back_constraint"):
        GPDM(back_constraint=False).fit(seqs, init=init)
    with pytest.raises(SpecError, match="init must be a fitted GPDM"):
        GPDM().fit(seqs, init=object())  # type: ignore[arg-type]


def test_reference_poses_follow_the_reference_data_handling() -> None:
    channels = ["root.tx", "root.ty", "root.tz", "root.rx", "lhand.rx", "lfemur.rx", "rtoes.rx"]
    t = np.arange(13, dtype=float)
    frames = np.column_stack([t**2, 2 * t, -t, np.sin(t), t, 3 * t, t])
    y = reference_poses(frames, channels, step=4)
    kept = frames[::4][:, [0, 1, 2, 3, 5]]
    assert y.shape == (4, 5)
    assert np.array_equal(y[:, 3:], kept[:, 3:])
    diffs = np.diff(kept[:, :3], axis=0)
    assert np.array_equal(y[:3, :3], diffs)
    assert np.array_equal(y[3, :3], diffs[-1])


# --------------------------------------------------------------------------- real data


@pytest.mark.data
def test_cmu_35_01_reference_setting(cmu_dir: Path) -> None:
    from motiond.io.loader import load_motion

    motion = load_motion(cmu_dir / "35" / "35_01.amc")
    y = reference_poses(motion.frames, motion.channels, step=4)
    assert y.shape == (90, 50)
    # The reference fits X freely (no back-constraint).
    model = GPDM(
        n_latent=3, dynamics_order=2, n_rounds=100, iters_per_round=10, back_constraint=False
    ).fit(y)
    # The reference (Wang's code under Octave) reaches about -1423.4 here; ours lands
    # within about +-1 of it (the trajectory is sensitive to rounding). Generous guard:
    assert -1500.0 < model.objective_ < -1400.0
    assert model.n_iter_ == 1000
    assert model.n_fev_ <= 2100
    assert model.fit_seconds_ < 30.0  # the reference takes ~22 s; ours ~1 s
