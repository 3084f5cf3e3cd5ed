"""Run by `make wheel-check` with the interpreter of a fresh venv holding only the built wheel.

Not collected by pytest: it checks the installed wheel, not the source tree.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import motiond
import motiond.daemon
import motiond.models
import motiond.trainer
from motiond.models.invariants import curve_invariants

for module in (motiond, motiond.models, motiond.trainer, motiond.daemon):
    where = Path(module.__file__ or "")
    assert "site-packages" in where.parts, f"{module.__name__} imported from {where}, not the wheel"

s = np.linspace(0.0, 2.0 * np.pi, 2001)
circle = np.stack([np.cos(s), np.sin(s), np.zeros_like(s)], axis=1)
assert abs(curve_invariants(circle)[0] - 2.0 * np.pi) < 1e-3

cli = str(Path(sys.executable).with_name("motiond"))
version = subprocess.run([cli, "--version"], check=True, capture_output=True, text=True).stdout
assert version.strip() == f"motiond {motiond.__version__}", version

cmu = Path(os.environ["MOTIOND_DATA"]) / "cmu"
files = [str(cmu / "35" / "35_01.amc"), str(cmu / "64" / "64_01.amc")]
out = subprocess.run(
    [cli, "describe", *files, "--json"], check=True, capture_output=True, text=True
)
report = json.loads(out.stdout)
assert [m["name"] for m in report["motions"]] == ["35_01", "64_01"], report

# Train, inspect and evaluate a two-class bundle from the installed wheel.
with tempfile.TemporaryDirectory() as tmp:
    bundle = Path(tmp) / "b"
    common = ["--data", str(cmu), "--labels", str(cmu / "INDEX.tsv"), "--classes", "golf,sit"]
    subprocess.run(
        [cli, "train", *common, "--out", str(bundle), "--rounds", "2", "--max-frames", "60"],
        check=True,
        capture_output=True,
    )
    out = subprocess.run(
        [cli, "evaluate", "--model", str(bundle), *common, "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    assert json.loads(out.stdout)["windows"] > 0
    for command in ("serve", "replay", "watch"):
        subprocess.run([cli, command, "--help"], check=True, capture_output=True)
print("wheel smoke test: ok")
