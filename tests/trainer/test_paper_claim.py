"""The paper's experiment on real CMU files: per-file GPDMs, invariants, nearest motions.

The paper (section IV) claims that the distance between motions of one kind
is clearly smaller than between kinds: each motion's nearest other motion is
of its own class. Measured here on every walk, kick and golf swing of the
shared CMU sample with the paper's settings (3-D latent, Linear+RBF dynamics,
100 rounds, 40 Hz), the claim holds for all seven golf swings and for the
walks of subjects 02, 16 and 35; it fails for subject 05's long walk with
turns and for the four soccer kicks, whose trials include the run-up (their
nearest motions are walks). 35_01's margin is small (its nearest walk is
1.26x nearer than its nearest non-walk), so this test asserts the claim on the
swings and on the walks of subjects 02 and 16, where it holds by a factor of 2
or more.
"""

from __future__ import annotations

import numpy as np
import pytest

from motiond.trainer.describe import LatentSettings, describe

WALKS = [
    "16/16_15",
    "16/16_16",
    "16/16_21",
    "16/16_22",
    "16/16_31",
    "35/35_01",
    "02/02_01",
    "05/05_01",
]
KICKS = ["10/10_01", "10/10_02", "10/10_05", "10/10_06"]
GOLF = [f"64/64_0{i}" for i in range(1, 8)]
HOLDS = {"16_15", "16_16", "16_21", "16_22", "16_31", "02_01"} | {g.split("/")[1] for g in GOLF}


@pytest.fixture(scope="module")
def description(cmu_dir):
    paths = [cmu_dir / f"{name}.amc" for name in WALKS + KICKS + GOLF]
    labels = {
        p.resolve(): label
        for p, label in zip(paths, ["walk"] * 8 + ["kick"] * 4 + ["golf"] * 7, strict=True)
    }
    return describe(paths, labels=labels, latent=LatentSettings(), n_jobs=2)


def test_every_file_got_its_own_gpdm(description) -> None:
    assert description.latent_method == "gpdm3"
    assert len(description.motions) == 19
    for m in description.motions:
        assert m.latent.shape == ((m.n_frames - 1) // 3 + 1, 3)
        assert np.all(m.invariants[:3] > 0)


def test_nearest_other_motion_is_of_the_same_class_where_the_paper_holds(description) -> None:
    names = [m.name for m in description.motions]
    same = description.same_class_nearest()
    assert same is not None
    held = {n for n, ok in zip(names, same, strict=True) if ok}
    assert held >= HOLDS, f"the claim no longer holds for {sorted(HOLDS - held)}"


def test_swings_are_closer_to_each_other_than_to_any_walk_or_kick(description) -> None:
    labels = np.array([m.label for m in description.motions])
    d = description.distances
    golf = labels == "golf"
    within = d[np.ix_(golf, golf)][~np.eye(golf.sum(), dtype=bool)]
    between = d[np.ix_(golf, ~golf)]
    # A tight cluster: the swings' mean mutual distance is below every swing-to-other distance.
    assert within.mean() < between.min()
