"""A loaded model bundle: what the daemon (and ``motiond evaluate``) runs.

:func:`load_recogniser` opens a bundle written by ``motiond train`` (see
docs/bundle.md), verifies it (format, version, every file's sha256, then the
pieces' mutual consistency) and returns a :class:`Recogniser`: the preprocessing
spec, the onnxruntime session of ``projection.onnx``, the window descriptor
spec and the prototype matcher. Any problem is a
:class:`~motiond.errors.BundleError` naming the file and the check.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import ArrayLike

from motiond.errors import BundleError, MotiondError, SpecError
from motiond.models.bundle import npz_to_arrays, read_bundle
from motiond.models.decoding import LabelRule, MajorityRule, rule_from_dict
from motiond.models.matching import PrototypeMatcher
from motiond.models.preprocess import Preprocessor
from motiond.models.projection import (
    has_fit_output,
    load_session,
    run_projection,
    run_projection_fit,
    session_metadata,
)
from motiond.models.recognition import DescriptorSpec
from motiond.types import FloatArray

__all__ = [
    "MANIFEST_KIND",
    "PREPROCESS_FILE",
    "PROJECTION_FILE",
    "PROTOTYPES_FILE",
    "Recogniser",
    "load_recogniser",
]

#: Value of the manifest's ``kind`` field for recognition bundles.
MANIFEST_KIND = "motiond-recogniser"
PROJECTION_FILE = "projection.onnx"
PROTOTYPES_FILE = "prototypes.npz"
PREPROCESS_FILE = "preprocess.json"


@dataclass(frozen=True)
class Recogniser:
    """Everything needed to classify windows of raw frames.

    Attributes
    ----------
    name, version : str
        From the manifest (``name`` defaults to the bundle folder's name).
    sha256 : str
        Identity of the bundle: sha256 of its manifest file.
    preprocessor : Preprocessor
        The fitted spec (raw frames -> features).
    spec : DescriptorSpec
        Window, hop and descriptor blocks.
    matcher : PrototypeMatcher
        Prototypes, normalisation and thresholds.
    session : onnxruntime.InferenceSession
        ``(N, F)`` features -> ``(N, L, Q)`` latents (and the ``(N, L)``
        per-frame fit costs when ``spec`` has the ``fit`` block).
    spaces : tuple of str
        The L latent spaces, in the graph's output order.
    input_rate : float
        Frame rate of the training data (Hz): a stream that declares no rate
        is taken to run at this rate.
    manifest : mapping
        The parsed ``manifest.json``.
    """

    name: str
    version: str
    sha256: str
    preprocessor: Preprocessor
    spec: DescriptorSpec
    matcher: PrototypeMatcher
    session: ort.InferenceSession
    spaces: tuple[str, ...]
    input_rate: float
    manifest: Mapping[str, Any]

    @property
    def channels(self) -> tuple[str, ...]:
        """The D raw input channels, in the order frames carry them."""
        return tuple(self.preprocessor.input_channels_)

    @property
    def classes(self) -> tuple[str, ...]:
        """The C classes."""
        return self.matcher.classes_

    @property
    def rate(self) -> float:
        """Rate of the preprocessed frames (Hz), the rate windows are counted in."""
        return float(self.preprocessor.rate_)

    @property
    def smoothing_windows(self) -> int:
        """Windows a stream's published label is the majority of (1: none), as trained."""
        return int(self.manifest.get("smoothing_windows", 1))

    @property
    def label_rule(self) -> LabelRule:
        """The published-label rule the bundle names (manifest ``label_rule``).

        A bundle that names none (trained before the rule was a choice)
        publishes the majority of its last ``smoothing_windows`` windows.

        Raises
        ------
        BundleError
            A ``label_rule`` that names no known rule or bad parameters.
        """
        spec = self.manifest.get("label_rule")
        if spec is None:
            return MajorityRule(self.smoothing_windows)
        try:
            if not isinstance(spec, Mapping):
                raise SpecError(f"expected a map with a 'rule' key, got {spec!r}")
            return rule_from_dict(spec)
        except SpecError as exc:
            raise BundleError(f"{self.name}: manifest.json label_rule: {exc}") from None

    @property
    def n_latent(self) -> int:
        """Q."""
        return int(self.manifest["latent_dims"])

    def info(self) -> dict[str, str]:
        """``name``, ``version``, ``sha256``: the model map of published messages."""
        return {"name": self.name, "version": self.version, "sha256": self.sha256}

    def project(self, features: ArrayLike) -> FloatArray:
        """Latent points of feature frames, one onnxruntime call.

        Parameters
        ----------
        features : (N, F) float array
            Unnormalised features (``PreprocessStream(normalize=False)`` output).

        Returns
        -------
        (N, L, Q) float array
        """
        return run_projection(self.session, features).astype(np.float64)

    @property
    def uses_fit(self) -> bool:
        """Whether the descriptors have the ``fit`` block (the graph's second output feeds it)."""
        return "fit" in self.spec.blocks

    def project_with_fit(self, features: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Latent points and per-frame fit costs of feature frames, one onnxruntime call.

        Parameters
        ----------
        features : (N, F) float array
            Unnormalised features.

        Returns
        -------
        latents : (N, L, Q) float array
        fit : (N, L) float array

        Raises
        ------
        SpecError
            The bundle's graph has no fit output.
        """
        lat, fit = run_projection_fit(self.session, features)
        return lat.astype(np.float64), fit.astype(np.float64)


#: What parsing a bundle's files can raise besides our own errors: wrong types and
#: values (``float("inf")`` to int: OverflowError), missing keys or items, JSON
#: nested beyond the stack (RecursionError), bytes that are not UTF-8.
_UNUSABLE = (
    KeyError,
    IndexError,
    TypeError,
    ValueError,
    AttributeError,
    OverflowError,
    RecursionError,
)


def _fail(root: Path, what: str, exc: Exception | None = None) -> BundleError:
    extra = f" ({exc})" if exc is not None else ""
    return BundleError(f"{root}: {what}{extra}; retrain the bundle with `motiond train`")


def recogniser_from_files(
    root: Path,
    manifest: Mapping[str, Any],
    files: Mapping[str, bytes],
    *,
    sha256: str,
    intra_op_threads: int = 1,
) -> Recogniser:
    """Build a :class:`Recogniser` from a bundle's manifest and file contents.

    ``motiond train`` calls this on the bytes it is about to write, so the
    in-memory model and the loaded one are the same objects from the same
    bytes.
    """
    if manifest.get("kind") != MANIFEST_KIND:
        raise _fail(root, f"manifest kind is {manifest.get('kind')!r}, expected {MANIFEST_KIND!r}")
    for name in (PROJECTION_FILE, PROTOTYPES_FILE, PREPROCESS_FILE):
        if name not in files:
            raise _fail(root, f"the bundle has no {name}")
    try:
        prep = Preprocessor.from_dict(json.loads(files[PREPROCESS_FILE].decode("utf-8")))
        spec = DescriptorSpec.from_dict(manifest["features"])
        match = manifest["matching"]
        arrays = npz_to_arrays(files[PROTOTYPES_FILE], source=str(root / PROTOTYPES_FILE))
        matcher = PrototypeMatcher.from_arrays(
            arrays,
            normalization=str(match["normalization"]),
            rejection_k=float(match["rejection_k"]),
            metric=str(match.get("metric", "euclidean")),
            shrinkage=float(match.get("shrinkage", 0.0)),
            neighbours=int(match.get("neighbours", 1)),
        )
        input_rate = float(manifest["input_frame_rate"])
        q = int(manifest["latent_dims"])
    except (MotiondError, *_UNUSABLE) as exc:
        raise _fail(
            root, "its manifest, preprocess.json or prototypes.npz is unusable", exc
        ) from exc
    session = load_session(files[PROJECTION_FILE], intra_op_threads=intra_op_threads)
    try:
        meta = session_metadata(session)
        spaces = tuple(str(s) for s in meta["class_order"])
        features = list(meta["feature_names"])
        latent_dims = int(meta["latent_dims"])
        width = spec.width(len(spaces), q)
        columns = matcher.prototypes_.shape[1]
    except (MotiondError, *_UNUSABLE) as exc:
        raise _fail(root, "the metadata of projection.onnx is unusable", exc) from exc
    if features != list(prep.feature_names_):
        raise _fail(root, "projection.onnx takes other features than preprocess.json emits")
    if latent_dims != q:
        raise _fail(root, f"projection.onnx has Q = {latent_dims}, the manifest {q}")
    if "fit" in spec.blocks and not has_fit_output(session):
        raise _fail(
            root, "the descriptors have the fit block but projection.onnx has no fit output"
        )
    if columns != width:
        raise _fail(
            root,
            f"prototypes have {columns} columns, the feature spec "
            f"and {len(spaces)} latent spaces give {width}",
        )
    model = Recogniser(
        name=str(manifest.get("name") or root.name),
        version=str(manifest.get("model_version", "1")),
        sha256=sha256,
        preprocessor=prep,
        spec=spec,
        matcher=matcher,
        session=session,
        spaces=spaces,
        input_rate=input_rate,
        manifest=manifest,
    )
    model.label_rule  # noqa: B018 - a bad label_rule fails the load, not the first window
    return model


def load_recogniser(path: str | Path, *, intra_op_threads: int = 1) -> Recogniser:
    """Open and verify a bundle directory.

    Parameters
    ----------
    path : str or Path
        The directory ``motiond train --out`` wrote.
    intra_op_threads : int
        onnxruntime intra-op threads (1: the daemon batches instead).

    Raises
    ------
    BundleError
        Missing or corrupt files, a hash mismatch, an unsupported format
        version, or pieces that do not fit together.
    """
    bundle = read_bundle(path)
    files = {name: bundle.read_bytes(name) for name in bundle.files}
    return recogniser_from_files(
        Path(path), bundle.manifest, files, sha256=bundle.sha256, intra_op_threads=intra_op_threads
    )
