"""Shared fixtures. Tests that need the CMU data fail (never skip) without it."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zmq

from motiond.data import DATA_ENV, data_root
from motiond.io.labels import IndexRow, read_index


@pytest.fixture(scope="session")
def cmu_dir() -> Path:
    """The shared CMU sample folder (``$MOTIOND_DATA/cmu``)."""
    root = data_root() / "cmu"
    if not (root / "INDEX.tsv").is_file():
        pytest.fail(
            f"CMU data not found at {root}: set {DATA_ENV} to the folder that holds cmu/INDEX.tsv",
            pytrace=False,
        )
    return root


@pytest.fixture(scope="session")
def cmu_more_dir() -> Path:
    """The second shared folder, 13 other subjects (``$MOTIOND_DATA/cmu-more``)."""
    root = data_root() / "cmu-more"
    if not (root / "INDEX.tsv").is_file():
        pytest.fail(
            f"CMU data not found at {root}: set {DATA_ENV} to the folder that holds "
            "cmu-more/INDEX.tsv",
            pytrace=False,
        )
    return root


@pytest.fixture(scope="session")
def cmu_index(cmu_dir: Path) -> list[IndexRow]:
    """Rows of ``INDEX.tsv`` (skeleton rows included)."""
    return read_index(cmu_dir / "INDEX.tsv")


#: Classes of the small test bundle: quick to fit, and easy to tell apart.
TINY_CLASSES = ("walk", "golf", "sit")


@pytest.fixture(scope="session")
def tiny_bundle(cmu_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real bundle trained on three CMU classes with a small GPDM budget (a few seconds).

    Its last trial of each class is held back (``tiny_held_out``) for tests that
    need unseen frames.
    """
    from motiond.trainer.labelled import find_labelled
    from motiond.trainer.train import TrainConfig, train_bundle

    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=TINY_CLASSES)
    held = {it.label: it for it in items}  # the last file of each class
    train_items = [it for it in items if it not in held.values()]
    out = tmp_path_factory.mktemp("bundle") / "tiny"
    train_bundle(out, train_items, TrainConfig(gpdm_rounds=5, max_frames=150, n_jobs=1))
    return out


@pytest.fixture(scope="session")
def tiny_held_out(cmu_dir: Path) -> list[tuple[Path, str]]:
    """(file, label) of the trials ``tiny_bundle`` did not train on, one per class."""
    from motiond.trainer.labelled import find_labelled

    items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=TINY_CLASSES)
    held = {it.label: it for it in items}
    return [(it.path, it.label) for it in held.values()]


@pytest.fixture
def context() -> Iterator[zmq.Context[Any]]:
    """A ZeroMQ context whose sockets are closed with linger 0 at the end of the test."""
    ctx = zmq.Context()
    try:
        yield ctx
    finally:
        ctx.destroy(linger=0)


Bind = Callable[[int], tuple[zmq.Socket[Any], str]]


@pytest.fixture
def bind(context: zmq.Context[Any]) -> Bind:
    """``bind(zmq.PULL)``: a socket of that kind on a free 127.0.0.1 port, and its endpoint."""

    def make(kind: int) -> tuple[zmq.Socket[Any], str]:
        sock = context.socket(kind)
        sock.linger = 0
        port = sock.bind_to_random_port("tcp://127.0.0.1")
        return sock, f"tcp://127.0.0.1:{port}"

    return make
