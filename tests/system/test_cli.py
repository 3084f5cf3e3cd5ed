"""The `motiond` command: describe on real CMU files, errors, and its documentation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from motiond.cli import build_parser, main

DOCS = Path(__file__).resolve().parents[2] / "docs" / "cli.md"
TRIALS = ["35/35_01", "16/16_15", "02/02_01", "10/10_01", "10/10_02", "64/64_01", "64/64_02"]


@pytest.fixture(scope="module")
def trial_paths(cmu_dir):
    return [str(cmu_dir / f"{t}.amc") for t in TRIALS]


def test_describe_prints_tables(trial_paths, capsys) -> None:
    assert main(["describe", "--latent", "pca", *trial_paths[:3]]) == 0
    out = capsys.readouterr().out
    assert "latent: pca3" in out
    assert "Curve moment invariants" in out
    assert "Distances" in out
    for name in ("35_01", "16_15", "02_01"):
        assert name in out


def test_describe_json_is_consistent(trial_paths, cmu_dir, capsys) -> None:
    labels = str(cmu_dir / "INDEX.tsv")
    assert main(["describe", "--latent", "pca", "--json", "--labels", labels, *trial_paths]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["format"] == "motiond.describe"
    assert report["version"] == 1
    motions = report["motions"]
    assert [m["label"] for m in motions] == ["walk"] * 3 + ["kick"] * 2 + ["golf"] * 2
    assert [m["frames"] for m in motions] == [358, 471, 343, 801, 590, 448, 493]
    dist = np.array(report["distances"])
    np.testing.assert_allclose(dist, dist.T)
    np.testing.assert_array_equal(np.diag(dist), 0.0)
    for i, m in enumerate(motions):
        inv = m["invariants"]
        assert min(inv["m0"], inv["m1"], inv["m2"]) > 0
        assert m["normalized"]["m1/m0^3"] == pytest.approx(inv["m1"] / inv["m0"] ** 3)
        others = [j for j in range(len(motions)) if j != i]
        nearest = min(others, key=lambda j: dist[i, j])
        assert m["nearest"] == motions[nearest]["name"]
        assert m["nearest_same_class"] == (motions[nearest]["label"] == m["label"])
        # 120 Hz -> 40 Hz keeps a third of the frames.
        assert m["latent_frames"] == (m["frames"] - 1) // 3 + 1


def test_describe_plots(trial_paths, tmp_path) -> None:
    assert main(["describe", "--latent", "pca", "--plot", str(tmp_path), *trial_paths[:2]]) == 0
    for name in ("latent_curves.png", "distances.png"):
        png = tmp_path / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_describe_fits_a_gpdm_per_file_in_parallel(trial_paths, capsys) -> None:
    args = ["describe", "--json", "--rounds", "5", "--jobs", "2", *trial_paths[:2]]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["latent"] == "gpdm3"
    serial = ["describe", "--json", "--rounds", "5", *trial_paths[:2]]
    assert main(serial) == 0
    again = json.loads(capsys.readouterr().out)
    # Fits are deterministic and every fit runs with one BLAS thread, in this
    # process as in the workers, so processes change nothing at all.
    assert again["motions"] == report["motions"]


def test_errors_exit_2_with_a_message(tmp_path, capsys) -> None:
    bad = tmp_path / "walk.amc"
    bad.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 0 0 0 0 0 0\n")
    assert main(["describe", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("motiond describe: error:")
    assert "asf" in err.lower()
    missing = tmp_path / "walk.csv"
    assert main(["replay", str(missing), "--to", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("motiond replay: error:")
    assert "No such file" in err
    assert str(missing) in err


def test_docs_list_every_option() -> None:
    text = DOCS.read_text()
    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subparsers.choices.items():
        assert f"`motiond {name}" in text, f"docs/cli.md does not document `motiond {name}`"
        for action in sub._actions:
            for option in action.option_strings:
                if option in ("-h", "--help"):
                    continue
                assert f"`{option}" in text, f"docs/cli.md does not document {name} {option}"
