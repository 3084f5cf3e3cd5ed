"""Tests of the ONNX projection graph against the numpy projection, on real CMU trials.

Three classes (walk 16_15, golf 64_01, run 09_01) share one 40 Hz
Preprocessor; each gets a short GPDM fit (5 rounds: the graph only needs
fitted centres, widths and A, not a converged model). Held-out frames come
from other trials (walk 16_16, golf 64_02).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from motiond.errors import BundleError, SpecError
from motiond.io.loader import load_motion
from motiond.models.preprocess import Preprocessor
from motiond.models.projection import (
    FIT_OUTPUT_NAME,
    FORMAT_VERSION,
    INPUT_NAME,
    OUTPUT_NAME,
    has_fit_output,
    load_session,
    run_projection,
    run_projection_fit,
    session_metadata,
)
from motiond.models.recognition import FIT_FLOOR
from motiond.trainer.centres import reduce_centres, reduce_reconstruction
from motiond.trainer.gpdm import GPDM, fit_costs
from motiond.trainer.onnx_export import (
    build_projection_graph,
    fit_reference,
    project_reference,
    save_projection,
)

TRAIN = {"walk": "16_15", "golf": "64_01", "run": "09_01"}
HELD = ("16_16", "64_02")
#: The issue's parity bound: float32 graph against the float64 numpy path.
TOL = 1e-4

pytestmark = pytest.mark.data


class Exported:
    """Fitted spec and models, their graph on disk, and a session on it."""

    def __init__(self, cmu_dir: Path, tmp: Path) -> None:
        self.motions = {
            k: load_motion(cmu_dir / t.split("_")[0] / f"{t}.amc") for k, t in TRAIN.items()
        }
        self.spec = Preprocessor(target_rate=40.0).fit(list(self.motions.values()))
        self.models = {
            k: GPDM(n_rounds=5, log_every=0).fit(self.spec.transform(m))
            for k, m in self.motions.items()
        }
        self.proto = build_projection_graph(self.spec, self.models)
        self.path = save_projection(tmp / "projection.onnx", self.proto)
        self.session = load_session(self.path)
        held = [load_motion(cmu_dir / t.split("_")[0] / f"{t}.amc") for t in HELD]
        self.held = np.concatenate([self.spec.features(m) for m in held])


@pytest.fixture(scope="module")
def exported(cmu_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Exported:
    return Exported(cmu_dir, tmp_path_factory.mktemp("onnx"))


def test_held_out_frames_match_the_numpy_projection(exported: Exported) -> None:
    ref = project_reference(exported.spec, exported.models, exported.held)
    out = run_projection(exported.session, exported.held)
    assert out.dtype == np.float32
    assert out.shape == (exported.held.shape[0], 3, 3)
    err = np.abs(out - ref).max()
    # Measured: about 1e-5 absolute, 5e-6 of the largest latent coordinate.
    assert err < TOL, err
    assert err / np.abs(ref).max() < TOL


def test_training_frames_reproduce_each_models_latents(exported: Exported) -> None:
    for c, (label, model) in enumerate(exported.models.items()):
        out = run_projection(exported.session, exported.spec.features(exported.motions[label]))
        np.testing.assert_allclose(out[:, c], model.X_, rtol=0, atol=TOL, err_msg=label)


def test_batch_size_does_not_change_rows(exported: Exported) -> None:
    frames = exported.held[:200]
    whole = run_projection(exported.session, frames)
    single = np.concatenate([run_projection(exported.session, f[None, :]) for f in frames])
    # Bit-identical here; a one-row MatMul may take another kernel than a 200-row one elsewhere.
    np.testing.assert_allclose(single, whole, rtol=0, atol=1e-6)
    assert run_projection(exported.session, frames[:0]).shape == (0, 3, 3)


def test_graph_passes_the_checker_and_has_readable_names(exported: Exported) -> None:
    onnx.checker.check_model(onnx.load(str(exported.path)), full_check=True)
    graph = exported.proto.graph
    assert [i.name for i in graph.input] == [INPUT_NAME]
    assert [o.name for o in graph.output] == [OUTPUT_NAME]
    names = {t.name for t in graph.initializer}
    assert {"preprocess_mean", "preprocess_scale", "a_0", "a_1", "a_2"} <= names
    assert all(n.name for n in graph.node)


def test_metadata_describes_classes_and_features(exported: Exported) -> None:
    meta = session_metadata(exported.session)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["class_order"] == list(TRAIN)
    assert meta["feature_names"] == list(exported.spec.feature_names_)
    assert meta["latent_dims"] == 3
    assert meta["centres"] == [m.bc_centres_.shape[0] for m in exported.models.values()]
    props = {p.key: p.value for p in exported.proto.metadata_props}
    assert json.loads(props["motiond.class_order"]) == list(TRAIN)


def test_session_is_single_threaded_and_sequential(exported: Exported) -> None:
    opts = exported.session.get_session_options()
    assert opts.intra_op_num_threads == 1
    assert opts.inter_op_num_threads == 1
    assert opts.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL


def test_wrong_input_width_is_a_clear_error(exported: Exported) -> None:
    narrow = exported.held[:4, :-1]
    with pytest.raises(SpecError, match=r"takes \(N, 50\) feature frames.*shape \(4, 49\)"):
        run_projection(exported.session, narrow)
    # onnxruntime itself rejects it too, for a caller that bypasses run_projection.
    with pytest.raises(Exception, match="Expected: 50"):
        exported.session.run(None, {INPUT_NAME: narrow.astype(np.float32)})


def test_loader_rejects_missing_corrupt_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="not found"):
        load_session(tmp_path / "projection.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(BundleError, match="cannot load"):
        load_session(junk)
    # A valid ONNX model that is not ours: no motiond metadata.
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    opset = onnx.helper.make_opsetid("", 18)
    foreign = onnx.helper.make_model(
        graph, opset_imports=[opset], ir_version=onnx.helper.find_min_ir_version_for([opset])
    )
    path = save_projection(tmp_path / "foreign.onnx", foreign)
    with pytest.raises(BundleError, match="format version"):
        load_session(path)


def test_models_of_another_width_are_refused(exported: Exported) -> None:
    other = GPDM(n_rounds=1, log_every=0).fit(
        exported.spec.transform(exported.motions["run"])[:, :10]
    )
    with pytest.raises(SpecError, match="takes 10 features"):
        build_projection_graph(exported.spec, {"run": other})


def test_scaled_preprocessor_and_a_single_class(exported: Exported, tmp_path: Path) -> None:
    # scale="std" makes the graph's Div do real work; one class takes the graph's no-Split path.
    walk = exported.motions["walk"]
    spec = Preprocessor(target_rate=40.0, scale="std").fit(walk)
    models = {"walk": GPDM(n_rounds=5, log_every=0).fit(spec.transform(walk))}
    session = load_session(
        save_projection(tmp_path / "p.onnx", build_projection_graph(spec, models))
    )
    held = exported.held
    ref = project_reference(spec, models, held)
    np.testing.assert_allclose(run_projection(session, held), ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(
        run_projection(session, spec.features(walk))[:, 0], models["walk"].X_, rtol=0, atol=TOL
    )


def _fit_session(spec: Preprocessor, models: dict[str, GPDM]) -> ort.InferenceSession:
    return load_session(build_projection_graph(spec, models, fit_output=True).SerializeToString())


def _assert_fit_parity(got: np.ndarray, ref: np.ndarray) -> None:
    # float32 sums of squared residuals: relative to the largest cost, and on the log
    # scale the fit block takes. Measured: about 1e-6 and 3e-3 on these frames.
    assert got.dtype == np.float32
    assert np.abs(got - ref).max() < 1e-5 * ref.max()
    assert np.abs(np.log(got + FIT_FLOOR) - np.log(ref + FIT_FLOOR)).max() < 1e-2


def test_fit_output_matches_the_numpy_reconstruction_cost(exported: Exported) -> None:
    assert [o.name for o in exported.session.get_outputs()] == [OUTPUT_NAME]
    assert not has_fit_output(exported.session)
    assert session_metadata(exported.session)["outputs"] == [OUTPUT_NAME]
    with pytest.raises(SpecError, match="no fit output"):
        run_projection_fit(exported.session, exported.held)
    session = _fit_session(exported.spec, exported.models)
    assert [o.name for o in session.get_outputs()] == [OUTPUT_NAME, FIT_OUTPUT_NAME]
    assert session_metadata(session)["outputs"] == [OUTPUT_NAME, FIT_OUTPUT_NAME]
    lat, fit = run_projection_fit(session, exported.held)
    assert fit.shape == (exported.held.shape[0], 3)
    # The latents are the one-output graph's, the cost is fit_costs space by space.
    np.testing.assert_array_equal(lat, run_projection(exported.session, exported.held))
    z = (exported.held - exported.spec.mean_) / exported.spec.scale_
    ref = np.stack([fit_costs(m, z) for m in exported.models.values()], axis=1)
    np.testing.assert_array_equal(ref, fit_reference(exported.spec, exported.models, exported.held))
    want = np.stack(
        [m.reconstruction_cost(z, m.project(z)) for m in exported.models.values()], axis=1
    )
    np.testing.assert_array_equal(ref, want)
    _assert_fit_parity(fit, ref)
    # A class's own trial fits its own space better than the others' do.
    own = run_projection_fit(session, exported.spec.features(exported.motions["golf"]))[1]
    assert np.median(own[:, 1]) < np.median(own[:, [0, 2]])
    assert run_projection_fit(session, exported.held[:0])[1].shape == (0, 3)


def test_fit_output_with_reduced_projection_and_reconstruction(exported: Exported) -> None:
    spec = exported.spec
    poses = np.vstack([spec.transform(m) for m in exported.motions.values()])
    reduced = {k: reduce_centres(m, poses, 40)[0] for k, m in exported.models.items()}
    both = {k: reduce_reconstruction(m, poses, 12)[0] for k, m in reduced.items()}
    sizes = [m.rec_centres_.shape[0] for m in both.values()]
    assert sizes == [min(12, m.X_.shape[0]) for m in exported.models.values()]
    for models in (reduced, both):
        lat, fit = run_projection_fit(_fit_session(spec, models), exported.held)
        np.testing.assert_allclose(
            lat, project_reference(spec, models, exported.held), rtol=0, atol=TOL
        )
        _assert_fit_parity(fit, fit_reference(spec, models, exported.held))
    # The reduced GP mean is near the full one, not equal to it.
    full = fit_reference(spec, reduced, exported.held)
    approx = fit_reference(spec, both, exported.held)
    assert not np.array_equal(full, approx)
    assert np.median(np.abs(np.log(approx) - np.log(full))) < 0.1
