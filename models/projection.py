"""Reading and running the projection graph (``projection.onnx``) with onnxruntime.

The trainer writes the graph (:mod:`motiond.trainer.onnx_export`, whose
docstring describes its layout); this module is the reading half both sides
share: it opens a graph, checks that it is a motiond projection of the
supported format, decodes its metadata and runs it on a batch of frames. It
needs onnxruntime only, never ``onnx``.

The graph takes ``(N, F)`` unnormalised feature frames (input
:data:`INPUT_NAME`) and returns the ``(N, C, Q)`` latent points of all C
classes at once (output :data:`OUTPUT_NAME`); ``latents[:, c]`` is class
``class_order[c]`` of its metadata.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import ArrayLike, NDArray

from motiond.errors import BundleError, SpecError

__all__ = [
    "FIT_OUTPUT_NAME",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "INPUT_NAME",
    "METADATA_PREFIX",
    "OUTPUT_NAME",
    "has_fit_output",
    "load_session",
    "run_projection",
    "run_projection_fit",
    "session_metadata",
]

FORMAT_NAME = "motiond-projection"
#: Version of the graph layout and metadata (see :mod:`motiond.trainer.onnx_export`).
FORMAT_VERSION = 1
INPUT_NAME = "features"
OUTPUT_NAME = "latents"
#: The optional second output: per-frame fit cost in every space.
FIT_OUTPUT_NAME = "fit"
#: Prefix of the graph's ``metadata_props`` keys.
METADATA_PREFIX = "motiond."


def load_session(path: str | Path | bytes, *, intra_op_threads: int = 1) -> ort.InferenceSession:
    """An onnxruntime session for an exported projection, set up for the daemon.

    Sequential execution, one inter-op thread, ``intra_op_threads`` intra-op
    threads (default 1) and no spinning: the daemon runs many small calls
    beside its own threads, and spinning workers would burn the cores they
    wait on.

    Parameters
    ----------
    path : str, Path or bytes
        The graph's file, or its serialised bytes.
    intra_op_threads : int

    Returns
    -------
    onnxruntime.InferenceSession

    Raises
    ------
    BundleError
        The file is missing, not an ONNX model onnxruntime accepts, or not a
        motiond projection of format :data:`FORMAT_VERSION`.
    """
    source: str | bytes = path if isinstance(path, bytes) else str(path)
    p = Path("<bytes>") if isinstance(path, bytes) else Path(path)
    if not isinstance(path, bytes) and not p.is_file():
        raise BundleError(
            f"{p}: projection graph not found; expected the projection.onnx that "
            "motiond train writes; re-export the bundle"
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    try:
        session = ort.InferenceSession(
            source, sess_options=opts, providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # onnxruntime raises its own untyped pybind errors
        raise BundleError(
            f"{p}: onnxruntime cannot load it as a model ({exc}); re-export it"
        ) from exc
    try:
        meta = session.get_modelmeta().custom_metadata_map
    except UnicodeDecodeError as exc:  # metadata values that are not UTF-8
        raise BundleError(f"{p}: the graph's metadata is not text ({exc}); re-export it") from exc
    fmt = meta.get(METADATA_PREFIX + "format")
    version = meta.get(METADATA_PREFIX + "format_version")
    if fmt != FORMAT_NAME or version != str(FORMAT_VERSION):
        raise BundleError(
            f"{p}: expected a {FORMAT_NAME} graph of format version {FORMAT_VERSION}, got "
            f"format {fmt!r} version {version!r}; re-export it with this motiond"
        )
    return session


def session_metadata(session: ort.InferenceSession) -> dict[str, Any]:
    """The motiond metadata of a loaded projection, decoded (class order, feature names, ...)."""
    meta = session.get_modelmeta().custom_metadata_map
    return {
        "format_version": int(meta[METADATA_PREFIX + "format_version"]),
        "class_order": json.loads(meta[METADATA_PREFIX + "class_order"]),
        "feature_names": json.loads(meta[METADATA_PREFIX + "feature_names"]),
        "latent_dims": int(meta[METADATA_PREFIX + "latent_dims"]),
        "centres": json.loads(meta[METADATA_PREFIX + "centres"]),
        "outputs": json.loads(meta.get(METADATA_PREFIX + "outputs", json.dumps([OUTPUT_NAME]))),
    }


def has_fit_output(session: ort.InferenceSession) -> bool:
    """Whether a loaded projection has the ``fit`` output."""
    return any(o.name == FIT_OUTPUT_NAME for o in session.get_outputs())


def run_projection(session: ort.InferenceSession, features: ArrayLike) -> NDArray[np.float32]:
    """Run a loaded projection on a batch of frames.

    Parameters
    ----------
    session : onnxruntime.InferenceSession
        From :func:`load_session`.
    features : (N, F) float array
        Unnormalised features (cast to float32 here).

    Returns
    -------
    (N, C, Q) float32 array

    Raises
    ------
    SpecError
        ``features`` is not (N, F) with the graph's F.
    """
    out: NDArray[np.float32] = session.run([OUTPUT_NAME], {INPUT_NAME: _frames(session, features)})[
        0
    ]
    return out


def run_projection_fit(
    session: ort.InferenceSession, features: ArrayLike
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Run a projection with the fit output on a batch of frames: both outputs of one call.

    Parameters
    ----------
    session : onnxruntime.InferenceSession
        From :func:`load_session`, of a graph built with the fit output.
    features : (N, F) float array
        Unnormalised features (cast to float32 here).

    Returns
    -------
    latents : (N, C, Q) float32 array
    fit : (N, C) float32 array
        Per-frame fit cost of every space (>= 0 up to float32 rounding).

    Raises
    ------
    SpecError
        ``features`` is not (N, F) with the graph's F, or the graph has no
        fit output (re-export the bundle with the ``fit`` block).
    """
    if not has_fit_output(session):
        raise SpecError(
            "this projection has no fit output; train the bundle with the 'fit' "
            "descriptor block, or use run_projection"
        )
    lat, fit = session.run([OUTPUT_NAME, FIT_OUTPUT_NAME], {INPUT_NAME: _frames(session, features)})
    return lat, fit


def _frames(session: ort.InferenceSession, features: ArrayLike) -> NDArray[np.float32]:
    x = np.ascontiguousarray(features, dtype=np.float32)
    f = session.get_inputs()[0].shape[1]
    if x.ndim != 2 or x.shape[1] != f:
        raise SpecError(
            f"the projection takes (N, {f}) feature frames (the Preprocessor's features, "
            f"unnormalised), got an array of shape {x.shape}; pass one frame as frame[None, :]"
        )
    return x
