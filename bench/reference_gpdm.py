"""The reference GPDM code's data preparation, for comparisons with it only.

Imported by ``bench/bench_gpdm.py`` (run from the repository root, so this
folder is on ``sys.path``) and by tests/trainer/test_gpdm.py (pytest puts
``bench/`` on its path, see pyproject.toml).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from motiond.errors import SpecError

__all__ = ["reference_poses"]


def reference_poses(frames: np.ndarray, channels: Sequence[str], step: int = 4) -> np.ndarray:
    """Poses prepared the way the reference code's ``loadMocapData`` prepares CMU AMC data.

    For the comparison with the reference only (``bench_gpdm.py`` and the
    regression test in tests/trainer/test_gpdm.py); production uses
    :mod:`motiond.models.preprocess`:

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
