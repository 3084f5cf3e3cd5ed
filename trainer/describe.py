"""``motiond describe``: the paper's experiment on a handful of motion files.

For each file: preprocess (the paper's 50 DOFs at 40 Hz, centred on the file's
own mean), map it to a 3-D latent curve, and compute the curve's four moment
invariants (the paper's Table II). Then divide each invariant by its maximum
over the files and take Euclidean distances (Table III).

The latent curve of each file is a GPDM fitted on that file alone (3-D latent,
Linear+RBF dynamics, 100 rounds, as the paper), or the paper's PCA
initialisation for a quick look.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from motiond import __version__
from motiond.errors import ConfigError
from motiond.io.labels import read_index
from motiond.io.loader import load_motion
from motiond.models.distances import distance_matrix, max_normalize, nearest_other
from motiond.models.invariants import curve_invariants
from motiond.models.preprocess import Preprocessor
from motiond.trainer.gpdm import GPDM
from motiond.trainer.parallel import run_parallel
from motiond.trainer.pca import PCALatent
from motiond.types import FloatArray

INVARIANT_NAMES = ("m0", "m1", "m2", "m3")
JSON_VERSION = 1


@dataclass(frozen=True)
class MotionDescription:
    """One file's latent curve and invariants.

    Attributes
    ----------
    latent : (T, Q) float array
        The latent curve at the preprocessed rate.
    invariants : (4,) float array
        m0, m1, m2, m3.
    normalized : (4,) float array
        m0, m1/m0^3, m2/m0^6, m3/m0^9 (scale-free).
    """

    name: str
    source: str
    label: str | None
    n_frames: int
    frame_rate: float
    latent: FloatArray
    invariants: FloatArray
    normalized: FloatArray


@dataclass(frozen=True)
class Description:
    """The invariants of several motions and their Table III distance matrix.

    Attributes
    ----------
    distances : (N, N) float array
        Euclidean distances of the invariants, each divided by its maximum
        over the N motions.
    nearest : (N,) int array
        Each motion's nearest other motion.
    """

    motions: tuple[MotionDescription, ...]
    distances: FloatArray
    nearest: NDArray[np.intp]
    rate: float
    rule: str
    latent_method: str

    def same_class_nearest(self) -> list[bool] | None:
        """Whether each motion's nearest other has its label (None without labels)."""
        labels = [m.label for m in self.motions]
        if any(label is None for label in labels):
            return None
        return [labels[i] == labels[j] for i, j in enumerate(self.nearest)]


def read_labels(path: str | Path) -> dict[Path, str]:
    """``{resolved file path: label}`` from a TSV with ``file`` and ``label`` columns."""
    path = Path(path)
    return {(path.parent / row.file).resolve(): row.label for row in read_index(path)}


@dataclass(frozen=True)
class LatentSettings:
    """How each file's latent curve is made.

    Attributes
    ----------
    method : {"gpdm", "pca"}
        "gpdm": a GPDM fitted on the file alone (the paper); "pca": the
        paper's PCA initialisation only (fast, no dynamics).
    n_latent : int
        Q (the invariants need 3).
    dynamics_order : {1, 2}
        GPDM dynamics: 1 is the paper's first-order Markov model.
    n_rounds : int
        GPDM outer rounds (the paper: 100).
    balanced : bool
        Balanced GPDM (dynamics term times D/Q).
    """

    method: str = "gpdm"
    n_latent: int = 3
    dynamics_order: int = 1
    n_rounds: int = 100
    balanced: bool = False

    def __post_init__(self) -> None:
        if self.method not in ("gpdm", "pca"):
            raise ConfigError(f"latent method must be 'gpdm' or 'pca', got {self.method!r}")
        if self.dynamics_order not in (1, 2):
            raise ConfigError(f"dynamics order must be 1 or 2, got {self.dynamics_order!r}")

    def label(self) -> str:
        """Short name for reports: ``gpdm3`` or ``pca3``."""
        return f"{self.method}{self.n_latent}"


@dataclass(frozen=True)
class _Job:
    path: str
    name: str
    label: str | None
    target_rate: float
    rule: str
    latent: LatentSettings
    skeleton: str | None
    frame_rate: float | None


def _latent_curve(poses: FloatArray, settings: LatentSettings) -> FloatArray:
    if settings.method == "pca":
        return PCALatent(settings.n_latent).fit_transform(poses)
    model = GPDM(
        n_latent=settings.n_latent,
        dynamics_order=settings.dynamics_order,
        n_rounds=settings.n_rounds,
        balanced=settings.balanced,
        # The paper's free GPDM: describe needs the fitted curve, not a projection.
        back_constraint=False,
        log_every=0,
    )
    latent: FloatArray = model.fit(poses).X_
    return latent


def _describe_file(job: _Job) -> MotionDescription:
    """One file's description; module-level so that worker processes can run it."""
    motion = load_motion(job.path, skeleton=job.skeleton, frame_rate=job.frame_rate)
    # As in the paper, each motion is centred on its own mean (its own model).
    poses = Preprocessor(target_rate=job.target_rate).fit_transform(motion)[0]
    latent = _latent_curve(poses, job.latent)
    return MotionDescription(
        name=job.name,
        source=job.path,
        label=job.label,
        n_frames=motion.n_frames,
        frame_rate=motion.frame_rate,
        latent=latent,
        invariants=curve_invariants(latent, rule=job.rule),
        normalized=curve_invariants(latent, rule=job.rule, normalize=True),
    )


def describe(
    paths: Sequence[str | Path],
    *,
    labels: Mapping[Path, str] | None = None,
    target_rate: float = 40.0,
    rule: str = "exact",
    latent: LatentSettings | None = None,
    skeleton: str | Path | None = None,
    frame_rate: float | None = None,
    n_jobs: int = 1,
    scheduler: str | None = None,
) -> Description:
    """Latent curves, invariants and distances of motion files.

    Parameters
    ----------
    paths : sequence of N paths
        Motion files of any supported type (see ``motiond.io.loader``).
    labels : mapping path -> label, optional
        Class labels by resolved path, shown and used to check the paper's
        claim that each motion's nearest other is of its own class.
    target_rate : float
        Frame rate of the preprocessed poses (the paper: 40 Hz).
    rule : str
        Discrete moment rule (see ``motiond.models.invariants``).
    latent : LatentSettings, optional
        How latent curves are made (default: a per-file GPDM as the paper).
    skeleton, frame_rate :
        Passed to the loader (an ASF for AMC files; a rate for CSV/NPY).
    n_jobs, scheduler :
        Fit the files in parallel: local processes, or a Dask scheduler
        address (see :func:`motiond.trainer.parallel.run_parallel`).
    """
    settings = latent or LatentSettings()
    names = _short_names([Path(p) for p in paths])
    jobs = [
        _Job(
            path=str(path),
            name=name,
            label=None if labels is None else labels.get(Path(path).resolve()),
            target_rate=target_rate,
            rule=rule,
            latent=settings,
            skeleton=None if skeleton is None else str(skeleton),
            frame_rate=frame_rate,
        )
        for path, name in zip(paths, names, strict=True)
    ]
    described = run_parallel(_describe_file, jobs, n_jobs=n_jobs, scheduler=scheduler)
    features = max_normalize(np.stack([m.invariants for m in described]))
    dist = distance_matrix(features)
    return Description(
        motions=tuple(described),
        distances=dist,
        nearest=nearest_other(dist) if len(described) > 1 else np.zeros(len(described), np.intp),
        rate=target_rate,
        rule=rule,
        latent_method=settings.label(),
    )


def _short_names(paths: Sequence[Path]) -> list[str]:
    """File stems, or longer path tails where stems collide."""
    names = [p.stem for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    fmt = [f"{{:<{w}}}" if i == 0 else f"{{:>{w}}}" for i, w in enumerate(widths)]
    lines = ["  ".join(f.format(c) for f, c in zip(fmt, header, strict=True)).rstrip()]
    lines += [
        "  ".join(f.format(c) for f, c in zip(fmt, row, strict=True)).rstrip() for row in rows
    ]
    return lines


def _num(x: float) -> str:
    return f"{x:.4g}" if abs(x) < 1e-3 or abs(x) >= 1e6 else f"{x:.3f}"


def format_description(desc: Description) -> str:
    """Aligned text tables: invariants (Table II layout) and distances (Table III layout)."""
    with_labels = any(m.label is not None for m in desc.motions)
    out = [
        f"{len(desc.motions)} motions; latent: {desc.latent_method}; {desc.rate:g} Hz; "
        f"moment rule: {desc.rule}",
        "",
        "Curve moment invariants",
    ]
    header = ["motion"] + (["label"] if with_labels else []) + ["frames", "latent T"]
    header += [*list(INVARIANT_NAMES), "m1/m0^3", "m2/m0^6", "m3/m0^9"]
    rows = []
    for m in desc.motions:
        row = [m.name] + ([m.label or "-"] if with_labels else [])
        row += [str(m.n_frames), str(m.latent.shape[0])]
        row += [_num(v) for v in m.invariants] + [_num(v) for v in m.normalized[1:]]
        rows.append(row)
    out += _table(header, rows)
    out += ["", "Distances (each invariant divided by its maximum over the motions)"]
    names = [m.name for m in desc.motions]
    out += _table(
        ["", *names],
        [[n] + [f"{d:.2f}" for d in row] for n, row in zip(names, desc.distances, strict=True)],
    )
    if len(names) > 1:
        out += ["", "Nearest other motion"]
        same = desc.same_class_nearest()
        for i, j in enumerate(desc.nearest):
            mark = "" if same is None else ("  same class" if same[i] else "  OTHER class")
            out.append(f"  {names[i]} -> {names[j]} ({desc.distances[i, j]:.2f}){mark}")
        if same is not None:
            out.append(f"  nearest other is of its own class for {sum(same)}/{len(same)} motions")
    return "\n".join(out)


def description_to_json(desc: Description) -> dict[str, Any]:
    """The stable JSON form of ``motiond describe --json`` (see docs/cli.md)."""
    same = desc.same_class_nearest()
    return {
        "format": "motiond.describe",
        "version": JSON_VERSION,
        "motiond_version": __version__,
        "latent": desc.latent_method,
        "rate": desc.rate,
        "rule": desc.rule,
        "motions": [
            {
                "name": m.name,
                "source": m.source,
                "label": m.label,
                "frames": m.n_frames,
                "frame_rate": m.frame_rate,
                "latent_frames": int(m.latent.shape[0]),
                "invariants": dict(zip(INVARIANT_NAMES, map(float, m.invariants), strict=True)),
                "normalized": dict(
                    zip(
                        ("m0", "m1/m0^3", "m2/m0^6", "m3/m0^9"),
                        map(float, m.normalized),
                        strict=True,
                    )
                ),
                "nearest": desc.motions[int(desc.nearest[i])].name
                if len(desc.motions) > 1
                else None,
                "nearest_same_class": None if same is None else same[i],
            }
            for i, m in enumerate(desc.motions)
        ],
        "distances": [[float(d) for d in row] for row in desc.distances],
    }


def dump_json(desc: Description) -> str:
    """:func:`description_to_json` as indented JSON text."""
    return json.dumps(description_to_json(desc), indent=2)
