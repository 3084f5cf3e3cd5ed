"""The model bundle container: a directory of files and a manifest that vouches for them.

A bundle is what ``motiond train`` writes and ``motiond serve`` loads. This
module knows only the container: which files there are, their sha256, the
format and its version, and the manifest's other fields as given. What the
files hold (the projection graph, the prototypes) is for their own readers.

Layout::

    BUNDLE/
      manifest.json        {"format": "motiond-bundle", "format_version": 1,
                            "created": "2026-12-13T20:43:00Z",
                            "files": {"projection.onnx": {"sha256": "...", "bytes": 123}, ...},
                            ...other fields...}
      projection.onnx
      prototypes.npz

Reading a bundle checks the format name, the version, that every listed file
is there with its hash, and that no name leaves the directory; anything else
is a :class:`~motiond.errors.BundleError` that says which check failed.
Arrays travel as ``.npz`` written and read without pickle.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import secrets
import shutil
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from numpy.typing import NDArray

from motiond.errors import BundleError

BUNDLE_FORMAT = "motiond-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: Manifest keys this module owns; callers may not set them.
RESERVED_KEYS = frozenset({"format", "format_version", "created", "files"})


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def _check_name(name: str) -> str:
    """A file name inside the bundle: relative, no ``..``, not the manifest."""
    pure = PurePosixPath(name)
    if (
        not name
        or pure.is_absolute()
        or any(part in ("..", "") for part in pure.parts)
        or "\\" in name
        or name == MANIFEST
    ):
        raise BundleError(
            f"bundle file name {name!r} is not allowed: names are relative paths inside "
            f"the bundle, without '..', and {MANIFEST!r} is the bundle's own"
        )
    return str(pure)


def write_bundle(
    path: str | Path,
    files: Mapping[str, bytes],
    manifest: Mapping[str, Any],
    *,
    overwrite: bool = False,
) -> Path:
    """Write a bundle directory atomically.

    Parameters
    ----------
    path : directory to create
    files : mapping name -> bytes
        The bundle's files (names may contain ``/`` for subfolders).
    manifest : mapping
        JSON-ready fields for ``manifest.json`` besides the reserved
        ``format``, ``format_version``, ``created`` and ``files``.
    overwrite : bool
        Replace an existing bundle at ``path``.

    Returns
    -------
    Path
        The bundle directory.
    """
    target = Path(path)
    clash = RESERVED_KEYS & set(manifest)
    if clash:
        raise BundleError(f"manifest fields {sorted(clash)} are set by the bundle writer itself")
    if target.exists() and not overwrite:
        raise BundleError(
            f"{target} exists; pass overwrite=True (motiond train --overwrite) to replace it"
        )
    names = {_check_name(n): data for n, data in files.items()}
    record = {
        "format": BUNDLE_FORMAT,
        "format_version": FORMAT_VERSION,
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "files": {
            n: {"sha256": sha256_bytes(d), "bytes": len(d)} for n, d in sorted(names.items())
        },
        **dict(manifest),
    }
    try:
        text = json.dumps(record, indent=2, sort_keys=False, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise BundleError(f"manifest is not JSON-ready: {exc}") from exc
    target.parent.mkdir(parents=True, exist_ok=True)
    # Build beside the target and rename, so a reader never sees half a bundle.
    # Not mkdtemp, whose 0700 would stay with the bundle: made like any directory
    # (the umask decides), a daemon running as another user can read it.
    staging = target.with_name(f".{target.name}.{secrets.token_hex(8)}")
    staging.mkdir()
    try:
        for name, data in names.items():
            dest = staging / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            _write_durably(dest, data)
        _write_durably(staging / MANIFEST, text.encode("utf-8"))
        for folder, _, _ in os.walk(staging, topdown=False):  # subfolders, then staging
            _fsync_dir(Path(folder))
        if target.exists():
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, target)
        _fsync_dir(target.parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target


def _write_durably(path: Path, data: bytes) -> None:
    # On disk before the rename publishes it: a crash leaves the old bundle or
    # the new one, not a new one of empty files.
    with path.open("wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: the bytes that were checked, not the files as they are now.

    Attributes
    ----------
    root : the bundle directory, symlinks resolved
    manifest : the parsed ``manifest.json``
    sha256 : hex sha256 of the ``manifest.json`` bytes parsed (the bundle's identity)
    contents : name -> bytes of every listed file, as verified
    """

    root: Path
    manifest: Mapping[str, Any]
    sha256: str
    contents: Mapping[str, bytes] = field(repr=False)

    @property
    def files(self) -> tuple[str, ...]:
        """Names of the bundle's files, sorted."""
        return tuple(sorted(self.manifest["files"]))

    def path(self, name: str) -> Path:
        """Path of one listed file."""
        if name not in self.manifest["files"]:
            raise BundleError(f"{self.root}: the bundle has no file {name!r} (it has {self.files})")
        return self.root / name

    def read_bytes(self, name: str) -> bytes:
        """Contents of one listed file, as verified (a file replaced since is not read)."""
        self.path(name)  # an unlisted name: the error that lists the bundle's files
        return self.contents[name]


def read_bundle(path: str | Path) -> Bundle:
    """Open a bundle, checking its format, version and every file's sha256.

    Raises
    ------
    BundleError
        Naming the check that failed: missing or unreadable manifest, another
        format, an unsupported version, a missing file, a hash mismatch, or
        a file name outside the bundle.

    Notes
    -----
    Each file is read once, and the bytes hashed are the bytes kept: a
    deployment that switches a ``current`` symlink while a daemon reloads
    gives one bundle or the other (the path is resolved first), never a mix.
    """
    root = Path(path).resolve()
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise BundleError(f"{Path(path)} is not a motiond bundle: it has no {MANIFEST}")
    try:
        manifest_bytes = manifest_path.read_bytes()
        manifest = json.loads(manifest_bytes.decode("utf-8"))
    # RecursionError: JSON nested deeper than the interpreter's stack.
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise BundleError(f"{manifest_path}: cannot read the manifest: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise BundleError(f"{manifest_path}: format is {got!r}, expected {BUNDLE_FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleError(
            f"{manifest_path}: bundle format version {version!r} is not supported "
            f"(this motiond reads version {FORMAT_VERSION}); retrain the bundle or upgrade motiond"
        )
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise BundleError(f"{manifest_path}: 'files' must map file names to their sha256")
    contents: dict[str, bytes] = {}
    for name, entry in files.items():
        _check_name(name)
        file_path = root / name
        try:
            # is_file() raises, not returns False, for a name too long for the file system.
            if not file_path.is_file():
                raise BundleError(f"{root}: file {name!r} listed in the manifest is missing")
            data = contents[name] = file_path.read_bytes()
        except OSError as exc:
            raise BundleError(
                f"{root}: cannot read {name!r} listed in the manifest: {exc}"
            ) from exc
        digest = entry.get("sha256") if isinstance(entry, dict) else None
        actual = sha256_bytes(data)
        if digest != actual:
            raise BundleError(
                f"{root}: {name!r} has sha256 {actual[:16]}..., the manifest says "
                f"{str(digest)[:16]}...: the file was changed or damaged; retrain or restore it"
            )
    return Bundle(root, manifest, sha256_bytes(manifest_bytes), contents)


def arrays_to_npz(arrays: Mapping[str, NDArray[Any]]) -> bytes:
    """``.npz`` bytes of named arrays (numeric or fixed-width string; never objects)."""
    buffer = io.BytesIO()
    checked = {}
    for name, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype.hasobject:
            raise BundleError(
                f"array {name!r} has dtype object; bundles hold numbers and strings only "
                "(no pickle), convert it first"
            )
        checked[name] = arr
    np.savez(buffer, **checked)  # type: ignore[arg-type]
    return buffer.getvalue()


#: What numpy, zipfile and zlib raise for bytes that are not a well-formed archive
#: (tokenize: numpy reads an old-style .npy header with it; MemoryError: a header
#: that declares an array larger than memory).
_NPZ_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    MemoryError,
    NotImplementedError,
    struct.error,
    tokenize.TokenError,
    zipfile.BadZipFile,
    zlib.error,
)


def npz_to_arrays(data: bytes, *, source: str = "<bytes>") -> dict[str, NDArray[Any]]:
    """Named arrays from ``.npz`` bytes, read without pickle."""
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # the bytes of one .npy array
            raise ValueError(f"it holds one {type(loaded).__name__}, not named arrays")
        with loaded as npz:
            return {name: npz[name] for name in npz.files}
    except _NPZ_ERRORS as exc:
        raise BundleError(f"{source}: not a pickle-free .npz archive: {exc}") from exc
