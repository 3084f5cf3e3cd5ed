"""Export of the GPDM projections into the L latent spaces as one ONNX graph (``projection.onnx``).

A bundle has L latent spaces, each with its own GPDM: one per class in
``motiond`` mode (a *class GPDM*), one ``"shared"`` space in paper mode
(:attr:`Recogniser.spaces <motiond.models.recogniser.Recogniser.spaces>`).
The daemon projects every incoming feature frame into every space. It runs
that with onnxruntime, batching the frames of many streams into one call, so
the graph takes ``(N, F)`` frames and returns the ``(N, L, Q)`` latent points
of all L spaces at once.

What is inside the graph and what is not: the stateful preprocessing steps
(root velocities, angle unwrapping, resampling) need each stream's history
and stay in numpy in the daemon, which feeds the graph what
``PreprocessStream(spec, rate, normalize=False)`` emits. The stateless last
step, the fitted ``(x - mean_) / scale_`` of the
:class:`~motiond.models.preprocess.Preprocessor`, is in the graph. Then, for
each space c, :meth:`GPDM.project <motiond.trainer.gpdm.GPDM.project>` of
its GPDM: ``x* = k(z - mean_c, centres_c) A_c`` with the pose kernel
``k(a, b) = exp(-gamma_c / 2 |a - b|^2)`` (:func:`~motiond.trainer.kernels.pose_kernel`,
``gamma_c = bc_inverse_width_``).

Graph layout (all float32; M_c centres in space c):

* input ``features`` ``(N, F)``: unnormalised feature frames, columns in
  ``Preprocessor.feature_names_`` order;
* ``z = (features - preprocess_mean) / preprocess_scale``;
* ``z_aug = [z, |z|^2]``, ``(N, F + 1)``, shared by every space;
* per space c, the kernel's exponent ``-gamma_c / 2 |z - c_j|^2`` against its
  ``M_c`` centres by one Gemm: ``z_aug B_c + b_c`` with
  ``B_c = [gamma_c C_c^T; -gamma_c / 2]`` and ``b_c = -gamma_c / 2 |C_c|^2``,
  then clipped at 0 (a squared distance clipped at 0, as
  :func:`~motiond.trainer.kernels.sq_dists` does). The GPDM's mean is folded
  into its centres (``|z - m_c - C_j| = |z - (m_c + C_j)|``, added in float64
  before the one rounding to float32);
* ``kernel_c = exp(exponent_c)``, ``(N, M_c)``, times the space's A ``(M_c, Q)``;
  the L ``(N, Q)`` results are concatenated and reshaped to ``(N, L, Q)``.
  One Gemm per space rather than one over all centres split afterwards: the
  split copied the whole ``(N, M)`` kernel, and each space's block stays in
  cache between its Exp and its MatMul (faster for batches of hundreds of
  frames, the same for a few; figures: docs/performance.md);
* output ``latents`` ``(N, L, Q)``: ``latents[:, c]`` is space
  ``class_order[c]``.

Optional second output, only with ``build_projection_graph(...,
fit_output=True)`` (earlier bundles' one-output graphs stay as they are):

* per space c its GPDM's GP mean ``f_c(x) = mean_c + beta2_c exp(-beta1_c / 2
  |x - r_j|^2) V_c`` over its latent centres ``r_j`` (``rec_centres_``:
  ``X_``, or fewer after
  :func:`~motiond.trainer.centres.reduce_reconstruction`), evaluated at
  the frame's own latent point: the ``(N, L, Q)`` latents transposed to
  ``(L, N, Q)``, ``[x, |x|^2]``, one batched MatMul ``(L, Q + 1, M)`` for
  every space's exponent plus its bias, clipped at 0, Exp, and one batched
  MatMul ``(L, M, D)`` to the reconstructions. Spaces are padded to the
  most centres M with centres of weight 0; one more, constant centre
  (exponent 0) carries ``mean_c``. ``sqrt(1/2) w_c`` (the GPDM's channel
  scales) is folded into these weights;
* the residual ``sqrt(1/2) w_c z - sqrt(1/2) w_c f_c(x*_c)`` ``(L, N, D)``
  (z broadcast over the spaces), ReduceSumSquare over D, transposed:
* output ``fit`` ``(N, L)``: ``fit[:, c] = 1/2 sum_d w_cd^2 (z_d -
  f_cd(x*_c))^2``, :meth:`GPDM.reconstruction_cost
  <motiond.trainer.gpdm.GPDM.reconstruction_cost>` of the frame at its
  projection (:func:`~motiond.trainer.gpdm.fit_costs`), space order as for
  ``latents``.

All spaces in one batched pass, not a chain of nodes per space: with a few
dozen centres per space the per-node overhead of L chains cost more than
their arithmetic (figures: docs/performance.md).

One output rather than one per space: the daemon then reads one contiguous
array per batch and indexes spaces by position, and their order lives in
the metadata beside it (under the key ``class_order``, a name the bundle
format keeps).

``metadata_props`` (strings): ``motiond.format`` (``"motiond-projection"``),
``motiond.format_version`` (:data:`FORMAT_VERSION`), ``motiond.class_order``
(JSON list of the L space names: the class labels, or ``["shared"]``),
``motiond.feature_names`` (JSON list of the F names), ``motiond.latent_dims``
(Q), ``motiond.centres`` (JSON list of M_c per space), ``motiond.input``
(what the input is), ``motiond.outputs`` (JSON list of the output names:
``["latents"]`` or ``["latents", "fit"]``; graphs without the key have only
``latents``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import onnx
from numpy.typing import ArrayLike
from onnx import TensorProto, helper, numpy_helper

from motiond.errors import NotFittedError, SpecError
from motiond.models.preprocess import Preprocessor
from motiond.models.projection import (
    FIT_OUTPUT_NAME,
    FORMAT_NAME,
    FORMAT_VERSION,
    INPUT_NAME,
    METADATA_PREFIX,
    OUTPUT_NAME,
)
from motiond.trainer.gpdm import GPDM, fit_costs
from motiond.types import FloatArray

__all__ = [
    "DEFAULT_OPSET",
    "build_projection_graph",
    "fit_reference",
    "project_reference",
    "save_projection",
]

#: ONNX opset of the exported graph (onnxruntime >= 1.14 runs it).
DEFAULT_OPSET = 18


def _f32(name: str, value: ArrayLike) -> TensorProto:
    """A float32 initializer from float64 values (one rounding, at the end)."""
    return numpy_helper.from_array(np.asarray(value, dtype=np.float64).astype(np.float32), name)


def _i64(name: str, value: ArrayLike) -> TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=np.int64), name)


def _check_inputs(preprocessor: Preprocessor, models: Mapping[str, GPDM]) -> tuple[int, int]:
    """Check that the spec and the GPDMs fit together; return (F, Q)."""
    if not hasattr(preprocessor, "mean_"):
        raise NotFittedError("the Preprocessor is not fitted; fit it before exporting")
    if not models:
        raise SpecError(
            "no GPDMs to export; pass a mapping of at least one space name to its fitted GPDM"
        )
    f = len(preprocessor.feature_names_)
    qs = set()
    for label, m in models.items():
        if not hasattr(m, "bc_weights_"):
            raise NotFittedError(f"the GPDM of space {label!r} is not fitted")
        if m.mean_.shape[0] != f:
            raise SpecError(
                f"the GPDM of space {label!r} takes {m.mean_.shape[0]} features but the "
                f"Preprocessor emits {f}; export GPDMs fitted on this Preprocessor's output"
            )
        qs.add(int(m.bc_weights_.shape[1]))
    if len(qs) != 1:
        raise SpecError(
            f"the GPDMs have latent dimensions {sorted(qs)}; one (N, L, Q) output "
            "needs the same Q in every space"
        )
    return f, qs.pop()


def build_projection_graph(
    preprocessor: Preprocessor,
    models: Mapping[str, GPDM],
    *,
    fit_output: bool = False,
    opset: int = DEFAULT_OPSET,
) -> onnx.ModelProto:
    """The ONNX model ``(N, F) unnormalised features -> (N, L, Q) latents`` of all L spaces.

    Parameters
    ----------
    preprocessor : Preprocessor
        The fitted spec the GPDMs' training poses came from; its
        ``mean_`` and ``scale_`` are applied in the graph.
    models : mapping of L space names to fitted GPDM
        The GPDM of every space (a class GPDM per class, or the one shared
        GPDM), in the output's order; all take F features and have the
        same Q.
    fit_output : bool
        Also compute the second output ``fit`` ``(N, L)``, every space's
        per-frame fit cost (:func:`~motiond.trainer.gpdm.fit_costs`); off by
        default, which gives the one-output graph of earlier bundles.
    opset : int
        ONNX opset (default :data:`DEFAULT_OPSET`; >= 13 needed).

    Returns
    -------
    onnx.ModelProto
        Checked by :func:`onnx.checker.check_model`; the layout and
        metadata are in the module docstring.

    Raises
    ------
    SpecError
        GPDMs that do not take the Preprocessor's F features, differing Q,
        no GPDMs, or an opset below 13.
    NotFittedError
        An unfitted Preprocessor or GPDM.
    """
    if opset < 13:
        raise SpecError(f"opset {opset} is too old; the graph needs opset 13 or later")
    f, q = _check_inputs(preprocessor, models)
    labels = list(models)
    # Each GPDM's mean folded into its centres, in float64 before the one rounding to float32.
    centres = [m.bc_centres_ + m.mean_ for m in models.values()]
    sizes = [c.shape[0] for c in centres]
    if fit_output:
        missing = [k for k, m in models.items() if not hasattr(m, "rec_centres_")]
        if missing:
            raise NotFittedError(
                f"the GPDMs of spaces {missing} have no GP mean (rec_centres_); "
                "fit them with this motiond"
            )
    initializers = [
        _f32("preprocess_mean", preprocessor.mean_),
        _f32("preprocess_scale", preprocessor.scale_),
        _f32("zero", 0.0),
        _i64("norm_axes", [1]),
        _i64("output_shape", [0, len(labels), q]),
    ]
    nodes = [
        helper.make_node("Sub", ["features", "preprocess_mean"], ["centred"], name="centre"),
        helper.make_node("Div", ["centred", "preprocess_scale"], ["z"], name="scale"),
        helper.make_node(
            "ReduceSumSquare", ["z", "norm_axes"], ["z_sq_norm"], name="z_sq_norm", keepdims=1
        ),
        helper.make_node("Concat", ["z", "z_sq_norm"], ["z_aug"], name="augment", axis=1),
    ]
    parts = [f"latents_{i}" for i in range(len(labels))]
    for i, (c, m) in enumerate(zip(centres, models.values(), strict=True)):
        gamma = m.bc_inverse_width_
        # -gamma/2 |z - c|^2 = [z, |z|^2] B + b with B = [gamma C^T; -gamma/2] and
        # b = -gamma/2 |C|^2: besides the Gemm only the clip and the Exp pass over it.
        weights = np.vstack([gamma * c.T, np.full((1, c.shape[0]), -0.5 * gamma)])
        bias = -0.5 * gamma * np.einsum("ij,ij->i", c, c)
        initializers += [
            _f32(f"exponent_weights_{i}", weights),
            _f32(f"exponent_bias_{i}", bias[None, :]),
            _f32(f"a_{i}", m.bc_weights_),
        ]
        nodes += [
            helper.make_node(
                "Gemm",
                ["z_aug", f"exponent_weights_{i}", f"exponent_bias_{i}"],
                [f"exponent_raw_{i}"],
                name=f"exponent_{i}",
            ),
            # The expansion can round above 0 (a negative squared distance) for a frame
            # on a centre; sq_dists clips the distance at 0 there, this the exponent.
            helper.make_node(
                "Min", [f"exponent_raw_{i}", "zero"], [f"exponent_clipped_{i}"], name=f"clip_{i}"
            ),
            helper.make_node("Exp", [f"exponent_clipped_{i}"], [f"kernel_{i}"], name=f"kernel_{i}"),
            helper.make_node("MatMul", [f"kernel_{i}", f"a_{i}"], [parts[i]], name=f"project_{i}"),
        ]
    nodes.append(helper.make_node("Concat", parts, ["latents_flat"], name="concat", axis=1))
    nodes.append(
        helper.make_node("Reshape", ["latents_flat", "output_shape"], [OUTPUT_NAME], name="reshape")
    )
    outputs = [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", len(labels), q])]
    if fit_output:
        fit_inits, fit_nodes = _fit_nodes(list(models.values()), f)
        initializers += fit_inits
        nodes += fit_nodes
        outputs.append(
            helper.make_tensor_value_info(FIT_OUTPUT_NAME, TensorProto.FLOAT, ["N", len(labels)])
        )
    graph = helper.make_graph(
        nodes,
        "motiond_projection",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", f])],
        outputs,
        initializer=initializers,
    )
    opset_id = helper.make_opsetid("", opset)
    model = helper.make_model(
        graph,
        opset_imports=[opset_id],
        # The lowest IR version that carries this opset, so older runtimes load it too.
        ir_version=helper.find_min_ir_version_for([opset_id]),
        producer_name="motiond",
        doc_string=(
            "GPDM back-constraint projections into the latent spaces; "
            "see motiond.trainer.onnx_export"
        ),
    )
    meta = {
        "format": FORMAT_NAME,
        "format_version": str(FORMAT_VERSION),
        "class_order": json.dumps(labels),
        "feature_names": json.dumps(list(preprocessor.feature_names_)),
        "latent_dims": str(q),
        "centres": json.dumps(sizes),
        "outputs": json.dumps([OUTPUT_NAME, FIT_OUTPUT_NAME] if fit_output else [OUTPUT_NAME]),
        "input": "features before centring and scaling: PreprocessStream(normalize=False) output",
    }
    helper.set_model_props(model, {METADATA_PREFIX + k: v for k, v in meta.items()})
    onnx.checker.check_model(model, full_check=True)
    return model


def _fit_nodes(models: list[GPDM], f: int) -> tuple[list[TensorProto], list[onnx.NodeProto]]:
    """Initializers and nodes of the ``fit`` output from the ``(N, L, Q)`` latents.

    All L spaces in one batched pass (space-major ``(L, N, .)`` arrays), not
    one chain of nodes per space: with a few dozen latent centres per space
    the per-node work is small and L chains would cost more in node
    overhead than in arithmetic. Spaces with fewer than the most centres M
    are padded with centres of weight 0, and each space has one more,
    constant, centre (exponent 0, kernel 1) whose weights are the GP
    mean's ``mean_``: the bias rides in the MatMul, one pass fewer over
    the ``(L, N, D)`` reconstructions.
    """
    half = np.sqrt(0.5)  # folded into both sides of the residual: sum r^2 is then the cost
    n_sp, q = len(models), models[0].rec_centres_.shape[1]
    m_max = max(m.rec_centres_.shape[0] for m in models) + 1  # + the constant centre
    ew = np.zeros((n_sp, q + 1, m_max))
    eb = np.zeros((n_sp, 1, m_max))
    rw = np.zeros((n_sp, m_max, f))
    sw = np.zeros((n_sp, 1, f))
    for i, m in enumerate(models):
        beta1, beta2 = float(m.beta_[0]), float(m.beta_[1])
        r = m.rec_centres_
        k = r.shape[0]
        # The exponent -beta1/2 |x - r_j|^2 from [x, |x|^2], as for the poses.
        ew[i, :q, :k] = beta1 * r.T
        ew[i, q, :k] = -0.5 * beta1
        eb[i, 0, :k] = -0.5 * beta1 * np.einsum("ij,ij->i", r, r)
        # sqrt(1/2) w (mean + beta2 k' V): the weighted GP mean.
        rw[i, :k] = half * beta2 * m.rec_weights_ * m.w_
        rw[i, -1] = half * m.mean_ * m.w_  # the constant centre (exponent 0: kernel 1)
        sw[i, 0] = half * m.w_
    inits = [
        _f32("rec_exponent_weights", ew),
        _f32("rec_exponent_bias", eb),
        _f32("rec_weights", rw),
        _f32("fit_scale", sw),
        _i64("latent_axes", [2]),
    ]
    nodes = [
        helper.make_node("Transpose", [OUTPUT_NAME], ["x_spaces"], name="x_spaces", perm=[1, 0, 2]),
        helper.make_node(
            "ReduceSumSquare",
            ["x_spaces", "latent_axes"],
            ["x_sq_norm"],
            name="x_sq_norm",
            keepdims=1,
        ),
        helper.make_node("Concat", ["x_spaces", "x_sq_norm"], ["x_aug"], name="x_augment", axis=2),
        helper.make_node(
            "MatMul", ["x_aug", "rec_exponent_weights"], ["rec_exponent_mm"], name="rec_exponent"
        ),
        helper.make_node(
            "Add",
            ["rec_exponent_mm", "rec_exponent_bias"],
            ["rec_exponent_raw"],
            name="rec_exponent_bias",
        ),
        helper.make_node(
            "Min", ["rec_exponent_raw", "zero"], ["rec_exponent_clipped"], name="rec_clip"
        ),
        helper.make_node("Exp", ["rec_exponent_clipped"], ["rec_kernel"], name="rec_kernel"),
        helper.make_node(
            "MatMul", ["rec_kernel", "rec_weights"], ["reconstructions"], name="reconstruct"
        ),
        helper.make_node("Mul", ["z", "fit_scale"], ["fit_target"], name="fit_target"),
        helper.make_node(
            "Sub", ["fit_target", "reconstructions"], ["fit_residual"], name="fit_residual"
        ),
        helper.make_node(
            "ReduceSumSquare",
            ["fit_residual", "latent_axes"],
            ["fit_spaces"],
            name="fit_spaces",
            keepdims=0,
        ),
        helper.make_node("Transpose", ["fit_spaces"], [FIT_OUTPUT_NAME], name="fit", perm=[1, 0]),
    ]
    return inits, nodes


def project_reference(
    preprocessor: Preprocessor, models: Mapping[str, GPDM], features: ArrayLike
) -> FloatArray:
    """What the graph computes, through the GPDMs' own numpy code (float64).

    Parameters
    ----------
    preprocessor : Preprocessor
    models : mapping of L space names to fitted GPDM
    features : (N, F) float array
        Unnormalised features, as the graph's input.

    Returns
    -------
    (N, L, Q) float array
        ``[:, c]`` is ``models[space_c].project((features - mean_) / scale_)``.
    """
    _check_inputs(preprocessor, models)
    x = np.asarray(features, dtype=np.float64)
    z = (x - preprocessor.mean_) / preprocessor.scale_
    return np.stack([m.project(z) for m in models.values()], axis=1)


def save_projection(path: str | Path, model: onnx.ModelProto) -> Path:
    """Write the ONNX ``model`` to ``path`` (e.g. ``bundle/projection.onnx``); return the path."""
    p = Path(path)
    onnx.save_model(model, str(p))
    return p


def fit_reference(
    preprocessor: Preprocessor, models: Mapping[str, GPDM], features: ArrayLike
) -> FloatArray:
    """What the graph's ``fit`` output computes, through the GPDMs' numpy code (float64).

    Parameters
    ----------
    preprocessor : Preprocessor
    models : mapping of L space names to fitted GPDM
    features : (N, F) float array
        Unnormalised features, as the graph's input.

    Returns
    -------
    (N, L) float array
        ``[:, c]`` is :func:`~motiond.trainer.gpdm.fit_costs` of space c's
        GPDM on ``(features - mean_) / scale_``.
    """
    _check_inputs(preprocessor, models)
    x = np.asarray(features, dtype=np.float64)
    z = (x - preprocessor.mean_) / preprocessor.scale_
    return np.stack([fit_costs(m, z) for m in models.values()], axis=1)
