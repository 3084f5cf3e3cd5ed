"""Tests of the scaled-conjugate-gradient minimiser."""

from __future__ import annotations

import numpy as np

from motiond.trainer.scg import scg


def test_scg_minimises_a_quadratic() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((8, 8))
    h = a @ a.T + 0.5 * np.eye(8)
    b = rng.standard_normal(8)

    def fun(v: np.ndarray) -> tuple[float, np.ndarray]:
        return 0.5 * v @ h @ v - b @ v, h @ v - b

    res = scg(fun, np.zeros(8), n_iter=200, tol_x=1e-12, tol_f=1e-14)
    assert np.allclose(res.x, np.linalg.solve(h, b), atol=1e-6)
    assert res.converged
