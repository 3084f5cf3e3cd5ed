"""The package layering: who may import whom.

``models`` is what a trained model is and is shared by both sides; ``io``
reads motion capture; the daemon runs on ``models`` alone, and the trainer
reaches into the daemon only for the socket-free pipeline that ``evaluate``
scores. A cycle or a stray edge fails here, before a reader trips over it.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FOLDERS = {"models": "models", "io": "io", "trainer": "trainer", "daemon": "daemon"}

#: The subpackages each one may import (besides the top-level modules of ``motiond``).
ALLOWED = {
    "models": {"models"},
    "io": {"io", "models"},
    "daemon": {"daemon", "models", "io"},
    "trainer": {"trainer", "models", "io", "daemon"},
}
#: The one documented cross edge: ``evaluate`` scores the daemon's own pipeline.
TRAINER_TO_DAEMON = {"motiond.daemon.events", "motiond.daemon.pipeline", "motiond.daemon.protocol"}


def motiond_imports(path: Path) -> set[str]:
    """Every ``motiond...`` module a file imports, at any depth (lazy imports too)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m == "motiond" or m.startswith("motiond.")}


def subpackage(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in FOLDERS else None


@pytest.mark.parametrize("package", sorted(FOLDERS))
def test_each_package_imports_only_the_layers_below_it(package: str) -> None:
    wrong = []
    for path in sorted((ROOT / FOLDERS[package]).glob("*.py")):
        for module in motiond_imports(path):
            target = subpackage(module)
            if target is None:
                continue
            if target not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)} imports {module}")
            elif package == "trainer" and target == "daemon" and module not in TRAINER_TO_DAEMON:
                wrong.append(f"{path.relative_to(ROOT)} imports {module} (not the pipeline)")
    assert wrong == []


def test_the_shared_core_needs_no_optional_or_training_library() -> None:
    banned = ("zmq", "prometheus_client", "msgpack", "onnx", "joblib", "matplotlib")
    wrong = []
    for path in sorted((ROOT / "models").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = (
                [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            wrong += [f"{path.name}: {n}" for n in names if n.split(".")[0] in banned]
    assert wrong == []


def loaded_after(statement: str) -> set[str]:
    """The modules a fresh interpreter holds after running ``statement``."""
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    return set(json.loads(out.stdout))


def test_the_daemon_starts_without_the_trainer_onnx_scipy_or_kafka() -> None:
    loaded = loaded_after("import motiond.daemon.server")
    assert "motiond.daemon.server" in loaded
    assert "onnxruntime" in loaded
    unwanted = {
        m for m in loaded if m.split(".")[0] in {"onnx", "scipy", "joblib", "confluent_kafka"}
    }
    unwanted |= {m for m in loaded if m.startswith("motiond.trainer")}
    assert unwanted == set()


def test_reading_a_bundle_needs_no_trainer() -> None:
    loaded = loaded_after("import motiond.models.recogniser")
    assert {m for m in loaded if m.startswith("motiond.trainer") or m == "onnx"} == set()
