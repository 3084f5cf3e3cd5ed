"""``motiond train``: data discovery, settings, the bundle and its parity contracts."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from motiond.daemon.pipeline import Pipeline, PipelineSettings
from motiond.daemon.protocol import FrameBlock
from motiond.errors import BundleError, ConfigError, SpecError
from motiond.io.loader import load_motion
from motiond.models.motion import Motion
from motiond.models.preprocess import Preprocessor
from motiond.models.recogniser import load_recogniser
from motiond.models.recognition import window_descriptors, window_sums
from motiond.trainer.augment import change_speed, mirror
from motiond.trainer.classfit import fit_class_models
from motiond.trainer.crossfit import crossfit_plan
from motiond.trainer.evaluate import evaluate
from motiond.trainer.gpdm import fit_costs
from motiond.trainer.labelled import LabelledFile, find_labelled
from motiond.trainer.train import (
    TrainConfig,
    _augmented_features,
    _unmirrorable,
    format_manifest,
    train,
    train_bundle,
)

pytestmark = pytest.mark.data

QUICK = TrainConfig(gpdm_rounds=3, max_frames=100)


def test_train_config_from_toml(tmp_path: Path) -> None:
    p = tmp_path / "train.toml"
    p.write_text('mode = "paper"\nwindow_seconds = 0.5\ngpdm_rounds = 7\n')
    cfg = TrainConfig.from_toml(p, gpdm_rounds=9, hop_seconds=None)
    assert (cfg.mode, cfg.window_frames, cfg.gpdm_rounds, cfg.hop_frames) == ("paper", 20, 9, 10)
    p.write_text("windw_seconds = 1\n")
    with pytest.raises(ConfigError, match="unknown settings"):
        TrainConfig.from_toml(p)
    with pytest.raises(ConfigError, match="mode"):
        TrainConfig(mode="fast")
    with pytest.raises(ConfigError, match="at least 2"):
        TrainConfig(window_seconds=0.01)
    with pytest.raises(ConfigError, match="longer than window_seconds"):
        TrainConfig(window_seconds=1.0, hop_seconds=2.0)
    with pytest.raises(ConfigError, match="n_jobs must not be 0"):
        TrainConfig(n_jobs=0)
    with pytest.raises(ConfigError, match="crossfit_init must be one of"):
        TrainConfig(crossfit_init="cold")
    for bad in (-1.0, float("nan"), "5"):
        with pytest.raises(ConfigError, match="rejection_k"):
            TrainConfig(rejection_k=bad)  # type: ignore[arg-type]
    assert TrainConfig().metric == "euclidean"
    for bad in (0, -1, 1.5, "2"):
        with pytest.raises(ConfigError, match="neighbours"):
            TrainConfig(neighbours=bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="metric must be one of"):
        TrainConfig(metric="cosine")
    for bad in (-0.1, 1.5, "0", True):
        with pytest.raises(ConfigError, match="metric_shrinkage"):
            TrainConfig(metric_shrinkage=bad)  # type: ignore[arg-type]
    p.write_text('root_joint = "Hips"\nexclude_joints = ["LeftHand", "RightHand"]\n')
    cfg = TrainConfig.from_toml(p)
    assert (cfg.root_joint, cfg.exclude_joints) == ("Hips", ("LeftHand", "RightHand"))
    for bad in ("LeftHand", 5, None, [""]):
        with pytest.raises(ConfigError, match="exclude_joints"):
            TrainConfig(exclude_joints=bad)  # type: ignore[arg-type]


def test_training_refuses_non_finite_values_and_mixed_units_naming_the_file(
    cmu_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["golf", "sit"])[:3]
    motions = {it.path: load_motion(it.path) for it in items}
    bad = items[1].path
    frames = motions[bad].frames.copy()
    frames[7, 4] = np.nan
    with pytest.raises(ConfigError, match=rf"{bad}: frame 7 channel \S+ is nan"):
        train(items, QUICK, motions={**motions, bad: motions[bad].replace(frames=frames)})
    metres = motions[bad].replace(length_unit_m=1.0)
    with pytest.raises(ConfigError, match=rf"mix length units: .* {bad} in 1 m"):
        train(items, QUICK, motions={**motions, bad: metres})
    # A file that states no unit is taken to share the others' (said in the log).
    first = items[0].path
    unit = motions[first].length_unit_m
    assert unit is not None
    with caplog.at_level("WARNING", logger="motiond.trainer.train"):
        trained = train(
            items, QUICK, motions={**motions, first: motions[first].replace(length_unit_m=None)}
        )
    assert "1 of 3 files state no length unit" in caplog.text
    assert trained.manifest["units"]["length_unit_m"] == unit


def test_bundle_manifest_and_verification(tiny_bundle: Path, tmp_path: Path) -> None:
    model = load_recogniser(tiny_bundle)
    m = model.manifest
    assert m["format"] == "motiond-bundle"
    assert m["format_version"] == 1
    assert set(m["files"]) == {
        "projection.onnx",
        "prototypes.npz",
        "preprocess.json",
        "latents.npz",
    }
    assert m["classes"] == ["walk", "golf", "sit"] == list(model.classes)
    assert set(m["thresholds"]) == set(m["classes"])
    assert len(m["channels"]) == 50
    assert m["frame_rate"] == 40.0
    assert m["input_frame_rate"] == 120.0
    assert m["window"] == {"seconds": 1.0, "frames": 40}
    assert m["hop"]["frames"] == 10
    assert m["training"]["n_files"] == len(m["training"]["files"]) > 0
    assert all(np.isfinite(v["objective"]) for v in m["training"]["fits"].values())
    # Euclidean matching of the nearest prototype is the default.
    assert m["matching"] == {
        "normalization": "zscore",
        "rejection_k": 5.0,
        "metric": "euclidean",
        "shrinkage": 0.0,
        "neighbours": 1,
    }
    assert (model.matcher.metric, model.matcher.neighbours) == ("euclidean", 1)
    np.testing.assert_array_equal(
        model.matcher.transform_, np.eye(model.matcher.prototypes_.shape[1])
    )

    broken = tmp_path / "broken"
    shutil.copytree(tiny_bundle, broken)
    data = bytearray((broken / "prototypes.npz").read_bytes())
    data[-10] ^= 0xFF
    (broken / "prototypes.npz").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        load_recogniser(broken)

    newer = tmp_path / "newer"
    shutil.copytree(tiny_bundle, newer)
    manifest = json.loads((newer / "manifest.json").read_text())
    manifest["format_version"] = 99
    (newer / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="version 99"):
        load_recogniser(newer)


@pytest.fixture(scope="module")
def quick(cmu_dir: Path) -> tuple[list[LabelledFile], object]:
    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["golf", "sit"])
    return items, train(items[:-1], QUICK)


def test_within_metric_bundle_matches_in_the_learned_space(quick: tuple, tmp_path: Path) -> None:
    items, _ = quick
    cfg = replace(QUICK, metric="within", neighbours=3, crossfit_folds=0)
    trained = train_bundle(tmp_path / "within", items[:-1], cfg)
    m = trained.manifest["matching"]
    assert (m["metric"], m["shrinkage"], m["neighbours"]) == ("within", 0.0, 3)
    matcher = load_recogniser(tmp_path / "within").matcher
    assert (matcher.metric, matcher.neighbours) == ("within", 3)
    assert not np.allclose(matcher.transform_, np.eye(matcher.transform_.shape[0]))
    # A class's distance: the mean over its 3 nearest prototypes after the map.
    rng = np.random.default_rng(0)
    g = matcher.prototypes_.shape[1]
    probe = matcher.mean_ + matcher.scale_ * (
        matcher.prototypes_[:5] + 0.3 * rng.standard_normal((5, g))
    )
    mapped = (probe - matcher.mean_) / matcher.scale_ @ matcher.transform_
    protos = matcher.prototypes_ @ matcher.transform_
    d = np.sqrt(((mapped[:, None, :] - protos[None]) ** 2).sum(-1))
    want = np.stack(
        [
            np.sort(d[:, matcher.proto_class_ == c], axis=1)[:, :3].mean(axis=1)
            for c in range(len(matcher.classes_))
        ],
        axis=1,
    )
    np.testing.assert_allclose(matcher.class_distances(probe), want, rtol=1e-3, atol=1e-3)


def test_onnx_projection_equals_numpy_on_real_frames(quick: tuple) -> None:
    items, trained = quick
    model = trained.model
    motion = load_motion(items[-1].path)  # not trained on
    feats = model.preprocessor.features(motion)
    z = (feats - model.preprocessor.mean_) / model.preprocessor.scale_
    onnx_latents = model.project(feats)
    for i, space in enumerate(model.spaces):
        ref = trained.class_models[space].project(z)
        scale = np.abs(ref).max()
        np.testing.assert_allclose(onnx_latents[:, i], ref, atol=1e-4 * max(scale, 1.0))


def test_projecting_training_frames_reproduces_fitted_latents(quick: tuple) -> None:
    _, trained = quick
    for space, gpdm in trained.class_models.items():
        # Back-constrained: the fitted latents are the projection of the training poses.
        poses = gpdm.bc_centres_ + gpdm.mean_
        feats = poses * trained.model.preprocessor.scale_ + trained.model.preprocessor.mean_
        got = trained.model.project(feats)[:, trained.model.spaces.index(space)]
        scale = np.abs(gpdm.X_).max()
        np.testing.assert_allclose(got, gpdm.X_, atol=1e-4 * scale)


def test_save_load_classify_equals_in_memory(quick: tuple, tmp_path: Path) -> None:
    items, trained = quick
    out = tmp_path / "b"
    from motiond.models.bundle import write_bundle

    write_bundle(out, trained.files, trained.manifest)
    loaded = load_recogniser(out)
    test = items[-1:]
    a = evaluate(trained.model, test)
    b = evaluate(loaded, test)
    pa = a.predictions[str(test[0].path)]
    pb = b.predictions[str(test[0].path)]
    assert len(pa) == len(pb) > 0
    assert [p.label for p in pa] == [p.label for p in pb]
    assert [p.distance for p in pa] == [p.distance for p in pb]


def _latents_and_fit(model, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The graph's latents and, where the descriptors have the fit block, its fit costs."""
    if model.uses_fit:
        lat, fit = model.project_with_fit(feats)
        return lat.astype(np.float64), fit.astype(np.float64)
    return model.project(feats).astype(np.float64), None


def _own_class_distances(trained, item, *, held_out: bool, transform=None) -> np.ndarray:
    """Distances of a training trial's windows to its own class, latents as train made them.

    ``transform``: the trial's motion changed first (an augmented copy).
    """
    model = trained.model
    prep = model.preprocessor
    motion = load_motion(item.path)
    feats = prep.features(motion if transform is None else transform(motion))
    lat, fit = _latents_and_fit(model, feats)
    if held_out:
        z = (feats - prep.mean_) / prep.scale_
        for space, held in trained.held_out.get(item.path, {}).items():
            lat[:, model.spaces.index(space)] = held.project(z)
            if fit is not None:
                fit[:, model.spaces.index(space)] = fit_costs(held.model, z)
    sums = window_sums(lat, model.spec.window, trained.manifest["prototype_hop_frames"], extras=fit)
    desc = window_descriptors(model.spec, sums)
    assert desc.shape[1] == model.matcher.prototypes_.shape[1]
    return model.matcher.class_distances(desc)[:, model.matcher.classes_.index(item.label)]


def test_without_crossfitting_prototypes_are_the_full_models_descriptors(quick: tuple) -> None:
    items, _ = quick
    trained = train(items[:-1], replace(QUICK, crossfit_folds=0))
    assert trained.held_out == {}
    assert trained.manifest["training"]["crossfit"]["fits"] == {}
    # Every window of a training trial is a prototype: distance 0 to its own class.
    # (float32 matching: a distance of 0 reads as sqrt of the rounding, below 0.01)
    d = _own_class_distances(trained, items[0], held_out=False)
    np.testing.assert_allclose(d, 0.0, atol=1e-2)


def test_the_carried_schedule_reaches_the_class_fits(quick: tuple) -> None:
    items, restarted = quick
    carried = train(items[:-1], replace(QUICK, gpdm_warm_start=True, crossfit_folds=0))
    assert carried.manifest["training"]["config"]["gpdm_warm_start"] is True
    golf = [it for it in items[:-1] if it.label == "golf"]
    prep = carried.model.preprocessor
    want = fit_class_models(
        {"golf": [(prep.features(load_motion(it.path)) - prep.mean_) / prep.scale_ for it in golf]},
        prep,
        max_frames=QUICK.max_frames,
        gpdm_params={
            "n_rounds": QUICK.gpdm_rounds,
            "bc_width_scale": QUICK.bc_width_scale,
            "warm_start": True,
        },
        seed=QUICK.seed,
    ).models["golf"]
    got = carried.class_models["golf"]
    assert got.warm_start
    assert not restarted.class_models["golf"].warm_start
    np.testing.assert_allclose(got.X_, want.X_, rtol=1e-9, atol=1e-12)
    # Three rounds are enough for the two schedules to part.
    assert not np.allclose(restarted.class_models["golf"].X_, want.X_, atol=1e-3)
    with pytest.raises(ConfigError, match="gpdm_warm_start"):
        TrainConfig(gpdm_warm_start="yes")  # type: ignore[arg-type]


def test_subject_coverage_reaches_the_class_fits(cmu_dir: Path) -> None:
    # Eight walks of four people, five of them of one; 100 frames have room for
    # two 40-frame segments. At seed 2 the trials' order picks two of the five.
    walks = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["walk"])
    assert len({it.group for it in walks}) == 4
    by_trial = replace(QUICK, crossfit_folds=0, augment=(), seed=2)
    fits = train(walks, by_trial).manifest["training"]["fits"]["walk"]
    assert (fits["trials_used"], fits["subjects_used"]) == (2, 1)
    cfg = replace(by_trial, segment_coverage="subject")
    trained = train(walks, cfg)
    fits = trained.manifest["training"]["fits"]["walk"]
    assert (fits["trials_used"], fits["subjects_used"]) == (2, 2)
    assert trained.manifest["training"]["config"]["segment_coverage"] == "subject"
    header, row = (
        line
        for line in format_manifest(trained.manifest).splitlines()
        if line.startswith(("class ", "walk "))
    )
    at = header.index(" people") + 1  # right-aligned under its heading
    assert (row[at - 7 : at - 1].strip(), row[at : at + 6].strip()) == ("2", "2")
    prep = trained.model.preprocessor
    want = fit_class_models(
        {
            "walk": [
                (prep.features(load_motion(it.path)) - prep.mean_) / prep.scale_ for it in walks
            ]
        },
        prep,
        max_frames=QUICK.max_frames,
        gpdm_params={"n_rounds": QUICK.gpdm_rounds, "bc_width_scale": QUICK.bc_width_scale},
        seed=cfg.seed,
        groups={"walk": [it.group for it in walks]},
    )
    np.testing.assert_allclose(trained.class_models["walk"].X_, want.models["walk"].X_, atol=1e-9)
    with pytest.raises(ConfigError, match="segment_coverage must be one of"):
        TrainConfig(segment_coverage="person")


def test_crossfitted_prototypes_come_from_models_that_never_saw_the_trial(quick: tuple) -> None:
    items, trained = quick  # cross-fitted by default
    assert trained.manifest["training"]["crossfit"]["fits"] == {"golf": 4, "sit": 3}
    for item in items[:-1]:
        spaces = trained.held_out[item.path]
        assert item.label in spaces  # its own class's space at least
        prep = trained.model.preprocessor
        z = (prep.features(load_motion(item.path)) - prep.mean_) / prep.scale_
        for gpdm in (held.model for held in spaces.values()):
            # No pose of the trial is a centre of the held-out fit.
            d2 = ((z[:, None, :] - (gpdm.bc_centres_ + gpdm.mean_)[None]) ** 2).sum(-1)
            assert d2.min() > 1e-6
        np.testing.assert_allclose(
            _own_class_distances(trained, item, held_out=True), 0.0, atol=1e-2
        )
    # Through the full models the same windows are no longer prototypes.
    assert _own_class_distances(trained, items[0], held_out=False).max() > 0.1


def test_scratch_held_out_fits_are_ordinary_fits_aligned_to_the_full_model(quick: tuple) -> None:
    items, warm = quick
    golf = [it for it in items[:-1] if it.label == "golf"]
    trained = train(items[:-1], replace(QUICK, crossfit_init="scratch", crossfit_align=True))
    crossfit = trained.manifest["training"]["crossfit"]
    assert (crossfit["init"], crossfit["align"]) == ("scratch", True)
    assert warm.manifest["training"]["crossfit"]["init"] == "full"
    prep = trained.model.preprocessor
    held = crossfit_plan({"golf": golf}, items[:-1], QUICK.crossfit_folds)[0].held
    rest = [
        (prep.features(load_motion(it.path)) - prep.mean_) / prep.scale_
        for it in golf
        if it.path not in held
    ]
    want = fit_class_models(
        {"golf": rest},
        prep,
        max_frames=QUICK.max_frames,
        gpdm_params={"n_rounds": QUICK.gpdm_rounds, "bc_width_scale": QUICK.bc_width_scale},
        seed=QUICK.seed,
    ).models["golf"]
    fit = trained.held_out[held[0]]["golf"]
    np.testing.assert_allclose(fit.model.X_, want.X_, rtol=1e-9, atol=1e-12)
    # The warm-started fit of the same fold keeps the full model's latents instead.
    assert not np.allclose(warm.held_out[held[0]]["golf"].model.X_, want.X_, atol=1e-3)
    # Aligned, the held-out fit's latents of the poses both models saw lie nearer the
    # full model's than as fitted, and the manifest reports that residual.
    poses = np.vstack(rest)
    full = trained.class_models["golf"].project(poses)
    err_raw = np.sqrt(((fit.model.project(poses) - full) ** 2).sum(1).mean())
    err_aligned = np.sqrt(((fit.project(poses) - full) ** 2).sum(1).mean())
    assert err_aligned < err_raw
    assert len(crossfit["align_rms"]["golf"]) == crossfit["fits"]["golf"]
    np.testing.assert_allclose(crossfit["align_rms"]["golf"][0], fit.alignment.rms, atol=1e-4)


def test_augmented_copies_add_prototypes_and_leave_the_fits(quick: tuple) -> None:
    items, _ = quick
    base = replace(QUICK, crossfit_folds=0, augment=())
    cache: dict = {}
    plain = train(items[:-1], base, model_cache=cache)
    n_fits = len(cache)
    cfg = replace(base, augment=("speed", "mirror"), augment_speeds=(0.8, 1.25))
    assert cfg.augment == ("mirror", "speed")  # applied in one order, whatever the order given
    aug = train(items[:-1], cfg, model_cache=cache)
    assert len(cache) == n_fits  # the same class fits: prototypes only
    for space in plain.class_models:
        np.testing.assert_array_equal(aug.class_models[space].X_, plain.class_models[space].X_)
    copies = aug.manifest["training"]["augment"]
    assert copies["copies"] == [
        "mirror",
        "speed 0.8",
        "speed 1.25",
        "mirror+speed 0.8",
        "mirror+speed 1.25",
    ]
    n_plain = plain.manifest["training"]["prototypes"]
    assert aug.manifest["training"]["prototypes"] == n_plain + copies["prototypes"]
    assert copies["prototypes"] > 4 * n_plain  # slower copies give more windows, faster fewer
    assert aug.manifest["training"]["config"]["augment"] == ("mirror", "speed")
    assert plain.manifest["training"]["augment"] == {
        "copies": [],
        "prototypes": 0,
        "unmirrored": 0,
    }
    # Each copy's windows are prototypes of the trial's class: distance 0 to it.
    item = items[0]
    for transform in (mirror, lambda m: change_speed(mirror(m), 1.25)):
        d = _own_class_distances(aug, item, held_out=False, transform=transform)
        np.testing.assert_allclose(d, 0.0, atol=1e-2)
        assert _own_class_distances(plain, item, held_out=False, transform=transform).max() > 0.1


def test_augment_fits_fits_the_class_models_on_the_copies_too(quick: tuple) -> None:
    items, _ = quick
    sit = [it for it in items if it.label == "sit"]
    cfg = replace(
        QUICK, crossfit_folds=2, augment=("mirror",), projection_centres=0, max_frames=240
    )
    plain = train(sit, cfg)
    fitted = train(sit, replace(cfg, augment_fits=True))
    a = plain.manifest["training"]["fits"]["sit"]["frames_available"]
    b = fitted.manifest["training"]["fits"]["sit"]["frames_available"]
    assert b == 2 * a
    prep = fitted.model.preprocessor

    def nearest(gpdm, motion: Motion) -> float:
        """Squared distance from the motion's poses to the nearest centre of the fit."""
        z = (prep.features(motion) - prep.mean_) / prep.scale_
        return float(((z[:, None, :] - (gpdm.bc_centres_ + gpdm.mean_)[None]) ** 2).sum(-1).min())

    # Some centres of the full fit are mirrored poses; none of the plain fit is.
    motions = [load_motion(it.path) for it in sit]
    assert min(nearest(fitted.class_models["sit"], mirror(m)) for m in motions) < 1e-8
    assert min(nearest(plain.class_models["sit"], mirror(m)) for m in motions) > 1e-6
    # The held-out fits take the copies of the trials they keep, never of those they hold out.
    for item, motion in zip(sit, motions, strict=True):
        assert nearest(fitted.held_out[item.path]["sit"].model, mirror(motion)) > 1e-6


def test_augment_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="augment must be a list of names among"):
        TrainConfig(augment=("flip",))
    with pytest.raises(ConfigError, match="twice"):
        TrainConfig(augment=("mirror", "mirror"))
    with pytest.raises(ConfigError, match="augment_speeds"):
        TrainConfig(augment_speeds=(0.1,))
    with pytest.raises(ConfigError, match="augment_speeds"):
        TrainConfig(augment_speeds=())
    with pytest.raises(ConfigError, match="mirror_axis"):
        TrainConfig(mirror_axis="w")
    with pytest.raises(ConfigError, match="augment_fits"):
        TrainConfig(augment_fits="yes")  # type: ignore[arg-type]
    assert TrainConfig(augment=["mirror"]).augment == ("mirror",)  # a TOML list


def test_a_cached_class_model_projects_as_a_fresh_fit(quick: tuple) -> None:
    # Two "folds" share the golf trials and differ in the sit ones, so their
    # preprocessing means differ; golf's GPDM comes from the cache in the second.
    items, _ = quick
    golf = [it for it in items if it.label == "golf"]
    sit = [it for it in items if it.label == "sit"]
    assert golf
    assert len(sit) >= 2
    cfg = replace(QUICK, projection_centres=0)
    cache: dict = {}
    first = train(golf + sit[:1], cfg, model_cache=cache)
    cached = train(golf + sit[1:], cfg, model_cache=cache)
    fresh = train(golf + sit[1:], cfg)
    shift = np.abs(first.model.preprocessor.mean_ - fresh.model.preprocessor.mean_).max()
    assert shift > 0.1  # the means do differ
    feats = fresh.model.preprocessor.features(load_motion(golf[0].path))
    g = list(fresh.model.spaces).index("golf")
    want = fresh.model.project(feats)[:, g]
    got = cached.model.project(feats)[:, g]
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max())
    assert cached.manifest["thresholds"]["golf"] == pytest.approx(
        fresh.manifest["thresholds"]["golf"], rel=1e-4
    )


def test_another_root_joint_name_trains_the_same_model(quick: tuple) -> None:
    # As a BVH file names its root "Hips": the same frames under other names.
    items, _ = quick

    def renamed(motion: Motion) -> Motion:
        channels = [c.replace("root.", "Hips.", 1) for c in motion.channels]
        orders = {("Hips" if j == "root" else j): o for j, o in motion.rotation_orders.items()}
        return motion.replace(channels=tuple(channels), rotation_orders=orders)

    train_items = items[:-1]
    cmu = {it.path: load_motion(it.path) for it in train_items}
    bvh_like = {p: renamed(m) for p, m in cmu.items()}
    want = train(train_items, QUICK, motions=cmu)
    with pytest.raises(SpecError, match="root joint 'root'"):
        train(train_items, QUICK, motions=bvh_like)
    got = train(train_items, replace(QUICK, root_joint="Hips"), motions=bvh_like)
    assert got.model.preprocessor.root_joint == "Hips"
    assert got.manifest["thresholds"] == want.manifest["thresholds"]
    probe = load_motion(items[-1].path)
    np.testing.assert_array_equal(
        got.model.project(got.model.preprocessor.features(renamed(probe))),
        want.model.project(want.model.preprocessor.features(probe)),
    )


def test_reduced_projection_is_what_the_bundle_runs(quick: tuple) -> None:
    items, full = quick
    cfg = TrainConfig(gpdm_rounds=3, max_frames=100, projection_centres=30)
    trained = train(items[:-1], cfg, model_cache={})
    model = trained.model
    report = trained.manifest["training"]["centres"]
    assert set(report) == set(model.spaces)
    assert all(r["before"] > r["after"] == 30 for r in report.values())
    assert all(0 < r["rms_error"] <= r["max_error"] < 1 for r in report.values())
    assert json.loads(model.session.get_modelmeta().custom_metadata_map["motiond.centres"]) == [
        30
    ] * len(model.spaces)
    # The graph is the reduced numpy map, on frames of a trial not trained on.
    feats = model.preprocessor.features(load_motion(items[-1].path))
    z = (feats - model.preprocessor.mean_) / model.preprocessor.scale_
    got = model.project(feats)
    for i, space in enumerate(model.spaces):
        ref = trained.class_models[space].project(z)
        np.testing.assert_allclose(got[:, i], ref, atol=1e-4 * max(np.abs(ref).max(), 1.0))
        # ... and close to the full map, as the manifest says.
        whole = full.class_models[space].project(z)
        rms = np.sqrt(np.mean((got[:, i] - whole) ** 2)) / whole.std()
        assert rms < 0.1, (space, rms)
    # Prototypes come from the reduced graph (in the spaces no held-out fit describes).
    np.testing.assert_allclose(
        _own_class_distances(trained, items[0], held_out=True), 0.0, atol=1e-2
    )
    assert trained.manifest["training"]["config"]["projection_centres"] == 30


def test_paper_mode_has_one_shared_space(cmu_dir: Path, tmp_path: Path) -> None:
    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=["golf", "walk"])
    cfg = TrainConfig(mode="paper", gpdm_rounds=3, max_frames=100)
    trained = train_bundle(tmp_path / "paper", items, cfg)
    model = load_recogniser(tmp_path / "paper")
    assert model.spaces == ("shared",)
    assert model.spec.blocks == ("invariants",)
    assert model.spec.scale == "raw"
    assert model.manifest["matching"]["normalization"] == "max"
    assert model.matcher.prototypes_.shape[1] == 4
    assert 0 < trained.manifest["training"]["fits"]["shared"]["frames_used"] <= 100


def test_a_skeleton_that_cannot_be_mirrored_is_not(quick: tuple) -> None:
    items, _ = quick
    motion = items[0].load()
    assert _unmirrorable(motion) is None
    # The CMU side prefixes renamed: no joint's swapped name is another joint.
    unsided = {
        j: ({"l": "a", "r": "b"}[j[0]] + j[1:] if j[0] in "lr" and j != "root" else j)
        for j in motion.rotation_orders
    }
    renamed = Motion(
        motion.frames,
        tuple(f"{unsided.get(j, j)}.{a}" for j, a in (c.rsplit(".", 1) for c in motion.channels)),
        motion.frame_rate,
        rotation_orders={unsided[j]: o for j, o in motion.rotation_orders.items()},
        up_axis=motion.up_axis,
    )
    assert len(set(renamed.channels)) == len(renamed.channels)
    assert "no left/right pair" in str(_unmirrorable(renamed))
    # A side without its counterpart's channels: not mirrored either, and it says why.
    lopsided = Motion(
        motion.frames[:, :-1],
        motion.channels[:-1],
        motion.frame_rate,
        rotation_orders=motion.rotation_orders,
        up_axis=motion.up_axis,
    )
    assert "has no mirror channel" in str(_unmirrorable(lopsided))
    cfg = replace(QUICK, augment=("mirror", "speed"), augment_speeds=(0.8,))
    prep = Preprocessor(exclude_joints=()).fit([renamed])
    copies = _augmented_features(items[0], renamed, prep, cfg)
    assert len(copies) == 1  # the speed copy only, no mirror image nor its speed copy
    np.testing.assert_allclose(copies[0], prep.features(change_speed(renamed, 0.8)))
    assert len(_augmented_features(items[0], motion, Preprocessor().fit([motion]), cfg)) == 3


def test_train_learns_from_each_span_alone(cmu_dir: Path, tmp_path: Path) -> None:
    golf, sit = (
        find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=[c])[:2] for c in ("golf", "sit")
    )
    name = golf[0].path.relative_to(cmu_dir)
    table = tmp_path / "spans.tsv"
    table.write_text(
        "file\tlabel\tstart\tend\n"
        f"{name}\tgolf\t0\t2\n{name}\tsit\t2\t3.7\n"
        + "".join(f"{it.path.relative_to(cmu_dir)}\t{it.label}\t\t\n" for it in golf[1:] + sit)
    )
    items = find_labelled(cmu_dir, table)
    trained = train(items, QUICK)
    model, hop = trained.model, trained.manifest["prototype_hop_frames"]

    def descriptors(motion: Motion) -> np.ndarray:
        lat, fit = _latents_and_fit(model, model.preprocessor.features(motion))
        return window_descriptors(model.spec, window_sums(lat, model.spec.window, hop, extras=fit))

    # The prototypes are the windows of each span as a trial piece of its own (and
    # of its mirror image, as many).
    assert trained.manifest["training"]["prototypes"] == 2 * sum(
        descriptors(it.load()).shape[0] for it in items
    )
    assert trained.manifest["training"]["per_class"]["sit"]["prototypes"] == 2 * sum(
        descriptors(it.load()).shape[0] for it in items if it.label == "sit"
    )
    assert f"{golf[0].path}[2-3.7 s]" in trained.manifest["training"]["files"]
    # No prototype is a window that crosses the span boundary at 2 s (80 frames at 40 Hz).
    whole = descriptors(golf[0].load_file())
    w = model.spec.window
    starts = np.arange(whole.shape[0]) * hop
    crossing = whole[(starts < 80) & (starts + w > 80)]
    assert crossing.shape[0] > 0
    assert model.matcher.class_distances(crossing).min() > 0.05


def test_the_label_rule_is_recorded_in_the_manifest_and_checked(tiny_bundle: Path) -> None:
    model = load_recogniser(tiny_bundle)
    assert model.manifest["label_rule"] == {
        "rule": "hysteresis",
        "margin": 1.0,
        "windows": 2,
        "onset_margin": 0.5,
    }
    # No onset: the rule's own parameters only (what older bundles hold).
    assert TrainConfig(onset_margin=0.0).label_rule_spec() == {
        "rule": "hysteresis",
        "margin": 1.0,
        "windows": 2,
    }
    with pytest.raises(ConfigError, match="onset_margin"):
        TrainConfig(onset_margin=-0.5)
    assert TrainConfig(label_rule="forward", switch_cost=3.0).label_rule_spec() == {
        "rule": "forward",
        "switch_cost": 3.0,
        "onset_margin": 0.5,
    }
    assert TrainConfig(
        label_rule="majority", smoothing_windows=3, onset_margin=1.0
    ).label_rule_spec() == {"rule": "majority", "windows": 3, "onset_margin": 1.0}
    with pytest.raises(ConfigError, match="hysteresis_windows"):
        TrainConfig(hysteresis_windows=0)
    with pytest.raises(ConfigError, match="label_rule must be one of"):
        TrainConfig(label_rule="vote")
    with pytest.raises(ConfigError, match="switch_cost"):
        TrainConfig(label_rule="forward", switch_cost=-1.0)
    broken = replace(model, manifest={**model.manifest, "label_rule": {"rule": "vote"}})
    with pytest.raises(BundleError, match="label_rule: label rule must be one of"):
        broken.label_rule  # noqa: B018


def test_fit_block_bundle_runs_the_graphs_fit_output(quick: tuple, tmp_path: Path) -> None:
    items, plain = quick
    # Without cross-fitting, so that training windows are prototypes (distance 0).
    cfg = replace(
        QUICK,
        descriptor_blocks=("invariants", "centroid", "fit"),
        fit_centres=12,
        crossfit_folds=0,
    )
    trained = train(items[:-1], cfg)
    model = trained.model
    assert model.spec.blocks == ("invariants", "centroid", "fit")
    assert trained.manifest["features"]["blocks"] == ["invariants", "centroid", "fit"]
    # (a tuple in memory, a JSON list once written)
    assert list(trained.manifest["training"]["config"]["descriptor_blocks"]) == [
        "invariants",
        "centroid",
        "fit",
    ]
    assert model.matcher.prototypes_.shape[1] == 8 * len(model.spaces)
    assert all(r["fit"]["after"] == 12 for r in trained.manifest["training"]["centres"].values())
    # The default descriptors have the block; a bundle without it keeps a one-output graph.
    assert plain.model.uses_fit
    without = train(items[:-1], replace(QUICK, descriptor_blocks=("invariants", "centroid")))
    assert not without.model.uses_fit
    assert len(without.model.session.get_outputs()) == 1
    # The graph's fit output is fit_costs of the bundle's (reduced) GPDMs.
    feats = model.preprocessor.features(load_motion(items[-1].path))
    z = (feats - model.preprocessor.mean_) / model.preprocessor.scale_
    lat, fit = model.project_with_fit(feats)
    np.testing.assert_array_equal(lat, model.project(feats))
    for i, space in enumerate(model.spaces):
        ref = fit_costs(trained.class_models[space], z)
        np.testing.assert_allclose(fit[:, i], ref, rtol=1e-3, atol=1e-5 * ref.max())
    # Streaming through the daemon's Pipeline (the accumulator's extras) gives the
    # prototypes back: a training trial's windows sit at distance 0 from its class.
    first = items[0]
    preds = evaluate(model, [first]).predictions[str(first.path)]
    assert preds
    assert max(p.distance for p in preds) < 1e-2
    # A trial not trained on, whole in one batch projected in chunks of 7 frames: the
    # windows evaluate's frame-by-frame run gives (distances away from 0, where the
    # float32 matching's rounding would dominate).
    held = items[-1]
    want = evaluate(model, [held]).predictions[str(held.path)]
    motion = load_motion(held.path)
    frames = np.ascontiguousarray(motion.frames, dtype=np.float32)
    pipe = Pipeline(model, PipelineSettings(batch_max_frames=7))
    block = FrameBlock("t", 0, 0.0, frames, tuple(motion.channels), float(motion.frame_rate))
    got, _, stats = pipe.process([block])
    assert max(stats.inference_frames) <= 7 < sum(stats.inference_frames)
    got += pipe.flush("t")[0]
    assert len(want) > 3
    assert min(p.distance for p in want) > 0.1
    assert [(p.frames, p.raw_label) for p in got] == [(p.frames, p.raw_label) for p in want]
    np.testing.assert_allclose([p.distance for p in got], [p.distance for p in want], rtol=1e-4)
    # ... as the batch window sums do.
    lat, fit = model.project_with_fit(model.preprocessor.features(load_motion(first.path)))
    sums = window_sums(lat, model.spec.window, trained.manifest["prototype_hop_frames"], extras=fit)
    d = model.matcher.class_distances(window_descriptors(model.spec, sums))
    np.testing.assert_allclose(d[:, model.matcher.classes_.index(first.label)], 0.0, atol=1e-2)
    # Saved and loaded, it classifies as in memory.
    from motiond.models.bundle import write_bundle

    write_bundle(tmp_path / "b", trained.files, trained.manifest)
    loaded = load_recogniser(tmp_path / "b")
    assert loaded.uses_fit
    again = evaluate(loaded, [held]).predictions[str(held.path)]
    assert [p.distance for p in again] == [p.distance for p in want]


def test_fit_block_needs_the_graphs_fit_output(quick: tuple, tmp_path: Path) -> None:
    items, _ = quick
    trained = train(items[:-1], replace(QUICK, descriptor_blocks=("invariants", "centroid")))
    from motiond.models.bundle import write_bundle

    manifest = json.loads(json.dumps(trained.manifest))
    manifest["features"]["blocks"] = ["invariants", "centroid", "fit"]
    write_bundle(tmp_path / "b", trained.files, manifest)
    with pytest.raises(BundleError, match="no fit output"):
        load_recogniser(tmp_path / "b")
    for bad in (("cost",), ("fit", "fit"), "fit"):
        with pytest.raises(ConfigError, match="descriptor_blocks"):
            TrainConfig(descriptor_blocks=bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="fit_centres"):
        TrainConfig(fit_centres=-1)
