"""The bundle container: atomic writes, verified reads, pickle-free arrays."""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pytest

from motiond.errors import BundleError
from motiond.models.bundle import (
    BUNDLE_FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    arrays_to_npz,
    npz_to_arrays,
    read_bundle,
    sha256_bytes,
    write_bundle,
)


@pytest.fixture
def bundle_dir(tmp_path):
    files = {"projection.onnx": b"graph bytes", "protos/walk.npz": arrays_to_npz({"x": np.ones(3)})}
    return write_bundle(tmp_path / "model", files, {"classes": ["walk"], "window_s": 1.0})


def test_round_trip(bundle_dir) -> None:
    bundle = read_bundle(bundle_dir)
    assert bundle.manifest["format"] == BUNDLE_FORMAT
    assert bundle.manifest["format_version"] == FORMAT_VERSION
    assert bundle.manifest["classes"] == ["walk"]
    assert bundle.files == ("projection.onnx", "protos/walk.npz")
    assert bundle.read_bytes("projection.onnx") == b"graph bytes"
    entry = bundle.manifest["files"]["projection.onnx"]
    assert entry == {"sha256": sha256_bytes(b"graph bytes"), "bytes": 11}
    np.testing.assert_array_equal(npz_to_arrays(bundle.read_bytes("protos/walk.npz"))["x"], 1.0)


def test_a_changed_file_is_caught(bundle_dir) -> None:
    (bundle_dir / "projection.onnx").write_bytes(b"graph bytez")
    with pytest.raises(BundleError, match=r"'projection.onnx' has sha256 .* changed or damaged"):
        read_bundle(bundle_dir)


def test_a_missing_file_is_caught(bundle_dir) -> None:
    (bundle_dir / "protos" / "walk.npz").unlink()
    with pytest.raises(BundleError, match=r"'protos/walk\.npz' listed in the manifest is missing"):
        read_bundle(bundle_dir)


def _edit_manifest(bundle_dir, **changes) -> None:
    path = bundle_dir / MANIFEST
    manifest = json.loads(path.read_text())
    manifest.update(changes)
    path.write_text(json.dumps(manifest))


def test_version_and_format_are_checked(bundle_dir) -> None:
    _edit_manifest(bundle_dir, format_version=FORMAT_VERSION + 1)
    with pytest.raises(BundleError, match="version 2 is not supported"):
        read_bundle(bundle_dir)
    _edit_manifest(bundle_dir, format="something-else", format_version=FORMAT_VERSION)
    with pytest.raises(BundleError, match="expected 'motiond-bundle'"):
        read_bundle(bundle_dir)


def test_not_a_bundle(tmp_path) -> None:
    with pytest.raises(BundleError, match=r"no manifest\.json"):
        read_bundle(tmp_path)
    (tmp_path / MANIFEST).write_text("{not json")
    with pytest.raises(BundleError, match="cannot read the manifest"):
        read_bundle(tmp_path)


def test_names_stay_inside_the_bundle(tmp_path, bundle_dir) -> None:
    for bad in ("../escape", "/abs", "a/../b", MANIFEST):
        with pytest.raises(BundleError, match="not allowed"):
            write_bundle(tmp_path / "x", {bad: b""}, {})
    _edit_manifest(bundle_dir, files={"../outside": {"sha256": "0"}})
    with pytest.raises(BundleError, match="not allowed"):
        read_bundle(bundle_dir)


def test_writer_refuses_to_clobber_unless_asked(bundle_dir) -> None:
    with pytest.raises(BundleError, match="exists"):
        write_bundle(bundle_dir, {"a": b"1"}, {})
    write_bundle(bundle_dir, {"a": b"1"}, {"classes": []}, overwrite=True)
    bundle = read_bundle(bundle_dir)
    assert bundle.files == ("a",)
    assert not (bundle_dir / "projection.onnx").exists()
    assert [p.name for p in bundle_dir.parent.iterdir() if p.name.startswith(".")] == []


def test_reserved_and_non_json_fields_are_refused(tmp_path) -> None:
    with pytest.raises(BundleError, match="set by the bundle writer"):
        write_bundle(tmp_path / "a", {}, {"files": {}})
    with pytest.raises(BundleError, match="not JSON-ready"):
        write_bundle(tmp_path / "b", {}, {"threshold": float("nan")})
    assert not (tmp_path / "b").exists()


def test_arrays_never_pickle() -> None:
    with pytest.raises(BundleError, match="dtype object"):
        arrays_to_npz({"bad": np.array([{"a": 1}], dtype=object)})
    # An archive that needs pickle to read is refused too.
    buffer = io.BytesIO()
    np.savez(buffer, bad=np.array([{"a": 1}], dtype=object))
    with pytest.raises(BundleError, match="pickle-free"):
        npz_to_arrays(buffer.getvalue())
    data = npz_to_arrays(arrays_to_npz({"names": np.array(["walk", "run"]), "x": np.eye(2)}))
    assert data["names"].tolist() == ["walk", "run"]


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_a_bundle_directory_follows_the_umask(tmp_path, umask: int) -> None:
    old = os.umask(umask)
    try:
        path = write_bundle(tmp_path / "model", {"a.bin": b"x"}, {"classes": ["walk"]})
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o777 & ~umask
    assert (path / "a.bin").stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_bundle_read_is_the_bytes_verified(bundle_dir) -> None:
    bundle = read_bundle(bundle_dir)
    (bundle_dir / "projection.onnx").write_bytes(b"changed after the check")
    assert bundle.read_bytes("projection.onnx") == b"graph bytes"
    assert bundle.sha256 == sha256_bytes((bundle_dir / MANIFEST).read_bytes())
