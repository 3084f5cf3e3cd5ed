"""The models package: its modules share public names only, and its top level stays light."""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[2] / "models"
MODULES = sorted(p.stem for p in MODELS.glob("*.py") if p.stem != "__init__")


def test_no_module_imports_a_private_name_of_another() -> None:
    wrong = []
    for path in sorted(MODELS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("motiond."):
                wrong += [
                    f"{path.name}: {node.module}.{a.name}"
                    for a in node.names
                    if a.name.startswith("_")
                ]
    assert wrong == []


@pytest.mark.parametrize("name", ["motiond.models", *(f"motiond.models.{m}" for m in MODULES)])
def test_every_exported_name_exists(name: str) -> None:
    module = importlib.import_module(name)
    exported = getattr(module, "__all__", [])
    assert [n for n in exported if not hasattr(module, n)] == []


def test_importing_the_package_loads_neither_scipy_nor_onnxruntime() -> None:
    code = (
        "import json, sys, motiond.models; "
        "print(json.dumps(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('scipy', 'onnxruntime', 'onnx'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert json.loads(out) == []
