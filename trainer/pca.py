"""The paper's PCA initialisation of a latent curve.

``X = Y' u(:, 1:q) diag(1 / sqrt(v(1:q)))``: the centred poses projected on
the leading principal axes and whitened, so each latent axis has unit
variance. The GPDM trainer starts from it; until then ``describe`` uses it as
the latent curve.
"""

from __future__ import annotations

import numpy as np

from motiond.errors import NotFittedError, SpecError
from motiond.types import FloatArray


class PCALatent:
    """Whitened principal-component latent space.

    Parameters
    ----------
    n_components : int
        Q, the latent dimensions (the paper: 3).

    Attributes
    ----------
    mean_ : (D,) float array
        Per-channel mean of the fitted poses (zero if they were centred).
    components_ : (D, Q) float array
        Leading eigenvectors of the covariance, largest eigenvalue first;
        each column's largest-magnitude entry is positive, so the result
        does not depend on the eigensolver's sign choice.
    eigenvalues_ : (Q,) float array
        Matching eigenvalues (variance along each axis, ``ddof=1``).
    """

    def __init__(self, n_components: int = 3) -> None:
        self.n_components = n_components

    def fit(self, poses: FloatArray) -> PCALatent:
        """Fit on ``poses : (T, D) float array``."""
        y = np.asarray(poses, dtype=np.float64)
        q = self.n_components
        if y.ndim != 2 or y.shape[0] < 2:
            raise SpecError(f"PCA needs a (T, D) array with T >= 2, got shape {y.shape}")
        if not 1 <= q <= min(y.shape):
            raise SpecError(
                f"n_components must be between 1 and min(T, D) = {min(y.shape)}, got {q}"
            )
        self.mean_ = y.mean(axis=0)
        centred = y - self.mean_
        # SVD of the centred data is the eigendecomposition of its covariance, more stably.
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        components = vt[:q].T
        flip = np.sign(components[np.abs(components).argmax(axis=0), np.arange(q)])
        self.components_ = components * flip
        self.eigenvalues_ = s[:q] ** 2 / (y.shape[0] - 1)
        if np.any(self.eigenvalues_ <= 1e-12 * max(self.eigenvalues_[0], 1e-300)):
            raise SpecError(
                f"the poses span fewer than {q} dimensions (eigenvalues {self.eigenvalues_}); "
                "use fewer latent dimensions or a longer motion"
            )
        return self

    def transform(self, poses: FloatArray) -> FloatArray:
        """Latent points ``(T, Q)`` of ``poses : (T, D)``."""
        if not hasattr(self, "components_"):
            raise NotFittedError("PCALatent is not fitted yet; call fit(poses) first")
        y = np.asarray(poses, dtype=np.float64)
        out: FloatArray = (y - self.mean_) @ self.components_ / np.sqrt(self.eigenvalues_)
        return out

    def fit_transform(self, poses: FloatArray) -> FloatArray:
        """Fit, then transform the same poses."""
        return self.fit(poses).transform(poses)
